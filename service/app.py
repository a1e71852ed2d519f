"""The FastAPI application: /filter, /pose, /metrics, /healthz, /readyz, /v1/model (docs/service.md).

``create_app`` wires the pieces: the typed state (``service.state``), the routers (``service.routers``),
the front door (``service.admission``: request metrics and every refusal), the 422 handler, the event
loop's lag monitor and an OpenAPI document that also lists both body forms.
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

from service.admission import FrontDoor
from service.metrics import ServiceMetrics
from service.routers import inference, ops
from service.routers.inference import error_response
from service.schemas import FilterRequest, PoseRequest
from service.settings import Settings
from service.state import AppState, configure_threads

log = logging.getLogger("corrmamba.service")


LAG_PERIOD_S = 0.01


async def _watch_lag(metrics: ServiceMetrics) -> None:
    """How late the loop runs a timer, all the time: what any callback, a refusal's included, waits."""
    while True:  # perf_counter: uvloop's own clock counts whole milliseconds
        t = time.perf_counter()
        await asyncio.sleep(LAG_PERIOD_S)
        metrics.loop_lag.observe(max(0.0, time.perf_counter() - t - LAG_PERIOD_S))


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
        lag = asyncio.get_running_loop().create_task(_watch_lag(state.metrics))
        try:
            yield
        finally:
            state.begin_drain()
            lag.cancel()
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
    app.add_middleware(FrontDoor, state=state)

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
