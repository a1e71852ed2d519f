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
import json
import math
import os
import shlex
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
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


def parse_server_timing(value: str) -> dict[str, float]:
    """``queue_s``, ``model_s`` and ``slots`` of an answer's Server-Timing (``service.routers.inference``)."""
    out: dict[str, float] = {}
    for entry in value.split(","):
        name, *params = [p.strip() for p in entry.split(";")]
        kv = dict(p.partition("=")[::2] for p in params)
        if name in ("queue", "model") and "dur" in kv:
            out[f"{name}_s"] = float(kv["dur"]) / 1000.0
        if name == "model" and "desc" in kv:
            out["slots"] = float(kv["desc"].strip('"'))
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
                           warmup_s: float, rate: float | None, seed: int, record: list | None = None) -> dict:
    """``record``, when given, gets one dict per request, warm-up included: ``body`` (index), ``sent``
    (scheduled, seconds from the start), ``latency``, ``ok`` and, from an answer's Server-Timing,
    ``queue_s``, ``model_s`` and ``slots``."""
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
            r = None
            try:
                r = await http.post(url_ep, content=bodies[i % len(bodies)], headers=headers)
                ok, why = r.status_code == 200, str(r.status_code)
            except httpx.HTTPError as exc:
                ok, why = False, type(exc).__name__
            totals["ok" if ok else "failed"] += 1
            if not ok:
                totals["failures"][why] = totals["failures"].get(why, 0) + 1
            done = time.perf_counter()
            if record is not None:
                timing = parse_server_timing(r.headers.get("server-timing", "")) if r is not None else {}
                record.append({"body": i % len(bodies), "sent": t_sched - t_start, "latency": done - t_sched,
                               "ok": ok, **timing})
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


# --------------------------------------------------------------------------- burst (overload politeness)

# An answer later than this past its deadline counts as an overrun (the service's promise: docs/service.md).
DEADLINE_SLACK_S = 0.1


def start_hogs(count: int, cpus: set[int] | None = None) -> list[subprocess.Popen]:
    """``count`` processes that each keep one core busy (plain Python loops at the default priority), pinned
    round-robin to ``cpus`` (default: this process's). Each starts a session of its own, as a neighbour on a
    node runs in a cgroup of its own: with autogroup scheduling a session shares one CPU group, inside which the
    hogs would outrank the service's lowered model threads (``--thread-nice``)."""
    cores = sorted(cpus or os.sched_getaffinity(0))
    hogs = []
    for i in range(count):
        core = {cores[i % len(cores)]}
        hogs.append(subprocess.Popen([sys.executable, "-c", "while True: pass"], start_new_session=True,
                                     preexec_fn=lambda c=core: os.sched_setaffinity(0, c)))
    return hogs


def stop_hogs(hogs: list[subprocess.Popen]) -> None:
    for h in hogs:
        h.kill()
    for h in hogs:
        h.wait()


def _stats_ms(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"count": 0, "p50_ms": None, "p95_ms": None, "max_ms": None}
    a = np.asarray(values) * 1000.0
    return {"count": len(values), "p50_ms": round(float(np.percentile(a, 50)), 2),
            "p95_ms": round(float(np.percentile(a, 95)), 2), "max_ms": round(float(a.max()), 2)}


@dataclass
class RawAnswer:
    status: int
    headers: dict[str, str]
    content: bytes

    def json(self):
        return json.loads(self.content)


async def raw_post(host: str, port: int, path: str, body: bytes, headers: dict[str, str],
                   timeout: float, sent: list | None = None) -> RawAnswer:
    """One HTTP/1.1 POST on a connection of its own, read to the end of its answer: a client that costs
    ~0.1 ms of CPU a request, so that on a shared CPU the load generator measures the server, not itself.
    ``sent`` gets the moment (perf_counter) the request was written."""
    head = "".join(f"{k}: {v}\r\n" for k, v in headers.items())
    req = (f"POST {path} HTTP/1.1\r\nhost: {host}\r\ncontent-length: {len(body)}\r\nconnection: close\r\n"
           f"{head}\r\n").encode() + body

    async def go() -> RawAnswer:
        reader, writer = await asyncio.open_connection(host, port)
        try:
            writer.write(req)
            if sent is not None:
                sent.append(time.perf_counter())
            status_line = await reader.readline()
            if not status_line:
                raise ConnectionError("closed before an answer")
            fields: dict[str, str] = {}
            while (line := await reader.readline()) not in (b"\r\n", b""):
                k, _, v = line.decode("latin-1").partition(":")
                fields[k.strip().lower()] = v.strip()
            n = fields.get("content-length")
            content = await (reader.readexactly(int(n)) if n is not None else reader.read())
            return RawAnswer(int(status_line.split()[1]), fields, content)
        finally:
            writer.close()

    return await asyncio.wait_for(go(), timeout)


def _check_answer(r: RawAnswer, n: int, binary_answer: bool) -> str | None:
    """Why a 200 is not the answer to a request of ``n`` correspondences (None: it is)."""
    from service import binary

    try:
        doc = binary.decode_response(r.content) if binary_answer else r.json()
        got = len(doc["probabilities"])
    except Exception as exc:  # noqa: BLE001 (any undecodable answer is a wrong answer)
        return f"undecodable: {type(exc).__name__}"
    return None if got == n else f"answer of N = {got} to a request of N = {n}"


def _is_json_error(r: RawAnswer) -> bool:
    try:
        doc = r.json()
    except ValueError:
        return False
    return isinstance(doc, dict) and isinstance(doc.get("detail"), str)


async def run_burst(url: str, sets: list[np.ndarray], count: int, seconds: float, deadline_ms: float,
                    deadline_share: float, default_deadline_ms: float, json_body: bool = False,
                    path: str = "/filter", seed: int = 0, give_up_s: float = 5.0) -> dict:
    """``count`` requests at uniformly random times over ``seconds``, each on a connection of its own
    (``raw_post``); a share ``deadline_share`` sends ``X-Deadline-Ms: deadline_ms``, the rest get the
    server's ``default_deadline_ms``. Every request is checked: a 200 must answer its own set (its N), every
    other status must be JSON with a ``detail`` and every 503 must carry Retry-After; an answer later than
    its deadline + ``DEADLINE_SLACK_S`` is an overrun; a request with no answer at all is lost. Latencies
    are from the scheduled send time. The client waits ``give_up_s`` past the later deadline for an answer:
    a late answer is measured, not cut off."""
    from urllib.parse import urlsplit

    from service import binary

    rng = np.random.default_rng(seed)
    times = np.sort(rng.uniform(0.0, seconds, count))
    with_deadline = rng.random(count) < deadline_share
    if json_body:
        bodies = [json.dumps({"correspondences": s.astype(np.float64).tolist()}).encode() for s in sets]
        base = {"content-type": "application/json"}
    else:
        bodies = [binary.encode_request(s) for s in sets]
        base = {"content-type": binary.MEDIA_TYPE, "accept": binary.MEDIA_TYPE}
    timeout = max(deadline_ms, default_deadline_ms) / 1000.0 + give_up_s
    where = urlsplit(url)
    host, port = where.hostname or "127.0.0.1", where.port or 80
    rec: list[dict] = []
    async with httpx.AsyncClient(timeout=30) as http:
        before = _scrape_all((await http.get(f"{url}/metrics")).text)
    t0 = time.perf_counter()

    async def one(i: int) -> None:
        await asyncio.sleep(max(0.0, t0 + times[i] - time.perf_counter()))
        t_sched = t0 + times[i]
        k = i % len(sets)
        headers = dict(base)
        budget = deadline_ms if with_deadline[i] else default_deadline_ms
        if with_deadline[i]:
            headers["x-deadline-ms"] = str(int(deadline_ms))
        r, why, sent = None, None, []
        try:
            r = await raw_post(host, port, path, bodies[k], headers, timeout, sent)
        except (OSError, EOFError, TimeoutError, ValueError, IndexError) as exc:
            why = type(exc).__name__
        done = time.perf_counter()
        dt = done - t_sched
        item = {"latency": dt, "from_send": done - sent[0] if sent else dt,
                "status": r.status if r is not None else None, "lost": why,
                "late": dt - budget / 1000.0, "overrun": dt > budget / 1000.0 + DEADLINE_SLACK_S,
                "deadline": bool(with_deadline[i])}
        if r is not None and r.status == 200:
            item["wrong"] = _check_answer(r, len(sets[k]), not json_body)
        elif r is not None:
            item["json"] = _is_json_error(r)
            item["retry_after"] = "retry-after" in r.headers
            if item["json"]:
                item["detail"] = " ".join(r.json()["detail"].split(":")[0].split()[:5])
        rec.append(item)

    await asyncio.gather(*(one(i) for i in range(count)))
    wall = time.perf_counter() - t0
    async with httpx.AsyncClient(timeout=30) as http:
        after = _scrape_all((await http.get(f"{url}/metrics")).text)
    return _burst_report(rec, wall, before, after)


def _burst_report(rec: list[dict], wall: float, before: dict, after: dict) -> dict:
    refused = [r for r in rec if r["status"] == 503]
    statuses: dict[str, int] = {}
    for r in rec:
        key = str(r["status"]) if r["status"] is not None else r["lost"]
        statuses[key] = statuses.get(key, 0) + 1
    errors = [r for r in rec if r["status"] not in (None, 200)]
    overruns = [r for r in rec if r["overrun"] or r["lost"]]
    details: dict[str, int] = {}
    for r in rec:
        if r.get("detail"):
            key = f"{r['status']} {r['detail']}"
            details[key] = details.get(key, 0) + 1
    client = {
        "sent": len(rec), "wall_s": round(wall, 2), "statuses": statuses,
        "refusal_latency": _stats_ms([r["latency"] for r in refused]),
        # From the request written to the answer read: without the client's own lateness in sending.
        "refusal_latency_from_send": _stats_ms([r["from_send"] for r in refused]),
        "errors_by_detail": details,
        "refusals_json_share": round(sum(r["json"] for r in refused) / len(refused), 4) if refused else None,
        "refusals_retry_after_share": (round(sum(r["retry_after"] for r in refused) / len(refused), 4)
                                       if refused else None),
        "errors_json_share": round(sum(r["json"] for r in errors) / len(errors), 4) if errors else None,
        "ok_latency": _stats_ms([r["latency"] for r in rec if r["status"] == 200]),
        "deadline_2xx_504_latency": _stats_ms([r["latency"] for r in rec if r["deadline"]
                                               and r["status"] in (200, 504)]),
        "deadline_overruns": len(overruns),
        "max_late_ms": round(max(r["late"] for r in rec) * 1000, 2) if rec else None,
        "overrun_latency": _stats_ms([r["latency"] for r in overruns if not r["lost"]]),
        "lost": sum(1 for r in rec if r["lost"]),
        "crossed": sum(1 for r in rec if r.get("wrong")),
    }
    return {"client": client, "server": _server_burst(before, after)}


def _scrape_all(text: str) -> dict[tuple, float]:
    """Every sample of the exposition: (name, sorted labels) -> value."""
    from prometheus_client.parser import text_string_to_metric_families

    return {(s.name, tuple(sorted(s.labels.items()))): s.value
            for fam in text_string_to_metric_families(text) for s in fam.samples}


def _hist_delta(before: dict, after: dict, name: str, **only: str) -> list[tuple[float, float]]:
    """(upper bound, cumulative count) of a histogram's growth between two scrapes, summed over its series
    (those with the labels ``only``)."""
    out: dict[float, float] = {}
    for (n, labels), v in after.items():
        lab = dict(labels)
        if n == f"{name}_bucket" and all(lab.get(k) == w for k, w in only.items()):
            le = float(lab["le"])
            out[le] = out.get(le, 0.0) + v - before.get((n, labels), 0.0)
    return sorted(out.items())


def hist_summary(buckets: list[tuple[float, float]]) -> dict[str, float | None]:
    """Count, p50/p95 (linear within a bucket) and max (the upper bound of the highest non-empty bucket) of a
    histogram's cumulative buckets, in ms."""
    if not buckets or buckets[-1][1] <= 0:
        return {"count": 0, "p50_ms": None, "p95_ms": None, "max_ms": None}
    total = buckets[-1][1]

    def q(p: float) -> float:
        want, lo, below = p * total, 0.0, 0.0
        for le, c in buckets:
            if c >= want:
                if math.isinf(le):
                    return lo
                return lo + (le - lo) * (want - below) / max(c - below, 1e-12)
            lo, below = le, c
        return lo

    top = next(le for le, c in buckets if c >= total)
    finite = [le for le, _ in buckets if not math.isinf(le)]
    top = top if not math.isinf(top) else finite[-1]
    return {"count": int(total), "p50_ms": round(q(0.5) * 1000, 2), "p95_ms": round(q(0.95) * 1000, 2),
            "max_ms": round(top * 1000, 2)}


def _server_burst(before: dict, after: dict) -> dict:
    def delta(name: str, **labels) -> float:
        key = (name, tuple(sorted(labels.items())))
        return after.get(key, 0.0) - before.get(key, 0.0)

    late = _hist_delta(before, after, "corrmamba_deadline_lateness_seconds")
    over = None
    if late:
        within = next((c for le, c in late if le >= DEADLINE_SLACK_S), 0.0)
        over = int(late[-1][1] - within)
    return {
        "refusal_seconds": hist_summary(_hist_delta(before, after, "corrmamba_refusal_seconds")),
        "refusal_seconds_by_stage": {
            stage: hist_summary(_hist_delta(before, after, "corrmamba_refusal_seconds", stage=stage))
            for stage in ("arrival", "body")},
        "event_loop_lag": hist_summary(_hist_delta(before, after, "corrmamba_event_loop_lag_seconds")),
        "rejections": {dict(k[1])["reason"]: int(delta("corrmamba_rejections_total", **dict(k[1])))
                       for k in after if k[0] == "corrmamba_rejections_total"},
        # Answers written after their deadline (a 504 at it included), how many and how late.
        "deadline_lateness": hist_summary(late),
        "deadline_overruns": over,
        "in_flight_at_end": after.get(("corrmamba_in_flight_requests", ()), None),
    }
