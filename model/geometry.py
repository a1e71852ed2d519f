"""Two-view geometry: the one implementation shared by training, evaluation and the service.

Conventions (OANet lineage; docs/architecture.md):
- correspondences ``x`` are (..., N, 4) = (x1, y1, x2, y2) in normalized camera coordinates (K⁻¹·pixel);
- the pose maps camera 1 to camera 2: X2 = R·X1 + t, and E = [t]ₓR so that x2ᵀ E x1 = 0;
- batched functions take torch tensors; robust estimation (OpenCV, poselib) takes numpy arrays.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import torch

# Label of the OANet family: inlier ⇔ squared symmetric epipolar distance under the GT pose < 1e-4
# (normalized coordinates). The one definition used by data, training, evaluation and pictures.
INLIER_THRESHOLD = 1e-4
# Labels from pixel distances (posed photographs, the ``ys_px`` group): inlier at ≤ INLIER_PX, outlier at
# ≥ OUTLIER_PX, and the band between ignored by the classification loss: real SfM poses are off by about a
# pixel, so a match at a few pixels is neither surely right nor surely wrong.
INLIER_PX, OUTLIER_PX = 2.0, 10.0
# The paper's robust-estimator threshold in normalized units, for inputs without a focal length.
NORMALIZED_POSE_THRESHOLD = 1e-3
# Correspondences the eight-point solve needs: with fewer the null space of XᵀWX has two or more dimensions.
EIGHT_POINT_MIN = 8

# --------------------------------------------------------------------------- intrinsics / coordinates


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)


def pseudo_intrinsics(width: float, height: float) -> np.ndarray:
    """Intrinsics guessed from the image size when K is unknown (f = max(w, h) − 1, principal point at the
    centre), as peers' demos do."""
    f = max(width, height) - 1.0
    return intrinsics_matrix(f, f, (width - 1.0) / 2.0, (height - 1.0) / 2.0)


def validate_intrinsics(K: np.ndarray) -> np.ndarray:
    """Returns K as a float64 3×3 array or raises ValueError naming what is wrong."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"intrinsics must be 3x3, got shape {K.shape}")
    if not np.all(np.isfinite(K)):
        raise ValueError("intrinsics contain NaN or Inf")
    if abs(np.linalg.det(K)) < 1e-12 or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError("intrinsics are singular (focal lengths must be positive)")
    return K


def normalize_points(pts: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) → normalized camera coordinates with a full K (skew included)."""
    pts = np.asarray(pts, dtype=np.float64)
    Kinv = np.linalg.inv(np.asarray(K, dtype=np.float64))
    return pts @ Kinv[:2, :2].T + Kinv[:2, 2]


def denormalize_points(pts: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Normalized camera coordinates (N, 2) → pixels."""
    K = np.asarray(K, dtype=np.float64)
    return np.asarray(pts, dtype=np.float64) @ K[:2, :2].T + K[:2, 2]


def normalize_correspondences(pix: np.ndarray, K1: np.ndarray, K2: np.ndarray) -> np.ndarray:
    """(N, 4) pixel correspondences → (N, 4) normalized correspondences."""
    pix = np.asarray(pix, dtype=np.float64)
    return np.concatenate([normalize_points(pix[:, :2], K1), normalize_points(pix[:, 2:], K2)], axis=1)


def mean_focal(K1: np.ndarray, K2: np.ndarray) -> float:
    return float(np.mean([K1[0, 0], K1[1, 1], K2[0, 0], K2[1, 1]]))


# --------------------------------------------------------------------------- essential matrices


def skew(t: torch.Tensor) -> torch.Tensor:
    """(..., 3) → (..., 3, 3) cross-product matrix."""
    z = torch.zeros_like(t[..., 0])
    tx, ty, tz = t[..., 0], t[..., 1], t[..., 2]
    return torch.stack(
        [torch.stack([z, -tz, ty], -1), torch.stack([tz, z, -tx], -1), torch.stack([-ty, tx, z], -1)], -2
    )


def essential_from_pose(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """E = [t]ₓ R for (..., 3, 3) rotations and (..., 3) or (..., 3, 1) translations."""
    if t.shape[-1] == 1:
        t = t[..., 0]
    return skew(t) @ R


def normalize_essential(E: torch.Tensor) -> torch.Tensor:
    """Unit Frobenius norm (the scale of E is arbitrary)."""
    return E / E.flatten(-2).norm(dim=-1).clamp_min(1e-12)[..., None, None]


def _eight_point_rows(x: torch.Tensor) -> torch.Tensor:
    """(..., N, 4) → (..., N, 9) rows [x2x1, x2y1, x2, y2x1, y2y1, y2, x1, y1, 1] of x2ᵀ E x1 = 0."""
    x1, y1, x2, y2 = x.unbind(-1)
    one = torch.ones_like(x1)
    return torch.stack([x2 * x1, x2 * y1, x2, y2 * x1, y2 * y1, y2, x1, y1, one], dim=-1)


def eight_point_normal_matrix(x: torch.Tensor, weights: torch.Tensor, mask: torch.Tensor | None = None
                              ) -> torch.Tensor:
    """Xᵀ diag(w) X (B, 9, 9) in float64, weights normalized to sum 1 (they are scale-free for the
    eigenvector, and this keeps the matrix well scaled); padded points (mask False) get weight 0. The
    network's inference path computes the same matrix in one pass (``eight_point_normal`` in
    model/csrc/ops.cpp)."""
    w = weights.to(torch.float64)
    if mask is not None:
        w = w * mask.to(torch.float64)
    w = w / w.sum(-1, keepdim=True).clamp_min(1e-12)
    X = _eight_point_rows(x.to(torch.float64))
    return X.transpose(-1, -2) @ (w[..., None] * X)


def solve_eight_point(XwX: torch.Tensor, weights: torch.Tensor | None = None, rank2: bool = False,
                      out_dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """E (B, 3, 3), unit Frobenius norm: the eigenvector of the smallest eigenvalue of the normal matrix.

    ``weights`` (after masking) tell which solves have fewer than eight weighted points: those keep their
    value but take no gradient (see below)."""
    # A tiny ridge makes degenerate inputs (all points identical, zero weights) well defined.
    XwX = XwX + 1e-12 * torch.eye(9, dtype=torch.float64, device=XwX.device)
    if XwX.requires_grad and weights is not None:
        # Fewer than eight weighted points: the smallest eigenvalues repeat and eigh's gradient, 1/(λi − λj),
        # is infinite. Such solves keep their value but take no gradient (where blocks it; a product would not).
        few = (weights > 0).sum(-1) < EIGHT_POINT_MIN
        XwX = torch.where(few[..., None, None], XwX.detach(), XwX)
    _, v = torch.linalg.eigh(XwX)
    E = v[..., 0].reshape(*XwX.shape[:-2], 3, 3)
    if rank2:
        U, _, Vh = torch.linalg.svd(E)
        S = torch.diag(torch.tensor([1.0, 1.0, 0.0], dtype=torch.float64, device=XwX.device))
        E = U @ S @ Vh
    return normalize_essential(E).to(out_dtype)


def weighted_eight_point(
    x: torch.Tensor, weights: torch.Tensor, mask: torch.Tensor | None = None, rank2: bool = False
) -> torch.Tensor:
    """Batched weighted eight-point: E (B, 3, 3), unit Frobenius norm, from x (B, N, 4) and weights (B, N).

    E is the eigenvector of the smallest eigenvalue of Xᵀ diag(w) X, solved in float64 (the normal matrix
    spans many orders of magnitude). Padded points (mask False) get weight 0. Differentiable; ``rank2``
    projects onto rank-2 matrices with equal singular values (not differentiated in training).
    """
    out_dtype = x.dtype if x.dtype in (torch.float32, torch.float64) else torch.float32
    # Masked once, for both steps; a select, not a product, so that padded points of a set with nothing to
    # normalize over (no points: NaN under bf16 autocast) weigh exactly 0.
    w = weights if mask is None else torch.where(mask, weights, 0.0)
    return solve_eight_point(eight_point_normal_matrix(x, w), w, rank2, out_dtype)


# --------------------------------------------------------------------------- distances


def _epipolar_terms(x: torch.Tensor, E: torch.Tensor):
    """x2ᵀEx1, E·x1 and Eᵀ·x2 for x (B, N, 4) and E (B, 3, 3)."""
    ones = torch.ones_like(x[..., :1])
    p1 = torch.cat([x[..., :2], ones], -1)  # (B, N, 3)
    p2 = torch.cat([x[..., 2:], ones], -1)
    Ex1 = p1 @ E.transpose(-1, -2)  # rows: E·x1
    Etx2 = p2 @ E  # rows: Eᵀ·x2
    x2Ex1 = (p2 * Ex1).sum(-1)
    return x2Ex1, Ex1, Etx2


def symmetric_epipolar_distance(x: torch.Tensor, E: torch.Tensor, eps: float = 1e-15) -> torch.Tensor:
    """Squared symmetric epipolar distance (B, N): (x2ᵀEx1)² (1/‖(Ex1)₁₂‖² + 1/‖(Eᵀx2)₁₂‖²).

    This is the quantity stored as ``ys`` in OANet dumps; labels are ``< 1e-4``.
    """
    x2Ex1, Ex1, Etx2 = _epipolar_terms(x, E)
    d1 = Ex1[..., 0] ** 2 + Ex1[..., 1] ** 2
    d2 = Etx2[..., 0] ** 2 + Etx2[..., 1] ** 2
    return x2Ex1**2 * (1.0 / (d1 + eps) + 1.0 / (d2 + eps))


def sampson_epipolar_distance(x: torch.Tensor, E: torch.Tensor, eps: float = 1e-15) -> torch.Tensor:
    """Squared Sampson distance (B, N): (x2ᵀEx1)² / (‖(Ex1)₁₂‖² + ‖(Eᵀx2)₁₂‖²)."""
    x2Ex1, Ex1, Etx2 = _epipolar_terms(x, E)
    den = Ex1[..., 0] ** 2 + Ex1[..., 1] ** 2 + Etx2[..., 0] ** 2 + Etx2[..., 1] ** 2
    return x2Ex1**2 / (den + eps)


def _pose_distance_np(distance, x: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    E = essential_from_pose(torch.from_numpy(np.asarray(R, np.float64)), torch.from_numpy(
        np.asarray(t, np.float64).reshape(3)))
    return distance(torch.from_numpy(np.asarray(x, np.float64))[None], E[None])[0].numpy()


def symmetric_epipolar_distance_np(x: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Numpy convenience for labelling: squared symmetric distance (N,) of x (N, 4) under pose (R, t)."""
    return _pose_distance_np(symmetric_epipolar_distance, x, R, t)


def sampson_distance_np(x: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Squared Sampson distance (N,) of x (N, 4) under pose (R, t), float64: the error poselib scores."""
    return _pose_distance_np(sampson_epipolar_distance, x, R, t)


def fundamental_from_pose(R: np.ndarray, t: np.ndarray, K1: np.ndarray, K2: np.ndarray) -> np.ndarray:
    """F = K₂⁻ᵀ [t]ₓ R K₁⁻¹ (unit Frobenius norm), so that p2ᵀ F p1 = 0 for pixel points p = K·x."""
    E = essential_from_pose(torch.from_numpy(np.asarray(R, np.float64)),
                            torch.from_numpy(np.asarray(t, np.float64).reshape(3))).numpy()
    F = np.linalg.inv(np.asarray(K2, np.float64)).T @ E @ np.linalg.inv(np.asarray(K1, np.float64))
    return F / max(float(np.linalg.norm(F)), 1e-300)


def sampson_distance_px_np(pix: np.ndarray, R: np.ndarray, t: np.ndarray, K1: np.ndarray, K2: np.ndarray
                           ) -> np.ndarray:
    """Sampson distance in pixels (N,), not squared, of pixel correspondences pix (N, 4) under the F of the
    pose (R, t) and the two cameras: the first-order reprojection error COLMAP and poselib score, in the
    units a labelling threshold is stated in whatever the focal length."""
    F = torch.from_numpy(fundamental_from_pose(R, t, K1, K2))
    d2 = sampson_epipolar_distance(torch.from_numpy(np.asarray(pix, np.float64).reshape(-1, 4))[None], F[None])
    return np.sqrt(d2[0].numpy())


def pixel_labels(d_px: np.ndarray, inlier_px: float = INLIER_PX, outlier_px: float = OUTLIER_PX
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(labels, valid) of pixel distances: label = d ≤ ``inlier_px``; valid = d ≤ ``inlier_px`` or
    d ≥ ``outlier_px`` (a NaN distance is not valid)."""
    if not 0 < inlier_px <= outlier_px:
        raise ValueError(f"need 0 < inlier_px <= outlier_px, got {inlier_px!r}, {outlier_px!r}")
    d = np.asarray(d_px, dtype=np.float64)
    labels = d <= inlier_px
    return labels, labels | (d >= outlier_px)


# --------------------------------------------------------------------------- robust pose estimation

# The robust estimators every command and the service offer (magsac first: the default).
POSE_METHODS = ("magsac", "ransac", "poselib")
# For correspondences normalized with a guessed focal length (pseudo-intrinsics from the image size): the
# pose and one focal length shared by both views, estimated together (poselib's 6-point shared-focal
# solver + LO-RANSAC + refinement). Its threshold is in the guessed normalization's units too.
UNKNOWN_FOCAL_METHODS = ("poselib_shared_focal",)


@dataclass
class PoseEstimate:
    R: np.ndarray  # (3, 3)
    t: np.ndarray  # (3,), unit norm
    inliers: np.ndarray  # (N,) bool
    E: np.ndarray | None = None
    # poselib_shared_focal: the estimated focal length in units of the normalization's focal (multiply
    # by the guessed focal in pixels to get pixels); None for the calibrated estimators.
    focal: float | None = None


def estimate_relative_pose(
    x: np.ndarray,
    threshold: float,
    method: str = "magsac",
    confidence: float = 0.99999,
    max_iters: int = 10000,
    seed: int = 0,
    progressive: bool = False,
) -> PoseEstimate | None:
    """Relative pose from normalized correspondences x (N, 4) with a robust estimator.

    ``threshold`` is in normalized units (pixels / mean focal). Returns None when no pose can be found.
    OpenCV may return several stacked E candidates: recoverPose runs on each and the one with most inliers
    wins (peers' protocol). ``confidence`` and ``max_iters`` are OpenCV's; poselib runs with its own
    RANSAC defaults (they adapt the number of trials to the inlier ratio; capping them at OpenCV's values
    cost 11 points of AUC@5 on unfiltered real matches). ``progressive``: the rows of ``x`` are ordered
    best first (e.g. by a filter's score) and poselib samples them progressively (PROSAC); ignored by
    OpenCV. ``method`` may also be one of ``UNKNOWN_FOCAL_METHODS``.
    """
    x = np.ascontiguousarray(np.asarray(x, dtype=np.float64))
    if method not in POSE_METHODS and method not in UNKNOWN_FOCAL_METHODS:
        raise ValueError(f"unknown pose method {method!r}; expected one of {POSE_METHODS + UNKNOWN_FOCAL_METHODS}")
    if len(x) < (6 if method in UNKNOWN_FOCAL_METHODS else 5) or not np.all(np.isfinite(x)):
        return None
    p1, p2 = x[:, :2], x[:, 2:]
    if method == "poselib":
        return _poselib_pose(p1, p2, threshold, progressive)
    if method == "poselib_shared_focal":
        return _poselib_shared_focal_pose(p1, p2, threshold, progressive)
    cv2.setRNGSeed(seed)
    flag = cv2.RANSAC if method == "ransac" else cv2.USAC_MAGSAC
    try:
        E, mask = cv2.findEssentialMat(
            p1, p2, np.eye(3), method=flag, prob=confidence, threshold=threshold, maxIters=max_iters
        )
    except cv2.error:
        return None
    if E is None or mask is None:
        return None
    best: PoseEstimate | None = None
    best_n = -1
    for Ek in np.split(E, len(E) // 3):
        n, R, t, m = cv2.recoverPose(Ek, p1, p2, np.eye(3), 1e9, mask=mask.copy())
        if n > best_n:
            best_n = n
            best = PoseEstimate(R=R, t=t.reshape(3), inliers=mask.reshape(-1).astype(bool), E=Ek)
    return best


def _poselib_options(threshold: float, progressive: bool) -> dict:
    return {"max_epipolar_error": threshold, "progressive_sampling": bool(progressive)}


def _poselib_pose(p1: np.ndarray, p2: np.ndarray, threshold: float, progressive: bool = False):
    import poselib

    cam = {"model": "PINHOLE", "width": 2, "height": 2, "params": [1.0, 1.0, 0.0, 0.0]}
    pose, info = poselib.estimate_relative_pose(p1, p2, cam, cam, _poselib_options(threshold, progressive), {})
    inl = np.asarray(info.get("inliers", []), dtype=bool)
    if inl.size != len(p1) or inl.sum() < 5:
        return None
    R = np.asarray(pose.R, dtype=np.float64)
    t = np.asarray(pose.t, dtype=np.float64).reshape(3)
    t = t / max(np.linalg.norm(t), 1e-12)
    return PoseEstimate(R=R, t=t, inliers=inl, E=None)


def _poselib_shared_focal_pose(p1: np.ndarray, p2: np.ndarray, threshold: float, progressive: bool = False):
    """Pose and a shared focal length from coordinates centred on the principal point and divided by a
    guessed focal f₀: the solved focal is then f/f₀ (1 when the guess was right)."""
    import poselib

    pair, info = poselib.estimate_shared_focal_relative_pose(
        p1, p2, np.zeros(2), _poselib_options(threshold, progressive), {})
    inl = np.asarray(info.get("inliers", []), dtype=bool)
    focal = float(pair.camera1.focal())
    if inl.size != len(p1) or inl.sum() < 6 or not np.isfinite(focal) or focal <= 0:
        return None
    R = np.asarray(pair.pose.R, dtype=np.float64)
    t = np.asarray(pair.pose.t, dtype=np.float64).reshape(3)
    t = t / max(np.linalg.norm(t), 1e-12)
    return PoseEstimate(R=R, t=t, inliers=inl, E=None, focal=focal)


# --------------------------------------------------------------------------- pose errors and metrics


def rotation_error_deg(R_est: np.ndarray, R_gt: np.ndarray) -> float:
    cos = (np.trace(np.asarray(R_est).T @ np.asarray(R_gt)) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def translation_error_deg(t_est: np.ndarray, t_gt: np.ndarray) -> float:
    """Sign-free angle between translation directions: min(a, 180 − a)."""
    t_est = np.asarray(t_est, dtype=np.float64).reshape(3)
    t_gt = np.asarray(t_gt, dtype=np.float64).reshape(3)
    n = np.linalg.norm(t_est) * np.linalg.norm(t_gt)
    if n < 1e-12:
        return 180.0  # undefined direction (e.g. pure rotation GT) counts as failure
    a = float(np.degrees(np.arccos(np.clip(np.dot(t_est, t_gt) / n, -1.0, 1.0))))
    return min(a, 180.0 - a)


def pose_error_deg(R_est, t_est, R_gt, t_gt) -> float:
    """max(angle(R), angle(t)); a failed estimate (None) counts 180°."""
    if R_est is None or t_est is None:
        return 180.0
    return max(rotation_error_deg(R_est, R_gt), translation_error_deg(t_est, t_gt))


def pose_auc(errors, thresholds=(5.0, 10.0, 20.0)) -> list[float]:
    """Exact area under the recall-vs-error curve up to each threshold, normalized to [0, 1]
    (SuperGlue's definition: trapezoids through the sorted errors, starting at (0, 0))."""
    return [float(a) for a in pose_auc_rows(np.asarray(errors, dtype=np.float64).reshape(1, -1), thresholds)[0]]


def pose_auc_rows(errors: np.ndarray, thresholds=(5.0, 10.0, 20.0)) -> np.ndarray:
    """``pose_auc`` of each row of ``errors`` (B, n), as (B, len(thresholds)), without sorting: the trapezoids
    through the sorted errors e₁ ≤ … ≤ e_k < T sum to (Σ (T − eᵢ) + e_k / 2) / n, so one vectorized pass
    scores thousands of bootstrap resamples."""
    e = np.asarray(errors, dtype=np.float64)
    n = e.shape[-1]
    if n == 0:
        return np.zeros((*e.shape[:-1], len(thresholds)))
    out = []
    for thr in thresholds:
        below = e < thr
        area = np.where(below, thr - e, 0.0).sum(-1) + np.where(below, e, 0.0).max(-1) / 2.0
        out.append(area / (n * thr))
    return np.stack(out, axis=-1)


def pose_map(errors, thresholds=(5.0, 10.0, 20.0), bin_deg: float = 5.0) -> list[float]:
    """OANet's mAP: mean over 5° bins up to each threshold of the fraction of pairs with error below the
    bin's upper edge."""
    errors = np.asarray(errors, dtype=np.float64)
    if len(errors) == 0:
        return [0.0 for _ in thresholds]
    out = []
    for thr in thresholds:
        edges = np.arange(bin_deg, thr + 1e-9, bin_deg)
        out.append(float(np.mean([(errors < e).mean() for e in edges])))
    return out


def angle_axis_to_rotation(axis_angle: np.ndarray) -> np.ndarray:
    """Rodrigues' formula for a (3,) rotation vector."""
    theta = float(np.linalg.norm(axis_angle))
    if theta < 1e-12:
        return np.eye(3)
    k = np.asarray(axis_angle, dtype=np.float64) / theta
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(theta) * Kx + (1 - math.cos(theta)) * Kx @ Kx
