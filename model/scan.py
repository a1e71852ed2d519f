"""Selective scan (Mamba's S6 recurrence) with mamba-ssm ``selective_scan_fn`` semantics.

``selective_scan`` is the entry point with the mamba-ssm layout: u, delta, z (b, d, l); A (d, n);
B, C (b, n, l); D, delta_bias (d,). ``selective_scan_channels_last`` is the fast path the network uses:
u, delta, z (b, l, d); B, C (b, l, n); optional per-sequence ``lengths``. Both run the C++ CPU kernel in
``model/csrc`` (the native library, ``model.native``) through a ``torch.autograd.Function`` and fall back to
``selective_scan_ref``, the readable pure-PyTorch reference they are tested against.

Environment: ``CORRMAMBA_SCAN=reference`` forces the reference; ``CORRMAMBA_SCAN_CHUNK`` the checkpoint
interval (default 16 steps).
"""

from __future__ import annotations

import os

import torch
import torch.nn.functional as F

from model import native

# Checkpoint interval == time tile (steps). The backward recomputes one chunk of states and decays into a
# scratch of 2*K*n*W floats: K = 16 keeps it in L1 (33 KB at n = 16, AVX-512), which measured ~2x faster than
# K = 64; the forward is insensitive to K. Checkpoints cost b*(l/K)*n*d floats while training.
CHUNK = int(os.environ.get("CORRMAMBA_SCAN_CHUNK", "16"))
_ISAS = {"avx512": 2, "avx2": 1}


def selective_scan_ref(
    u: torch.Tensor,
    delta: torch.Tensor,
    A: torch.Tensor,
    B: torch.Tensor,
    C: torch.Tensor,
    D: torch.Tensor | None = None,
    z: torch.Tensor | None = None,
    delta_bias: torch.Tensor | None = None,
    delta_softplus: bool = False,
) -> torch.Tensor:
    """h_t = exp(Δ_t A) h_{t−1} + Δ_t B_t u_t;  y_t = C_t·h_t + D u_t;  out = y · silu(z).

    Computes in fp32, or in float64 when u is float64 (the tests' high-precision reference)."""
    dtype_in = u.dtype
    wd = torch.float64 if dtype_in == torch.float64 else torch.float32
    u, delta, A, B, C = u.to(wd), delta.to(wd), A.to(wd), B.to(wd), C.to(wd)
    if delta_bias is not None:
        delta = delta + delta_bias.to(wd)[None, :, None]
    if delta_softplus:
        delta = F.softplus(delta)
    b, d, l = u.shape
    n = A.shape[1]
    deltaA = torch.exp(torch.einsum("bdl,dn->bdln", delta, A))
    deltaB_u = torch.einsum("bdl,bnl,bdl->bdln", delta, B, u)
    h = u.new_zeros(b, d, n)
    ys = []
    for i in range(l):
        h = deltaA[:, :, i] * h + deltaB_u[:, :, i]
        ys.append(torch.einsum("bdn,bn->bd", h, C[:, :, i]))
    y = torch.stack(ys, dim=2)
    if D is not None:
        y = y + u * D.to(wd)[None, :, None]
    if z is not None:
        y = y * F.silu(z.to(wd))
    return y.to(dtype_in)


def _forced_reference() -> bool:
    return os.environ.get("CORRMAMBA_SCAN", "").strip().lower() == "reference"


def scan_implementation() -> str:
    """Returns "cpu_kernel" when calls run the C++ kernel, else "reference" (forced, or the build failed)."""
    if _forced_reference():
        return "reference"
    return "cpu_kernel" if native.load() is not None else "reference"


def kernel_isa() -> str | None:
    """Vector width the scan and kNN kernels use ("avx512" / "avx2", by the ISA level), or None when the
    reference runs."""
    ext = None if _forced_reference() else native.load()
    if ext is None:
        return None
    return "avx512" if int(ext.best_isa()) == 2 else "avx2"


class _ScanChannelsLast(torch.autograd.Function):
    @staticmethod
    def forward(ctx, u, delta, A, B, C, D, z, delta_bias, delta_softplus, lengths, save, isa):
        ctx.chunk = CHUNK  # the checkpoint layout the backward must read
        out, ck = native.load().fwd(u, delta, A, B, C, D, z, delta_bias, delta_softplus, lengths, save, isa, ctx.chunk)
        if save:
            ctx.save_for_backward(u, delta, A, B, C, D, z, delta_bias, lengths, ck)
        ctx.delta_softplus = delta_softplus
        ctx.isa = isa
        ctx.mark_non_differentiable(ck)
        return out

    @staticmethod
    def backward(ctx, dout):
        u, delta, A, B, C, D, z, delta_bias, lengths, ck = ctx.saved_tensors
        du, ddelta, dA, dB, dC, dD, dz, dbias = native.load().bwd(
            u, delta, A, B, C, D, z, delta_bias, ctx.delta_softplus, lengths, ck,
            dout.contiguous(), ctx.isa, ctx.chunk,
        )  # fmt: skip
        return (
            du, ddelta, dA, dB, dC,
            dD if D is not None else None,
            dz if z is not None else None,
            dbias if delta_bias is not None else None,
            None, None, None, None,
        )  # fmt: skip


def _reference_channels_last(u, delta, A, B, C, D, z, delta_bias, delta_softplus, lengths):
    """Reference semantics of the channel-last entry, lengths included (Δ = 0 is the identity step)."""
    wd = torch.float64 if u.dtype == torch.float64 else torch.float32
    dt = delta.to(wd)
    if delta_bias is not None:
        dt = dt + delta_bias.to(wd)
    if delta_softplus:
        dt = F.softplus(dt)
    mask = None
    if lengths is not None:
        steps = torch.arange(u.shape[1], device=u.device)
        mask = (steps[None, :] < lengths.to(u.device)[:, None]).to(wd)[:, :, None]
        dt = dt * mask
    y = selective_scan_ref(
        u.to(wd).transpose(1, 2), dt.transpose(1, 2), A, B.to(wd).transpose(1, 2), C.to(wd).transpose(1, 2),
        D, None if z is None else z.to(wd).transpose(1, 2),
    ).transpose(1, 2)  # fmt: skip
    if mask is not None:
        y = y * mask
    return y.to(u.dtype)


def _rows(t: torch.Tensor, *dtypes: torch.dtype) -> bool:
    """A (b, l, w) tensor the kernel's forward reads in place: fp32 (or ``dtypes``) rows of unit column stride."""
    return (t.dtype in (torch.float32, *dtypes) and t.dim() == 3 and t.stride(2) == 1
            and t.stride(0) == t.shape[1] * t.stride(1) and t.stride(1) >= t.shape[2])


def selective_scan_channels_last(
    u: torch.Tensor,
    delta: torch.Tensor,
    A: torch.Tensor,
    B: torch.Tensor,
    C: torch.Tensor,
    D: torch.Tensor | None = None,
    z: torch.Tensor | None = None,
    delta_bias: torch.Tensor | None = None,
    delta_softplus: bool = False,
    lengths: torch.Tensor | None = None,
    delta_proj: torch.Tensor | None = None,
) -> torch.Tensor:
    """Selective scan in channel-last layout: u, delta, z (b, l, d); B, C (b, l, n); A (d, n); D,
    delta_bias (d,); lengths (b,) int64 or None. Returns y (b, l, d) in u's dtype; autograd-capable.

    ``delta_proj`` (d, r): delta is (b, l, r) and Δ = delta · delta_projᵀ (Mamba's dt_proj, bias-free); in
    inference the kernel computes it per step (no (b, l, d) Δ is written), else it is computed first.

    With ``lengths``, steps t >= lengths[b] are skipped: y is 0 there, the state is not updated and they get
    no gradient, so padded batches cost nothing. Contiguous fp32 inputs are used without any copy; bf16/fp16
    are computed in fp32 and the output is cast back; float64 runs the (float64) reference."""
    if lengths is not None:
        lengths = lengths.to(device="cpu", dtype=torch.int64).contiguous()
    inputs = [u, delta, A, B, C, D, z, delta_bias]
    save = torch.is_grad_enabled() and any(t is not None and t.requires_grad for t in [*inputs, delta_proj])
    # float64 callers (equivariance/gradient checks) want float64 arithmetic, which the fp32 kernel lacks.
    reference = _forced_reference() or u.device.type != "cpu" or u.dtype == torch.float64 or native.load() is None
    if delta_proj is not None and (save or reference or u.dtype != torch.float32 or delta_proj.dtype != torch.float32
                                   or not _rows(delta)):
        return selective_scan_channels_last(u, F.linear(delta, delta_proj), A, B, C, D, z, delta_bias,
                                            delta_softplus, lengths)
    if reference:
        return _reference_channels_last(u, delta, A, B, C, D, z, delta_bias, delta_softplus, lengths)
    isa = _ISAS[kernel_isa() or "avx2"]
    dtype_in = u.dtype

    def f32(t: torch.Tensor | None) -> torch.Tensor | None:
        return None if t is None else t.to(torch.float32).contiguous()

    in_place = set()
    if not save:  # inference: B and C as column slices of one tensor, z as a slice in fp32 or bf16, uncopied
        if _rows(B) and _rows(C) and B.stride() == C.stride():
            in_place |= {3, 4}
        if z is not None and _rows(z, torch.bfloat16):
            in_place.add(6)
    if delta_proj is not None:  # inference on fp32 (see above): the kernel's forward alone, no autograd node
        in_place.add(1)
    args = [t if i in in_place else f32(t) for i, t in enumerate(inputs)]
    if delta_proj is not None:
        return native.load().fwd(*args, bool(delta_softplus), lengths, False, isa, CHUNK,
                                 delta_proj.t().contiguous())[0]
    y = _ScanChannelsLast.apply(*args, bool(delta_softplus), lengths, save, isa)
    return y if dtype_in == torch.float32 else y.to(dtype_in)


def selective_scan(
    u: torch.Tensor,
    delta: torch.Tensor,
    A: torch.Tensor,
    B: torch.Tensor,
    C: torch.Tensor,
    D: torch.Tensor | None = None,
    z: torch.Tensor | None = None,
    delta_bias: torch.Tensor | None = None,
    delta_softplus: bool = False,
) -> torch.Tensor:
    """mamba-ssm ``selective_scan_fn`` layout: u, delta, z (b, d, l); B, C (b, n, l).

    Transposes to channel-last and runs ``selective_scan_channels_last`` (the kernel, or the reference)."""
    if _forced_reference() or u.dtype == torch.float64 or native.load() is None:
        return selective_scan_ref(u, delta, A, B, C, D, z, delta_bias, delta_softplus)
    y = selective_scan_channels_last(
        u.transpose(1, 2), delta.transpose(1, 2), A, B.transpose(1, 2), C.transpose(1, 2), D,
        None if z is None else z.transpose(1, 2), delta_bias, delta_softplus,
    )  # fmt: skip
    return y.transpose(1, 2)
