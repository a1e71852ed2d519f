"""`corrmamba bench model`: end-to-end forward latency of the network.

Medians over repeated forwards of random inputs after warm-up; a benchmark, not a test (this machine is
shared and noisy). Comma lists (``--n 1000,2000 --batch 1,8 --dtype fp32,bf16``) print a list of objects;
``--interleave`` alternates the dtypes forward by forward, so that a host whose speed drifts slows each alike,
and reports each one's ratio to the first's.
``--profile`` adds per-stage medians (kNN, CSLB, LGPL, CAMF, PointCN, order-aware, eight-point) and the top
ops; they come from the Python fast forward (the native one has no stages), while ``median_ms`` is what
``forward`` names: "native" (``model.fast.native``; ``CORRMAMBA_NATIVE=0`` turns it off), "python"
(``model.fast.forward``) or "plain" (``model.network``, where this CPU has no fast path for the dtype).
The OpenMP wait policy is fixed at process start: compare ``OMP_WAIT_POLICY=PASSIVE`` (what ``corrmamba
serve`` sets) with the default by running the command under each; the JSON records it, and
``threads_used`` (torch's threads: under the passive policy one below ``model.runtime.PARALLEL_MIN_POINTS``
points, as in the service, ``model.runtime.forward_threads``) and ``team_threads`` (the extension kernels'
own team, all threads under the passive policy, else 0 = OpenMP: ``model.runtime.team_threads``).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

import numpy as np
import torch


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--n", default="2000", help="correspondences per set (comma list)")
    p.add_argument("--batch", default="1", help="sets per forward (comma list)")
    p.add_argument("--dtype", default="auto", help="auto (the CPU class's) | fp32 | bf16 (comma list)")
    p.add_argument("--weights", default=None, help="checkpoint (default: shipped weights)")
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--profile", action="store_true", help="per-stage medians and top ops (torch.profiler)")
    p.add_argument("--interleave", action="store_true",
                   help="alternate the --dtype list forward by forward (side by side: a drifting host slows "
                        "each alike); adds each dtype's ratio to the first's")
    p.add_argument("--json", action="store_true")


def _sets(n: int, batch: int) -> list:
    from model.predictor import MatchInput

    rng = np.random.default_rng(0)
    return [MatchInput(rng.uniform(-0.6, 0.6, (n, 4)).astype(np.float32), rng.uniform(0.3, 1.0, n),
                       rng.random(n) < 0.5) for _ in range(batch)]


def _timed(predictor, sets: list) -> float:
    t = time.perf_counter()
    predictor.predict(sets)
    return time.perf_counter() - t


def _doc(predictor, n: int, batch: int, med: float) -> dict:
    from model.runtime import forward_threads, team_threads

    info = predictor.info
    return {"n": n, "batch": batch, "dtype": info.dtype, "cpu_class": info.cpu_class, "cpu_isa": info.cpu_isa,
            "gemms": info.gemms, "median_ms": round(1000 * med, 3),
            "pairs_per_s": round(batch / med, 3), "params": info.params,
            "scan_impl": info.scan_impl, "forward": predictor.forward_path, "threads": predictor.max_threads,
            "threads_used": forward_threads(n * batch, predictor.max_threads, info.dtype),
            "team_threads": team_threads(predictor.max_threads),
            "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "default")}


def bench_model(predictor, n: int, batch: int, repeats: int, profile: bool = False) -> dict:
    sets = _sets(n, batch)
    predictor.predict(sets)  # warm-up
    out = _doc(predictor, n, batch, statistics.median([_timed(predictor, sets) for _ in range(repeats)]))
    if profile:
        from model.profiling import profile_stages

        out.update(profile_stages(lambda: predictor.predict(sets), repeats=max(3, repeats // 2)))
    return out


def bench_interleaved(predictors: list, n: int, batch: int, repeats: int) -> list[dict]:
    """``bench_model`` of each predictor on the same sets, their forwards alternating (one of each per
    round), with ``ratio_to_first``: each median over the first predictor's."""
    sets = _sets(n, batch)
    for p in predictors:
        p.predict(sets)  # warm-up
    times: list[list[float]] = [[] for _ in predictors]
    for _ in range(repeats):
        for p, t in zip(predictors, times, strict=True):
            t.append(_timed(p, sets))
    meds = [statistics.median(t) for t in times]
    return [{**_doc(p, n, batch, m), "interleaved": True, "ratio_to_first": round(m / meds[0], 3)}
            for p, m in zip(predictors, meds, strict=True)]


def _print_profile(r: dict) -> None:
    print("  stage medians (ms): " + ", ".join(f"{k} {v:.2f}" for k, v in r["stages_ms"].items()), file=sys.stderr)
    for op in r["top_ops"][:10]:
        print(f"    {op['op']:<40} {op['self_ms']:8.2f} ms  x{op['calls']}", file=sys.stderr)


def main(args: argparse.Namespace) -> int:
    from model.predictor import Predictor

    torch.set_num_threads(args.threads or int(os.environ.get("CORRMAMBA_THREADS", 0)) or os.cpu_count() or 2)
    if args.interleave and args.profile:
        raise SystemExit("bench model: --interleave times forwards side by side; --profile runs them apart")
    results = []
    sizes = [(int(n), int(b)) for n in args.n.split(",") for b in args.batch.split(",")]
    if args.interleave:
        predictors = [Predictor.load(args.weights, dtype=d) for d in args.dtype.split(",")]
        for n, b in sizes:
            for r in bench_interleaved(predictors, n, b, args.repeats):
                print(f"n={n} batch={b} {r['dtype']}: {r['median_ms']:.1f} ms ({r['ratio_to_first']:.2f})",
                      file=sys.stderr)
                results.append(r)
    else:
        for dtype in args.dtype.split(","):
            predictor = Predictor.load(args.weights, dtype=dtype)
            for n, b in sizes:
                r = bench_model(predictor, n, b, args.repeats, args.profile)
                print(f"n={n} batch={b} {dtype}: {r['median_ms']:.1f} ms", file=sys.stderr)
                if args.profile:
                    _print_profile(r)
                results.append(r)
    doc = results[0] if len(results) == 1 else results
    print(json.dumps(doc) if args.json else json.dumps(doc, indent=1))
    return 0
