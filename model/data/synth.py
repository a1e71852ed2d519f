"""Random-geometry two-view correspondence sets in the OANet HDF5 layout (`corrmamba data synth`).

Each pair: a camera like a real capture (sizes 640×480…1600×1200, focal 400–2000 px), a relative motion
(forward / sideways / orbit / general, rotation ≤ 45°), an indoor or outdoor scene whose keypoints cluster
like detector output, inliers with 0.5–2 px noise, and outliers of three main kinds — uniform, wrong-but-real
(both ends on keypoints of the two views) and structured (a cluster shifted as by repeated texture) — plus
rare near-neighbour ones (they made an earlier filter over-conservative on real data, docs/model.md). Ratio-test values
and mutual flags are drawn from distributions fitted to rendered SIFT matches (see ``SIDE_MODEL``).
"""

from __future__ import annotations

import numpy as np

from model.data.cameras import Camera, sample_intrinsics, sample_motion
from model.data.hdf5 import PairRecord, pair_rng
from model.geometry import normalize_correspondences, normalize_points, symmetric_epipolar_distance_np

OUTLIER_KINDS = ("uniform", "real", "structured", "near")
OUTLIER_WEIGHTS = np.array([0.35, 0.42, 0.20, 0.03])

# Side-channel model: ratio ~ Beta(mean m, concentration k) per kind of match (descriptor-correct or not),
# the mean shifted per pair (scene difficulty); P(mutual | ratio) = sigmoid(s·(c − ratio)) per kind.
# Fitted by moments to 46 rendered train pairs (`data render --seed 1`, true3d vs not): ratio mean/var
# 0.599/0.052 and 0.935/0.0054, mutual 0.92 and 0.24 overall; the real KITTI/slambook SIFT sets give
# ratio quartiles 0.38/0.61/0.86 (epipolar inliers), 0.92/0.96/0.98 (outliers), mutual 0.82 / 0.24.
SIDE_MODEL = {
    "true_mean": 0.60,
    "true_conc": 3.6,
    "false_mean": 0.935,
    "false_conc": 10.3,
    "pair_shift_sd": 0.05,
    "true_mutual_c": 0.97,
    "true_mutual_s": 15.0,
    "false_mutual_c": 0.78,
    "false_mutual_s": 8.5,
}


def sample_side(rng: np.random.Generator, true_match: np.ndarray, model: dict = SIDE_MODEL):
    """(ratios, mutual) for matches flagged true (descriptor-correct) or not."""
    shift = rng.normal(0.0, model["pair_shift_sd"])
    mean = np.where(true_match, model["true_mean"], model["false_mean"]) + shift
    mean = np.clip(mean, 0.05, 0.985)
    conc = np.where(true_match, model["true_conc"], model["false_conc"])
    ratio = rng.beta(mean * conc, (1.0 - mean) * conc).clip(1e-3, 1.0)
    c = np.where(true_match, model["true_mutual_c"], model["false_mutual_c"])
    s = np.where(true_match, model["true_mutual_s"], model["false_mutual_s"])
    p_mut = 1.0 / (1.0 + np.exp(-s * (c - ratio)))
    return ratio.astype(np.float32), rng.random(len(ratio)) < p_mut


def sample_n(rng: np.random.Generator, n_min: int, n_max: int) -> int:
    """Real SIFT-2000 + NN sets are mostly near the 2000 cap, with a long tail down to ~70."""
    if rng.random() < 0.45:
        return int(rng.integers(max(n_min, int(0.8 * n_max)), n_max + 1))
    return int(np.exp(rng.uniform(np.log(n_min), np.log(n_max + 1))).clip(n_min, n_max))


def sample_outlier_ratio(rng: np.random.Generator, lo: float, hi: float) -> float:
    """Mixture covering easy (few outliers) to very hard (≤ 97 %) sets, like real NN matches."""
    u = rng.random()
    r = rng.uniform(0.0, 0.4) if u < 0.25 else rng.uniform(0.4, 0.85) if u < 0.75 else rng.uniform(0.85, 0.97)
    return float(np.clip(r, lo, hi))


def clustered_points(rng: np.random.Generator, n: int, w: int, h: int) -> tuple[np.ndarray, np.ndarray]:
    """Detector-like keypoint positions (n, 2) and their cluster ids (−1 = background)."""
    k = int(rng.integers(4, 40))
    centers = rng.uniform([0, 0], [w, h], size=(k, 2))
    spreads = rng.uniform(0.01, 0.08, size=k) * max(w, h)
    weights = rng.dirichlet(np.full(k, 0.8))
    n_bg = int(n * rng.uniform(0.1, 0.35))
    cid = rng.choice(k, size=n - n_bg, p=weights)
    pts = centers[cid] + rng.normal(size=(n - n_bg, 2)) * spreads[cid, None]
    pts = np.concatenate([pts, rng.uniform([0, 0], [w, h], size=(n_bg, 2))])
    cid = np.concatenate([cid, np.full(n_bg, -1)])
    keep = (pts[:, 0] >= 0) & (pts[:, 0] < w) & (pts[:, 1] >= 0) & (pts[:, 1] < h)
    return pts[keep], cid[keep]


def scene_depths(rng: np.random.Generator, pts: np.ndarray, cid: np.ndarray, K: np.ndarray, h: int,
                 base: float, indoor: bool) -> np.ndarray:
    """Piecewise-smooth depth: per-cluster surfaces at log-normal depths, optionally a ground plane."""
    ncl = int(cid.max()) + 2
    layer = base * np.exp(rng.normal(0.0, 0.35 if indoor else 0.6, size=ncl))
    slope = rng.normal(0.0, 0.3, size=(ncl, 2)) / max(K[0, 0], 1.0)
    rel = (pts - K[:2, 2]) * slope[cid + 1]
    depth = layer[cid + 1] * np.exp(rel.sum(1)) * np.exp(rng.normal(0.0, 0.02, len(pts)))
    if rng.random() < 0.6:  # ground plane below the horizon: nearer towards the bottom of the image
        horizon = K[1, 2] + rng.normal(0.0, 0.1 * h)
        cam_h = base * rng.uniform(0.15, 0.4)
        below = pts[:, 1] > horizon + 5
        ground = cam_h * K[1, 1] / np.maximum(pts[:, 1] - horizon, 1.0)
        use = below & (rng.random(len(pts)) < 0.7)
        depth = np.where(use, np.minimum(ground, depth), depth)
    return np.clip(depth, 0.3, 500.0)


def make_pair(seed: int, index: int, n_range=(50, 2000), outlier_range=(0.0, 0.97)) -> PairRecord:
    rng = pair_rng(seed, index)
    for _ in range(50):
        rec = _try_pair(rng, n_range, outlier_range)
        if rec is not None:
            return rec
    raise RuntimeError(f"pair {index}: no geometry with enough overlap")


def _try_pair(rng: np.random.Generator, n_range, outlier_range) -> PairRecord | None:
    K1, w1, h1 = sample_intrinsics(rng)
    K2, w2, h2 = (K1, w1, h1) if rng.random() < 0.6 else sample_intrinsics(rng)
    indoor = rng.random() < 0.5
    base = rng.uniform(1.5, 6.0) if indoor else float(np.exp(rng.uniform(np.log(8.0), np.log(80.0))))
    R, t, _ = sample_motion(rng, base)
    cam2 = Camera(K2, w2, h2, R, t)
    n = sample_n(rng, *n_range)
    lo, hi = outlier_range
    n_out = round(n * sample_outlier_ratio(rng, lo, hi))
    n_out = int(np.clip(n_out, np.ceil(n * lo - 1e-9), np.floor(n * hi + 1e-9)))  # ratio stays in range
    n_in = n - n_out

    # Candidate keypoints of view 1 with 3D points; visible = projects into view 2 in front of it.
    p1, cid = clustered_points(rng, 3 * n + 200, w1, h1)
    d1 = scene_depths(rng, p1, cid, K1, h1, base, indoor)
    X = np.concatenate([normalize_points(p1, K1), np.ones((len(p1), 1))], 1) * d1[:, None]
    p2, z2 = cam2.project(X)
    vis = (z2 > 0.1) & (p2[:, 0] >= 0) & (p2[:, 0] < w2) & (p2[:, 1] >= 0) & (p2[:, 1] < h2)
    vis_idx = np.flatnonzero(vis)
    if len(vis_idx) < max(n_in, 8) or len(p1) < n:
        return None
    # Detector localisation noise: log-uniform 0.5–2 px (median 1 px). With a short focal length 2 px is
    # already near the 1e-4 label threshold, so some designed inliers are labelled outliers (as in real data).
    sigma = float(np.exp(rng.uniform(np.log(0.5), np.log(2.0))))
    inl = rng.choice(vis_idx, size=n_in, replace=False)
    rest = np.setdiff1d(np.arange(len(p1)), inl)
    # Outliers start at keypoints of view 1, preferably those without a counterpart in view 2.
    order = np.concatenate([rng.permutation(rest[~vis[rest]]), rng.permutation(rest[vis[rest]])])
    src = order[:n_out]
    # Keypoints of view 2: projections of visible points plus content seen only in view 2.
    extra2, _ = clustered_points(rng, n, w2, h2)
    kp2 = np.concatenate([p2[vis_idx], extra2])

    kinds = rng.choice(len(OUTLIER_KINDS), size=n_out, p=OUTLIER_WEIGHTS / OUTLIER_WEIGHTS.sum())
    x1o = p1[src].copy()
    x2o = np.empty((n_out, 2))
    m = kinds == 0
    x2o[m] = rng.uniform([0, 0], [w2, h2], size=(int(m.sum()), 2))
    m = kinds == 1
    x2o[m] = kp2[rng.integers(len(kp2), size=int(m.sum()))]
    m = kinds == 2  # repeated texture: a visible cluster, one common shift
    if m.any():
        cl = cid[vis_idx]
        pick = cl[rng.integers(len(cl))]
        members = vis_idx[cl == pick] if pick >= 0 else vis_idx
        shift = rng.normal(size=2)
        shift = shift / np.linalg.norm(shift) * rng.uniform(20.0, 0.3 * max(w2, h2))
        sel = members[rng.integers(len(members), size=int(m.sum()))]
        x1o[m] = p1[sel]
        x2o[m] = p2[sel] + shift + rng.normal(0, sigma, size=(int(m.sum()), 2))
    m = kinds == 3  # wrong match a few pixels away from the true one (rare on purpose)
    if m.any():
        sel = vis_idx[rng.integers(len(vis_idx), size=int(m.sum()))]
        ang = rng.uniform(0, 2 * np.pi, int(m.sum()))
        rad = rng.uniform(4.0, 15.0, int(m.sum()))
        x1o[m] = p1[sel]
        x2o[m] = p2[sel] + np.stack([np.cos(ang), np.sin(ang)], 1) * rad[:, None]
    x2o = np.clip(x2o, 0, [w2 - 1, h2 - 1])

    noise = rng.normal(0.0, sigma, size=(n_in, 4))
    pix = np.concatenate([np.concatenate([p1[inl], p2[inl]], 1) + noise, np.concatenate([x1o, x2o], 1)])
    true_match = np.concatenate([np.ones(n_in, bool), np.zeros(n_out, bool)])
    perm = rng.permutation(n)
    pix, true_match = pix[perm], true_match[perm]
    x = normalize_correspondences(pix, K1, K2)
    ys = symmetric_epipolar_distance_np(x, R, t)
    ratios, mutual = sample_side(rng, true_match)
    return PairRecord(x, ys, R, t, ratios, mutual, K1, K2, extra={"designed_inlier_ratio": n_in / n})


class SynthJob:
    """Picklable per-pair job carrying the requested ranges."""

    def __init__(self, n_range: tuple[int, int], outlier_range: tuple[float, float]) -> None:
        self.n_range, self.outlier_range = n_range, outlier_range

    def __call__(self, seed: int, index: int) -> list[PairRecord]:
        return [make_pair(seed, index, self.n_range, self.outlier_range)]
