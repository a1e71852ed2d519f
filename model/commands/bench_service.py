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


def main(args: argparse.Namespace) -> int:
    import os

    from model.runtime import passive_omp
    from service import binary, loadtest

    passive_omp()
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
    try:
        info = httpx.get(f"{url}/v1/model", timeout=30).json()
        print(f"bench: {args.clients} clients, N={args.n}..{n_max}, {args.seconds}s against {url} "
              f"(batching {info.get('batching')})", file=sys.stderr)
        load = loadtest.run_service_load(url, bodies, {**headers, "_path": f"/{args.endpoint}"}, args.clients,
                                args.seconds, args.warmup_s, args.rate, args.seed)
        result = asyncio.run(load)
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
