"""Cross-client dynamic batcher: one bounded queue, one model thread, size-bucketed batches.

The scheduler is an asyncio task on the server's event loop; it only decides *what* runs. The model call
itself runs on a single dedicated thread (the Predictor is not thread-safe), so the loop keeps serving
HTTP while a batch computes and the next batch forms from what arrived meanwhile.

Batch rule (docs/service.md: batching pays only while the working set stays in cache): take the oldest request;
a set above ``solo_correspondences`` runs alone; otherwise add queued requests of the same size bucket
(power-of-two N ranges, so padding stays below half the slots) in arrival order while
count <= ``max_batch_requests`` and count x largest N <= ``max_batch_correspondences``; wait at most
``max_delay_ms`` after the oldest request's arrival for the batch to fill.

Admission: beyond the queue's bounds, a request whose deadline the queue cannot meet is refused at once
(QueueFull: 503 + Retry-After), not left to wait for a 504. "Cannot" is judged optimistically: the queued
correspondences at the lowest cost per correspondence of the recent batches (a slow CPU queues seconds of
work within the same bounds that a fast one drains in a fraction of a second).
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections import deque
from collections.abc import Callable, Sequence
from concurrent.futures import Executor
from dataclasses import dataclass, field

import numpy as np

from service.metrics import ServiceMetrics
from service.settings import Settings

log = logging.getLogger("corrmamba.batcher")


class QueueFull(Exception):
    pass


class ShuttingDown(Exception):
    pass


class DeadlineExceeded(Exception):
    pass


class BatcherStopped(Exception):
    """The scheduler task ended (a bug): the request cannot be served; /healthz fails."""


class ModelError(Exception):
    """The model failed on this set (it failed alone too, so it is this set's own failure)."""


def size_bucket(n: int) -> int:
    """Power-of-two bucket index: N in (2^(b-1), 2^b] share bucket b."""
    return max(0, math.ceil(math.log2(max(n, 1))))


@dataclass(eq=False)
class _Job:
    item: object
    n: int
    future: asyncio.Future
    enqueued: float
    deadline: float
    bucket: int
    state: str = "queued"  # queued -> running -> done, or queued -> expired
    started: float = field(default=0.0)
    model_s: float = 0.0  # its batch's model time
    slots: int = 0  # its batch's padded correspondences


class DynamicBatcher:
    def __init__(
        self,
        predict: Callable[[list], Sequence],
        settings: Settings,
        metrics: ServiceMetrics,
        executor: Executor,
    ) -> None:
        self._predict = predict
        self.s = settings
        self.m = metrics
        self._executor = executor
        self._queue: list[_Job] = []
        self._queued_corr = 0
        self._arrival = asyncio.Event()
        self._idle = asyncio.Event()
        self._idle.set()
        self._closing = False
        self._running = 0
        self._task: asyncio.Task | None = None
        self._busy_since: float | None = None
        self.batches = 0
        self._costs: deque[float] = deque(maxlen=32)  # seconds per padded correspondence, recent batches

    # ------------------------------------------------------------------ public API (event loop only)

    def start(self) -> None:
        self._task = asyncio.get_running_loop().create_task(self._run(), name="corrmamba-batcher")
        self._task.add_done_callback(self._stopped)

    def _stopped(self, task: asyncio.Task) -> None:
        """Nothing queued may wait forever on a scheduler that is gone."""
        if not task.cancelled() and task.exception() is not None:
            log.error("batcher stopped", exc_info=task.exception())
        for job in list(self._queue):
            self._remove(job)
            if not job.future.done():
                job.future.set_exception(BatcherStopped("the batcher stopped"))

    @property
    def depth(self) -> tuple[int, int]:
        return len(self._queue), self._queued_corr

    async def submit(self, item, n: int, deadline: float, timing: dict | None = None):
        """Queues one set and waits for its output. ``deadline`` is on the event loop's clock; the caller
        bounds the wait (cancelling this removes a queued set); a set that reaches the model at its
        deadline, or too close to it to finish even at the fastest recent rate, is skipped, never computed.
        Raises QueueFull (the bounds, or a deadline the queue cannot meet) or ShuttingDown at once,
        DeadlineExceeded, or the model's error for this set. ``timing``, when given, gets the set's
        ``queue_s`` (admission to its batch's start), its batch's ``model_s`` and padded ``slots``."""
        if self._closing:
            raise ShuttingDown("server is shutting down")
        if self._task is None or self._task.done():
            raise BatcherStopped("the batcher is not running")
        if len(self._queue) >= self.s.queue_max_requests or (
            self._queue and self._queued_corr + n > self.s.queue_max_correspondences
        ):
            raise QueueFull(f"queue full ({len(self._queue)} requests, {self._queued_corr} correspondences)")
        loop = asyncio.get_running_loop()
        now = loop.time()
        if now >= deadline:
            raise DeadlineExceeded("deadline passed before queueing")
        if self._queue and self._costs:
            wait = (self._queued_corr + n) * min(self._costs)
            if now + wait > deadline:
                raise QueueFull(f"queue full for this deadline: {self._queued_corr} correspondences queued, "
                                f"~{wait * 1000:.0f} ms of work at the recent rate, "
                                f"{(deadline - now) * 1000:.0f} ms left")
        job = _Job(item, n, loop.create_future(), now, deadline, size_bucket(n))
        self._queue.append(job)
        self._queued_corr += n
        self._update_depth()
        self._idle.clear()
        self._arrival.set()
        try:
            # shield: a cancelled caller must not cancel the future the model thread will complete.
            out = await asyncio.shield(job.future)
            if timing is not None:
                timing.update(queue_s=job.started - job.enqueued, model_s=job.model_s, slots=job.slots)
            return out
        finally:
            if job.state == "queued":  # the caller gave up (deadline, client gone, forced shutdown)
                self._remove(job)
                job.state = "expired"
                self.m.skipped.labels(reason="cancelled").inc()

    @property
    def cost_per_correspondence(self) -> float | None:
        """The lowest seconds per padded correspondence of the recent batches (None before the first)."""
        return min(self._costs) if self._costs else None

    @property
    def running_for(self) -> float | None:
        """Seconds the current batch has been on the model thread, None when idle (liveness)."""
        return None if self._busy_since is None else time.monotonic() - self._busy_since

    @property
    def alive(self) -> bool:
        return self._task is not None and not self._task.done()

    async def close(self, timeout: float) -> None:
        """Stops admitting; answers everything admitted (waits up to ``timeout``), then stops."""
        self._closing = True
        self._arrival.set()
        try:
            await asyncio.wait_for(self._idle.wait(), timeout)
        except TimeoutError:
            log.warning("drain timeout: failing %d queued requests", len(self._queue))
        for job in list(self._queue):
            self._remove(job)
            if not job.future.done():
                job.future.set_exception(ShuttingDown("server is shutting down"))
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass

    # ------------------------------------------------------------------ scheduling

    def _remove(self, job: _Job) -> None:
        try:
            self._queue.remove(job)
        except ValueError:
            return
        self._queued_corr -= job.n
        self._update_depth()

    def _update_depth(self) -> None:
        self.m.queue_depth_requests.set(len(self._queue))
        self.m.queue_depth_correspondences.set(self._queued_corr)
        self._check_idle()

    def _check_idle(self) -> None:
        if not self._queue and self._running == 0:
            self._idle.set()

    def _candidates(self) -> tuple[list[_Job], bool]:
        """The batch the oldest request would run in now, and whether it is full (no point waiting)."""
        head = self._queue[0]
        if head.n > self.s.solo_correspondences or self.s.max_batch_requests == 1:
            return [head], True
        batch, max_n = [head], head.n
        for job in self._queue[1:]:
            if job.bucket != head.bucket:
                continue
            new_max = max(max_n, job.n)
            if new_max * (len(batch) + 1) > self.s.max_batch_correspondences:
                return batch, True
            batch.append(job)
            max_n = new_max
            if len(batch) >= self.s.max_batch_requests:
                return batch, True
        return batch, False

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            if not self._queue:
                self._arrival.clear()
                self._check_idle()
                await self._arrival.wait()
                continue
            batch, full = self._candidates()
            if not full and self.s.max_delay_ms > 0 and not self._closing:
                # Wait for arrivals until the oldest request has waited max_delay, re-checking on each.
                wait = self._queue[0].enqueued + self.s.max_delay_ms / 1000.0 - loop.time()
                if wait > 0:
                    self._arrival.clear()
                    try:
                        await asyncio.wait_for(self._arrival.wait(), wait)
                    except TimeoutError:
                        pass
                    else:
                        continue
                    if not self._queue:
                        continue
                    batch, _ = self._candidates()
            now = loop.time()
            live = []
            # The fastest recent rate: a set that cannot finish by its deadline even alone at that rate
            # would only delay the sets behind it, for a 504 its caller gets at the deadline anyway.
            cost = self.cost_per_correspondence or 0.0
            self._running += 1  # before the removals, so the queue never looks idle in between
            for job in batch:
                self._remove(job)
                if now + job.n * cost >= job.deadline:  # never compute for a caller that is about to give up
                    job.state = "expired"
                    self.m.skipped.labels(reason="deadline").inc()
                    if not job.future.done():
                        job.future.set_exception(DeadlineExceeded("deadline passed while queued"))
                else:
                    job.state, job.started = "running", now
                    self.m.queue_wait.observe(now - job.enqueued)
                    live.append(job)
            try:
                if live:
                    await self._compute(loop, live)
            finally:
                self._running -= 1
                self._check_idle()

    async def _compute(self, loop: asyncio.AbstractEventLoop, jobs: list[_Job]) -> None:
        t0 = time.perf_counter()
        try:
            outputs = await self._call(loop, [j.item for j in jobs])
        except Exception as exc:
            if len(jobs) == 1:
                self._fail(jobs[0], exc)
                return
            # One set must never fail another: rerun the sets one by one, so only the culprit errs.
            log.warning("batch of %d failed (%s): rerunning its sets one by one", len(jobs), exc)
            self.m.batch_failures.inc()
            for j in jobs:
                t1 = time.perf_counter()
                try:
                    (out,) = await self._call(loop, [j.item])
                except Exception as e:
                    self._fail(j, e)
                else:
                    j.model_s, j.slots = time.perf_counter() - t1, j.n
                    self._deliver(j, out)
            return
        seconds = time.perf_counter() - t0
        self._observe(jobs, seconds)
        slots = len(jobs) * max(j.n for j in jobs)
        for j, out in zip(jobs, outputs, strict=True):
            j.model_s, j.slots = seconds, slots
            self._deliver(j, out)

    async def _call(self, loop: asyncio.AbstractEventLoop, items: list) -> Sequence:
        """The model on its thread; a wrong count or a non-finite output is a failure of the call."""
        self._busy_since = time.monotonic()
        try:
            outputs = await loop.run_in_executor(self._executor, self._predict, items)
        finally:
            self._busy_since = None
        if len(outputs) != len(items):
            raise RuntimeError(f"predictor returned {len(outputs)} outputs for {len(items)} sets")
        for out in outputs:
            if not (np.all(np.isfinite(out.probabilities)) and np.all(np.isfinite(out.essential))):
                raise FloatingPointError("non-finite model output")
        return outputs

    def _observe(self, jobs: list[_Job], seconds: float) -> None:
        total = sum(j.n for j in jobs)
        slots = len(jobs) * max(j.n for j in jobs)
        self.m.batch_compute.observe(seconds)
        self.m.batch_size.observe(len(jobs))
        self.m.batch_correspondences.observe(total)
        self.m.batch_padding.observe((slots - total) / slots)
        self._costs.append(seconds / slots)
        self.batches += 1

    def _deliver(self, job: _Job, out) -> None:
        job.state = "done"
        if not job.future.done():
            job.future.set_result(out)

    def _fail(self, job: _Job, exc: Exception) -> None:
        log.error("model failed on a set of N = %d: %s: %s", job.n, type(exc).__name__, exc)
        job.state = "done"
        if not job.future.done():
            job.future.set_exception(ModelError(f"{type(exc).__name__}: {exc}"))
