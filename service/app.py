"""FastAPI app (design §4): /filter, /pose, /metrics, /healthz, /readyz, /v1/model.

Threads: the event loop only moves bytes and schedules. Body parsing/validation/normalization runs on a
small prep pool, the network on ONE model thread (via the batcher), robust pose estimation on its own
pool, so geometry never stalls batching and nothing heavy runs on the loop.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np
from fastapi import FastAPI, Header, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from pydantic import ValidationError
from pydantic.json_schema import models_json_schema

from model import geometry
from model.predictor import MatchInput
from service import binary
from service.batcher import DeadlineExceeded, DynamicBatcher, QueueFull, ShuttingDown
from service.metrics import ENDPOINTS, ServiceMetrics
from service.schemas import (
    ErrorResponse,
    FilterRequest,
    FilterResponse,
    MatchSet,
    ModelResponse,
    PoseRequest,
    PoseResponse,
    RansacOptions,
    RequestError,
    pydantic_error,
    to_match_set,
)
from service.settings import Settings, cpu_limit

log = logging.getLogger("corrmamba.service")

MIN_POSE_INPUT = 8  # fewer predicted inliers than this: the estimator sees all correspondences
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


# --------------------------------------------------------------------------- request handling helpers


def _error(status: int, field: str | None, detail: str, headers: dict | None = None) -> JSONResponse:
    return JSONResponse({"detail": detail, "field": field}, status_code=status, headers=headers)


def parse_body(body: bytes, content_type: str, pose: bool,
               max_n: int) -> tuple[MatchSet, RansacOptions | None]:
    """Bytes → validated set in normalized coordinates (+ RANSAC options). Raises RequestError."""
    model = PoseRequest if pose else FilterRequest
    if content_type == binary.MEDIA_TYPE:
        try:
            x, ratios, mutual, meta = binary.decode_request(body, max_n)
        except OverflowError as exc:
            n = exc.args[0]
            raise RequestError("correspondences", f"{n} exceeds the limit of {max_n}", 413) from None
        except binary.BinaryFormatError as exc:
            raise RequestError("body", f"binary {exc}") from None
        try:
            # The metadata obeys the JSON model's rules; placeholders stand in for the arrays.
            req = model.model_validate({**meta, "correspondences": [[0.0] * 4] * 8})
        except ValidationError as exc:
            raise pydantic_error(exc) from None
    else:
        try:
            req = model.model_validate_json(body)
        except ValidationError as exc:
            raise pydantic_error(exc) from None
        x, ratios, mutual = req.correspondences, req.ratios, req.mutual
    ms = to_match_set(x, K1=req.K1, K2=req.K2, image_size1=req.image_size1, image_size2=req.image_size2,
                      ratios=ratios, mutual=mutual, max_correspondences=max_n)
    return ms, (getattr(req, "ransac", None) or RansacOptions()) if pose else None


def filter_doc(out, version: str) -> dict[str, Any]:
    inl = np.asarray(out.inliers, dtype=bool)
    return {
        "probabilities": np.asarray(out.probabilities, dtype=np.float32).tolist(),
        "inliers": inl.tolist(),
        "num_inliers": int(inl.sum()),
        "essential_matrix": np.asarray(out.essential, dtype=np.float64).tolist(),
        "model_version": version,
    }


def estimate_pose(ms: MatchSet, inliers: np.ndarray, opts: RansacOptions, default_method: str,
                  observe: Callable[[str, float], None]) -> dict[str, Any]:
    """Robust pose on the predicted inliers (all correspondences when too few) → the /pose fields."""
    method = opts.method or default_method
    if opts.threshold_normalized is not None:
        thr = opts.threshold_normalized
    else:
        thr = opts.threshold_px / ms.focal if ms.focal else geometry.NORMALIZED_POSE_THRESHOLD
    inliers = np.asarray(inliers, dtype=bool)
    filtered = int(inliers.sum()) >= MIN_POSE_INPUT
    idx = np.flatnonzero(inliers) if filtered else np.arange(len(ms.x))
    t0 = time.perf_counter()
    est = geometry.estimate_relative_pose(ms.x[idx].astype(np.float64), thr, method=method,
                                          confidence=opts.confidence)
    observe(method, time.perf_counter() - t0)
    if est is None:
        return {"pose": None, "pose_error": f"{method} found no pose from {len(idx)} correspondences"}
    full = np.zeros(len(ms.x), dtype=bool)
    full[idx[np.asarray(est.inliers, dtype=bool)]] = True
    return {"pose": {"R": np.asarray(est.R, dtype=np.float64).tolist(),
                     "t": np.asarray(est.t, dtype=np.float64).reshape(3).tolist(),
                     "inliers": full.tolist(), "num_inliers": int(full.sum()), "method": method,
                     "input": "filtered" if filtered else "all"},
            "pose_error": None}


class _MetricsMiddleware:
    """Pure ASGI (no per-request task): request duration by endpoint/status and in-flight requests."""

    def __init__(self, app, metrics: ServiceMetrics) -> None:
        self.app, self.m = app, metrics

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        endpoint = scope["path"] if scope["path"] in ENDPOINTS else "other"
        status = 500
        tracked = endpoint in ("/filter", "/pose")

        async def send_status(message):
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        if tracked:
            self.m.in_flight.inc()
        t0 = time.perf_counter()
        try:
            await self.app(scope, receive, send_status)
        finally:
            elapsed = time.perf_counter() - t0
            self.m.request_duration.labels(endpoint=endpoint, status=str(status)).observe(elapsed)
            if tracked:
                self.m.in_flight.dec()


# --------------------------------------------------------------------------- the app

_BINARY_DOC = (binary.__doc__ or "").strip()
_ERRORS = {
    413: {"model": ErrorResponse, "description": "body or N over the limit"},
    415: {"model": ErrorResponse, "description": "unsupported Content-Type"},
    422: {"model": ErrorResponse, "description": "invalid body; `field` names the failing part"},
    503: {"model": ErrorResponse, "description": "queue full, not ready or shutting down (see Retry-After)"},
    504: {"model": ErrorResponse, "description": "deadline passed while queued"},
}


def _request_body(schema: str) -> dict:
    return {"requestBody": {"required": True, "content": {
        "application/json": {"schema": {"$ref": f"#/components/schemas/{schema}"}},
        binary.MEDIA_TYPE: {"schema": {"type": "string", "format": "binary", "description": _BINARY_DOC}},
    }}}


def create_app(settings: Settings | None = None, predictor=None,
               on_fatal: Callable[[], None] | None = None) -> FastAPI:
    """The service. ``predictor`` (anything with ``predict``/``info``) is loaded from ``settings`` when None;
    ``on_fatal`` is called when loading fails (the server uses it to exit)."""
    s = settings or Settings.from_env()
    metrics = ServiceMetrics()
    state: dict[str, Any] = {"predictor": predictor, "ready": False, "stopping": False, "error": None}

    async def _load(model_pool: ThreadPoolExecutor) -> None:
        loop = asyncio.get_running_loop()

        def work():
            p = state["predictor"]
            if p is None:
                from model.predictor import Predictor

                p = Predictor.load(s.weights, dtype=s.dtype, threshold=s.threshold)
            if hasattr(p, "warmup"):
                p.warmup()
            return p

        try:
            p = await loop.run_in_executor(model_pool, work)
        except Exception as exc:  # surfaced on /healthz and /readyz, and the server exits
            log.exception("model load failed")
            state["error"] = f"{type(exc).__name__}: {exc}"
            if on_fatal is not None:
                on_fatal()
            return
        state["predictor"] = p
        i = p.info
        metrics.set_model_info(i.version, i.scan_impl, i.dtype, i.trained)
        batcher = DynamicBatcher(p.predict, s, metrics, model_pool)
        batcher.start()
        state["batcher"] = batcher
        state["ready"] = True
        log.info("ready: %s %s (%s, scan %s, %d params, %s%s)", i.name, i.version, i.dtype, i.scan_impl,
                 i.params, "trained" if i.trained else "UNTRAINED random weights", f", {i.weights}")

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        threads = configure_threads(s.threads)
        log.info("torch threads: %d", threads)
        model_pool = ThreadPoolExecutor(1, thread_name_prefix="corrmamba-model")
        state["prep"] = ThreadPoolExecutor(2, thread_name_prefix="corrmamba-prep")
        state["pose"] = ThreadPoolExecutor(s.pose_workers, thread_name_prefix="corrmamba-pose")
        load = asyncio.get_running_loop().create_task(_load(model_pool))
        try:
            yield
        finally:
            state["stopping"] = True
            state["ready"] = False
            if not load.done():
                load.cancel()
            if "batcher" in state:
                await state["batcher"].close(s.drain_timeout_s)
            for pool in (state["prep"], state["pose"], model_pool):
                pool.shutdown(wait=False, cancel_futures=True)

    app = FastAPI(
        title="CorrMamba correspondence filter",
        version="1",
        description="Two-view correspondence filtering (CorrMamba, ICCV 2025) with dynamic batching. "
                    "Bodies: JSON or the compact binary form (`application/octet-stream`, see /filter).",
        lifespan=lifespan,
    )
    app.state.settings, app.state.metrics, app.state.service = s, metrics, state
    app.add_middleware(_MetricsMiddleware, metrics=metrics)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError):
        err = exc.errors()[0] if exc.errors() else {}
        loc = ".".join(str(p) for p in err.get("loc", ()) if p not in ("body", "header", "query"))
        metrics.reject("invalid")
        return _error(422, loc or None, f"{loc or 'request'}: {err.get('msg', 'invalid')}")

    async def _read(request: Request) -> bytes:
        limit = s.max_body_bytes
        cl = request.headers.get("content-length")
        if cl is not None and cl.isdigit() and int(cl) > limit:
            raise RequestError("body", f"{cl} bytes exceed the limit of {limit}", 413)
        chunks, size = [], 0
        async for chunk in request.stream():
            size += len(chunk)
            if size > limit:
                raise RequestError("body", f"more than {limit} bytes", 413)
            chunks.append(chunk)
        if size == 0:
            raise RequestError("body", "empty")
        return b"".join(chunks)

    async def _handle(request: Request, pose: bool, deadline_ms: float | None):
        loop = asyncio.get_running_loop()
        retry = {"Retry-After": str(s.retry_after_s)}
        try:
            if state["stopping"]:
                raise ShuttingDown("server is shutting down")
            if not state["ready"]:
                metrics.reject("not_ready")
                return _error(503, None, "model not ready", retry)
            batcher: DynamicBatcher = state["batcher"]
            if batcher.depth[0] >= s.queue_max_requests:  # reject before paying for the parse
                raise QueueFull("queue full")
            body = await _read(request)
            ctype = request.headers.get("content-type", "application/json").split(";")[0].strip().lower()
            if ctype not in ("application/json", binary.MEDIA_TYPE):
                raise RequestError(
                    "content-type", f"{ctype!r} is not application/json or {binary.MEDIA_TYPE}", 415)
            ms, opts = await loop.run_in_executor(
                state["prep"], parse_body, body, ctype, pose, s.max_correspondences)
            metrics.request_correspondences.observe(len(ms.x))
            out = await batcher.submit(MatchInput(ms.x, ms.ratios, ms.mutual), len(ms.x),
                                       (deadline_ms or s.deadline_ms) / 1000.0)
            doc = filter_doc(out, state["predictor"].info.version)
            if pose:
                observe = lambda m, t: metrics.pose_duration.labels(method=m).observe(t)  # noqa: E731
                doc.update(await loop.run_in_executor(
                    state["pose"], estimate_pose, ms, doc["inliers"], opts, s.pose_method, observe))
        except RequestError as exc:
            metrics.reject(exc.reason)
            return _error(exc.status, exc.field, str(exc))
        except QueueFull as exc:
            metrics.reject("queue_full")
            return _error(503, None, str(exc), retry)
        except ShuttingDown as exc:
            metrics.reject("shutting_down")
            return _error(503, None, str(exc), retry)
        except DeadlineExceeded as exc:
            metrics.reject("deadline")
            return _error(504, None, str(exc))
        if "application/octet-stream" in request.headers.get("accept", ""):
            return Response(binary.encode_response(doc), media_type=binary.MEDIA_TYPE)
        # allow_nan=False: a non-finite model output is a server bug, never silently invalid JSON.
        text = json.dumps(doc, allow_nan=False, separators=(",", ":"))
        return Response(text, media_type="application/json")

    deadline_header = Header(None, alias="X-Deadline-Ms", ge=1, le=3_600_000,
                             description="queueing deadline in ms (default: the server's deadline_ms)")

    @app.post("/filter", response_model=FilterResponse, responses=_ERRORS,
              openapi_extra=_request_body("FilterRequest"),
              summary="inlier probabilities, inlier mask and weighted eight-point E")
    async def filter_(request: Request, x_deadline_ms: float | None = deadline_header):
        return await _handle(request, False, x_deadline_ms)

    @app.post("/pose", response_model=PoseResponse, responses=_ERRORS,
              openapi_extra=_request_body("PoseRequest"),
              summary="/filter plus a robust relative pose on the predicted inliers")
    async def pose_(request: Request, x_deadline_ms: float | None = deadline_header):
        return await _handle(request, True, x_deadline_ms)

    @app.get("/metrics", summary="Prometheus metrics")
    async def metrics_() -> Response:
        return Response(metrics.render(), media_type=metrics.content_type)

    @app.get("/healthz", summary="liveness")
    async def healthz():
        if state["error"]:
            return _error(503, None, f"model load failed: {state['error']}")
        return {"status": "ok"}

    @app.get("/readyz", summary="readiness: model loaded and warmed",
             responses={503: {"model": ErrorResponse}})
    async def readyz():
        if state["ready"]:
            return {"status": "ready"}
        why = "loading" if not state["error"] else f"failed: {state['error']}"
        if state["stopping"]:
            why = "shutting down"
        return _error(503, None, why, {"Retry-After": str(s.retry_after_s)})

    @app.get("/v1/model", response_model=ModelResponse, responses={503: {"model": ErrorResponse}},
             summary="the loaded model and the batching settings")
    async def model_():
        p = state["predictor"]
        if p is None or not state["ready"]:
            return _error(503, None, "model not ready", {"Retry-After": str(s.retry_after_s)})
        i = p.info
        return {"name": i.name, "version": i.version, "params": i.params, "scan_impl": i.scan_impl,
                "dtype": i.dtype, "trained": i.trained, "weights": str(i.weights), "threshold": i.threshold,
                "pose_method": s.pose_method,
                "batching": {"max_batch_requests": s.max_batch_requests,
                             "max_batch_correspondences": s.max_batch_correspondences,
                             "solo_correspondences": s.solo_correspondences, "max_delay_ms": s.max_delay_ms},
                "limits": {"max_correspondences": s.max_correspondences, "max_body_bytes": s.max_body_bytes,
                           "queue_max_requests": s.queue_max_requests,
                           "queue_max_correspondences": s.queue_max_correspondences,
                           "deadline_ms": s.deadline_ms}}

    def openapi() -> dict:
        if app.openapi_schema is None:
            from fastapi.openapi.utils import get_openapi

            doc = get_openapi(title=app.title, version=app.version, description=app.description,
                              routes=app.routes)
            _, defs = models_json_schema([(FilterRequest, "validation"), (PoseRequest, "validation")],
                                         ref_template="#/components/schemas/{model}")
            doc.setdefault("components", {}).setdefault("schemas", {}).update(defs.get("$defs", {}))
            app.openapi_schema = doc
        return app.openapi_schema

    app.openapi = openapi
    return app
