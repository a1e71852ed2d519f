"""PyTorch access to OANet-format HDF5 dumps (ours, or a YFCC100M / SUN3D dump a user brings).

Items are variable-size sets; ``collate_padded`` pads to the largest N of a batch with a validity mask, and
``BucketBatchSampler`` groups sets of similar N so that little is padded.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence

import h5py
import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from model.geometry import INLIER_PX, INLIER_THRESHOLD, OUTLIER_PX, essential_from_pose, pixel_labels


class CorrespondenceDataset(Dataset):
    """One item per pair: ``x`` (N, 4), ``side`` (N, 3) = [ratio, mutual, available], ``ys`` (N,),
    ``labels`` (N,) = ys < ``label_threshold`` (default ``geometry.INLIER_THRESHOLD``, 1e-4, what every
    report counts as correct), ``label_mask`` (N,) bool, ``R`` (3, 3), ``t`` (3,), ``E`` (3, 3) = [t]ₓR,
    ``index``. A file with pixel distances (``ys_px``, posed photographs) labels by them instead
    (``geometry.pixel_labels``): inlier at ≤ ``inlier_px``, outlier at ≥ ``outlier_px``, and the matches
    between have ``label_mask`` False, which the classification loss leaves out; elsewhere it is all True.

    ``max_n``: sets larger than this are randomly subsampled, a different subset at every draw: the stream
    is seeded by (``seed``, ``stream``, ``set_epoch``'s epoch, item, the item's draw count), so a run is
    reproducible, two copies of one file (``stream`` 0 and 1) draw different subsets, and a resumed run
    (draw counts back at 0, a new epoch) does not replay the first draws. ``augment``: each draw also
    turns each image about its optical axis by its own random angle (probability ``ROLL_P``, up to
    ±``ROLL_MAX``): R → Rz₂ R Rz₁ᵀ, t → Rz₂ t, which leaves every epipolar distance, hence every label,
    unchanged, and shows the filter the in-plane rotations of handheld cameras. ``side_channels=False`` or a
    file without ratios/mutuals yields available = 0 and zeros. The HDF5 file is opened lazily in each
    DataLoader worker (h5py handles must not cross fork).
    """

    ROLL_P, ROLL_MAX = 0.5, math.pi / 6

    def __init__(
        self, path: str, max_n: int | None = None, side_channels: bool = True, seed: int = 0, stream: int = 0,
        augment: bool = False, label_threshold: float = INLIER_THRESHOLD, inlier_px: float = INLIER_PX,
        outlier_px: float = OUTLIER_PX,
    ) -> None:
        if not label_threshold > 0:
            raise ValueError(f"label_threshold must be > 0, got {label_threshold!r}")
        pixel_labels(np.zeros(0), inlier_px, outlier_px)  # checks the band
        self.inlier_px, self.outlier_px = float(inlier_px), float(outlier_px)
        self.path, self.max_n, self.side_channels, self.seed = str(path), max_n, side_channels, seed
        self.label_threshold = float(label_threshold)
        self.stream, self.augment, self.epoch = stream, augment, 0
        self._file: h5py.File | None = None
        with h5py.File(self.path, "r") as f:
            for g in ("xs", "ys", "Rs", "ts"):
                if g not in f:
                    raise ValueError(f"{self.path}: not an OANet dump (group {g!r} missing)")
            self.keys = sorted(f["xs"].keys(), key=lambda k: (len(k), k))
            self.lengths = [int(f["xs"][k].shape[-2]) for k in self.keys]
            self.has_side = "ratios" in f and "mutuals" in f
            self.has_px = "ys_px" in f
        self._draws = np.zeros(len(self.keys), np.int64)

    def __len__(self) -> int:
        return len(self.keys)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def _h5(self) -> h5py.File:
        if self._file is None:
            self._file = h5py.File(self.path, "r")
        return self._file

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_file"] = None
        return state

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        f, k = self._h5(), self.keys[i]
        x = np.asarray(f["xs"][k], dtype=np.float32).reshape(-1, 4)
        ys = np.asarray(f["ys"][k], dtype=np.float32).reshape(-1)
        n = len(x)
        side = np.zeros((n, 3), np.float32)
        if self.side_channels and self.has_side and k in f["ratios"] and k in f["mutuals"]:
            side[:, 0] = np.asarray(f["ratios"][k], dtype=np.float32).reshape(-1)
            side[:, 1] = np.asarray(f["mutuals"][k], dtype=np.float32).reshape(-1)
            side[:, 2] = 1.0
        if self.has_px and k in f["ys_px"]:
            labels, label_mask = pixel_labels(np.asarray(f["ys_px"][k]).reshape(-1), self.inlier_px, self.outlier_px)
        else:
            labels, label_mask = ys < self.label_threshold, np.ones(n, bool)
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, self.stream, self.epoch, i,
                                                            int(self._draws[i])]))
        self._draws[i] += 1
        if self.max_n is not None and n > self.max_n:
            keep = np.sort(rng.choice(n, self.max_n, replace=False))
            x, ys, side, labels, label_mask = x[keep], ys[keep], side[keep], labels[keep], label_mask[keep]
        R = np.asarray(f["Rs"][k], dtype=np.float64).reshape(3, 3)
        t = np.asarray(f["ts"][k], dtype=np.float64).reshape(3)
        if self.augment and rng.random() < self.ROLL_P:
            a1, a2 = rng.uniform(-self.ROLL_MAX, self.ROLL_MAX, 2)
            Q1, Q2 = _roll(a1), _roll(a2)
            x = np.concatenate([x[:, :2] @ Q1[:2, :2].T, x[:, 2:] @ Q2[:2, :2].T], 1).astype(np.float32)
            R, t = Q2 @ R @ Q1.T, Q2 @ t
        R = torch.from_numpy(R.astype(np.float32))
        t = torch.from_numpy(t.astype(np.float32))
        return {
            "x": torch.from_numpy(x),
            "side": torch.from_numpy(side),
            "ys": torch.from_numpy(ys),
            "labels": torch.from_numpy(labels.astype(np.float32)),
            "label_mask": torch.from_numpy(label_mask),
            "R": R,
            "t": t,
            "E": essential_from_pose(R, t),
            "index": torch.tensor(i),
        }


def _roll(angle: float) -> np.ndarray:
    """Rotation about the optical axis (z) by ``angle`` radians."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def collate_padded(items: Sequence[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Pads per-point tensors to the batch's largest N with zeros; ``mask`` (B, Nmax) marks real points.
    ``label_mask`` (False where padded) when every item has one."""
    B = len(items)
    nmax = max(int(it["x"].shape[0]) for it in items)
    out: dict[str, torch.Tensor] = {
        "x": torch.zeros(B, nmax, 4),
        "side": torch.zeros(B, nmax, 3),
        "labels": torch.zeros(B, nmax),
        "ys": torch.zeros(B, nmax),
        "mask": torch.zeros(B, nmax, dtype=torch.bool),
    }
    for b, it in enumerate(items):
        n = int(it["x"].shape[0])
        for key in ("x", "side", "labels", "ys"):
            out[key][b, :n] = it[key]
        out["mask"][b, :n] = True
    if all("label_mask" in it for it in items):
        out["label_mask"] = torch.zeros(B, nmax, dtype=torch.bool)
        for b, it in enumerate(items):
            out["label_mask"][b, : int(it["x"].shape[0])] = it["label_mask"]
    for key in ("R", "t", "E", "index"):
        if all(key in it for it in items):
            out[key] = torch.stack([it[key] for it in items])
    return out


class BucketBatchSampler(Sampler[list[int]]):
    """Batches of indices whose set sizes are close: items are sorted by length (with ``shuffle``, by length
    times a random factor within ±``spread`` so batch composition changes between epochs), cut into
    batches, and the batches shuffled. Call ``set_epoch`` for a new order each epoch."""

    def __init__(self, lengths: Sequence[int], batch_size: int, shuffle: bool = True, seed: int = 0,
                 drop_last: bool = False, spread: float = 0.05) -> None:
        if batch_size < 1:
            raise ValueError("batch_size must be >= 1")
        self.lengths = np.asarray(lengths, dtype=np.int64)
        self.batch_size, self.shuffle, self.seed, self.drop_last = batch_size, shuffle, seed, drop_last
        self.spread = spread
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def _batches(self) -> list[list[int]]:
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, self.epoch]))
        n = len(self.lengths)
        if self.shuffle:
            key = self.lengths * np.exp(rng.uniform(-self.spread, self.spread, n))
            order = np.lexsort((rng.random(n), key))  # random among equal keys
        else:
            order = np.argsort(self.lengths, kind="stable")
        batches = [order[i : i + self.batch_size].tolist() for i in range(0, n, self.batch_size)]
        if self.drop_last and batches and len(batches[-1]) < self.batch_size:
            batches.pop()
        if self.shuffle:
            batches = [batches[j] for j in rng.permutation(len(batches))]
        return batches

    def __iter__(self) -> Iterator[list[int]]:
        yield from self._batches()

    def __len__(self) -> int:
        n = len(self.lengths)
        return n // self.batch_size if self.drop_last else math.ceil(n / self.batch_size)
