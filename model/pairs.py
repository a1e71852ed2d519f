"""Pairs-with-ground-truth files of SuperGlue/LoFTR.

One line a pair: ``imgA imgB rotA rotB KA(9) KB(9) T_AB(16)``; K row-major, T_AB (4×4, row-major) maps
camera-A coordinates to camera-B coordinates, i.e. x_B = R·x_A + t (our pose convention). Image paths are
relative to the images folder. Blank lines and lines starting with ``#`` are skipped.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

_FIELDS = 2 + 2 + 9 + 9 + 16


@dataclass
class GTPair:
    name1: str
    name2: str
    K1: np.ndarray  # (3, 3)
    K2: np.ndarray  # (3, 3)
    R: np.ndarray  # (3, 3) camera 1 → camera 2
    t: np.ndarray  # (3,)
    rot1: int = 0  # EXIF-style rotations in multiples of 90° (must be 0 here, see read_pairs)
    rot2: int = 0

    @property
    def label(self) -> str:
        return f"{self.name1} {self.name2}"


def parse_pair_line(line: str, lineno: int = 0) -> GTPair:
    """Parses one line of a pairs file; raises ValueError naming the line when it is malformed."""
    tok = line.split()
    if len(tok) < _FIELDS:
        raise ValueError(
            f"pairs line {lineno}: expected {_FIELDS} fields (imgA imgB rotA rotB KA(9) KB(9) T_AB(16)), "
            f"got {len(tok)}"
        )
    try:
        rot1, rot2 = int(tok[2]), int(tok[3])
        nums = np.array([float(v) for v in tok[4:_FIELDS]], dtype=np.float64)
    except ValueError as exc:
        raise ValueError(f"pairs line {lineno}: non-numeric field ({exc})") from None
    if not np.all(np.isfinite(nums)):
        raise ValueError(f"pairs line {lineno}: NaN or Inf in intrinsics/pose")
    K1 = nums[0:9].reshape(3, 3)
    K2 = nums[9:18].reshape(3, 3)
    T = nums[18:34].reshape(4, 4)
    return GTPair(tok[0], tok[1], K1, K2, T[:3, :3].copy(), T[:3, 3].copy(), rot1, rot2)


def read_pairs(path: str | Path, max_pairs: int | None = None) -> list[GTPair]:
    """All pairs of a pairs-with-GT file (the first ``max_pairs`` when given).

    In-plane EXIF rotations (rotA/rotB ≠ 0, used by ScanNet/MegaDepth lists of SuperGlue) are rejected:
    our evaluation uses images at their stored size, and silently ignoring a rotation would corrupt the GT.
    """
    pairs: list[GTPair] = []
    for i, raw in enumerate(Path(path).read_text().splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        p = parse_pair_line(line, i)
        if p.rot1 % 4 or p.rot2 % 4:
            raise ValueError(f"pairs line {i}: in-plane rotations ({p.rot1}, {p.rot2}) are not supported")
        pairs.append(p)
        if max_pairs is not None and len(pairs) >= max_pairs:
            break
    return pairs


def find_pair(pairs_file: str | Path, image1: Path, image2: Path) -> GTPair:
    """The GT line of a pairs-with-GT file for this image pair, matched by path relative to the file's
    folder or by file name. A line listed the other way round is inverted. Returns a GTPair oriented
    image1 → image2, or raises ValueError."""
    root = Path(pairs_file).parent

    def same(name: str, img: Path) -> bool:
        return (root / name).resolve() == img.resolve() or Path(name).name == img.name

    for p in read_pairs(pairs_file):
        if same(p.name1, image1) and same(p.name2, image2):
            return p
        if same(p.name1, image2) and same(p.name2, image1):
            return GTPair(p.name2, p.name1, p.K2, p.K1, p.R.T, -p.R.T @ p.t)
    raise ValueError(f"{image1.name} / {image2.name} not listed in {pairs_file}")
