"""Overload stays polite on a contended CPU: the real `corrmamba serve` on loopback takes a burst of JSON
bodies far beyond its capacity with two CPU hogs pinned beside it (docs/service.md, "Overload"). The contract,
with bounds generous enough for a shared machine yet far below what waiting for the model costs (refusals
decided after the body was parsed took seconds beside the hogs): every refusal is JSON with a ``detail`` and
Retry-After and comes without waiting for the model; no request is lost or answered with another's result;
every answer (200 or 504) comes by its deadline."""

from __future__ import annotations

import asyncio
import sys

import pytest

from model import native
from service import loadtest

BURST, BURST_S = 200, 3.0
# The deadlines below assume the native forward (~40 ms at N = 2000 here); the plain network (ISA level none)
# takes ~0.7 s there, so it gets sets whose forward costs about the same.
N = 2000 if native.isa_level() != "none" else 256
DEADLINE_MS, DEFAULT_DEADLINE_MS = 1000.0, 2000.0
HOGS = 2


@pytest.mark.timeout(300)
def test_burst_beside_cpu_hogs_is_refused_politely_and_deadlines_hold():
    # Distinct N per set (2000..2063): an answer of the wrong N is another request's answer.
    sets = [loadtest.make_sets(N + k, N + k, 1, seed=k)[0] for k in range(64)]
    proc, url = loadtest.spawn_server(f"--log-level warning --deadline-ms {DEFAULT_DEADLINE_MS:.0f}")
    hogs = []
    try:
        # A few answers first: admission judges deadlines by the recent batches' cost.
        warm = asyncio.run(loadtest.run_burst(url, sets[:3], 3, 0.5, DEADLINE_MS, 0.0, 60000.0))
        assert warm["client"]["statuses"] == {"200": 3}, warm
        hogs = loadtest.start_hogs(HOGS)
        out = asyncio.run(loadtest.run_burst(url, sets, BURST, BURST_S, DEADLINE_MS, 0.5, DEFAULT_DEADLINE_MS,
                                             json_body=True, seed=1))
    finally:
        loadtest.stop_hogs(hogs)
        loadtest.stop_server(proc)
    c, s = out["client"], out["server"]
    print(f"burst beside {HOGS} hogs: {c['statuses']}, refusals {c['refusal_latency']} (server "
          f"{s['refusal_seconds']}), latest answer {c['max_late_ms']} ms past its deadline, loop lag "
          f"{s['event_loop_lag']}", file=sys.stderr)
    assert c["sent"] == BURST and c["lost"] == 0 and c["crossed"] == 0, c
    assert set(c["statuses"]) <= {"200", "503", "504"}, c
    assert c["statuses"]["503"] > BURST // 3, c  # it really was an overload
    assert c["statuses"].get("200", 0) >= 1, c  # so the crossed-answer check saw answers
    assert c["refusals_json_share"] == 1.0 and c["refusals_retry_after_share"] == 1.0, c
    assert c["errors_json_share"] == 1.0, c
    # Refusals without waiting for the model, as the client sees them and from accept to answer in the server.
    assert c["refusal_latency"]["p50_ms"] <= 200 and c["refusal_latency"]["p95_ms"] <= 1000, c
    assert s["refusal_seconds"]["p95_ms"] <= 250, s
    # Deadlines: the server writes every answer within 0.5 s of its deadline; the client reads it within 1 s.
    late = s["deadline_lateness"]
    assert late["count"] == 0 or late["max_ms"] <= 500, s
    assert c["max_late_ms"] <= 1000, c
    assert s["in_flight_at_end"] == 0, s
