"""The native forward (model/csrc/forward.cpp, built by model/fast/native.py) against the Python fast forward
it replaces (model/fast/forward.py): the same kernels on the same operands, so every output must be equal bit
for bit, alone and padded into a batch; and against the plain network. It runs fp32 with every GEMM on
linear_f32 at every ISA level, bf16 on the bf16 GEMMs (AVX512_BF16 or AMX) and int8 on their int8 weights
(AVX512_VNNI); each test runs at every ISA level this host runs, in each dtype that level has it for."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from model import native, profiling, scan
from model.fast import forward as fast
from model.fast import native as fast_native
from model.network import DecisionTrace
from model.predictor import MatchInput, Predictor, pad_batch

from conftest import _RANK, HOST_ISA_LEVELS, INT8_GEMMS


def _native_dtypes(level: str) -> list[str]:
    bf16 = _RANK[level] >= _RANK["avx512_bf16"]
    return ["fp32"] + (["bf16"] if bf16 else []) + (["int8"] if bf16 and INT8_GEMMS else [])


CASES = [(lv, dt) for lv in HOST_ISA_LEVELS for dt in _native_dtypes(lv)]
pytestmark = pytest.mark.skipif(not CASES, reason="the native forward needs the extension")


@pytest.fixture(scope="module", params=CASES, ids=[f"{lv}-{dt}" for lv, dt in CASES])
def pred(request) -> Predictor:
    level, dtype = request.param
    with native.isa_override(level):
        yield Predictor.load(dtype=dtype)


def _set(rng: np.random.Generator, n: int, side: bool = True) -> MatchInput:
    x = rng.uniform(-0.6, 0.6, (n, 4)).astype(np.float32)
    return MatchInput(x, rng.uniform(0.3, 1.0, n) if side else None, (rng.random(n) < 0.5) if side else None)


def _both(pred: Predictor, sets: list[MatchInput]) -> tuple[dict, dict]:
    """(native outputs, Python fast forward outputs) of one batch."""
    native = pred.fast.native
    out = pred._forward(sets)
    pred.fast.native = None
    try:
        ref = pred._forward(sets)
    finally:
        pred.fast.native = native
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
    with native.isa_override(level):
        for dtype in dict.fromkeys(["bf16", "fp32", *_native_dtypes(level)]):
            p = Predictor.load(dtype=dtype)
            assert (p.fast.native is not None) == (dtype in _native_dtypes(level))
            assert p.forward_path == ("native" if dtype in _native_dtypes(level) else "plain")
        monkeypatch.setenv("CORRMAMBA_NATIVE", "0")
        for dtype in _native_dtypes(level):
            p = Predictor.load(dtype=dtype)
            assert p.fast.native is None and p.forward_path == "python"
        monkeypatch.delenv("CORRMAMBA_NATIVE")
        monkeypatch.setenv("CORRMAMBA_FUSED", "0")  # the plain network (BLAS GEMMs): nothing to run natively
        for dtype in _native_dtypes(level):
            p = Predictor.load(dtype=dtype)
            assert p.fast.native is None and p.forward_path == "plain"


def test_nothing_native_without_the_extension():
    with native.isa_override("none"):
        for dtype in ("bf16", "fp32"):
            p = Predictor.load(dtype=dtype)
            assert p.fast.native is None and p.forward_path == "plain" and p.info.scan_impl == "reference"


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
    native = pred.fast.native
    for args in [(x, side, mask), (x, side, torch.ones(2, 150, dtype=torch.bool)), (x, None, mask)]:
        with torch.inference_mode():
            out = pred.fast(*args)
            pred.fast.native = None
            try:
                ref = pred.fast(*args)
            finally:
                pred.fast.native = native
        _assert_equal(out, ref)


def test_without_side_information_equals_python_path(pred):
    _assert_equal(*_both(pred, [_set(np.random.default_rng(4), 200, side=False)]))


def test_observed_forwards_take_the_python_path(pred, monkeypatch):
    """Traces, the stage clock and forced twins need the Python path: the native call must not run then."""
    calls = []
    native = pred.fast.native
    monkeypatch.setattr(pred.fast, "native", lambda *a: calls.append(1) or native(*a))
    s = [_set(np.random.default_rng(5), 128)]
    pred.predict(s)
    assert calls == [1]
    trace = DecisionTrace()
    pred.predict(s, trace=trace)
    assert len(trace.recorded["order"]) == len(pred.model.layers)
    monkeypatch.setattr(profiling, "stage_clock", {})
    pred.predict(s)
    assert profiling.stage_clock  # the Python path's stages ran
    monkeypatch.setattr(profiling, "stage_clock", None)
    monkeypatch.setenv("CORRMAMBA_FUSED", "0")
    pred.predict(s)
    assert calls == [1]


def test_training_mode_takes_the_python_path(monkeypatch):
    """The native forward is the eval-mode network: a model put back into training mode runs the plain one
    (on a predictor of its own: a training-mode forward updates the batch-norm statistics)."""
    pred = Predictor.load(dtype="fp32")
    native = pred.fast.native
    calls = []
    monkeypatch.setattr(pred.fast, "native", lambda *a: calls.append(1) or native(*a))
    pred.model.train()
    with torch.no_grad():
        pred.fast(torch.zeros(1, 16, 4))
    assert calls == []


def _isa() -> int:
    """The vector ISA the predictor passes at the level in use."""
    return fast.native_isa(torch.zeros(1, 1, 4))


def test_bad_input_is_refused(pred):
    native = pred.fast.native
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

    native = pred.fast.native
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


@pytest.mark.parametrize("dtype", ["bf16", "fp32"] + (["int8"] if INT8_GEMMS else []))
def test_empty_sets_get_empty_outputs(dtype):
    """A set without correspondences, alone or in a batch, gets empty outputs (it used to crash the process:
    a zero-row GEMM divided by zero)."""
    pred = Predictor.load(dtype=dtype)
    empty = MatchInput(np.zeros((0, 4), dtype=np.float32))
    for sets in ([empty], [empty, empty], [empty, _set(np.random.default_rng(7), 20)]):
        out = pred.predict(sets)
        assert [len(o.logits) for o in out] == [len(s) for s in sets]
        assert out[0].probabilities.shape == out[0].inliers.shape == (0,)


def test_close_to_the_plain_network(pred):
    """The native forward against the plain network it runs (``model.network``), each making its own
    discrete choices: the same inlier decisions on all but a few points, and a small mean change (bf16: ~3
    significant digits through 4 layers; tests/test_network_fixture.py's bounds)."""
    rng = np.random.default_rng(9)
    sets = [_set(rng, 700), _set(rng, 300, side=False)]
    out = pred._forward(sets)
    with torch.inference_mode():
        ref = pred.model(*pad_batch(sets))
    flips, mean_bound = {"fp32": (0.005, 1e-2), "bf16": (0.06, 2.5e-2), "int8": (0.06, 2.5e-2)}[pred.info.dtype]
    for i, s in enumerate(sets):
        p, q = (torch.sigmoid(o["logits"][-1][i, : len(s)]) for o in (out, ref))
        assert int(((p > 0.5) != (q > 0.5)).sum()) <= max(3, int(flips * len(s)))
        assert float((p - q).abs().mean()) <= mean_bound


def test_operand_names_are_checked_on_both_sides(pred):
    """The builder's dict and forward.cpp's reads are one schema: a name either side spells differently fails
    at construction, an unread one as firmly as a missing one."""
    kind = fast_native.F32Weight if pred.info.dtype == "fp32" else fast_native.AmxWeight
    layers = [fast_native._layer_operands(layer, kind) for layer in pred.model.layers]
    tensors, ints = [dict(t) for t, _ in layers], [dict(i) for _, i in layers]
    settings = {"knn": pred.model.config.knn, "scan_chunk": scan.CHUNK, "side_channels": 3}
    ext = native.load()
    ext.NativeForward(tensors, ints, settings, 1e-3)  # as built
    extra = [dict(t) for t in tensors]
    extra[1]["oa.pool.b"] = extra[1]["oa.pool"]
    with pytest.raises(RuntimeError, match="unknown weight oa.pool.b"):
        ext.NativeForward(extra, ints, settings, 1e-3)
    missing = [dict(t) for t in tensors]
    del missing[0]["camf.norm.shift"]
    with pytest.raises(RuntimeError, match="no weight camf.norm.shift"):
        ext.NativeForward(missing, ints, settings, 1e-3)
    odd = [dict(i) for i in ints]
    odd[0]["lgpl.group"] = 3
    with pytest.raises(RuntimeError, match="unknown setting lgpl.group"):
        ext.NativeForward(tensors, odd, settings, 1e-3)


def test_each_set_gets_what_it_gets_alone_in_a_padded_batch(pred):
    """What the service's batching relies on: a set batched beside others (padded to the largest) gets the
    outputs it gets alone: bit for bit on the bf16 GEMMs (int8 quantizes each row by itself). In fp32 this
    batch's 3000 padded points run torch's own ops on two threads, whose rounding can swap near-tied sorted
    entries (tests/test_network_fixture.py): the same decisions but a few, probabilities within 0.05."""
    rng = np.random.default_rng(11)
    sets = [_set(rng, 300), _set(rng, 1000), _set(rng, 77, side=False)]
    batched = pred.predict(sets)
    for s, b in zip(sets, batched, strict=True):
        a = pred.predict([s])[0]
        if pred.info.dtype == "fp32":
            assert int(((a.logits > 0) != (b.logits > 0)).sum()) <= 3
            assert float(np.abs(a.probabilities - b.probabilities).max()) <= 0.05
        else:
            assert np.array_equal(a.logits, b.logits) and np.array_equal(a.essential, b.essential)
