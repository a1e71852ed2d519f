"""Process-wide runtime choices (model/runtime.py): the allocator setting and threads per forward."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import torch

from model import native, runtime
from model.predictor import MatchInput, Predictor


def test_tune_allocator_applies_on_glibc():
    import platform

    if platform.libc_ver()[0] != "glibc":
        pytest.skip("mallopt is glibc's")
    assert runtime.tune_allocator() is True


@pytest.mark.parametrize("policy, dtype, points, want", [
    ("PASSIVE", "bf16", 64, 1), ("PASSIVE", "bf16", 8192, 1), ("PASSIVE", "bf16", 65536, 1),
    ("PASSIVE", "fp32", 2999, 1), ("PASSIVE", "fp32", 3000, 2), ("passive", "fp32", 100, 1),
    ("", "fp32", 64, 2), ("ACTIVE", "bf16", 64, 2)])
def test_forward_threads_rule(monkeypatch, policy, dtype, points, want):
    monkeypatch.setenv("OMP_WAIT_POLICY", policy)
    assert runtime.forward_threads(points, 2, dtype) == want
    assert runtime.forward_threads(points, 1, dtype) == 1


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


@pytest.mark.parametrize("level, vnni, dtype", [("amx", True, "bf16"), ("avx512_bf16", True, "int8"),
                                                ("avx512_bf16", False, "bf16"), ("avx512", True, "fp32"),
                                                ("avx2", False, "fp32"), ("none", False, "fp32")])
def test_cpu_class_table_by_isa_level(monkeypatch, level, vnni, dtype):
    """The class and ``auto``'s dtype follow the ISA level and AVX512_VNNI (the CPU's capabilities, mocked
    here): int8 on the AVX-512 + BF16 class where the int8 GEMMs run, else that class's bf16."""
    from model.fast import ext

    monkeypatch.setattr(native, "isa_level", lambda: level)
    monkeypatch.setattr(ext, "int8_gemm_ext", lambda: object() if vnni else None)
    assert runtime.cpu_class().name == level
    assert runtime.resolve_dtype("auto") == dtype
    assert runtime.resolve_dtype("fp32") == "fp32" and runtime.resolve_dtype("bf16") == "bf16"
    assert runtime.resolve_dtype("int8") == "int8"
    with pytest.raises(ValueError, match="dtype must be one of"):
        runtime.resolve_dtype("fp16")


def test_every_isa_level_has_one_class():
    assert tuple(runtime.CPU_CLASSES) == tuple(reversed(native.ISA_LEVELS))
    assert all(c.name == k for k, c in runtime.CPU_CLASSES.items())


@pytest.mark.parametrize("level", native.ISA_LEVELS)
def test_isa_cap_picks_the_class_and_the_auto_dtype_of_each_level_the_host_runs(level):
    """The cap reaches the extension (every kernel reads its level) and the class table; a level above the
    CPU's is clamped to the CPU's; the level before (the CPU's, or CORRMAMBA_ISA's cap) comes back after."""
    cpu, before = native.cpu_isa_level(), native.isa_level()
    expect = level if native.ISA_LEVELS.index(level) <= native.ISA_LEVELS.index(cpu) else cpu
    with native.isa_override(level):
        assert native.isa_level() == expect
        assert runtime.cpu_class().name == expect
        p = Predictor.load(dtype="auto")
        assert p.info.dtype == runtime.resolve_dtype("auto")
        assert p.info.dtype == runtime.CPU_CLASSES[expect].dtype or (p.info.dtype, expect) == ("bf16", "avx512_bf16")
        assert p.info.cpu_class == expect
        assert (native.load() is None) == (expect == "none")
    assert native.isa_level() == before


def test_bad_isa_level_is_refused(monkeypatch):
    with pytest.raises(ValueError, match="ISA level must be one of"):
        native.set_isa("sse2")
    monkeypatch.setenv("CORRMAMBA_ISA", "neon")
    with pytest.raises(ValueError, match="CORRMAMBA_ISA must be one of"):
        native._env_isa()


@pytest.mark.parametrize("native", [True, False])
def test_bf16_without_bf16_gemms_is_said_at_load(monkeypatch, caplog, native):
    """An explicit bf16 where no bf16 hardware runs the GEMMs loads (it works) but says it is the slow choice."""
    from model import fast

    monkeypatch.setattr(fast, "bf16_gemms_native", lambda: native)
    with caplog.at_level(logging.WARNING, logger="corrmamba"):
        assert Predictor.load(dtype="bf16").info.dtype == "bf16"
    slow = [r for r in caplog.records if "without bf16 GEMMs" in r.getMessage()]
    assert len(slow) == (0 if native else 1)


def test_int8_where_its_gemms_do_not_run_is_refused_at_load(monkeypatch):
    """An explicit int8 without the int8 GEMMs (no AVX512_VNNI, or the ISA cap) is refused by name, at load."""
    from model.fast import gemm

    monkeypatch.setattr(gemm, "int8_gemm_ext", lambda: None)
    with pytest.raises(ValueError, match="dtype int8 needs the extension's int8 GEMMs"):
        Predictor.load(dtype="int8")
