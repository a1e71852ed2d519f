"""`corrmamba bench train`: training throughput, forward + backward + Adam, on synthetic sets.

Batches of ``--batch`` random-geometry sets with N drawn in [N/2, N] (the training distribution's shape,
padded to the batch's largest), timed after warm-up steps; fp32 and bf16 autocast. A benchmark, not a test.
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
    p.add_argument("--n", default="1000", help="largest set size per batch (comma list)")
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--dtype", default="fp32,bf16", help="fp32 | bf16 autocast (comma list)")
    p.add_argument("--steps", type=int, default=8, help="timed steps (after 2 warm-up steps)")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--json", action="store_true")


def synthetic_batches(n_max: int, batch: int, count: int, seed: int = 0) -> list[dict]:
    from model.data.dataset import collate_padded
    from model.data.synth import make_pair
    from model.geometry import INLIER_THRESHOLD, essential_from_pose

    batches = []
    for b in range(count):
        items = []
        for i in range(batch):
            rec = make_pair(seed, b * batch + i, n_range=(max(n_max // 2, 8), n_max))
            E = essential_from_pose(torch.from_numpy(rec.R), torch.from_numpy(rec.t)).float()
            side = np.stack([rec.ratios, rec.mutual, np.ones(len(rec.x))], 1)
            items.append({"x": torch.from_numpy(rec.x).float(), "side": torch.from_numpy(side).float(),
                          "ys": torch.from_numpy(rec.ys).float(),
                          "labels": torch.from_numpy(rec.ys < INLIER_THRESHOLD).float(), "E": E,
                          "R": torch.from_numpy(rec.R).float(), "t": torch.from_numpy(rec.t).float(),
                          "index": torch.tensor(b * batch + i)})
        batches.append(collate_padded(items))
    return batches


def bench_train(n_max: int, batch: int, bf16: bool, steps: int) -> dict:
    from model.network import CorrMamba
    from model.training import make_optimizer, train_step

    torch.manual_seed(0)
    model = CorrMamba().train()
    opt = make_optimizer(model.parameters(), lr=1e-4)  # the trainer's
    batches = synthetic_batches(n_max, batch, 4)
    times = []
    for i in range(steps + 2):
        b = batches[i % len(batches)]
        t = time.perf_counter()
        train_step(model, opt, b, b["side"], beta=0.5, bf16=bf16)
        if i >= 2:
            times.append(time.perf_counter() - t)
    med = statistics.median(times)
    return {"n_max": n_max, "batch": batch, "dtype": "bf16" if bf16 else "fp32", "ms_per_step": round(1000 * med, 2),
            "steps_per_s": round(1.0 / med, 3), "sets_per_s": round(batch / med, 2),
            "threads": torch.get_num_threads()}


def main(args: argparse.Namespace) -> int:
    torch.set_num_threads(args.threads or int(os.environ.get("CORRMAMBA_THREADS", 0)) or os.cpu_count() or 2)
    results = []
    for dtype in args.dtype.split(","):
        if dtype not in ("fp32", "bf16"):
            raise ValueError(f"dtype must be fp32 or bf16, got {dtype!r}")
        for n in (int(v) for v in args.n.split(",")):
            r = bench_train(n, args.batch, dtype == "bf16", args.steps)
            print(f"train n<={n} batch={args.batch} {dtype}: {r['ms_per_step']:.0f} ms/step", file=sys.stderr)
            results.append(r)
    doc = results[0] if len(results) == 1 else results
    print(json.dumps(doc) if args.json else json.dumps(doc, indent=1))
    return 0
