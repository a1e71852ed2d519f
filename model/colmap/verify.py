"""CorrMamba as COLMAP's geometric verification.

COLMAP's chain is feature extraction → matching → geometric verification (RANSAC per pair, written to the
database's ``two_view_geometries`` table) → incremental mapping, which reads only the verified inlier
matches. ``verify_database`` replaces the third step: it reads each pair's raw matches, keypoints, cameras
and SIFT descriptors through pycolmap's ``Database`` API (``model.colmap.database``), filters them with the
network (a ``FilterFn``: in-process here, over HTTP in ``model.commands.colmap``), estimates the relative
pose on what the filter kept, and writes a calibrated two-view geometry (inlier matches, E, F,
cam2_from_cam1) that ``pycolmap.incremental_mapping`` consumes unchanged. ``colmap_verify`` runs COLMAP's
own verification, the baseline, timed the same way.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from model import geometry
from model.colmap.database import DatabaseReader, PairData
from model.colmap.dependency import require_pycolmap
from model.pipeline import PoseResult, check_pose_rule, pose_after_filter

if TYPE_CHECKING:
    import pycolmap

    from model.predictor import Predictor

# COLMAP's default minimum number of inliers for a verified pair (TwoViewGeometryOptions.min_num_inliers).
MIN_INLIERS = 15
# COLMAP's default RANSAC error for verification (TwoViewGeometryOptions.ransac.max_error), in pixels.
MAX_ERROR_PX = 4.0
# Correspondences per in-process forward: sets of a few hundred gain from sharing a padded batch, larger ones
# lose (measured: 3 sets of 600 took 4.6x the time of one), so only small sets are grouped.
BATCH_BUDGET = 512

# Pairs → one keep-mask (M,) bool per pair, in order: how verify_database runs the network.
FilterFn = Callable[[list[PairData]], list[np.ndarray]]


def read_pair_list(path: str | Path) -> set[frozenset[str]]:
    """Image-name pairs to verify: the first two tokens of each line (COLMAP's pairs list or a pairs-with-GT
    file); blank lines and ``#`` comments skipped."""
    out: set[frozenset[str]] = set()
    for i, raw in enumerate(Path(path).read_text().splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        tok = line.split()
        if len(tok) < 2:
            raise ValueError(f"pairs line {i}: expected two image names, got {line!r}")
        out.add(frozenset(tok[:2]))
    return out


# --------------------------------------------------------------------------- filtering


def filter_in_process(predictor: Predictor) -> FilterFn:
    """Keep-masks from a ``model.predictor.Predictor``; consecutive small sets share a padded batch."""
    from model.predictor import MatchInput

    def run(pairs: list[PairData]) -> list[np.ndarray]:
        out: list[np.ndarray] = []
        group: list[PairData] = []

        def flush() -> None:
            if group:
                sets = [MatchInput(p.x.astype(np.float32), p.ratios, p.mutual) for p in group]
                out.extend(r.inliers for r in predictor.predict(sets))
                group.clear()

        for p in pairs:
            if group and sum(len(g) for g in group) + len(p) > BATCH_BUDGET:
                flush()
            group.append(p)
        flush()
        return out

    return run


# --------------------------------------------------------------------------- writing geometries


def two_view_geometry(pair: PairData, pose: PoseResult | None, min_inliers: int) -> pycolmap.TwoViewGeometry:
    """The pycolmap TwoViewGeometry to store: CALIBRATED (UNCALIBRATED without prior focal lengths) with
    inlier matches, E, F and cam2_from_cam1; DEGENERATE with no inliers when verification failed, so the
    pair counts as verified and is skipped on a re-run, as COLMAP does."""
    import pycolmap

    tvg = pycolmap.TwoViewGeometry()
    if pose is None or not pose.ok or int(pose.inliers.sum()) < min_inliers:
        tvg.config = pycolmap.TwoViewGeometryConfiguration.DEGENERATE
        return tvg
    t = np.asarray(pose.t, dtype=np.float64).reshape(3)
    E = geometry.essential_from_pose(torch.from_numpy(np.asarray(pose.R, np.float64)), torch.from_numpy(t))
    E = geometry.normalize_essential(E).numpy()
    F = np.linalg.inv(pair.K2).T @ E @ np.linalg.inv(pair.K1)
    tvg.config = (pycolmap.TwoViewGeometryConfiguration.CALIBRATED if pair.calibrated
                  else pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED)
    tvg.E = E
    tvg.F = F / np.linalg.norm(F)
    tvg.cam2_from_cam1 = pycolmap.Rigid3d(pycolmap.Rotation3d(np.asarray(pose.R, np.float64)), t)
    tvg.inlier_matches = np.ascontiguousarray(pair.matches[pose.inliers], dtype=np.uint32)
    return tvg


def is_verified(tvg: pycolmap.TwoViewGeometry) -> bool:
    """A stored geometry counts as verified unless it is COLMAP's UNDEFINED placeholder."""
    import pycolmap

    return tvg.config != pycolmap.TwoViewGeometryConfiguration.UNDEFINED


@dataclass
class VerifySummary:
    pairs: int = 0  # matched pairs considered (after --pairs)
    skipped: int = 0  # already verified (resume)
    verified: int = 0  # written with >= min_inliers inliers
    failed: int = 0  # written as DEGENERATE (too few matches, no pose, too few inliers)
    invalid: int = 0  # match indices out of range: left untouched
    mean_inliers: float = 0.0  # over verified pairs
    mean_matches: float = 0.0  # raw matches over processed pairs
    wall_s: float = 0.0  # reading, side information, filter, pose and writing
    ms_per_pair: float = 0.0  # wall_s over processed pairs
    filter_s: float = 0.0  # network time (in-process forward or HTTP round trips)
    backend: str = "in-process"
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        d = asdict(self)
        d.update(d.pop("extra"))
        return d


def _chunks(items: list, size: int) -> Iterator[list]:
    for i in range(0, len(items), size):
        yield items[i:i + size]


def verify_database(
    database: str | Path,
    *,
    filter_fn: FilterFn,
    pairs: Iterable[frozenset[str]] | None = None,
    min_inliers: int = MIN_INLIERS,
    pose_method: str = "poselib",
    pose_rule: str = "filter",
    max_error_px: float = MAX_ERROR_PX,
    overwrite: bool = False,
    chunk: int = 64,
    progress: bool = True,
    backend: str = "in-process",
) -> VerifySummary:
    """Verifies every matched pair of ``database`` (those in ``pairs`` when given) and writes its
    two-view geometry. Pairs already verified are skipped unless ``overwrite``. ``pose_rule``: what runs
    after the filter (``model.pipeline.POSE_RULES``; "pick" uses the ratios and mutual flags recomputed
    from the descriptors)."""
    pycolmap = require_pycolmap()
    from tqdm import tqdm

    if pose_method not in geometry.POSE_METHODS:
        raise ValueError(f"unknown pose method {pose_method!r}; expected one of {geometry.POSE_METHODS}")
    check_pose_rule(pose_rule)  # before the database is opened
    if not Path(database).is_file():
        raise FileNotFoundError(f"database not found: {database}")
    wanted = set(pairs) if pairs is not None else None
    s = SummaryBuilder(backend)
    t0 = time.perf_counter()
    with pycolmap.Database.open(str(database)) as db:
        reader = DatabaseReader(db)
        pair_ids, all_matches = db.read_all_matches()
        todo: list[tuple[int, np.ndarray]] = []
        for pid, m in zip(pair_ids, all_matches, strict=True):
            id1, id2 = pycolmap.pair_id_to_image_pair(pid)
            if id1 not in reader.images or id2 not in reader.images:
                continue
            if wanted is not None and frozenset((reader.images[id1].name, reader.images[id2].name)) not in wanted:
                continue
            s.summary.pairs += 1
            if db.exists_two_view_geometry(id1, id2):
                if not overwrite and is_verified(db.read_two_view_geometry(id1, id2)):
                    s.summary.skipped += 1
                    continue
                db.delete_two_view_geometry(id1, id2)
            todo.append((pid, m))
        # The network is not run where no pose can pass the inlier minimum anyway.
        runnable_min = max(min_inliers, 8)
        bar = tqdm(total=len(todo), desc="verify", unit="pair", file=sys.stderr, disable=not progress)
        for part in _chunks(todo, chunk):
            data = []
            for pid, m in part:
                p = reader.pair(pid, m, min_matches=runnable_min)
                if p is None:
                    s.summary.invalid += 1
                else:
                    data.append(p)
            runnable = [p for p in data if len(p) >= runnable_min]
            tf = time.perf_counter()
            keeps = dict(zip((p.pair_id for p in runnable), filter_fn(runnable), strict=True))
            s.summary.filter_s += time.perf_counter() - tf
            for p in data:
                pose = None
                if p.pair_id in keeps:
                    thr = max_error_px / geometry.mean_focal(p.K1, p.K2)
                    pose = pose_after_filter(p.x, keeps[p.pair_id], p.ratios, p.mutual, rule=pose_rule,
                                             method=pose_method, threshold=thr)
                tvg = two_view_geometry(p, pose, min_inliers)
                db.write_two_view_geometry(p.image_id1, p.image_id2, tvg)
                s.add(len(p), len(tvg.inlier_matches) if is_verified_inliers(tvg, min_inliers) else None)
            bar.update(len(part))
        bar.close()
    return s.finish(time.perf_counter() - t0)


def is_verified_inliers(tvg: pycolmap.TwoViewGeometry, min_inliers: int) -> bool:
    return len(tvg.inlier_matches) >= min_inliers


class SummaryBuilder:
    def __init__(self, backend: str) -> None:
        self.summary = VerifySummary(backend=backend)
        self._inliers: list[int] = []
        self._matches: list[int] = []

    def add(self, matches: int, inliers: int | None) -> None:
        self._matches.append(matches)
        if inliers is None:
            self.summary.failed += 1
        else:
            self.summary.verified += 1
            self._inliers.append(inliers)

    def finish(self, wall_s: float) -> VerifySummary:
        s = self.summary
        s.wall_s = wall_s
        n = len(self._matches)
        s.ms_per_pair = 1e3 * wall_s / n if n else 0.0
        s.mean_inliers = float(np.mean(self._inliers)) if self._inliers else 0.0
        s.mean_matches = float(np.mean(self._matches)) if self._matches else 0.0
        return s


def colmap_verify(database: str | Path, *, min_inliers: int = MIN_INLIERS, max_error_px: float = MAX_ERROR_PX,
                  threads: int = -1) -> VerifySummary:
    """COLMAP's own verification on the database's existing matches (the baseline), timed the same way."""
    pycolmap = require_pycolmap()
    opts = pycolmap.TwoViewGeometryOptions()
    opts.min_num_inliers = min_inliers
    opts.ransac.max_error = max_error_px
    opts.compute_relative_pose = True
    vopts = pycolmap.GeometricVerifierOptions()
    vopts.num_threads = threads
    t0 = time.perf_counter()
    pycolmap.geometric_verification(str(database), verifier_options=vopts, two_view_geometry_options=opts)
    wall = time.perf_counter() - t0
    s = SummaryBuilder("colmap")
    with pycolmap.Database.open(str(database)) as db:
        # read_two_view_geometries leaves out geometries without inliers: count pair by pair.
        for pid, m in zip(*db.read_all_matches(), strict=True):
            id1, id2 = pycolmap.pair_id_to_image_pair(pid)
            s.summary.pairs += 1
            tvg = db.read_two_view_geometry(id1, id2) if db.exists_two_view_geometry(id1, id2) else None
            ok = tvg is not None and is_verified_inliers(tvg, min_inliers)
            s.add(len(m), len(tvg.inlier_matches) if ok else None)
    return s.finish(wall)
