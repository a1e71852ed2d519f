"""/filter and /pose: read and validate the body, batch it through the model, then (for /pose) the one
filter → pose rule of ``model.pipeline`` on the pose pool."""

from __future__ import annotations

import asyncio
import json
import time
from typing import Any

import numpy as np
from fastapi import APIRouter, Header, Request
from fastapi.responses import JSONResponse, Response
from pydantic import ValidationError

from model import geometry
from model.pipeline import filter_then_pose, pose_document
from model.predictor import MatchInput
from service import binary
from service.batcher import DeadlineExceeded, QueueFull, ShuttingDown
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
    pydantic_error,
    to_match_set,
)
from service.state import AppState

router = APIRouter()

_BINARY_DOC = (binary.__doc__ or "").strip()
_ERRORS = {
    413: {"model": ErrorResponse, "description": "body or N over the limit"},
    415: {"model": ErrorResponse, "description": "unsupported Content-Type"},
    422: {"model": ErrorResponse, "description": "invalid body; `field` names the failing part"},
    503: {"model": ErrorResponse, "description": "queue full, not ready or shutting down (see Retry-After)"},
    504: {"model": ErrorResponse, "description": "deadline passed while queued"},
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


def estimate_pose(state: AppState, ms: MatchSet, inliers: np.ndarray, opts: RansacOptions) -> dict[str, Any]:
    """The /pose fields: ``model.pipeline.filter_then_pose`` on the predicted inliers, timed per method."""
    method = opts.method or state.settings.pose_method
    if opts.threshold_normalized is not None:
        thr = opts.threshold_normalized
    else:
        thr = opts.threshold_px / ms.focal if ms.focal else geometry.NORMALIZED_POSE_THRESHOLD
    t0 = time.perf_counter()
    result = filter_then_pose(ms.x, np.asarray(inliers, dtype=bool), method=method, threshold=thr,
                              confidence=opts.confidence)
    state.metrics.pose_duration.labels(method=method).observe(time.perf_counter() - t0)
    return pose_document(result)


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


async def handle(state: AppState, request: Request, pose: bool, deadline_ms: float | None) -> Response:
    s, metrics = state.settings, state.metrics
    loop = asyncio.get_running_loop()
    retry = {"Retry-After": str(s.retry_after_s)}
    try:
        if state.stopping:
            raise ShuttingDown("server is shutting down")
        if not state.ready:
            metrics.reject("not_ready")
            return error_response(503, None, "model not ready", retry)
        batcher = state.batcher
        if batcher.depth[0] >= s.queue_max_requests:  # reject before paying for the parse
            raise QueueFull("queue full")
        body = await _read(request, s.max_body_bytes)
        ctype = request.headers.get("content-type", "application/json").split(";")[0].strip().lower()
        if ctype not in ("application/json", binary.MEDIA_TYPE):
            raise RequestError(
                "content-type", f"{ctype!r} is not application/json or {binary.MEDIA_TYPE}", 415)
        ms, opts = await loop.run_in_executor(state.prep_pool, parse_body, body, ctype, pose,
                                              s.max_correspondences)
        metrics.request_correspondences.observe(len(ms.x))
        out = await batcher.submit(MatchInput(ms.x, ms.ratios, ms.mutual), len(ms.x),
                                   (deadline_ms or s.deadline_ms) / 1000.0)
        doc = filter_doc(out, state.predictor.info.version)
        if pose:
            doc.update(await loop.run_in_executor(state.pose_pool, estimate_pose, state, ms, out.inliers, opts))
    except RequestError as exc:
        metrics.reject(exc.reason)
        return error_response(exc.status, exc.field, str(exc))
    except QueueFull as exc:
        metrics.reject("queue_full")
        return error_response(503, None, str(exc), retry)
    except ShuttingDown as exc:
        metrics.reject("shutting_down")
        return error_response(503, None, str(exc), retry)
    except DeadlineExceeded as exc:
        metrics.reject("deadline")
        return error_response(504, None, str(exc))
    if "application/octet-stream" in request.headers.get("accept", ""):
        return Response(binary.encode_response(doc), media_type=binary.MEDIA_TYPE)
    # allow_nan=False: a non-finite model output is a server bug, never silently invalid JSON.
    text = json.dumps(doc, allow_nan=False, separators=(",", ":"))
    return Response(text, media_type="application/json")


_deadline_header = Header(None, alias="X-Deadline-Ms", ge=1, le=3_600_000,
                          description="queueing deadline in ms (default: the server's deadline_ms)")


@router.post("/filter", response_model=FilterResponse, responses=_ERRORS,
             openapi_extra=_request_body("FilterRequest"),
             summary="inlier probabilities, inlier mask and weighted eight-point E")
async def filter_(request: Request, state: State, x_deadline_ms: float | None = _deadline_header):
    return await handle(state, request, False, x_deadline_ms)


@router.post("/pose", response_model=PoseResponse, responses=_ERRORS,
             openapi_extra=_request_body("PoseRequest"),
             summary="/filter plus a robust relative pose on the predicted inliers")
async def pose_(request: Request, state: State, x_deadline_ms: float | None = _deadline_header):
    return await handle(state, request, True, x_deadline_ms)
