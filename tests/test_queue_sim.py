"""The ideal-queue simulation behind `corrmamba bench service --simulate` (service/queue_sim.py) and the
Server-Timing header it reads its service times from."""

from __future__ import annotations

import numpy as np
import pytest

from service.loadtest import parse_server_timing
from service.queue_sim import BatchRule, simulate
from service.routers.inference import server_timing

RULE = BatchRule(max_batch_requests=4, max_batch_correspondences=1024, solo_correspondences=256, max_delay_ms=2.0)


def test_solo_sets_queue_first_come_first_served():
    # 1 ms per correspondence: a set of 1000 takes 1 s alone; the second waits for the first.
    lat, busy = simulate([0.0, 0.5, 3.0], [1000, 1000, 1000], [1e-3] * 3, 0.01, RULE)
    assert lat == pytest.approx([1.01, 1.51, 1.01])
    assert busy == pytest.approx(3.0 / 4.0)


def test_small_sets_batch_by_bucket_within_the_delay_and_limits():
    # The three sets of one bucket that arrive within the head's 2 ms batch together (3 x 120 padded slots at
    # 1e-4 s each); a set of another bucket, and one arriving after the delay, do not join.
    arrivals = [0.0, 0.001, 0.0015, 0.0016, 0.01]
    ns = [100, 90, 20, 120, 100]
    lat, _ = simulate(arrivals, ns, [1e-4] * 5, 0.0, RULE)
    first = 0.002 + 1e-4 * 3 * 120  # (100, 90, 120) share bucket 7; the batch starts at the head's delay
    assert lat[0] == pytest.approx(first)
    assert lat[1] == pytest.approx(first - 0.001) and lat[3] == pytest.approx(first - 0.0016)
    second = first + 1e-4 * 20  # the set of 20 (bucket 5) next, alone: its delay has long passed
    assert lat[2] == pytest.approx(second - 0.0015)
    assert lat[4] == pytest.approx(second + 1e-4 * 100 - 0.01)


def test_a_full_batch_starts_without_waiting_for_the_delay():
    rule = BatchRule(max_batch_requests=2, max_batch_correspondences=1024, solo_correspondences=256,
                     max_delay_ms=50.0)
    lat, _ = simulate([0.0, 0.001], [100, 100], [1e-4, 1e-4], 0.0, rule)
    assert lat == pytest.approx([0.001 + 0.02, 0.02])


def test_server_timing_round_trip():
    header = server_timing({"queue_s": 0.0123, "model_s": 0.0927, "slots": 2000})
    t = parse_server_timing(header)
    assert t["queue_s"] == pytest.approx(0.0123) and t["model_s"] == pytest.approx(0.0927)
    assert t["slots"] == 2000
    assert np.isclose(t["model_s"] / t["slots"], 0.0927 / 2000)
