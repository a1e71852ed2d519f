"""Per-stage timing of one forward with torch.profiler: the stages are the ``stage:*`` labels of
``model.network`` (kNN, CSLB, LGPL, CAMF, PointCN, order-aware block, eight-point + residual)."""

from __future__ import annotations

import statistics
from collections.abc import Callable

from torch.profiler import ProfilerActivity, profile

from model.network import STAGES


def profile_stages(run: Callable[[], object], repeats: int = 5, top: int = 15) -> dict:
    """Runs ``run`` (one forward) ``repeats`` times under the profiler.

    Returns ``{"stages_ms": {stage: median ms}, "total_ms": median wall ms under the profiler,
    "top_ops": [{"op", "self_ms", "calls"}...]}``: stage times are inclusive CPU times of the labelled
    regions; ops are self CPU times of the last repeat, per forward."""
    per_stage: dict[str, list[float]] = {s: [] for s in STAGES}
    totals: list[float] = []
    for _ in range(repeats):
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            run()
        sums = dict.fromkeys(STAGES, 0.0)
        for ev in prof.events():
            if ev.name.startswith("stage:") and ev.name[6:] in sums:
                sums[ev.name[6:]] += ev.cpu_time_total / 1000.0
        for s, v in sums.items():
            per_stage[s].append(v)
        roots = [ev for ev in prof.events() if ev.cpu_parent is None]
        totals.append(sum(ev.cpu_time_total for ev in roots) / 1000.0)
    ops = sorted((e for e in prof.key_averages() if not e.key.startswith("stage:")),  # the last repeat
                 key=lambda e: e.self_cpu_time_total, reverse=True)[:top]
    return {
        "stages_ms": {s: round(statistics.median(v), 3) for s, v in per_stage.items()},
        "total_ms": round(statistics.median(totals), 3),
        "top_ops": [{"op": e.key, "self_ms": round(e.self_cpu_time_total / 1000.0, 3), "calls": e.count}
                    for e in ops],
    }
