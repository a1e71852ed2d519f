"""Soak: the real `corrmamba serve` at 70 % of its measured maximum load, open loop (Poisson arrivals), for
CORRMAMBA_SOAK_S seconds (default 90 in CI; 600 for the full soak). Every request answered 200, none lost,
server RSS growth under 5 % from the warmed start to the end."""

from __future__ import annotations

import asyncio
import os
import sys

import httpx
import pytest

from service import binary, loadtest

SOAK_S = float(os.environ.get("CORRMAMBA_SOAK_S", "90"))
LOAD_FRACTION = 0.7
MAX_RSS_GROWTH = 0.05


@pytest.mark.slow
@pytest.mark.timeout(int(SOAK_S) + 600)
def test_soak_at_70_percent_of_max_load():
    sets = loadtest.make_sets(200, 1000, 64, seed=3)
    bodies = [binary.encode_request(s) for s in sets]
    headers = {"content-type": binary.MEDIA_TYPE, "accept": binary.MEDIA_TYPE}
    proc, url = loadtest.spawn_server("--log-level warning --deadline-ms 30000")
    try:
        # Maximum load: closed loop, 16 clients; this also warms the server before the RSS baseline.
        peak = asyncio.run(loadtest.run_service_load(url, bodies, {**headers, "_path": "/filter"}, 16,
                                                     seconds=10.0, warmup_s=3.0, rate=None, seed=0))
        assert peak["errors"] == 0 and peak["throughput_rps"] > 0, peak
        rate = LOAD_FRACTION * peak["throughput_rps"]
        # The allocator keeps its peak heap: a queue as deep as the soak's 64 clients (and the largest batches)
        # must have formed once before the RSS baseline, or the soak's first such burst reads as growth.
        deep = asyncio.run(loadtest.run_service_load(url, bodies, {**headers, "_path": "/filter"}, 64,
                                                     seconds=5.0, warmup_s=0.0, rate=None, seed=2))
        assert deep["errors"] == 0, deep
        soak = asyncio.run(loadtest.run_service_load(url, bodies, {**headers, "_path": "/filter"}, 64,
                                                     seconds=SOAK_S, warmup_s=0.0, rate=rate, seed=1))
        assert proc.poll() is None, "server died"
        rss = soak["server_rss_bytes"]
        growth = (rss["end"] - rss["start"]) / rss["start"]
        print(f"soak {SOAK_S:.0f} s at {rate:.2f} rps (70 % of {peak['throughput_rps']:.2f}): "
              f"totals {soak['totals']}, p50 {soak['p50_ms']} ms, p99 {soak['p99_ms']} ms, "
              f"p99/p50 {soak['p99_ms'] / soak['p50_ms']:.2f}, RSS {rss['start'] / 2**20:.0f} -> "
              f"{rss['end'] / 2**20:.0f} MiB ({growth:+.2%})", file=sys.stderr)
        t = soak["totals"]
        assert t["failed"] == 0 and t["ok"] == t["sent"], t  # 0 errors, 0 lost
        assert growth < MAX_RSS_GROWTH, rss
        text = httpx.get(url + "/metrics", timeout=10).text
        assert "corrmamba_queue_depth_requests 0.0" in text
    finally:
        loadtest.stop_server(proc)
