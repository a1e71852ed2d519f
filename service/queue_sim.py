"""The yardstick for the service's tail: a discrete-event simulation of an ideal single queue.

One server (the model thread) takes batches under the batcher's own rule (``service.batcher``: the oldest
request; a set above ``solo_correspondences`` alone; else same-size-bucket requests in arrival order within
``max_batch_requests`` and ``max_batch_correspondences``, waiting at most ``max_delay_ms`` after the oldest
one's arrival for the batch to fill). The service times are the measured ones: each request's model
seconds per padded correspondence in its real batch (the server's Server-Timing header), so a batch takes its
members' mean cost x its padded slots (a request that runs alone, its own measured model time). Each request
also pays one constant overhead (HTTP, parsing, the answer: the run's median), which in the ideal never
queues. What the real server adds beyond that (scheduling, the GIL, the event loop, contention) is what
measured / simulated shows.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from service.batcher import size_bucket


@dataclass(frozen=True)
class BatchRule:
    max_batch_requests: int = 16
    max_batch_correspondences: int = 4096
    solo_correspondences: int = 256
    max_delay_ms: float = 2.0


def _candidates(queue: list[tuple[float, int, int]], rule: BatchRule) -> tuple[list[int], bool]:
    """Indices into ``queue`` (arrival, n, request) of the batch its head would run in now, and whether it is
    full; the same rule as ``DynamicBatcher._candidates``."""
    head_n = queue[0][1]
    if head_n > rule.solo_correspondences or rule.max_batch_requests == 1:
        return [0], True
    bucket = size_bucket(head_n)
    batch, max_n = [0], head_n
    for j in range(1, len(queue)):
        n = queue[j][1]
        if size_bucket(n) != bucket:
            continue
        new_max = max(max_n, n)
        if new_max * (len(batch) + 1) > rule.max_batch_correspondences:
            return batch, True
        batch.append(j)
        max_n = new_max
        if len(batch) >= rule.max_batch_requests:
            return batch, True
    return batch, False


def simulate(arrivals: Sequence[float], ns: Sequence[int], cost_per_slot: Sequence[float], overhead_s: float,
             rule: BatchRule) -> tuple[np.ndarray, float]:
    """Latency of every request (arrival times in seconds) in the ideal queue, and the model's busy share over
    the run."""
    order = np.argsort(np.asarray(arrivals), kind="stable")
    arr = [(float(arrivals[i]), int(ns[i]), int(i)) for i in order]
    cost = np.asarray(cost_per_slot, dtype=float)
    lat = np.zeros(len(arr))
    queue: list[tuple[float, int, int]] = []
    nxt, free, busy = 0, 0.0, 0.0
    delay = rule.max_delay_ms / 1000.0

    def admit_until(t: float) -> None:
        nonlocal nxt
        while nxt < len(arr) and arr[nxt][0] <= t:
            queue.append(arr[nxt])
            nxt += 1

    while nxt < len(arr) or queue:
        if not queue:
            admit_until(arr[nxt][0])
        now = max(free, queue[0][0])
        admit_until(now)
        batch, full = _candidates(queue, rule)
        if not full and delay > 0:
            wait_until = queue[0][0] + delay
            while not full and nxt < len(arr) and arr[nxt][0] <= wait_until:
                now = max(now, arr[nxt][0])
                admit_until(now)
                batch, full = _candidates(queue, rule)
            if not full:
                now = max(now, wait_until)
        members = [queue[j] for j in batch]
        for j in sorted(batch, reverse=True):
            queue.pop(j)
        t = float(np.mean([cost[m[2]] for m in members])) * len(members) * max(m[1] for m in members)
        free, busy = now + t, busy + t
        for a, _, i in members:
            lat[i] = free - a + overhead_s
    span = max(free, float(max(arrivals))) - float(min(arrivals)) if len(arr) else 0.0
    return lat, (busy / span if span > 0 else math.nan)
