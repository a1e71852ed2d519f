"""Graceful shutdown of the real `corrmamba serve` process: SIGTERM with requests queued and in flight
must answer every admitted request, then exit 0."""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
import time

import httpx
import numpy as np

from service.loadtest import free_port

from conftest import ROOT


def _queued(url: str) -> float:
    for line in httpx.get(url + "/metrics", timeout=10).text.splitlines():
        if line.startswith("corrmamba_queue_depth_requests "):
            return float(line.split()[1])
    return 0.0


def test_sigterm_answers_every_admitted_request(tmp_path):
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    log = open(tmp_path / "serve.log", "w")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    # Batching off so the queue drains one request at a time and is still full when SIGTERM arrives.
    proc = subprocess.Popen(
        [sys.executable, "-m", "model.cli", "serve", "--host", "127.0.0.1", "--port", str(port),
         "--max-batch", "1", "--drain-timeout-s", "300", "--deadline-ms", "300000", "--log-level", "warning"],
        cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
    try:
        t_end = time.monotonic() + 400
        while time.monotonic() < t_end:
            assert proc.poll() is None, (tmp_path / "serve.log").read_text()
            try:
                if httpx.get(url + "/readyz", timeout=5).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            time.sleep(0.5)
        else:
            raise TimeoutError("server never became ready")

        rng = np.random.default_rng(0)
        bodies = [{"correspondences": rng.uniform(-0.5, 0.5, (1000, 4)).tolist()} for _ in range(12)]

        async def load():
            limits = httpx.Limits(max_connections=20)
            async with httpx.AsyncClient(timeout=300, limits=limits) as c:
                tasks = [asyncio.create_task(c.post(url + "/filter", json=b)) for b in bodies]
                # SIGTERM once requests are queued behind the one computing.
                t_stop = time.monotonic() + 60
                while await asyncio.to_thread(_queued, url) < 3 and time.monotonic() < t_stop:
                    await asyncio.sleep(0.02)
                proc.send_signal(signal.SIGTERM)
                return await asyncio.gather(*tasks, return_exceptions=True)

        results = asyncio.run(load())
        codes = [r.status_code if isinstance(r, httpx.Response) else repr(r) for r in results]
        assert codes == [200] * len(bodies), codes
        assert all(len(r.json()["probabilities"]) == 1000 for r in results)
        # A clean drain exits 0 (not death by the re-raised SIGTERM).
        assert proc.wait(120) == 0, (tmp_path / "serve.log").read_text()
        assert "Traceback" not in (tmp_path / "serve.log").read_text()
        # Gone: no new connections after shutdown.
        try:
            httpx.get(url + "/healthz", timeout=2)
            raise AssertionError("server still answering after SIGTERM")
        except httpx.TransportError:
            pass
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        log.close()
