"""Real image pairs with GT pose (SuperGlue/LoFTR pairs file, design §5) → SIFT + NN sets with labels.

Used to compare the generated data with real matches (figures) and as a reference distribution.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from model.geometry import normalize_correspondences, symmetric_epipolar_distance_np
from model.matching import match_images

INLIER_THRESHOLD = 1e-4  # squared symmetric epipolar distance, normalized coordinates (design §2)


@dataclass
class PairGT:
    image1: str
    image2: str
    K1: np.ndarray
    K2: np.ndarray
    R: np.ndarray  # camera 1 → camera 2
    t: np.ndarray  # (3,)


@dataclass
class LabelledSet:
    x: np.ndarray  # (N, 4) normalized
    ys: np.ndarray  # (N,) squared symmetric epipolar distance under GT
    ratios: np.ndarray
    mutual: np.ndarray
    pixels: np.ndarray  # (N, 4)


def read_pairs_file(path: str | Path) -> list[PairGT]:
    """Parses `imgA imgB rotA rotB KA(9) KB(9) T_AB(16)` lines (rotation flags must be 0)."""
    pairs = []
    for line in Path(path).read_text().splitlines():
        parts = line.split()
        if len(parts) < 38:
            continue
        vals = np.array(parts[4:38], dtype=np.float64)
        T = vals[18:34].reshape(4, 4)
        pairs.append(PairGT(parts[0], parts[1], vals[:9].reshape(3, 3), vals[9:18].reshape(3, 3),
                            T[:3, :3], T[:3, 3].copy()))
    return pairs


def label_pair(folder: str | Path, pair: PairGT, max_keypoints: int = 2000) -> LabelledSet:
    """SIFT + plain NN on a real pair, labelled with its GT pose."""
    folder = Path(folder)
    im1 = cv2.imread(str(folder / pair.image1), cv2.IMREAD_GRAYSCALE)
    im2 = cv2.imread(str(folder / pair.image2), cv2.IMREAD_GRAYSCALE)
    if im1 is None or im2 is None:
        raise FileNotFoundError(f"cannot read {pair.image1} / {pair.image2} in {folder}")
    pm = match_images(im1, im2, max_keypoints)
    x = normalize_correspondences(pm.matches, pair.K1, pair.K2)
    ys = symmetric_epipolar_distance_np(x, pair.R, pair.t) if len(x) else np.zeros(0)
    return LabelledSet(x, ys, pm.ratios, pm.mutual, pm.matches)


def real_sets(root: str | Path) -> dict[str, list[LabelledSet]]:
    """All pairs of every `<root>/<folder>/pairs.txt`, by folder name."""
    out: dict[str, list[LabelledSet]] = {}
    for pairs_file in sorted(Path(root).glob("*/pairs.txt")):
        out[pairs_file.parent.name] = [label_pair(pairs_file.parent, p) for p in read_pairs_file(pairs_file)]
    return out
