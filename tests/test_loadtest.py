"""The load generator's own accounting (service/loadtest.py): a failed request is counted with how it failed,
and the burst's checks catch each way an answer breaks the overload contract."""

from __future__ import annotations

import asyncio
import json
import math
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np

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


async def _misbehaving(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, kinds: list[str]) -> None:
    """A server whose n-th POST gets the n-th behaviour of a cycle: each way an answer can break the burst's
    contract, beside the right ones."""
    head = await reader.readuntil(b"\r\n\r\n")
    if head.startswith(b"GET"):  # the burst's /metrics scrapes
        writer.write(b"HTTP/1.1 200 OK\r\ncontent-length: 0\r\nconnection: close\r\n\r\n")
    else:
        length = next(int(line.split(b":")[1]) for line in head.split(b"\r\n") if line.startswith(b"content-length"))
        n = len(json.loads(await reader.readexactly(length))["correspondences"])
        kind = kinds.pop(0)
        kinds.append(kind)

        def answer(status: str, body: bytes, extra: str = "") -> None:
            writer.write(f"HTTP/1.1 {status}\r\ncontent-length: {len(body)}\r\n{extra}\r\n".encode() + body)

        if kind == "polite":
            answer("503 Service Unavailable", b'{"detail": "queue full"}', "retry-after: 1\r\n")
        elif kind == "plain":  # uvicorn's own limit: text, no Retry-After
            answer("503 Service Unavailable", b"Service Unavailable")
        elif kind == "right":
            answer("200 OK", json.dumps({"probabilities": [0.5] * n}).encode())
        elif kind == "crossed":
            answer("200 OK", json.dumps({"probabilities": [0.5] * (n + 1)}).encode())
        elif kind == "late":
            await asyncio.sleep(0.5)  # the deadline is 0.2 s
            answer("504 Gateway Timeout", b'{"detail": "deadline of 200 ms passed"}')
        # "silent": the connection closes with no answer
    await writer.drain()
    writer.close()


def test_burst_accounting_catches_every_broken_answer():
    kinds = ["polite", "plain", "right", "crossed", "late", "silent"]
    sets = [np.zeros((16, 4), np.float32)]

    async def go() -> dict:
        server = await asyncio.start_server(lambda r, w: _misbehaving(r, w, kinds), "127.0.0.1", 0)
        async with server:
            url = f"http://127.0.0.1:{server.sockets[0].getsockname()[1]}"
            return await loadtest.run_burst(url, sets, 12, 0.2, 200.0, 1.0, 200.0, json_body=True, give_up_s=1.0)

    c = asyncio.run(go())["client"]
    assert c["sent"] == 12 and c["statuses"] == {"503": 4, "200": 4, "504": 2, "ConnectionError": 2}, c
    assert c["refusals_json_share"] == 0.5 and c["refusals_retry_after_share"] == 0.5
    assert c["errors_json_share"] == round(4 / 6, 4)
    assert c["crossed"] == 2 and c["lost"] == 2
    assert c["deadline_overruns"] == 4  # the two late ones and the two lost
    assert 300 <= c["max_late_ms"] < 1000


def test_hist_summary_reads_cumulative_buckets():
    # 10 observations: 5 in (0, 1 ms], 4 in (1, 10 ms], 1 in (10, 100 ms].
    s = loadtest.hist_summary([(0.001, 5.0), (0.01, 9.0), (0.1, 10.0), (math.inf, 10.0)])
    assert s == {"count": 10, "p50_ms": 1.0, "p95_ms": 55.0, "max_ms": 100.0}
    assert loadtest.hist_summary([(0.001, 0.0), (math.inf, 0.0)])["count"] == 0
