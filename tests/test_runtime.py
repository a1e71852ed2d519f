"""Process-wide runtime choices (model/runtime.py): the allocator setting and threads per forward."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import torch

from model import runtime
from model.predictor import MatchInput, Predictor


def test_tune_allocator_applies_on_glibc():
    import platform

    if platform.libc_ver()[0] != "glibc":
        pytest.skip("mallopt is glibc's")
    assert runtime.tune_allocator() is True


@pytest.mark.parametrize("policy, dtype, points, want", [
    ("PASSIVE", "bf16", 64, 1), ("PASSIVE", "bf16", 8192, 1), ("PASSIVE", "bf16", 65536, 1),
    ("PASSIVE", "fp32", 1499, 1), ("PASSIVE", "fp32", 1500, 2), ("passive", "fp32", 100, 1),
    ("", "fp32", 64, 2), ("ACTIVE", "bf16", 64, 2)])
def test_forward_threads_rule(monkeypatch, policy, dtype, points, want):
    monkeypatch.setenv("OMP_WAIT_POLICY", policy)
    monkeypatch.setattr(runtime, "avx512_available", lambda: True)
    assert runtime.forward_threads(points, 2, dtype) == want
    assert runtime.forward_threads(points, 1, dtype) == 1


@pytest.mark.parametrize("points, want", [(1500, 1), (2999, 1), (3000, 2)])
def test_forward_threads_without_avx512(monkeypatch, points, want):
    """fp32 on an AVX2-only CPU (its GEMMs in the extension's team) has its own threshold; bf16 stays on one
    torch thread."""
    monkeypatch.setenv("OMP_WAIT_POLICY", "PASSIVE")
    monkeypatch.setattr(runtime, "avx512_available", lambda: False)
    assert runtime.forward_threads(points, 2, "fp32") == want
    assert runtime.forward_threads(points, 2, "bf16") == 1


def test_predictor_picks_threads_per_forward_by_size(monkeypatch):
    monkeypatch.setenv("OMP_WAIT_POLICY", "PASSIVE")
    before = torch.get_num_threads()
    p = Predictor.load(dtype="fp32")
    p.max_threads = 2
    rng = np.random.default_rng(0)
    try:
        small = p.predict([MatchInput(rng.uniform(-0.5, 0.5, (64, 4)).astype(np.float32))])[0]
        assert torch.get_num_threads() == 1
        # The padded batch counts: two sets of 1600 are 3200 points (past the rule's threshold on every CPU).
        big = p.predict([MatchInput(rng.uniform(-0.5, 0.5, (1600, 4)).astype(np.float32)) for _ in range(2)])
        assert torch.get_num_threads() == 2
        assert len(big) == 2 and np.isfinite(small.probabilities).all()
    finally:
        torch.set_num_threads(before)


def test_auto_dtype_is_bf16_exactly_where_the_amx_gemms_run():
    from model.scan import load_kernel

    ext = load_kernel()
    amx = ext is not None and ext.best_isa() == 2 and ext.amx_available()
    assert runtime.resolve_dtype("auto") == ("bf16" if amx else "fp32")
    assert runtime.resolve_dtype("fp32") == "fp32" and runtime.resolve_dtype("bf16") == "bf16"
    with pytest.raises(ValueError, match="dtype must be one of"):
        runtime.resolve_dtype("fp16")
    assert Predictor.load(dtype="auto").info.dtype == runtime.resolve_dtype("auto")


@pytest.mark.parametrize("native", [True, False])
def test_bf16_without_bf16_gemms_is_said_at_load(monkeypatch, caplog, native):
    """An explicit bf16 where no bf16 hardware runs the GEMMs loads (it works) but says it is the slow choice."""
    from model import network

    monkeypatch.setattr(network, "bf16_gemms_native", lambda: native)
    with caplog.at_level(logging.WARNING, logger="corrmamba"):
        assert Predictor.load(dtype="bf16").info.dtype == "bf16"
    slow = [r for r in caplog.records if "without bf16 GEMMs" in r.getMessage()]
    assert len(slow) == (0 if native else 1)
