"""The extension's kernels as this process runs them: the switch that turns every fast path off, and the
lookups of what runs at the current ISA level (``model.native.set_isa`` clears them)."""

from __future__ import annotations

import contextlib
import functools
import os
import threading
from types import ModuleType

import torch

from model.native import load, on_isa_change

_pinned = threading.local()  # .fused: the switch as read at the start of this thread's current forward


def fused_enabled() -> bool:
    """``CORRMAMBA_FUSED=0`` runs the plain network instead of any fast path. Tests switch it at run time, so
    it is read at the start of every forward (``fused_switch_pinned``) and on every check outside one."""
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
def fused_ext() -> ModuleType | None:
    """The extension if this CPU runs its fused ops (AVX-512 or AVX2 + FMA: each kernel has both copies),
    looked up once: ``load`` takes a lock on every call."""
    ext = load()
    return ext if ext is not None and ext.best_isa() >= 1 else None


@on_isa_change
@functools.cache
def bf16_gemm_ext() -> ModuleType | None:
    """The extension when this process runs its own bf16 GEMMs (model/csrc/amx.cpp): on AMX tiles, or on
    AVX512_BF16 dot products over the same packed tiles where the CPU has no AMX; else None."""
    ext = fused_ext()
    return ext if ext is not None and ext.best_isa() == 2 and ext.bf16_gemm_available() else None


@on_isa_change
@functools.cache
def int8_gemm_ext() -> ModuleType | None:
    """The extension when its bf16 GEMMs also take int8 weights (``i8_pack``: VPDPBUSD, AVX512_VNNI), else
    None."""
    ext = bf16_gemm_ext()
    return ext if ext is not None and ext.int8_gemm_available() else None


@functools.cache
def mkldnn_bf16() -> bool:
    """oneDNN's bf16 GEMMs: its weight reorder needs AVX-512 (BW, VL, DQ) or AVX-NE-CONVERT, which many
    AVX2-only CPUs (AMD EPYC before Zen 4, say) lack; there bf16 runs PyTorch's plain bf16 GEMMs."""
    return torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported()


def bf16_gemms_native() -> bool:
    """Whether bf16 GEMMs run on bf16 hardware here: the extension's (AMX tiles, VDPBF16PS) or oneDNN's.
    Elsewhere PyTorch's plain bf16 GEMMs run, several times slower than fp32."""
    return bf16_gemm_ext() is not None or mkldnn_bf16()


def no_grad_needed(x: torch.Tensor) -> bool:
    return not (x.requires_grad and torch.is_grad_enabled())
