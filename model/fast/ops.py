"""The fused inference ops (model/csrc/ops.cpp) in the plain network's terms: each function computes what
its namesake in ``model.network`` computes, in fewer memory passes and without autograd (no backward).
tests/test_fused_ops.py checks each against its plain twin."""

from __future__ import annotations

import torch

from model.fast.cache import eval_affine
from model.fast.ext import fused_ext, no_grad_needed
from model.network import CN_EPS, NormAct
from model.network import masked_mean as plain_masked_mean
from model.network import take_rows as plain_take_rows

_DTYPES = (torch.float32, torch.bfloat16)


def lengths_of(m: torch.Tensor | None, lengths: torch.Tensor | None = None) -> torch.Tensor | None:
    """(B,) int64 valid counts of a prefix mask (B, N, 1), or ``lengths`` where the caller has them already."""
    if lengths is not None or m is None:
        return lengths
    return m.sum(1).view(-1).to(torch.int64)


def take_rows(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``model.network.take_rows``: one copy pass."""
    if x.is_cpu and x.is_contiguous() and no_grad_needed(x):
        return fused_ext().take_rows(x, idx.contiguous())
    return plain_take_rows(x, idx)


def sequence_graph(order: torch.Tensor, nbr: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``model.network.sequence_graph`` in one call (indices: no gradient to keep)."""
    return tuple(fused_ext().sequence_graph(order.contiguous(), nbr.contiguous()))


def cast(x: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """``x.to(dtype)``; fp32 ↔ bf16 of (B, N, C) tensors through the vectorized op (PyTorch's is ~10× slower)."""
    if x.dtype == dtype:
        return x
    if x.dim() == 3 and dtype in _DTYPES and x.stride(-1) == 1 and x.dtype in _DTYPES and no_grad_needed(x):
        return fused_ext().cast(x, dtype == torch.bfloat16)
    return x.to(dtype)


def residual_add(x: torch.Tensor, y: torch.Tensor, scale: torch.Tensor | None = None,
                 bias: torch.Tensor | None = None, rows: torch.Tensor | None = None) -> torch.Tensor:
    """x + y·scale + bias with an fp32 residual stream ``x``; ``y`` may be a bf16 GEMM output. ``rows`` (B, N):
    x + take_rows(y·scale, rows), the branch taken back to x's order while adding."""
    if x.dtype == torch.float32:
        s = None if scale is None else scale.float().contiguous()
        b = None if bias is None else bias.float().contiguous()
        r = None if rows is None else rows.contiguous()
        return fused_ext().add_residual(x.contiguous(), y.contiguous(), b, s, r)
    branch = y if scale is None else y * scale
    out = x + (branch if rows is None else take_rows(branch, rows))
    return out if bias is None else out + bias


def norm_act(unit: NormAct, x: torch.Tensor, m: torch.Tensor | None, lengths: torch.Tensor | None = None,
             moments: list[torch.Tensor] | None = None, out_bf16: bool = False) -> torch.Tensor:
    """``unit(x, m)`` in eval mode, stored in bf16 with ``out_bf16``; ``moments``: x's [mean, var] where the
    GEMM that made x took them, else None."""
    scale, shift = eval_affine(unit.bn)
    return fused_ext().norm_act(x.contiguous(), lengths_of(m, lengths), scale, shift, CN_EPS, out_bf16,
                                moments or [])


def norm_affines(x: torch.Tensor, m: torch.Tensor | None, lengths: torch.Tensor | None, *units: NormAct,
                 moments: list[torch.Tensor] | None = None) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Each unit's eval-mode affine, y = relu(a x + s): [(a, s)] with (B, C) fp32 each, for units that all
    normalize x: one pass of moments for all of them, none with ``moments`` (x's, from the GEMM that made x)."""
    affines = [eval_affine(u.bn) for u in units]
    out = fused_ext().norm_coeffs(x.contiguous(), lengths_of(m, lengths), [a for a, _ in affines],
                                  [s for _, s in affines], CN_EPS, moments or [])
    return [(out[i], out[i + 1]) for i in range(0, len(out), 2)]


def masked_mean(x: torch.Tensor, m: torch.Tensor | None, lengths: torch.Tensor | None = None) -> torch.Tensor:
    """``model.network.masked_mean``; a bf16 x's by the fused moments, in fp32 (which a bf16 GEMM rounds as
    torch's mean would). fp32 keeps torch's summation order: a last-bit change there can flip CSLB's order."""
    if x.dim() == 3 and x.dtype == torch.bfloat16:
        return fused_ext().masked_moments(x.contiguous(), lengths_of(m, lengths))[0]
    return plain_masked_mean(x, m)
