"""/filter and /pose: read and validate the body, batch it through the model, then (for /pose) the one
filter → pose rule of ``model.pipeline`` on the pose pool."""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import time
from typing import Any

import numpy as np
from fastapi import APIRouter, Header, Request
from fastapi.responses import JSONResponse, Response
from pydantic import ValidationError
from starlette.requests import ClientDisconnect

from model import geometry
from model.pipeline import pose_after_filter, pose_method_for
from model.predictor import MatchInput
from service import binary
from service.admission import MAX_DEADLINE_MS, Ticket
from service.batcher import BatcherStopped, DeadlineExceeded, ModelError, QueueFull, ShuttingDown
from service.deps import State
from service.schemas import (
    ErrorResponse,
    FilterRequest,
    FilterResponse,
    MatchSet,
    PoseRequest,
    PoseResponse,
    RansacOptions,
    RequestError,
    filter_document,
    pose_document,
    pydantic_error,
    to_match_set,
)
from service.state import AppState

router = APIRouter()
log = logging.getLogger("corrmamba.service")
CLIENT_CLOSED = 499  # nginx's "client closed request": recorded, never sent, not a server error

_BINARY_DOC = (binary.__doc__ or "").strip()
_ERRORS = {
    413: {"model": ErrorResponse, "description": "body or N over the limit"},
    415: {"model": ErrorResponse, "description": "unsupported Content-Type"},
    422: {"model": ErrorResponse, "description": "invalid body; `field` names the failing part"},
    500: {"model": ErrorResponse, "description": "the model failed on this set (its batch-mates are unaffected)"},
    503: {"model": ErrorResponse, "description": "overloaded, not ready or shutting down (see Retry-After)"},
    504: {"model": ErrorResponse, "description": "the request's deadline passed"},
}


def error_response(status: int, field: str | None, detail: str, headers: dict | None = None) -> JSONResponse:
    return JSONResponse({"detail": detail, "field": field}, status_code=status, headers=headers)


def _request_body(schema: str) -> dict:
    return {"requestBody": {"required": True, "content": {
        "application/json": {"schema": {"$ref": f"#/components/schemas/{schema}"}},
        binary.MEDIA_TYPE: {"schema": {"type": "string", "format": "binary", "description": _BINARY_DOC}},
    }}}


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
        # Rows are counted before parsing: an over-long set must never be materialized as Python lists.
        # A legal body has one '[' per row plus at most 16 (the list, K1, K2, image sizes, ratios, mutual).
        if body.count(b"[") > max_n + 16:
            raise RequestError("correspondences", f"more than {max_n} rows (the limit)", 413)
        try:
            req = model.model_validate_json(body)
        except ValidationError as exc:
            raise pydantic_error(exc) from None
        x, ratios, mutual = req.correspondences, req.ratios, req.mutual
    ms = to_match_set(x, K1=req.K1, K2=req.K2, image_size1=req.image_size1, image_size2=req.image_size2,
                      ratios=ratios, mutual=mutual, max_correspondences=max_n)
    return ms, (getattr(req, "ransac", None) or RansacOptions()) if pose else None


def estimate_pose(state: AppState, ms: MatchSet, inliers: np.ndarray, opts: RansacOptions) -> dict[str, Any]:
    """The /pose fields: ``model.pipeline.pose_after_filter`` on the predicted inliers under the request's
    rule (default: the model card's), timed per method."""
    method = opts.method or state.settings.pose_method
    rule = opts.rule or state.predictor.info.pose_rule
    if opts.threshold_normalized is not None:
        thr = opts.threshold_normalized
    else:
        thr = opts.threshold_px / ms.focal if ms.focal else geometry.NORMALIZED_POSE_THRESHOLD
    method = pose_method_for(method, ms.focal_known)  # image sizes only: the focal length with the pose
    t0 = time.perf_counter()
    result = pose_after_filter(ms.x, np.asarray(inliers, dtype=bool), ms.ratios, ms.mutual, rule=rule,
                               method=method, threshold=thr, confidence=opts.confidence,
                               focal_known=ms.focal_known)
    state.metrics.pose_duration.labels(method=method).observe(time.perf_counter() - t0)
    return pose_document(result, ms.focal)


async def _read(request: Request, limit: int) -> bytes:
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


async def _client_gone(request: Request) -> None:
    """Returns when the client disconnects (after the body was read, ASGI's receive() blocks until then)."""
    while True:
        if (await request.receive())["type"] == "http.disconnect":
            return


class ClientClosed(Exception):
    pass


def render(doc: dict[str, Any], binary_answer: bool) -> Response:
    """The response bytes (on the prep pool: a large answer's text must not hold the event loop)."""
    if binary_answer:
        return Response(binary.encode_response(doc), media_type=binary.MEDIA_TYPE)
    # allow_nan=False: a non-finite model output is a server bug, never silently invalid JSON.
    return Response(json.dumps(doc, allow_nan=False, separators=(",", ":")), media_type="application/json")


def server_timing(timing: dict) -> str:
    """The Server-Timing header of an answer: ``queue`` (admission to its batch's start) and ``model`` (its
    batch's model time, ms), with the batch's padded correspondences as the model entry's description."""
    return (f'queue;dur={timing["queue_s"] * 1000:.3f}, '
            f'model;dur={timing["model_s"] * 1000:.3f};desc="{timing["slots"]}"')


def _answer(state: AppState, ms: MatchSet, out, pose: bool, opts, binary_answer: bool) -> Response:
    doc = filter_document(out, state.predictor.info.version)
    if pose:
        doc.update(estimate_pose(state, ms, out.inliers, opts))
    return render(doc, binary_answer)


async def _serve(state: AppState, request: Request, ticket: Ticket, pose: bool) -> Response:
    """Read → parse (prep pool) → batcher → answer (pose pool for /pose, else prep pool)."""
    s, loop = state.settings, asyncio.get_running_loop()
    try:
        body = await _read(request, s.body_limit)
    except ClientDisconnect:
        raise ClientClosed from None
    ctype = ticket.content_type
    if ctype not in ("application/json", binary.MEDIA_TYPE):
        raise RequestError("content-type", f"{ctype!r} is not application/json or {binary.MEDIA_TYPE}", 415)
    binary_answer = binary.MEDIA_TYPE in request.headers.get("accept", "")

    async def work() -> Response:
        ms, opts = await loop.run_in_executor(state.prep_pool, parse_body, body, ctype, pose,
                                              s.max_correspondences)
        n = len(ms.x)
        state.metrics.request_correspondences.observe(n)
        state.learn_size(ctype, len(body), n)
        state.queued(ticket)
        timing: dict = {}
        out = await state.batcher.submit(MatchInput(ms.x, ms.ratios, ms.mutual), n, ticket.deadline, timing)
        pool = state.pose_pool if pose else state.prep_pool
        response = await loop.run_in_executor(pool, _answer, state, ms, out, pose, opts, binary_answer)
        response.headers["server-timing"] = server_timing(timing)
        return response

    task = asyncio.ensure_future(work())
    gone = asyncio.ensure_future(_client_gone(request))
    try:
        await asyncio.wait({task, gone}, return_when=asyncio.FIRST_COMPLETED)
        if not task.done():  # the client left
            raise ClientClosed
        return task.result()
    finally:
        # Client gone or deadline passed: cancelling the work drops its queued set (the batcher skips it).
        for t in (task, gone):
            t.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await asyncio.gather(task, gone, return_exceptions=True)


async def handle(state: AppState, request: Request, pose: bool) -> Response:
    """An admitted request (``service.admission.FrontDoor`` refused the others from their headers) under one
    deadline, counted from its arrival; every outcome is a JSON error with a ``detail`` or the answer."""
    s, metrics = state.settings, state.metrics
    ticket: Ticket = request.scope["corrmamba.ticket"]
    retry = {"Retry-After": str(s.retry_after_s)}
    try:
        async with asyncio.timeout_at(ticket.deadline):
            return await _serve(state, request, ticket, pose)
    except RequestError as exc:
        metrics.reject(exc.reason)
        return error_response(exc.status, exc.field, str(exc))
    except QueueFull as exc:
        metrics.reject("queue_full")
        return error_response(503, None, str(exc), retry)
    except ShuttingDown as exc:
        metrics.reject("shutting_down")
        return error_response(503, None, str(exc), retry)
    except (TimeoutError, DeadlineExceeded):
        metrics.reject("deadline")
        return error_response(504, None, f"deadline of {ticket.budget_s * 1000:.0f} ms passed")
    except ClientClosed:
        metrics.reject("client_closed")
        return Response(status_code=CLIENT_CLOSED)  # never delivered; the status is for the metrics
    except ModelError as exc:
        metrics.errors.labels(cause="model").inc()
        return error_response(500, None, f"model failed on this set: {exc}")
    except BatcherStopped as exc:
        metrics.errors.labels(cause="internal").inc()
        return error_response(503, None, str(exc), retry)
    except Exception as exc:  # a bug: still one JSON answer for this request only
        log.exception("request failed")
        metrics.errors.labels(cause="internal").inc()
        return error_response(500, None, f"internal error: {type(exc).__name__}")


# Validated here (422 when out of range); the front door read it already, to count the deadline from arrival.
_deadline_header = Header(None, alias="X-Deadline-Ms", ge=1, le=MAX_DEADLINE_MS,
                          description="deadline of the whole request in ms from its arrival (default: the "
                                      "server's deadline_ms)")


@router.post("/filter", response_model=FilterResponse, responses=_ERRORS,
             openapi_extra=_request_body("FilterRequest"),
             summary="inlier probabilities, inlier mask and weighted eight-point E")
async def filter_(request: Request, state: State, x_deadline_ms: float | None = _deadline_header):
    return await handle(state, request, False)


@router.post("/pose", response_model=PoseResponse, responses=_ERRORS,
             openapi_extra=_request_body("PoseRequest"),
             summary="/filter plus a robust relative pose on the predicted inliers")
async def pose_(request: Request, state: State, x_deadline_ms: float | None = _deadline_header):
    return await handle(state, request, True)
