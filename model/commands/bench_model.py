"""`corrmamba bench model`: end-to-end forward latency of the network.

Medians over repeated forwards of random inputs after warm-up; a benchmark, not a test (this machine is
shared and noisy). Comma lists (``--n 1000,2000 --batch 1,8 --dtype fp32,bf16``) print a list of objects.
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
    p.add_argument("--dtype", default="fp32", help="fp32 | bf16 (comma list)")
    p.add_argument("--weights", default=None, help="checkpoint (default: shipped weights)")
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--json", action="store_true")


def bench_model(predictor, n: int, batch: int, repeats: int) -> dict:
    from model.predictor import MatchInput

    rng = np.random.default_rng(0)
    sets = [MatchInput(rng.uniform(-0.6, 0.6, (n, 4)).astype(np.float32), rng.uniform(0.3, 1.0, n),
                       rng.random(n) < 0.5) for _ in range(batch)]
    predictor.predict(sets)  # warm-up
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        predictor.predict(sets)
        times.append(time.perf_counter() - t)
    med = statistics.median(times)
    return {"n": n, "batch": batch, "dtype": predictor.info.dtype, "median_ms": round(1000 * med, 3),
            "pairs_per_s": round(batch / med, 3), "params": predictor.info.params,
            "scan_impl": predictor.info.scan_impl}


def main(args: argparse.Namespace) -> int:
    from model.predictor import Predictor

    torch.set_num_threads(args.threads or int(os.environ.get("CORRMAMBA_THREADS", 0)) or os.cpu_count() or 2)
    results = []
    for dtype in args.dtype.split(","):
        predictor = Predictor.load(args.weights, dtype=dtype)
        for n in (int(v) for v in args.n.split(",")):
            for b in (int(v) for v in args.batch.split(",")):
                r = bench_model(predictor, n, b, args.repeats)
                print(f"n={n} batch={b} {dtype}: {r['median_ms']:.1f} ms", file=sys.stderr)
                results.append(r)
    doc = results[0] if len(results) == 1 else results
    print(json.dumps(doc) if args.json else json.dumps(doc, indent=1))
    return 0
