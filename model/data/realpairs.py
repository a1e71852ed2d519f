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
from model.pairs import GTPair, read_pairs


@dataclass
class LabelledSet:
    x: np.ndarray  # (N, 4) normalized
    ys: np.ndarray  # (N,) squared symmetric epipolar distance under GT
    ratios: np.ndarray
    mutual: np.ndarray
    pixels: np.ndarray  # (N, 4)


def label_pair(folder: str | Path, pair: GTPair, max_keypoints: int = 2000) -> LabelledSet:
    """SIFT + plain NN on a real pair, labelled with its GT pose."""
    folder = Path(folder)
    im1 = cv2.imread(str(folder / pair.name1), cv2.IMREAD_GRAYSCALE)
    im2 = cv2.imread(str(folder / pair.name2), cv2.IMREAD_GRAYSCALE)
    if im1 is None or im2 is None:
        raise FileNotFoundError(f"cannot read {pair.name1} / {pair.name2} in {folder}")
    pm = match_images(im1, im2, max_keypoints)
    x = normalize_correspondences(pm.matches, pair.K1, pair.K2)
    ys = symmetric_epipolar_distance_np(x, pair.R, pair.t) if len(x) else np.zeros(0)
    return LabelledSet(x, ys, pm.ratios, pm.mutual, pm.matches)


def real_sets(root: str | Path) -> dict[str, list[LabelledSet]]:
    """All pairs of every `<root>/<folder>/pairs.txt`, by folder name."""
    out: dict[str, list[LabelledSet]] = {}
    for pairs_file in sorted(Path(root).glob("*/pairs.txt")):
        out[pairs_file.parent.name] = [label_pair(pairs_file.parent, p) for p in read_pairs(pairs_file)]
    return out
