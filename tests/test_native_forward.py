"""The native forward (model/csrc/forward.cpp) against the Python fast path it replaces: the same kernels on
the same operands, so every output must be equal bit for bit, alone and padded into a batch. It runs fp32 with
every GEMM on linear_f32 at every ISA level, and bf16 on the bf16 GEMMs (AVX512_BF16 or AMX); each test runs
at every ISA level this host runs, in each dtype that level has it for."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from model import network, scan
from model.network import DecisionTrace
from model.predictor import MatchInput, Predictor

from conftest import _RANK, HOST_ISA_LEVELS


def _native_dtypes(level: str) -> list[str]:
    return ["fp32"] + (["bf16"] if _RANK[level] >= _RANK["avx512_bf16"] else [])


CASES = [(lv, dt) for lv in HOST_ISA_LEVELS for dt in _native_dtypes(lv)]
pytestmark = pytest.mark.skipif(not CASES, reason="the native forward needs the extension")


@pytest.fixture(scope="module", params=CASES, ids=[f"{lv}-{dt}" for lv, dt in CASES])
def pred(request) -> Predictor:
    level, dtype = request.param
    with scan.isa_override(level):
        yield Predictor.load(dtype=dtype)


def _set(rng: np.random.Generator, n: int, side: bool = True) -> MatchInput:
    x = rng.uniform(-0.6, 0.6, (n, 4)).astype(np.float32)
    return MatchInput(x, rng.uniform(0.3, 1.0, n) if side else None, (rng.random(n) < 0.5) if side else None)


def _both(pred: Predictor, sets: list[MatchInput]) -> tuple[dict, dict]:
    """(native outputs, Python fast path outputs) of one batch."""
    native = pred.model.__dict__["_native"]
    out = pred._forward(sets)
    del pred.model.__dict__["_native"]
    try:
        ref = pred._forward(sets)
    finally:
        pred.model.__dict__["_native"] = native
    return out, ref


def _assert_equal(out: dict, ref: dict) -> None:
    assert len(out["logits"]) == len(ref["logits"]) == len(out["essentials"])
    for a, b in zip(out["logits"] + out["essentials"], ref["logits"] + ref["essentials"], strict=True):
        assert a.dtype == b.dtype and a.shape == b.shape
        assert torch.equal(a, b)
    assert torch.equal(out["order"], ref["order"])
    assert torch.equal(out["scores"], ref["scores"])


@pytest.mark.parametrize("level", HOST_ISA_LEVELS)
def test_attached_only_where_it_applies(monkeypatch, level):
    with scan.isa_override(level):
        for dtype in ("bf16", "fp32"):
            assert ("_native" in Predictor.load(dtype=dtype).model.__dict__) == (dtype in _native_dtypes(level))
        monkeypatch.setenv("CORRMAMBA_NATIVE", "0")
        for dtype in _native_dtypes(level):
            assert "_native" not in Predictor.load(dtype=dtype).model.__dict__
        monkeypatch.delenv("CORRMAMBA_NATIVE")
        monkeypatch.setenv("CORRMAMBA_FUSED", "0")  # the plain twins (BLAS GEMMs): nothing to run natively
        for dtype in _native_dtypes(level):
            assert "_native" not in Predictor.load(dtype=dtype).model.__dict__


def test_nothing_native_without_the_extension():
    with scan.isa_override("none"):
        for dtype in ("bf16", "fp32"):
            p = Predictor.load(dtype=dtype)
            assert "_native" not in p.model.__dict__ and p.info.scan_impl == "reference"


@pytest.mark.parametrize("sizes", [[64], [0], [1], [5], [9], [700], [2000]])
def test_alone_equals_python_path(pred, sizes):
    rng = np.random.default_rng(sum(sizes))
    _assert_equal(*_both(pred, [_set(rng, n) for n in sizes]))


def test_padded_batch_equals_python_path(pred):
    rng = np.random.default_rng(3)
    sets = [_set(rng, 300), _set(rng, 64), _set(rng, 1000, side=False), _set(rng, 7)]
    out, ref = _both(pred, sets)
    _assert_equal(out, ref)
    assert (out["logits"][-1][1, 64:] == -1e4).all()  # padded entries as the Python path sets them


def test_model_inputs_built_as_the_python_path_builds_them(pred):
    """Called as the model (not through the predictor's padding): values at padded points are zeroed as the
    Python path zeroes them, an all-true mask counts as none, and side=None means zeros."""
    rng = np.random.default_rng(8)
    x = torch.from_numpy(rng.uniform(-0.6, 0.6, (2, 150, 4)).astype(np.float32))
    side = torch.from_numpy(rng.uniform(0.0, 1.0, (2, 150, 3)).astype(np.float32))
    mask = torch.zeros(2, 150, dtype=torch.bool)
    mask[0, :150], mask[1, :90] = True, True  # set 1's padded rows keep their (nonzero) values
    native = pred.model.__dict__["_native"]
    for args in [(x, side, mask), (x, side, torch.ones(2, 150, dtype=torch.bool)), (x, None, mask)]:
        with torch.inference_mode():
            out = pred.model(*args)
            del pred.model.__dict__["_native"]
            try:
                ref = pred.model(*args)
            finally:
                pred.model.__dict__["_native"] = native
        _assert_equal(out, ref)


def test_without_side_information_equals_python_path(pred):
    _assert_equal(*_both(pred, [_set(np.random.default_rng(4), 200, side=False)]))


def test_observed_forwards_take_the_python_path(pred, monkeypatch):
    """Traces, the stage clock and forced twins need the Python path: the native call must not run then."""
    calls = []
    native = pred.model.__dict__["_native"]
    monkeypatch.setitem(pred.model.__dict__, "_native", lambda *a: calls.append(1) or native(*a))
    s = [_set(np.random.default_rng(5), 128)]
    pred.predict(s)
    assert calls == [1]
    trace = DecisionTrace()
    pred.predict(s, trace=trace)
    assert len(trace.recorded["order"]) == len(pred.model.layers)
    monkeypatch.setattr(network, "stage_clock", {})
    pred.predict(s)
    assert network.stage_clock  # the Python path's stages ran
    monkeypatch.setattr(network, "stage_clock", None)
    monkeypatch.setenv("CORRMAMBA_FUSED", "0")
    pred.predict(s)
    assert calls == [1]


def test_training_mode_takes_the_python_path(monkeypatch):
    """The native forward is the eval-mode network: a model put back into training mode runs its Python path
    (on a predictor of its own: a training-mode forward updates the batch-norm statistics)."""
    pred = Predictor.load(dtype="fp32")
    native = pred.model.__dict__["_native"]
    calls = []
    monkeypatch.setitem(pred.model.__dict__, "_native", lambda *a: calls.append(1) or native(*a))
    pred.model.train()
    with torch.no_grad():
        pred.model(torch.zeros(1, 16, 4))
    assert calls == []


def _isa() -> int:
    """The vector ISA the predictor passes at the level in use."""
    return network._native_isa(torch.zeros(1, 1, 4))


def test_bad_input_is_refused(pred):
    native = pred.model.__dict__["_native"]
    ISA = _isa()
    x = torch.zeros(1, 8, 4, dtype=torch.float64)
    with pytest.raises(RuntimeError, match="x must be contiguous fp32"):
        native(x, torch.zeros(1, 8, 3), None, ISA)
    with pytest.raises(RuntimeError, match=r"side must be contiguous fp32 \(B, N, 3\)"):
        native(x.float(), torch.zeros(1, 8, 4), None, ISA)
    with pytest.raises(RuntimeError, match="mask must be contiguous bool"):
        native(x.float(), torch.zeros(1, 8, 3), torch.ones(1, 8), ISA)


def test_runs_without_the_gil(pred):
    """The service's event loop keeps running while a forward runs in its executor thread."""
    import threading

    native = pred.model.__dict__["_native"]
    ISA = _isa()
    x = torch.from_numpy(np.random.default_rng(6).uniform(-0.6, 0.6, (1, 4000, 4)).astype(np.float32))
    started = threading.Event()

    def run():
        started.set()
        native(x, None, None, ISA)

    t = threading.Thread(target=run)
    t.start()
    started.wait()
    spins = 0
    while t.is_alive():  # with the GIL held through the forward, this loop could not run until it ended
        spins += 1
    t.join()
    assert spins > 1000


@pytest.mark.parametrize("dtype", ["bf16", "fp32"])
def test_empty_sets_get_empty_outputs(dtype):
    """A set without correspondences, alone or in a batch, gets empty outputs (it used to crash the process:
    a zero-row GEMM divided by zero)."""
    pred = Predictor.load(dtype=dtype)
    empty = MatchInput(np.zeros((0, 4), dtype=np.float32))
    for sets in ([empty], [empty, empty], [empty, _set(np.random.default_rng(7), 20)]):
        out = pred.predict(sets)
        assert [len(o.logits) for o in out] == [len(s) for s in sets]
        assert out[0].probabilities.shape == out[0].inliers.shape == (0,)
