"""The FastAPI application: /filter, /pose, /metrics, /healthz, /readyz, /v1/model (docs/service.md).

``create_app`` wires the pieces: the typed state (``service.state``), the routers (``service.routers``),
request metrics middleware, the 422 handler and an OpenAPI document that also lists both body forms.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Callable

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from pydantic.json_schema import models_json_schema

from service.metrics import ENDPOINTS, ServiceMetrics
from service.routers import inference, ops
from service.routers.inference import error_response
from service.schemas import FilterRequest, PoseRequest
from service.settings import Settings
from service.state import AppState, configure_threads

log = logging.getLogger("corrmamba.service")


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


def create_app(settings: Settings | None = None, predictor=None,
               on_fatal: Callable[[], None] | None = None) -> FastAPI:
    """The service. ``predictor`` (anything with ``predict``/``info``) is loaded from ``settings`` when None;
    ``on_fatal`` is called when loading fails (the server uses it to exit)."""
    state = AppState(settings or Settings.from_env(), ServiceMetrics(), predictor, on_fatal)

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        log.info("torch threads: %d", configure_threads(state.settings.threads))
        state.open_pools()
        load = asyncio.get_running_loop().create_task(state.load_model())
        try:
            yield
        finally:
            state.begin_drain()
            if not load.done():
                load.cancel()
            await state.close()

    app = FastAPI(
        title="CorrMamba correspondence filter",
        version="1",
        description="Two-view correspondence filtering (CorrMamba, ICCV 2025) with dynamic batching. "
                    "Bodies: JSON or the compact binary form (`application/octet-stream`, see /filter).",
        lifespan=lifespan,
    )
    app.state.service = state
    app.add_middleware(_MetricsMiddleware, metrics=state.metrics)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError):
        err = exc.errors()[0] if exc.errors() else {}
        loc = ".".join(str(p) for p in err.get("loc", ()) if p not in ("body", "header", "query"))
        state.metrics.reject("invalid")
        return error_response(422, loc or None, f"{loc or 'request'}: {err.get('msg', 'invalid')}")

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception):  # every error is JSON with a detail
        log.error("unhandled %s on %s", type(exc).__name__, request.url.path, exc_info=exc)
        state.metrics.errors.labels(cause="internal").inc()
        return error_response(500, None, f"internal error: {type(exc).__name__}")

    app.include_router(inference.router)
    app.include_router(ops.router)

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
