"""Putative matches the paper's way: OpenCV SIFT (up to 2000 keypoints) + plain nearest-neighbour matching.

Every NN match is kept; the Lowe ratio d1/d2 and the mutual-NN flag are returned beside it as side
information (design §2), so the same sets serve the filter, the ratio test baseline and training data.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class PutativeMatches:
    kpts1: np.ndarray  # (N1, 2) pixels, all detected keypoints of image 1
    kpts2: np.ndarray  # (N2, 2)
    matches: np.ndarray  # (N, 4) pixels x1, y1, x2, y2 (one per keypoint of image 1 with a neighbour)
    ratios: np.ndarray  # (N,) Lowe ratio d1/d2 in (0, 1]
    mutual: np.ndarray  # (N,) bool, mutual nearest neighbours
    idx1: np.ndarray  # (N,) keypoint indices into kpts1
    idx2: np.ndarray  # (N,) keypoint indices into kpts2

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
    bf = cv2.BFMatcher(cv2.NORM_L2)
    knn = bf.knnMatch(desc1, desc2, k=2)
    idx1 = np.array([m[0].queryIdx for m in knn], dtype=np.int64)
    idx2 = np.array([m[0].trainIdx for m in knn], dtype=np.int64)
    d1 = np.array([m[0].distance for m in knn], dtype=np.float64)
    d2 = np.array([m[1].distance for m in knn], dtype=np.float64)
    ratio = np.where(d2 > 0, d1 / np.maximum(d2, 1e-12), 1.0).clip(0.0, 1.0).astype(np.float32)
    back = bf.match(desc2, desc1)
    nn21 = np.full(len(desc2), -1, dtype=np.int64)
    for m in back:
        nn21[m.queryIdx] = m.trainIdx
    mutual = nn21[idx2] == idx1
    return idx1, idx2, ratio, mutual


def match_images(image1: np.ndarray, image2: np.ndarray, max_keypoints: int = 2000) -> PutativeMatches:
    """SIFT on both images, then NN matching from image 1 to image 2 (all matches kept)."""
    k1, d1 = detect_sift(image1, max_keypoints)
    k2, d2 = detect_sift(image2, max_keypoints)
    idx1, idx2, ratio, mutual = nn_match(d1, d2)
    matches = np.concatenate([k1[idx1], k2[idx2]], axis=1) if len(idx1) else np.zeros((0, 4), np.float32)
    return PutativeMatches(k1, k2, matches.astype(np.float64), ratio, mutual, idx1, idx2)


def ratio_mutual_mask(ratios: np.ndarray, mutual: np.ndarray, max_ratio: float = 0.8) -> np.ndarray:
    """Lowe's ratio test plus mutual NN: what users run today before MAGSAC++."""
    return (np.asarray(ratios) < max_ratio) & np.asarray(mutual, dtype=bool)
