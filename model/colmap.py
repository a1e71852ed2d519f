"""CorrMamba as COLMAP's geometric verification, and the end-to-end mapping benchmark.

COLMAP's chain is feature extraction → matching → geometric verification (RANSAC per pair, written to the
database's ``two_view_geometries`` table) → incremental mapping, which reads only the verified inlier
matches. ``verify_database`` replaces the third step: it reads each pair's raw matches, keypoints, cameras
and SIFT descriptors through pycolmap's ``Database`` API, filters them with the network (in-process or over
HTTP), estimates the relative pose on what the filter kept, and writes a calibrated two-view geometry
(inlier matches, E, F, cam2_from_cam1) that ``pycolmap.incremental_mapping`` consumes unchanged.

Side information: COLMAP stores every image's SIFT descriptors, so for each raw match (i, j) the Lowe ratio
d(i, j) / d(i, second neighbour) and the mutual-nearest-neighbour flag are recomputed with
``model.matching.nn_match`` and passed as the network's side channels. A raw match whose j is not i's nearest
neighbour (possible with COLMAP's own matcher settings) gets ratio 1 and mutual False: its ratio
d(i, j) / d(i, nn) is ≥ 1 and the channel is clipped to (0, 1].

Pixel conventions: COLMAP puts the centre of the top-left pixel at (0.5, 0.5), OpenCV and the pairs files
at (0, 0); ``colmap_camera_params`` shifts a pairs-file K's principal point by 0.5 px.
"""

from __future__ import annotations

import asyncio
import shutil
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from model import geometry
from model.matching import nn_match
from model.pairs import GTPair, read_pairs
from model.pipeline import PoseResult, check_pose_rule, pose_after_filter

# COLMAP's default minimum number of inliers for a verified pair (TwoViewGeometryOptions.min_num_inliers).
MIN_INLIERS = 15
# COLMAP's default RANSAC error for verification (TwoViewGeometryOptions.ransac.max_error), in pixels.
MAX_ERROR_PX = 4.0
# Correspondences per in-process forward: sets of a few hundred gain from sharing a padded batch, larger ones
# lose (measured: 3 sets of 600 took 4.6x the time of one), so only small sets are grouped.
BATCH_BUDGET = 512


def require_pycolmap():
    """The optional dependency, or an ImportError saying how to install it."""
    # The system zlib must be loaded before pycolmap's bundled one, or Pillow's PNG writer (matplotlib's
    # savefig) later crashes in deflateEnd with "free(): invalid pointer".
    import zlib  # noqa: F401

    try:
        import pycolmap
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError("pycolmap is not installed: pip install -e '.[colmap]'") from exc
    return pycolmap


# --------------------------------------------------------------------------- reading the database


@dataclass
class PairData:
    """One image pair's raw matches, in the orientation the database stores them (image_id1 < image_id2)."""

    pair_id: int
    image_id1: int
    image_id2: int
    name1: str
    name2: str
    matches: np.ndarray  # (M, 2) uint32 keypoint indices into image 1 and image 2
    x: np.ndarray  # (M, 4) normalized camera coordinates
    ratios: np.ndarray  # (M,) Lowe ratio in (0, 1]
    mutual: np.ndarray  # (M,) bool
    K1: np.ndarray  # (3, 3) the cameras' calibration matrices (COLMAP pixel convention)
    K2: np.ndarray
    calibrated: bool  # both cameras carry a prior focal length (COLMAP's criterion for E over F)

    def __len__(self) -> int:
        return len(self.matches)


def side_information(desc1: np.ndarray, desc2: np.ndarray, matches: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lowe ratio and mutual-NN flag of each raw match (M, 2) from the two images' descriptors."""
    m = np.asarray(matches, dtype=np.int64).reshape(-1, 2)
    ratios = np.ones(len(m), np.float32)
    mutual = np.zeros(len(m), bool)
    if len(m) == 0 or len(desc1) < 2 or len(desc2) < 2:  # no second neighbour: nothing distinctive to say
        return ratios, mutual
    d1, d2 = desc1.astype(np.float32), desc2.astype(np.float32)
    # Only the matched rows and columns: a row's neighbours and ratio depend on that row alone, so two
    # (M x K) searches give the same values as the full (K1 x K2) one, ~K/M times cheaper.
    _, nn2, ratio, _ = nn_match(d1[m[:, 0]], d2)  # each i's nearest neighbour in image 2
    _, nn1, _, _ = nn_match(d2[m[:, 1]], d1)  # each j's nearest neighbour in image 1
    is_nn = nn2 == m[:, 1]
    ratios[is_nn] = ratio[is_nn]
    mutual[:] = is_nn & (nn1 == m[:, 0])
    return ratios, mutual


class DatabaseReader:
    """Per-image keypoints (normalized by the image's camera) and descriptors, cached, from an open Database."""

    def __init__(self, db) -> None:
        self.db = db
        self.images = {im.image_id: im for im in db.read_all_images()}
        self.cameras = {cam.camera_id: cam for cam in db.read_all_cameras()}
        self._cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def features(self, image_id: int) -> tuple[np.ndarray, np.ndarray]:
        """(K, 2) normalized keypoints and (K, 128) descriptors; empty arrays for an image without them."""
        if image_id not in self._cache:
            cam = self.cameras[self.images[image_id].camera_id]
            kp = self.db.read_keypoints(image_id) if self.db.exists_keypoints(image_id) else np.zeros((0, 2))
            kp = np.asarray(kp, dtype=np.float64).reshape(-1, kp.shape[1] if kp.ndim == 2 and kp.size else 2)
            xy = cam.cam_from_img(np.ascontiguousarray(kp[:, :2])) if len(kp) else np.zeros((0, 2))
            desc = np.zeros((0, 128), np.uint8)
            if self.db.exists_descriptors(image_id):
                desc = np.asarray(self.db.read_descriptors(image_id).data)
            self._cache[image_id] = (np.asarray(xy, dtype=np.float64), desc)
        return self._cache[image_id]

    def camera(self, image_id: int):
        return self.cameras[self.images[image_id].camera_id]

    def pair(self, pair_id: int, matches: np.ndarray, min_matches: int = 0) -> PairData | None:
        """The pair's data, or None when a match index is out of range (a corrupt or foreign database).
        Side information is computed only for pairs with at least ``min_matches`` matches (the others are
        not filtered)."""
        import pycolmap

        id1, id2 = pycolmap.pair_id_to_image_pair(pair_id)
        (xy1, d1), (xy2, d2) = self.features(id1), self.features(id2)
        m = np.asarray(matches, dtype=np.uint32).reshape(-1, 2)
        if len(m) and (m[:, 0].max() >= len(xy1) or m[:, 1].max() >= len(xy2)):
            return None
        x = np.concatenate([xy1[m[:, 0]], xy2[m[:, 1]]], axis=1) if len(m) else np.zeros((0, 4))
        if len(m) >= min_matches:
            ratios, mutual = side_information(d1, d2, m)
        else:
            ratios, mutual = np.ones(len(m), np.float32), np.zeros(len(m), bool)
        c1, c2 = self.camera(id1), self.camera(id2)
        return PairData(pair_id, id1, id2, self.images[id1].name, self.images[id2].name, m, x, ratios, mutual,
                        np.asarray(c1.calibration_matrix()), np.asarray(c2.calibration_matrix()),
                        bool(c1.has_prior_focal_length and c2.has_prior_focal_length))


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


def filter_in_process(predictor) -> Callable[[list[PairData]], list[np.ndarray]]:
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


def filter_over_http(url: str, concurrency: int = 16) -> Callable[[list[PairData]], list[np.ndarray]]:
    """Keep-masks from a running service's ``POST /filter``, ``concurrency`` requests in flight so the
    server's batcher sees concurrent work. Coordinates are sent normalized (no K): the camera model,
    distortion included, was applied here."""
    from service.client import AsyncClient, ServiceError

    async def one(client, sem, p: PairData) -> np.ndarray:
        async with sem:
            for attempt in range(5):
                try:
                    r = await client.filter(p.x, ratios=p.ratios, mutual=p.mutual)
                    return r.inliers
                except ServiceError as exc:  # a full queue says when to come back
                    if exc.status != 503 or attempt == 4:
                        raise
                    await asyncio.sleep(exc.retry_after or 0.5)
        raise RuntimeError("unreachable")

    async def run_all(pairs: list[PairData]) -> list[np.ndarray]:
        sem = asyncio.Semaphore(max(1, concurrency))
        async with AsyncClient(url) as client:
            return list(await asyncio.gather(*(one(client, sem, p) for p in pairs)))

    return lambda pairs: asyncio.run(run_all(pairs))


# --------------------------------------------------------------------------- writing geometries


def two_view_geometry(pair: PairData, pose: PoseResult | None, min_inliers: int):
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


def is_verified(tvg) -> bool:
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
    filter_fn: Callable[[list[PairData]], list[np.ndarray]],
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


def is_verified_inliers(tvg, min_inliers: int) -> bool:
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


# --------------------------------------------------------------------------- building a database, mapping


def colmap_camera_params(K: np.ndarray) -> str:
    """PINHOLE parameters "fx,fy,cx,cy" for COLMAP from an OpenCV-convention K (principal point + 0.5 px)."""
    K = geometry.validate_intrinsics(K)
    return ",".join(repr(float(v)) for v in (K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5))


IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")


def list_images(folder: str | Path) -> list[str]:
    """Image file names directly in ``folder``, sorted (other files, e.g. a pairs list, are left out)."""
    return sorted(p.name for p in Path(folder).iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)


def build_database(
    images: str | Path,
    database: str | Path,
    *,
    camera_params: str | None = None,
    max_features: int = 2000,
    matcher: str = "exhaustive",
    overlap: int = 10,
    max_ratio: float = 0.8,
    cross_check: bool = True,
    threads: int = 2,
    image_names: list[str] | None = None,
) -> dict:
    """Images → one shared camera (PINHOLE with ``camera_params`` when given, else COLMAP's guess) → SIFT
    (CPU) → matching without COLMAP's geometric verification. Returns counts and timings."""
    pycolmap = require_pycolmap()
    if matcher not in ("exhaustive", "sequential"):
        raise ValueError(f"matcher must be exhaustive or sequential, got {matcher!r}")
    images, database = Path(images), Path(database)
    if not images.is_dir():
        raise FileNotFoundError(f"image folder not found: {images}")
    if database.exists():
        raise FileExistsError(f"database exists already: {database}")
    database.parent.mkdir(parents=True, exist_ok=True)
    pycolmap.Database.open(str(database)).close()
    reader = pycolmap.ImageReaderOptions()
    if camera_params:
        reader.camera_model = "PINHOLE"
        reader.camera_params = camera_params
    names = list(image_names) if image_names else list_images(images)
    if not names:
        raise FileNotFoundError(f"no images (.jpg, .jpeg, .png) in {images}")
    t0 = time.perf_counter()
    pycolmap.import_images(str(database), str(images), camera_mode=pycolmap.CameraMode.SINGLE,
                           image_names=names, options=reader)
    ext = pycolmap.FeatureExtractionOptions()
    ext.num_threads = threads
    ext.sift.max_num_features = max_features
    pycolmap.extract_features(str(database), str(images), image_names=names, extraction_options=ext,
                              device=pycolmap.Device.cpu)
    t1 = time.perf_counter()
    mopts = pycolmap.FeatureMatchingOptions()
    mopts.num_threads = threads
    mopts.skip_geometric_verification = True
    mopts.sift.max_ratio = max_ratio
    mopts.sift.cross_check = cross_check
    if matcher == "exhaustive":
        pycolmap.match_exhaustive(str(database), matching_options=mopts, device=pycolmap.Device.cpu)
    else:
        seq = pycolmap.SequentialPairingOptions()
        seq.overlap = overlap
        pycolmap.match_sequential(str(database), matching_options=mopts, pairing_options=seq,
                                  device=pycolmap.Device.cpu)
    t2 = time.perf_counter()
    with pycolmap.Database.open(str(database)) as db:
        n_img, n_pairs, n_kp = db.num_images(), db.num_matched_image_pairs(), db.num_keypoints()
    return {"images": n_img, "matched_pairs": n_pairs, "keypoints": n_kp, "extract_s": t1 - t0,
            "match_s": t2 - t1}


def copy_database(src: str | Path, dst: str | Path) -> None:
    """A copy of a database (the same matches for two verifiers)."""
    shutil.copyfile(src, dst)


def map_database(database: str | Path, images: str | Path, out: str | Path, *, threads: int = 2,
                 seed: int = 0, forward_motion: bool = False):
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


def reconstruction_stats(rec) -> dict:
    if rec is None:
        return {"registered_images": 0, "points3d": 0, "mean_track_length": 0.0, "mean_reprojection_error": None}
    return {"registered_images": int(rec.num_reg_images()), "points3d": int(rec.num_points3D()),
            "mean_track_length": float(rec.compute_mean_track_length()),
            "mean_reprojection_error": float(rec.compute_mean_reprojection_error())}


def camera_poses(rec) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Registered images' cam_from_world (R, t) by image name."""
    out = {}
    if rec is None:
        return out
    for image_id in rec.reg_image_ids():
        im = rec.image(image_id)
        T = np.asarray(im.cam_from_world().matrix())
        out[im.name] = (T[:, :3].copy(), T[:, 3].copy())
    return out


# --------------------------------------------------------------------------- ground truth and metrics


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


def plot_trajectories(gt: dict[str, tuple[np.ndarray, np.ndarray]], aligned: dict[str, dict[str, np.ndarray]],
                      path: str | Path, title: str = "") -> None:
    """Left: top view of the GT camera centres and each method's Sim(3)-aligned centres, in the plane of the
    GT trajectory's two main directions (principal axes), a top view for driving and orbits alike. Right: each
    image's position error after the alignment, which a long straight drive would hide at equal scale."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(gt)
    c = centers(gt, names)
    mean = c.mean(0)
    _, _, vt = np.linalg.svd(c - mean, full_matrices=False)
    axes = vt[:2].T

    def proj(p: np.ndarray) -> np.ndarray:
        return (np.asarray(p).reshape(-1, 3) - mean) @ axes

    fig, (ax, ax_err) = plt.subplots(1, 2, figsize=(11, 4.5), gridspec_kw={"width_ratios": [1.3, 1]})
    g = proj(c)
    ax.plot(g[:, 0], g[:, 1], "k-o", ms=3, lw=1.5, label=f"ground truth ({len(names)})")
    styles = {"colmap": ("tab:blue", "s"), "corrmamba": ("tab:red", "^")}
    gt_index = {n: i for i, n in enumerate(names)}
    for method, pts in aligned.items():
        order = [n for n in names if n in pts]
        if not order:
            continue
        color, marker = styles.get(method, ("tab:green", "x"))
        q = proj(np.array([pts[n] for n in order]))
        ax.plot(q[:, 0], q[:, 1], "--", color=color, marker=marker, ms=4, lw=1, label=f"{method} ({len(order)})")
        err = np.linalg.norm(np.array([pts[n] for n in order]) - c[[gt_index[n] for n in order]], axis=1)
        ax_err.plot([gt_index[n] for n in order], err, "-", color=color, marker=marker, ms=3, lw=1,
                    label=f"{method}: RMSE {np.sqrt(np.mean(err ** 2)):.3g}")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("first principal axis (GT units)")
    ax.set_ylabel("second principal axis")
    ax.set_title(f"{title}: top view" if title else "top view")
    ax.legend(fontsize=8)
    ax_err.set_xlabel("image (GT order)")
    ax_err.set_ylabel("position error after Sim(3) (GT units)")
    ax_err.set_title("per-image position error")
    ax_err.legend(fontsize=8)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
