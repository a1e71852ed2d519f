"""Selective scan (Mamba's S6 recurrence) with mamba-ssm ``selective_scan_fn`` semantics.

``selective_scan`` is the entry point with the mamba-ssm layout: u, delta, z (b, d, l); A (d, n);
B, C (b, n, l); D, delta_bias (d,). ``selective_scan_channels_last`` is the fast path the network uses:
u, delta, z (b, l, d); B, C (b, l, n); optional per-sequence ``lengths``. Both run the C++ CPU kernel in
``model/csrc`` (JIT-built once, cached) through a ``torch.autograd.Function`` and fall back, with a loud
warning, to ``selective_scan_ref``, the readable pure-PyTorch reference they are tested against.

Environment: ``CORRMAMBA_SCAN=reference`` forces the reference; ``CORRMAMBA_ISA`` caps the ISA level of every
kernel of the extension (``ISA_LEVELS``; default: the best the CPU has; ``none``: no extension, the plain
PyTorch twins everywhere), and ``set_isa`` does the same at run time; ``CORRMAMBA_EXT_DIR`` is the build cache;
``CORRMAMBA_SCAN_CHUNK`` the checkpoint interval (default 16 steps).
"""

from __future__ import annotations

import argparse
import contextlib
import glob
import hashlib
import importlib.util
import logging
import os
import sys
import threading
import warnings
from types import ModuleType

import torch
import torch.nn.functional as F

log = logging.getLogger(__name__)

_CSRC = os.path.join(os.path.dirname(os.path.abspath(__file__)), "csrc")
# -fopenmp must reach the linker too, or at::parallel_for silently runs on one thread.
_CFLAGS = ["-O3", "-fopenmp", "-std=c++17"]
_LDFLAGS = ["-fopenmp"]
# Checkpoint interval == time tile (steps). The backward recomputes one chunk of states and decays into a
# scratch of 2*K*n*W floats: K = 16 keeps it in L1 (33 KB at n = 16, AVX-512), which measured ~2x faster than
# K = 64; the forward is insensitive to K. Checkpoints cost b*(l/K)*n*d floats while training.
CHUNK = int(os.environ.get("CORRMAMBA_SCAN_CHUNK", "16"))
_ISAS = {"avx512": 2, "avx2": 1}
# The extension's ISA levels (model/csrc/isa.h), in order: each runs the kernels of those before it too.
ISA_LEVELS = ("none", "avx2", "avx512", "avx512_bf16", "amx")
_isa_listeners: list = []  # caches of what the ISA level decides, cleared when it changes (set_isa)

_lock = threading.Lock()
_ext: ModuleType | None = None
_load_error: str | None = None
_tried = False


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


def _ext_dir() -> str:
    return os.environ.get("CORRMAMBA_EXT_DIR") or os.path.join(
        os.path.expanduser("~"), ".cache", "corrmamba", "torch_extensions"
    )


def _sources() -> list[str]:
    return sorted(glob.glob(os.path.join(_CSRC, "*.cpp")))


def _build_name() -> str:
    """Name keyed by sources, headers, flags and torch version: any change builds a fresh extension."""
    h = hashlib.sha256()
    for path in sorted(glob.glob(os.path.join(_CSRC, "*.cpp")) + glob.glob(os.path.join(_CSRC, "*.h"))):
        h.update(os.path.basename(path).encode())
        with open(path, "rb") as f:
            h.update(f.read())
    h.update(" ".join(_CFLAGS + ["|"] + _LDFLAGS).encode())
    h.update(torch.__version__.encode())
    return f"corrmamba_scan_{h.hexdigest()[:12]}"


def _import_prebuilt(name: str, path: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        raise ImportError(f"cannot import {path}")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def load_kernel() -> ModuleType | None:
    """Build (first time, ~20 s) or load the cached C++ kernel; thread-safe and idempotent.

    Returns the extension module, or None (with a warning, once) when it cannot be built or the CPU has
    no AVX2/AVX-512; callers then use the reference."""
    global _tried
    with _lock:
        if not _tried:
            _build()
            _tried = True
    return _ext if _ext is None or _ext.isa_level() > 0 else None


def _build() -> None:
    """Build or import the extension into ``_ext`` (a bad CORRMAMBA_ISA raises; a failed build warns)."""
    global _ext, _load_error
    want = _env_isa()
    try:
        from torch.utils.cpp_extension import load

        name = _build_name()
        build_dir = os.path.join(_ext_dir(), name)
        prebuilt = os.path.join(build_dir, f"{name}.so")
        if os.path.exists(prebuilt):
            # The name hashes sources, flags and torch: an existing .so is current. Import it directly:
            # cpp_extension.load would take a lock file, which fails on a read-only root filesystem.
            ext = _import_prebuilt(name, prebuilt)
        else:
            os.makedirs(build_dir, exist_ok=True)
            ext = load(
                name=name,
                sources=_sources(),
                extra_cflags=_CFLAGS,
                extra_ldflags=_LDFLAGS,
                extra_include_paths=[_CSRC],
                build_directory=build_dir,
                verbose=False,
            )
        if ext.cpu_isa_level() == 0:
            raise RuntimeError("CPU supports neither AVX-512 nor AVX2+FMA")
        if want is not None:
            ext.set_isa_cap(ISA_LEVELS.index(want))
        _ext = ext
    except Exception as exc:  # no compiler, headers, ISA...: keep serving, slowly, and say so loudly
        _load_error = f"{type(exc).__name__}: {exc}".strip().splitlines()[0][:500]
        msg = (
            "corrmamba: the CPU selective-scan kernel is unavailable "
            f"({_load_error}); falling back to the pure-PyTorch reference (~100x slower)"
        )
        log.warning(msg)
        warnings.warn(msg, RuntimeWarning, stacklevel=3)


def _env_isa() -> str | None:
    want = os.environ.get("CORRMAMBA_ISA", "").strip().lower()
    if not want:
        return None
    if want not in ISA_LEVELS:
        raise ValueError(f"CORRMAMBA_ISA must be one of {', '.join(ISA_LEVELS)}, got {want!r}")
    return want


def on_isa_change(fn):
    """Register ``fn`` (a ``functools.cache``d function of the ISA level) to be cleared by ``set_isa``."""
    _isa_listeners.append(fn)
    return fn


def isa_level() -> str:
    """The ISA level the extension's kernels run at (``ISA_LEVELS``): "none" without the extension."""
    ext = load_kernel()
    return "none" if ext is None else ISA_LEVELS[int(ext.isa_level())]


def cpu_isa_level() -> str:
    """The highest ISA level this CPU runs (whatever the cap): "none" where the extension does not load."""
    load_kernel()
    return "none" if _ext is None else ISA_LEVELS[int(_ext.cpu_isa_level())]


def set_isa(level: str | None) -> str:
    """Cap every kernel's ISA level at ``level`` (None: the CPU's best), so that one host runs the copies
    written for lesser CPUs; returns the level now in use. Models frozen before keep the packed weights of
    the level they were frozen at: freeze (build) them after the change."""
    if level is not None and level not in ISA_LEVELS:
        raise ValueError(f"ISA level must be one of {', '.join(ISA_LEVELS)}, got {level!r}")
    load_kernel()
    if _ext is not None:
        _ext.set_isa_cap(len(ISA_LEVELS) - 1 if level is None else ISA_LEVELS.index(level))
    for fn in _isa_listeners:
        fn.cache_clear()
    return isa_level()


@contextlib.contextmanager
def isa_override(level: str | None):
    """``set_isa(level)`` for the block, then back to the level before it."""
    before = None if _ext is None else ISA_LEVELS[int(_ext.isa_level())]
    cap_before = before if before != cpu_isa_level() else None
    set_isa(level)
    try:
        yield isa_level()
    finally:
        set_isa(cap_before)


def _forced_reference() -> bool:
    return os.environ.get("CORRMAMBA_SCAN", "").strip().lower() == "reference"


def scan_implementation() -> str:
    """Returns "cpu_kernel" when calls run the C++ kernel, else "reference" (forced, or the build failed)."""
    if _forced_reference():
        return "reference"
    return "cpu_kernel" if load_kernel() is not None else "reference"


def kernel_isa() -> str | None:
    """Vector width the scan and kNN kernels use ("avx512" / "avx2", by the ISA level), or None when the
    reference runs."""
    ext = None if _forced_reference() else load_kernel()
    if ext is None:
        return None
    return "avx512" if int(ext.best_isa()) == 2 else "avx2"


class _ScanChannelsLast(torch.autograd.Function):
    @staticmethod
    def forward(ctx, u, delta, A, B, C, D, z, delta_bias, delta_softplus, lengths, save, isa):
        ctx.chunk = CHUNK  # the checkpoint layout the backward must read
        out, ck = _ext.fwd(u, delta, A, B, C, D, z, delta_bias, delta_softplus, lengths, save, isa, ctx.chunk)
        if save:
            ctx.save_for_backward(u, delta, A, B, C, D, z, delta_bias, lengths, ck)
        ctx.delta_softplus = delta_softplus
        ctx.isa = isa
        ctx.mark_non_differentiable(ck)
        return out

    @staticmethod
    def backward(ctx, dout):
        u, delta, A, B, C, D, z, delta_bias, lengths, ck = ctx.saved_tensors
        du, ddelta, dA, dB, dC, dD, dz, dbias = _ext.bwd(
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
    reference = _forced_reference() or u.device.type != "cpu" or u.dtype == torch.float64 or load_kernel() is None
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
        return _ext.fwd(*args, bool(delta_softplus), lengths, False, isa, CHUNK, delta_proj.t().contiguous())[0]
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
    if _forced_reference() or u.dtype == torch.float64 or load_kernel() is None:
        return selective_scan_ref(u, delta, A, B, C, D, z, delta_bias, delta_softplus)
    y = selective_scan_channels_last(
        u.transpose(1, 2), delta.transpose(1, 2), A, B.transpose(1, 2), C.transpose(1, 2), D,
        None if z is None else z.transpose(1, 2), delta_bias, delta_softplus,
    )  # fmt: skip
    return y.transpose(1, 2)


def _main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m model.scan", description="build/check the scan kernel")
    parser.add_argument("--build", action="store_true", help="build (or load the cached) C++ kernel")
    args = parser.parse_args(argv)
    if args.build:
        logging.basicConfig(level=logging.WARNING)
        load_kernel()
    impl = scan_implementation()
    detail = f" ({kernel_isa()}, cache {_ext_dir()})" if impl == "cpu_kernel" else ""
    if impl == "reference" and _load_error:
        detail = f" (kernel unavailable: {_load_error})"
    elif impl == "reference":
        detail = " (forced by CORRMAMBA_SCAN=reference)" if _forced_reference() else ""
    print(f"selective scan implementation: {impl}{detail}")
    # A failed build is an install failure (an image would otherwise serve the ~100x slower reference);
    # the reference chosen on purpose is not.
    return 1 if args.build and impl == "reference" and not _forced_reference() else 0


if __name__ == "__main__":
    sys.exit(_main())
