"""Process-wide runtime choices that decide CPU inference speed: the allocator, the OpenMP wait policy and
how many threads one forward uses.

Measured on 2 cores, N = 2000, bf16 (docs/model.md, Speed):
- glibc maps every block of 128 KiB or more fresh and unmaps it on free, so each ~1-2 MB activation of
  a forward page-faults on first touch, every call: 90 ms per forward; with ``tune_allocator`` 54 ms.
- OpenMP threads that spin at barriers collapse when anything else wants their core (the event loop,
  pose threads, a neighbour): 3.1 s instead of 62 ms per N = 128 forward on 2 busy cores. The service
  therefore makes them sleep (``passive_omp``), and then every parallel region pays two futex wake-ups:
  ~80 µs on this VM, ~300 regions a forward. One thread has no regions to wake, so under the passive
  policy small forwards run on one thread (``forward_threads``). bf16: 82 ms instead of 109 at N = 2000,
  20 instead of 31 at N = 64, and two threads win from about 3000 points (140 vs 165 ms at N = 4000).
  With the AMX GEMMs (bf16 on AMX CPUs) one thread got faster still and the crossing moved to ~3500 points:
  one thread 86 ms against 91-102 at N = 3000, 117-119 against 106-113 at N = 4000.
  fp32 has more GEMM work per region, so two threads win earlier: 1500 points (1 thread 145 ms against
  132 at N = 2000, 79 against 109 at N = 1000).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import os

# glibc mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_HEAP_BLOCKS = 1 << 30  # blocks up to 1 GiB come from the heap; the heap keeps up to 1 GiB free at its top

# Points per forward from which two or more threads beat one under the passive wait policy (see above).
PARALLEL_MIN_POINTS = {"fp32": 1500, "bf16": 3500}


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
    """Threads for one forward over ``points`` correspondences (all sets of the padded batch) in ``dtype``
    with ``limit`` available: one below ``PARALLEL_MIN_POINTS`` when waiters sleep, else ``limit``."""
    if limit > 1 and omp_passive() and points < PARALLEL_MIN_POINTS[dtype]:
        return 1
    return limit


DTYPES = ("auto", "fp32", "bf16")


def resolve_dtype(dtype: str) -> str:
    """The compute dtype a predictor runs: ``auto`` is bf16 where the extension runs its own AMX GEMMs (there
    bf16 takes 0.5-0.6x of fp32's time, at the same pose accuracy: docs/model.md, Speed), else fp32 (bf16
    through oneDNN without AMX pays conversions for little)."""
    if dtype not in DTYPES:
        raise ValueError(f"dtype must be one of {', '.join(DTYPES)}, got {dtype!r}")
    if dtype != "auto":
        return dtype
    from model.network import amx_ext

    return "bf16" if amx_ext() is not None else "fp32"

