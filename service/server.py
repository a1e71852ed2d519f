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

from model.runtime import passive_omp
from service.settings import Settings, settings_from_args

# Connections and tasks beyond the admission bound that uvicorn still accepts, so /healthz, /readyz and
# /metrics keep answering while /filter and /pose are refused with the app's own 503.
PROBE_HEADROOM = 64
_UVICORN_PAUSE_S = 0.1  # uvicorn sleeps this long between closing connections and waiting for them
# Idle keep-alive connections close after this long. It must outlast the clients' own idle expiry (httpx
# 5 s, load balancers typically 60 s): a server that closes first races a client that reuses the connection
# at that moment, and the request fails with a disconnect (uvicorn's default is 5 s; once in a 90 s soak,
# 1 request of 2916).
KEEP_ALIVE_S = 75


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
        limit_concurrency=settings.queue_max_requests + PROBE_HEADROOM,
        timeout_graceful_shutdown=max(1, int(round(settings.drain_timeout_s))),  # reset at shutdown
        **{"log_level": settings.log_level, **config})
    return DrainingServer(cfg)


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
