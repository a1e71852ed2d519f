"""CorrMamba: Mamba-based two-view correspondence filter (ICCV 2025), as we read the paper (docs/model.md).

Layout: every tensor is (B, N, C) channel-last and every point-wise layer is ``F.linear`` (conv1d with
kernel 1 is ~6× slower on this CPU). ``mask`` (B, N) marks valid correspondences of a padded batch; every
reduction (sort, kNN, norms, pooling, softmaxes) honours it so that a set padded into a batch gives the
same outputs as the set alone.

One layer (L = 4):
  CSLB   learned scorer → order I (Gumbel soft values + straight-through R while training)
  LGPL   kNN graph on spatial adjacency, grouped edges [f ‖ f − f_j], group-wise graph conv, IN→BN→ReLU
  CAMF   Mamba block (causal depthwise conv + selective scan) + context norm + channel attention
  reorder back with I⁻¹ → order-aware block (DiffPool → OAFilter → DiffUnpool) → inlier predictor
  weighted eight-point Ê_l; its epipolar residual and weights feed the next layer.

Deviations from the paper (its supplementary is not public): the scorer, the residual connections around
the CSLB/LGPL/CAMF path and the order-aware block, the two PointCN blocks before the predictor and the
log-scaled residual fed forward are our choices, documented here and in the model card.
"""

from __future__ import annotations

import contextlib
import functools
import math
import os
import threading
import time
from dataclasses import asdict, dataclass
from typing import NamedTuple

import torch
import torch.nn as nn
import torch.nn.functional as F

from model.geometry import symmetric_epipolar_distance, weighted_eight_point
from model.scan import kernel_isa, load_kernel, on_isa_change, selective_scan_channels_last

# Stage labels for `corrmamba bench model --profile`: profiler ranges, plus wall-clock sums while
# ``stage_clock`` is set (the profiler's own attribution misses time spent in the C++ extension).
STAGES = ("knn", "cslb", "lgpl", "camf", "pointcn", "order_aware", "eight_point")
stage_clock: dict[str, float] | None = None


_NO_STAGE = contextlib.nullcontext()


def stage(name: str):
    """The context of one stage of a forward: a shared no-op unless the stage clock or a profiler observes
    (~35 stages a forward; a generator-based context costs a few µs each, a profiler range ~20 µs)."""
    if stage_clock is None and not torch.autograd.profiler._is_profiler_enabled:
        return _NO_STAGE
    return _observed_stage(name)


@contextlib.contextmanager
def _observed_stage(name: str):
    if stage_clock is None:
        with torch.profiler.record_function(f"stage:{name}"):
            yield
        return
    t = time.perf_counter()
    try:
        yield
    finally:
        stage_clock[name] = stage_clock.get(name, 0.0) + time.perf_counter() - t

# --------------------------------------------------------------------------- config


@dataclass
class CorrMambaConfig:
    width: int = 128
    layers: int = 4
    side_channels: int = 3  # [ratio, mutual, available]; 0 = coordinates only
    knn: int = 9  # neighbours in the LGPL graph (self included)
    groups: int = 3  # neighbour groups (k / g each)
    clusters: int = 500  # order-aware block (OANet's value; also brings the size near the paper's 3.646 M)
    d_state: int = 16
    expand: int = 2
    d_conv: int = 4
    tau: float = 1.0  # Gumbel-softmax temperature
    pointcn_blocks: int = 2  # PointCN blocks before the order-aware block and before the predictor
    attention_reduction: int = 4

    @property
    def dt_rank(self) -> int:
        return math.ceil(self.width / 16)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> CorrMambaConfig:
        return cls(**{k: v for k, v in d.items() if k in cls.__dataclass_fields__})


# --------------------------------------------------------------------------- fast paths

_FUSED_DTYPES = (torch.float32, torch.bfloat16)


def fused_ops(x: torch.Tensor):
    """The C++ extension when ``x`` may take the fused inference ops (model/csrc/ops.cpp), else None.

    These fused ops are AVX-512 or AVX2 code (``_fused_ext``) without a backward: they run only where no
    gradient is needed. The norm unit, the causal conv and the LGPL edges also have training versions with
    their own backward (``_NormActTrain``, ``_ConvSiluTrain``, ``_LgplEdgesTrain``, chosen by
    ``_fused_training``). The plain PyTorch twins (the other branch at each call site) serve everything else
    and are what the tests compare them with; ``CORRMAMBA_FUSED=0`` forces the twins."""
    # ~400 checks a forward: the cheap tensor flags first (``is_cpu``, not a ``torch.device``).
    if not x.is_cpu or x.dtype not in _FUSED_DTYPES or (x.requires_grad and torch.is_grad_enabled()):
        return None
    return _fused_ext() if _fused_enabled() else None


_pinned = threading.local()  # .fused: the switch as read at the start of this thread's current forward


def _fused_enabled() -> bool:
    """``CORRMAMBA_FUSED=0`` forces the plain twins. Tests switch it at run time, so it is read at the start of
    every forward (``fused_switch_pinned``) and on every check outside one, not ~400 times a forward."""
    pinned = getattr(_pinned, "fused", None)
    return pinned if pinned is not None else _fused_env()


def _fused_env() -> bool:
    return os.environ.get("CORRMAMBA_FUSED", "1") != "0"


@contextlib.contextmanager
def fused_switch_pinned():
    outer = getattr(_pinned, "fused", None)
    _pinned.fused = _fused_env()
    try:
        yield
    finally:
        _pinned.fused = outer


@on_isa_change
@functools.cache
def _fused_ext():
    """The extension if this CPU runs its fused ops (AVX-512 or AVX2 + FMA: each kernel has both copies),
    looked up once: ``fused_ops`` runs ~300 times a forward, and ``load_kernel`` takes a lock on every call."""
    ext = load_kernel()
    return ext if ext is not None and ext.best_isa() >= 1 else None


@on_isa_change
@functools.cache
def _avx512_ext():
    """The extension if it runs its AVX-512 code at this ISA level (the bf16 GEMMs need AVX512_BF16 too)."""
    ext = _fused_ext()
    return ext if ext is not None and ext.best_isa() == 2 else None


def take_rows(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``x[b, idx[b, i]]`` for x (B, N, ...) and idx (B, M): one index per row (index_select), where
    ``torch.gather`` with an expanded index reads an int64 per element (8× the data of an fp32 row)."""
    B, N = x.shape[:2]
    if x.is_cpu and x.is_contiguous() and not (x.requires_grad and torch.is_grad_enabled()) and _fused_enabled():
        ext = _fused_ext()
        if ext is not None:
            return ext.take_rows(x, idx.contiguous())
    flat = idx if B == 1 else idx + torch.arange(0, B * N, N, device=idx.device)[:, None]
    return x.reshape(B * N, *x.shape[2:]).index_select(0, flat.reshape(-1)).view(B, idx.shape[1], *x.shape[2:])


def inverse_permutation(order: torch.Tensor) -> torch.Tensor:
    """inv with inv[b, order[b, i]] = i: a scatter, O(N), instead of a second sort (argsort)."""
    ar = torch.arange(order.shape[1], device=order.device).expand_as(order)
    return torch.empty_like(order).scatter_(1, order, ar)


def sequence_graph(order: torch.Tensor, nbr: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The kNN graph in sequence positions after CSLB's ``order`` (B, N): (inv, nbr_seq) with inv the inverse
    permutation and nbr_seq[b, p] = inv[b, nbr[b, order[b, p]]] (B, N, k), by one extension call at inference."""
    ext = _fused_ext() if order.is_cpu and _fused_enabled() else None  # indices: no gradient to keep
    if ext is not None:
        return tuple(ext.sequence_graph(order.contiguous(), nbr.contiguous()))
    inv = inverse_permutation(order)
    seq = take_rows(nbr, order)
    return inv, torch.gather(inv, 1, seq.reshape(order.shape[0], -1)).view_as(seq)


def lengths_of(m: torch.Tensor | None, lengths: torch.Tensor | None = None) -> torch.Tensor | None:
    """(B,) int64 valid counts of a prefix mask (B, N, 1), or ``lengths`` where the caller has them already;
    the network only ever pads at the end."""
    if lengths is not None or m is None:
        return lengths
    return m.sum(1).view(-1).to(torch.int64)


def residual_add(x: torch.Tensor, y: torch.Tensor, scale: torch.Tensor | None = None,
                 bias: torch.Tensor | None = None, rows: torch.Tensor | None = None) -> torch.Tensor:
    """x + y·scale + bias with an fp32 residual stream ``x``; ``y`` may be a bf16 GEMM output. ``rows`` (B, N):
    x + take_rows(y·scale, rows), the branch taken back to x's order while adding."""
    ext = fused_ops(y) if x.dtype == torch.float32 else None
    if ext is not None:
        s = None if scale is None else scale.float().contiguous()
        b = None if bias is None else bias.float().contiguous()
        r = None if rows is None else rows.contiguous()
        return ext.add_residual(x.contiguous(), y.contiguous(), b, s, r)
    branch = y if scale is None else y * scale
    out = x + (branch if rows is None else take_rows(branch, rows))
    return out if bias is None else out + bias


def cast(x: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """``x.to(dtype)``; fp32 ↔ bf16 of (B, N, C) tensors through the vectorized op (PyTorch's is ~10× slower)."""
    if x.dtype == dtype:
        return x
    ext = fused_ops(x) if x.dim() == 3 and dtype in _FUSED_DTYPES and x.stride(-1) == 1 else None
    return x.to(dtype) if ext is None else ext.cast(x, dtype == torch.bfloat16)


@functools.cache
def _mkldnn() -> bool:
    """oneDNN's bf16 GEMMs: its weight reorder needs AVX-512 (BW, VL, DQ) or AVX-NE-CONVERT, which many
    AVX2-only CPUs (AMD EPYC before Zen 4, say) lack; there bf16 runs PyTorch's plain bf16 GEMMs."""
    return torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported()


def _packable(w: torch.Tensor) -> bool:
    return (w.dtype == torch.bfloat16 and w.is_cpu and not (w.requires_grad and torch.is_grad_enabled())
            and not w.is_inference() and _mkldnn() and _fused_enabled())


@on_isa_change
@functools.cache
def bf16_gemm_ext():
    """The extension when this process runs its own bf16 GEMMs (model/csrc/amx.cpp): on AMX tiles, or on
    AVX512_BF16 dot products over the same packed tiles where the CPU has no AMX; else None."""
    ext = _avx512_ext()
    return ext if ext is not None and ext.bf16_gemm_available() else None


def bf16_gemms_native() -> bool:
    """Whether bf16 GEMMs run on bf16 hardware here: the extension's AMX tiles or oneDNN's bf16 (AVX-512 BF16,
    AMX). Elsewhere PyTorch's plain bf16 GEMMs run, 6-10x slower than fp32 (an AVX2 EPYC, docs/model.md)."""
    return bf16_gemm_ext() is not None or _mkldnn()


def tile_multiple(n: int) -> int:
    """n rounded up to the AMX tiles' 32 (a K or output extent); the padding is zeros that callers mask."""
    return -(-n // 32) * 32


class AmxWeight(NamedTuple):
    """A bf16 weight packed into AMX tiles (``amx_pack``), with its output width."""

    tiles: torch.Tensor
    n_out: int


class F32Weight(NamedTuple):
    """An fp32 weight as the extension's fp32 GEMM (``linear_f32``) reads it: Wᵀ zero-padded (``_padded_t``),
    with its output width."""

    wt: torch.Tensor
    n_out: int


def _f32_gemms_on() -> bool:
    """Whether fp32 GEMMs may take ``linear_f32`` now: not with the plain twins forced (CORRMAMBA_FUSED=0, whose
    GEMMs are BLAS's, also on a frozen model) nor under autocast (its GEMMs are bf16)."""
    return _fused_enabled() and not torch.is_autocast_enabled("cpu")


def _f32_packable(w: torch.Tensor) -> bool:
    return (w.dtype == torch.float32 and w.is_cpu and not (w.requires_grad and torch.is_grad_enabled())
            and not w.is_inference() and _fused_ext() is not None)


def _f32_everywhere(w: torch.Tensor) -> bool:
    """Whether every fp32 GEMM with ``w`` runs on ``linear_f32`` (``_f32_weight``), also where w is the per-set
    operand's partner rather than a packed weight (the order-aware filter's W₂)."""
    return _f32_gemms_on() and _f32_packable(w)


def _f32_weight(w: torch.Tensor) -> F32Weight:
    """``linear_f32``'s operand for W: every fp32 GEMM of an inference forward runs on that kernel. Around
    torch's BLAS call come addmm's copy of the broadcast bias, a pass for each residual add and norm unit,
    and an OpenMP wake-up for each; here those run inside the GEMM, on the kernels' team."""
    return F32Weight(_padded_t(w), w.shape[0])


def packed_weight(owner: nn.Module, slot: str, sources: tuple[torch.Tensor, ...], make
                  ) -> torch.Tensor | AmxWeight | None:
    """The pre-packed copy of the GEMM weight ``make()``, built from ``sources`` and cached on ``owner`` until a
    source changes; None where the plain GEMM must run (training, no oneDNN for bf16). fp32: ``_f32_weight``.

    On AMX CPUs with K % 32 == 0, the project's AMX tiles (one call costs ~2 µs of set-up against oneDNN's
    ~20, and the residual add is fused); else oneDNN's blocked layout (F.linear re-packs an unpacked bf16
    weight on every call: 25-30 % of each GEMM)."""
    if sources[0].dtype == torch.float32 and not _f32_gemms_on():
        return None
    hit = _frozen_hit(owner, slot)
    if hit is not None:
        return hit
    if all(_f32_packable(t) for t in sources):
        return derived(owner, slot, sources, lambda: _f32_weight(make().detach()))
    if not all(_packable(t) for t in sources):
        return None

    def pack():
        w = make().contiguous()
        amx = bf16_gemm_ext()
        if amx is not None and w.shape[1] % 32 == 0:
            return AmxWeight(amx.amx_pack(w), w.shape[0])
        return torch.ops.mkldnn._reorder_linear_weight(w, None)

    return derived(owner, slot, sources, pack)


def freeze(model: nn.Module) -> nn.Module:
    """Marks every module's parameters and statistics as fixed for good (a ``Predictor``'s network): what is
    derived from them (packed weights, batch-norm affines) is built once and no longer re-checked against
    their versions on every call, ~2 µs each, ~170 a forward."""
    for mod in model.modules():
        d = mod.__dict__
        d["_frozen"] = True
        # Submodules, parameters and buffers as plain attributes: each ``self.l1`` or ``lin.bias`` then skips
        # ``Module.__getattr__`` (~550 lookups a forward). ``Module.__setattr__`` drops such a copy when the
        # name is assigned again; a frozen model's tensors are never replaced otherwise.
        for table in ("_modules", "_parameters", "_buffers"):
            d.update(d[table])
    return model


def _frozen_hit(owner: nn.Module, slot: str):
    d = owner.__dict__
    if d.get("_frozen"):
        hit = d.get("_packed", {}).get(slot)
        if hit is not None:
            return hit[1]
    return None


def derived(owner: nn.Module, slot: str, sources: tuple[torch.Tensor, ...], make):
    """``make()`` (a tensor derived from parameters: a packed or padded weight), cached on ``owner`` until
    one of ``sources`` changes (in-place updates bump a tensor's version, ``.to()`` replaces its storage), or
    for good once ``freeze`` marked the owner."""
    hit = _frozen_hit(owner, slot)
    if hit is not None:
        return hit
    key = tuple((t.data_ptr(), t._version) for t in sources)
    cache = owner.__dict__.setdefault("_packed", {})
    hit = cache.get(slot)
    if hit is None or hit[0] != key:
        with torch.no_grad():
            hit = cache[slot] = (key, make())
    return hit[1]


def packed_linear(x: torch.Tensor, packed: torch.Tensor | AmxWeight | F32Weight, bias: torch.Tensor | None,
                  residual: torch.Tensor | None = None) -> torch.Tensor:
    """x·Wᵀ + bias with a ``packed_weight``, in bf16 (fp32 for an ``F32Weight``); with an fp32 ``residual``,
    residual + x·Wᵀ + bias in fp32 (fused into the GEMM's epilogue, before any rounding)."""
    if isinstance(packed, F32Weight):
        add = residual if residual is not None and residual.dtype == torch.float32 else None
        y = f32_linear(x, packed, bias, add)
        return y if residual is None or add is not None else residual_add(residual, y)
    if isinstance(packed, AmxWeight):
        add = None if residual is None else residual.contiguous()
        return bf16_gemm_ext().amx_linear(x.contiguous(), packed.tiles, packed.n_out, bias, add, residual is None)
    y = torch.ops.mkldnn._linear_pointwise(x, packed, bias, "none", [], "")
    return y if residual is None else residual_add(residual, y)


def f32_linear(x: torch.Tensor, packed: F32Weight, bias: torch.Tensor | None, residual: torch.Tensor | None = None,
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
    add = None if residual is None else residual.contiguous().view(*x.shape[:-1], packed.n_out)
    b = None if bias is None else bias.float().contiguous()
    a, s = pre if pre is not None else (None, None)
    out = _fused_ext().linear_f32(x, packed.wt, packed.n_out, b, add, a, s, moments, lengths, softmax=softmax)
    y = out[0].view(*lead, packed.n_out)
    return (y, out[1:]) if moments else y


_FEW_ROWS = 16


def _padded_t(w: torch.Tensor) -> torch.Tensor:
    """Wᵀ (K, n) zero-padded to a multiple of 16 columns, the layout of ``linear_f32``."""
    n, K = w.shape
    wt = torch.zeros(K, -(-n // 16) * 16, dtype=torch.float32)
    wt[:, :n] = w.detach().t()
    return wt


class _AmxLinearTrain(torch.autograd.Function):
    """Training forward and backward of a linear layer under bf16 autocast on AMX tiles (model/csrc/amx.cpp).
    The kernels round fp32 operands to bf16 as they stage them, where autocast writes a bf16 copy of x and W
    first and converts the weight gradient back. Forward y = x Wᵀ + b in bf16, as autocast stores it, or
    residual + x Wᵀ + b in fp32 with an fp32 residual (added in the epilogue). Backward: dx = dy W on the
    tiles (Wᵀ packed; by oneDNN's bf16 GEMM where the output width is not a multiple of 32), dW = dyᵀ x and
    db = Σ dy in fp32 from one staged pass (``amx_grad_weight``). W is packed anew each call: the optimizer
    changes it every step, and packing a 128 × 128 weight (or its transpose) takes 6-30 µs."""

    @staticmethod
    def forward(ctx, x, weight, bias, residual):
        # Outputs and gradients keep the input's shape straight from the kernels: a view here would make
        # autograd copy it (a leaf's gradient, an in-place use of the output).
        amx = bf16_gemm_ext()
        x = x.contiguous()
        add = None if residual is None else residual.contiguous()
        y = amx.amx_linear(x, amx.amx_pack(weight.detach()), weight.shape[0],
                           None if bias is None else bias.detach(), add, add is None)
        ctx.save_for_backward(x, weight)
        ctx.has_bias = bias is not None
        return y

    @staticmethod
    def backward(ctx, gy):
        x, weight = ctx.saved_tensors
        amx = bf16_gemm_ext()
        gy = gy.contiguous()
        gx = gw = gb = None
        if ctx.needs_input_grad[0]:
            w16 = weight.detach().to(torch.bfloat16)
            if weight.shape[0] % 32 == 0:  # Wᵀ packed straight from W's rows (amx_pack_t), no transposed copy
                gx = amx.amx_linear(gy, amx.amx_pack_t(w16, weight.shape[0]), weight.shape[1], None, None,
                                    x.dtype == torch.bfloat16)  # stored in x's dtype, not converted after
            else:
                gx = torch.matmul(gy.to(torch.bfloat16), w16).to(x.dtype)
        if ctx.needs_input_grad[1] or (ctx.has_bias and ctx.needs_input_grad[2]):
            gw, gb = amx.amx_grad_weight(gy.view(-1, weight.shape[0]), x.view(-1, weight.shape[1]))
        return gx, gw, gb if ctx.has_bias else None, (gy if ctx.needs_input_grad[3] else None)


def _amx_training(x: torch.Tensor, lin: nn.Linear) -> bool:
    """Whether ``lin`` takes ``_AmxLinearTrain``: a gradient is needed, bf16 autocast is on, the CPU runs
    AMX, the input width is a multiple of 32 (the tiles' K) and the parameters are fp32."""
    return (torch.is_grad_enabled() and (x.requires_grad or lin.weight.requires_grad)
            and torch.is_autocast_enabled("cpu") and torch.get_autocast_dtype("cpu") == torch.bfloat16
            and lin.weight.dtype == torch.float32 and lin.in_features % 32 == 0
            and x.dtype in _FUSED_DTYPES and _fused_enabled() and bf16_gemm_ext() is not None)


class Linear(nn.Linear):
    """``nn.Linear`` that runs in its weights' dtype (bf16 weights → AMX GEMMs), whatever the input's.
    ``residual``: returns residual + linear(x) (fp32 when the residual is), fused where the GEMM allows."""

    def packed(self) -> torch.Tensor | AmxWeight | F32Weight | None:
        """This layer's weight as its inference GEMM reads it (``packed_weight``; None where the plain GEMM runs)."""
        return packed_weight(self, "weight", (self.weight,), lambda: self.weight)

    def amx_weight(self) -> AmxWeight | None:
        """The weight in AMX tiles where this layer's GEMM runs on them (bf16 inference on AMX), else None;
        kept on a frozen layer (~70 calls a forward; callers still check that the fused path applies)."""
        hit = self.__dict__.get("_amx_weight")
        if hit is not None:
            return hit
        packed = self.packed()
        if not isinstance(packed, AmxWeight):
            return None
        if self.__dict__.get("_frozen"):
            self.__dict__["_amx_weight"] = packed
        return packed

    def forward(self, x: torch.Tensor, residual: torch.Tensor | None = None) -> torch.Tensor:
        amx = self.amx_weight()
        if amx is not None and x.is_contiguous() and fused_ops(x) is not None:
            # The GEMM rounds fp32 rows to bf16 as it stages them: no converted copy of x is written. (The same
            # conditions as norm_linear's, which otherwise calls back here.)
            return norm_linear(None, self, x, None, None, residual)
        if _amx_training(x, self):
            if residual is None or residual.dtype == torch.float32:
                return _AmxLinearTrain.apply(x, self.weight, self.bias, residual)
            return residual + _AmxLinearTrain.apply(x, self.weight, self.bias, None)
        x = cast(x, self.weight.dtype)
        needs_grad = x.requires_grad and torch.is_grad_enabled()  # packed GEMMs have no backward
        packed = None if needs_grad else self.packed()
        # A few rows (the channel attention's pooled vectors): oneDNN's fixed ~20-60 µs per call is most
        # of its time, the plain GEMM takes ~3 µs (the AMX tiles ~2 µs; linear_f32 has no such cost).
        if x.numel() <= _FEW_ROWS * x.shape[-1] and bf16_gemm_ext() is None and not isinstance(packed, F32Weight):
            packed = None
        if packed is not None and (residual is None or residual.dtype == torch.float32):
            return packed_linear(x, packed, self.bias, residual)
        y = F.linear(x, self.weight, self.bias) if packed is None else packed_linear(x, packed, self.bias)
        return y if residual is None else residual_add(residual, y)


def norm_linear(norm: NormAct | None, lin: Linear, x: torch.Tensor, m: torch.Tensor | None,
                lengths: torch.Tensor | None, residual: torch.Tensor | None = None,
                x_moments: list[torch.Tensor] | None = None, moments: bool = False):
    """``lin(norm(x, m))`` (+ ``residual``); ``norm`` None: ``lin(x)``. With ``moments``, returns
    ``(y, moments of y)``: [mean, var] (B, 1, C) of the output as stored, over each set's valid points, taken
    in the GEMM's epilogue on the AMX path (None elsewhere); passed on as the next call's ``x_moments``, the
    next norm unit does not read its input for them.

    Where ``lin`` runs on AMX tiles (bf16 inference) or ``linear_f32`` (fp32 inference, ``_f32_weight``), the
    norm unit is the GEMM's prologue: its per-set affine (one pass of moments over x) and ReLU are applied to
    each block of rows as the GEMM stages it, so the unit's output, a full (B, N, C) tensor, is never written
    and read back. The values are the same."""
    amx = lin.amx_weight()
    if amx is None and x.dim() == 3 and (norm is None or not norm.training):
        f32 = lin.packed()
        if (isinstance(f32, F32Weight) and fused_ops(x) is not None and x.dtype == torch.float32
                and (residual is None or residual.dtype == torch.float32)):
            # fp32: the unit's affine + ReLU as the GEMM's prologue (x's moments given or taken first), the
            # bias, the residual and the output's moments in its epilogue.
            lengths = lengths_of(m, lengths)
            pre = None if norm is None else norm_affines(x, m, lengths, norm, moments=x_moments)[0]
            return f32_linear(x, f32, lin.bias, residual, pre, moments, lengths)
    ext = fused_ops(x) if amx is not None and (norm is None or not norm.training) else None
    if ext is None or not (x.is_contiguous() or norm is not None):
        y = lin(x if norm is None else norm(x, m, lengths), residual=residual)
        return (y, None) if moments else y
    x = x.contiguous()
    # The epilogue adds the residual and stores the sum in the residual's dtype (a bf16 one to the product as
    # rounded to bf16: the values of the separate add).
    add = None if residual is None else residual.contiguous()
    out_bf16 = residual is None or residual.dtype == torch.bfloat16
    if norm is not None:  # the unit's eval-mode affine (norm_affines') made inside the same call
        lengths = lengths_of(m, lengths)
        scale, shift = norm.bn.eval_affine()
        out = bf16_gemm_ext().amx_norm_linear(x, amx.tiles, amx.n_out, lin.bias, add, out_bf16, lengths, scale, shift,
                                        CN_EPS, x_moments or [], moments)
        return (out[0], out[1:]) if moments else out[0]
    if not moments:
        return bf16_gemm_ext().amx_linear(x, amx.tiles, amx.n_out, lin.bias, add, out_bf16)
    y, mean, var = bf16_gemm_ext().amx_linear_moments(x, amx.tiles, amx.n_out, lin.bias, add, out_bf16, None, None,
                                                lengths)
    return y, [mean, var]


# --------------------------------------------------------------------------- masked normalization


def _masked_moments(x: torch.Tensor, m: torch.Tensor | None, dims: tuple[int, ...]):
    """fp32 mean and variance over ``dims`` from E[x] and E[x²] (one pass; torch.var is the hot spot here).

    Masked per-set moments over N are GEMVs (mᵀx, mᵀx²): one read of x, no masked temporaries."""
    x = x.float()
    if m is None:
        mean = x.mean(dims, keepdim=True)
        var = (x * x).mean(dims, keepdim=True) - mean * mean
        return mean, var.clamp_min(0.0)
    with torch.autocast("cpu", enabled=False):
        mt = m.float().transpose(1, 2)  # (B, 1, N)
        cnt = mt.sum(-1, keepdim=True).clamp_min(1.0)  # (B, 1, 1)
        s1, s2 = torch.bmm(mt, x), torch.bmm(mt, x * x)  # (B, 1, C)
        if dims == (1,):
            mean, ex2 = s1 / cnt, s2 / cnt
        else:  # over batch and points
            tot = cnt.sum()
            mean, ex2 = s1.sum(0, keepdim=True) / tot, s2.sum(0, keepdim=True) / tot
    return mean, (ex2 - mean * mean).clamp_min(0.0)


CN_EPS = 1e-3


def context_norm(x: torch.Tensor, m: torch.Tensor | None, eps: float = CN_EPS) -> torch.Tensor:
    """Context normalization (PointCN): per set and channel over the N points, no affine."""
    x = x.float()
    mean, var = _masked_moments(x, m, (1,))
    return (x - mean) * torch.rsqrt(var + eps)


class MaskedBatchNorm(nn.BatchNorm1d):
    """BatchNorm over all valid points of the batch for (B, N, C) inputs; eval mode is a per-channel affine."""

    def update_running(self, mean: torch.Tensor, var: torch.Tensor, n: float) -> None:
        with torch.no_grad():
            mom = self.momentum
            self.running_mean.mul_(1 - mom).add_(mom * mean.flatten())
            self.running_var.mul_(1 - mom).add_(mom * (var * (n / max(n - 1.0, 1.0))).flatten())
            self.num_batches_tracked += 1

    def eval_affine(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-channel (scale, shift) of eval mode, cached until a parameter or statistic changes: in-place
        updates (``load_state_dict``, training steps) bump a tensor's version, ``.to()`` replaces its storage."""
        cache = self.__dict__.get("_affine_cache")
        if cache is not None and self.__dict__.get("_frozen"):
            return cache[1], cache[2]
        tensors = (self.weight, self.bias, self.running_mean, self.running_var)
        # With grad: keep the graph to the affine parameters. Inference tensors have no version counter.
        if torch.is_grad_enabled() or any(t.is_inference() for t in tensors):
            scale = self.weight * torch.rsqrt(self.running_var + self.eps)
            return scale, self.bias - self.running_mean * scale
        key = tuple((t.data_ptr(), t._version, t.dtype) for t in tensors)
        if cache is None or cache[0] != key:
            scale = self.weight * torch.rsqrt(self.running_var + self.eps)
            shift = self.bias - self.running_mean * scale
            cache = self._affine_cache = (key, scale.contiguous(), shift.contiguous())
        return cache[1], cache[2]

    def forward(self, x: torch.Tensor, m: torch.Tensor | None = None) -> torch.Tensor:
        x = x.float()
        if self.training:
            mean, var = _masked_moments(x, m, (0, 1))
            n = float(m.sum()) if m is not None else float(x.shape[0] * x.shape[1])
            self.update_running(mean, var, n)
            scale = self.weight * torch.rsqrt(var + self.eps)
            return (x - mean) * scale + self.bias
        scale, shift = self.eval_affine()
        return x * scale + shift


class _NormActTrain(torch.autograd.Function):
    """Training forward and backward of ``NormAct`` in two memory passes each (model/csrc/ops.cpp), where
    autograd of the plain twin makes ~10: forward = per-set moments, then relu(a x + s); backward = per-set
    sums of g and g·x, then dx = g·a + [valid]·(α + β·x) with the paths through the set's mean and variance
    and through BN's batch variance (a function of every set's variance) folded into α, β."""

    @staticmethod
    def forward(ctx, x, lengths, gamma, beta, eps_bn):
        ext = _fused_ext()
        mean, var = ext.masked_moments(x, lengths)  # (B, 1, C) fp32
        cnt = lengths.to(torch.float32).clamp_min(1.0).view(-1, 1, 1)
        inv = torch.rsqrt(var + CN_EPS)
        w = cnt / cnt.sum()
        var_bn = (var * inv * inv * w).sum(0, keepdim=True)  # (1, 1, C), as the twin
        r_bn = torch.rsqrt(var_bn + eps_bn)
        a = inv * (gamma * r_bn)
        s = beta - mean * a
        a, s = a.contiguous(), s.contiguous()
        y = ext.affine_relu(x, a, s)
        # y itself is not kept: the backward recomputes the ReLU's mask from x, a, s (one read fewer a pass).
        ctx.save_for_backward(x, lengths, mean, var, inv, a, s, gamma, r_bn, w, cnt)
        ctx.mark_non_differentiable(var_bn)
        return y, var_bn

    @staticmethod
    def backward(ctx, gy, _):
        x, lengths, mean, var, inv, a, s, gamma, r_bn, w, cnt = ctx.saved_tensors
        ext = _fused_ext()
        B, _, C = mean.shape
        gy = gy.contiguous()
        G1, G2 = (t.view(B, 1, C) for t in ext.affine_relu_grad_sums(gy, x, a, s))
        da = G2 - mean * G1  # y = relu(a (x − mean) + beta)
        d_mean = -a * G1
        d_inv = da * gamma * r_bn
        d_scale = (da * inv).sum(0, keepdim=True)  # bn_scale = gamma · r_bn
        d_gamma = d_scale * r_bn
        d_var_bn = d_scale * gamma * (-0.5) * r_bn**3
        # var_bn = Σ_b w_b v_b/(v_b + ε): d/dv = ε/(v + ε)² = ε·inv⁴; inv = (v + ε)^-1/2: d/dv = −inv³/2
        d_var = d_var_bn * w * CN_EPS * inv**4 - 0.5 * d_inv * inv**3
        d_var = torch.where(var > 0, d_var, torch.zeros_like(d_var))  # the moments' clamp at 0
        d_mean = d_mean - 2.0 * mean * d_var  # var = E[x²] − mean²
        alpha, beta_x = d_mean / cnt, 2.0 * d_var / cnt
        dx = ext.affine_relu_grad_x(gy, x, a, s, alpha.contiguous(), beta_x.contiguous(), lengths)
        return dx.to(x.dtype), None, d_gamma.view(C), G1.sum(0).view(C), None


def _fused_training(x: torch.Tensor, param: torch.Tensor) -> bool:
    """The training versions take fp32/bf16 activations and fp32 parameters (a float64 model, as the
    gradient checks build, runs the twins)."""
    return (x.is_cpu and x.dtype in _FUSED_DTYPES and param.dtype == torch.float32 and torch.is_grad_enabled()
            and _fused_enabled() and _fused_ext() is not None)


class NormAct(nn.Module):
    """ReLU(BN(CN(x))): the context-norm unit of the OANet family.

    With context norm, BN's statistics follow from CN's without another pass: every set has zero mean
    after CN, so the batch mean is 0 and the batch variance is the count-weighted mean of v/(v + ε) over
    sets (v the per-set variance). CN and BN then fold into one per-set affine + ReLU (exact, not an
    approximation), in training and inference alike.
    """

    def __init__(self, c: int):
        super().__init__()
        self.bn = MaskedBatchNorm(c, eps=1e-5)
        self.out_dtype = torch.float32  # bf16 when the layers it feeds run in bf16 (set by set_compute_dtype)

    def forward(self, x: torch.Tensor, m: torch.Tensor | None, lengths: torch.Tensor | None = None,
                moments: list[torch.Tensor] | None = None) -> torch.Tensor:
        """``moments``: x's [mean, var] where the GEMM that made x took them (``norm_linear``), else None."""
        ext = None if self.training or self.bn.weight.dtype != torch.float32 else fused_ops(x)
        if ext is not None:
            lengths = lengths_of(m, lengths)
            scale, shift = self.bn.eval_affine()
            return ext.norm_act(x.contiguous(), lengths, scale, shift, CN_EPS, self.out_dtype == torch.bfloat16,
                                moments or [])
        if self.training and _fused_training(x, self.bn.weight):
            if lengths is None:
                lengths = lengths_of(m) if m is not None else torch.full((x.shape[0],), x.shape[1])
            y, var_bn = _NormActTrain.apply(x.contiguous(), lengths.to(torch.int64).contiguous(),
                                            self.bn.weight, self.bn.bias, self.bn.eps)
            self.bn.update_running(torch.zeros_like(var_bn), var_bn, float(lengths.sum()))
            return y
        x = x.float()
        mean, var = _masked_moments(x, m, (1,))  # (B, 1, C)
        inv = torch.rsqrt(var + CN_EPS)
        if self.training:
            cnt = (m.sum(1, keepdim=True) if m is not None else x.new_full((x.shape[0], 1, 1), x.shape[1]))
            cnt = cnt.float()
            var_bn = (var * inv * inv * cnt).sum(0, keepdim=True) / cnt.sum()  # (1, 1, C)
            self.bn.update_running(torch.zeros_like(var_bn), var_bn, float(cnt.sum()))
            bn_scale, bn_shift = self.bn.weight * torch.rsqrt(var_bn + self.bn.eps), self.bn.bias
        else:
            bn_scale, bn_shift = self.bn.eval_affine()
        a = inv * bn_scale
        return torch.relu(torch.addcmul(bn_shift - mean * a, x, a))


def norm_affines(x: torch.Tensor, m: torch.Tensor | None, lengths: torch.Tensor | None, *units: NormAct,
                 moments: list[torch.Tensor] | None = None) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Each unit's eval-mode affine, y = relu(a x + s): [(a, s)] with (B, C) fp32 each, for units that all
    normalize x (on the fused ops' path): one pass of moments for all of them, none with ``moments`` (x's,
    when the GEMM that made x took them)."""
    lengths = lengths_of(m, lengths)
    scales, shifts = [], []
    for u in units:
        scale, shift = u.bn.eval_affine()
        scales.append(scale)
        shifts.append(shift)
    out = _fused_ext().norm_coeffs(x.contiguous(), lengths, scales, shifts, CN_EPS, moments or [])
    return [(out[i], out[i + 1]) for i in range(0, len(out), 2)]


class PointCN(nn.Module):
    """Residual PointCN block: 2 × (CN → BN → ReLU → Linear) + identity."""

    def __init__(self, c: int):
        super().__init__()
        self.n1, self.n2 = NormAct(c), NormAct(c)
        self.l1, self.l2 = Linear(c, c), Linear(c, c)

    def forward(self, x: torch.Tensor, m: torch.Tensor | None, lengths: torch.Tensor | None = None) -> torch.Tensor:
        return self.run(x, m, lengths)[0]

    def run(self, x: torch.Tensor, m: torch.Tensor | None, lengths: torch.Tensor | None = None,
            moments: list[torch.Tensor] | None = None) -> tuple[torch.Tensor, list[torch.Tensor] | None]:
        """The block and the moments of its output (``norm_linear``); ``moments``: those of x, or None."""
        h, hm = norm_linear(self.n1, self.l1, x, m, lengths, x_moments=moments, moments=True)
        return norm_linear(self.n2, self.l2, h, m, lengths, residual=x, x_moments=hm, moments=True)


def masked_mean(x: torch.Tensor, m: torch.Tensor | None, lengths: torch.Tensor | None = None) -> torch.Tensor:
    """(B, N, C) → (B, 1, C) mean over valid points; a bf16 x's by the fused moments, in fp32
    (torch's bf16 reduction costs ~35 µs at N = 64, most of it set-up), which a bf16 GEMM rounds as torch's
    mean would. fp32 keeps torch's summation order: a last-bit change there can flip CSLB's order."""
    ext = fused_ops(x) if x.dim() == 3 and x.dtype == torch.bfloat16 else None
    if ext is not None:
        return ext.masked_moments(x.contiguous(), lengths_of(m, lengths))[0]
    if m is None:
        return x.mean(1, keepdim=True)
    return (x * m).sum(1, keepdim=True) / m.sum(1, keepdim=True).clamp_min(1.0)


# --------------------------------------------------------------------------- CSLB


class CSLB(nn.Module):
    """Causal Sequence Learning Block: learned scores → sequence order.

    Training: y = softmax((g + log s)/τ) over the valid points with Gumbel noise g; Y = y[I];
    R = 1 − detach(Y) + Y (value 1, gradient of Y), F' = F[I]·R. Inference: no noise, R ≡ 1.
    """

    def __init__(self, c: int, tau: float):
        super().__init__()
        self.tau = tau
        self.l1 = Linear(c, c)
        self.norm = NormAct(c)
        self.l2 = Linear(c, 1)

    def forward(self, f: torch.Tensor, m: torch.Tensor | None, order: torch.Tensor | None = None,
                lengths: torch.Tensor | None = None):
        h, moments = norm_linear(None, self.l1, f, m, lengths, moments=True)
        s = norm_linear(self.norm, self.l2, h, m, lengths, x_moments=moments)
        ext = fused_ops(s) if not self.training else None
        if ext is not None:  # the scores and their order in one call
            own, s = ext.cslb_order(s.contiguous(), lengths_of(m, lengths))
            order = own if order is None else order
        else:
            s = torch.sigmoid(cast(s, torch.float32))[..., 0]  # (B, N) in (0, 1)
            if order is None:
                key = s if m is None else torch.where(m[..., 0] > 0, s, torch.full_like(s, -1.0))
                # Stable sort: equal scores (identical inputs) keep input order, so eval is deterministic.
                order = torch.sort(key, dim=1, descending=True, stable=True).indices  # (B, N)
        f_sorted = take_rows(f, order)
        if self.training:
            logit = torch.log(s.clamp_min(1e-12))
            u = torch.rand_like(logit).clamp(1e-10, 1.0 - 1e-7)
            z = (logit - torch.log(-torch.log(u))) / self.tau
            if m is not None:
                z = z.masked_fill(m[..., 0] <= 0, float("-inf"))
            y = torch.softmax(z, dim=1)
            Y = torch.gather(y, 1, order)
            R = 1.0 - Y.detach() + Y
            f_sorted = f_sorted * R[..., None].to(f_sorted.dtype)
        return f_sorted, order, s


# --------------------------------------------------------------------------- LGPL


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
    CPU tensors run the C++ kernel (O(N) memory), which gives exactly ``spatial_knn_ref``'s result.
    """
    B, N, _ = x.shape
    lengths = None
    if mask is not None:
        lengths = mask.sum(1, dtype=torch.int64)
        if not torch.equal(mask.bool(), torch.arange(N, device=mask.device)[None, :] < lengths[:, None]):
            raise ValueError("spatial_knn: mask must mark each set's valid points first (a prefix mask)")
    ext = load_kernel() if x.device.type == "cpu" else None
    if ext is None:
        return spatial_knn_ref(x, mask, k)
    isa = {"avx512": 2, "avx2": 1}.get(kernel_isa() or "", -1)  # honours CORRMAMBA_SCAN_ISA
    # The reference also computes in fp32, so converting other dtypes first gives the same graph.
    return ext.knn(x.float().contiguous(), lengths, k, isa)


class _LgplEdgesTrain(torch.autograd.Function):
    """relu(A_i − Σ_p Q_p[j_p]) over the grouped neighbours for training: the fused kernel forward and a
    backward of one masked product plus one scatter of its rows per position (``lgpl_edges_grad_q``; its
    twin ``lgpl_grad_q_ref``), where autograd of the twin scatters through an int64 index per element for
    each of the k/g gathers."""

    @staticmethod
    def forward(ctx, anchor, q, grouped):
        h = _fused_ext().lgpl_edges(anchor.contiguous(), q.contiguous(), grouped)
        ctx.save_for_backward(h, grouped)
        ctx.q_dtype = q.dtype
        return h

    @staticmethod
    def backward(ctx, gh):
        h, grouped = ctx.saved_tensors
        B, N, G, P = grouped.shape
        C = h.shape[-1] // G
        g = (gh.float() * (h > 0)).view(B, N, G, C)
        dq = _fused_ext().lgpl_edges_grad_q(g, grouped)  # lgpl_grad_q_ref's sums, 7-9x faster
        return g.sum(2).to(gh.dtype), dq.to(ctx.q_dtype), None


def lgpl_grad_q_ref(g: torch.Tensor, grouped: torch.Tensor) -> torch.Tensor:
    """The plain twin of the kernel ``lgpl_edges_grad_q``: dq (B, N, P*C) fp32 from the masked gradient g
    (B, N, G, C), one row-indexed ``index_add_`` per position (rows added in order, as the kernel does)."""
    B, N, G, P = grouped.shape
    C = g.shape[-1]
    flat = grouped + torch.arange(0, B * N, N, device=grouped.device).view(B, 1, 1, 1)
    dq = torch.zeros(B * N, P, C)
    src = g.reshape(B * N * G, C)
    for p in range(P):
        dq[:, p].index_add_(0, flat[..., p].reshape(-1), src, alpha=-1.0)
    return dq.view(B, N, P * C)


class LGPL(nn.Module):
    """Local Graph Pattern Learning with group-wise graph convolution.

    The k neighbours of each anchor are sorted by feature distance to the anchor and split into g groups
    of k/g. The 1×(k/g) convolution over edges e_ij = [f_i ‖ f_i − f_ij] is computed in factored form:
    W_a f_i + W_b (f_i − f_j) = (W_a + W_b) f_i − W_b f_j, so the 2C-wide edge tensor is never built.
    Then ReLU, the 1×g convolution, and IN → BN → ReLU.
    """

    def __init__(self, c: int, k: int, groups: int):
        super().__init__()
        assert k % groups == 0, "knn must be a multiple of groups"
        self.k, self.g, self.p = k, groups, k // groups
        # conv1: per position p in a group, weights on [f_i, f_i - f_j] (2C → C).
        self.w_anchor = nn.Parameter(torch.empty(self.p, c, c))
        self.w_diff = nn.Parameter(torch.empty(self.p, c, c))
        self.b1 = nn.Parameter(torch.zeros(c))
        self.conv2 = Linear(groups * c, c)  # 1×g convolution
        self.norm = NormAct(c)
        bound = 1.0 / math.sqrt(2 * c * self.p)
        nn.init.uniform_(self.w_anchor, -bound, bound)
        nn.init.uniform_(self.w_diff, -bound, bound)

    def group(self, f: torch.Tensor, nbr: torch.Tensor) -> torch.Tensor:
        """(B, N, g, k/g) neighbour indices: the k neighbours sorted by feature distance to the anchor."""
        B, N, C = f.shape
        ext = fused_ops(f.detach())
        if ext is not None:
            return ext.lgpl_group(f.detach().contiguous(), nbr.contiguous(), self.g)
        with torch.no_grad():  # grouping by feature similarity is a discrete choice: no gradient
            fn = take_rows(f, nbr.reshape(B, N * self.k)).view(B, N, self.k, C)
            dist = (fn.float() - f[:, :, None].float()).pow(2).sum(-1)  # (B, N, k)
            rank = torch.sort(dist, dim=-1, stable=True).indices
            return torch.gather(nbr, 2, rank).view(B, N, self.g, self.p)

    def anchor_weight(self) -> torch.Tensor:
        return (self.w_anchor + self.w_diff).sum(0)  # Σ_p (W_a,p + W_b,p)

    def packed_weights(self) -> tuple[torch.Tensor | AmxWeight | None, torch.Tensor | AmxWeight | None]:
        """The inference GEMMs' packed weights (``packed_weight``; None where the plain GEMM runs): the anchor's
        Σ_p (W_a,p + W_b,p), and every W_b,p stacked (p·C, C) for all positions in one GEMM."""
        C = self.w_diff.shape[-1]
        pa = packed_weight(self, "anchor", (self.w_anchor, self.w_diff), self.anchor_weight)
        pq = packed_weight(self, "diff", (self.w_diff,), lambda: self.w_diff.reshape(self.p * C, C))
        return pa, pq

    def forward(self, f: torch.Tensor, grouped: torch.Tensor, m: torch.Tensor | None,
                lengths: torch.Tensor | None = None) -> torch.Tensor:
        B, N, C = f.shape
        w = self.w_diff.dtype
        fw = cast(f, w)
        pa, pq = self.packed_weights()
        anchor = F.linear(fw, self.anchor_weight(), self.b1) if pa is None else packed_linear(fw, pa, self.b1)
        ext = fused_ops(anchor)
        if ext is not None:
            # W_b,p f_j for every point j and position p in one GEMM, (B, N, p·C); the kernel sums the rows.
            q = F.linear(fw, self.w_diff.reshape(self.p * C, C)) if pq is None else packed_linear(fw, pq, None)
            h = ext.lgpl_edges(anchor.contiguous(), q, grouped.contiguous())
        elif self.training and _fused_training(anchor, self.w_diff):
            h = _LgplEdgesTrain.apply(anchor, F.linear(fw, self.w_diff.reshape(self.p * C, C)),
                                      grouped.contiguous())
        else:  # the plain twin: gathers of each position's projection
            out = anchor[:, :, None, :].expand(B, N, self.g, C)
            for p in range(self.p):
                q = F.linear(fw, self.w_diff[p])  # W_b,p f_j for every j
                out = out - take_rows(q, grouped[..., p].reshape(B, N * self.g)).view(B, N, self.g, C)
            h = F.relu(out).reshape(B, N, self.g * C)
        y, moments = norm_linear(None, self.conv2, h, m, lengths, moments=True)
        return self.norm(y, m, lengths, moments)


# --------------------------------------------------------------------------- CAMF


class _ConvSiluTrain(torch.autograd.Function):
    """SiLU(causal depthwise conv) for training: the fused kernel forward, and a backward of two passes
    (model/csrc/ops.cpp) where autograd of the twin's K shifted products makes ~3K."""

    @staticmethod
    def forward(ctx, x, w, b):
        w, b = w.float().contiguous(), b.float().contiguous()
        ctx.save_for_backward(x, w, b)
        return _fused_ext().conv_silu(x, w, b)

    @staticmethod
    def backward(ctx, gy):
        x, w, b = ctx.saved_tensors
        dx, dw, db = _fused_ext().conv_silu_grad(gy.float().contiguous(), x, w, b)
        return dx.to(x.dtype), dw, db


class MambaBlock(nn.Module):
    """F_M = F + M1(SSM(CNN(M2(F))) ⊙ SiLU(M3(F))) with a causal depthwise conv and the selective scan."""

    def __init__(self, c: int, cfg: CorrMambaConfig):
        super().__init__()
        di, n, r = cfg.expand * c, cfg.d_state, cfg.dt_rank
        self.di, self.n, self.r = di, n, r
        self.in_proj = Linear(c, 2 * di)  # M2 and M3 in one GEMM
        self.conv_w = nn.Parameter(torch.empty(cfg.d_conv, di))
        self.conv_b = nn.Parameter(torch.zeros(di))
        self.x_proj = Linear(di, r + 2 * n, bias=False)
        self.dt_proj = Linear(r, di, bias=False)
        self.dt_bias = nn.Parameter(torch.empty(di))
        self.A_log = nn.Parameter(torch.log(torch.arange(1, n + 1, dtype=torch.float32)).repeat(di, 1))
        self.D = nn.Parameter(torch.ones(di))
        self.out_proj = Linear(di, c)  # M1
        nn.init.uniform_(self.conv_w, -1.0 / math.sqrt(cfg.d_conv), 1.0 / math.sqrt(cfg.d_conv))
        nn.init.uniform_(self.dt_proj.weight, -(r**-0.5), r**-0.5)
        # Mamba's Δ initialisation: softplus(bias) log-uniform in [1e-3, 1e-1].
        dt = torch.exp(torch.rand(di) * (math.log(0.1) - math.log(1e-3)) + math.log(1e-3))
        with torch.no_grad():
            self.dt_bias.copy_(dt + torch.log(-torch.expm1(-dt)))

    def state_matrix(self) -> torch.Tensor:
        """A = −exp(A_log) (d_inner, d_state), fp32; kept with the packed weights where no gradient flows."""
        if self.A_log.is_inference() or (self.A_log.requires_grad and torch.is_grad_enabled()):
            return -torch.exp(self.A_log.float())
        return derived(self, "A", (self.A_log,), lambda: -torch.exp(self.A_log.float()))

    def delta_projection(self) -> torch.Tensor:
        """Δ's second projection (d_inner, dt_rank) for the scan; where no gradient flows, a view of a kept
        (dt_rank, d_inner) copy, the layout the kernel reads (its transposed copy cost ~7 µs a call)."""
        w = self.dt_proj.weight
        if w.is_inference() or (w.requires_grad and torch.is_grad_enabled()):
            return w
        return derived(self, "dt_proj_t", (w,), lambda: w.t().contiguous()).t()

    def causal_conv(self, x: torch.Tensor) -> torch.Tensor:
        """Depthwise causal conv along the sequence, channel-last: y_t = b + Σ_j w_j x_{t−K+1+j}."""
        K = self.conv_w.shape[0]
        xp = F.pad(x, (0, 0, K - 1, 0))
        L = x.shape[1]
        y = self.conv_b + xp[:, K - 1 : K - 1 + L] * self.conv_w[K - 1]
        for j in range(K - 1):
            y = y + xp[:, j : j + L] * self.conv_w[j]
        return y

    def forward(self, f: torch.Tensor, lengths: torch.Tensor | None) -> torch.Tensor:
        return self.run(f, lengths)[0]

    def run(self, f: torch.Tensor, lengths: torch.Tensor | None) -> tuple[torch.Tensor, list[torch.Tensor] | None]:
        """F_M and its moments for the norm unit after it (``norm_linear``; None off the fused GEMM paths)."""
        xz = self.in_proj(f)
        x, z = xz[..., : self.di], xz[..., self.di :]
        ext = fused_ops(x)
        if ext is not None:
            x = ext.conv_silu(x, self.conv_w.float().contiguous(), self.conv_b.float().contiguous())
        elif self.training and _fused_training(x, self.conv_w):
            x = _ConvSiluTrain.apply(x, self.conv_w, self.conv_b)
        else:
            x = F.silu(self.causal_conv(x))
        dbc = self.x_proj(x)
        Bm = dbc[..., self.r : self.r + self.n]
        Cm = dbc[..., self.r + self.n :]
        A = self.state_matrix()
        # In inference the scan reads B, C and z where they are (column slices; z in bf16 on the AMX path), and
        # computes Δ's second projection (8 inputs a channel) per step instead of reading a (B, L, d) Δ.
        y = selective_scan_channels_last(
            x.contiguous(), dbc[..., : self.r], A, Bm, Cm, self.D.float(), z=z, delta_bias=self.dt_bias.float(),
            delta_softplus=True, lengths=lengths, delta_proj=self.delta_projection(),
        )
        return norm_linear(None, self.out_proj, y, None, lengths, residual=f, moments=True)


class CAMF(nn.Module):
    """Channel-Aware Mamba Filter: Mamba block, then F_CA = ReLU(BN(CN(F_M))) ⊙ σ(M(ReLU(M(AvgPool))))."""

    def __init__(self, c: int, cfg: CorrMambaConfig):
        super().__init__()
        self.mamba = MambaBlock(c, cfg)
        self.norm = NormAct(c)
        self.att1 = Linear(c, c // cfg.attention_reduction)
        self.att2 = Linear(c // cfg.attention_reduction, c)

    def forward(self, f: torch.Tensor, m: torch.Tensor | None, lengths: torch.Tensor | None,
                residual: torch.Tensor | None = None, rows: torch.Tensor | None = None) -> torch.Tensor:
        """F_CA, or residual + F_CA in one pass when ``residual`` is given; with ``rows``, residual +
        take_rows(F_CA, rows) (F_CA taken back to the residual's order as it is added)."""
        fm, moments = self.mamba.run(f, lengths)
        fcn = self.norm(fm, m, lengths, moments)
        w = self.gate(masked_mean(fcn, m, lengths))
        return fcn * w if residual is None else residual_add(residual, fcn, scale=w, rows=rows)

    def gate(self, pooled: torch.Tensor) -> torch.Tensor:
        """σ(M(ReLU(M(pooled)))) (B, 1, C) fp32: one extension call where both GEMMs run on AMX tiles."""
        a1, a2 = self.att1.amx_weight(), self.att2.amx_weight()
        if a1 is not None and a2 is not None and pooled.is_contiguous() and fused_ops(pooled) is not None:
            return bf16_gemm_ext().channel_gate(pooled, a1.tiles, a1.n_out, self.att1.bias, a2.tiles, a2.n_out,
                                          self.att2.bias)
        if self.att1.weight.dtype == torch.float32 == pooled.dtype:  # one row a set: torch's GEMM (as ``small``)
            a = F.relu(F.linear(pooled, self.att1.weight, self.att1.bias))
            return torch.sigmoid(F.linear(a, self.att2.weight, self.att2.bias))
        return torch.sigmoid(self.att2(F.relu(self.att1(pooled))).float())


# --------------------------------------------------------------------------- order-aware block


def _map_softmax(logits: torch.Tensor) -> torch.Tensor:
    """The order-aware block's row softmax (plain twin). Under bf16 autocast the (B, N, 500) maps stay bf16
    from their GEMM to the next (softmax's statistics are fp32 inside the kernel), where autocast would take
    them to fp32 for the softmax and back to bf16 for the product, and their gradients the same way: about a
    quarter of the block's training time at N = 1000."""
    if logits.dtype == torch.bfloat16 and torch.is_autocast_enabled("cpu"):
        with torch.autocast("cpu", enabled=False):
            return torch.softmax(logits, dim=-1)
    return torch.softmax(logits.float(), dim=-1)


class OAFilter(nn.Module):
    """OANet's order-aware filter on the k clusters: point-wise, cluster-wise ("spatial") and point-wise."""

    def __init__(self, c: int, k: int):
        super().__init__()
        self.n1 = NormAct(c)
        self.l1 = Linear(c, c)
        self.bn2 = MaskedBatchNorm(k)
        self.l2 = Linear(k, k)
        self.n3 = NormAct(c)
        self.l3 = Linear(c, c)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, k, C)
        h = norm_linear(self.n1, self.l1, x, None, None)
        if fused_ops(h) is None:  # the plain twin (training, reference): clusters as channels, (B, C, k)
            ht = h.float().transpose(1, 2)
            ht = ht + self.l2(F.relu(self.bn2(ht, None)))
            h = ht.transpose(1, 2)
        else:
            h = self.mix_clusters(h)
        return norm_linear(self.n3, self.l3, h, None, None, residual=x)

    def cluster_weights(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``mix_clusters``' AMX operands, kept: W₂ (k, k_pad) with its columns zero-padded to a tile multiple,
        and b₂ as an fp32 column (k, 1)."""
        k = self.l2.out_features
        kp = tile_multiple(k)
        w2 = derived(self, "l2_padded", (self.l2.weight,), lambda: F.pad(self.l2.weight, (0, kp - k)).contiguous())
        b2 = derived(self, "l2_bias_rows", (self.l2.bias,), lambda: self.l2.bias.float()[:, None].contiguous())
        return w2, b2

    def mix_clusters(self, h: torch.Tensor) -> torch.Tensor:
        """The twin's cluster-wise step, h + W₂·ReLU(BN(h)) + b₂ over the k clusters, in the (B, k, C) layout
        as one batched GEMM: the twin's transposed (B, C, k) map costs three strided copies per layer."""
        scale, shift = self.bn2.eval_affine()
        h = h.contiguous()  # bf16 from the AMX GEMM before it: read as it is, no fp32 copy
        g = fused_ops(h).row_affine_relu(h, scale.float(), shift.float(), self.l2.weight.dtype == torch.bfloat16)
        amx = bf16_gemm_ext() if _packable(self.l2.weight) else None
        if amx is not None:  # W₂ (k × k, columns padded to 32) times g on AMX, h + b₂ added in its epilogue
            w2, b2 = self.cluster_weights()
            # fp32 out: (h + b₂ in fp32) + W₂·g, the sum h + b₂ made in the epilogue, never written
            return amx.amx_linear(w2, amx.amx_pack_t(g, w2.shape[1]), h.shape[2], None, h, False, add_row=b2)
        if _f32_everywhere(self.l2.weight) and h.dtype == torch.float32 and h.shape[2] % 16 == 0:
            # W₂ (k × k) shared by every set, g (B, k, C) the per-set operand; b₂ per output row, h in the epilogue
            return fused_ops(h).linear_f32(self.l2.weight, g, h.shape[2], None, h, row_bias=self.l2.bias)[0]
        w = self.l2.weight.expand(h.shape[0], -1, -1)
        return residual_add(h.float(), torch.baddbmm(self.l2.bias[:, None], w, g))


class OrderAwareBlock(nn.Module):
    """DiffPool (softmax over points) → OAFilter → DiffUnpool (softmax over clusters) → fuse with input."""

    def __init__(self, c: int, k: int):
        super().__init__()
        self.pool_norm = NormAct(c)
        self.pool = Linear(c, k)
        self.filter = OAFilter(c, k)
        self.unpool_norm = NormAct(c)
        self.unpool = Linear(c, k)
        self.fuse = Linear(2 * c, c)

    def forward(self, f: torch.Tensor, m: torch.Tensor | None, lengths: torch.Tensor | None = None) -> torch.Tensor:
        return self.run(f, m, lengths)[0]

    def run(self, f: torch.Tensor, m: torch.Tensor | None, lengths: torch.Tensor | None = None,
            moments: list[torch.Tensor] | None = None) -> tuple[torch.Tensor, list[torch.Tensor] | None]:
        """The block and the moments of its output, taken on the fused GEMM paths (else None); ``moments``: f's."""
        ext = fused_ops(f)
        if ext is None:  # the plain twin (training, reference)
            # DiffPool's logits made transposed, (B, k, N), so that its softmax over the points runs along
            # contiguous rows. The pool bias is constant along each row: it cancels and its gradient is 0, so
            # it is left out (adding it costs a broadcast copy of the map, and its zero gradient a reduction).
            # The mask goes in place: the product keeps its inputs for the backward, not its output.
            hT = cast(self.pool_norm(f, m), self.pool.weight.dtype).transpose(1, 2)
            St = torch.bmm(self.pool.weight.expand(f.shape[0], -1, -1), hT)  # (a matmul would return a transpose)
            St = _map_softmax(St if m is None else St.masked_fill_(m.transpose(1, 2) <= 0, float("-inf")))
            pooled = self.filter(St @ f.to(St.dtype))  # (B, k, C)
            S2 = _map_softmax(self.unpool(self.unpool_norm(f, m)))  # (B, N, k), over clusters
            up = S2 @ pooled.to(S2.dtype)  # (B, N, C)
            return f + self.fuse(torch.cat([f.to(up.dtype), up], dim=-1)), None
        w = self.fuse.weight.dtype
        B, N, C = f.shape
        fw = cast(f, w)
        amx = bf16_gemm_ext() if _packable(self.pool.weight) else None
        if amx is not None:
            return self._forward_amx(amx, f, fw, m, lengths, moments)
        p_up, p_f = self.fuse_weights()
        if isinstance(p_up, F32Weight) and isinstance(p_f, F32Weight) and C % 16 == 0 and f.dtype == torch.float32:
            return self._forward_f32(ext, f, m, lengths, moments, p_up, p_f)
        h = cast(self.pool_norm(f, m, lengths, moments), self.pool.weight.dtype)
        # DiffPool logits made transposed, (B, k, N), so the softmax over the points runs on contiguous rows;
        # the pool bias is constant along each of those rows and cancels.
        St = torch.bmm(self.pool.weight.expand(B, -1, -1), h.transpose(1, 2))
        lowp = w == torch.bfloat16
        St = ext.softmax_rows(St.contiguous(), lengths, lowp)
        pooled = self.filter(torch.bmm(St, fw))  # (B, k, C)
        logits = norm_linear(self.unpool_norm, self.unpool, f, m, lengths, x_moments=moments)
        S2 = ext.softmax_rows(logits.contiguous(), None, lowp)  # over clusters
        up = torch.bmm(S2, cast(pooled, w))  # (B, N, C)
        return self.fuse_with_input(f, fw, up, lengths)

    def fuse_weights(self) -> tuple[torch.Tensor | AmxWeight | None, torch.Tensor | AmxWeight | None]:
        """The fuse GEMM's two halves packed (``packed_weight``; None where the plain GEMM runs): W_up for the
        unpooled features, W_f for the block's input."""
        wf = self.fuse.weight
        C = wf.shape[0]
        return (packed_weight(self, "fuse_up", (wf,), lambda: wf[:, C:]),
                packed_weight(self, "fuse_f", (wf,), lambda: wf[:, :C]))

    def unpool_weights(self) -> tuple[AmxWeight, torch.Tensor]:
        """DiffUnpool's AMX operands, kept: the weight packed with zero rows up to k_pad outputs (the softmax
        masks them), and its bias zero-padded to k_pad in fp32."""
        amx = bf16_gemm_ext()
        k = self.pool.out_features
        k_pad = tile_multiple(k)
        pu = derived(self, "unpool_padded", (self.unpool.weight,),
                     lambda: AmxWeight(amx.amx_pack(F.pad(self.unpool.weight, (0, 0, 0, k_pad - k))), k_pad))
        bu = derived(self, "unpool_bias_padded", (self.unpool.bias,), lambda: F.pad(self.unpool.bias.float(),
                                                                                      (0, k_pad - k)))
        return pu, bu

    def fuse_with_input(self, f: torch.Tensor, fw: torch.Tensor, up: torch.Tensor, lengths: torch.Tensor | None
                        ) -> tuple[torch.Tensor, list[torch.Tensor] | None]:
        """f + fuse([f ‖ up]) as two GEMMs on the halves of its weight (no concatenated copy), each adding into
        the fp32 residual: f + b + W_up·up, then + W_f·f (``fw``: f in the GEMMs' dtype); with the output's
        moments from the last GEMM's epilogue (AMX tiles or ``linear_f32``; else None)."""
        B, N, C = f.shape
        wf = self.fuse.weight
        p_up, p_f = self.fuse_weights()
        if p_up is None:
            t = torch.addmm(F.linear(up, wf[:, C:]).view(-1, C), fw.reshape(-1, C), wf[:, :C].t()).view(B, N, C)
            return residual_add(f, t, bias=self.fuse.bias), None
        t = packed_linear(up, p_up, self.fuse.bias, residual=f)
        if isinstance(p_f, F32Weight):
            return f32_linear(fw, p_f, None, t, moments=True, lengths=lengths)
        if not isinstance(p_f, AmxWeight):
            return packed_linear(fw, p_f, None, residual=t), None
        y, mean, var = bf16_gemm_ext().amx_linear_moments(fw.contiguous(), p_f.tiles, C, None, t, False, None, None,
                                                          lengths)
        return y, [mean, var]

    def _forward_f32(self, ext, f, m, lengths, moments, p_up: F32Weight, p_f: F32Weight):
        """The same block with every product on ``linear_f32`` (fp32 inference, ``_f32_weight``): the per-set
        operands are its per-set weights, f and the clusters as they are, hᵀ transposed once (zero-padded to a
        multiple of 16 points). The unpooled features are only ever read through the fuse GEMM's W_up, so
        W_up·(S₂·pooled) is computed as S₂·(pooled·W_upᵀ): a k × C × C product instead of an N × C × C one,
        and no (B, N, C) tensor of them. The output's moments come from the last GEMM's epilogue."""
        _, N, C = f.shape
        f = f.contiguous()
        lengths = lengths_of(m, lengths)
        # Both norm units' affines from one pass of moments (none when the GEMM that made f took them); hᵀ, the
        # pool unit's output transposed and zero-padded, made in one pass.
        pool_aff, unpool_aff = norm_affines(f, m, lengths, self.pool_norm, self.unpool_norm, moments=moments)
        ht = ext.affine_relu_t(f, *pool_aff, -(-N // 16) * 16)
        # DiffPool logits (B, k, N) = W_pool·hᵀ, their softmax over each set's points made in the GEMM; the pool
        # bias is constant along each row and cancels.
        St = ext.linear_f32(self.pool.weight, ht, N, softmax=True, softmax_lengths=lengths)[0]
        pooled = self.filter(ext.linear_f32(St, f, C)[0])  # (B, k, C)
        # DiffUnpool (B, N, k): the norm unit as the GEMM's prologue, the softmax over clusters in it.
        S2 = f32_linear(f, self.unpool.packed(), self.unpool.bias, pre=unpool_aff, softmax=True)
        pw = ext.linear_f32(pooled.contiguous(), p_up.wt, C)[0]  # pooled·W_upᵀ (B, k, C)
        t = ext.linear_f32(S2, pw, C, self.fuse.bias.float(), f)[0]  # f + b + W_up·up
        y, mean, var = ext.linear_f32(f, p_f.wt, C, None, t, moments=True, lengths=lengths)
        return y, [mean, var]

    def _forward_amx(self, amx, f, fw, m, lengths, moments):
        """The same block with all its products on AMX tiles: the per-set matrices (h, f, the pooled clusters)
        are packed on the fly, the point and cluster axes are padded to multiples of 32 with zeros that the
        softmaxes mask, and both softmaxes run in their GEMM's epilogue on the fp32 accumulators (no logits
        tensor is written or read back), unnormalized: their consumers scale each row by its 1 / sum."""
        B, N, C = f.shape
        k = self.pool.out_features
        n_pad, k_pad = tile_multiple(N), tile_multiple(k)
        valid_points = lengths if lengths is not None else torch.full((B,), N, dtype=torch.int64)
        # Both norm units of f in one pass of moments; each is applied where its GEMM reads f (never written).
        f = f.contiguous()
        pool_affine, unpool_affine = norm_affines(f, m, lengths, self.pool_norm, self.unpool_norm, moments=moments)
        # DiffPool logits transposed, (B, k, N_pad) = W_pool·hᵀ: the softmax over points then runs on rows, and
        # the pool bias, constant along each row, cancels.
        # Both softmaxes are left unnormalized: each row's 1 / sum scales the products of the GEMM after it.
        St, st_inv = amx.amx_linear_softmax(self.pool.weight, amx.amx_pack(f, *pool_affine), n_pad, None,
                                            valid_points)
        pooled = self.filter(amx.amx_linear(St, amx.amx_pack_t(fw, n_pad), C, None, None, False, st_inv))  # (B, k, C)
        # DiffUnpool: logits over k_pad clusters (zero weight rows past k, masked by the softmax).
        pu, bu = self.unpool_weights()
        S2, s2_inv = amx.amx_linear_softmax(f, pu.tiles, k_pad, bu, torch.full((B,), k, dtype=torch.int64),
                                            *unpool_affine)
        up = amx.amx_linear(S2, amx.amx_pack_t(cast(pooled, torch.bfloat16), k_pad), C, None, None, True, s2_inv)
        return self.fuse_with_input(f, fw, up, lengths)


# --------------------------------------------------------------------------- the network


class DecisionTrace:
    """Records, or replays, the network's discrete choices: the kNN graph, each layer's CSLB order and
    LGPL grouping.

    Those choices are sorts of computed values, so rounding at the level of 1e-7 (thread count, batch
    shape, a fused kernel) can swap two near-tied entries and move outputs by up to ~0.05. Replaying the
    choices of a reference run isolates the continuous arithmetic, which must then agree to ~1e-5.
    """

    def __init__(self, replay: dict[str, list[torch.Tensor]] | None = None):
        self.recorded: dict[str, list[torch.Tensor]] = {"knn": [], "order": [], "groups": []}
        self.replay = replay
        self._pos = {"knn": 0, "order": 0, "groups": 0}

    def record(self, **choices: torch.Tensor) -> None:
        for k, v in choices.items():
            self.recorded[k].append(v.clone())

    def replayed(self, key: str, advance: bool = True) -> torch.Tensor | None:
        if self.replay is None:
            return None
        i = self._pos[key]
        if advance:
            self._pos[key] = i + 1
        return self.replay[key][i]


class CorrMambaLayer(nn.Module):
    def __init__(self, cfg: CorrMambaConfig, in_channels: int):
        super().__init__()
        c = cfg.width
        self.embed = Linear(in_channels, c)
        self.cslb = CSLB(c, cfg.tau)
        self.lgpl = LGPL(c, cfg.knn, cfg.groups)
        self.camf = CAMF(c, cfg)
        self.pre = nn.ModuleList([PointCN(c) for _ in range(cfg.pointcn_blocks)])
        self.oa = OrderAwareBlock(c, cfg.clusters)
        self.post = nn.ModuleList([PointCN(c) for _ in range(cfg.pointcn_blocks)])
        self.predictor = Linear(c, 1)

    def forward(self, f_prev, inputs, nbr_orig, m, lengths, trace: DecisionTrace | None = None):
        with stage("cslb"):
            # Coordinates in fp32 also under bf16 autocast (training): bf16 rounds them by ~1 px at f ≈ 600,
            # and inference embeds them in fp32 (cast_model).
            with torch.autocast("cpu", enabled=False):
                f = self.embed(inputs.float(), residual=f_prev)
            f_sorted, order, scores = self.cslb(f, m, trace.replayed("order") if trace is not None else None,
                                                lengths)
            inv, nbr = sequence_graph(order, nbr_orig)
            m_sorted = None if m is None else take_rows(m, order)
        with stage("lgpl"):
            grouped = trace.replayed("groups") if trace is not None else None
            if grouped is None:
                grouped = self.lgpl.group(f_sorted, nbr)
            if trace is not None:
                trace.record(order=order, groups=grouped)
            h = self.lgpl(f_sorted, grouped, m_sorted, lengths)
        with stage("camf"):
            # f + F_CA back in input order: (f[order] + F_CA)[inv] = f + F_CA[inv], in one pass.
            f = self.camf(h, m_sorted, lengths, residual=f, rows=inv)
        with stage("pointcn"):
            moments = None  # of f, passed on from the GEMM that made it (``norm_linear``)
            for blk in self.pre:
                f, moments = blk.run(f, m, lengths, moments)
        with stage("order_aware"):
            f, moments = self.oa.run(f, m, lengths, moments)
        with stage("pointcn"):
            for blk in self.post:
                f, moments = blk.run(f, m, lengths, moments)
            logits = cast(self.predictor(f), torch.float32)[..., 0]
        return f, logits, order, scores


def layer_geometry(x: torch.Tensor, logits: torch.Tensor, mask: torch.Tensor | None,
                   lengths: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
    """A layer's weighted eight-point E (B, 3, 3) from its weights w = ReLU(tanh(logits)), and what it feeds
    the next layer (B, N, 2): the epipolar residual under E, log-scaled (raw values span 1e-8 … 1e2), and w,
    both detached as in OANet and zero at padded points."""
    x = x.float()
    ext = fused_ops(logits)
    if ext is not None:
        E, _, extra = ext.layer_geometry(x.contiguous(), logits.float().contiguous(), lengths)
        return E, extra
    w = F.relu(torch.tanh(logits.float()))
    E = weighted_eight_point(x, w, mask)
    r = torch.log1p(symmetric_epipolar_distance(x, E).detach() * 1e4).clamp(max=20.0) / 5.0
    extra = torch.stack([r, w.detach()], dim=-1)
    return E, extra if mask is None else extra * mask[..., None]


class CorrMamba(nn.Module):
    """Inputs: x (B, N, 4) normalized coordinates, side (B, N, 3) or None, mask (B, N) bool or None.

    Returns a dict with per-layer ``logits`` (list of (B, N)) and ``essentials`` (list of (B, 3, 3)), and the
    first layer's CSLB ``order`` (B, N) and ``scores``. Outputs are in input order; padded entries are
    meaningless (logits there are set to −1e4).
    """

    def __init__(self, config: CorrMambaConfig | None = None):
        super().__init__()
        self.config = cfg = config or CorrMambaConfig()
        base = 4 + cfg.side_channels
        self.layers = nn.ModuleList(
            [CorrMambaLayer(cfg, base if i == 0 else base + 2) for i in range(cfg.layers)]
        )

    def forward(self, x: torch.Tensor, side: torch.Tensor | None = None, mask: torch.Tensor | None = None,
                trace: DecisionTrace | None = None):
        with fused_switch_pinned():
            return self._forward(x, side, mask, trace)

    def native_outputs(self, x: torch.Tensor, side: torch.Tensor | None, mask: torch.Tensor | None) -> dict | None:
        """``forward``'s outputs from the native forward (``native_forward``), or None where it must not run
        (not attached, training mode, or what ``_native_isa`` rules out). It builds no autograd graph, so
        the predictor calls this without ``inference_mode`` and the module call around it."""
        native = self.__dict__.get("_native")
        isa = _native_isa(x) if native is not None and not self.training else None
        if isa is None:
            return None
        # The inputs (the side channels, the mask's zeroing) are built there, in one pass.
        side = None if side is None or not self.config.side_channels else side.float().contiguous()
        out = native(x.contiguous(), side, None if mask is None else mask.bool().contiguous(), isa)
        L = len(self.layers)
        return {"logits": out[:L], "essentials": out[L : 2 * L], "order": out[2 * L], "scores": out[2 * L + 1]}

    def _forward(self, x, side, mask, trace):
        B, N, _ = x.shape
        cfg = self.config
        if trace is None and (out := self.native_outputs(x, side, mask)) is not None:
            return out
        if cfg.side_channels:
            if side is None:  # not available: zero values, available flag 0
                side = x.new_zeros(B, N, cfg.side_channels)
            inputs0 = torch.cat([x, side.to(x.dtype)], dim=-1)
        else:
            inputs0 = x
        if mask is not None and bool(mask.all()):
            mask = None  # nothing padded (a set alone): the unmasked path skips every masking op
        lengths = None
        if mask is not None:
            mask = mask.bool()
            inputs0 = inputs0 * mask[..., None]
            lengths = mask.sum(1).to(torch.int64)
        m = None if mask is None else mask[..., None].float()
        nbr = trace.replayed("knn", advance=False) if trace is not None else None
        if nbr is None:
            with stage("knn"):
                nbr = spatial_knn(x, mask, cfg.knn)  # coordinates never change: one graph for all layers
        if trace is not None:
            trace.record(knn=nbr)
        logits_all, essentials, f, inputs = [], [], None, inputs0
        first_order = first_scores = None
        for layer in self.layers:
            f, logits, order, scores = layer(f, inputs, nbr, m, lengths, trace)
            if first_order is None:
                first_order, first_scores = order, scores
            with stage("eight_point"):
                E, extra = layer_geometry(x, logits, mask, lengths)
            if mask is not None:
                logits = logits.masked_fill(~mask, -1e4)
            logits_all.append(logits)
            essentials.append(E)
            inputs = torch.cat([inputs0, extra.to(inputs0.dtype)], dim=-1)
        return {"logits": logits_all, "essentials": essentials, "order": first_order, "scores": first_scores}


def set_compute_dtype(model: CorrMamba, dtype: torch.dtype) -> CorrMamba:
    """Inference in ``dtype`` (fp32, or bf16 for AMX GEMMs), converted once instead of autocast per call.

    GEMM weights (every ``Linear`` and the LGPL edge weights) take ``dtype`` and the norm units emit it, so
    a GEMM's input is produced in its dtype; statistics (norm moments, softmaxes), the scan, the residual
    stream and the eight-point solve stay fp32/float64."""
    for mod in model.modules():
        if isinstance(mod, Linear):
            mod.to(dtype)
        elif isinstance(mod, LGPL):
            for name in ("w_anchor", "w_diff", "b1"):
                getattr(mod, name).data = getattr(mod, name).data.to(dtype)
        elif isinstance(mod, NormAct):
            mod.out_dtype = dtype
    for layer in model.layers:
        layer.embed.float()  # coordinates in bf16 would be off by ~1e-3 (a pixel): embed them in fp32
        # Δ's projections are tiny GEMMs on the scan's fp32 input, and Δ, B and C set the scan's every step:
        # in bf16 one fixture set's probabilities moved by up to 0.096 instead of 0.035.
        layer.camf.mamba.x_proj.float()
        layer.camf.mamba.dt_proj.float()
    return model


def _native_isa(x: torch.Tensor) -> int | None:
    """The vector ISA for the native forward (as ``spatial_knn`` and ``selective_scan_channels_last`` pick it:
    2 = AVX-512, 1 = AVX2), or None where it must not run: it runs only what the Python fast path would run
    on AMX tiles, so not with the plain twins forced, the reference scan, the stage clock or a profiler (those
    observe the Python path's stages)."""
    if not (x.dtype == torch.float32 and x.is_cpu and not (x.requires_grad and torch.is_grad_enabled())
            and _fused_enabled() and stage_clock is None and not torch.autograd.profiler._is_profiler_enabled):
        return None
    isa = kernel_isa()
    return None if isa is None else {"avx512": 2, "avx2": 1}[isa]


def native_forward(model: CorrMamba) -> object | None:
    """The frozen model's forward as one extension call (model/csrc/forward.cpp), attached to the model
    (``CorrMamba._forward`` then calls it where ``_native_isa`` allows), or None where the Python fast path
    would not run its GEMMs throughout on the extension's kernels: bf16 on AMX tiles, or fp32 on ``linear_f32``
    (CPUs without AVX-512). Not with the plain twins forced, nor with inference tensors: then nothing is
    attached.

    It runs the same kernels on the same operands as the Python fast path, which stays the reference
    (tests/test_native_forward.py checks the two equal bit for bit); what it saves is the Python around ~230
    kernel calls a forward. The operands come from the layers' own accessors, so both paths read one copy."""
    if not _fused_enabled() or not model.__dict__.get("_frozen") or _fused_ext() is None:
        return None
    l1 = model.layers[0].cslb.l1
    if bf16_gemm_ext() is not None and _packable(l1.weight):
        kind, dtype = AmxWeight, torch.bfloat16
    elif isinstance(l1.packed(), F32Weight):
        kind, dtype = F32Weight, torch.float32
    else:  # fp32 with BLAS GEMMs (AVX-512), or inference tensors
        return None

    def packed(t: dict, i: dict, key: str, w, kinds: tuple[type, ...] = (kind,)) -> bool:
        if not isinstance(w, kinds):
            return False
        t[key], i[key + ".n"] = (w.tiles if isinstance(w, AmxWeight) else w.wt), w.n_out
        return True

    def lin(t: dict, i: dict, key: str, layer: Linear, kinds: tuple[type, ...] = (kind,)) -> bool:
        """``layer``'s GEMM weight (and bias) under ``key``; the skinny fp32 layers take ``kinds=(F32Weight,)``."""
        if not packed(t, i, key, layer.packed(), kinds):
            return False
        if layer.bias is not None:
            t[key + ".b"] = layer.bias.contiguous()
        return True

    def norm(t: dict, key: str, unit: NormAct | MaskedBatchNorm) -> None:
        scale, shift = (unit.bn if isinstance(unit, NormAct) else unit).eval_affine()
        t[key + ".scale"], t[key + ".shift"] = scale.float(), shift.float()

    layers, ints = [], []
    for layer in model.layers:
        t, i = {}, {}
        mb, oa = layer.camf.mamba, layer.oa
        pa, pq = layer.lgpl.packed_weights()
        up, pf = oa.fuse_weights()
        ok = [lin(t, i, "embed", layer.embed, (F32Weight,)), lin(t, i, "cslb.l1", layer.cslb.l1),
              lin(t, i, "cslb.l2", layer.cslb.l2), packed(t, i, "lgpl.anchor", pa), packed(t, i, "lgpl.diff", pq),
              lin(t, i, "lgpl.conv2", layer.lgpl.conv2), lin(t, i, "mamba.in_proj", mb.in_proj),
              lin(t, i, "mamba.x_proj", mb.x_proj, (F32Weight,)), lin(t, i, "mamba.out_proj", mb.out_proj),
              lin(t, i, "camf.att1", layer.camf.att1), lin(t, i, "camf.att2", layer.camf.att2),
              lin(t, i, "oa.filter.l1", oa.filter.l1), lin(t, i, "oa.filter.l3", oa.filter.l3),
              oa.filter.l2.weight.dtype == dtype, packed(t, i, "oa.fuse_up", up), packed(t, i, "oa.fuse_f", pf),
              lin(t, i, "predictor", layer.predictor), layer.lgpl.b1.dtype == dtype,
              kind is AmxWeight or model.config.width % 16 == 0]  # (_forward_f32's operands)
        units = {"cslb.norm": layer.cslb.norm, "lgpl.norm": layer.lgpl.norm, "camf.norm": layer.camf.norm,
                 "oa.pool_norm": oa.pool_norm, "oa.unpool_norm": oa.unpool_norm, "oa.filter.n1": oa.filter.n1,
                 "oa.filter.n3": oa.filter.n3}
        for part in ("pre", "post"):
            blocks = getattr(layer, part)
            i[f"{part}.blocks"] = len(blocks)
            for b, blk in enumerate(blocks):
                ok += [lin(t, i, f"{part}.{b}.l1", blk.l1), lin(t, i, f"{part}.{b}.l2", blk.l2)]
                units.update({f"{part}.{b}.n1": blk.n1, f"{part}.{b}.n2": blk.n2})
        if not all(ok) or any(u.out_dtype != dtype for u in units.values()):  # each feeds a GEMM in dtype
            return None
        for key, unit in [*units.items(), ("oa.filter.bn2", oa.filter.bn2)]:
            norm(t, key, unit)
        t["lgpl.anchor.b"] = layer.lgpl.b1
        i["lgpl.groups"] = layer.lgpl.g
        t["mamba.conv_w"], t["mamba.conv_b"] = mb.conv_w.float().contiguous(), mb.conv_b.float().contiguous()
        t["mamba.A"], t["mamba.D"], t["mamba.dt_bias"] = mb.state_matrix(), mb.D.float(), mb.dt_bias.float()
        t["mamba.dt_proj"] = mb.delta_projection().t().contiguous()  # (r, d): the kernel's layout, no copy
        t["oa.pool"] = oa.pool.weight
        if kind is AmxWeight:
            t["oa.filter.w2"], t["oa.filter.b2"] = oa.filter.cluster_weights()
            pu, t["oa.unpool.b"] = oa.unpool_weights()
            packed(t, i, "oa.unpool", pu)
            if oa.fuse.bias is not None:  # the fuse GEMM's bias, added with its first half
                t["oa.fuse_up.b"] = oa.fuse.bias
        else:  # _forward_f32's and mix_clusters' operands, and the channel gate's torch GEMMs
            t["oa.filter.w2"], t["oa.filter.b2"] = oa.filter.l2.weight, oa.filter.l2.bias
            lin(t, i, "oa.unpool", oa.unpool)
            t["oa.fuse.b"] = oa.fuse.bias.float()
            for key, gate in (("camf.att1", layer.camf.att1), ("camf.att2", layer.camf.att2)):
                t[key + ".torch"], t[key + ".torch.b"] = gate.weight, gate.bias
        layers.append(t)
        ints.append(i)
    from model.scan import CHUNK

    native = _fused_ext().NativeForward(layers, ints, {"knn": model.config.knn, "scan_chunk": CHUNK,
                                                       "side_channels": model.config.side_channels}, CN_EPS)
    model.__dict__["_native"] = native
    return native


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def cancelling_parameters(model: nn.Module) -> set[str]:
    """Parameters that take no part in the computation and so get no gradient (nor Adam state): each
    order-aware block's DiffPool bias, constant along every row of its softmax over the points. They stay
    for the checkpoint format."""
    return {f"{name}.pool.bias" for name, mod in model.named_modules() if isinstance(mod, OrderAwareBlock)}
