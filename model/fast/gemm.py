"""The inference GEMMs: the plain model's weights packed for the extension's kernels, cached on their
modules, and the GEMM calls on them. fp32 runs every GEMM on ``linear_f32`` (bias, residual, norm unit and
output moments inside the GEMM, on the kernels' own team, where torch's BLAS call would need a pass for
each); bf16 runs the extension's bf16 GEMMs (AMX tiles, or AVX512_BF16 dot products on the same tiles);
int8 is bf16 with every layer's weight quantized per output column (``use_int8_gemms``): the same calls,
whose products then run on VPDPBUSD with each row of x quantized as it is staged (model/csrc/amx.cpp).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import torch
import torch.nn as nn
import torch.nn.functional as F

from model.fast.cache import derived, frozen_hit
from model.fast.ext import bf16_gemm_ext, fused_ext, int8_gemm_ext, no_grad_needed
from model.fast.ops import cast, residual_add
from model.network import LGPL, OAFilter, OrderAwareBlock


class AmxWeight(NamedTuple):
    """A bf16 weight packed into AMX tiles (``amx_pack``), or an int8 one (``i8_pack``), with its output
    width: the extension's bf16 GEMMs take either."""

    tiles: torch.Tensor
    n_out: int


class F32Weight(NamedTuple):
    """An fp32 weight as ``linear_f32`` reads it: Wᵀ zero-padded (``padded_t``), with its output width."""

    wt: torch.Tensor
    n_out: int


Packed = AmxWeight | F32Weight


def tile_multiple(n: int) -> int:
    """n rounded up to the AMX tiles' 32 (a K or output extent); the padding is zeros that callers mask."""
    return -(-n // 32) * 32


def padded_t(w: torch.Tensor) -> torch.Tensor:
    """Wᵀ (K, n) zero-padded to a multiple of 16 columns, the layout of ``linear_f32``."""
    n, K = w.shape
    wt = torch.zeros(K, -(-n // 16) * 16, dtype=torch.float32)
    wt[:, :n] = w.detach().t()
    return wt


# --------------------------------------------------------------------------- packed weights

_INT8 = "_int8_gemms"


def use_int8_gemms(model: nn.Module) -> nn.Module:
    """Packs the layers' weights of a bf16 ``model`` (``set_compute_dtype``) to int8 from now on (the dtype
    "int8"), but for the CSLB scorers and the inlier predictors; where this CPU lacks the int8 GEMMs
    (``int8_gemm_ext``), a ValueError. Operands made per call (the order-aware block's point features and
    clusters) stay bf16."""
    if int8_gemm_ext() is None:
        raise ValueError("dtype int8 needs the extension's int8 GEMMs (AVX512_VNNI beside AVX512_BF16), which "
                         "this CPU or the ISA cap lacks; --dtype auto picks what it has")
    # Kept bf16: each layer's CSLB scorer, whose scores set the scan order by a sort, and its inlier predictor,
    # the output (with them in int8 too, fox's AUC@5 moved by 0.36 from fp32's; kept, by 0.23).
    keep = {id(m) for layer in model.layers for part in (layer.cslb, layer.predictor) for m in part.modules()}
    for mod in model.modules():
        mod.__dict__[_INT8] = id(mod) not in keep
    return model


def int8_gemms(owner: nn.Module) -> bool:
    """Whether ``owner``'s weights are packed to int8 (``use_int8_gemms``)."""
    return owner.__dict__.get(_INT8, False)


def _slot(owner: nn.Module, slot: str) -> str:
    """The cache slot of ``owner``'s packed weight: int8 and bf16 copies are kept apart."""
    return slot + ":int8" if int8_gemms(owner) else slot


def packable(w: torch.Tensor) -> bool:
    """Whether ``w`` may be packed: no gradient wanted, and a version counter to key the cache on."""
    return w.is_cpu and no_grad_needed(w) and not w.is_inference()


def packed_weight(owner: nn.Module, slot: str, sources: tuple[torch.Tensor, ...], make: Callable[[], torch.Tensor]
                  ) -> Packed | None:
    """The pre-packed copy of the GEMM weight ``make()``, built from ``sources`` and cached on ``owner`` until a
    source changes: fp32 for ``linear_f32``, bf16 with K % 32 == 0 in AMX tiles; None where the plain GEMM
    must run."""
    slot = _slot(owner, slot)
    hit = frozen_hit(owner, slot)
    if hit is not None:
        return hit
    if not all(packable(t) for t in sources):
        return None
    if sources[0].dtype == torch.float32 and fused_ext() is not None:
        return derived(owner, slot, sources, lambda: _f32_weight(make()))
    if sources[0].dtype != torch.bfloat16 or bf16_gemm_ext() is None or make().shape[1] % 32:
        return None
    return derived(owner, slot, sources, lambda: tile_weight(owner, make().contiguous()))


def _f32_weight(w: torch.Tensor) -> F32Weight:
    return F32Weight(padded_t(w), w.shape[0])


def tile_weight(owner: nn.Module, w: torch.Tensor) -> AmxWeight:
    """``w`` (n_out, K) packed for the extension's bf16 GEMMs: int8 where ``owner`` says so (``int8_gemms``),
    else bf16 tiles."""
    if int8_gemms(owner):
        ext = int8_gemm_ext()
        if ext is None:  # the ISA cap was lowered after use_int8_gemms
            raise RuntimeError("int8 GEMMs are above this process's ISA level now")
        return AmxWeight(ext.i8_pack(w), w.shape[0])
    return AmxWeight(bf16_gemm_ext().amx_pack(w), w.shape[0])


def packed(lin: nn.Linear) -> Packed | None:
    """The layer's weight as its inference GEMM reads it (``packed_weight``; None where the plain GEMM runs)."""
    return packed_weight(lin, "weight", (lin.weight,), lambda: lin.weight)


def amx_weight(lin: nn.Linear) -> AmxWeight | None:
    """The weight in AMX tiles where the layer's GEMM runs on them (bf16 on the extension's GEMMs), else None;
    kept on a frozen layer (~70 calls a forward)."""
    hit = lin.__dict__.get("_amx_weight")
    if hit is not None:
        return hit
    w = packed(lin)
    if not isinstance(w, AmxWeight):
        return None
    if lin.__dict__.get("_frozen"):
        lin.__dict__["_amx_weight"] = w
    return w


# --------------------------------------------------------------------------- GEMM calls


def f32_linear(x: torch.Tensor, w: F32Weight, bias: torch.Tensor | None, residual: torch.Tensor | None = None,
               pre: tuple[torch.Tensor, torch.Tensor] | None = None, moments: bool = False,
               lengths: torch.Tensor | None = None, softmax: bool = False):
    """residual + pre(x)·Wᵀ + bias in fp32 by ``linear_f32``, x (..., K) fp32; ``pre`` (a, s) (B, K) each:
    relu(x a + s) read in place of x (a norm unit, ``norm_affines``; x (B, N, K)). With ``moments``, returns
    (y, [mean, var] of y over each set's first ``lengths`` rows); with ``softmax``, each row of y's softmax
    over all its columns, made in the GEMM (not with moments)."""
    lead = x.shape[:-1]
    if x.dim() == 3 or x.stride(-1) != 1:  # (B, N, K) per set, contiguous; else rows, which may be strided
        x = x.contiguous()
    if x.dim() != 3:
        x = x.reshape(-1, x.shape[-1])
    add = None if residual is None else residual.contiguous().view(*x.shape[:-1], w.n_out)
    b = None if bias is None else bias.float().contiguous()
    a, s = pre if pre is not None else (None, None)
    out = fused_ext().linear_f32(x, w.wt, w.n_out, b, add, a, s, moments, lengths, softmax=softmax)
    y = out[0].view(*lead, w.n_out)
    return (y, out[1:]) if moments else y


def packed_linear(x: torch.Tensor, w: Packed, bias: torch.Tensor | None, residual: torch.Tensor | None = None
                  ) -> torch.Tensor:
    """x·Wᵀ + bias with a ``packed_weight``, in bf16 (fp32 for an ``F32Weight``); with an fp32 ``residual``,
    residual + x·Wᵀ + bias in fp32 (fused into the GEMM's epilogue, before any rounding)."""
    if isinstance(w, F32Weight):
        add = residual if residual is not None and residual.dtype == torch.float32 else None
        y = f32_linear(x, w, bias, add)
        return y if residual is None or add is not None else residual_add(residual, y)
    add = None if residual is None else residual.contiguous()
    return bf16_gemm_ext().amx_linear(x.contiguous(), w.tiles, w.n_out, bias, add, residual is None)


def amx_linear(lin: nn.Linear, w: AmxWeight, x: torch.Tensor, residual: torch.Tensor | None = None,
               moments: bool = False, norm: tuple[torch.Tensor, torch.Tensor, float] | None = None,
               lengths: torch.Tensor | None = None, x_moments: list[torch.Tensor] | None = None):
    """lin(x) (+ residual) on the AMX tiles, x (B, N, K) contiguous; ``norm`` (scale, shift, eps): a norm
    unit's eval-mode affine made inside the same call as the GEMM's prologue. The epilogue adds the residual
    and stores the sum in the residual's dtype (bf16 without one). With ``moments``: (y, [mean, var] of y)."""
    amx = bf16_gemm_ext()
    add = None if residual is None else residual.contiguous()
    out_bf16 = residual is None or residual.dtype == torch.bfloat16
    if norm is not None:
        scale, shift, eps = norm
        out = amx.amx_norm_linear(x, w.tiles, w.n_out, lin.bias, add, out_bf16, lengths, scale, shift, eps,
                                  x_moments or [], moments)
        return (out[0], out[1:]) if moments else out[0]
    if not moments:
        return amx.amx_linear(x, w.tiles, w.n_out, lin.bias, add, out_bf16)
    y, mean, var = amx.amx_linear_moments(x, w.tiles, w.n_out, lin.bias, add, out_bf16, None, None, lengths)
    return y, [mean, var]


def linear(lin: nn.Linear, x: torch.Tensor, residual: torch.Tensor | None = None) -> torch.Tensor:
    """``lin(x, residual)`` (``model.network.Linear``) on the inference GEMMs."""
    w = amx_weight(lin)
    if w is not None and x.is_contiguous():
        # The GEMM rounds fp32 rows to bf16 as it stages them: no converted copy of x is written.
        return amx_linear(lin, w, x, residual)
    x = cast(x, lin.weight.dtype)
    w = packed(lin)
    if w is not None and (residual is None or residual.dtype == torch.float32):
        return packed_linear(x, w, lin.bias, residual)
    y = F.linear(x, lin.weight, lin.bias) if w is None else packed_linear(x, w, lin.bias)
    return y if residual is None else residual_add(residual, y)


# --------------------------------------------------------------------------- the blocks' own GEMM operands


def lgpl_weights(lg: LGPL) -> tuple[Packed | None, Packed | None]:
    """LGPL's packed weights: the anchor's Σ_p (W_a,p + W_b,p), and every W_b,p stacked (p·C, C) for all
    positions in one GEMM."""
    C = lg.w_diff.shape[-1]
    pa = packed_weight(lg, "anchor", (lg.w_anchor, lg.w_diff), lg.anchor_weight)
    pq = packed_weight(lg, "diff", (lg.w_diff,), lambda: lg.w_diff.reshape(lg.p * C, C))
    return pa, pq


def fuse_weights(oa: OrderAwareBlock) -> tuple[Packed | None, Packed | None]:
    """The fuse GEMM's two halves packed: W_up for the unpooled features, W_f for the block's input (two
    GEMMs adding into the residual, no concatenated copy)."""
    wf = oa.fuse.weight
    C = wf.shape[0]
    return (packed_weight(oa, "fuse_up", (wf,), lambda: wf[:, C:]),
            packed_weight(oa, "fuse_f", (wf,), lambda: wf[:, :C]))


def unpool_weights(oa: OrderAwareBlock) -> tuple[AmxWeight, torch.Tensor]:
    """DiffUnpool's AMX operands: the weight packed with zero rows up to k_pad outputs (the softmax masks
    them), and its bias zero-padded to k_pad in fp32."""
    k = oa.pool.out_features
    k_pad = tile_multiple(k)
    w, b = oa.unpool.weight, oa.unpool.bias
    pu = derived(oa, _slot(oa, "unpool_padded"), (w,),
                 lambda: tile_weight(oa, F.pad(w, (0, 0, 0, k_pad - k)).contiguous()))
    bu = derived(oa, "unpool_bias_padded", (b,), lambda: F.pad(b.float(), (0, k_pad - k)))
    return pu, bu


def cluster_weights(flt: OAFilter) -> tuple[torch.Tensor, torch.Tensor]:
    """The cluster mix's AMX operands: W₂ (k, k_pad) with its columns zero-padded to a tile multiple, and b₂
    as an fp32 column (k, 1)."""
    k = flt.l2.out_features
    kp = tile_multiple(k)
    w2 = derived(flt, "l2_padded", (flt.l2.weight,), lambda: F.pad(flt.l2.weight, (0, kp - k)).contiguous())
    b2 = derived(flt, "l2_bias_rows", (flt.l2.bias,), lambda: flt.l2.bias.float()[:, None].contiguous())
    return w2, b2
