"""Process-wide runtime choices that decide CPU inference speed: the CPU class (what ``--dtype auto`` runs),
the allocator, the OpenMP wait policy and how many threads one forward uses.

- glibc maps every block of 128 KiB or more fresh and unmaps it on free, so each ~1-2 MB activation of a
  forward would page-fault on first touch, every call (``tune_allocator`` keeps them in the heap).
- OpenMP threads that spin at barriers collapse when anything else wants their core (the event loop, pose
  threads, a neighbour), so the service makes them sleep (``passive_omp``); every parallel region then pays
  futex wake-ups and waits for the slowest thread to wake.
- So the extension's kernels run on their own team (``team_threads``, ``model/csrc/pool.h``), whose caller
  never waits for a worker that has not woken, and torch's own small ops stay on one OpenMP thread up to
  ``PARALLEL_MIN_POINTS`` (``forward_threads``).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import os
from dataclasses import dataclass

# glibc mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_HEAP_BLOCKS = 1 << 30  # blocks up to 1 GiB come from the heap; the heap keeps up to 1 GiB free at its top

# Points per forward from which two torch (OpenMP) threads beat one under the passive wait policy. Every GEMM
# of an inference forward runs on the extension's team (bf16 on its bf16 GEMMs, fp32 on linear_f32); what torch
# still runs is small, and a second OpenMP thread beside the team pays only from a few thousand points in fp32
# and never in bf16 (docs/model.md, Speed).
PARALLEL_MIN_POINTS = {"fp32": 3000, "bf16": None, "int8": None}


@functools.cache
def tune_allocator() -> bool:
    """Serve large blocks from the heap and keep freed memory for reuse (no mmap/munmap per activation).

    Call once at process start, before the first large allocation; returns False where libc is not glibc.
    The process keeps its peak heap: a service's steady state, bounded by its admission limits."""
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    return bool(mallopt(_M_MMAP_THRESHOLD, _HEAP_BLOCKS)) and bool(mallopt(_M_TRIM_THRESHOLD, _HEAP_BLOCKS))


def passive_omp() -> None:
    """Sleeping OpenMP waiters (see the module doc); must be set before torch loads libgomp."""
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def omp_passive() -> bool:
    return os.environ.get("OMP_WAIT_POLICY", "").strip().upper() == "PASSIVE"


def forward_threads(points: int, limit: int, dtype: str = "fp32") -> int:
    """Torch's threads for one forward over ``points`` correspondences (all sets of the padded batch) in
    ``dtype`` with ``limit`` available: one below ``PARALLEL_MIN_POINTS`` when waiters sleep, else ``limit``."""
    least = PARALLEL_MIN_POINTS[dtype]
    if limit > 1 and omp_passive() and (least is None or points < least):
        return 1
    return limit


def team_threads(limit: int) -> int:
    """Threads of the extension's own team for its kernels (``model/csrc/pool.h``) in a forward with
    ``limit`` available: all of them when OpenMP waiters sleep, else 0 (the kernels use OpenMP too).

    Next to spinning OpenMP workers the team would fight them for the cores (bf16, N = 2000: 69 ms against
    39 with OpenMP alone)."""
    return limit if limit > 1 and omp_passive() else 0


# int8: bf16 whose layers' GEMMs run on int8 weights and rows (model/fast/gemm.py, use_int8_gemms).
DTYPES = ("auto", "fp32", "bf16", "int8")


@dataclass(frozen=True)
class CpuClass:
    """What ``--dtype auto`` runs on one class of CPU, chosen by the extension's ISA level (model/csrc/isa.h)."""

    name: str
    dtype: str  # the compute dtype auto picks
    gemms: str  # where that dtype's GEMMs run
    examples: str


# Where the extension's bf16 GEMMs run without AMX, and its int8 ones (``--dtype int8``).
BF16_DOT_GEMMS = "the extension's VDPBF16PS GEMMs on the tile layout"
INT8_GEMMS = "the extension's VPDPBUSD GEMMs: int8 weights per column, int8 rows per call"

# One row per ISA level (``model.native.ISA_LEVELS``); the speed behind each choice: docs/model.md, Speed.
CPU_CLASSES = {
    "amx": CpuClass("amx", "bf16", "the extension's AMX tiles", "Intel Sapphire Rapids and later"),
    "avx512_bf16": CpuClass("avx512_bf16", "int8", f"{INT8_GEMMS} (bf16 where the CPU lacks AVX512_VNNI)",
                            "AMD Zen 4/5 (Genoa, Turin), Intel Cooper Lake"),
    "avx512": CpuClass("avx512", "fp32", "the extension's linear_f32 (AVX-512)",
                       "Intel Skylake-SP, Cascade Lake, Ice Lake"),
    "avx2": CpuClass("avx2", "fp32", "the extension's linear_f32 (AVX2)", "AMD Zen 2/3, Intel Haswell-Broadwell"),
    "none": CpuClass("none", "fp32", "PyTorch (the plain twins)", "ARM and other architectures, a failed build"),
}


def cpu_class() -> CpuClass:
    """This process's class: the ISA level its kernels run at (the CPU's, or the cap of CORRMAMBA_ISA)."""
    from model.native import isa_level

    return CPU_CLASSES[isa_level()]


def resolve_dtype(dtype: str) -> str:
    """The compute dtype a predictor runs: ``auto`` is the CPU class's (``CPU_CLASSES``), whose int8 is bf16
    where the extension's int8 GEMMs do not run (``model.fast.int8_gemm_ext``: no AVX512_VNNI)."""
    if dtype not in DTYPES:
        raise ValueError(f"dtype must be one of {', '.join(DTYPES)}, got {dtype!r}")
    if dtype != "auto":
        return dtype
    from model.fast.ext import int8_gemm_ext

    auto = cpu_class().dtype
    return "bf16" if auto == "int8" and int8_gemm_ext() is None else auto
