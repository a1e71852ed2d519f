"""The LGPL graph's k nearest neighbours in correspondence space: the C++ kernel (model/csrc/knn.cpp, O(N)
memory) and ``spatial_knn_ref``, the plain reference it equals exactly."""

from __future__ import annotations

import torch

from model.native import load
from model.scan import kernel_isa


def spatial_knn_ref(x: torch.Tensor, mask: torch.Tensor | None, k: int, chunk: int = 256) -> torch.Tensor:
    """Plain reference of ``spatial_knn``: exact brute force, ``chunk`` anchors at a time.

    Squared distances are ((d0² + d1²) + d2²) + d3² in fp32, each term rounded as written (the kernel's
    arithmetic), and each row is stably sorted, so ties go to the lower index. Non-finite distances and
    padded candidates never count; missing slots and every slot of a padded anchor hold the anchor itself.
    """
    B, N, _ = x.shape
    xf = x.float()
    valid = torch.ones(B, N, dtype=torch.bool, device=x.device) if mask is None else mask.bool()
    self_idx = torch.arange(N, device=x.device)
    out = self_idx[None, :, None].repeat(B, 1, k)
    kk = min(k, N)
    for a0 in range(0, N, chunk):
        e = xf[:, a0 : a0 + chunk, None, :] - xf[:, None, :, :]  # (B, c, N, 4)
        sq = e * e
        d = ((sq[..., 0] + sq[..., 1]) + sq[..., 2]) + sq[..., 3]
        d = d.masked_fill(~valid[:, None, :] | torch.isnan(d), float("inf"))
        dist, idx = torch.sort(d, dim=-1, stable=True)
        keep = torch.isfinite(dist[..., :kk]) & valid[:, a0 : a0 + chunk, None]
        out[:, a0 : a0 + chunk, :kk] = torch.where(keep, idx[..., :kk], self_idx[a0 : a0 + chunk, None])
    return out


def spatial_knn(x: torch.Tensor, mask: torch.Tensor | None, k: int) -> torch.Tensor:
    """Indices (B, N, k) of the k nearest correspondences in (x1, y1, x2, y2) space, self included.

    Sorted by (fp32 squared distance, index). Padded points are never neighbours; a set with fewer than k
    valid points repeats itself to fill (so a small set gives the same graph alone and padded), and padded
    anchors get themselves. ``mask`` must be a prefix mask (valid points first, as ``pad_batch`` builds it).
    CPU tensors run the C++ kernel, which gives exactly ``spatial_knn_ref``'s result.
    """
    B, N, _ = x.shape
    lengths = None
    if mask is not None:
        lengths = mask.sum(1, dtype=torch.int64)
        if not torch.equal(mask.bool(), torch.arange(N, device=mask.device)[None, :] < lengths[:, None]):
            raise ValueError("spatial_knn: mask must mark each set's valid points first (a prefix mask)")
    ext = load() if x.device.type == "cpu" else None
    if ext is None:
        return spatial_knn_ref(x, mask, k)
    isa = {"avx512": 2, "avx2": 1}.get(kernel_isa() or "", -1)
    # The reference also computes in fp32, so converting other dtypes first gives the same graph.
    return ext.knn(x.float().contiguous(), lengths, k, isa)
