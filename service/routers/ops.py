"""Operations endpoints: Prometheus metrics, liveness, readiness and the loaded model."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import Response

from service.deps import State
from service.routers.inference import error_response
from service.schemas import ErrorResponse, ModelResponse

router = APIRouter()


@router.get("/metrics", summary="Prometheus metrics")
async def metrics_(state: State) -> Response:
    return Response(state.metrics.render(), media_type=state.metrics.content_type)


@router.get("/healthz", summary="liveness: model loaded (or loading), batcher running, model thread moving",
            responses={503: {"model": ErrorResponse}})
async def healthz(state: State):
    if state.error:
        return error_response(503, None, f"model load failed: {state.error}")
    b = state.batcher
    if b is not None and not state.stopping:
        if not b.alive:
            return error_response(503, None, "batcher stopped")
        busy = b.running_for
        if busy is not None and busy > state.settings.stuck_batch_s:
            return error_response(503, None, f"model thread stuck: one batch running for {busy:.0f} s")
    return {"status": "ok"}


@router.get("/readyz", summary="readiness: model loaded and warmed",
            responses={503: {"model": ErrorResponse}})
async def readyz(state: State):
    if state.ready:
        return {"status": "ready"}
    why = "loading" if not state.error else f"failed: {state.error}"
    if state.stopping:
        why = "shutting down"
    return error_response(503, None, why, {"Retry-After": str(state.settings.retry_after_s)})


@router.get("/v1/model", response_model=ModelResponse, responses={503: {"model": ErrorResponse}},
            summary="the loaded model and the batching settings")
async def model_(state: State):
    p, s = state.predictor, state.settings
    if p is None or not state.ready:
        return error_response(503, None, "model not ready", {"Retry-After": str(s.retry_after_s)})
    i = p.info
    return {"name": i.name, "version": i.version, "params": i.params, "scan_impl": i.scan_impl,
            "dtype": i.dtype, "cpu_class": i.cpu_class, "cpu_isa": i.cpu_isa, "gemms": i.gemms,
            "trained": i.trained, "weights": str(i.weights), "sha256": i.sha256,
            "threshold": i.threshold, "pose_method": s.pose_method, "pose_rule": i.pose_rule,
            "batching": {"max_batch_requests": s.max_batch_requests,
                         "max_batch_correspondences": s.max_batch_correspondences,
                         "solo_correspondences": s.solo_correspondences, "max_delay_ms": s.max_delay_ms},
            "limits": {"max_correspondences": s.max_correspondences, "max_body_bytes": s.max_body_bytes,
                       "queue_max_requests": s.queue_max_requests,
                       "queue_max_correspondences": s.queue_max_correspondences,
                       "deadline_ms": s.deadline_ms}}
