"""The fast paths (model/fast: the fused C++ inference ops of model/csrc/ops.cpp, the extension's GEMMs, the
training kernels) against the plain network they run, model/network.py."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from model import network
from model.fast import FastCorrMamba, freeze, gemm, prepare_training
from model.fast import forward as fast
from model.fast import ops as fops
from model.fast import training as fast_training
from model.fast.ext import int8_gemm_ext
from model.native import load
from model.network import LGPL, CorrMamba, DecisionTrace, MambaBlock, NormAct, OrderAwareBlock

ext = load()
pytestmark = [pytest.mark.skipif(ext is None, reason="fused ops need the AVX2 or AVX-512 kernel"),
              pytest.mark.usefixtures("isa_level")]  # each test at every ISA level this host runs


@pytest.fixture
def plain(monkeypatch):
    """Runs the block under test with the fast paths switched off (CORRMAMBA_FUSED=0): the training kernels
    fall back to the plain modules."""

    def run(fn, *args):
        monkeypatch.setenv("CORRMAMBA_FUSED", "0")
        try:
            return fn(*args)
        finally:
            monkeypatch.delenv("CORRMAMBA_FUSED")

    return run


def _padded(b=3, n=300, c=128, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(b, n, c, generator=g) * 2 + 0.5
    lengths = torch.tensor([n, n - 100, 37][:b])
    m = (torch.arange(n)[None, :] < lengths[:, None]).float()[..., None]
    return x, m, lengths


def _trained_bn(mod: torch.nn.Module, seed: int = 0) -> torch.nn.Module:
    g = torch.Generator().manual_seed(seed)
    for bn in (x for x in mod.modules() if isinstance(x, torch.nn.BatchNorm1d)):
        bn.running_mean.copy_(torch.randn(bn.num_features, generator=g) * 0.1)
        bn.running_var.copy_(torch.rand(bn.num_features, generator=g) + 0.5)
        bn.weight.data.copy_(torch.rand(bn.num_features, generator=g) + 0.5)
        bn.bias.data.copy_(torch.randn(bn.num_features, generator=g) * 0.1)
    return mod.eval()


@torch.inference_mode()
def test_norm_act_matches_plain_on_padded_sets():
    unit = _trained_bn(NormAct(128))
    x, m, lengths = _padded()
    ref = unit(x, m)
    out = fops.norm_act(unit, x, m, lengths)
    valid = m[..., 0] > 0
    assert torch.allclose(out[valid], ref[valid], atol=2e-5, rtol=1e-5)
    low = fops.norm_act(unit, x, m, lengths, out_bf16=True)
    assert low.dtype == torch.bfloat16
    assert torch.allclose(low.float()[valid], ref[valid], atol=2e-2, rtol=1e-2)


@torch.inference_mode()
def test_norm_act_statistics_do_not_depend_on_padding_or_threads():
    unit = _trained_bn(NormAct(128))
    x, m, lengths = _padded()
    alone = fops.norm_act(unit, x[1:2, : int(lengths[1])].contiguous(), None)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        padded = fops.norm_act(unit, x, m, lengths)[1, : int(lengths[1])]
    finally:
        torch.set_num_threads(threads)
    assert torch.equal(alone[0], padded)  # fixed-order reductions: bit-identical


@torch.inference_mode()
def test_transposed_norm_unit_is_norm_act_transposed_and_padded():
    """affine_relu_t (the fp32 DiffPool GEMM's operand hᵀ): norm_act's values transposed, zeros past N, at
    point and channel counts off its 16 x 16 blocks."""
    unit = _trained_bn(NormAct(40))
    g = torch.Generator().manual_seed(0)
    x, lengths = torch.randn(2, 77, 40, generator=g), torch.tensor([77, 50])
    (a, s), = fops.norm_affines(x, None, lengths, unit)
    h = fops.norm_act(unit, x, None, lengths)
    for np_ in (80, 96):
        ht = ext.affine_relu_t(x, a, s, np_)
        assert ht.shape == (2, 40, np_)
        assert torch.equal(ht[:, :, :77], h.transpose(1, 2)) and torch.all(ht[:, :, 77:] == 0)
    with pytest.raises(RuntimeError, match="np must be"):
        ext.affine_relu_t(x, a, s, 76)


def test_lgpl_group_and_edges_match_plain():
    torch.manual_seed(0)
    lg = LGPL(128, 9, 3).eval()  # parameters made outside inference mode: inference tensors are never packed
    _trained_bn(lg)
    f = torch.randn(2, 200, 128)
    nbr = network.spatial_knn(torch.rand(2, 200, 4), None, 9)
    with torch.inference_mode():
        grouped = fast.lgpl_group(lg, f, nbr)
        assert torch.equal(grouped, lg.group(f, nbr))
        assert torch.allclose(fast.lgpl(lg, f, grouped, None, None), lg(f, grouped, None), atol=1e-4, rtol=1e-4)
    assert {"anchor", "diff"} <= set(lg.__dict__["_packed"])


def test_mamba_conv_silu_matches_plain():
    torch.manual_seed(0)
    mb = MambaBlock(128, network.CorrMambaConfig()).eval()
    f = torch.randn(2, 150, 128)
    lengths = torch.tensor([150, 90])
    with torch.inference_mode():
        assert torch.allclose(fast.mamba(mb, f, lengths)[0], mb(f, lengths), atol=1e-5, rtol=1e-5)


def test_order_aware_block_matches_plain_on_padded_sets():
    torch.manual_seed(0)
    oa = _trained_bn(OrderAwareBlock(128, 50))
    x, m, lengths = _padded(n=120)
    valid = m[..., 0] > 0
    with torch.inference_mode():
        out, moments = fast.order_aware(oa, x, m, lengths, None)
        assert moments is not None  # the fp32 block on linear_f32, not the plain one
        assert torch.allclose(out[valid], oa(x, m)[valid], atol=1e-4, rtol=1e-4)


@torch.inference_mode()
def test_residual_add_and_cast_match_torch():
    g = torch.Generator().manual_seed(0)
    a, b = torch.randn(2, 50, 48, generator=g), torch.randn(2, 50, 48, generator=g)
    s, bias = torch.rand(2, 1, 48, generator=g), torch.randn(48, generator=g)
    assert torch.allclose(ext.add_residual(a, b.bfloat16(), bias, s), a + b.bfloat16().float() * s + bias, atol=1e-6)
    sliced = torch.randn(2, 50, 96, generator=g)[..., 10:58]
    assert torch.equal(ext.cast(sliced, True), sliced.bfloat16())
    assert torch.equal(ext.cast(sliced.bfloat16(), False), sliced.bfloat16().float())


@pytest.mark.parametrize("c", [1, 20, 37, 130])
def test_kernels_handle_channel_tails_in_fp32_and_bf16(c):
    """Channel counts that are no multiple of 16 take the vectors' partial masks (on AVX2: masked fp32 moves
    and a buffered bf16 path): lanes past C must read as 0 (the statistics) and the values in them must
    not reach the outputs, in fp32 and bf16 alike."""
    g = torch.Generator().manual_seed(c)
    x = (torch.randn(2, 40, c + 11, generator=g) * 3)[..., 5:5 + c]  # strided rows, for cast
    xc = x.contiguous()
    lengths = torch.tensor([40, 23])
    valid = torch.arange(40)[None, :, None] < lengths[:, None, None]
    cnt = lengths.view(2, 1, 1).float()
    for src in (xc, xc.bfloat16()):
        xf = src.float()
        mean, var = ext.masked_moments(src, lengths)
        ref_mean = (xf * valid).sum(1, keepdim=True) / cnt
        torch.testing.assert_close(mean, ref_mean, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(var, ((xf - ref_mean) ** 2 * valid).sum(1, keepdim=True) / cnt, atol=1e-4,
                                   rtol=1e-4)
        a, s = torch.rand(2, c, generator=g) + 0.5, torch.randn(2, c, generator=g)
        torch.testing.assert_close(ext.affine_relu(src, a, s), torch.relu(xf * a[:, None] + s[:, None]))
        scale, shift = torch.rand(c, generator=g) + 0.5, torch.randn(c, generator=g)
        inv = torch.rsqrt(var + 1e-5) * scale
        ref = torch.relu(xf * inv + (shift - mean * inv))
        torch.testing.assert_close(ext.norm_act(src, lengths, scale, shift, 1e-5, False, []), ref, atol=2e-5,
                                   rtol=1e-5)
        torch.testing.assert_close(ext.norm_act(src, lengths, scale, shift, 1e-5, True, []).float(),
                                   ref.bfloat16().float(), atol=2e-5, rtol=8e-3)
        b = torch.randn(2, 40, c, generator=g)
        torch.testing.assert_close(ext.add_residual(b, src, None, None, None), b + xf, atol=1e-6, rtol=1e-6)
    assert torch.equal(ext.cast(x, True), x.bfloat16())
    assert torch.equal(ext.cast(x.bfloat16(), False), x.bfloat16().float())


def test_eight_point_solve_matches_eigh():
    """The Jacobi solve of the 9 x 9 normal matrix against geometry.solve_eight_point (LAPACK's eigh), up to
    E's arbitrary sign, for well-posed and rank-deficient (fewer than 8 points) matrices."""
    from model.geometry import solve_eight_point

    g = torch.Generator().manual_seed(4)
    for n in (3, 8, 9, 50, 2000):
        X = torch.randn(2, n, 9, generator=g, dtype=torch.float64)
        w = torch.rand(2, n, generator=g, dtype=torch.float64)
        XwX = torch.einsum("bni,bn,bnj->bij", X, w, X).contiguous()
        got, want = ext.eight_point_solve(XwX), solve_eight_point(XwX)
        assert got.dtype == torch.float32 and got.shape == (2, 3, 3)
        assert torch.allclose(got.flatten(1).norm(dim=1), torch.ones(2), atol=1e-6)
        # Smallest eigenvector of XwX (+ the ridge): XwX e = λ_min e for both.
        lam = torch.linalg.eigvalsh(XwX)[:, 0]
        for e in (got, want):
            v = e.double().flatten(1)
            res = (XwX @ v[..., None])[..., 0] - lam[:, None] * v
            assert res.abs().max().item() < 1e-5 * max(1.0, XwX.abs().max().item())
        if n >= 9:  # a unique smallest eigenvector
            diff = torch.minimum((got - want).abs().amax((1, 2)), (got + want).abs().amax((1, 2)))
            assert diff.max().item() < 1e-6


@torch.inference_mode()
def test_layer_geometry_matches_plain_on_padded_sets():
    """The eight-point normal matrix and the fed-forward residual: padded sets, zero weights, a set whose
    weights are all zero, and exact inliers (residual near 0, where the log scale is steepest)."""
    g = torch.Generator().manual_seed(3)
    B, N = 3, 400
    x = torch.rand(B, N, 4, generator=g) * 2 - 1
    E_true = torch.linalg.qr(torch.randn(3, 3, generator=g))[0]
    p1 = torch.cat([x[0, :200, :2], torch.ones(200, 1)], 1)
    line = p1 @ E_true.T  # x2 on the epipolar line of x1: x2ᵀ E x1 = 0
    x[0, :200, 2] = torch.rand(200, generator=g) - 0.5
    x[0, :200, 3] = -(line[:, 0] * x[0, :200, 2] + line[:, 2]) / line[:, 1]
    logits = torch.randn(B, N, generator=g) * 2
    logits[0, :200], logits[0, 200:] = 3.0, -3.0  # set 0 weights only its inliers: E = E_true
    logits[1] = -5.0  # no weight anywhere: the ridge decides
    lengths = torch.tensor([N, 250, 31])
    mask = torch.arange(N)[None] < lengths[:, None]
    E_ref, f_ref = network.layer_geometry(x, logits, mask)
    E, _, f = ext.layer_geometry(x, logits, lengths)
    sign = torch.sign((E * E_ref).sum((1, 2)))[:, None, None]  # E is defined up to sign
    assert torch.allclose(E * sign, E_ref, atol=1e-5)
    assert torch.allclose(f, f_ref, atol=1e-5, rtol=1e-5) and bool((f[~mask] == 0).all())
    assert float(f[0, :200, 0].max()) < 1e-3  # the inliers' residuals were exercised near 0
    w = torch.relu(torch.tanh(logits))
    # The fused weights in one vector pass: torch's to ~1e-7 (tiny, large and negative logits), NaN kept.
    lg = torch.cat([torch.linspace(-30, 30, 2001), torch.tensor([1e-6, -0.0, 1e-30, 88.0, float("nan")])])
    _, w_fused = ext.layer_geometry(torch.zeros(1, lg.numel(), 4), lg[None].contiguous(), None, False)
    want = torch.relu(torch.tanh(lg))
    assert (w_fused[0, :-1] - want[:-1]).abs().max() < 3e-7 and torch.isnan(w_fused[0, -1])
    # The normal matrix in blocks on the team: the same sums on one thread or two, alone or padded.
    gb = torch.Generator().manual_seed(9)
    big, wb = torch.rand(2, 1500, 4, generator=gb) - 0.5, torch.rand(2, 1500, generator=gb)
    lens = torch.tensor([1500, 1100])
    before = ext.set_threads(1)
    try:
        one = ext.eight_point_normal(big, wb, lens)
        ext.set_threads(2)
        two = ext.eight_point_normal(big, wb, lens)
    finally:
        ext.set_threads(before)
    alone = ext.eight_point_normal(big[1:, :1100].contiguous(), wb[1:, :1100].contiguous(), None)
    assert torch.equal(one, two) and torch.equal(alone[0], two[1])
    XwX = ext.eight_point_normal(x, w, lengths)
    from model.geometry import eight_point_normal_matrix
    assert torch.allclose(XwX, eight_point_normal_matrix(x, w, mask), rtol=1e-10, atol=1e-13)


@pytest.mark.parametrize("dtype", ["fp32", "bf16"])
def test_whole_network_fast_equals_plain_with_the_same_choices(dtype):
    """The Python fast forward against the plain network, replaying its discrete choices: fp32 at every ISA
    level, bf16 where the extension runs bf16 GEMMs (elsewhere the plain network runs bf16)."""
    if dtype == "bf16" and gemm.bf16_gemm_ext() is None:
        pytest.skip("no bf16 GEMMs of the extension at this ISA level")
    torch.manual_seed(0)
    model = _trained_bn(CorrMamba()).requires_grad_(False)
    if dtype == "bf16":
        network.set_compute_dtype(model, torch.bfloat16)
    g = torch.Generator().manual_seed(3)
    x = torch.rand(2, 400, 4, generator=g) - 0.5
    mask = torch.ones(2, 400, dtype=torch.bool)
    mask[1, 250:] = False
    trace = DecisionTrace()
    with torch.inference_mode():
        out = FastCorrMamba(model)(x, None, mask, trace=trace)
        ref = model(x, None, mask, trace=DecisionTrace(replay=trace.recorded))
    assert fast.fast_kind(model) == ("f32" if dtype == "fp32" else "amx")
    tol = 1e-3 if dtype == "fp32" else 0.1  # bf16: ~3 significant digits through 4 layers
    for a, b in zip(out["logits"], ref["logits"], strict=True):
        d = (torch.sigmoid(a) - torch.sigmoid(b))[mask].abs().max().item()
        assert d < tol, d
    assert np.isfinite(out["essentials"][-1].numpy()).all()


def test_fast_forward_runs_the_plain_network_where_it_does_not_apply(plain):
    """A gradient wanted, autocast, the fast paths off: the plain network's outputs, graph included."""
    torch.manual_seed(0)
    model = _trained_bn(CorrMamba(network.CorrMambaConfig(layers=1, clusters=50)))
    x = torch.rand(1, 60, 4) - 0.5
    with torch.no_grad():
        want = model(x)["logits"][-1]
    y = FastCorrMamba(model)(x)["logits"][-1]  # parameters that want a gradient
    assert y.requires_grad and torch.equal(y.detach(), want)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        assert torch.equal(FastCorrMamba(model)(x)["logits"][-1], model(x)["logits"][-1])
    with torch.no_grad():
        assert torch.equal(plain(lambda: FastCorrMamba(model)(x)["logits"][-1]), want)
        assert not torch.equal(FastCorrMamba(model)(x)["logits"][-1], want)  # the fused ops' own rounding


@pytest.mark.isa_min("avx512_bf16")
def test_packed_bf16_gemms_match_plain_and_follow_parameter_changes():
    """Pre-packed AMX weights: the same products as F.linear in bf16, re-packed after the weights change in
    place (load_state_dict, a training step), never served stale; none where a gradient is wanted."""
    torch.manual_seed(0)
    lin = network.Linear(128, 64).to(torch.bfloat16).requires_grad_(False)
    x = torch.randn(3, 200, 128).bfloat16()
    with torch.inference_mode():
        ref = lin(x).float()
        out = gemm.linear(lin, x).float()
    assert "weight" in lin.__dict__.get("_packed", {}), "the bf16 inference GEMM did not take the packed path"
    assert torch.allclose(out, ref, atol=0.1, rtol=1e-2)  # the two differ only in bf16 output rounding
    with torch.no_grad():
        lin.weight.mul_(-2.0)
    with torch.inference_mode():
        again = gemm.linear(lin, x).float()
        ref2 = lin(x).float()
    assert not torch.allclose(ref2, ref, atol=0.5)
    assert torch.allclose(again, ref2, atol=0.2, rtol=1e-2)
    lin.requires_grad_(True)
    assert gemm.packed(lin) is None


@pytest.mark.isa_min("avx512_bf16")
@pytest.mark.parametrize("rows,k,n_out", [(1, 32, 32), (37, 128, 1), (64, 128, 128), (203, 384, 128),
                                          (2000, 128, 500), (45, 256, 40)])
def test_amx_linear_matches_float_products_with_tails_bias_and_residual(rows, k, n_out):
    """The project's AMX GEMM (model/csrc/amx.cpp): exact fp32 sums of the bf16 products, for row counts and
    widths off the 32 x 32 tile grid, with and without bias, with an fp32 or bf16 addend, fp32 or bf16 out."""
    g = torch.Generator().manual_seed(rows + k + n_out)
    x = torch.randn(1, rows, k, generator=g).bfloat16()
    w = torch.randn(n_out, k, generator=g)
    b = torch.randn(n_out, generator=g)
    tiles = ext.amx_pack(w)
    ref = x.float() @ w.bfloat16().float().T  # the products of what the tiles hold
    scale = ref.abs().max().item()
    assert (ext.amx_linear(x, tiles, n_out, None, None, False) - ref).abs().max().item() < 1e-5 * scale
    for add in (torch.randn(1, rows, n_out, generator=g), torch.randn(1, rows, n_out, generator=g).bfloat16()):
        y = ext.amx_linear(x, tiles, n_out, b, add, False)
        assert y.dtype == torch.float32 and y.shape == (1, rows, n_out)
        assert (y - (ref + b + add.float())).abs().max().item() < 1e-5 * scale + 1e-5
    low = ext.amx_linear(x, tiles, n_out, b, None, True)
    assert low.dtype == torch.bfloat16
    # A bf16 bias (a bf16 layer's own) is read as it is, no conversion.
    b16 = b.bfloat16()
    assert torch.equal(ext.amx_linear(x, tiles, n_out, b16, None, False),
                       ext.amx_linear(x, tiles, n_out, b16.float(), None, False))
    assert torch.allclose(low.float(), ref + b, atol=1e-2 * scale, rtol=1e-2)
    with pytest.raises(RuntimeError, match="K must be"):
        ext.amx_pack(torch.randn(8, 33))
    # The softmax epilogue: rows of x Wᵀ + b over their first n columns, zeros after, left unnormalized
    # (bf16 exponentials and each row's 1 / sum, which the consumer applies as its row_scale).
    n = max(1, n_out - 7)
    e, inv = ext.amx_linear_softmax(x, tiles, n_out, b, torch.tensor([n]))
    assert e.dtype == torch.bfloat16 and inv.shape == (1, rows)
    want = torch.zeros_like(ref)
    want[..., :n] = torch.softmax(ref[..., :n] + b[:n], dim=-1)
    assert torch.allclose(e.float() * inv[..., None], want, atol=1e-6, rtol=8e-3)
    assert torch.allclose(inv, 1 / e.float().sum(-1), rtol=1e-5)
    scale_of_ref, scale = scale, torch.rand(1, rows, generator=g)
    scaled = ext.amx_linear(x, tiles, n_out, b, None, False, scale)
    assert (scaled - (ref * scale[..., None] + b)).abs().max().item() < 1e-5 * scale_of_ref + 1e-5
    # add_row: a per-row value added to the addend first, the values of that fp32 sum made separately (the
    # order-aware filter's h + b₂), for an fp32 or bf16 addend and either output dtype.
    row = torch.randn(rows, generator=g)
    for add in (torch.randn(1, rows, n_out, generator=g), torch.randn(1, rows, n_out, generator=g).bfloat16()):
        for out_bf16 in (False, True):
            summed = add.float() + row[:, None]
            if add.dtype == torch.bfloat16 and out_bf16:  # a bf16 add of the rounded product: no fp32 sum
                with pytest.raises(RuntimeError, match="needs fp32 out"):
                    ext.amx_linear(x, tiles, n_out, b, add, out_bf16, add_row=row)
                continue
            assert torch.equal(ext.amx_linear(x, tiles, n_out, b, add, out_bf16, add_row=row),
                               ext.amx_linear(x, tiles, n_out, b, summed, out_bf16))
    with pytest.raises(RuntimeError, match="add_row"):
        ext.amx_linear(x, tiles, n_out, b, None, False, add_row=row)


@pytest.mark.isa_min("avx512_bf16")
def test_amx_per_set_operands_packed_on_the_fly():
    """Per-set weights (B, ...) from amx_pack (W = src) and amx_pack_t (W = srcᵀ, K padded with zeros), as the
    order-aware block packs its point features and clusters."""
    g = torch.Generator().manual_seed(5)
    src = torch.randn(2, 45, 70, generator=g).bfloat16()  # (B, R, D)
    w = src[..., :64].contiguous()  # W = src: n_out = 45, K = 64
    x = torch.randn(2, 19, 64, generator=g).bfloat16()
    out = ext.amx_linear(x, ext.amx_pack(w), 45, None, None, False)
    assert torch.allclose(out, x.float() @ w.float().transpose(1, 2), atol=1e-4, rtol=1e-5)
    shared = ext.amx_linear(x[0].contiguous(), ext.amx_pack(w), 45, None, None, False)  # one x for every set
    assert shared.shape == (2, 19, 45)
    assert torch.equal(shared, ext.amx_linear(x[:1].expand(2, -1, -1).contiguous(), ext.amx_pack(w), 45, None,
                                              None, False))
    x_k = torch.randn(2, 19, 64, generator=g).bfloat16()  # K = 64 >= R = 45: rows 45.. of W ᵀ are zero
    out_t = ext.amx_linear(x_k, ext.amx_pack_t(src, 64), 70, None, None, False)
    assert torch.allclose(out_t, x_k[..., :45].float() @ src.float(), atol=1e-4, rtol=1e-5)


def _norm_unit_prologue_case(dtype: torch.dtype):
    """Three padded sets x (203 rows of 128 in ``dtype``) and a trained norm unit: (x, lengths, a weight
    (96, 128), its bias, an fp32 residual, the unit's per-set affine (a, s), its eval-mode (scale, shift),
    and norm_act's bf16 output h), for a GEMM with the unit as its prologue."""
    x, m, lengths = _padded(3, 203, 128, seed=7)
    x = x.to(dtype)
    unit = _trained_bn(NormAct(128)).eval()
    w, b, r = torch.randn(96, 128), torch.randn(96), torch.randn(3, 203, 96)
    with torch.inference_mode():
        (a, s), = fops.norm_affines(x, m, lengths, unit)
        scale, shift = unit.bn.eval_affine()
        h = ext.norm_act(x, lengths, scale, shift, network.CN_EPS, True)
    return x, lengths, w, b, r, (a, s), (scale, shift), h


@pytest.mark.isa_min("avx512_bf16")
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_norm_unit_as_gemm_prologue_gives_the_separate_ops_values(dtype):
    """amx_linear with a norm unit's per-set affine (pre_a, pre_s) stages relu(a x + s) in bf16 exactly as
    norm_act stores it, and fp32 rows exactly as cast rounds them: the same bits as the two ops in a row,
    on padded sets (three sets of x, rows off the 32-row blocks); the same for amx_pack of a per-set operand."""
    x, lengths, w, b, r, (a, s), (scale, shift), h = _norm_unit_prologue_case(dtype)
    tiles = ext.amx_pack(w)
    with torch.inference_mode():
        for add, out_bf16 in ((None, True), (r, False), (r.bfloat16(), True)):
            want = ext.amx_linear(h, tiles, 96, b, add, out_bf16)
            assert torch.equal(ext.amx_linear(x, tiles, 96, b, add, out_bf16, None, a, s), want)
        # A bf16 residual is added to the product rounded to bf16: a separate bf16 add's values.
        r16 = r.bfloat16()
        assert torch.equal(ext.amx_linear(h, tiles, 96, b, r16, True), ext.amx_linear(h, tiles, 96, b) + r16)
        assert torch.equal(ext.amx_linear(x, tiles, 96, b), ext.amx_linear(ext.cast(x, True) if dtype ==
                                                                          torch.float32 else x, tiles, 96, b))
        # The unit's affine made inside the GEMM call (amx_norm_linear): the two calls' values, from x's own
        # moments or given ones, with the output's moments too.
        moments = list(ext.masked_moments(x, lengths))
        for add, out_bf16 in ((None, True), (r, False)):
            want = ext.amx_linear(x, tiles, 96, b, add, out_bf16, None, a, s)
            for given in ([], moments):
                got = ext.amx_norm_linear(x, tiles, 96, b, add, out_bf16, lengths, scale, shift, network.CN_EPS,
                                          given, False)
                assert len(got) == 1 and torch.equal(got[0], want)
            both = ext.amx_norm_linear(x, tiles, 96, b, add, out_bf16, lengths, scale, shift, network.CN_EPS, [],
                                       True)
            for g_, w_ in zip(both, ext.amx_linear_moments(x, tiles, 96, b, add, out_bf16, a, s, lengths), strict=True):
                assert torch.equal(g_, w_)
        # The same unit applied while a per-set operand is packed (DiffPool's W = h): the same tiles.
        assert torch.equal(ext.amx_pack(x, a, s), ext.amx_pack(h))
        assert torch.equal(ext.amx_pack(x), ext.amx_pack(x.bfloat16()))
    with pytest.raises(RuntimeError, match="one K-vector per set"):
        ext.amx_linear(x, tiles, 96, b, None, True, None, a[:2], s[:2])


@pytest.mark.isa_min("avx512_bf16")
def test_gemm_epilogue_moments_match_the_moments_of_its_output():
    """amx_linear_moments: the output of amx_linear, and per-set mean and variance over each set's valid rows
    of what it stored (bf16 or fp32, with a residual), as masked_moments reads them back; the norm unit then
    takes the same affine from them as from its input."""
    x, m, lengths = _padded(3, 203, 128, seed=9)
    tiles, b, r = ext.amx_pack(torch.randn(96, 128)), torch.randn(96), torch.randn(3, 203, 96)
    unit = _trained_bn(NormAct(96)).eval()
    with torch.inference_mode():
        for add, out_bf16 in ((None, True), (r, False), (r.bfloat16(), True)):
            y, mean, var = ext.amx_linear_moments(x, tiles, 96, b, add, out_bf16, None, None, lengths)
            assert torch.equal(y, ext.amx_linear(x, tiles, 96, b, add, out_bf16))
            want_mean, want_var = ext.masked_moments(y, lengths)
            # fp32 partials per 32-row block against double chunks: ~1e-6 apart where a mean is near 0
            assert torch.allclose(mean, want_mean, atol=1e-5, rtol=1e-5)
            assert torch.allclose(var, want_var, atol=1e-6, rtol=1e-5)
            for got, want in zip(fops.norm_affines(y, m, lengths, unit, moments=[mean, var])[0],
                                 fops.norm_affines(y, m, lengths, unit)[0], strict=True):
                assert torch.allclose(got, want, atol=1e-5, rtol=1e-4)
        # Without lengths every row of every set counts.
        full = torch.full((3,), 203, dtype=torch.int64)
        for got, want in zip(ext.amx_linear_moments(x, tiles, 96, b, None, True, None, None),
                             ext.amx_linear_moments(x, tiles, 96, b, None, True, None, None, full), strict=True):
            assert torch.equal(got, want)


def needs_int8(test):
    """Runs ``test`` at the bf16 GEMMs' ISA levels, where this CPU has the int8 ones too (AVX512_VNNI)."""
    test = pytest.mark.isa_min("avx512_bf16")(test)
    return pytest.mark.skipif(int8_gemm_ext() is None, reason="the int8 GEMMs need AVX512_VNNI and AVX512_BF16")(test)


def _quantized(t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The int8 twin's quantization (model/csrc/amx.cpp) in torch: each row's integers round(v · 127/m), m its
    largest |v| (0 for a zero row), and its scale m / 127, all in fp32."""
    m = t.abs().amax(-1, keepdim=True)
    inv = torch.where(m > 0, torch.full_like(m, 127) / m, torch.zeros_like(m))  # (127 / m is 127 · (1 / m))
    return torch.round(t * inv), (m / 127)[..., 0]


def _int8_products(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """x Wᵀ as the int8 GEMM makes it from the bf16 values x holds and the weight w: exact integer sums,
    times the row and column scales (their product first), in fp32."""
    qx, sx = _quantized(x.float())
    qw, sw = _quantized(w.float())
    sums = (qx.double() @ qw.double().T).float()  # integers below 2^24: exact
    return sums * (sw * sx[..., None])


@needs_int8
@pytest.mark.parametrize("rows,k,n_out", [(1, 32, 32), (37, 128, 1), (64, 128, 128), (203, 384, 128),
                                          (2000, 128, 500), (45, 256, 40)])
def test_int8_linear_is_its_quantized_twin_with_tails_bias_and_every_epilogue(rows, k, n_out):
    """The int8 GEMM (i8_pack'ed weights, rows quantized as they are staged): the bits of the quantized
    products in fp32, for row counts and widths off the 32 x 32 grid; the bf16 GEMM's epilogues on them."""
    g = torch.Generator().manual_seed(rows + k + n_out)
    x = torch.randn(1, rows, k, generator=g).bfloat16()
    x[0, 0] = 0  # a zero row: scale 0, the bias alone
    w, b = torch.randn(n_out, k, generator=g), torch.randn(n_out, generator=g)
    q = ext.i8_pack(w)
    ref = _int8_products(x, w)
    assert torch.equal(ext.amx_linear(x, q, n_out, None, None, False), ref)
    assert torch.equal(ext.amx_linear(x, q, n_out, b, None, False), ref + b)
    assert torch.equal(ext.amx_linear(x, q, n_out, b, None, True), (ref + b).bfloat16())
    # Close to the float products: ~1 % of their scale at these sizes.
    exact = x.float() @ w.T
    assert (ref - exact).norm() <= 0.02 * exact.norm()
    # fp32 rows are staged as their bf16 values, as the bf16 GEMM stages them.
    xf = torch.randn(1, rows, k, generator=g)
    assert torch.equal(ext.amx_linear(xf, q, n_out, b, None, False), ext.amx_linear(ext.cast(xf, True), q, n_out, b,
                                                                                   None, False))
    for add in (torch.randn(1, rows, n_out, generator=g), torch.randn(1, rows, n_out, generator=g).bfloat16()):
        assert torch.equal(ext.amx_linear(x, q, n_out, b, add, False), ref + b + add.float())
    scale = torch.rand(1, rows, generator=g)
    assert torch.equal(ext.amx_linear(x, q, n_out, b, None, False, scale), ref * scale[..., None] + b)
    n = max(1, n_out - 7)
    e, inv = ext.amx_linear_softmax(x, q, n_out, b, torch.tensor([n]))
    want = torch.zeros_like(ref)
    want[..., :n] = torch.softmax(ref[..., :n] + b[:n], dim=-1)
    assert torch.allclose(e.float() * inv[..., None], want, atol=1e-6, rtol=8e-3)
    y, mean, var = ext.amx_linear_moments(x, q, n_out, b, None, False, None, None)
    assert torch.equal(y, ref + b)
    assert torch.allclose(mean[0, 0], y[0].mean(0), atol=1e-5, rtol=1e-5)
    assert torch.allclose(var[0, 0], y[0].var(0, unbiased=False), atol=1e-5, rtol=1e-4)


@needs_int8
def test_int8_linear_keeps_nan_rows_and_refuses_foreign_operands():
    x = torch.randn(1, 40, 64).bfloat16()
    x[0, 3, 5], x[0, 7, 1] = float("nan"), float("inf")
    w = torch.randn(16, 64)
    y = ext.amx_linear(x, ext.i8_pack(w), 16, None, None, False)
    bad = torch.zeros(40, dtype=torch.bool)
    bad[[3, 7]] = True
    assert y[0, bad].isnan().all() and torch.isfinite(y[0, ~bad]).all()
    with pytest.raises(RuntimeError, match="K must be"):
        ext.i8_pack(torch.randn(8, 33))
    with pytest.raises(RuntimeError, match="at most 1024"):
        ext.i8_pack(torch.randn(8, 1056))
    with pytest.raises(RuntimeError, match="must be finite"):
        ext.i8_pack(torch.full((8, 32), float("nan")))
    with pytest.raises(RuntimeError, match="must come from i8_pack"):
        ext.amx_linear(x, torch.zeros(1, 18, 16, 4, dtype=torch.int8), 16, None, None, False)


@needs_int8
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_int8_norm_unit_prologue_gives_the_separate_ops_values(dtype):
    """With int8 weights too, relu(a x + s) staged inside the GEMM (amx_linear's pre_a, pre_s and
    amx_norm_linear) gives the bits of norm_act's bf16 output fed to the same GEMM."""
    x, lengths, w, b, r, (a, s), (scale, shift), h = _norm_unit_prologue_case(dtype)
    q = ext.i8_pack(w)
    with torch.inference_mode():
        for add, out_bf16 in ((None, True), (r, False)):
            want = ext.amx_linear(h, q, 96, b, add, out_bf16)
            assert torch.equal(ext.amx_linear(x, q, 96, b, add, out_bf16, None, a, s), want)
            got = ext.amx_norm_linear(x, q, 96, b, add, out_bf16, lengths, scale, shift, network.CN_EPS, [], False)
            assert torch.equal(got[0], want)


@needs_int8
def test_int8_gemms_pack_every_layer_but_the_scorers_and_predictors():
    """use_int8_gemms: each layer's weights packed to int8 (their own cache slots), but the CSLB scorer,
    whose scores are sorted, and the inlier predictor; the packed GEMM is the int8 kernel's."""
    torch.manual_seed(0)
    model = CorrMamba()
    network.set_compute_dtype(model, torch.bfloat16)
    model.eval().requires_grad_(False)
    gemm.use_int8_gemms(model)
    layer = model.layers[0]
    for lin, int8 in ((layer.camf.mamba.in_proj, True), (layer.pre[0].l1, True), (layer.cslb.l1, False),
                      (layer.cslb.l2, False), (layer.predictor, False)):
        w = gemm.packed(lin)
        assert (w.tiles.dtype == torch.int8) == int8
        assert set(lin.__dict__["_packed"]) == {"weight:int8" if int8 else "weight"}
    lin = layer.camf.mamba.in_proj
    x = torch.randn(1, 70, lin.in_features).bfloat16()
    with torch.inference_mode():
        assert torch.equal(gemm.linear(lin, x), ext.amx_linear(x, ext.i8_pack(lin.weight), lin.out_features,
                                                               lin.bias, None, True))
    pu, _ = gemm.unpool_weights(layer.oa)
    assert pu.tiles.dtype == torch.int8


@pytest.mark.parametrize("n", [1, 7, 2000, 8192])
def test_radix_sort_gives_torch_stable_descending_order(n):
    """The CSLB order: ties in index order, -0 equal to 0, NaN first, infinities, padded keys of -1."""
    g = torch.Generator().manual_seed(n)
    k = torch.rand(3, n, generator=g)
    k[0, ::3] = 0.5
    k[1, : n // 2] = -1.0
    k[2, ::5], k[2, 1::7] = -0.0, 0.0
    if n > 4:
        k[2, 2], k[1, 3], k[1, 4] = float("nan"), float("inf"), -float("inf")
    assert torch.equal(ext.sort_desc(k), torch.sort(k, dim=1, descending=True, stable=True).indices)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_cslb_order_matches_the_torch_twin(dtype):
    """CSLB's scores (sigmoid) and order in one call: torch's sigmoid to ~2e-7, and the order torch's stable
    sort gives those scores with padded points keyed -1 (last, in index order); tied scores in index order."""
    g = torch.Generator().manual_seed(1)
    s = (torch.randn(3, 300, 1, generator=g) * 4).to(dtype)
    s[0, ::4] = 0.25  # ties
    lengths = torch.tensor([300, 120, 7])
    order, scores = ext.cslb_order(s, lengths)
    want = torch.sigmoid(s.float())[..., 0]
    assert scores.dtype == torch.float32 and (scores - want).abs().max() < 3e-7
    valid = torch.arange(300)[None] < lengths[:, None]
    key = torch.where(valid, scores, torch.full_like(scores, -1.0))
    assert torch.equal(order, torch.sort(key, dim=1, descending=True, stable=True).indices)
    alone, _ = ext.cslb_order(s[:1].contiguous(), None)
    assert torch.equal(alone, order[:1])


def test_fast_forward_of_an_input_that_needs_a_gradient_back_propagates():
    """A frozen bf16 network on an input that requires a gradient runs the plain network (the fast paths have
    no backward) and back-propagates into the input."""
    torch.manual_seed(1)
    model = CorrMamba(network.CorrMambaConfig(layers=1, clusters=50)).eval().requires_grad_(False)
    network.set_compute_dtype(model, torch.bfloat16)
    x = (torch.rand(1, 50, 4) - 0.5).requires_grad_(True)
    FastCorrMamba(model)(x)["logits"][-1].float().sum().backward()
    assert x.grad is not None and x.grad.shape == x.shape


def test_residual_add_takes_permuted_branch_rows():
    """add_residual with b_rows: x + take_rows(y·scale, rows), the CAMF output taken back to input order while
    it is added; the same bits as the gather, then the add."""
    g = torch.Generator().manual_seed(8)
    x, y = torch.randn(2, 300, 128, generator=g), torch.randn(2, 300, 128, generator=g).bfloat16()
    w = torch.rand(2, 1, 128, generator=g)
    rows = torch.stack([torch.randperm(300, generator=g) for _ in range(2)])
    with torch.inference_mode():
        want = ext.add_residual(x, network.take_rows(y, rows), None, w)
        assert torch.equal(fops.residual_add(x, y, scale=w, rows=rows), want)
    with pytest.raises(RuntimeError, match="out of range"):
        ext.add_residual(x, y, None, w, rows + 300)


def test_take_rows_matches_index_select():
    """The row gather of the CSLB order and its inverse, for fp32, bf16 and int64 rows, batched."""
    g = torch.Generator().manual_seed(3)
    idx = torch.stack([torch.randperm(300, generator=g), torch.randint(0, 300, (300,), generator=g)])
    for x in (torch.randn(2, 300, 128, generator=g), torch.randn(2, 300, 40).bfloat16(),
              torch.randint(0, 300, (2, 300, 9), generator=g)):
        with torch.inference_mode():
            got = fops.take_rows(x, idx)
        assert torch.equal(got, torch.stack([x[0, idx[0]], x[1, idx[1]]]))
    with pytest.raises(RuntimeError, match="out of range"):
        ext.take_rows(x, idx + 300)


def test_linear_with_a_residual_adds_it_in_fp32():
    """Linear(x, residual=r) = r + Linear(x), fp32 out, on every path (fused AMX epilogue, plain)."""
    torch.manual_seed(0)
    lin = network.Linear(128, 96).to(torch.bfloat16).requires_grad_(False)
    x, r = torch.randn(2, 150, 128).bfloat16(), torch.randn(2, 150, 96)
    with torch.inference_mode():
        out = gemm.linear(lin, x, residual=r)
        ref = r + lin(x).float()
    assert out.dtype == torch.float32
    assert torch.allclose(out, ref, atol=0.05, rtol=1e-2)  # the plain twin rounds the branch to bf16 first


@pytest.mark.parametrize("k,n_out,bias", [(8, 256, False), (256, 40, False), (9, 128, True), (3, 5, True),
                                          (17, 64, True)])
def test_skinny_fp32_linear_matches_plain_on_strided_rows(k, n_out, bias):
    """Δ's projections and the embedding: the extension's fp32 GEMM, on a column slice as Δ's input is, with
    row counts off the 4-row blocks, against F.linear (the plain twin)."""
    torch.manual_seed(0)
    lin = network.Linear(k, n_out, bias=bias).requires_grad_(False)
    assert isinstance(gemm.packed(lin), gemm.F32Weight)
    for rows in (1, 7, 301):
        x = torch.randn(2, rows, k + 5)[..., 2 : 2 + k]
        with torch.inference_mode():
            out = gemm.linear(lin, x)
            ref = lin(x)
        assert out.shape == ref.shape == (2, rows, n_out)
        assert torch.allclose(out, ref, atol=1e-5, rtol=1e-5)
    with torch.no_grad():
        lin.weight.mul_(2.0)  # the cached Wᵀ follows an in-place update (an optimizer step)
    with torch.inference_mode():
        assert torch.allclose(gemm.linear(lin, x), lin(x), atol=1e-5, rtol=1e-5)


def _f32_operands(b, rows, k, n, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(b, rows, k, generator=g)
    w = torch.randn(n, k, generator=g) / k**0.5
    return x, w, torch.randn(n, generator=g), torch.randn(b, rows, n, generator=g)


@pytest.mark.parametrize("b,rows,k,n", [(1, 1, 128, 128), (2, 47, 37, 20), (3, 301, 128, 500), (1, 2000, 384, 128),
                                        (2, 95, 8, 256), (1, 130, 256, 1), (2, 61, 600, 40)])
def test_fp32_gemm_fuses_norm_prologue_bias_residual_and_moments(b, rows, k, n):
    """linear_f32 = residual + relu(x a + s)·Wᵀ + bias, with the per-set moments of what it stores over each
    set's valid rows, against the separate torch ops, at row counts off its 6-row blocks and 48-row tiles,
    output widths off its 16-lane strips and inner widths past one or two of its passes over K."""
    x, w, bias, res = _f32_operands(b, rows, k, n)
    g = torch.Generator().manual_seed(1)
    a, s = torch.rand(b, k, generator=g) + 0.5, torch.randn(b, k, generator=g)
    lengths = torch.tensor([max(1, rows - 13 * i) for i in range(b)])
    y, mean, var = ext.linear_f32(x, gemm.padded_t(w), n, bias, res, a, s, True, lengths)
    ref = res + torch.relu(x * a[:, None] + s[:, None]) @ w.t() + bias
    torch.testing.assert_close(y, ref, atol=1e-4, rtol=1e-5)
    want_mean, want_var = ext.masked_moments(y, lengths)
    torch.testing.assert_close(mean, want_mean, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(var, want_var, atol=1e-5, rtol=1e-5)
    (plain_y,) = ext.linear_f32(x[0, :, :k], gemm.padded_t(w), n)
    torch.testing.assert_close(plain_y, x[0] @ w.t(), atol=1e-4, rtol=1e-5)


def test_fp32_gemm_does_not_depend_on_threads_or_padding():
    """A set's outputs and moments are the same bits alone or padded into a batch, on one thread or two, and
    with or without moments (whose tiles are fixed; without them the rows are cut by the thread count)."""
    x, w, bias, res = _f32_operands(2, 1000, 128, 128)
    wt, lengths = gemm.padded_t(w), torch.tensor([1000, 611])
    prev = ext.set_threads(2)
    try:
        got = ext.linear_f32(x, wt, 128, bias, res, None, None, True, lengths)
        ext.set_threads(1)
        one = ext.linear_f32(x, wt, 128, bias, res, None, None, True, lengths)
    finally:
        ext.set_threads(prev)
    alone = ext.linear_f32(x[1:, :611].contiguous(), wt, 128, bias, res[1:, :611].contiguous(), None, None, True)
    for g, o in zip(got, one, strict=True):
        assert torch.equal(g, o)
    assert torch.equal(got[0][1, :611], alone[0][0])
    assert torch.equal(got[1][1], alone[1][0]) and torch.equal(got[2][1], alone[2][0])
    # Without moments the rows are cut to even out over the threads: the outputs are the same bits.
    for rows in (500, 64, 7):
        xs, rs = x[:1, :rows].contiguous(), res[:1, :rows].contiguous()
        with_moments = ext.linear_f32(xs, wt, 128, bias, rs, None, None, True)[0]
        for threads in (1, 2):
            prev = ext.set_threads(threads)
            try:
                assert torch.equal(ext.linear_f32(xs, wt, 128, bias, rs)[0], with_moments)
            finally:
                ext.set_threads(prev)


def test_fp32_gemm_takes_per_set_weights_and_a_shared_input():
    """The order-aware block's products: per-set W (B, K, np) with x (B, M, K) or one x (M, K) for all sets."""
    g = torch.Generator().manual_seed(0)
    st, f = torch.rand(2, 50, 77, generator=g), torch.randn(2, 77, 32, generator=g)
    (y,) = ext.linear_f32(st, f, 32)
    torch.testing.assert_close(y, torch.bmm(st, f), atol=1e-5, rtol=1e-5)
    wp, h = torch.randn(50, 32, generator=g), torch.randn(2, 77, 32, generator=g)
    ht = torch.zeros(2, 32, 80)
    ht[:, :, :77] = h.transpose(1, 2)
    (y,) = ext.linear_f32(wp, ht, 77)
    assert y.shape == (2, 50, 77)
    torch.testing.assert_close(y, wp @ h.transpose(1, 2), atol=1e-5, rtol=1e-5)
    # The cluster mix: h + W₂ g + b₂ with a bias per output row (W₂ shared, g per set).
    w2, g2, h2, b2 = (torch.randn(50, 50, generator=g), torch.randn(2, 50, 32, generator=g),
                      torch.randn(2, 50, 32, generator=g), torch.randn(50, generator=g))
    (y,) = ext.linear_f32(w2, g2, 32, None, h2, row_bias=b2)
    torch.testing.assert_close(y, h2 + torch.baddbmm(b2[:, None], w2.expand(2, -1, -1), g2), atol=1e-5, rtol=1e-5)
    with pytest.raises(RuntimeError, match="row_bias must be"):
        ext.linear_f32(w2, g2, 32, row_bias=b2[:49])
    with pytest.raises(RuntimeError, match="x must be"):
        ext.linear_f32(st[:1], f, 32)


def test_fp32_gemm_softmax_epilogue_is_the_separate_softmax():
    """The order-aware block's maps with their softmax made in the GEMM: torch's softmax of the logits, over
    each set's first softmax_lengths[b] columns (DiffPool, per-set weights) or all of them (DiffUnpool, with
    the norm prologue), across several row tiles and a partial last strip."""
    g = torch.Generator().manual_seed(3)
    wp, ht = torch.randn(130, 32, generator=g), torch.randn(2, 32, 80, generator=g)
    ht[:, :, 77:] = 0
    cols = torch.tensor([77, 40])
    (y,) = ext.linear_f32(wp, ht, 77, softmax=True, softmax_lengths=cols)
    ref = torch.softmax((wp @ ht[:, :, :77]).masked_fill(torch.arange(77) >= cols[:, None, None], float("-inf")), -1)
    torch.testing.assert_close(y, ref, atol=1e-6, rtol=1e-5)
    assert torch.all(y[1, :, 40:] == 0)
    (y0,) = ext.linear_f32(wp, ht, 77, softmax=True, softmax_lengths=torch.tensor([77, 0]))
    assert torch.equal(y0[0], y[0]) and torch.all(y0[1] == 0)  # an empty set's map: all zeros
    x, w, bias, _ = _f32_operands(2, 130, 64, 500)
    a, s = torch.rand(2, 64, generator=g) + 0.5, torch.randn(2, 64, generator=g)
    wt = gemm.padded_t(w)
    (y,) = ext.linear_f32(x, wt, 500, bias, None, a, s, softmax=True)
    (logits,) = ext.linear_f32(x, wt, 500, bias, None, a, s)
    torch.testing.assert_close(y, torch.softmax(logits, -1), atol=1e-6, rtol=1e-5)
    with pytest.raises(RuntimeError, match="softmax and moments"):
        ext.linear_f32(x, wt, 500, moments=True, softmax=True)
    with pytest.raises(RuntimeError, match="softmax_lengths needs softmax"):
        ext.linear_f32(wp, ht, 77, softmax_lengths=cols)
    for empty in (x[:, :0], x[:0]):  # checked before the empty case returns
        with pytest.raises(RuntimeError, match="softmax and moments"):
            ext.linear_f32(empty.contiguous(), wt, 500, moments=True, softmax=True)


def test_fp32_layers_run_the_extension_gemm():
    """The fp32 GEMMs of a fast inference forward are linear_f32's: torch runs only the channel gate's two
    one-row products per layer; the network's outputs match the plain network's (BLAS) with the same
    choices."""
    torch.manual_seed(0)
    model = _trained_bn(CorrMamba()).requires_grad_(False)  # built outside inference mode, as a Predictor's
    x, side = torch.rand(2, 150, 4) - 0.5, torch.zeros(2, 150, 3)
    mask = torch.ones(2, 150, dtype=torch.bool)
    mask[1, 90:] = False
    trace = DecisionTrace()
    with torch.inference_mode(), torch.profiler.profile() as prof:
        out = FastCorrMamba(model)(x, side, mask, trace=trace)["logits"][-1]
    calls = {e.key: e.count for e in prof.key_averages()}
    layers = len(model.layers)
    assert calls.get("aten::mm", 0) == calls.get("aten::bmm", 0) == 0
    assert calls.get("aten::addmm", 0) == 2 * layers and calls.get("aten::baddbmm", 0) == 0
    with torch.inference_mode():
        ref = model(x, side, mask, trace=DecisionTrace(trace.recorded))["logits"][-1]
    assert torch.allclose(out[0], ref[0], atol=1e-4, rtol=1e-4)
    assert torch.allclose(out[1, :90], ref[1, :90], atol=1e-4, rtol=1e-4)


def test_frozen_network_gives_the_checked_outputs():
    """``freeze`` (what a Predictor does) only skips the version checks of what is derived from the weights:
    the cached packed weights and norm affines are the ones the checked path uses."""
    torch.manual_seed(0)
    model = _trained_bn(CorrMamba())  # built outside inference mode, as a Predictor's: its caches are used
    if gemm.bf16_gemm_ext() is not None:
        network.set_compute_dtype(model, torch.bfloat16)
    run = FastCorrMamba(model)
    x, side = torch.rand(2, 150, 4) - 0.5, torch.zeros(2, 150, 3)
    mask = torch.ones(2, 150, dtype=torch.bool)
    mask[1, 90:] = False
    with torch.inference_mode():
        checked = run(x, side, mask)["logits"][-1]
        freeze(model)
        assert all(m.__dict__.get("_frozen") for m in model.modules())
        for _ in range(2):  # the first run may build caches, the second reads them unchecked
            assert torch.equal(run(x, side, mask)["logits"][-1], checked)
    assert any("weight" in m.__dict__.get("_packed", {}) for m in model.modules())
    assert any("affine" in m.__dict__.get("_packed", {}) for m in model.modules())
    # Its submodules and tensors are plain attributes (no Module.__getattr__), and an assignment replaces them.
    lin = model.layers[0].embed
    assert model.__dict__["layers"] is model.layers and lin.__dict__["weight"] is lin._parameters["weight"]
    lin.bias = torch.nn.Parameter(torch.zeros_like(lin.bias))
    assert lin.bias is lin._parameters["bias"]


def test_bf16_masked_mean_by_the_fused_moments_rounds_as_torch():
    """CAMF's pooled mean of a bf16 map comes from the fused moments in fp32; rounded to bf16 (as the GEMM
    after it stages it) it is torch's bf16 mean, on full and padded sets."""
    x, m, lengths = _padded(3, 203, 128, seed=4)
    x = x.bfloat16()
    with torch.inference_mode():
        got = fops.masked_mean(x, m, lengths)
        assert got.dtype == torch.float32 and got.shape == (3, 1, 128)
        want = (x.float() * m).sum(1, keepdim=True) / m.sum(1, keepdim=True)
        assert torch.allclose(got, want, rtol=1e-5, atol=1e-6)
        assert torch.equal(fops.masked_mean(x, m), got)  # lengths from the mask
        full = x[:, :64].contiguous()
        assert torch.equal(fops.masked_mean(full, None).bfloat16(), full.mean(1, keepdim=True))


@pytest.mark.isa_min("avx512_bf16")
def test_packed_lgpl_and_fuse_gemms_match_plain():
    torch.manual_seed(0)  # parameters made outside inference mode: inference tensors are never packed
    model = _trained_bn(CorrMamba(network.CorrMambaConfig(layers=1, clusters=50))).requires_grad_(False)
    network.set_compute_dtype(model, torch.bfloat16)
    lg, oa = model.layers[0].lgpl, model.layers[0].oa
    f, m, lengths = _padded(n=120)
    valid = m[..., 0] > 0
    nbr = torch.randint(0, 37, (3, 120, 9))
    with torch.inference_mode():
        grouped = fast.lgpl_group(lg, f, nbr)
        ref = lg(f, grouped, m)
        out = fast.lgpl(lg, f, grouped, m, lengths)
        ref_oa = oa(f, m)
        out_oa, _ = fast.order_aware(oa, f, m, lengths, None)
    assert torch.allclose(out.float()[valid], ref.float()[valid], atol=0.05, rtol=0.02)
    assert {"anchor", "diff"} <= set(lg.__dict__["_packed"])
    assert torch.allclose(out_oa.float()[valid], ref_oa.float()[valid], atol=0.1, rtol=0.02)
    assert {"fuse_up", "fuse_f"} <= set(oa.__dict__["_packed"])


@pytest.mark.isa_min("avx512_bf16")  # the fused channel gate runs on the bf16 GEMMs
def test_channel_gate_matches_plain():
    torch.manual_seed(0)
    model = _trained_bn(CorrMamba(network.CorrMambaConfig(layers=1, clusters=50))).requires_grad_(False)
    network.set_compute_dtype(model, torch.bfloat16)
    camf = model.layers[0].camf
    pooled = torch.randn(3, 1, 128) * 0.5
    pooled[1] = -pooled[0]  # the ReLU both ways
    with torch.inference_mode():
        out = fast.channel_gate(camf, pooled)
        ref = camf.gate(pooled).float()
    assert out.dtype == torch.float32 and out.shape == ref.shape == (3, 1, 128)
    assert (out - ref).abs().max() < 4e-3  # both round att1's output to bf16; the plain one its sigmoid too


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_norm_act_training_fused_gradients_match_plain_autograd(dtype, monkeypatch):
    """The fused training forward/backward of the norm unit against autograd of its plain twin: outputs,
    dx (padded rows included), dγ, dβ and the running statistics."""
    calls = {"n": 0}
    apply = fast_training._NormActTrain.apply

    def counted(*args):
        calls["n"] += 1
        return apply(*args)

    monkeypatch.setattr(fast_training._NormActTrain, "apply", counted)
    g = torch.Generator().manual_seed(1)
    x0, m, lengths = _padded(b=3, n=300, c=48)
    x0 = x0.to(dtype)
    gy = torch.randn(3, 300, 48, generator=g)
    results = []
    for use_plain in (True, False):
        unit = _trained_bn(NormAct(48)).train()
        x = x0.clone().requires_grad_(True)
        y = unit(x, m) if use_plain else prepare_training(unit)(x, m)
        (y * gy).sum().backward()
        results.append((y.detach(), x.grad.float(), unit.bn.weight.grad, unit.bn.bias.grad,
                        unit.bn.running_var.clone(), unit.bn.running_mean.clone()))
    assert calls["n"] == 1, "the fused training path did not run"
    ref, got = results
    tol = {"atol": 2e-4, "rtol": 1e-3} if dtype == torch.float32 else {"atol": 2e-3, "rtol": 1e-2}
    assert torch.allclose(got[0], ref[0], **tol)
    for a, b in zip(got[1:], ref[1:], strict=True):
        assert torch.allclose(a, b, **tol), (a - b).abs().max()
    assert ref[1][m[..., 0] == 0].abs().sum() > 0, "padded rows should carry the direct gradient"


def test_training_step_fused_matches_plain(plain):
    """One whole training forward + backward with the fused norm units equals the plain twins' gradients."""
    torch.manual_seed(0)
    model = prepare_training(CorrMamba(network.CorrMambaConfig(layers=2, clusters=50)).train())
    g = torch.Generator().manual_seed(2)
    x = torch.rand(2, 200, 4, generator=g) - 0.5
    mask = torch.ones(2, 200, dtype=torch.bool)
    mask[1, 150:] = False

    def grads():
        torch.manual_seed(5)  # the same Gumbel noise in both runs
        model.zero_grad(set_to_none=True)
        out = model(x, None, mask)
        sum(lg[mask].square().mean() for lg in out["logits"]).backward()
        return {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}

    ref = plain(grads)
    got = grads()
    assert ref.keys() == got.keys()
    for n in ref:
        assert torch.allclose(got[n], ref[n], atol=1e-4, rtol=1e-3), (n, (got[n] - ref[n]).abs().max())


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_conv_silu_training_gradients_match_plain_autograd(dtype):
    """The fused causal conv + SiLU backward against autograd of the twin, on a strided input (the half of
    the input projection it reads in the network)."""
    torch.manual_seed(0)
    cfg = network.CorrMambaConfig()
    blk = MambaBlock(64, cfg).train()
    g = torch.Generator().manual_seed(4)
    xz0 = (torch.randn(2, 70, 2 * blk.di, generator=g)).to(dtype)
    gy = torch.randn(2, 70, blk.di, generator=g)
    results = []
    for use_plain in (True, False):
        blk.zero_grad(set_to_none=True)
        xz = xz0.clone().requires_grad_(True)

        def run(xz=xz, use_plain=use_plain):
            x = xz[..., : blk.di]
            if use_plain:
                return torch.nn.functional.silu(blk.causal_conv(x.float()))
            return fast_training._ConvSiluTrain.apply(x, blk.conv_w, blk.conv_b)

        y = run()
        (y * gy).sum().backward()
        results.append((y.detach(), xz.grad.float(), blk.conv_w.grad.clone(), blk.conv_b.grad.clone()))
    tol = {"atol": 1e-4, "rtol": 1e-4} if dtype == torch.float32 else {"atol": 1e-3, "rtol": 1e-2}
    for a, b in zip(results[1], results[0], strict=True):
        assert torch.allclose(a, b, **tol), (a - b).abs().max()
    assert results[1][1][..., blk.di :].abs().sum() == 0  # the other half of the projection gets nothing


@pytest.mark.parametrize("threads", [1, 2])
def test_lgpl_grad_q_kernel_equals_its_index_add_twin(threads):
    """The scatter of LGPL's backward against one index_add_ per position: the same sums bit for bit (each
    destination adds its rows in order), with repeated, padded-out and never-used neighbours, any thread count."""
    g = torch.Generator().manual_seed(11)
    B, N, G, P, C = 3, 70, 3, 4, 32
    grouped = torch.randint(0, 20, (B, N, G, P), generator=g)  # rows 20.. of each set receive nothing
    grouped[1, :, :, 0] = 5  # one row takes every anchor's position 0
    gm = torch.randn(B, N, G, C, generator=g) * (torch.rand(B, N, G, 1, generator=g) > 0.3)
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        got = ext.lgpl_edges_grad_q(gm, grouped)
    finally:
        torch.set_num_threads(before)
    want = lgpl_grad_q_ref(gm, grouped)
    assert got.shape == want.shape == (B, N, P * C) and torch.equal(got, want)
    assert got.view(B, N, P, C)[:, 20:].abs().sum() == 0
    with pytest.raises(RuntimeError, match="out of range"):
        ext.lgpl_edges_grad_q(gm, grouped + N)


def test_lgpl_training_gradients_match_plain_autograd(plain):
    """LGPL in training mode, fused edges (one GEMM, kernel forward and backward) against autograd of
    the twin (a GEMM and a gather per position): output and every gradient. fp32: equal. bf16 autocast:
    the twin rounds after each bf16 subtraction and the kernel once, so a few ReLU gates flip; the fused
    result must be at least as close to fp32 as the twin's."""
    torch.manual_seed(0)
    lg = prepare_training(LGPL(32, 9, 3).train())
    g = torch.Generator().manual_seed(6)
    f0 = torch.randn(2, 90, 32, generator=g)
    nbr = torch.randint(0, 60, (2, 90, 9), generator=g)
    grouped = lg.group(f0, nbr)
    m = torch.ones(2, 90, 1)
    m[1, 60:] = 0
    gy = torch.randn(2, 90, 32, generator=g)

    def run(use_plain: bool, bf16: bool) -> list[torch.Tensor]:
        lg.zero_grad(set_to_none=True)
        f = f0.clone().requires_grad_(True)

        def fwd():
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                return lg(f, grouped, m)

        y = plain(fwd) if use_plain else fwd()
        (y.float() * gy).sum().backward()
        return [y.detach().float(), f.grad] + [p.grad.clone() for p in lg.parameters()]

    ref = run(True, False)
    for a, b in zip(run(False, False), ref, strict=True):
        assert torch.allclose(a, b, atol=1e-4, rtol=1e-4), (a - b).abs().max()
    rel = lambda a, b: ((a - b).norm() / b.norm()).item()  # noqa: E731
    for fused, twin, exact in zip(run(False, True), run(True, True), ref, strict=True):
        assert rel(fused, exact) <= 1.5 * rel(twin, exact) + 1e-3, (rel(fused, exact), rel(twin, exact))


@pytest.mark.isa_min("avx512_bf16")
@pytest.mark.parametrize("rows,o,i", [(1, 3, 5), (37, 40, 256), (1025, 128, 384), (1200, 500, 128)])
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_amx_weight_gradient_matches_float_products_and_ignores_threads(rows, o, i, dtype):
    """gyᵀ x on the tiles is the exact sum of the bf16-rounded products (fp32 accumulation: ~1e-6), its bias
    sums are the column sums of gy as given, and the row chunks fix the summation order, so one thread and
    two give the same bits. Shapes off every tile and chunk size."""
    g = torch.Generator().manual_seed(rows)
    gy = torch.randn(rows, o, generator=g).to(dtype)
    x = torch.randn(rows, i, generator=g).to(dtype)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = ext.amx_grad_weight(gy, x)
        torch.set_num_threads(2)
        two = ext.amx_grad_weight(gy, x)
    finally:
        torch.set_num_threads(threads)
    gw, gb = two
    ref = gy.bfloat16().double().t() @ x.bfloat16().double()
    assert gw.shape == (o, i) and gb.shape == (o,)
    assert (gw.double() - ref).abs().max() <= 1e-5 * ref.abs().max() + 1e-6
    assert torch.allclose(gb.double(), gy.double().sum(0), atol=1e-4)
    assert torch.equal(one[0], two[0]) and torch.equal(one[1], two[1])


@pytest.mark.isa_min("avx512_bf16")
@pytest.mark.parametrize("n_out,residual,x_grad", [(96, True, True), (500, False, True), (128, False, False)])
def test_amx_training_linear_gradients_match_fp32_autograd(n_out, residual, x_grad):
    """Under bf16 autocast a training linear runs on the tiles (forward, dx, dW, db, the residual's identity
    gradient): bf16 out as autocast's, fp32 with an fp32 residual; values and gradients are fp32 autograd's
    within bf16 rounding. 500 outputs (DiffPool's logits) take oneDNN's GEMM for dx; an input without a
    gradient gets none."""
    torch.manual_seed(0)
    lin = prepare_training(network.Linear(128, n_out))
    x = torch.randn(3, 70, 128, requires_grad=x_grad)
    r = torch.randn(3, 70, n_out, requires_grad=True) if residual else None
    gy = torch.randn(3, 70, n_out)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        y = lin(x, residual=r)
    assert y.dtype == (torch.float32 if residual else torch.bfloat16)
    assert type(y.grad_fn).__name__ == "_AmxLinearTrainBackward"
    y.backward(gy.to(y.dtype))
    leaves = [t for t in (x, lin.weight, lin.bias, r) if t is not None and t.requires_grad]
    got = [t.grad.clone() for t in leaves]
    for t in leaves:
        t.grad = None
    ref_y = torch.nn.functional.linear(x, lin.weight, lin.bias) + (0 if r is None else r)
    ref_y.backward(gy.to(y.dtype).float())
    assert (y.float() - ref_y).abs().max() <= 1e-2 * ref_y.abs().max()
    for a, t in zip(got, leaves, strict=True):
        assert a.dtype == t.dtype
        assert (a - t.grad).abs().max() <= 1e-2 * t.grad.abs().max(), (a - t.grad).abs().max()
    if not x_grad:
        assert x.grad is None


def test_sequence_graph_matches_the_torch_twin():
    """The kNN graph in CSLB's sequence positions from one extension call, against the scatter and gathers
    of the twin, on several sets; indices out of range are refused."""
    g = torch.Generator().manual_seed(3)
    order = torch.stack([torch.randperm(57, generator=g) for _ in range(3)])
    nbr = torch.randint(0, 57, (3, 57, 9), generator=g)
    inv, seq = fops.sequence_graph(order, nbr)
    want_inv, want_seq = network.sequence_graph(order, nbr)
    assert torch.equal(inv, want_inv) and torch.equal(seq, want_seq)
    assert torch.equal(torch.gather(order, 1, inv), torch.arange(57).expand(3, -1))
    with pytest.raises(RuntimeError, match="out of range"):
        ext.sequence_graph(order, nbr + 57)


@pytest.mark.isa_min("avx512_bf16")
def test_amx_linear_refuses_zero_rows():
    """A GEMM without rows is a clear error, not a division by zero that kills the process."""
    w = ext.amx_pack(torch.randn(32, 32).bfloat16())
    with pytest.raises(RuntimeError, match="x has no rows"):
        ext.amx_linear(torch.zeros(1, 0, 32, dtype=torch.bfloat16), w, 32)


def lgpl_grad_q_ref(g: torch.Tensor, grouped: torch.Tensor) -> torch.Tensor:
    """The plain twin of the kernel ``lgpl_edges_grad_q``: dq (B, N, P*C) fp32 from the masked gradient g
    (B, N, G, C), one row-indexed ``index_add_`` per position (rows added in order, as the kernel does)."""
    B, N, G, P = grouped.shape
    C = g.shape[-1]
    flat = grouped + torch.arange(0, B * N, N, device=grouped.device).view(B, 1, 1, 1)
    dq = torch.zeros(B * N, P, C)
    src = g.reshape(B * N * G, C)
    for p in range(P):
        dq[:, p].index_add_(0, flat[..., p].reshape(-1), src, alpha=-1.0)
    return dq.view(B, N, P * C)
