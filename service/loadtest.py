"""Load on a running service (`corrmamba bench service`, ``model/commands/bench_service.py``), optionally
compared in-process.

Closed loop (default): ``--clients`` concurrent clients, each sending its next request when the previous
answer arrives. Open loop (``--rate``): Poisson arrivals at a fixed rate, latency measured from the
scheduled send time (no coordinated omission) — for "p99 at 70 % of max load".
``--in-process`` then runs the same sets directly on a Predictor (one call per set, the way a library
user would) and reports the service/in-process throughput ratio. ``--spawn`` starts a local server with
``--server-args`` (e.g. "--max-batch 1" for batching off) and stops it afterwards.
Inputs are normalized coordinates, so server and in-process do the same work.
"""

from __future__ import annotations

import asyncio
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

_BATCH_METRICS = ("corrmamba_batch_size_requests", "corrmamba_batch_padding_ratio",
                  "corrmamba_batch_correspondences", "corrmamba_batch_compute_seconds")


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
        elif fam.name == "process_resident_memory_bytes":
            out[fam.name] = fam.samples[0].value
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
    # Every request, warm-up included (the soak test's "lost"); each failure by its status code or, where no
    # answer came, by the exception's name, so that a lost request says how it was lost.
    totals: dict = {"sent": 0, "ok": 0, "failed": 0, "failures": {}}
    async with httpx.AsyncClient(timeout=120.0, limits=limits) as http:
        before = _scrape((await http.get(f"{url}/metrics")).text)
        t_start = time.perf_counter()
        t_measure = t_start + warmup_s
        t_end = t_measure + seconds

        async def one(i: int, t_sched: float) -> None:
            nonlocal errors
            totals["sent"] += 1
            try:
                r = await http.post(url_ep, content=bodies[i % len(bodies)], headers=headers)
                ok, why = r.status_code == 200, str(r.status_code)
            except httpx.HTTPError as exc:
                ok, why = False, type(exc).__name__
            totals["ok" if ok else "failed"] += 1
            if not ok:
                totals["failures"][why] = totals["failures"].get(why, 0) + 1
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
            **_percentiles(lat), "batching": _batch_stats(before, after), "totals": totals,
            "server_rss_bytes": {"start": before.get("process_resident_memory_bytes"),
                                 "end": after.get("process_resident_memory_bytes")}}


def run_in_process(sets: list[np.ndarray], seconds: float, warmup_s: float, weights: str | None,
                   dtype: str, endpoint: str) -> dict:
    """The same sets, one Predictor call each, back to back (plus the pose step for /pose)."""
    import torch

    from model.pipeline import pose_after_filter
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
        if endpoint == "pose":  # the server's default estimator and rule on normalized input (no side info)
            pose_after_filter(x, out.inliers, rule=p.info.pose_rule, method="poselib")
        lat.append(time.perf_counter() - t)
        i += 1
    elapsed = time.perf_counter() - t0
    return {"requests": len(lat), "throughput_rps": round(len(lat) / elapsed, 3), **_percentiles(lat)}


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free now (for a spawned server)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def parse_cpus(text: str | None) -> set[int] | None:
    """'0', '0,2' or '0-3' → a CPU set (None for None/empty)."""
    if not text:
        return None
    cpus: set[int] = set()
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        cpus.update(range(int(lo), int(hi or lo) + 1))
    return cpus


def spawn_server(extra: str, timeout: float = 600.0,
                 cpus: set[int] | None = None) -> tuple[subprocess.Popen, str]:
    """A local `corrmamba serve` (pinned to ``cpus`` when given), once it is ready."""
    port = free_port()
    cmd = [sys.executable, "-m", "model.cli", "serve", "--host", "127.0.0.1", "--port", str(port),
           *shlex.split(extra)]
    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": f"{root}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    pin = (lambda: os.sched_setaffinity(0, cpus)) if cpus else None
    proc = subprocess.Popen(cmd, cwd=root, env=env, stdout=subprocess.DEVNULL, stderr=sys.stderr,
                            preexec_fn=pin)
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
