"""`corrmamba bench scan`: the CPU selective-scan kernel against the pure-PyTorch reference.

Inputs follow Mamba's initialisation (A = -[1..n] per channel, softplus(Δ + bias) with Δ-bias giving step
sizes log-uniform in [1e-3, 1e-1], D skip and silu(z) gate), in the channel-last layout the network uses.
Timings are medians of wall-clock repeats with ``torch.set_num_threads(threads)``; the reference, ~100x
slower and with an O(L²) backward, gets fewer repeats and is timed forward-only. ``*_cpu1_ms`` are the
kernel's best single-thread CPU times, which stay meaningful when other jobs share the CPU.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import time

import torch

DEFAULT_DIMS = ["1,256,16,2000", "8,256,16,2000"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print one JSON document as the last line")
    parser.add_argument(
        "--dims", nargs="+", default=DEFAULT_DIMS, metavar="B,D,N,L",
        help="shapes (batch, channels, d_state, length); the first is the headline case",
    )  # fmt: skip
    parser.add_argument("--repeats", type=int, default=30, help="kernel repeats per measurement")
    parser.add_argument("--ref-repeats", type=int, default=3, help="reference repeats")
    parser.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    parser.add_argument("--seed", type=int, default=0)


def _inputs(b: int, d: int, n: int, l: int, gen: torch.Generator) -> dict[str, torch.Tensor]:
    dt = torch.exp(torch.rand(d, generator=gen) * (math.log(0.1) - math.log(1e-3)) + math.log(1e-3))
    return {
        "u": torch.randn(b, l, d, generator=gen),
        "delta": 0.5 * torch.randn(b, l, d, generator=gen),
        "A": -torch.arange(1, n + 1, dtype=torch.float32).repeat(d, 1),
        "B": torch.randn(b, l, n, generator=gen),
        "C": torch.randn(b, l, n, generator=gen),
        "D": torch.ones(d),
        "z": torch.randn(b, l, d, generator=gen),
        "delta_bias": dt + torch.log(-torch.expm1(-dt)),  # inverse softplus
    }


def _median_ms(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def _cpu_time_one_thread(kernel, leaves: dict, names: list[str], g: torch.Tensor, repeats: int):
    """Best per-call CPU time of this thread with one intra-op thread: wall-clock medians on a machine
    shared with other jobs mostly measure the scheduler (an OpenMP team waits for its slowest member)."""
    from model.scan import selective_scan_channels_last

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        fwd, bwd = [], []
        for _ in range(repeats):
            with torch.no_grad():
                t0 = time.thread_time()
                kernel()
                fwd.append(time.thread_time() - t0)
            out = selective_scan_channels_last(**leaves, delta_softplus=True)
            t0 = time.thread_time()
            torch.autograd.grad(out, [leaves[k] for k in names], g)
            bwd.append(time.thread_time() - t0)
    finally:
        torch.set_num_threads(threads)
    return min(fwd) * 1e3, min(bwd) * 1e3


def bench_case(b: int, d: int, n: int, l: int, repeats: int, ref_repeats: int, seed: int) -> dict:
    from model.scan import kernel_isa, scan_implementation, selective_scan_channels_last, selective_scan_ref

    x = _inputs(b, d, n, l, torch.Generator().manual_seed(seed))

    def kernel():
        return selective_scan_channels_last(**x, delta_softplus=True)

    def reference():
        t = lambda k: x[k].transpose(1, 2)  # noqa: E731  (the reference takes the (b, d, l) layout)
        return selective_scan_ref(
            t("u"), t("delta"), x["A"], t("B"), t("C"), x["D"], t("z"), x["delta_bias"], True
        ).transpose(1, 2)

    with torch.no_grad():
        y = kernel()  # warm-up (and the one-time build)
        fwd_ms = _median_ms(kernel, repeats)
        y_ref = reference()
        ref_ms = _median_ms(reference, max(ref_repeats - 1, 1))
    err = (y - y_ref).abs().max().item()

    leaves = {k: v.clone().requires_grad_() for k, v in x.items()}
    names = list(leaves)
    g = torch.randn(b, l, d, generator=torch.Generator().manual_seed(seed + 1))
    fwd_train, bwd = [], []
    for _ in range(max(repeats // 2, 3)):
        t0 = time.perf_counter()
        out = selective_scan_channels_last(**leaves, delta_softplus=True)
        t1 = time.perf_counter()
        torch.autograd.grad(out, [leaves[k] for k in names], g)
        t2 = time.perf_counter()
        fwd_train.append((t1 - t0) * 1e3)
        bwd.append((t2 - t1) * 1e3)
    bwd_ms = statistics.median(bwd)
    cpu_fwd, cpu_bwd = _cpu_time_one_thread(kernel, leaves, names, g, max(repeats // 2, 3))
    return {
        "dims": {"b": b, "d": d, "n": n, "l": l},
        "ref_fwd_ms": round(ref_ms, 3),
        "kernel_fwd_ms": round(fwd_ms, 4),
        "kernel_bwd_ms": round(bwd_ms, 4),
        "speedup_fwd": round(ref_ms / fwd_ms, 1),
        "max_abs_err": err,
        "kernel_fwd_train_ms": round(statistics.median(fwd_train), 4),
        "bwd_over_fwd": round(bwd_ms / fwd_ms, 2),
        "ns_per_element_fwd": round(fwd_ms * 1e6 / (b * d * n * l), 4),
        # Robust to a shared CPU: this thread's CPU time, one thread, best of the repeats.
        "kernel_fwd_cpu1_ms": round(cpu_fwd, 4),
        "kernel_bwd_cpu1_ms": round(cpu_bwd, 4),
        "load_avg_1m": round(os.getloadavg()[0], 2),
        "implementation": scan_implementation(),
        "isa": kernel_isa(),
        "threads": torch.get_num_threads(),
        "repeats": repeats,
        "ref_repeats": max(ref_repeats - 1, 1) + 1,
    }


def main(args: argparse.Namespace) -> int:
    torch.set_num_threads(args.threads)
    from model.native import load

    load()
    results = []
    for spec in args.dims:
        b, d, n, l = (int(v) for v in spec.split(","))
        r = bench_case(b, d, n, l, args.repeats, args.ref_repeats, args.seed)
        print(
            f"(b,d,n,l)=({b},{d},{n},{l}): ref {r['ref_fwd_ms']:.1f} ms, "
            f"kernel fwd {r['kernel_fwd_ms']:.3f} ms (x{r['speedup_fwd']}), "
            f"bwd {r['kernel_bwd_ms']:.3f} ms, err {r['max_abs_err']:.2e}",
            file=sys.stderr,
        )
        results.append(r)
    doc = results[0] if len(results) == 1 else results
    print(json.dumps(doc) if args.json else json.dumps(doc, indent=2))
    return 0
