"""Per-stage timing of one forward: wall-clock sums over the ``stage`` regions of ``model.network`` (kNN,
CSLB, LGPL, CAMF, PointCN, order-aware block, eight-point + residual), and the top ops from torch.profiler."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

from torch.profiler import ProfilerActivity, profile

from model import network
from model.network import STAGES


def profile_stages(run: Callable[[], object], repeats: int = 5, top: int = 15) -> dict:
    """Runs ``run`` (one forward) ``repeats`` times with the stage clock on, then once under the profiler.

    Returns ``{"stages_ms": {stage: median ms}, "total_ms": median wall ms of the timed runs,
    "top_ops": [{"op", "self_ms", "calls"}...]}`` (self CPU time per op in the profiled run)."""
    per_stage: dict[str, list[float]] = {s: [] for s in STAGES}
    totals: list[float] = []
    try:
        for _ in range(repeats):
            network.stage_clock = {}
            t = time.perf_counter()
            run()
            totals.append(1000.0 * (time.perf_counter() - t))
            for s in STAGES:
                per_stage[s].append(1000.0 * network.stage_clock.get(s, 0.0))
    finally:
        network.stage_clock = None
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
