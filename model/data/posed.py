"""Real posed photographs → SIFT 2000 + NN sets labelled in pixels, OANet HDF5 (`corrmamba data posed`).

Inputs: a scene folder ``<scene>/images/*.jpg`` + ``<scene>/cameras.json`` (``{"source", "license", "kind",
"images": {name: {"K", "R", "t"}}}``, OpenCV axes, x_cam = R·x_world + t, K for the stored image with the
pixel grid's corner at (0, 0) as COLMAP has it; an optional ``"pixel_origin": "center"`` says K is in
OpenCV's convention instead), a root holding such folders, or a COLMAP model read through pycolmap.

Pairs: per scene, every pair whose relative rotation falls in one of the angle bins, drawn round-robin over
the bins in a seeded order (balanced across bins), the first ``pairs_per_scene`` that have enough
GT-consistent matches kept (balanced across scenes). Matching is the project's (``model.matching``: SIFT up
to 2000 keypoints, plain NN, ratio and mutual flags), SIFT once per image. Labels: ``ys`` as in every OANet
dump, plus ``ys_px``, the Sampson distance in pixels under the GT fundamental matrix
(``geometry.sampson_distance_px_np``), which the Dataset turns into inlier / ignored / outlier
(``geometry.pixel_labels``). Scenes are split into train and val whole, never shared.
"""

from __future__ import annotations

import json
import math
import sys
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from model.colmap.dependency import require_pycolmap
from model.data.hdf5 import PairRecord
from model.geometry import (
    INLIER_PX,
    OUTLIER_PX,
    normalize_points,
    pixel_labels,
    sampson_distance_px_np,
    symmetric_epipolar_distance_np,
)
from model.matching import detect_sift, match_features, read_image

ROTATION_BINS = ((5.0, 15.0), (15.0, 30.0), (30.0, 45.0), (45.0, 60.0))
# A scene is tried on at most this many candidate pairs per pair it should give: bounds the time spent on
# scenes whose pairs rarely overlap.
TRIES_PER_PAIR = 4
# COLMAP camera models without distortion: their keypoints are normalized by K alone.
PINHOLE_MODELS = ("SIMPLE_PINHOLE", "PINHOLE")


@dataclass
class PosedImage:
    name: str
    path: Path
    K: np.ndarray  # (3, 3) OpenCV pixel convention: the first pixel's centre at (0, 0), as SIFT reports
    R: np.ndarray  # (3, 3) world → camera
    t: np.ndarray  # (3,)
    # COLMAP camera with distortion (model name, width, height, params): keypoints are undistorted through it.
    colmap_camera: tuple[str, int, int, list[float]] | None = None

    def center(self) -> np.ndarray:
        return -self.R.T @ self.t


@dataclass
class PosedScene:
    name: str
    images: list[PosedImage]
    license: str = "not stated"
    kind: str = ""
    source: str = ""


@dataclass
class SceneSplit:
    train: list[str]
    val: list[str]


# --------------------------------------------------------------------------- reading


def _corner_to_center(K: np.ndarray) -> np.ndarray:
    """K with the pixel grid's corner at (0, 0) (COLMAP) → K for OpenCV's pixel centres at (0, 0)."""
    K = np.array(K, dtype=np.float64)
    K[0, 2] -= 0.5
    K[1, 2] -= 0.5
    return K


def read_posed_folder(folder: str | Path) -> PosedScene:
    """One ``<scene>/cameras.json`` + ``<scene>/images/`` folder; images whose file is missing are left out."""
    folder = Path(folder)
    meta = json.loads((folder / "cameras.json").read_text())
    origin = meta.get("pixel_origin", "corner")
    if origin not in ("corner", "center"):
        raise ValueError(f"{folder}/cameras.json: pixel_origin must be corner or center, got {origin!r}")
    images = []
    for name in sorted(meta["images"]):
        cam = meta["images"][name]
        path = folder / "images" / name
        if not path.is_file():
            print(f"{folder.name}: {name} is missing, left out", file=sys.stderr)
            continue
        K = np.asarray(cam["K"], dtype=np.float64).reshape(3, 3)
        images.append(PosedImage(name, path, _corner_to_center(K) if origin == "corner" else K,
                                 np.asarray(cam["R"], np.float64).reshape(3, 3),
                                 np.asarray(cam["t"], np.float64).reshape(3)))
    return PosedScene(folder.name, images, str(meta.get("license", "not stated")), str(meta.get("kind", "")),
                      str(meta.get("source", "")))


def find_scenes(root: str | Path) -> list[PosedScene]:
    """``root`` itself when it holds cameras.json, else every sub-folder that does, by name."""
    root = Path(root)
    if (root / "cameras.json").is_file():
        return [read_posed_folder(root)]
    scenes = [read_posed_folder(p.parent) for p in sorted(root.glob("*/cameras.json"))]
    if not scenes:
        raise FileNotFoundError(f"no cameras.json in {root} or its sub-folders")
    return scenes


def read_colmap_model(model: str | Path, images: str | Path, name: str | None = None) -> PosedScene:
    """The registered images of a COLMAP model (pycolmap, the optional `colmap` extra) as a posed scene. Its
    license, kind and source come from a ``source.json`` beside the images folder (the realtrain layout of
    unposed collections) when there is one."""
    pycolmap = require_pycolmap()
    rec = pycolmap.Reconstruction(str(model))
    images = Path(images)
    out = []
    for _, im in sorted(rec.images.items(), key=lambda kv: kv[1].name):
        if not im.has_pose:
            continue
        path = images / im.name
        if not path.is_file():
            print(f"{im.name} is not in {images}, left out", file=sys.stderr)
            continue
        cam = rec.cameras[im.camera_id]
        T = np.asarray(im.cam_from_world().matrix(), dtype=np.float64)
        model_name = cam.model.name
        distorted = None if model_name in PINHOLE_MODELS else (
            model_name, int(cam.width), int(cam.height), [float(v) for v in cam.params])
        out.append(PosedImage(im.name, path, _corner_to_center(cam.calibration_matrix()), T[:, :3], T[:, 3],
                              distorted))
    collection = images.resolve().parent
    meta_file = collection / "source.json"
    meta = json.loads(meta_file.read_text()) if meta_file.is_file() else {}
    source = f"{meta['source']}, reconstructed as {model}" if "source" in meta else str(model)
    return PosedScene(name or collection.name, out, str(meta.get("license", "not stated")),
                      str(meta.get("kind", "colmap")), source)


# --------------------------------------------------------------------------- pairs and splits


def rotation_angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def scene_rng(seed: int, scene: str) -> np.random.Generator:
    """A scene's own stream, keyed by its name: its pairs do not depend on which other scenes are given."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), zlib.crc32(scene.encode())]))


def candidate_pairs(scene: PosedScene, seed: int, bins: Sequence[tuple[float, float]] = ROTATION_BINS
                    ) -> list[tuple[int, int]]:
    """Every pair (i, j) of the scene whose relative rotation lies in a bin [lo, hi), ordered round-robin
    over the bins, each bin in a seeded random order, and each pair's direction drawn at random. Pairs
    whose baseline is negligible against the camera spread (no epipolar geometry) are left out."""
    rng = scene_rng(seed, scene.name)
    ims = scene.images
    centers = np.array([im.center() for im in ims]) if ims else np.zeros((0, 3))
    spread = float(np.median(np.linalg.norm(centers - np.median(centers, 0), axis=1))) if len(ims) else 0.0
    per_bin: list[list[tuple[int, int]]] = [[] for _ in bins]
    for i in range(len(ims)):
        for j in range(i + 1, len(ims)):
            if np.linalg.norm(centers[i] - centers[j]) <= 1e-6 * max(spread, 1e-12):
                continue
            angle = rotation_angle_deg(ims[j].R @ ims[i].R.T)
            for b, (lo, hi) in enumerate(bins):
                if lo <= angle < hi:
                    per_bin[b].append((i, j))
                    break
    queues = []
    for pairs in per_bin:
        order = rng.permutation(len(pairs))
        flip = rng.random(len(pairs)) < 0.5
        queues.append([(pairs[k][1], pairs[k][0]) if f else pairs[k] for k, f in zip(order, flip, strict=True)])
    out = []
    for r in range(max((len(q) for q in queues), default=0)):
        out += [q[r] for q in queues if r < len(q)]
    return out


def kind_group(kind: str) -> str:
    """The coarse kind of a scene ("object", "indoor", "outdoor", ...): its kind's first word."""
    return (kind.split() or ["unknown"])[0].lower()


def split_scenes(scenes: Sequence[PosedScene], seed: int, val_scenes: Sequence[str] | None = None,
                 val_fraction: float = 0.0) -> SceneSplit:
    """Scenes for validation: those named, else round(``val_fraction`` × scenes) drawn by ``seed`` and
    stratified by kind (largest remainder over ``kind_group``, so the held-out set has the kinds of the
    whole); the rest for training. A scene is in one of the two, never both."""
    names = [s.name for s in scenes]
    if len(set(names)) != len(names):
        raise ValueError(f"scene names repeat: {sorted(n for n in set(names) if names.count(n) > 1)}")
    if val_scenes:
        unknown = sorted(set(val_scenes) - set(names))
        if unknown:
            raise ValueError(f"--val-scenes not among the scenes: {', '.join(unknown)}")
        val = set(val_scenes)
    else:
        if not 0.0 <= val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction!r}")
        k = int(round(val_fraction * len(scenes)))
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), 7]))
        groups: dict[str, list[str]] = {}
        for s in sorted(scenes, key=lambda s: s.name):
            groups.setdefault(kind_group(s.kind), []).append(s.name)
        keys = sorted(groups)
        share = np.array([k * len(groups[g]) / len(scenes) for g in keys])
        take = np.floor(share).astype(int)
        # Largest remainders first, ties broken by the seed.
        rest = np.lexsort((rng.random(len(keys)), -(share - take)))
        take[rest[: k - int(take.sum())]] += 1
        val = set()
        for g, n in zip(keys, take, strict=True):
            val.update(groups[g][q] for q in rng.permutation(len(groups[g]))[:n])
    return SceneSplit([n for n in names if n not in val], [n for n in names if n in val])


# --------------------------------------------------------------------------- matching and labels


def _normalized(image: PosedImage, pts: np.ndarray) -> np.ndarray:
    """Keypoints (M, 2) in OpenCV pixels → normalized camera coordinates (undistorted for COLMAP models with
    distortion, whose functions take COLMAP's pixel convention)."""
    if image.colmap_camera is None or len(pts) == 0:
        return normalize_points(pts, image.K)
    model, w, h, params = image.colmap_camera
    cam = require_pycolmap().Camera(model=model, width=w, height=h, params=params)
    return np.asarray(cam.cam_from_img(np.asarray(pts, np.float64) + 0.5), np.float64)


def _ideal_pixels(image: PosedImage, x: np.ndarray) -> np.ndarray:
    """Normalized coordinates back to pixels of the image's pinhole K (distortion removed)."""
    return x @ image.K[:2, :2].T + image.K[:2, 2]


@dataclass
class PosedJob:
    """Picklable per-scene job for the spawned pool: job j matches scene j's candidate pairs in order until
    ``pairs_per_scene`` of them have at least ``min_covisible`` matches within ``inlier_px``."""

    scenes: list[PosedScene]
    pairs_per_scene: int
    min_covisible: int = 15
    inlier_px: float = INLIER_PX
    outlier_px: float = OUTLIER_PX
    bins: tuple[tuple[float, float], ...] = ROTATION_BINS
    max_keypoints: int = 2000

    def __call__(self, seed: int, index: int) -> list[PairRecord]:
        scene = self.scenes[index]
        features: dict[int, tuple[np.ndarray, np.ndarray]] = {}

        def sift(i: int) -> tuple[np.ndarray, np.ndarray]:
            if i not in features:
                features[i] = detect_sift(read_image(scene.images[i].path, gray=True), self.max_keypoints)
            return features[i]

        records: list[PairRecord] = []
        candidates = candidate_pairs(scene, seed, self.bins)
        for i, j in candidates[: TRIES_PER_PAIR * self.pairs_per_scene]:
            if len(records) >= self.pairs_per_scene:
                break
            rec = self.pair(scene, i, j, sift(i), sift(j))
            if rec is not None:
                records.append(rec)
        return records

    def pair(self, scene: PosedScene, i: int, j: int, f1: tuple[np.ndarray, np.ndarray],
             f2: tuple[np.ndarray, np.ndarray]) -> PairRecord | None:
        """One labelled pair, or None when it has fewer than ``min_covisible`` GT-consistent matches."""
        a, b = scene.images[i], scene.images[j]
        m = match_features(*f1, *f2)
        if len(m) < max(self.min_covisible, 1):
            return None
        R = b.R @ a.R.T
        t = b.t - R @ a.t
        t = t / np.linalg.norm(t)  # the world scale is the source's: only the direction is geometry
        x = np.concatenate([_normalized(a, m.matches[:, :2]), _normalized(b, m.matches[:, 2:])], axis=1)
        pix = np.concatenate([_ideal_pixels(a, x[:, :2]), _ideal_pixels(b, x[:, 2:])], axis=1)
        d_px = sampson_distance_px_np(pix, R, t, a.K, b.K)
        labels, valid = pixel_labels(d_px, self.inlier_px, self.outlier_px)
        if int(labels.sum()) < self.min_covisible:
            return None
        n = len(x)
        extra = {"inlier_frac": float(labels.mean()), "ignored_frac": float((~valid).sum() / n),
                 "outlier_frac": float((valid & ~labels).sum() / n), "rotation_deg": rotation_angle_deg(R)}
        return PairRecord(x, symmetric_epipolar_distance_np(x, R, t), R, t, m.ratios, m.mutual, a.K, b.K,
                          ys_px=d_px, name=f"{scene.name}\t{a.name}\t{b.name}", extra=extra)


def file_stats(path: str | Path, inlier_px: float = INLIER_PX, outlier_px: float = OUTLIER_PX) -> dict:
    """Pooled label fractions and pairs per scene of a written file."""
    import h5py

    n = inl = ign = 0
    per_scene: dict[str, int] = {}
    with h5py.File(path, "r") as f:
        for k in f["ys_px"]:
            labels, valid = pixel_labels(np.asarray(f["ys_px"][k]).reshape(-1), inlier_px, outlier_px)
            n, inl, ign = n + len(labels), inl + int(labels.sum()), ign + int((~valid).sum())
            scene = f["names"][k][()].decode().split("\t")[0]
            per_scene[scene] = per_scene.get(scene, 0) + 1
    return {"matches": n, "inlier_frac": round(inl / max(n, 1), 4), "ignored_frac": round(ign / max(n, 1), 4),
            "outlier_frac": round((n - inl - ign) / max(n, 1), 4), "pairs_per_scene": dict(sorted(per_scene.items()))}


def parse_bins(text: str) -> tuple[tuple[float, float], ...]:
    """"5,15,30,45,60" → ((5, 15), (15, 30), (30, 45), (45, 60)): increasing edges in degrees."""
    edges = [float(v) for v in text.split(",") if v.strip()]
    bins = tuple(zip(edges[:-1], edges[1:], strict=True))
    if not bins or any(not (math.isfinite(a) and math.isfinite(b) and a < b) for a, b in bins):
        raise ValueError(f"bins must be at least two increasing edges in degrees, got {text!r}")
    return bins
