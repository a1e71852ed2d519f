"""Process-wide runtime choices that decide CPU inference speed: the allocator, the OpenMP wait policy and
how many threads one forward uses.

Measured on 2 cores, N = 2000, bf16 (docs/model.md, Speed):
- glibc maps every block of 128 KiB or more fresh and unmaps it on free, so each ~1-2 MB activation of
  a forward page-faults on first touch, every call: 90 ms per forward; with ``tune_allocator`` 54 ms.
- OpenMP threads that spin at barriers collapse when anything else wants their core (the event loop,
  pose threads, a neighbour): 3.1 s instead of 62 ms per N = 128 forward on 2 busy cores. The service
  therefore makes them sleep (``passive_omp``), and then every parallel region pays two futex wake-ups:
  ~80 µs on this VM, ~350 regions a forward, and its barrier waits for the slowest thread to wake: two
  passive OpenMP threads ran N = 2000 (bf16) in 62 ms, one thread in 61.
- So the extension's kernels run on their own team (``team_threads``, ``model/csrc/pool.h``), whose caller
  never waits for a worker that has not woken: bf16 N = 2000 in 44-48 ms on two threads. With the kernels on
  the team, torch's own ops (small: copies, index ops, sorts) are faster on one OpenMP thread at every size
  in bf16, whose GEMMs are the extension's (1 against 2 torch threads: N = 4000 92-94 ms against 103-107,
  N = 8192 171-186 against 185-194). fp32 runs its GEMMs through torch, so there two torch threads win from
  1500 points (``forward_threads``; with the team: N = 1000 72-77 ms on one against 74-80 on two, N = 2000
  131 against 111-121, N = 4000 255-260 against 200-207).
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

# Points per forward from which two torch (OpenMP) threads beat one under the passive wait policy. bf16's
# GEMMs run in the extension's team, so torch's ops stay on one thread (see above; without AMX, an explicit
# bf16 runs oneDNN on that one thread too: the default there is fp32).
# On CPUs without AVX-512 (AVX2 only) fp32's GEMMs run on the extension's linear_f32, in the team, as bf16's do
# on AMX; what torch still runs (a masked mean and a few small ops a layer) is small, and a second OpenMP
# thread beside the team paid only from a few thousand points (AMD EPYC, 2 cores,
# in one process, alternating, medians of 36: N = 1000 107 ms on one against 132 on two, N = 2000 203
# against 211, N = 4000 390 against 378).
PARALLEL_MIN_POINTS = {"fp32": 1500, "bf16": None, "fp32_avx2": 3000}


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
    least = PARALLEL_MIN_POINTS["fp32_avx2" if dtype == "fp32" and not avx512_available() else dtype]
    if limit > 1 and omp_passive() and (least is None or points < least):
        return 1
    return limit


@functools.cache
def avx512_available() -> bool:
    """Whether the extension runs its AVX-512 code on this CPU (else its AVX2 copies, or no extension)."""
    from model.network import _avx512_ext

    return _avx512_ext() is not None


def team_threads(limit: int) -> int:
    """Threads of the extension's own team for its kernels (``model/csrc/pool.h``) in a forward with
    ``limit`` available: all of them when OpenMP waiters sleep, else 0 (the kernels use OpenMP too).

    Next to spinning OpenMP workers the team would fight them for the cores (bf16, N = 2000: 69 ms against
    39 with OpenMP alone)."""
    return limit if limit > 1 and omp_passive() else 0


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

