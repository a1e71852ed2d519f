"""The Python fast forward: a plain ``CorrMamba``'s inference forward on the extension's kernels.

Why it exists beside the plain network and the native forward (model/csrc/forward.cpp): it is the native
forward's specification, the same kernels on the same operands in the same order, written where each step
can be read and tested alone (tests/test_native_forward.py checks the two equal bit for bit), and it serves
what the native forward does not: traces (``DecisionTrace``), the stage clock and the profiler.

It runs where the GEMMs all run on the extension (``fast_kind``): fp32 on ``linear_f32`` (no autocast), or
bf16 weights (``set_compute_dtype``) on the extension's bf16 GEMMs; the model in eval mode, no gradient
wanted. Anything else runs the plain network. Norm units are fused with the GEMM after them (their per-set
affine is the GEMM's prologue) and each GEMM takes the moments of its output in its epilogue, so the next
norm unit does not read its input for them: the blocks pass those ``moments`` along.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from model import profiling
from model.fast.cache import delta_projection, eval_affine, state_matrix
from model.fast.ext import bf16_gemm_ext, fused_enabled, fused_ext, fused_switch_pinned
from model.fast.gemm import (
    AmxWeight,
    F32Weight,
    amx_linear,
    amx_weight,
    cluster_weights,
    f32_linear,
    fuse_weights,
    lgpl_weights,
    linear,
    packable,
    packed,
    packed_linear,
    tile_multiple,
    unpool_weights,
)
from model.fast.ops import (
    cast,
    lengths_of,
    masked_mean,
    norm_act,
    norm_affines,
    residual_add,
    sequence_graph,
    take_rows,
)
from model.knn import spatial_knn
from model.network import (
    CAMF,
    CN_EPS,
    CSLB,
    LGPL,
    CorrMamba,
    CorrMambaLayer,
    DecisionTrace,
    Linear,
    MambaBlock,
    NormAct,
    OAFilter,
    OrderAwareBlock,
    PointCN,
)
from model.scan import kernel_isa, selective_scan_channels_last

stage = profiling.stage


def fast_kind(model: CorrMamba) -> str | None:
    """"f32" or "amx": which of the extension's GEMMs run ``model``'s weights here and now, or None where the
    plain network runs (the fast paths switched off, no extension, autocast, bf16 without the extension's
    bf16 GEMMs, weights made in inference mode: they have no version to key the packed copies on)."""
    w = model.layers[0].cslb.l1.weight
    if not fused_enabled() or fused_ext() is None or torch.is_autocast_enabled("cpu") or w.is_inference():
        return None
    if w.dtype == torch.float32:
        return "f32"
    return "amx" if w.dtype == torch.bfloat16 and bf16_gemm_ext() is not None else None


class FastCorrMamba:
    """Calls like the ``CorrMamba`` it wraps (same inputs, same dict of outputs) and runs it fast where
    ``fast_kind`` allows, else plainly; ``native`` (``model.fast.native.native_forward``), when attached,
    runs whole untraced forwards as one extension call."""

    def __init__(self, model: CorrMamba):
        self.model = model
        self.native = None

    def __call__(self, x: torch.Tensor, side: torch.Tensor | None = None, mask: torch.Tensor | None = None,
                 trace: DecisionTrace | None = None) -> dict:
        with fused_switch_pinned():
            w = self.model.layers[0].cslb.l1.weight
            if (self.model.training or x.dtype != torch.float32 or not x.is_cpu or fast_kind(self.model) is None
                    or (torch.is_grad_enabled() and (x.requires_grad or w.requires_grad))):
                return self.model(x, side, mask, trace)
            if trace is None and (out := self.native_outputs(x, side, mask)) is not None:
                return out
            return self._forward(x, side, mask, trace)

    def native_outputs(self, x: torch.Tensor, side: torch.Tensor | None, mask: torch.Tensor | None) -> dict | None:
        """The outputs from the native forward, or None where it must not run (not attached, training mode, a
        gradient wanted, the fast paths off, or an observed forward: the stage clock and the profiler time the
        Python path's stages). It builds no autograd graph: the predictor calls it without inference mode."""
        isa = native_isa(x) if self.native is not None and not self.model.training else None
        if isa is None:
            return None
        side = None if side is None or not self.model.config.side_channels else side.float().contiguous()
        out = self.native(x.contiguous(), side, None if mask is None else mask.bool().contiguous(), isa)
        L = len(self.model.layers)
        return {"logits": out[:L], "essentials": out[L : 2 * L], "order": out[2 * L], "scores": out[2 * L + 1]}

    def _forward(self, x: torch.Tensor, side: torch.Tensor | None, mask: torch.Tensor | None,
                 trace: DecisionTrace | None) -> dict:
        model = self.model
        inputs0, mask, m, lengths = model.inputs(x, side, mask)
        nbr = trace.replayed("knn", advance=False) if trace is not None else None
        if nbr is None:
            with stage("knn"):
                nbr = spatial_knn(x, mask, model.config.knn)
        if trace is not None:
            trace.record(knn=nbr)
        out = {"logits": [], "essentials": [], "order": None, "scores": None}
        f, inputs = None, inputs0
        for layer in model.layers:
            f, logits, order, scores = corrmamba_layer(layer, f, inputs, nbr, m, lengths, trace)
            with stage("eight_point"):
                E, _, extra = fused_ext().layer_geometry(x.contiguous(), logits.float().contiguous(), lengths)
            inputs = CorrMamba.collect(out, inputs0, logits, E, extra, mask, order, scores)
        return out


def native_isa(x: torch.Tensor) -> int | None:
    """The native forward's vector ISA (as ``spatial_knn`` and the scan pick it: 2 = AVX-512, 1 = AVX2), or
    None where it must not run: an input that wants a gradient, the fast paths off, the reference scan, an
    observed forward."""
    if not (x.dtype == torch.float32 and x.is_cpu and not (x.requires_grad and torch.is_grad_enabled())
            and fused_enabled() and not profiling.observed()):
        return None
    isa = kernel_isa()
    return None if isa is None else {"avx512": 2, "avx2": 1}[isa]


# --------------------------------------------------------------------------- the blocks


def norm_linear(norm: NormAct | None, lin: Linear, x: torch.Tensor, m: torch.Tensor | None,
                lengths: torch.Tensor | None, residual: torch.Tensor | None = None,
                x_moments: list[torch.Tensor] | None = None, moments: bool = False):
    """``lin(norm(x, m), residual)``; ``norm`` None: ``lin(x, residual)``. With ``moments``, returns ``(y,
    [mean, var] (B, 1, C) of y over each set's valid points)`` (None where the GEMM does not take them),
    which the next call takes as its ``x_moments``. The norm unit is the GEMM's prologue: its output, a full
    (B, N, C) tensor, is never written and read back."""
    w = amx_weight(lin)
    if w is None and x.dim() == 3:
        f32 = packed(lin)
        fp32 = x.dtype == torch.float32 and (residual is None or residual.dtype == torch.float32)
        if isinstance(f32, F32Weight) and fp32:
            lengths = lengths_of(m, lengths)
            pre = None if norm is None else norm_affines(x, m, lengths, norm, moments=x_moments)[0]
            return f32_linear(x, f32, lin.bias, residual, pre, moments, lengths)
    if w is None or not (x.is_contiguous() or norm is not None):
        if norm is not None:
            x = norm_act(norm, x, m, lengths, out_bf16=lin.weight.dtype == torch.bfloat16)
        y = linear(lin, x, residual)
        return (y, None) if moments else y
    x = x.contiguous()
    if norm is None:
        return amx_linear(lin, w, x, residual, moments, lengths=lengths)
    scale, shift = eval_affine(norm.bn)
    return amx_linear(lin, w, x, residual, moments, (scale, shift, CN_EPS), lengths_of(m, lengths), x_moments)


def pointcn(blk: PointCN, x: torch.Tensor, m: torch.Tensor | None, lengths: torch.Tensor | None,
            moments: list[torch.Tensor] | None) -> tuple[torch.Tensor, list[torch.Tensor] | None]:
    """``blk(x, m)`` and its output's moments; ``moments``: x's, or None."""
    h, hm = norm_linear(blk.n1, blk.l1, x, m, lengths, x_moments=moments, moments=True)
    return norm_linear(blk.n2, blk.l2, h, m, lengths, residual=x, x_moments=hm, moments=True)


def cslb(c: CSLB, f: torch.Tensor, m: torch.Tensor | None, order: torch.Tensor | None,
         lengths: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``c(f, m, order)`` in eval mode: the scores and their order in one call."""
    h, hm = norm_linear(None, c.l1, f, m, lengths, moments=True)
    s = norm_linear(c.norm, c.l2, h, m, lengths, x_moments=hm)
    own, s = fused_ext().cslb_order(s.contiguous(), lengths_of(m, lengths))
    order = own if order is None else order
    return take_rows(f, order), order, s


def lgpl_group(lg: LGPL, f: torch.Tensor, nbr: torch.Tensor) -> torch.Tensor:
    """``lg.group(f, nbr)`` in one call."""
    return fused_ext().lgpl_group(f.detach().contiguous(), nbr.contiguous(), lg.g)


def lgpl(lg: LGPL, f: torch.Tensor, grouped: torch.Tensor, m: torch.Tensor | None,
         lengths: torch.Tensor | None) -> torch.Tensor:
    """``lg(f, grouped, m)``: W_b,p f_j for every point j and position p in one GEMM, (B, N, p·C), whose rows
    the edge kernel sums."""
    B, N, C = f.shape
    fw = cast(f, lg.w_diff.dtype)
    pa, pq = lgpl_weights(lg)
    anchor = F.linear(fw, lg.anchor_weight(), lg.b1) if pa is None else packed_linear(fw, pa, lg.b1)
    q = F.linear(fw, lg.w_diff.reshape(lg.p * C, C)) if pq is None else packed_linear(fw, pq, None)
    h = fused_ext().lgpl_edges(anchor.contiguous(), q, grouped.contiguous())
    y, moments = norm_linear(None, lg.conv2, h, m, lengths, moments=True)
    return norm_act(lg.norm, y, m, lengths, moments, out_bf16=lg.conv2.weight.dtype == torch.bfloat16)


def mamba(mb: MambaBlock, f: torch.Tensor, lengths: torch.Tensor | None
          ) -> tuple[torch.Tensor, list[torch.Tensor] | None]:
    """``mb(f, lengths)`` and its output's moments. The scan reads B, C and z where they are (column slices;
    z in bf16 on the bf16 path) and computes Δ's second projection per step instead of reading a (B, L, d) Δ."""
    xz = linear(mb.in_proj, f)
    x, z = xz[..., : mb.di], xz[..., mb.di :]
    x = fused_ext().conv_silu(x, mb.conv_w.float().contiguous(), mb.conv_b.float().contiguous())
    dbc = linear(mb.x_proj, x)
    y = selective_scan_channels_last(
        x.contiguous(), dbc[..., : mb.r], state_matrix(mb), dbc[..., mb.r : mb.r + mb.n], dbc[..., mb.r + mb.n :],
        mb.D.float(), z=z, delta_bias=mb.dt_bias.float(), delta_softplus=True, lengths=lengths,
        delta_proj=delta_projection(mb),
    )
    return norm_linear(None, mb.out_proj, y, None, lengths, residual=f, moments=True)


def camf(c: CAMF, f: torch.Tensor, m: torch.Tensor | None, lengths: torch.Tensor | None, residual: torch.Tensor,
         rows: torch.Tensor) -> torch.Tensor:
    """residual + take_rows(``c(f, m, lengths)``, rows) in one pass: F_CA taken back to the residual's order
    as it is added."""
    fm, moments = mamba(c.mamba, f, lengths)
    fcn = norm_act(c.norm, fm, m, lengths, moments, out_bf16=c.att1.weight.dtype == torch.bfloat16)
    w = channel_gate(c, masked_mean(fcn, m, lengths))
    return residual_add(residual, fcn, scale=w, rows=rows)


def channel_gate(c: CAMF, pooled: torch.Tensor) -> torch.Tensor:
    """``c.gate(pooled)`` (B, 1, C) fp32: one call where both GEMMs run on AMX tiles; fp32 (one row a set):
    torch's own GEMMs."""
    a1, a2 = amx_weight(c.att1), amx_weight(c.att2)
    if a1 is not None and a2 is not None and pooled.is_contiguous():
        return bf16_gemm_ext().channel_gate(pooled, a1.tiles, a1.n_out, c.att1.bias, a2.tiles, a2.n_out, c.att2.bias)
    if c.att1.weight.dtype == torch.float32 == pooled.dtype:
        a = F.relu(F.linear(pooled, c.att1.weight, c.att1.bias))
        return torch.sigmoid(F.linear(a, c.att2.weight, c.att2.bias))
    return torch.sigmoid(linear(c.att2, F.relu(linear(c.att1, pooled))).float())


# --------------------------------------------------------------------------- the order-aware block


def oa_filter(flt: OAFilter, x: torch.Tensor) -> torch.Tensor:
    """``flt(x)`` (B, k, C), the cluster-wise step in the (B, k, C) layout (``mix_clusters``)."""
    h = norm_linear(flt.n1, flt.l1, x, None, None)
    return norm_linear(flt.n3, flt.l3, mix_clusters(flt, h), None, None, residual=x)


def mix_clusters(flt: OAFilter, h: torch.Tensor) -> torch.Tensor:
    """The plain filter's cluster-wise step, h + W₂·ReLU(BN(h)) + b₂ over the k clusters, as one GEMM per
    set in h's (B, k, C) layout (the plain one transposes to (B, C, k) and back): on AMX W₂ (k × k, columns
    padded to 32) times g with h + b₂ added in the epilogue; fp32: W₂ shared by every set, g the per-set
    operand, b₂ per output row, h in the epilogue."""
    scale, shift = eval_affine(flt.bn2)
    h = h.contiguous()  # bf16 from the AMX GEMM before it: read as it is, no fp32 copy
    low = flt.l2.weight.dtype == torch.bfloat16
    g = fused_ext().row_affine_relu(h, scale.float(), shift.float(), low)
    if low:
        amx = bf16_gemm_ext()
        w2, b2 = cluster_weights(flt)
        return amx.amx_linear(w2, amx.amx_pack_t(g, w2.shape[1]), h.shape[2], None, h, False, add_row=b2)
    return fused_ext().linear_f32(flt.l2.weight, g, h.shape[2], None, h, row_bias=flt.l2.bias)[0]


def order_aware(oa: OrderAwareBlock, f: torch.Tensor, m: torch.Tensor | None, lengths: torch.Tensor | None,
                moments: list[torch.Tensor] | None) -> tuple[torch.Tensor, list[torch.Tensor] | None]:
    """``oa(f, m)`` and its output's moments (``moments``: f's), with every product on the extension's GEMMs
    of the weights' dtype. Off them (a width the fp32 kernels' 16-column blocks do not divide), the plain
    block."""
    p_up, p_f = fuse_weights(oa)
    if isinstance(p_up, AmxWeight) and isinstance(p_f, AmxWeight) and packable(oa.pool.weight):
        return order_aware_amx(oa, f, m, lengths, moments, p_up, p_f)
    if isinstance(p_up, F32Weight) and isinstance(p_f, F32Weight) and f.shape[2] % 16 == 0:
        return order_aware_f32(oa, f, m, lengths, moments, p_up, p_f)
    return oa(f, m), None


def order_aware_f32(oa: OrderAwareBlock, f: torch.Tensor, m: torch.Tensor | None, lengths: torch.Tensor | None,
                    moments: list[torch.Tensor] | None, p_up: F32Weight, p_f: F32Weight
                    ) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """fp32 on ``linear_f32``: the per-set operands are its per-set weights, f and the clusters as they are,
    hᵀ transposed once (zero-padded to a multiple of 16 points). The unpooled features are only ever read
    through the fuse GEMM's W_up, so W_up·(S₂·pooled) is computed as S₂·(pooled·W_upᵀ): a k × C × C product
    instead of an N × C × C one, and no (B, N, C) tensor of them."""
    ext = fused_ext()
    _, N, C = f.shape
    f = f.contiguous()
    lengths = lengths_of(m, lengths)
    # Both norm units' affines from one pass of moments (none when the GEMM that made f took them).
    pool_aff, unpool_aff = norm_affines(f, m, lengths, oa.pool_norm, oa.unpool_norm, moments=moments)
    ht = ext.affine_relu_t(f, *pool_aff, -(-N // 16) * 16)  # the pool unit's output transposed, (B, C, N_pad)
    # DiffPool's logits (B, k, N) = W_pool·hᵀ with their softmax over each set's points made in the GEMM; the
    # pool bias is constant along each row and cancels.
    St = ext.linear_f32(oa.pool.weight, ht, N, softmax=True, softmax_lengths=lengths)[0]
    pooled = oa_filter(oa.filter, ext.linear_f32(St, f, C)[0])  # (B, k, C)
    # DiffUnpool (B, N, k): the norm unit as the GEMM's prologue, the softmax over clusters in it.
    S2 = f32_linear(f, packed(oa.unpool), oa.unpool.bias, pre=unpool_aff, softmax=True)
    pw = ext.linear_f32(pooled.contiguous(), p_up.wt, C)[0]  # pooled·W_upᵀ (B, k, C)
    t = ext.linear_f32(S2, pw, C, oa.fuse.bias.float(), f)[0]  # f + b + W_up·up
    y, mean, var = ext.linear_f32(f, p_f.wt, C, None, t, moments=True, lengths=lengths)
    return y, [mean, var]


def order_aware_amx(oa: OrderAwareBlock, f: torch.Tensor, m: torch.Tensor | None, lengths: torch.Tensor | None,
                    moments: list[torch.Tensor] | None, p_up: AmxWeight, p_f: AmxWeight
                    ) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """bf16 on AMX tiles: the per-set matrices (h, f, the pooled clusters) are packed on the fly, the point and
    cluster axes are padded to multiples of 32 with zeros that the softmaxes mask, and both softmaxes run in
    their GEMM's epilogue on the fp32 accumulators, unnormalized: their consumers scale each row by 1 / sum."""
    amx = bf16_gemm_ext()
    B, N, C = f.shape
    k = oa.pool.out_features
    n_pad, k_pad = tile_multiple(N), tile_multiple(k)
    valid_points = lengths if lengths is not None else torch.full((B,), N, dtype=torch.int64)
    f = f.contiguous()
    fw = cast(f, torch.bfloat16)
    # Both norm units of f in one pass of moments; each is applied where its GEMM reads f (never written).
    pool_affine, unpool_affine = norm_affines(f, m, lengths, oa.pool_norm, oa.unpool_norm, moments=moments)
    # DiffPool's logits transposed, (B, k, N_pad) = W_pool·hᵀ: the softmax over points runs on rows, and the
    # pool bias, constant along each row, cancels.
    St, st_inv = amx.amx_linear_softmax(oa.pool.weight, amx.amx_pack(f, *pool_affine), n_pad, None, valid_points)
    pooled = oa_filter(oa.filter, amx.amx_linear(St, amx.amx_pack_t(fw, n_pad), C, None, None, False, st_inv))
    # DiffUnpool: logits over k_pad clusters (zero weight rows past k, masked by the softmax).
    pu, bu = unpool_weights(oa)
    S2, s2_inv = amx.amx_linear_softmax(f, pu.tiles, k_pad, bu, torch.full((B,), k, dtype=torch.int64),
                                        *unpool_affine)
    up = amx.amx_linear(S2, amx.amx_pack_t(cast(pooled, torch.bfloat16), k_pad), C, None, None, True, s2_inv)
    # f + fuse([f ‖ up]) as two GEMMs on the halves of its weight, each adding into the fp32 residual: f + b +
    # W_up·up, then + W_f·f with the output's moments.
    t = packed_linear(up, p_up, oa.fuse.bias, residual=f)
    y, mean, var = amx.amx_linear_moments(fw.contiguous(), p_f.tiles, C, None, t, False, None, None, lengths)
    return y, [mean, var]


# --------------------------------------------------------------------------- one layer


def corrmamba_layer(layer: CorrMambaLayer, f_prev: torch.Tensor | None, inputs: torch.Tensor, nbr_orig: torch.Tensor,
                    m: torch.Tensor | None, lengths: torch.Tensor | None, trace: DecisionTrace | None):
    """``layer(f_prev, inputs, nbr_orig, m, lengths, trace)``."""
    with stage("cslb"):
        f = linear(layer.embed, inputs.float(), residual=f_prev)
        f_sorted, order, scores = cslb(layer.cslb, f, m, trace.replayed("order") if trace is not None else None,
                                       lengths)
        inv, nbr = sequence_graph(order, nbr_orig)
        m_sorted = None if m is None else take_rows(m, order)
    with stage("lgpl"):
        grouped = trace.replayed("groups") if trace is not None else None
        if grouped is None:
            grouped = lgpl_group(layer.lgpl, f_sorted, nbr)
        if trace is not None:
            trace.record(order=order, groups=grouped)
        h = lgpl(layer.lgpl, f_sorted, grouped, m_sorted, lengths)
    with stage("camf"):
        f = camf(layer.camf, h, m_sorted, lengths, residual=f, rows=inv)
    with stage("pointcn"):
        moments = None  # of f, passed on from the GEMM that made it (``norm_linear``)
        for blk in layer.pre:
            f, moments = pointcn(blk, f, m, lengths, moments)
    with stage("order_aware"):
        f, moments = order_aware(layer.oa, f, m, lengths, moments)
    with stage("pointcn"):
        for blk in layer.post:
            f, moments = pointcn(blk, f, m, lengths, moments)
        logits = cast(linear(layer.predictor, f), torch.float32)[..., 0]
    return f, logits, order, scores

