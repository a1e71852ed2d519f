"""The CPU selective-scan kernel against the pure-PyTorch reference (model/scan.py, model/csrc)."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import threading
import warnings

import pytest
import torch

from model import native, scan
from model.scan import selective_scan, selective_scan_channels_last, selective_scan_ref

NAMES = ["u", "delta", "A", "B", "C", "D", "z", "delta_bias"]


@pytest.fixture(scope="module", autouse=True)
def kernel():
    """Build (or load the cached) extension once for the module; it must build where a compiler exists."""
    if os.environ.get("CORRMAMBA_SCAN", "").lower() == "reference":
        pytest.skip("CORRMAMBA_SCAN=reference: kernel tests do not apply")
    if native.isa_level() == "none":
        pytest.skip("CORRMAMBA_ISA=none: the native library is off, only the reference scan runs")
    ext = native.load()
    assert ext is not None, f"the native library failed to build: {native._load_error}"
    return ext


@pytest.fixture(autouse=True)
def _full_isa():
    """Each test ends at the CPU's own ISA level, whatever it capped."""
    yield
    native.set_isa(None)


def isas() -> list[str]:
    ext = native.load()
    best = int(ext.best_isa()) if ext is not None else 0
    return ["avx512", "avx2"] if best == 2 else ["avx2"]


def make(b, d, n, l, seed=0, dtype=torch.float64, delta_scale=0.5, a_max=2.0, with_opt=True):
    g = torch.Generator().manual_seed(seed)
    x = {
        "u": torch.randn(b, l, d, generator=g, dtype=dtype),
        "delta": delta_scale * torch.randn(b, l, d, generator=g, dtype=dtype),
        "A": -(torch.rand(d, n, generator=g, dtype=dtype) * a_max + 0.05),
        "B": torch.randn(b, l, n, generator=g, dtype=dtype),
        "C": torch.randn(b, l, n, generator=g, dtype=dtype),
        "D": torch.randn(d, generator=g, dtype=dtype),
        "z": torch.randn(b, l, d, generator=g, dtype=dtype),
        "delta_bias": 0.3 * torch.randn(d, generator=g, dtype=dtype),
    }
    if not with_opt:
        x["D"] = x["z"] = x["delta_bias"] = None
    return x


@contextlib.contextmanager
def one_thread():
    """The reference is thousands of tiny ops: on a shared, oversubscribed CPU each OpenMP region can wait
    a whole scheduler slice, so it runs single-threaded (the kernel keeps the default threads)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


def ref_cl(x: dict, softplus: bool) -> torch.Tensor:
    """Reference in the channel-last layout (transposes around selective_scan_ref)."""
    t = lambda k: None if x[k] is None else x[k].transpose(1, 2)  # noqa: E731
    with one_thread():
        y = selective_scan_ref(
            t("u"), t("delta"), x["A"], t("B"), t("C"), x["D"], t("z"), x["delta_bias"], softplus
        )
    return y.transpose(1, 2)


def grads(fn, x: dict, gy: torch.Tensor, single_thread: bool = False) -> tuple[torch.Tensor, dict]:
    leaves = {k: (None if v is None else v.detach().clone().requires_grad_()) for k, v in x.items()}
    y = fn(leaves)
    used = [k for k in NAMES if leaves[k] is not None]
    with one_thread() if single_thread else contextlib.nullcontext():
        gs = torch.autograd.grad(y, [leaves[k] for k in used], gy.to(y.dtype))
    return y.detach(), dict(zip(used, gs, strict=True))


def assert_close(got: torch.Tensor, want: torch.Tensor, rel: float, what: str) -> None:
    scale = max(want.abs().max().item(), 1.0)
    err = (got.double() - want.double()).abs().max().item()
    assert err <= rel * scale, f"{what}: max abs err {err:.3e} > {rel:.0e} x {scale:.3e}"


def check_against_reference(x64: dict, softplus: bool, isa: str, monkeypatch, rel=2e-5) -> None:
    """fp32 kernel vs float64 reference: forward and every gradient."""
    native.set_isa("avx2" if isa == "avx2" else None)  # reset by _full_isa
    x32 = {k: None if v is None else v.float() for k, v in x64.items()}
    gy = torch.randn(x64["u"].shape, generator=torch.Generator().manual_seed(7), dtype=torch.float64)
    y_ref, g_ref = grads(lambda v: ref_cl(v, softplus), x64, gy, single_thread=True)
    y, g = grads(lambda v: selective_scan_channels_last(**v, delta_softplus=softplus), x32, gy)
    assert y.dtype == torch.float32 and y.shape == y_ref.shape
    assert_close(y, y_ref, rel, "y")
    assert set(g) == set(g_ref)
    for k in g_ref:
        assert g[k].shape == g_ref[k].shape, k
        assert_close(g[k], g_ref[k], rel, f"d{k}")


@pytest.mark.parametrize("isa", ["avx512", "avx2"])
@pytest.mark.parametrize(
    "b,d,n,l,softplus,opt",
    [
        (2, 37, 16, 90, True, True),  # d not a multiple of 8/16, l not a multiple of the chunk (16)
        (2, 32, 16, 64, False, True),
        (1, 48, 8, 100, True, False),  # no D / z / bias
        (3, 20, 4, 1, True, True),  # l = 1
        (2, 9, 5, 70, True, True),  # generic d_state path
    ],
)
def test_forward_and_all_grads_match_float64_reference(b, d, n, l, softplus, opt, isa, monkeypatch):
    if isa not in isas():
        pytest.skip(f"CPU lacks {isa}")
    check_against_reference(make(b, d, n, l, seed=b + d + n + l, with_opt=opt), softplus, isa, monkeypatch)


@pytest.mark.parametrize("n", list(range(1, 17)))
def test_every_state_size(n, monkeypatch):
    check_against_reference(make(1, 19, n, 67, seed=n), True, isas()[0], monkeypatch)


@pytest.mark.parametrize("chunk", [1, 7, 64])
def test_other_checkpoint_intervals(chunk, monkeypatch):
    monkeypatch.setattr(scan, "CHUNK", chunk)
    check_against_reference(make(2, 21, 16, 50, seed=chunk), True, isas()[0], monkeypatch)


def test_extreme_steps_and_decays(monkeypatch):
    """Softplus above its threshold (20) and far below zero; decays down to exp(-400) (underflow)."""
    x = make(2, 24, 16, 90, seed=3, delta_scale=12.0, a_max=20.0)
    for isa in isas():
        check_against_reference(x, True, isa, monkeypatch, rel=5e-5)


def test_fp32_large_shape_forward_and_grads():
    """(2, 256, 16, 1000) forward at fp32 tolerance; gradients on a shorter l (reference bwd: O(L^2))."""
    x = make(2, 256, 16, 1000, seed=11, dtype=torch.float32)
    with torch.no_grad():
        assert_close(selective_scan_channels_last(**x, delta_softplus=True), ref_cl(x, True), 1e-5, "y")
    x = make(2, 256, 16, 96, seed=12, dtype=torch.float32)
    gy = torch.randn(x["u"].shape, generator=torch.Generator().manual_seed(1))
    _, g_ref = grads(lambda v: ref_cl(v, True), x, gy, single_thread=True)
    _, g = grads(lambda v: selective_scan_channels_last(**v, delta_softplus=True), x, gy)
    for k in g_ref:
        assert_close(g[k], g_ref[k], 1e-4, f"d{k}")


def test_mamba_layout_entry_point_matches_reference():
    x = make(2, 24, 16, 50, seed=5, dtype=torch.float32)
    t = {k: (v.transpose(1, 2).contiguous() if v is not None and v.dim() == 3 else v) for k, v in x.items()}
    args = [t[k] for k in NAMES]
    assert_close(selective_scan(*args, delta_softplus=True), selective_scan_ref(*args, delta_softplus=True),
                 1e-5, "y")  # fmt: skip
    # Non-contiguous (b, d, l) views of channel-last storage are accepted as well.
    views = [x[k].transpose(1, 2) if x[k].dim() == 3 else x[k] for k in NAMES]
    assert_close(selective_scan(*views, delta_softplus=True), selective_scan_ref(*views, delta_softplus=True),
                 1e-5, "y (views)")  # fmt: skip


@pytest.mark.parametrize("isa", ["avx512", "avx2"])
def test_inference_reads_sliced_b_c_and_bf16_z_in_place(isa, monkeypatch):
    """In inference the kernel reads B and C as column slices of one tensor (Δ's projection output) and z as
    a column slice in fp32 or bf16 (the input projection's second half): the same bits as contiguous fp32
    copies, with lengths and d off the vector width."""
    if isa not in isas():
        pytest.skip(f"CPU lacks {isa}")
    native.set_isa("avx2" if isa == "avx2" else None)  # reset by _full_isa
    b, d, n, l = 3, 37, 16, 90
    x = make(b, d, n, l, seed=12, dtype=torch.float32)
    g = torch.Generator().manual_seed(3)
    dbc = torch.randn(b, l, 5 + 2 * n, generator=g)
    xz = torch.randn(b, l, 2 * d + 3, generator=g)
    B, C, z = dbc[..., 5 : 5 + n], dbc[..., 5 + n :], xz[..., d + 3 :]
    lengths = torch.tensor([90, 41, 0])
    with torch.no_grad():
        args = {**x, "B": B, "C": C, "z": z}
        want = selective_scan_channels_last(**{**args, "B": B.contiguous(), "C": C.contiguous(),
                                               "z": z.contiguous()}, delta_softplus=True, lengths=lengths)
        assert torch.equal(selective_scan_channels_last(**args, delta_softplus=True, lengths=lengths), want)
        z16 = xz.bfloat16()[..., d + 3 :]
        want16 = selective_scan_channels_last(**{**args, "z": z16.float()}, delta_softplus=True, lengths=lengths)
        got16 = selective_scan_channels_last(**{**args, "z": z16}, delta_softplus=True, lengths=lengths)
        assert got16.dtype == torch.float32 and torch.equal(got16, want16)


@pytest.mark.parametrize("isa", ["avx512", "avx2"])
def test_delta_projection_inside_the_kernel_matches_the_explicit_product(isa, monkeypatch):
    """delta_proj: Δ = delta · Wᵀ per step inside the forward (inference, delta a column slice) equals the scan
    of the explicit product; with gradients the product is formed first and W gets its gradient."""
    if isa not in isas():
        pytest.skip(f"CPU lacks {isa}")
    native.set_isa("avx2" if isa == "avx2" else None)  # reset by _full_isa
    b, d, n, l, r = 2, 37, 16, 90, 8
    x = make(b, d, n, l, seed=13, dtype=torch.float32)
    g = torch.Generator().manual_seed(5)
    dbc = torch.randn(b, l, r + 2 * n, generator=g)
    w = torch.randn(d, r, generator=g) / r**0.5
    lengths = torch.tensor([90, 33])
    args = {k: v for k, v in x.items() if k != "delta"}
    with torch.no_grad():
        want = selective_scan_channels_last(delta=dbc[..., :r] @ w.T, **args, delta_softplus=True, lengths=lengths)
        got = selective_scan_channels_last(delta=dbc[..., :r], **args, delta_softplus=True, lengths=lengths,
                                           delta_proj=w)
    assert_close(got, want, 1e-5, "y")
    wg = w.clone().requires_grad_(True)
    y = selective_scan_channels_last(delta=dbc[..., :r], **args, delta_softplus=True, delta_proj=wg)
    y.square().sum().backward()
    w2 = w.clone().requires_grad_(True)
    selective_scan_channels_last(delta=dbc[..., :r] @ w2.T, **args, delta_softplus=True).square().sum().backward()
    assert_close(wg.grad, w2.grad, 1e-5, "dW")


def test_lengths_equal_running_each_sequence_alone():
    b, d, n, l = 4, 24, 16, 150
    x = make(b, d, n, l, seed=21, dtype=torch.float32)
    lengths = torch.tensor([150, 37, 0, 69])
    gy = torch.randn(b, l, d, generator=torch.Generator().manual_seed(2))

    def fn(v):
        return selective_scan_channels_last(**v, delta_softplus=True, lengths=lengths)

    y, g = grads(fn, x, gy)
    sums = {k: torch.zeros_like(x[k]) for k in ("A", "D", "delta_bias")}
    for i, li in enumerate(lengths.tolist()):
        assert (y[i, li:] == 0).all(), "padded outputs must be exactly 0"
        for k in ("u", "delta", "z", "B", "C"):
            assert (g[k][i, li:] == 0).all(), f"padded d{k} must be 0"
        if li == 0:
            continue
        xi = {k: (v[i : i + 1, :li] if v.dim() == 3 else v) for k, v in x.items()}
        alone = lambda v: selective_scan_channels_last(**v, delta_softplus=True)  # noqa: E731
        yi, gi = grads(alone, xi, gy[i : i + 1, :li])
        assert_close(y[i : i + 1, :li], yi, 1e-6, f"y[{i}]")
        for k in ("u", "delta", "z", "B", "C"):
            assert_close(g[k][i : i + 1, :li], gi[k], 1e-6, f"d{k}[{i}]")
        for k in sums:
            sums[k] += gi[k]
    for k, v in sums.items():
        assert_close(g[k], v, 1e-5, f"d{k} summed over sequences")


def test_padding_with_zero_step_is_identity():
    """Δ = 0 (after softplus: no softplus, no bias) leaves the state unchanged: appending such steps to a
    sequence does not change the outputs of the real steps."""
    x = make(1, 16, 16, 40, seed=4, dtype=torch.float32)
    x["delta_bias"] = None
    x["delta"] = x["delta"].abs()
    pad = {k: (torch.cat([v, torch.zeros_like(v[:, :10])], 1) if v is not None and v.dim() == 3 else v)
           for k, v in x.items()}  # fmt: skip
    with torch.no_grad():
        y = selective_scan_channels_last(**x)
        y_pad = selective_scan_channels_last(**pad)
    torch.testing.assert_close(y_pad[:, :40], y, rtol=0, atol=0)


def test_two_python_threads_at_once():
    xs = [make(2, 64, 16, 300, seed=s, dtype=torch.float32) for s in (31, 32)]
    with torch.no_grad():
        expected = [selective_scan_channels_last(**x, delta_softplus=True) for x in xs]
    results: dict[int, list[torch.Tensor]] = {0: [], 1: []}
    errors: list[BaseException] = []

    def work(i: int) -> None:
        try:
            for _ in range(20):
                with torch.no_grad():
                    results[i].append(selective_scan_channels_last(**xs[i], delta_softplus=True))
        except BaseException as exc:  # surfaced by the assert below
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(i,)) for i in (0, 1)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    for i in (0, 1):
        assert len(results[i]) == 20
        for r in results[i]:
            torch.testing.assert_close(r, expected[i], rtol=0, atol=0)


def test_bf16_inputs_give_bf16_output_close_to_fp32():
    x = make(2, 32, 16, 80, seed=8, dtype=torch.float32)
    xb = {k: v.bfloat16() for k, v in x.items()}
    with torch.no_grad():
        y = selective_scan_channels_last(**xb, delta_softplus=True)
        y32 = selective_scan_channels_last(**{k: v.float() for k, v in xb.items()}, delta_softplus=True)
    assert y.dtype == torch.bfloat16
    assert_close(y.float(), y32, 1e-2, "bf16 y")


def test_float64_inputs_run_in_float64():
    x = make(1, 8, 4, 30, seed=14)
    with torch.no_grad():
        y = selective_scan_channels_last(**x, delta_softplus=True)
    assert y.dtype == torch.float64
    torch.testing.assert_close(y, ref_cl(x, True), rtol=1e-12, atol=1e-12)


def test_deterministic():
    x = make(2, 40, 16, 200, seed=9, dtype=torch.float32)
    gy = torch.randn(x["u"].shape, generator=torch.Generator().manual_seed(3))
    y1, g1 = grads(lambda v: selective_scan_channels_last(**v, delta_softplus=True), x, gy)
    y2, g2 = grads(lambda v: selective_scan_channels_last(**v, delta_softplus=True), x, gy)
    assert torch.equal(y1, y2) and all(torch.equal(g1[k], g2[k]) for k in g1)


def test_forced_reference_fallback(monkeypatch):
    x = make(2, 12, 4, 30, seed=10, dtype=torch.float32)
    lengths = torch.tensor([30, 17])
    with torch.no_grad():
        y_kernel = selective_scan_channels_last(**x, delta_softplus=True, lengths=lengths)
    monkeypatch.setenv("CORRMAMBA_SCAN", "reference")
    assert scan.scan_implementation() == "reference"
    assert scan.kernel_isa() is None
    gy = torch.randn(x["u"].shape, generator=torch.Generator().manual_seed(4))
    fn = lambda v: selective_scan_channels_last(**v, delta_softplus=True, lengths=lengths)  # noqa: E731
    y_ref, g_ref = grads(fn, x, gy)
    assert_close(y_ref, y_kernel, 1e-5, "y (reference path with lengths)")
    assert (y_ref[1, 17:] == 0).all() and (g_ref["u"][1, 17:] == 0).all()
    monkeypatch.delenv("CORRMAMBA_SCAN")
    assert scan.scan_implementation() == "cpu_kernel"
    _, g_k = grads(fn, x, gy)
    for k in g_ref:
        assert_close(g_k[k], g_ref[k], 1e-5, f"d{k}")


def test_build_command_reports_the_library(capsys):
    env = dict(os.environ, PYTHONPATH=os.getcwd())
    out = subprocess.run([sys.executable, "-m", "model.native", "--build"], capture_output=True, text=True,
                         env=env, timeout=300, check=True)  # fmt: skip
    assert "native library: corrmamba_native_" in out.stdout
    assert native._main(["--build"]) == 0
    assert f"at ISA level {native.isa_level()}" in capsys.readouterr().out


def test_bench_scan_cli_json(capsys):
    from model.commands import bench_scan as scan_bench

    parser = argparse.ArgumentParser()
    scan_bench.add_arguments(parser)
    args = parser.parse_args(["--json", "--dims", "1,32,16,64", "2,16,4,33", "--repeats", "3",
                              "--ref-repeats", "2", "--threads", "1"])  # fmt: skip
    threads = torch.get_num_threads()
    try:
        assert scan_bench.main(args) == 0
    finally:
        torch.set_num_threads(threads)
    doc = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert isinstance(doc, list) and len(doc) == 2
    assert doc[0]["dims"] == {"b": 1, "d": 32, "n": 16, "l": 64}
    for r in doc:
        for k in ("ref_fwd_ms", "kernel_fwd_ms", "kernel_bwd_ms", "speedup_fwd", "max_abs_err"):
            assert isinstance(r[k], float | int) and r[k] >= 0, k
        assert r["max_abs_err"] < 1e-3 and r["implementation"] == "cpu_kernel"


def test_network_training_step_gradients_match_reference_path(monkeypatch):
    """A whole-network training step: parameter gradients through the kernel are about as close to a
    float64 run as the fp32 reference path's are. The network (sorting, train-mode norms) amplifies fp32
    rounding chaotically (kernel/reference error ratios measured 1.0-3x, 1e-3 at most on the scan's own
    parameters); a 5 % error in dA alone shows up as 5e-2 on A_log."""
    import copy

    network = pytest.importorskip("model.network")
    torch.manual_seed(0)
    net = network.CorrMamba().train()
    g = torch.Generator().manual_seed(0)
    x = torch.rand(2, 100, 4, generator=g) - 0.5
    side = torch.stack([torch.rand(2, 100, generator=g), (torch.rand(2, 100, generator=g) < 0.5).float(),
                        torch.ones(2, 100)], -1)  # fmt: skip

    def step(m, xx, ss) -> dict[str, torch.Tensor]:
        torch.manual_seed(123)  # same Gumbel noise in every run
        loss = sum((lg**2).mean() for lg in m(xx, ss)["logits"])
        m.zero_grad()
        loss.backward()
        return {k: p.grad.double().flatten() for k, p in m.named_parameters() if p.grad is not None}

    with one_thread():
        g_kernel = step(net, x, side)
        monkeypatch.setenv("CORRMAMBA_SCAN", "reference")
        g_ref = step(net, x, side)
        g_64 = step(copy.deepcopy(net).double(), x.double(), side.double())

    def rel(a: dict, keys: list[str]) -> float:
        num = torch.cat([a[k] - g_64[k] for k in keys]).norm()
        return (num / torch.cat([g_64[k] for k in keys]).norm()).item()

    keys = list(g_64)
    assert rel(g_kernel, keys) <= 3 * rel(g_ref, keys) + 1e-5, (rel(g_kernel, keys), rel(g_ref, keys))
    scan_params = [k for k in keys if k.split(".")[-1] in ("A_log", "D", "dt_bias")]
    assert scan_params, "no Mamba scan parameters found"
    for k in scan_params:
        assert rel(g_kernel, [k]) < 1e-2, (k, rel(g_kernel, [k]), rel(g_ref, [k]))


def test_prebuilt_kernel_loads_without_the_build_machinery(monkeypatch):
    """A built .so is imported directly (no compiler, no lock file: read-only root filesystems)."""
    import torch.utils.cpp_extension as cpp

    assert native.load() is not None  # built (module fixture) and cached

    def no_load(*args, **kwargs):
        raise AssertionError("cpp_extension.load must not run when the kernel is prebuilt")

    monkeypatch.setattr(cpp, "load", no_load)
    monkeypatch.setattr(native, "_tried", False)
    monkeypatch.setattr(native, "_ext", None)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert native.load() is not None
    assert scan.scan_implementation() == "cpu_kernel"


def test_build_failure_falls_back_to_reference_with_warning(monkeypatch, tmp_path):
    import torch.utils.cpp_extension as cpp

    def broken_load(*args, **kwargs):
        raise RuntimeError("no C++ compiler here")

    monkeypatch.setattr(cpp, "load", broken_load)
    monkeypatch.setenv("CORRMAMBA_EXT_DIR", str(tmp_path))  # no prebuilt kernel there
    monkeypatch.setattr(native, "_tried", False)
    monkeypatch.setattr(native, "_ext", None)
    monkeypatch.setattr(native, "_load_error", None)
    with pytest.warns(RuntimeWarning, match="falling back to the pure-PyTorch reference"):
        assert native.load() is None
    assert scan.scan_implementation() == "reference" and "no C++ compiler" in native._load_error
    x = make(1, 8, 4, 20, seed=13, dtype=torch.float32)
    with torch.no_grad():
        torch.testing.assert_close(selective_scan_channels_last(**x, delta_softplus=True), ref_cl(x, True))


def test_build_command_fails_when_the_kernel_cannot_be_built(monkeypatch, capsys):
    monkeypatch.setattr(native, "load", lambda: None)
    monkeypatch.setattr(native, "_load_error", "RuntimeError: no compiler")
    assert native._main(["--build"]) == 1
    assert "unavailable (RuntimeError: no compiler)" in capsys.readouterr().out


@pytest.mark.parametrize("level", ["none", "avx2", "avx512", "avx512_bf16", "amx"])
def test_isa_specific_ops_refuse_a_level_without_their_isa(kernel, level):
    """The SIMD (AVX2 or AVX-512) and bf16 GEMM entry points check the ISA level first: called above it they
    raise, where running them would kill the whole process with SIGILL (or run a copy the cap excludes);
    at or below it they run."""
    if native.ISA_LEVELS.index(level) > native.ISA_LEVELS.index(native.cpu_isa_level()):
        pytest.skip(f"this CPU lacks {level}")
    native.set_isa(level)
    rank = native.ISA_LEVELS.index(level)
    x, idx = torch.arange(24.0).view(2, 3, 4), torch.tensor([[2, 0], [1, 1]])
    assert int(kernel.isa_level()) == rank and int(kernel.best_isa()) == min(rank, 2)
    w = torch.zeros(32, 32, dtype=torch.bfloat16)
    if rank >= 1:
        torch.testing.assert_close(kernel.masked_moments(x, None)[0], x.mean(1, keepdim=True))
        assert torch.equal(kernel.take_rows(x, idx), x[torch.arange(2)[:, None], idx])
        (y,) = kernel.linear_f32(x[0], torch.ones(4, 16), 3)
        assert torch.equal(y, x[0].sum(1, keepdim=True).expand(3, 3))
    else:
        with pytest.raises(RuntimeError, match="AVX2 and FMA"):
            kernel.masked_moments(x, None)
    if rank >= native.ISA_LEVELS.index("avx512_bf16"):
        assert kernel.amx_pack(w).numel() > 0
    else:
        with pytest.raises(RuntimeError, match="AMX tiles or AVX512_BF16"):
            kernel.amx_pack(w)
        with pytest.raises(RuntimeError, match="AMX tiles or AVX512_BF16"):  # bf16 GEMM weights: the bf16 forward
            kernel.NativeForward([{"cslb.l1": w}], [{}], {}, 1e-5)
