"""Putative matches the paper's way: OpenCV SIFT (up to 2000 keypoints) + plain nearest-neighbour matching.

Every NN match is kept; the Lowe ratio d1/d2 and the mutual-NN flag are returned beside it as side
information (the network's optional side channels), so the same sets serve the filter, the ratio test
baseline and training data. ``read_image`` is the one image reader of the commands.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np


def read_image(path: str | Path, gray: bool = False) -> np.ndarray:
    """An image file as an OpenCV uint8 array (BGR, or grayscale), or FileNotFoundError naming the path."""
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE if gray else cv2.IMREAD_COLOR)
    if img is None:
        raise FileNotFoundError(f"cannot read image {path}")
    return img


@dataclass
class PutativeMatches:
    matches: np.ndarray  # (N, 4) pixels x1, y1, x2, y2 (one per keypoint of image 1 with a neighbour)
    ratios: np.ndarray  # (N,) Lowe ratio d1/d2 in (0, 1]
    mutual: np.ndarray  # (N,) bool, mutual nearest neighbours

    def __len__(self) -> int:
        return len(self.matches)


def to_gray(image: np.ndarray) -> np.ndarray:
    if image.ndim == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    return image


def detect_sift(
    image: np.ndarray, max_keypoints: int = 2000, contrast_threshold: float = 1e-5
) -> tuple[np.ndarray, np.ndarray]:
    """SIFT keypoints (K, 2) and RootSIFT-free float32 descriptors (K, 128) of a uint8 image.

    A low contrast threshold lets the detector return up to ``max_keypoints`` on weakly textured images,
    as the OANet protocol's dumps do.
    """
    sift = cv2.SIFT_create(nfeatures=max_keypoints, contrastThreshold=contrast_threshold)
    kps, desc = sift.detectAndCompute(to_gray(image), None)
    if desc is None or len(kps) == 0:
        return np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32)
    pts = np.array([k.pt for k in kps], dtype=np.float32)
    # OpenCV can return slightly more than nfeatures (ties); keep the contract.
    return pts[:max_keypoints], desc[:max_keypoints].astype(np.float32)


def nn_match(desc1: np.ndarray, desc2: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Nearest neighbour of every descriptor of image 1 in image 2.

    Returns (idx1, idx2, ratio d1/d2, mutual flag). Needs ≥ 2 descriptors in image 2 for the ratio.
    """
    if len(desc1) == 0 or len(desc2) < 2:
        e = np.zeros(0, np.int64)
        return e, e, np.zeros(0, np.float32), np.zeros(0, bool)
    # Squared L2 via one GEMM (|a|² + |b|² − 2ab): ~10× faster than cv2.BFMatcher knnMatch + match on
    # 2000 × 2000 SIFT sets, which matters for generating rendered training data.
    a = np.ascontiguousarray(desc1, dtype=np.float32)
    b = np.ascontiguousarray(desc2, dtype=np.float32)
    d2 = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * (a @ b.T)
    np.maximum(d2, 0.0, out=d2)
    rows = np.arange(len(a))
    idx2 = d2.argmin(1)
    nn21 = d2.argmin(0)
    first = d2[rows, idx2].astype(np.float64)
    d2[rows, idx2] = np.inf
    second = d2.min(1).astype(np.float64)
    dist1, dist2 = np.sqrt(first), np.sqrt(second)
    ratio = np.where(dist2 > 0, dist1 / np.maximum(dist2, 1e-12), 1.0).clip(0.0, 1.0).astype(np.float32)
    idx1 = rows.astype(np.int64)
    mutual = nn21[idx2] == idx1
    return idx1, idx2.astype(np.int64), ratio, mutual


def match_images(image1: np.ndarray, image2: np.ndarray, max_keypoints: int = 2000) -> PutativeMatches:
    """SIFT on both images, then NN matching from image 1 to image 2 (all matches kept)."""
    return match_features(*detect_sift(image1, max_keypoints), *detect_sift(image2, max_keypoints))


def match_features(k1: np.ndarray, d1: np.ndarray, k2: np.ndarray, d2: np.ndarray) -> PutativeMatches:
    """NN matching of two images' ``detect_sift`` outputs: ``match_images`` for callers that detect once
    per image and match it in several pairs."""
    idx1, idx2, ratio, mutual = nn_match(d1, d2)
    matches = np.concatenate([k1[idx1], k2[idx2]], axis=1) if len(idx1) else np.zeros((0, 4), np.float32)
    return PutativeMatches(matches.astype(np.float64), ratio, mutual)


def ratio_mutual_mask(ratios: np.ndarray, mutual: np.ndarray, max_ratio: float = 0.8) -> np.ndarray:
    """Lowe's ratio test plus mutual NN: what users run today before MAGSAC++."""
    return (np.asarray(ratios) < max_ratio) & np.asarray(mutual, dtype=bool)
