"""Ground-truth camera poses (a pairs-with-GT file or a poses file) and the score of a reconstruction against
them: Sim(3) alignment of the camera centres, ATE, rotation error and relative-pose AUC."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from model import geometry
from model.colmap.dependency import require_pycolmap
from model.pairs import GTPair, read_pairs


def chain_pairs(pairs: list[GTPair]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """cam_from_world poses from relative poses, the first image of the file as the world frame: each image
    gets its pose from the first pair (in file order) linking it to an image already placed, so consecutive
    pairs chain the sequence. Images not linked to the first one are left out."""
    poses: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    if not pairs:
        return poses
    poses[pairs[0].name1] = (np.eye(3), np.zeros(3))
    changed = True
    while changed:
        changed = False
        for p in pairs:
            a, b = p.name1 in poses, p.name2 in poses
            if a and not b:
                Ra, ta = poses[p.name1]
                poses[p.name2] = (p.R @ Ra, p.R @ ta + p.t)  # x_B = R (Ra X + ta) + t
                changed = True
            elif b and not a:
                Rb, tb = poses[p.name2]
                poses[p.name1] = (p.R.T @ Rb, p.R.T @ (tb - p.t))
                changed = True
    return poses


def _data_lines(path: str | Path) -> list[list[str]]:
    return [ln.split() for ln in Path(path).read_text().splitlines() if ln.strip() and not ln.startswith("#")]


def is_pairs_file(path: str | Path) -> bool:
    """A pairs-with-GT file (38 fields a line) rather than a poses file (8 fields)."""
    lines = _data_lines(path)
    return bool(lines) and len(lines[0]) >= 38


def read_ground_truth(path: str | Path) -> tuple[dict[str, tuple[np.ndarray, np.ndarray]], list[GTPair]]:
    """Ground-truth cam_from_world poses and GT relative pairs, from a pairs-with-GT file (poses chained) or a
    poses file: one line an image, ``name qw qx qy qz tx ty tz`` (cam_from_world, COLMAP's images.txt
    convention); for a poses file the GT pairs are all consecutive pairs in file order."""
    lines = _data_lines(path)
    if not lines:
        raise ValueError(f"ground truth file {path} is empty")
    if is_pairs_file(path):
        pairs = read_pairs(path)
        return chain_pairs(pairs), pairs
    poses: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    import pycolmap

    for i, tok in enumerate(lines, start=1):
        if len(tok) != 8:
            raise ValueError(f"poses line {i}: expected 'name qw qx qy qz tx ty tz', got {len(tok)} fields")
        qw, qx, qy, qz, tx, ty, tz = (float(v) for v in tok[1:])
        R = np.asarray(pycolmap.Rotation3d(np.array([qx, qy, qz, qw])).matrix())
        poses[tok[0]] = (R, np.array([tx, ty, tz]))
    names = list(poses)
    pairs = []
    for a, b in zip(names[:-1], names[1:], strict=True):
        (Ra, ta), (Rb, tb) = poses[a], poses[b]
        pairs.append(GTPair(a, b, np.eye(3), np.eye(3), Rb @ Ra.T, tb - Rb @ Ra.T @ ta))
    return poses, pairs


def centers(poses: dict[str, tuple[np.ndarray, np.ndarray]], names: list[str]) -> np.ndarray:
    return np.array([-poses[n][0].T @ poses[n][1] for n in names]).reshape(-1, 3)


def align_and_score(est: dict[str, tuple[np.ndarray, np.ndarray]], gt: dict[str, tuple[np.ndarray, np.ndarray]],
                    gt_pairs: list[GTPair]) -> dict:
    """Sim(3) alignment of the estimated camera centres onto the GT ones (pycolmap's Umeyama), then ATE RMSE
    (GT units), the mean rotation error after a rotation-only alignment, and the relative-pose AUC@5/10/20
    (percent) over the GT pairs; a pair with an unregistered image counts 180°, as a failed pair does in
    ``corrmamba eval``."""
    pycolmap = require_pycolmap()
    common = [n for n in gt if n in est]
    out: dict = {"gt_images": len(gt), "aligned_images": len(common), "ate_rmse": None, "rot_err_mean_deg": None,
                 "pairs": len(gt_pairs)}
    if len(common) >= 3:
        sim = pycolmap.estimate_sim3d(centers(est, common), centers(gt, common))
        if sim is not None:
            aligned = np.asarray(sim * centers(est, common))
            err = np.linalg.norm(aligned - centers(gt, common), axis=1)
            # Orientations are aligned on their own (pycolmap's quaternion mean of est_world_from_gt_world):
            # the centres fix no rotation about the line of a straight drive.
            Ra = np.asarray(pycolmap.average_quaternions(
                [pycolmap.Rotation3d(est[n][0].T @ gt[n][0]) for n in common], [1.0] * len(common)).matrix())
            rot = [geometry.rotation_error_deg(est[n][0] @ Ra, gt[n][0]) for n in common]
            out.update(ate_rmse=float(np.sqrt(np.mean(err**2))), ate_median=float(np.median(err)),
                       rot_err_mean_deg=float(np.mean(rot)), sim3_scale=float(sim.scale),
                       gt_extent=float(np.linalg.norm(np.ptp(centers(gt, common), axis=0))))
            out["_aligned"] = {n: aligned[i] for i, n in enumerate(common)}
    errors = []
    for p in gt_pairs:
        if p.name1 in est and p.name2 in est:
            (Ra, ta), (Rb, tb) = est[p.name1], est[p.name2]
            R = Rb @ Ra.T
            errors.append(geometry.pose_error_deg(R, tb - R @ ta, p.R, p.t))
        else:
            errors.append(180.0)
    out["pairs_registered"] = int(sum(p.name1 in est and p.name2 in est for p in gt_pairs))
    out["auc"] = [100.0 * a for a in geometry.pose_auc(errors)]
    return out
