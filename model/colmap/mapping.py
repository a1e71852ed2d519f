"""Incremental mapping of a verified database and what the largest model holds."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from model.colmap.dependency import require_pycolmap

if TYPE_CHECKING:
    import pycolmap


def map_database(database: str | Path, images: str | Path, out: str | Path, *, threads: int = 2,
                 seed: int = 0, forward_motion: bool = False) -> pycolmap.Reconstruction | None:
    """pycolmap.incremental_mapping → the largest model (or None), written to ``out``/0 as COLMAP does.

    ``forward_motion`` relaxes the initial-pair rules for driving sequences: COLMAP rejects initial pairs
    moving mostly along the viewing direction (init_max_forward_motion 0.95) and wants 16° of triangulation
    angle, which a car's consecutive frames never reach."""
    pycolmap = require_pycolmap()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = threads
    opts.random_seed = seed
    opts.extract_colors = False
    if forward_motion:
        opts.mapper.init_max_forward_motion = 1.0
        opts.mapper.init_min_tri_angle = 2.0
    models = pycolmap.incremental_mapping(str(database), str(images), str(out), options=opts)
    if not models:
        return None
    return max(models.values(), key=lambda r: r.num_reg_images())


def reconstruction_stats(rec: pycolmap.Reconstruction | None) -> dict:
    if rec is None:
        return {"registered_images": 0, "points3d": 0, "mean_track_length": 0.0, "mean_reprojection_error": None}
    return {"registered_images": int(rec.num_reg_images()), "points3d": int(rec.num_points3D()),
            "mean_track_length": float(rec.compute_mean_track_length()),
            "mean_reprojection_error": float(rec.compute_mean_reprojection_error())}


def camera_poses(rec: pycolmap.Reconstruction | None) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Registered images' cam_from_world (R, t) by image name."""
    out = {}
    if rec is None:
        return out
    for image_id in rec.reg_image_ids():
        im = rec.image(image_id)
        T = np.asarray(im.cam_from_world().matrix())
        out[im.name] = (T[:, :3].copy(), T[:, 3].copy())
    return out
