"""Per-stage timing of one forward: wall-clock sums over the ``stage`` regions of the Python fast forward
(``model.fast.forward``: kNN, CSLB, LGPL, CAMF, PointCN, order-aware block, eight-point + residual), and the
top ops from torch.profiler."""

from __future__ import annotations

import contextlib
import statistics
import time
from collections.abc import Callable

import torch
from torch.profiler import ProfilerActivity, profile

from model.network import STAGES

# Wall-clock sums per stage while ``profile_stages`` runs (the profiler's own attribution misses time spent in
# the C++ extension), else None.
stage_clock: dict[str, float] | None = None
_NO_STAGE = contextlib.nullcontext()


def observed() -> bool:
    """Whether the stage clock or a profiler observes the forward (then it must run the Python stages)."""
    return stage_clock is not None or torch.autograd.profiler._is_profiler_enabled


def stage(name: str):
    """The context of one stage of a forward: a shared no-op unless the stage clock or a profiler observes
    (a generator-based context on every one of ~35 stages a forward would cost more than some stages)."""
    if not observed():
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


def profile_stages(run: Callable[[], object], repeats: int = 5, top: int = 15) -> dict:
    """Runs ``run`` (one forward) ``repeats`` times with the stage clock on, then once under the profiler.

    Returns ``{"stages_ms": {stage: median ms}, "total_ms": median wall ms of the timed runs,
    "top_ops": [{"op", "self_ms", "calls"}...]}`` (self CPU time per op in the profiled run)."""
    global stage_clock
    per_stage: dict[str, list[float]] = {s: [] for s in STAGES}
    totals: list[float] = []
    try:
        for _ in range(repeats):
            stage_clock = {}
            t = time.perf_counter()
            run()
            totals.append(1000.0 * (time.perf_counter() - t))
            for s in STAGES:
                per_stage[s].append(1000.0 * stage_clock.get(s, 0.0))
    finally:
        stage_clock = None
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        run()
    ops = sorted((e for e in prof.key_averages() if not e.key.startswith("stage:")),
                 key=lambda e: e.self_cpu_time_total, reverse=True)[:top]
    return {
        "stages_ms": {s: round(statistics.median(v), 3) for s, v in per_stage.items()},
        "total_ms": round(statistics.median(totals), 3),
        "top_ops": [{"op": e.key, "self_ms": round(e.self_cpu_time_total / 1000.0, 3), "calls": e.count}
                    for e in ops],
    }
