"""The front door (pure ASGI, the app's outermost layer of its own): request metrics, and every refusal.

A /filter or /pose request is admitted or refused here from its headers alone, before its body is read,
FastAPI's routing runs or anything else is awaited: the refusal (503 + Retry-After, JSON with a ``detail``
like every other error) is written in the same event-loop step that saw the headers. An admitted request
gets a ``Ticket`` in its scope: its deadline, counted from its arrival here, and the correspondences its
body is expected to hold, which count as pending work until the set is queued.

Beyond ``connection_limit`` open connections, any other request but a probe is refused the same way and its
connection closed (uvicorn's own limit, a plain-text 503, is off); probes always answer.
"""

from __future__ import annotations

import asyncio
import json
import time
from dataclasses import dataclass

from service.metrics import ENDPOINTS

INFERENCE = ("/filter", "/pose")
PROBES = ("/healthz", "/readyz", "/metrics")
MAX_DEADLINE_MS = 3_600_000  # also the router's validation bound (an int there, as in the OpenAPI document)


@dataclass(eq=False)
class Ticket:
    """One admitted /filter or /pose request."""

    arrived: float  # event-loop clock when its headers reached the app
    deadline: float  # event-loop clock
    budget_s: float
    content_type: str
    est_n: int  # correspondences its body is expected to hold (0 when unknown)
    pending: bool = True  # counted in AppState.pending_correspondences until queued or answered


def header(scope: dict, name: bytes) -> str | None:
    for k, v in scope.get("headers", ()):
        if k == name:
            return v.decode("latin-1")
    return None


def deadline_ms(scope: dict) -> float | None:
    """X-Deadline-Ms when it is a valid one (an invalid one is FastAPI's 422 later), else None."""
    raw = header(scope, b"x-deadline-ms")
    try:
        ms = float(raw) if raw is not None else None
    except ValueError:
        return None
    return ms if ms is not None and 1 <= ms <= MAX_DEADLINE_MS else None


def error_body(detail: str, field: str | None = None) -> bytes:
    return json.dumps({"detail": detail, "field": field}).encode()


async def refuse(send, detail: str, retry_after_s: int, close: bool = False) -> None:
    """A 503 with Retry-After in the app's error shape, written without yielding (uvicorn's send only
    waits when the socket's buffer is full)."""
    body = error_body(detail)
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
               (b"retry-after", str(retry_after_s).encode())]
    if close:
        headers.append((b"connection", b"close"))
    await send({"type": "http.response.start", "status": 503, "headers": headers})
    await send({"type": "http.response.body", "body": body})


class FrontDoor:
    def __init__(self, app, state) -> None:
        self.app, self.state = app, state

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        st, m = self.state, self.state.metrics
        t0 = scope.get("corrmamba.received") or time.perf_counter()  # service.server stamps it
        path = scope["path"]
        endpoint = path if path in ENDPOINTS else "other"
        ticket = None
        refusal: tuple[str, str] | None = None
        close = False
        if path in INFERENCE and scope["method"] == "POST":
            decision = st.admit(scope, time.perf_counter() - t0)
            if isinstance(decision, Ticket):
                ticket = decision
                scope["corrmamba.ticket"] = ticket
            else:
                refusal = decision
        elif path not in PROBES and st.connections_over():
            refusal, close = ("connections", f"overloaded: more than {st.connection_limit} open connections"), True
        if refusal is not None:
            reason, detail = refusal
            m.reject(reason)
            await refuse(send, detail, st.settings.retry_after_s, close)
            elapsed = time.perf_counter() - t0
            m.refusal.labels(stage="arrival").observe(elapsed)
            m.request_duration.labels(endpoint=endpoint, status="503").observe(elapsed)
            return None
        status = 500
        loop = asyncio.get_running_loop()

        async def send_watched(message):
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)
            if message["type"] == "http.response.body" and not message.get("more_body", False):
                if status == 503:
                    m.refusal.labels(stage="body").observe(time.perf_counter() - t0)
                if ticket is not None and (late := loop.time() - ticket.deadline) > 0:
                    m.deadline_lateness.observe(late)

        if ticket is not None:
            m.in_flight.inc()
        try:
            await self.app(scope, receive, send_watched)
        finally:
            m.request_duration.labels(endpoint=endpoint, status=str(status)).observe(time.perf_counter() - t0)
            if ticket is not None:
                m.in_flight.dec()
                st.release(ticket)
