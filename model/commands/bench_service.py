"""`corrmamba bench service`: closed- or open-loop load on a running (or spawned) service; the load
generator itself is ``service/loadtest.py``."""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
from pathlib import Path

import httpx
import numpy as np


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--url", default="http://127.0.0.1:8000")
    parser.add_argument("--clients", type=int, default=16, help="concurrent clients (connections)")
    parser.add_argument("--n", type=int, default=1000, help="correspondences per request")
    parser.add_argument("--n-max", type=int, default=None, help="draw N uniformly from [n, n-max]")
    parser.add_argument("--seconds", type=float, default=20.0, help="measured duration")
    parser.add_argument("--warmup-s", type=float, default=2.0, help="unmeasured load before measuring")
    parser.add_argument("--endpoint", choices=("filter", "pose"), default="filter")
    parser.add_argument("--json-body", action="store_true", help="JSON bodies instead of the binary form")
    parser.add_argument("--rate", type=float, default=None, help="open loop: Poisson arrivals per second")
    parser.add_argument("--pool", type=int, default=64, help="distinct request sets cycled through")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--in-process", action="store_true", help="also run the load on a local Predictor")
    parser.add_argument("--spawn", action="store_true", help="start a local `corrmamba serve` for the run")
    parser.add_argument("--server-args", default="", help="extra `corrmamba serve` flags with --spawn")
    parser.add_argument("--client-cpus", default=None,
                        help="pin the load generator to these CPUs (e.g. 1): a fair service/in-process ratio")
    parser.add_argument("--server-cpus", default=None,
                        help="pin the spawned server AND the in-process run to these CPUs (e.g. 0), so both "
                             "get the same core budget")
    parser.add_argument("--json", action="store_true", help="one JSON line on stdout")
    parser.add_argument("--load", type=float, default=None,
                        help="open loop at this share of the closed-loop maximum (--clients clients, measured "
                             "first for 10 s): e.g. 0.7")
    parser.add_argument("--simulate", action="store_true",
                        help="with --rate: the measured p99 against an ideal single queue's (service/queue_sim.py) "
                             "on the same arrivals, under the batcher's rule, with each request's measured model "
                             "time")
    burst = parser.add_argument_group("burst (overload politeness; on with --burst or --hog)")
    burst.add_argument("--burst", type=int, default=None,
                       help="requests sent at Poisson times over --burst-s (default 400 with --hog)")
    burst.add_argument("--burst-s", type=float, default=7.0)
    burst.add_argument("--hog", type=int, default=None,
                       help="CPU hog processes (busy loops) running beside the server during the burst")
    burst.add_argument("--deadline-ms", type=float, default=2000.0, help="X-Deadline-Ms of the burst")
    burst.add_argument("--deadline-share", type=float, default=0.5,
                       help="share of the burst's requests that send X-Deadline-Ms (the rest: the server's)")


def main(args: argparse.Namespace) -> int:
    import os

    from model.runtime import passive_omp
    from service import binary, loadtest

    passive_omp()
    if args.simulate and args.rate is None and args.load is None:
        print("bench: --simulate needs --rate or --load (open loop)", file=sys.stderr)
        return 2
    client_cpus, server_cpus = loadtest.parse_cpus(args.client_cpus), loadtest.parse_cpus(args.server_cpus)
    own_cpus = os.sched_getaffinity(0)  # the in-process run gets the same OpenMP setting as the server
    n_max = max(args.n, args.n_max or args.n)
    sets = loadtest.make_sets(args.n, n_max, args.pool, args.seed)
    if args.json_body:
        bodies = [json.dumps({"correspondences": s.astype(np.float64).tolist()}).encode() for s in sets]
        headers = {"content-type": "application/json"}
    else:
        bodies = [binary.encode_request(s) for s in sets]
        headers = {"content-type": binary.MEDIA_TYPE, "accept": binary.MEDIA_TYPE}
    proc = None
    url = args.url.rstrip("/")
    if args.spawn:
        proc, url = loadtest.spawn_server(args.server_args, cpus=server_cpus)
    if client_cpus:
        os.sched_setaffinity(0, client_cpus)
    if args.burst is not None or args.hog is not None:
        try:
            return _burst(args, url, server_cpus)
        finally:
            if proc is not None:
                loadtest.stop_server(proc)
    try:
        info = httpx.get(f"{url}/v1/model", timeout=30).json()
        print(f"bench: {args.clients} clients, N={args.n}..{n_max}, {args.seconds}s against {url} "
              f"(batching {info.get('batching')})", file=sys.stderr)
        peak = None
        if args.load is not None:
            peak = asyncio.run(loadtest.run_service_load(url, bodies, {**headers, "_path": f"/{args.endpoint}"},
                                                         args.clients, 10.0, args.warmup_s, None, args.seed))
            args.rate = args.load * peak["throughput_rps"]
            print(f"bench: closed-loop maximum {peak['throughput_rps']} rps; open loop at {args.rate:.2f}",
                  file=sys.stderr)
        record: list = []
        load = loadtest.run_service_load(url, bodies, {**headers, "_path": f"/{args.endpoint}"}, args.clients,
                                args.seconds, args.warmup_s, args.rate, args.seed, record)
        result = asyncio.run(load)
        if peak is not None:
            result["load"] = {"share": args.load, "max_rps": peak["throughput_rps"]}
        if args.simulate:
            result["simulate"] = _simulate(record, sets, info["batching"], args.warmup_s, args.seconds)
    finally:
        if proc is not None:
            loadtest.stop_server(proc)
    doc = {"clients": args.clients, "n": args.n, **result, "n_max": n_max, "endpoint": args.endpoint,
           "body": "json" if args.json_body else "binary", "seconds": args.seconds,
           "mode": "closed" if args.rate is None else "open", "rate": args.rate,
           "cpus": {"client": sorted(client_cpus) if client_cpus else None,
                    "server": sorted(server_cpus) if server_cpus else None},
           "server": {"version": info.get("version"), "dtype": info.get("dtype"),
                      "scan_impl": info.get("scan_impl"), "batching": info.get("batching")}}
    if args.in_process:
        weights = info.get("weights")
        weights = weights if weights and Path(weights).exists() else None
        print("bench: same load in-process ...", file=sys.stderr)
        os.sched_setaffinity(0, server_cpus or own_cpus)  # the server's core budget, not the client's
        ip = loadtest.run_in_process(sets, args.seconds, args.warmup_s, weights, info.get("dtype", "fp32"),
                            args.endpoint)
        doc["in_process"] = ip
        doc["ratio_vs_in_process"] = round(doc["throughput_rps"] / ip["throughput_rps"], 3) \
            if ip["throughput_rps"] else None
    if args.json:
        print(json.dumps(doc))
    else:
        for k, v in doc.items():
            print(f"{k}: {v}")
    return 0 if doc["requests"] > 0 else 1


def _simulate(record: list[dict], sets: list, batching: dict, warmup_s: float, seconds: float) -> dict:
    """The measured p99 of the requests sent in the measured window against the ideal queue's
    (``service.queue_sim``) for the same requests, on the same arrivals, with their measured service times."""
    from service import queue_sim

    rule = queue_sim.BatchRule(**{k: batching[k] for k in ("max_batch_requests", "max_batch_correspondences",
                                                           "solo_correspondences", "max_delay_ms")})
    timed = [r for r in record if r.get("model_s")]
    if not timed:
        return {"requests": 0}
    per_slot = [r["model_s"] / r["slots"] for r in timed]
    fallback = float(np.median(per_slot))  # a request without an answer: the typical cost
    cost = [r["model_s"] / r["slots"] if r.get("model_s") else fallback for r in record]
    overhead = float(np.median([r["latency"] - r["queue_s"] - r["model_s"] for r in timed]))
    sim, busy = queue_sim.simulate([r["sent"] for r in record], [len(sets[r["body"]]) for r in record], cost,
                                   overhead, rule)
    window = [j for j, r in enumerate(record) if warmup_s <= r["sent"] <= warmup_s + seconds and r["ok"]]
    measured = np.array([record[j]["latency"] for j in window])
    ideal = sim[window]
    if not len(measured):
        return {"requests": 0}
    p = {q: (float(np.percentile(measured, q)), float(np.percentile(ideal, q))) for q in (50, 99)}
    return {"requests": len(measured), "overhead_ms": round(overhead * 1000, 2),
            "model_busy_share": round(busy, 3),
            "measured_p50_ms": round(p[50][0] * 1000, 2), "simulated_p50_ms": round(p[50][1] * 1000, 2),
            "measured_p99_ms": round(p[99][0] * 1000, 2), "simulated_p99_ms": round(p[99][1] * 1000, 2),
            "p99_ratio": round(p[99][0] / p[99][1], 3)}


def _burst(args: argparse.Namespace, url: str, server_cpus: set[int] | None) -> int:
    """The overload burst (``loadtest.run_burst``), with ``--hog`` CPU hogs pinned beside the server."""
    from service import binary, loadtest

    info = httpx.get(f"{url}/v1/model", timeout=30).json()
    count = args.burst or 400
    # Distinct N per set (n, n + 1, ... unless --n-max draws them): an answer of the wrong N is another's.
    sets = (loadtest.make_sets(args.n, args.n_max, args.pool, args.seed) if args.n_max else
            [loadtest.make_sets(args.n + k, args.n + k, 1, args.seed + k)[0] for k in range(args.pool)])
    for s in sets[:3]:  # a few answers first: the server's admission judges deadlines by recent batches
        httpx.post(f"{url}/{args.endpoint}", content=binary.encode_request(s), timeout=120,
                   headers={"content-type": binary.MEDIA_TYPE})
    print(f"bench: burst of {count} x N={min(map(len, sets))}..{max(map(len, sets))} over {args.burst_s} s, "
          f"{args.deadline_share:.0%} with X-Deadline-Ms {args.deadline_ms:.0f}, {args.hog or 0} hogs, "
          f"against {url}", file=sys.stderr)
    hogs = loadtest.start_hogs(args.hog or 0, server_cpus)
    try:
        result = asyncio.run(loadtest.run_burst(
            url, sets, count, args.burst_s, args.deadline_ms, args.deadline_share,
            info["limits"]["deadline_ms"], json_body=args.json_body, path=f"/{args.endpoint}", seed=args.seed))
    finally:
        loadtest.stop_hogs(hogs)
    doc = {"mode": "burst", "burst": count, "burst_s": args.burst_s, "n": args.n, "n_max": args.n_max,
           "hogs": args.hog or 0, "deadline_ms": args.deadline_ms, "deadline_share": args.deadline_share,
           "body": "json" if args.json_body else "binary", **result}
    print(json.dumps(doc) if args.json else json.dumps(doc, indent=1))
    return 0 if doc["client"]["sent"] == count else 1
