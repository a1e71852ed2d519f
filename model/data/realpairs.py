"""Real image pairs with GT pose (SuperGlue/LoFTR pairs file, ``model/pairs.py``) → labelled SIFT + NN sets.

The one "image pair → SIFT + NN → normalized → labelled" pipeline: `corrmamba eval --pairs` and the data
figures (generated vs real distributions) both use ``label_pair``.
"""

from __future__ import annotations

import hashlib
import os
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from model.geometry import normalize_correspondences, symmetric_epipolar_distance_np
from model.matching import match_images, read_image
from model.pairs import GTPair, read_pairs


@dataclass
class LabelledSet:
    x: np.ndarray  # (N, 4) normalized
    ys: np.ndarray  # (N,) squared symmetric epipolar distance under GT
    ratios: np.ndarray
    mutual: np.ndarray
    pixels: np.ndarray  # (N, 4)


def cached_matches(
    path1: Path, path2: Path, cache_dir: Path | None, max_keypoints: int = 2000
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """SIFT + NN matches (pixels (N, 4), ratios, mutual) of an image pair, cached as .npz when
    ``cache_dir`` is given. The cache key covers both files' path, size and mtime and the keypoint budget,
    so an edited image is re-matched."""
    cache_file = None
    if cache_dir is not None:
        parts = []
        for p in (path1, path2):
            st = p.stat()
            parts.append(f"{p.resolve()}:{st.st_size}:{st.st_mtime_ns}")
        key = hashlib.sha1(("|".join(parts) + f"|sift{max_keypoints}").encode()).hexdigest()[:16]
        cache_file = Path(cache_dir) / f"{path1.stem}_{path2.stem}_{key}.npz"
        if cache_file.exists():
            z = np.load(cache_file)
            return z["matches"], z["ratios"], z["mutual"]
    m = match_images(read_image(path1, gray=True), read_image(path2, gray=True), max_keypoints)
    if cache_file is not None:
        cache_file.parent.mkdir(parents=True, exist_ok=True)
        # Atomic: a killed run never leaves a truncated entry. The temporary name is the writer's own, so two
        # evaluations matching the same pair at once both succeed (the last rename wins; both are equal).
        tmp = cache_file.with_name(f"{cache_file.stem}.{os.getpid()}.{threading.get_ident()}.tmp.npz")
        np.savez(tmp, matches=m.matches, ratios=m.ratios, mutual=m.mutual)
        tmp.replace(cache_file)
    return m.matches, m.ratios, m.mutual


def label_pair(folder: str | Path, pair: GTPair, max_keypoints: int = 2000,
               cache_dir: str | Path | None = None) -> LabelledSet:
    """SIFT + plain NN on a real pair (images relative to ``folder``), normalized with the pair's
    intrinsics and labelled with its GT pose."""
    folder = Path(folder)
    cache = None if cache_dir is None else Path(cache_dir)
    pix, ratios, mutual = cached_matches(folder / pair.name1, folder / pair.name2, cache, max_keypoints)
    x = normalize_correspondences(pix, pair.K1, pair.K2) if len(pix) else np.zeros((0, 4))
    ys = symmetric_epipolar_distance_np(x, pair.R, pair.t) if len(x) else np.zeros(0)
    return LabelledSet(x, ys, ratios, mutual, pix)


def real_sets(root: str | Path) -> dict[str, list[LabelledSet]]:
    """All pairs of every `<root>/<folder>/pairs.txt`, by folder name."""
    out: dict[str, list[LabelledSet]] = {}
    for pairs_file in sorted(Path(root).glob("*/pairs.txt")):
        out[pairs_file.parent.name] = [label_pair(pairs_file.parent, p) for p in read_pairs(pairs_file)]
    return out
