"""The native forward: a frozen model's whole inference forward as one extension call (model/csrc/forward.cpp).

Why it exists beside the Python fast forward: on a small set the kernels take a few µs each, and the Python
around ~230 kernel calls a forward costs about as much as they do. It runs the same kernels on the same
operands as ``model.fast.forward`` (tests/test_native_forward.py checks the two equal bit for bit) and
releases the GIL while it runs.

The operands go to C++ as one dict of tensors and one of integers per layer, under the names forward.cpp
reads; the constructor refuses a name it does not read as firmly as one it misses, so the two sides cannot
drift apart silently.
"""

from __future__ import annotations

import torch

from model.fast.cache import delta_projection, eval_affine, state_matrix
from model.fast.ext import fused_enabled, fused_ext
from model.fast.forward import FastCorrMamba, fast_kind
from model.fast.gemm import (
    AmxWeight,
    F32Weight,
    Packed,
    cluster_weights,
    fuse_weights,
    lgpl_weights,
    packable,
    packed,
    unpool_weights,
)
from model.network import CN_EPS, CorrMambaLayer, Linear, MaskedBatchNorm, NormAct
from model.scan import CHUNK


def _gemms(layer: CorrMambaLayer) -> dict[str, Linear]:
    """The layer's ``Linear``s run as whole GEMMs, by name (their packed weight, bias and output width)."""
    oa, camf = layer.oa, layer.camf
    named = {"embed": layer.embed, "cslb.l1": layer.cslb.l1, "cslb.l2": layer.cslb.l2, "lgpl.conv2": layer.lgpl.conv2,
             "mamba.in_proj": camf.mamba.in_proj, "mamba.x_proj": camf.mamba.x_proj,
             "mamba.out_proj": camf.mamba.out_proj, "camf.att1": camf.att1, "camf.att2": camf.att2,
             "oa.filter.l1": oa.filter.l1, "oa.filter.l3": oa.filter.l3, "predictor": layer.predictor}
    for part in ("pre", "post"):
        for b, blk in enumerate(getattr(layer, part)):
            named.update({f"{part}.{b}.l1": blk.l1, f"{part}.{b}.l2": blk.l2})
    return named


def _norms(layer: CorrMambaLayer) -> dict[str, NormAct | MaskedBatchNorm]:
    """The layer's norm units (their eval-mode batch-norm affine), by name."""
    oa = layer.oa
    named = {"cslb.norm": layer.cslb.norm, "lgpl.norm": layer.lgpl.norm, "camf.norm": layer.camf.norm,
             "oa.pool_norm": oa.pool_norm, "oa.unpool_norm": oa.unpool_norm, "oa.filter.n1": oa.filter.n1,
             "oa.filter.n3": oa.filter.n3, "oa.filter.bn2": oa.filter.bn2}
    for part in ("pre", "post"):
        for b, blk in enumerate(getattr(layer, part)):
            named.update({f"{part}.{b}.n1": blk.n1, f"{part}.{b}.n2": blk.n2})
    return named


# Layers whose GEMM stays fp32 (linear_f32) in a bf16 model: ``set_compute_dtype`` keeps them fp32.
_FP32_ALWAYS = ("embed", "mamba.x_proj")


def _layer_operands(layer: CorrMambaLayer, kind: type) -> tuple[dict, dict] | None:
    """(tensors, integers) of one layer for forward.cpp, or None where a weight is not packed as ``kind``
    (AmxWeight: bf16 on the extension's GEMMs; F32Weight: fp32 on linear_f32) wants."""
    t: dict[str, torch.Tensor] = {}
    i: dict[str, int] = {}

    def put(key: str, w: Packed | None, kinds: tuple[type, ...] = (kind,)) -> bool:
        if not isinstance(w, kinds):
            return False
        t[key], i[key + ".n"] = (w.tiles if isinstance(w, AmxWeight) else w.wt), w.n_out
        return True

    ok = []
    for key, lin in _gemms(layer).items():
        ok.append(put(key, packed(lin), (F32Weight,) if key in _FP32_ALWAYS else (kind,)))
        if lin.bias is not None:
            t[key + ".b"] = lin.bias.contiguous()
    mb, oa, lg = layer.camf.mamba, layer.oa, layer.lgpl
    pa, pq = lgpl_weights(lg)
    up, pf = fuse_weights(oa)
    dtype = torch.bfloat16 if kind is AmxWeight else torch.float32
    ok += [put("lgpl.anchor", pa), put("lgpl.diff", pq), put("oa.fuse_up", up), put("oa.fuse_f", pf),
           oa.filter.l2.weight.dtype == dtype, lg.b1.dtype == dtype,
           kind is AmxWeight or layer.embed.out_features % 16 == 0]  # (order_aware_f32's operands)
    if not all(ok):
        return None
    for key, unit in _norms(layer).items():
        scale, shift = eval_affine(unit.bn if isinstance(unit, NormAct) else unit)
        t[key + ".scale"], t[key + ".shift"] = scale.float(), shift.float()
    t["lgpl.anchor.b"] = lg.b1
    i["lgpl.groups"] = lg.g
    i["pre.blocks"], i["post.blocks"] = len(layer.pre), len(layer.post)
    t["mamba.conv_w"], t["mamba.conv_b"] = mb.conv_w.float().contiguous(), mb.conv_b.float().contiguous()
    t["mamba.A"], t["mamba.D"], t["mamba.dt_bias"] = state_matrix(mb), mb.D.float(), mb.dt_bias.float()
    t["mamba.dt_proj"] = delta_projection(mb).t().contiguous()  # (r, d): the kernel's layout, no copy
    t["oa.pool"] = oa.pool.weight
    if kind is AmxWeight:  # order_aware_amx's and mix_clusters' operands
        t["oa.filter.w2"], t["oa.filter.b2"] = cluster_weights(oa.filter)
        pu, t["oa.unpool.b"] = unpool_weights(oa)
        put("oa.unpool", pu)
        if oa.fuse.bias is not None:  # the fuse GEMM's bias, added with its first half
            t["oa.fuse_up.b"] = oa.fuse.bias
    else:  # order_aware_f32's and mix_clusters' operands, and the channel gate's torch GEMMs
        t["oa.filter.w2"], t["oa.filter.b2"] = oa.filter.l2.weight, oa.filter.l2.bias
        put("oa.unpool", packed(oa.unpool))
        t["oa.unpool.b"] = oa.unpool.bias.contiguous()
        t["oa.fuse.b"] = oa.fuse.bias.float()
        for key, gate in (("camf.att1", layer.camf.att1), ("camf.att2", layer.camf.att2)):
            t[key + ".torch"], t[key + ".torch.b"] = gate.weight, gate.bias
    return t, i


def native_forward(fast: FastCorrMamba) -> object | None:
    """Builds the native forward of ``fast.model`` (frozen: ``model.fast.cache.freeze``) and attaches it to
    ``fast``, or returns None where it does not apply: the fast paths off, no extension, or a model whose
    GEMMs are not all the extension's (``fast_kind``)."""
    model = fast.model
    kind = fast_kind(model)
    if not fused_enabled() or not model.__dict__.get("_frozen") or kind is None:
        return None
    if not packable(model.layers[0].cslb.l1.weight):
        return None
    operands = [_layer_operands(layer, AmxWeight if kind == "amx" else F32Weight) for layer in model.layers]
    if any(op is None for op in operands):
        return None
    settings = {"knn": model.config.knn, "scan_chunk": CHUNK, "side_channels": model.config.side_channels}
    fast.native = fused_ext().NativeForward([t for t, _ in operands], [i for _, i in operands], settings, CN_EPS)
    return fast.native
