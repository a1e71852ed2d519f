"""The HTTP service under uvicorn (run by `corrmamba serve`, ``model/commands/serve.py``).

SIGTERM, with ONE drain budget of ``drain_timeout_s``: at once ``/readyz`` says "shutting down" and new
requests get 503; uvicorn stops accepting connections and waits for open requests with what is left of the
budget; then the app's shutdown drains the batcher with the rest. Every request's deadline is capped at the
budget, so everything admitted before the signal is answered (or gets its 504) inside it. A clean drain
exits 0.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import time

from model.runtime import passive_omp
from service.settings import Settings, settings_from_args

# Open connections beyond which a request other than /filter, /pose (the admission bound covers those) or a
# probe gets the app's JSON 503 and its connection closed: this many times the admission bound (idle
# keep-alive connections count; a burst of N requests from one client holds up to N). uvicorn's own
# limit_concurrency, a plain-text 503 without Retry-After, is off.
CONNECTIONS_PER_ADMITTED = 4
_UVICORN_PAUSE_S = 0.1  # uvicorn sleeps this long between closing connections and waiting for them
# Idle keep-alive connections close after this long. It must outlast the clients' own idle expiry (httpx
# 5 s, load balancers typically 60 s): a server that closes first races a client that reuses the connection
# at that moment, and the request fails with a disconnect (uvicorn's default is 5 s; once in a 90 s soak,
# 1 request of 2916).
KEEP_ALIVE_S = 75


def _stamping_protocol():
    """uvicorn's httptools protocol, stamping each request's scope with ``corrmamba.received`` (perf_counter):
    the connection's accept for its first request, the first parsed byte for later ones. The front door
    counts deadlines and refusal times from there, not from the later moment the app is called. None
    (uvicorn's choice) without httptools."""
    try:
        from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol
    except ImportError:
        return None

    class StampingProtocol(HttpToolsProtocol):
        def connection_made(self, transport) -> None:
            self._accepted: float | None = time.perf_counter()
            super().connection_made(transport)

        def on_message_begin(self) -> None:
            super().on_message_begin()
            self.scope["corrmamba.received"] = self._accepted or time.perf_counter()
            self._accepted = None

    return StampingProtocol


def build_server(app, settings: Settings, **config):
    """A uvicorn server for ``create_app``'s app that drains within the one budget (see the module doc)."""
    import uvicorn

    state = app.state.service

    class DrainingServer(uvicorn.Server):
        def handle_exit(self, sig: int, frame) -> None:
            state.begin_drain()  # /readyz 503 before uvicorn's drain even starts
            super().handle_exit(sig, frame)

        async def shutdown(self, sockets=None) -> None:
            state.begin_drain()
            self.config.timeout_graceful_shutdown = max(0.0, state.drain_left() - _UVICORN_PAUSE_S)
            await super().shutdown(sockets)

    cfg = uvicorn.Config(
        app, lifespan="on", access_log=False, backlog=4096, timeout_keep_alive=KEEP_ALIVE_S,
        limit_concurrency=None, **({"http": http} if (http := _stamping_protocol()) else {}),
        timeout_graceful_shutdown=max(1, int(round(settings.drain_timeout_s))),  # reset at shutdown
        **{"log_level": settings.log_level, **config})
    server = DrainingServer(cfg)
    state.connections = server.server_state.connections
    state.connection_limit = CONNECTIONS_PER_ADMITTED * settings.queue_max_requests
    return server


def main(args: argparse.Namespace) -> int:
    passive_omp()
    from service.app import create_app

    settings = settings_from_args(args)
    logging.basicConfig(stream=sys.stderr, level=settings.log_level.upper(),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    server = None

    def fatal() -> None:  # model load failed: exit instead of serving a service that can never be ready
        if server is not None:
            server.should_exit = True

    def after_drain(sig: int, frame) -> None:
        # uvicorn re-raises the signal it drained for, into the handler it found: the drain is done, so
        # return and exit 0. Before uvicorn serves, a SIGTERM ends the process as the default would.
        if server is None or not server.started:
            raise SystemExit(128 + sig)

    signal.signal(signal.SIGTERM, after_drain)
    app = create_app(settings, on_fatal=fatal)
    server = build_server(app, settings, host=settings.host, port=settings.port)
    server.run()
    error = app.state.service.error
    if error:
        print(f"corrmamba serve: model load failed: {error}", file=sys.stderr)
        return 1
    return 0
