"""Geometry shared by training, evaluation and the service."""

import math

import numpy as np
import pytest
import torch

from model import geometry as G

from conftest import two_view_set


def test_pseudo_intrinsics_and_normalization_roundtrip():
    K = G.pseudo_intrinsics(640, 480)
    assert K[0, 0] == K[1, 1] == 639 and K[0, 2] == 319.5 and K[1, 2] == 239.5
    pts = np.array([[0.0, 0.0], [319.5, 239.5], [639.0, 479.0]])
    n = G.normalize_points(pts, K)
    np.testing.assert_allclose(n[1], [0, 0], atol=1e-12)
    np.testing.assert_allclose(n[0], [-319.5 / 639, -239.5 / 639])
    np.testing.assert_allclose(G.denormalize_points(n, K), pts, atol=1e-9)


@pytest.mark.parametrize("K, msg", [(np.eye(2), "3x3"), (np.zeros((3, 3)), "singular"),
                                    (np.full((3, 3), np.nan), "NaN")])
def test_validate_intrinsics_names_the_problem(K, msg):
    with pytest.raises(ValueError, match=msg):
        G.validate_intrinsics(K)


def test_essential_from_pose_satisfies_epipolar_constraint():
    rng = np.random.default_rng(0)
    x, R, t, _ = two_view_set(rng)
    E = G.essential_from_pose(torch.tensor(R), torch.tensor(t))
    p1 = np.column_stack([x[:, :2], np.ones(len(x))])
    p2 = np.column_stack([x[:, 2:], np.ones(len(x))])
    assert np.abs(np.einsum("ni,ij,nj->n", p2, E.numpy(), p1)).max() < 1e-12


def test_weighted_eight_point_recovers_gt_and_ignores_zero_weight_outliers():
    rng = np.random.default_rng(1)
    x, R, t, _ = two_view_set(rng, n=100)
    E_gt = G.normalize_essential(G.essential_from_pose(torch.tensor(R), torch.tensor(t)))
    outliers = rng.uniform(-0.5, 0.5, size=(60, 4))
    xs = torch.tensor(np.concatenate([x, outliers]))[None]
    w = torch.cat([torch.ones(100), torch.zeros(60)])[None].double()
    for weights in (torch.ones(1, 100).double(), w):
        pts = xs[:, : weights.shape[1]]
        E = G.weighted_eight_point(pts, weights)[0]
        sign = torch.sign((E * E_gt).sum())
        assert torch.allclose(E * sign, E_gt, atol=1e-8)
    # Unit weights on the outliers too: the estimate must be wrong (the test can fail).
    E_bad = G.weighted_eight_point(xs, torch.ones(1, 160).double())[0]
    assert (E_bad * torch.sign((E_bad * E_gt).sum()) - E_gt).abs().max() > 1e-3


def test_weighted_eight_point_mask_equals_subset_and_rank2():
    rng = np.random.default_rng(2)
    x, _, _, _ = two_view_set(rng, n=50, noise=1e-3)
    xs = torch.tensor(x)[None]
    pad = torch.cat([xs, torch.randn(1, 20, 4).double()], 1)
    mask = torch.cat([torch.ones(1, 50), torch.zeros(1, 20)], 1).bool()
    w = torch.rand(1, 70).double()
    a = G.weighted_eight_point(pad, w, mask)
    b = G.weighted_eight_point(xs, w[:, :50])
    assert torch.allclose(a * torch.sign((a * b).sum()), b, atol=1e-10)
    E2 = G.weighted_eight_point(xs, w[:, :50], rank2=True)[0]
    s = torch.linalg.svdvals(E2)
    assert s[2] < 1e-10 and abs(s[0] - s[1]) < 1e-10


def test_degenerate_eight_point_is_finite():
    x = torch.zeros(1, 8, 4)
    assert torch.isfinite(G.weighted_eight_point(x, torch.ones(1, 8))).all()
    x = torch.full((1, 8, 4), 1e6)
    assert torch.isfinite(G.weighted_eight_point(x, torch.ones(1, 8))).all()
    assert torch.isfinite(G.weighted_eight_point(torch.randn(1, 8, 4), torch.zeros(1, 8))).all()


def test_distances_hand_computed():
    # E = [t]x with t = (1, 0, 0) (pure x translation): x2ᵀ E x1 = y1 − y2 ... up to sign.
    E = G.skew(torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64))[None]
    x = torch.tensor([[[0.0, 0.0, 0.0, 0.1]]], dtype=torch.float64)
    # Ex1 = (0, -1, 0)·... lines: ‖(Ex1)₁₂‖² = 1, ‖(Eᵀx2)₁₂‖² = 1, x2ᵀEx1 = -0.1 → sym = 0.01·2, sampson = 0.01/2
    assert torch.allclose(G.symmetric_epipolar_distance(x, E), torch.tensor([[0.02]], dtype=torch.float64))
    assert torch.allclose(G.sampson_epipolar_distance(x, E), torch.tensor([[0.005]], dtype=torch.float64))


def test_pose_errors_and_auc_hand_computed():
    R = G.angle_axis_to_rotation(np.array([0.0, 0.0, math.radians(10.0)]))
    assert abs(G.rotation_error_deg(R, np.eye(3)) - 10.0) < 1e-9
    assert abs(G.translation_error_deg([1, 0, 0], [-1, 0, 0])) < 1e-9  # sign-free
    assert abs(G.translation_error_deg([1, 0, 0], [1, 1, 0]) - 45.0) < 1e-9
    assert G.pose_error_deg(None, None, np.eye(3), [1, 0, 0]) == 180.0
    # errors 1°, 3°, 180°: recall curve steps 1/3 at 1°, 2/3 at 3°.
    # AUC@5 = [∫0..1 r + ∫1..3 + ∫3..5] / 5 with trapezoids through (0,0),(1,1/3),(3,2/3), flat to 5:
    # = (1/6 + 1 + 4/3) / 5 = 0.5
    auc5, auc10 = G.pose_auc([1.0, 3.0, 180.0], (5.0, 10.0))
    assert abs(auc5 - 0.5) < 1e-12
    assert abs(auc10 - (1 / 6 + 1 + 7 * 2 / 3) / 10) < 1e-12
    assert G.pose_map([1.0, 7.0, 180.0], (5.0, 10.0)) == pytest.approx([1 / 3, (1 / 3 + 2 / 3) / 2])


@pytest.mark.parametrize("method", ["ransac", "magsac", "poselib"])
def test_estimate_relative_pose_on_clean_data(method):
    rng = np.random.default_rng(3)
    x, R, t, _ = two_view_set(rng, n=150, noise=2e-4)
    outl = rng.uniform(-0.5, 0.5, size=(50, 4))
    est = G.estimate_relative_pose(np.concatenate([x, outl]), threshold=1e-3, method=method)
    assert est is not None
    assert G.pose_error_deg(est.R, est.t, R, t) < 2.0
    assert est.inliers[:150].mean() > 0.9 and est.inliers[150:].mean() < 0.2


def test_estimate_relative_pose_rejects_bad_input():
    assert G.estimate_relative_pose(np.zeros((3, 4)), 1e-3) is None
    with pytest.raises(ValueError):
        G.estimate_relative_pose(np.zeros((10, 4)), 1e-3, method="nope")


def test_weighted_eight_point_gradient_is_finite_when_underdetermined():
    """Fewer than eight weighted points: the value is what it was, the gradient is zero, not NaN (eigh's
    gradient is infinite on repeated eigenvalues); a well-posed set in the same batch keeps its gradient."""
    g = torch.Generator().manual_seed(0)
    x = torch.rand(2, 30, 4, generator=g, dtype=torch.float64) - 0.5
    w = torch.rand(2, 30, generator=g, dtype=torch.float64)
    w[0, 5:] = 0.0  # five weighted points
    w.requires_grad_(True)
    E = G.weighted_eight_point(x, w)
    (E * torch.randn(2, 3, 3, generator=g, dtype=torch.float64)).sum().backward()
    assert torch.isfinite(w.grad).all()
    assert w.grad[0].abs().sum() == 0 and w.grad[1].abs().sum() > 0
    with torch.no_grad():
        assert torch.equal(G.weighted_eight_point(x, w), E.detach())
