"""The HTTP service under uvicorn (run by `corrmamba serve`, ``model/commands/serve.py``).

SIGTERM: uvicorn stops accepting connections and waits (up to ``--drain-timeout-s``) for open requests;
then the app's shutdown drains the batcher, so every admitted request is answered.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys

from service.settings import settings_from_args


def passive_omp() -> None:
    """OpenMP threads that spin at barriers collapse when anything else wants their core (the event loop,
    pose threads, a neighbour): measured 3.1 s instead of 62 ms per N = 128 forward on 2 busy cores.
    Sleeping waiters avoid that; must be set before torch loads libgomp."""
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def main(args: argparse.Namespace) -> int:
    passive_omp()
    import uvicorn

    from service.app import create_app

    settings = settings_from_args(args)
    logging.basicConfig(stream=sys.stderr, level=settings.log_level.upper(),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    server: uvicorn.Server | None = None

    def fatal() -> None:  # model load failed: exit instead of serving a service that can never be ready
        if server is not None:
            server.should_exit = True

    app = create_app(settings, on_fatal=fatal)
    config = uvicorn.Config(
        app, host=settings.host, port=settings.port, log_level=settings.log_level, lifespan="on",
        timeout_graceful_shutdown=max(1, int(round(settings.drain_timeout_s))), access_log=False,
        backlog=4096,
    )
    server = uvicorn.Server(config)
    server.run()
    error = app.state.service.error
    if error:
        print(f"corrmamba serve: model load failed: {error}", file=sys.stderr)
        return 1
    return 0
