"""`corrmamba bench service`: load on a running service (design §3), optionally compared in-process.

Closed loop (default): ``--clients`` concurrent clients, each sending its next request when the previous
answer arrives. Open loop (``--rate``): Poisson arrivals at a fixed rate, latency measured from the
scheduled send time (no coordinated omission) — for "p99 at 70 % of max load".
``--in-process`` then runs the same sets directly on a Predictor (one call per set, the way a library
user would) and reports the service/in-process throughput ratio. ``--spawn`` starts a local server with
``--server-args`` (e.g. "--max-batch 1" for batching off) and stops it afterwards.
Inputs are normalized coordinates, so server and in-process do the same work.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import shlex
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np

from service import binary

_BATCH_METRICS = ("corrmamba_batch_size_requests", "corrmamba_batch_padding_ratio",
                  "corrmamba_batch_correspondences", "corrmamba_batch_compute_seconds")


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
    parser.add_argument("--json", action="store_true", help="one JSON line on stdout")


def make_sets(n: int, n_max: int, count: int, seed: int) -> list[np.ndarray]:
    """Two-view-like sets: ~40 % inliers of a random small motion, the rest uniform outliers."""
    rng = np.random.default_rng(seed)
    sets = []
    for _ in range(count):
        k = int(rng.integers(n, n_max + 1))
        x1 = rng.uniform(-0.6, 0.6, (k, 2))
        x2 = x1 + rng.normal(0, 0.02, 2) + rng.normal(0, 0.002, (k, 2))
        out = rng.random(k) > 0.4
        x2[out] = rng.uniform(-0.6, 0.6, (int(out.sum()), 2))
        sets.append(np.concatenate([x1, x2], 1).astype(np.float32))
    return sets


def _percentiles(lat: list[float]) -> dict[str, float | None]:
    if not lat:
        return {"p50_ms": None, "p95_ms": None, "p99_ms": None}
    a = np.asarray(lat) * 1000.0
    return {f"p{q}_ms": round(float(np.percentile(a, q)), 3) for q in (50, 95, 99)}


def _scrape(text: str) -> dict[str, float]:
    from prometheus_client.parser import text_string_to_metric_families

    out: dict[str, float] = {}
    for fam in text_string_to_metric_families(text):
        if fam.name in _BATCH_METRICS:
            for s in fam.samples:
                if s.name.endswith(("_sum", "_count")):
                    out[s.name] = s.value
    return out


def _batch_stats(before: dict, after: dict) -> dict[str, float | None]:
    def mean(name):
        c = after.get(f"{name}_count", 0) - before.get(f"{name}_count", 0)
        return round((after.get(f"{name}_sum", 0) - before.get(f"{name}_sum", 0)) / c, 4) if c else None

    return {"batches": int(after.get("corrmamba_batch_size_requests_count", 0)
                           - before.get("corrmamba_batch_size_requests_count", 0)),
            "mean_batch_requests": mean("corrmamba_batch_size_requests"),
            "mean_padding_ratio": mean("corrmamba_batch_padding_ratio"),
            "mean_batch_compute_ms": (lambda v: None if v is None else round(v * 1000, 3))(
                mean("corrmamba_batch_compute_seconds"))}


async def run_service_load(url: str, bodies: list[bytes], headers: dict, clients: int, seconds: float,
                           warmup_s: float, rate: float | None, seed: int) -> dict:
    limits = httpx.Limits(max_connections=clients, max_keepalive_connections=clients)
    lat: list[float] = []
    errors = 0
    async with httpx.AsyncClient(timeout=120.0, limits=limits) as http:
        before = _scrape((await http.get(f"{url}/metrics")).text)
        t_start = time.perf_counter()
        t_measure = t_start + warmup_s
        t_end = t_measure + seconds

        async def one(i: int, t_sched: float) -> None:
            nonlocal errors
            try:
                r = await http.post(url_ep, content=bodies[i % len(bodies)], headers=headers)
                ok = r.status_code == 200
            except httpx.HTTPError:
                ok = False
            done = time.perf_counter()
            # Completions inside the window count, whenever they were sent (long latencies would
            # otherwise drop most of a short window's answers).
            if t_measure <= done <= t_end:
                if ok:
                    lat.append(done - t_sched)
                else:
                    errors += 1

        url_ep = url + headers.pop("_path")
        if rate is None:
            async def loop(c: int) -> None:
                i = c
                while (t := time.perf_counter()) < t_end:
                    await one(i, t)
                    i += clients
            await asyncio.gather(*(loop(c) for c in range(clients)))
        else:
            rng = np.random.default_rng(seed)
            tasks, i, t_next = set(), 0, t_start
            while t_next < t_end:
                await asyncio.sleep(max(0.0, t_next - time.perf_counter()))
                task = asyncio.create_task(one(i, t_next))
                tasks.add(task)
                task.add_done_callback(tasks.discard)
                i += 1
                t_next += rng.exponential(1.0 / rate)
            await asyncio.gather(*tasks)
        after = _scrape((await http.get(f"{url}/metrics")).text)
    return {"requests": len(lat), "errors": errors, "throughput_rps": round(len(lat) / seconds, 3),
            **_percentiles(lat), "batching": _batch_stats(before, after)}


def run_in_process(sets: list[np.ndarray], seconds: float, warmup_s: float, weights: str | None,
                   dtype: str, endpoint: str) -> dict:
    """The same sets, one Predictor call each, back to back (plus the pose step for /pose)."""
    import torch

    from model import geometry
    from model.predictor import MatchInput, Predictor
    from service.settings import cpu_limit

    torch.set_num_threads(cpu_limit())
    p = Predictor.load(weights, dtype=dtype)
    p.warmup()
    lat: list[float] = []
    i = 0
    t_end_warm = time.perf_counter() + warmup_s
    while time.perf_counter() < t_end_warm:
        p.predict([MatchInput(sets[i % len(sets)])])
        i += 1
    t0 = time.perf_counter()
    while (t := time.perf_counter()) < t0 + seconds:
        x = sets[i % len(sets)]
        out = p.predict([MatchInput(x)])[0]
        if endpoint == "pose":
            sel = x[out.inliers] if out.inliers.sum() >= 8 else x
            geometry.estimate_relative_pose(sel.astype(np.float64), geometry.NORMALIZED_POSE_THRESHOLD,
                                            method="poselib")
        lat.append(time.perf_counter() - t)
        i += 1
    elapsed = time.perf_counter() - t0
    return {"requests": len(lat), "throughput_rps": round(len(lat) / elapsed, 3), **_percentiles(lat)}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def spawn_server(extra: str, timeout: float = 600.0) -> tuple[subprocess.Popen, str]:
    port = _free_port()
    cmd = [sys.executable, "-m", "model.cli", "serve", "--host", "127.0.0.1", "--port", str(port),
           *shlex.split(extra)]
    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": f"{root}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    proc = subprocess.Popen(cmd, cwd=root, env=env, stdout=subprocess.DEVNULL, stderr=sys.stderr)
    url = f"http://127.0.0.1:{port}"
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if proc.poll() is not None:
            raise RuntimeError(f"spawned server exited with {proc.returncode}")
        try:
            if httpx.get(f"{url}/readyz", timeout=2).status_code == 200:
                return proc, url
        except httpx.HTTPError:
            pass
        time.sleep(0.5)
    proc.terminate()
    raise TimeoutError("spawned server did not become ready")


def stop_server(proc: subprocess.Popen) -> None:
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(60)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def main(args: argparse.Namespace) -> int:
    from service.server import passive_omp

    passive_omp()  # the in-process run gets the same OpenMP setting as the server
    n_max = max(args.n, args.n_max or args.n)
    sets = make_sets(args.n, n_max, args.pool, args.seed)
    if args.json_body:
        bodies = [json.dumps({"correspondences": s.astype(np.float64).tolist()}).encode() for s in sets]
        headers = {"content-type": "application/json"}
    else:
        bodies = [binary.encode_request(s) for s in sets]
        headers = {"content-type": binary.MEDIA_TYPE, "accept": binary.MEDIA_TYPE}
    proc = None
    url = args.url.rstrip("/")
    if args.spawn:
        proc, url = spawn_server(args.server_args)
    try:
        info = httpx.get(f"{url}/v1/model", timeout=30).json()
        print(f"bench: {args.clients} clients, N={args.n}..{n_max}, {args.seconds}s against {url} "
              f"(batching {info.get('batching')})", file=sys.stderr)
        load = run_service_load(url, bodies, {**headers, "_path": f"/{args.endpoint}"}, args.clients,
                                args.seconds, args.warmup_s, args.rate, args.seed)
        result = asyncio.run(load)
    finally:
        if proc is not None:
            stop_server(proc)
    doc = {"clients": args.clients, "n": args.n, **result, "n_max": n_max, "endpoint": args.endpoint,
           "body": "json" if args.json_body else "binary", "seconds": args.seconds,
           "mode": "closed" if args.rate is None else "open", "rate": args.rate,
           "server": {"version": info.get("version"), "dtype": info.get("dtype"),
                      "scan_impl": info.get("scan_impl"), "batching": info.get("batching")}}
    if args.in_process:
        weights = info.get("weights")
        weights = weights if weights and Path(weights).exists() else None
        print("bench: same load in-process ...", file=sys.stderr)
        ip = run_in_process(sets, args.seconds, args.warmup_s, weights, info.get("dtype", "fp32"),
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
