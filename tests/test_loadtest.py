"""The load generator's own accounting (service/loadtest.py): a failed request is counted with how it failed."""

from __future__ import annotations

import asyncio
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

from service import loadtest


class _Refusing(BaseHTTPRequestHandler):
    """Empty metrics; every POST refused with 503, as an overloaded server answers."""

    def do_GET(self):  # noqa: N802 (http.server's naming)
        self._answer(200, b"")

    def do_POST(self):  # noqa: N802
        self.rfile.read(int(self.headers.get("content-length", 0)))
        self._answer(503, b'{"detail": "overloaded"}')

    def _answer(self, code: int, body: bytes) -> None:
        self.send_response(code)
        self.send_header("content-length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, *args):
        pass


def test_failures_are_counted_by_status_code():
    server = ThreadingHTTPServer(("127.0.0.1", 0), _Refusing)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        url = f"http://127.0.0.1:{server.server_address[1]}"
        out = asyncio.run(loadtest.run_service_load(url, [b"{}"], {"_path": "/filter"}, clients=2, seconds=0.3,
                                                    warmup_s=0.0, rate=None, seed=0))
    finally:
        server.shutdown()
        server.server_close()
    t = out["totals"]
    assert t["sent"] > 0 and t["ok"] == 0 and t["failed"] == t["sent"]
    assert t["failures"] == {"503": t["sent"]}
    assert out["requests"] == 0 and out["errors"] > 0
