"""The application state of one service instance: a typed record the routers read through ``deps``.

Lifecycle: ``create_app`` makes it with the settings and metrics; the lifespan opens the thread pools and
loads the model in the background (``load_model``), which then starts the batcher and sets ``ready``;
SIGTERM calls ``begin_drain`` at once (``/readyz`` turns 503, new requests get 503, the drain clock starts);
the lifespan's shutdown then drains the batcher with what is left of the one drain budget and closes the
pools (``close``).

Admission: ``admit``/``release`` (called by ``service.admission.FrontDoor``) count every /filter and /pose
request from before its body is read to its answer (Ray Serve's ``max_ongoing_requests``), so an overload is
refused before any byte is parsed; a request whose deadline the queued and pending work cannot meet is
refused there too.

Threads: the event loop only moves bytes and schedules. Body parsing/validation/normalization runs on a
small prep pool, the network on ONE model thread (via the batcher), robust pose estimation on its own pool,
so geometry never stalls batching and nothing heavy runs on the loop. The model and pose threads may run
``thread_nice`` steps below the event loop (Linux per-thread nice; the threads the model thread starts,
OpenMP's and the extension's team, inherit it).
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
import os
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

from service import binary
from service.admission import Ticket, deadline_ms, header
from service.batcher import DynamicBatcher
from service.metrics import ServiceMetrics
from service.settings import BYTES_PER_CORRESPONDENCE, Settings, cpu_limit

log = logging.getLogger("corrmamba.service")

_threads_lock = threading.Lock()
_threads_configured: int | None = None


def configure_threads(threads: int) -> int:
    """Sets torch's intra-op threads once per process (the CPU limit when ``threads`` is 0)."""
    global _threads_configured
    import cv2
    import torch

    with _threads_lock:
        n = threads or cpu_limit()
        if _threads_configured != n:
            torch.set_num_threads(n)
            with contextlib.suppress(RuntimeError):  # only settable before the first parallel op
                torch.set_num_interop_threads(1)
            cv2.setNumThreads(1)  # OpenCV must not fight the model for the cores
            _threads_configured = n
        return n


def lower_priority(steps: int) -> None:
    """The calling thread (and the threads it starts later) ``steps`` nice steps below where it is. Linux
    nice is per thread; elsewhere, or without permission, nothing changes."""
    if steps <= 0 or not hasattr(os, "setpriority"):
        return
    tid = threading.get_native_id()
    with contextlib.suppress(OSError):
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + steps))


# Body bytes per correspondence before any body of that type was parsed: the binary form's own (x, ratio and
# mutual), and the largest legal JSON row; so the first estimates are low (admission is optimistic).
_DEFAULT_BYTES_PER_CORR = {binary.MEDIA_TYPE: 21.0, "application/json": float(BYTES_PER_CORRESPONDENCE)}
_SIZE_MEMORY = 32


@dataclass(eq=False)
class AppState:
    settings: Settings
    metrics: ServiceMetrics
    predictor: Any = None  # anything with ``predict(sets)``, ``info`` and optionally ``warmup()``
    on_fatal: Callable[[], None] | None = None  # called when loading fails (the server exits)
    batcher: DynamicBatcher | None = None
    ready: bool = False
    stopping: bool = False
    error: str | None = None  # why the model failed to load
    model_pool: ThreadPoolExecutor | None = None
    prep_pool: ThreadPoolExecutor | None = None
    pose_pool: ThreadPoolExecutor | None = None
    ongoing: int = 0  # admitted /filter and /pose requests not yet answered
    pending_correspondences: int = 0  # expected in the admitted requests not queued yet (being read, parsed)
    drain_deadline: float | None = None  # time.monotonic() by which the drain must end
    connections: Any = None  # uvicorn's set of open connections (service.server.build_server), else None
    connection_limit: int = 0

    def __post_init__(self) -> None:
        self._bytes_per_corr: dict[str, list[float]] = {}

    def admit(self, scope: dict, waited_s: float = 0.0) -> Ticket | tuple[str, str]:
        """A ticket, or (reason, detail) of the refusal; decided from the request's headers alone.
        ``waited_s``: how long ago the request arrived (its deadline counts from then)."""
        s = self.settings
        if self.stopping:
            return "shutting_down", "server is shutting down"
        if not self.ready:
            return "not_ready", "model not ready"
        if self.ongoing >= s.queue_max_requests:
            return "queue_full", f"overloaded: {s.queue_max_requests} requests in progress"
        b = self.batcher
        queued = b.depth[1] if b is not None else 0
        pending = self.pending_correspondences
        being_read = f", {pending} more being read" if pending else ""
        ctype = (header(scope, b"content-type") or "application/json").split(";")[0].strip().lower()
        est_n = self.estimate_correspondences(ctype, header(scope, b"content-length"))
        ahead = queued + pending
        # The queue's own bounds, with the sets being read as if queued already (they will be, ahead of this).
        if queued >= s.queue_max_correspondences or (ahead and ahead + est_n > s.queue_max_correspondences):
            return "queue_full", f"queue full ({queued} correspondences{being_read})"
        arrived = asyncio.get_running_loop().time() - waited_s
        budget_s = min((deadline_ms(scope) or s.deadline_ms) / 1000.0, s.deadline_cap_s)
        cost = b.cost_per_correspondence if b is not None else None
        left = budget_s - waited_s
        if ahead and cost is not None and (ahead + est_n) * cost > left:
            return "queue_full", (f"queue full for this deadline: {queued} correspondences queued{being_read}, "
                                  f"~{(ahead + est_n) * cost * 1000:.0f} ms of work at the recent rate, "
                                  f"{left * 1000:.0f} ms left")
        self.ongoing += 1
        self.pending_correspondences += est_n
        return Ticket(arrived, arrived + budget_s, budget_s, ctype, est_n)

    def queued(self, ticket: Ticket) -> None:
        """The request's set is in the batcher's queue now (or never will be): no longer pending work."""
        if ticket.pending:
            ticket.pending = False
            self.pending_correspondences -= ticket.est_n

    def release(self, ticket: Ticket) -> None:
        self.queued(ticket)
        self.ongoing -= 1

    def connections_over(self) -> bool:
        return self.connections is not None and len(self.connections) > self.connection_limit

    def estimate_correspondences(self, ctype: str, content_length: str | None) -> int:
        """Correspondences a body of ``content_length`` bytes holds at the most bytes per correspondence of
        the recent bodies of its type (so the estimate errs low)."""
        if content_length is None or not content_length.isdigit():
            return 0
        seen = self._bytes_per_corr.get(ctype)
        per = max(seen) if seen else _DEFAULT_BYTES_PER_CORR.get(ctype)
        return int(int(content_length) / per) if per else 0

    def learn_size(self, ctype: str, nbytes: int, n: int) -> None:
        if n > 0:
            seen = self._bytes_per_corr.setdefault(ctype, [])
            seen.append(nbytes / n)
            del seen[:-_SIZE_MEMORY]

    def begin_drain(self) -> None:
        """SIGTERM: stop being ready and start the drain clock (safe to call from a signal handler)."""
        if self.drain_deadline is None:
            self.drain_deadline = time.monotonic() + self.settings.drain_timeout_s
        self.stopping = True
        self.ready = False

    def drain_left(self) -> float:
        """Seconds left of the drain budget (the whole timeout when no drain has started)."""
        if self.drain_deadline is None:
            return self.settings.drain_timeout_s
        return max(0.0, self.drain_deadline - time.monotonic())

    def open_pools(self) -> None:
        nice = (self.settings.thread_nice,)
        self.model_pool = ThreadPoolExecutor(1, thread_name_prefix="corrmamba-model",
                                             initializer=lower_priority, initargs=nice)
        self.prep_pool = ThreadPoolExecutor(2, thread_name_prefix="corrmamba-prep")
        self.pose_pool = ThreadPoolExecutor(self.settings.pose_workers, thread_name_prefix="corrmamba-pose",
                                            initializer=lower_priority, initargs=nice)

    async def load_model(self) -> None:
        """Loads (unless given) and warms the predictor on the model thread, then starts the batcher."""
        s = self.settings

        def work():
            p = self.predictor
            if p is None:
                from model.predictor import Predictor

                p = Predictor.load(s.weights, dtype=s.dtype, threshold=s.threshold)
            if hasattr(p, "warmup"):
                p.warmup()
            return p

        try:
            p = await asyncio.get_running_loop().run_in_executor(self.model_pool, work)
        except Exception as exc:  # surfaced on /healthz and /readyz, and the server exits
            log.exception("model load failed")
            self.error = f"{type(exc).__name__}: {exc}"
            if self.on_fatal is not None:
                self.on_fatal()
            return
        self.predictor = p
        # What start-up made (torch, the network, the app: ~200k objects) lives as long as the service: moved
        # out of the collector's reach, so a full collection no longer walks it, the GIL held, in the middle
        # of requests (80-150 ms each time, about once a minute under load). ``close`` gives it back.
        gc.collect()
        gc.freeze()
        i = p.info
        self.metrics.set_model_info(i.version, i.scan_impl, i.dtype, i.trained)
        batcher = DynamicBatcher(p.predict, s, self.metrics, self.model_pool)
        batcher.start()
        self.batcher = batcher
        self.ready = True
        log.info("ready: %s %s (%s, scan %s, %d params, %s%s)", i.name, i.version, i.dtype, i.scan_impl,
                 i.params, "trained" if i.trained else "UNTRAINED random weights", f", {i.weights}")

    async def close(self) -> None:
        self.begin_drain()
        if self.batcher is not None:
            await self.batcher.close(self.drain_left())
        for pool in (self.prep_pool, self.pose_pool, self.model_pool):
            if pool is not None:
                pool.shutdown(wait=False, cancel_futures=True)
        gc.unfreeze()  # what load_model froze may become garbage now (an app made and closed in one process)
