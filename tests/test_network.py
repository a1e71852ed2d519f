"""Properties of the CorrMamba network (docs/model.md)."""

import copy
import math

import pytest
import torch

from model.network import LGPL, CorrMamba, CorrMambaConfig, cancelling_parameters, count_parameters, spatial_knn


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return CorrMamba().eval()


def make_inputs(b=2, n=300, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(b, n, 4, generator=g) - 0.5
    side = torch.stack([torch.rand(b, n, generator=g), (torch.rand(b, n, generator=g) < 0.5).float(),
                        torch.ones(b, n)], -1)
    return x, side


def test_parameter_count_near_paper(model):
    n = count_parameters(model)
    assert 3.0e6 <= n <= 4.2e6, n  # paper: 3.646 M
    assert len(model.layers) == 4


def test_permutation_equivariance(model):
    # In float64: the learned sort makes the network equivariant up to exact score ties, and fp32
    # summation-order noise (~1e-7) can swap near-ties of an untrained scorer.
    m64 = copy.deepcopy(model).double()
    x, side = make_inputs(1, 257)
    x, side = x.double(), side.double()
    perm = torch.randperm(257, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        a = m64(x, side)
        b = m64(x[:, perm], side[:, perm])
    for la, lb in zip(a["logits"], b["logits"], strict=True):
        assert (la[:, perm] - lb).abs().max() < 1e-5
    Ea, Eb = a["essentials"][-1], b["essentials"][-1]
    assert (Ea * torch.sign((Ea * Eb).sum()) - Eb).abs().max() < 1e-4


def test_batch_invariance_padded_vs_alone(model):
    # (Sets with fewer than 8 positively weighted points have an ill-posed 8-point solve: no invariance.)
    sizes = [300, 120, 40]
    x, side = make_inputs(3, 300, seed=2)
    mask = torch.zeros(3, 300, dtype=torch.bool)
    for i, n in enumerate(sizes):
        mask[i, :n] = True
    xp = torch.where(mask[..., None], x, torch.randn_like(x) * 10)
    with torch.no_grad():
        batched = model(xp, side, mask)
        for i, n in enumerate(sizes):
            alone = model(x[i : i + 1, :n], side[i : i + 1, :n])
            for lb, la in zip(batched["logits"], alone["logits"], strict=True):
                scale = max(1.0, float(la.abs().max()))
                assert (lb[i, :n] - la[0]).abs().max() <= 1e-5 * scale
            Eb, Ea = batched["essentials"][-1][i], alone["essentials"][-1][0]
            assert (Eb * torch.sign((Ea * Eb).sum()) - Ea).abs().max() < 1e-4
            # Padded points sort last in the learned sequence.
            assert set(batched["order"][i, :n].tolist()) == set(range(n))


def test_deterministic_in_eval(model):
    x, side = make_inputs(1, 200)
    with torch.no_grad():
        a = model(x, side)["logits"][-1]
        b = model(x, side)["logits"][-1]
    assert torch.equal(a, b)


def test_side_channels_change_the_output(model):
    x, side = make_inputs(1, 200)
    with torch.no_grad():
        a = model(x, side)["logits"][-1]
        b = model(x, None)["logits"][-1]
    assert (a - b).abs().max() > 1e-4


def test_gradients_reach_every_parameter_including_cslb_scorer():
    torch.manual_seed(0)
    m = CorrMamba().train()
    x, side = make_inputs(2, 200)
    mask = torch.ones(2, 200, dtype=torch.bool)
    mask[1, 150:] = False
    out = m(x, side, mask)
    loss = sum(lg[mask].sigmoid().mean() for lg in out["logits"]) + sum(E.pow(2).sum() for E in out["essentials"])
    loss.backward()
    # DiffPool's bias is constant along each row of its softmax over the points: it cancels, so it takes no
    # part in the computation (kept for the checkpoint format) and gets no gradient.
    cancels = cancelling_parameters(m)
    assert len(cancels) == m.config.layers
    assert all(p.grad is None for n, p in m.named_parameters() if n in cancels)
    missing = [n for n, p in m.named_parameters() if n not in cancels and (
        p.grad is None or not torch.isfinite(p.grad).all() or p.grad.abs().sum() == 0)]
    assert not missing, missing
    # The scorer's only path to the loss is the straight-through R (the order itself is discrete).
    assert m.layers[0].cslb.l2.weight.grad.abs().sum() > 0


def test_cslb_r_is_one_in_value():
    torch.manual_seed(0)
    m = CorrMamba().train()
    f = torch.randn(1, 50, 128)
    f_sorted, order, _ = m.layers[0].cslb(f, None)
    assert torch.allclose(f_sorted, f[0, order[0]][None], atol=1e-6)


def test_lgpl_factored_equals_explicit_edges():
    torch.manual_seed(0)
    c, k, g = 16, 9, 3
    lg = LGPL(c, k, g).eval()
    f = torch.randn(1, 40, c)
    x = torch.rand(1, 40, 4)
    nbr = spatial_knn(x, None, k)
    out = lg(f, lg.group(f, nbr), None)
    # Explicit: edges [f_i, f_i − f_j] for neighbours sorted by feature distance, conv 1×(k/g) then 1×g.
    fn = f[0, nbr[0]]  # (N, k, C)
    rank = torch.sort((fn - f[0, :, None]).pow(2).sum(-1), dim=-1, stable=True).indices
    fn = torch.gather(fn, 1, rank[..., None].expand(-1, -1, c)).view(40, g, k // g, c)
    fi = f[0, :, None, None].expand_as(fn)
    W = torch.stack([torch.cat([lg.w_anchor[p], lg.w_diff[p]], 1) for p in range(k // g)])  # (p, C, 2C)
    edges = torch.cat([fi, fi - fn], -1)  # (N, g, p, 2C)
    h = torch.relu(torch.einsum("ngpi,poi->ngo", edges, W) + lg.b1).reshape(40, g * c)
    ref = lg.norm(lg.conv2(h)[None], None)
    assert torch.allclose(out, ref, atol=1e-5)


def test_knn_small_set_repeats_self_and_ignores_padding():
    x = torch.rand(1, 12, 4)
    mask = torch.zeros(1, 12, dtype=torch.bool)
    mask[0, :5] = True
    idx = spatial_knn(x, mask, 9)
    assert idx[0, :5].max() < 5
    alone = spatial_knn(x[:, :5], None, 9)
    assert torch.equal(idx[0, :5], alone[0])


@pytest.mark.parametrize("case", ["n8", "identical", "huge"])
def test_degenerate_inputs_are_finite(model, case):
    if case == "n8":
        x = torch.rand(1, 8, 4)
    elif case == "identical":
        x = torch.full((1, 50, 4), 0.25)
    else:
        x = (torch.rand(1, 64, 4) - 0.5) * 1e6
    with torch.no_grad():
        out = model(x)
    for lg, E in zip(out["logits"], out["essentials"], strict=True):
        assert torch.isfinite(lg).all() and torch.isfinite(E).all()


@pytest.mark.parametrize("seed", [0, 1])
def test_bf16_autocast_close_to_fp32(seed):
    """The shipped weights on a two-view scene (1000 matches, 60 % outliers) under bf16 autocast against fp32.
    bf16 keeps 8 significant bits (unit roundoff 2^-8 = 0.4 %); through four layers of GEMMs and norms the
    logits move by 3-6 % of their norm (measured, seeds 0-5), at most 0.2 % of the inlier decisions flip and the
    essential matrix barely turns (|cos| >= 1 - 2e-7). Bounds: 10 %, 1 % and 1 - 1e-5."""
    import numpy as np

    from model.checkpoint import DEFAULT_WEIGHTS, load_model

    from conftest import two_view_set

    if not DEFAULT_WEIGHTS.exists():
        pytest.skip("no shipped weights")
    model = load_model(DEFAULT_WEIGHTS)[0].eval()
    rng = np.random.default_rng(seed)
    n = 1000
    x, _, _, inlier = two_view_set(rng, n, outliers=0.6)
    side = np.stack([np.where(inlier, rng.uniform(0.2, 0.7, n), rng.uniform(0.7, 1.0, n)),
                     inlier | (rng.random(n) < 0.2), np.ones(n)], -1)
    x, side = torch.from_numpy(x).float()[None], torch.from_numpy(side).float()[None]
    with torch.no_grad():
        a = model(x, side)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            b = model(x, side)
    la, lb = a["logits"][-1], b["logits"][-1]
    assert lb.dtype == torch.float32 and torch.isfinite(lb).all()
    rel = float((la - lb).norm() / la.norm())
    assert 0.0 < rel < 0.1, rel  # > 0: autocast did run in bf16
    assert float(((la > 0) != (lb > 0)).float().mean()) <= 0.01
    Ea, Eb = a["essentials"][-1].double().flatten(), b["essentials"][-1].double().flatten()
    assert float((Ea @ Eb).abs() / (Ea.norm() * Eb.norm())) > 1 - 1e-5


def test_kernel_and_reference_paths_agree(model, monkeypatch):
    from model.scan import scan_implementation

    if scan_implementation() != "cpu_kernel":
        pytest.skip("C++ scan kernel unavailable")
    x, side = make_inputs(1, 400)
    with torch.no_grad():
        a = model(x, side)["logits"][-1]
        monkeypatch.setenv("CORRMAMBA_SCAN", "reference")
        b = model(x, side)["logits"][-1]
    assert (a - b).abs().max() <= 1e-5 * max(1.0, float(b.abs().max()))


def test_config_roundtrip():
    cfg = CorrMambaConfig(width=64, layers=2)
    assert CorrMambaConfig.from_dict(cfg.to_dict()) == cfg
    assert cfg.dt_rank == math.ceil(64 / 16)


@pytest.mark.parametrize("training", [True, False])
def test_fused_normact_equals_context_norm_then_batchnorm(training):
    from model.network import MaskedBatchNorm, NormAct, context_norm

    torch.manual_seed(0)
    na = NormAct(16)
    with torch.no_grad():
        na.bn.weight.uniform_(0.5, 2)
        na.bn.bias.uniform_(-1, 1)
        na.bn.running_var.uniform_(0.5, 2)
    ref = MaskedBatchNorm(16, eps=1e-5)
    ref.load_state_dict(na.bn.state_dict())
    na.train(training)
    ref.train(training)
    x = torch.randn(3, 50, 16) * 3 + 1
    m = torch.ones(3, 50, 1)
    m[1, 30:] = 0
    m[2, 10:] = 0
    y = na(x, m)
    yr = torch.relu(ref(context_norm(x, m), m))
    assert ((y - yr) * m).abs().max() < 1e-5
    assert torch.allclose(na.bn.running_var, ref.running_var, atol=1e-6)
