"""The application state of one service instance: a typed record the routers read through ``deps``.

Lifecycle: ``create_app`` makes it with the settings and metrics; the lifespan opens the thread pools and
loads the model in the background (``load_model``), which then starts the batcher and sets ``ready``;
SIGTERM calls ``begin_drain`` at once (``/readyz`` turns 503, new requests get 503, the drain clock starts);
the lifespan's shutdown then drains the batcher with what is left of the one drain budget and closes the
pools (``close``).

Admission: ``admit``/``release`` count every /filter and /pose request from before its body is read to its
answer (Ray Serve's ``max_ongoing_requests``), so an overload is refused before any byte is parsed.

Threads: the event loop only moves bytes and schedules. Body parsing/validation/normalization runs on a
small prep pool, the network on ONE model thread (via the batcher), robust pose estimation on its own pool,
so geometry never stalls batching and nothing heavy runs on the loop.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

from service.batcher import DynamicBatcher
from service.metrics import ServiceMetrics
from service.settings import Settings, cpu_limit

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
    drain_deadline: float | None = None  # time.monotonic() by which the drain must end

    def admit(self) -> bool:
        if self.ongoing >= self.settings.queue_max_requests:
            return False
        self.ongoing += 1
        return True

    def release(self) -> None:
        self.ongoing -= 1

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
        self.model_pool = ThreadPoolExecutor(1, thread_name_prefix="corrmamba-model")
        self.prep_pool = ThreadPoolExecutor(2, thread_name_prefix="corrmamba-prep")
        self.pose_pool = ThreadPoolExecutor(self.settings.pose_workers, thread_name_prefix="corrmamba-pose")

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
