"""One client can never hurt another: poisoned sets, malformed bodies, overload, deadlines, clients that leave,
big bodies, client aborts, batch-mate independence, draining, liveness and fault injection (docs/service.md,
"Reliability"). The model is held on a gate where a test needs requests queued; nothing relies on sleeps."""

from __future__ import annotations

import asyncio
import json
import signal
import socket
import threading
import time

import httpx
import numpy as np
import pytest
from test_service import GOOD, LiveServer, Recorder, metric, wait_ready

from model import geometry
from model.predictor import MatchInput
from service import binary
from service.app import create_app
from service.server import build_server
from service.settings import BYTES_PER_CORRESPONDENCE, Settings

from conftest import K1, K2
from conftest import pixel_scene as scene

POISON = 0.123456  # a first coordinate that makes the fault-injecting predictor fail


class Gated(Recorder):
    """The recorder, where sets whose first coordinate is POISON make the call raise (as a NaN-producing input
    would) and ``fail_next`` injects transient faults into calls of more than one set."""

    def __init__(self, p, hold: bool = False) -> None:
        super().__init__(p, hold)
        self.fail_next = 0

    def predict(self, sets):
        self.wait_open()
        if self.fail_next > 0 and len(sets) > 1:
            self.fail_next -= 1
            raise RuntimeError("injected transient fault")
        self.batches.append([len(s) for s in sets])
        if any(float(s.x[0, 0]) == np.float32(POISON) for s in sets):
            raise FloatingPointError("injected: NaN after normalization")
        return self.p.predict(sets)


class Server(LiveServer):
    """The service's own uvicorn server (service.server.build_server) on 127.0.0.1 in a thread."""

    def __init__(self, settings: Settings, predictor) -> None:
        app = create_app(settings, predictor=predictor)
        super().__init__(app, build_server(app, settings, log_level="warning"))
        self.rec = predictor
        self.state = app.state.service

    def metrics(self) -> str:
        return httpx.get(self.url + "/metrics", timeout=10).text

    def wait_for(self, what: str, cond, timeout: float = 30.0) -> None:
        t_end = time.monotonic() + timeout
        while not cond():
            if time.monotonic() > t_end:
                raise TimeoutError(what)
            time.sleep(0.01)

    def queued(self) -> float:
        return metric(self.metrics(), "corrmamba_queue_depth_requests")

    def raw(self, head: bytes, body: bytes = b"") -> socket.socket:
        s = socket.create_connection(("127.0.0.1", self.port), timeout=30)
        s.sendall(head + body)
        return s


def _norm(n: int, seed: int) -> np.ndarray:
    return geometry.normalize_correspondences(scene(n, seed), K1, K2).astype(np.float32)


def _head(path: str, length: int, ctype: str = "application/json", extra: str = "") -> bytes:
    return (f"POST {path} HTTP/1.1\r\nhost: x\r\ncontent-type: {ctype}\r\ncontent-length: {length}\r\n"
            f"{extra}\r\n").encode()


def _status(sock: socket.socket) -> tuple[int, bytes]:
    data = b""
    while b"\r\n\r\n" not in data:
        chunk = sock.recv(65536)
        if not chunk:
            break
        data += chunk
    head, _, rest = data.partition(b"\r\n\r\n")
    return int(head.split()[1]), rest


async def _post_all(url: str, docs: list[dict], headers: dict | None = None) -> list[httpx.Response]:
    limits = httpx.Limits(max_connections=len(docs) + 4)
    async with httpx.AsyncClient(timeout=120, limits=limits) as c:
        return await asyncio.gather(*(c.post(url + "/filter", json=d, headers=headers) for d in docs))


@pytest.fixture(scope="module")
def gated(predictor):
    rec = Gated(predictor)
    s = Settings(max_delay_ms=5.0, deadline_ms=120000, drain_timeout_s=120, queue_max_requests=64)
    with Server(s, rec) as srv:
        yield srv


def _hold_model(srv: Server) -> threading.Thread:
    """Closes the gate and parks one request on the model thread, so what follows queues behind it."""
    srv.rec.open.clear()
    srv.rec.entered.clear()
    t = threading.Thread(target=httpx.post, args=(srv.url + "/filter",),
                         kwargs={"json": {"correspondences": _norm(12, 99).tolist()}, "timeout": 120})
    t.start()
    srv.rec.entered.wait(30)
    return t


# --------------------------------------------------------------------------- 1: a poisoned batch


@pytest.mark.parametrize("body", ["json", "binary"])
def test_overflowing_intrinsics_are_rejected_naming_k(gated, body):
    bad_k = [[1e-3, 1e305, 0], [0, 1e-3, 0], [0, 0, 1]]
    pix = scene(16, 1)
    if body == "json":
        r = httpx.post(gated.url + "/filter", json={"correspondences": pix.tolist(), "K1": bad_k,
                                                    "K2": K2.tolist()}, timeout=30)
    else:
        r = httpx.post(gated.url + "/filter", content=binary.encode_request(pix, K1=bad_k, K2=K2),
                       headers={"content-type": binary.MEDIA_TYPE, "accept": binary.MEDIA_TYPE}, timeout=30)
    assert r.status_code == 422 and r.json()["field"] == "K1", r.text
    # Finite but ill-conditioned: K⁻¹·pixel would be noise.
    k_cond = [[1e6, 0, 0], [0, 1e-7, 0], [0, 0, 1]]
    r = httpx.post(gated.url + "/filter", json={"correspondences": pix.tolist(), "K1": K1.tolist(),
                                                "K2": k_cond}, timeout=30)
    assert r.status_code == 422 and r.json()["field"] == "K2" and "condition" in r.json()["detail"], r.text


def test_a_failing_set_fails_alone_its_batch_mates_get_their_answers(gated, predictor):
    sets = [_norm(40, 200 + i) for i in range(8)]
    sets[3] = sets[3].copy()
    sets[3][0, 0] = POISON
    gated.rec.batches.clear()
    holder = _hold_model(gated)

    async def go():
        task = asyncio.create_task(_post_all(gated.url, [{"correspondences": s.tolist()} for s in sets]))
        await asyncio.to_thread(gated.wait_for, "8 queued", lambda: gated.queued() == 8)
        gated.rec.open.set()
        return await task

    rs = asyncio.run(go())
    holder.join(60)
    assert [r.status_code for r in rs] == [200, 200, 200, 500, 200, 200, 200, 200], [r.text for r in rs]
    assert rs[3].json()["detail"].startswith("model failed on this set") and "NaN" in rs[3].json()["detail"]
    # The 8 ran as one batch, failed, and were rerun one by one.
    assert [40] * 8 in gated.rec.batches and gated.rec.batches.count([40]) == 8
    for r, x in zip(rs, sets, strict=True):
        if r.status_code == 200:
            want = predictor.predict([MatchInput(x)])[0]
            np.testing.assert_allclose(r.json()["probabilities"], want.probabilities, atol=1e-4)
    text = gated.metrics()
    assert metric(text, "corrmamba_batch_failures_total") >= 1
    assert metric(text, "corrmamba_errors_total", cause="model") >= 1


def test_transient_model_fault_fails_nobody_and_the_server_recovers(gated):
    """Fault injection: the model thread raises once; the batch is rerun set by set and all succeed."""
    holder = _hold_model(gated)
    gated.rec.fail_next = 1

    async def go():
        task = asyncio.create_task(_post_all(gated.url, [{"correspondences": _norm(20, 300 + i).tolist()}
                                                          for i in range(4)]))
        await asyncio.to_thread(gated.wait_for, "4 queued", lambda: gated.queued() == 4)
        gated.rec.open.set()
        return await task

    rs = asyncio.run(go())
    holder.join(60)
    assert [r.status_code for r in rs] == [200] * 4
    assert httpx.post(gated.url + "/filter", json={"correspondences": GOOD}, timeout=30).status_code == 200
    assert httpx.get(gated.url + "/healthz").status_code == 200


# --------------------------------------------------------------------------- 2, 3: bad bodies, pixels


def _deep(depth: int) -> str:
    return "[" * depth + "]" * depth


MALFORMED = {
    "binary_deep_metadata": (binary.MEDIA_TYPE, None, '{"K1": ' + _deep(20000) + "}"),
    "binary_deep_metadata_in_limit": (binary.MEDIA_TYPE, None, '{"K1": ' + _deep(8000) + "}"),
    "binary_huge_integer": (binary.MEDIA_TYPE, None, '{"K1": ' + "9" * 5000 + "}"),
    "json_deep": ("application/json", '{"correspondences": ' + _deep(20000) + "}", None),
    "json_deep_in_row_limit": ("application/json", '{"correspondences": ' + _deep(5000) + "}", None),
    "json_huge_integer": ("application/json", '{"correspondences": [[' + "9" * 5000 + ", 1, 2, 3]]}", None),
    "json_deep_ransac": ("application/json", '{"correspondences": [], "ransac": ' + "{\"a\":" * 5000 + "1"
                         + "}" * 5000 + "}", None),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_bodies_get_a_json_4xx(gated, case):
    ctype, text, meta = MALFORMED[case]
    if meta is not None:  # a valid binary frame around hostile metadata
        x = np.zeros((8, 4), "<f4").tobytes()
        m = meta.encode()
        body = binary._HEADER.pack(binary.REQUEST_MAGIC, 8, 0, len(m)) + m + x
    else:
        body = text.encode()
    r = httpx.post(gated.url + "/filter", content=body, headers={"content-type": ctype}, timeout=30)
    assert 400 <= r.status_code < 500, (r.status_code, r.text[:300])
    assert r.headers["content-type"] == "application/json" and r.json()["detail"], r.text[:300]


def test_pixels_without_intrinsics_are_rejected_naming_k_and_image_size(gated):
    r = httpx.post(gated.url + "/filter", json={"correspondences": scene(64, 2).tolist()}, timeout=30)
    assert r.status_code == 422, r.text
    detail = r.json()["detail"]
    assert "K1/K2" in detail and "image_size1/image_size2" in detail and detail.startswith("correspondences[")


# --------------------------------------------------------------------------- 4: overload


def test_overload_is_refused_before_the_body_is_read(predictor):
    rec = Gated(predictor, hold=True)
    with Server(Settings(queue_max_requests=4, deadline_ms=60000, max_batch_requests=1), rec) as srv:
        holder = _hold_model(srv)
        try:
            # Three more admitted and stalled mid-upload: 4 requests in progress, the bound.
            stalled = [srv.raw(_head("/filter", 100000), b"{") for _ in range(3)]
            srv.wait_for("4 admitted", lambda: metric(srv.metrics(), "corrmamba_in_flight_requests") == 4)
            # A fifth that announces a body and sends none is refused at once: nothing was read.
            probe = srv.raw(_head("/filter", 1_000_000))
            status, rest = _status(probe)
            assert status == 503
            # Many at once with real bodies: all refused, quickly; probes still answer.
            body = json.dumps({"correspondences": _norm(2000, 5).tolist()}).encode()

            async def burst():
                limits = httpx.Limits(max_connections=64)
                async with httpx.AsyncClient(timeout=30, limits=limits) as c:
                    async def one():
                        t0 = time.perf_counter()
                        r = await c.post(srv.url + "/filter", content=body,
                                         headers={"content-type": "application/json"})
                        return r.status_code, time.perf_counter() - t0
                    out = await asyncio.gather(*(one() for _ in range(48)))
                    hz = await c.get(srv.url + "/healthz")
                    return out, hz.status_code

            out, hz = asyncio.run(burst())
            assert {s for s, _ in out} == {503} and hz == 200
            text = srv.metrics()
            assert metric(text, "corrmamba_rejections_total", reason="queue_full") == 49
            for s in stalled + [probe]:
                s.close()
        finally:
            rec.open.set()
            holder.join(60)


def test_too_many_connections_get_the_apps_json_503_and_probes_still_answer(predictor):
    """Beyond the connection limit (4x the admission bound) a request gets the app's JSON 503 with Retry-After
    and its connection closed, never uvicorn's plain-text one; probes still answer."""
    s = Settings(queue_max_requests=2, retry_after_s=3)
    with Server(s, Gated(predictor)) as srv:
        idle = [socket.create_connection(("127.0.0.1", srv.port), timeout=30) for _ in range(4 * 2 + 1)]
        try:
            srv.wait_for("connections open", lambda: len(srv.state.connections) >= len(idle))
            r = httpx.get(srv.url + "/v1/model", timeout=30)
            assert r.status_code == 503 and r.headers["retry-after"] == "3", r.text
            assert r.headers["connection"] == "close" and "open connections" in r.json()["detail"]
            assert httpx.get(srv.url + "/healthz", timeout=30).status_code == 200
            assert metric(srv.metrics(), "corrmamba_rejections_total", reason="connections") == 1
        finally:
            for c in idle:
                c.close()
        srv.wait_for("connections closed", lambda: len(srv.state.connections) <= 1)
        assert httpx.get(srv.url + "/v1/model", timeout=30).status_code == 200


def test_a_deadline_the_queue_cannot_meet_is_refused_at_once(gated):
    """A request whose deadline the queued work cannot meet, even at the lowest cost per correspondence of
    the recent batches, gets 503 + Retry-After at once (a 504 would come only at its deadline); the queue is
    left as it was and every queued request is answered."""
    r = httpx.post(gated.url + "/filter", json={"correspondences": _norm(2000, 7).tolist()}, timeout=120)
    assert r.status_code == 200  # a batch of this size to judge the cost by
    holder = _hold_model(gated)
    socks = []
    try:
        body = json.dumps({"correspondences": _norm(2000, 8).tolist()}).encode()
        socks = [gated.raw(_head("/filter", len(body)), body) for _ in range(10)]
        gated.wait_for("10 queued", lambda: gated.queued() == 10)
        before = gated.metrics()
        r = httpx.post(gated.url + "/filter", json={"correspondences": _norm(24, 9).tolist()},
                       headers={"X-Deadline-Ms": "50"}, timeout=30)
        assert r.status_code == 503 and "Retry-After" in r.headers
        assert r.json()["detail"].startswith("queue full for this deadline: 20000 correspondences queued")
        after = gated.metrics()
        assert (metric(after, "corrmamba_rejections_total", reason="queue_full")
                - metric(before, "corrmamba_rejections_total", reason="queue_full")) == 1
        assert metric(after, "corrmamba_queue_depth_requests") == 10
    finally:
        gated.rec.open.set()
        holder.join(60)
    try:
        assert [_status(s)[0] for s in socks] == [200] * 10
    finally:
        for s in socks:
            s.close()


# --------------------------------------------------------------------------- 5, 6: deadlines, clients gone


def test_deadline_covers_queue_and_model_and_expired_work_never_runs(gated):
    gated.rec.batches.clear()
    holder = _hold_model(gated)  # the model is held for as long as the test wants
    try:
        async def go():
            docs = [{"correspondences": _norm(24, 400 + i).tolist()} for i in range(3)]
            t0 = time.perf_counter()
            rs = await _post_all(gated.url, docs, headers={"X-Deadline-Ms": "300"})
            return rs, time.perf_counter() - t0

        rs, dt = asyncio.run(go())
        # 504s while the model is still held: the deadline does not wait for the model.
        assert [r.status_code for r in rs] == [504] * 3 and not gated.rec.open.is_set()
        assert all("deadline of 300 ms" in r.json()["detail"] for r in rs)
        # A body that never finishes uploading also ends at its deadline.
        s = gated.raw(_head("/filter", 5000, extra="x-deadline-ms: 200\r\n"), b"{")
        assert _status(s)[0] == 504
        s.close()
    finally:
        gated.rec.open.set()
        holder.join(60)
    # Only the holder's set ever ran: the expired ones were dropped from the queue.
    assert gated.rec.batches == [[12]]
    assert metric(gated.metrics(), "corrmamba_queue_depth_requests") == 0


def test_work_of_clients_that_left_is_dropped(gated):
    gated.rec.batches.clear()
    before = gated.metrics()
    holder = _hold_model(gated)
    try:
        socks = []
        for i in range(5):
            body = json.dumps({"correspondences": _norm(30, 500 + i).tolist()}).encode()
            socks.append(gated.raw(_head("/filter", len(body)), body))
        gated.wait_for("5 queued", lambda: gated.queued() == 5)
        for s in socks:
            s.close()  # the clients give up
        gated.wait_for("queue emptied by the disconnects", lambda: gated.queued() == 0)
    finally:
        gated.rec.open.set()
        holder.join(60)
    after = gated.metrics()
    assert gated.rec.batches == [[12]]  # nothing ran for the clients that left

    def delta(name, **kw):
        return metric(after, name, **kw) - metric(before, name, **kw)

    assert delta("corrmamba_skipped_requests_total", reason="cancelled") == 5
    assert delta("corrmamba_rejections_total", reason="client_closed") == 5
    assert metric(after, "corrmamba_in_flight_requests") == 0


# --------------------------------------------------------------------------- 7, 8: big bodies, aborts


def test_default_body_limit_is_the_largest_legal_request(predictor):
    s = Settings()
    assert s.body_limit == s.max_correspondences * BYTES_PER_CORRESPONDENCE + 65536 < 2 * 1024 * 1024
    # The largest legal JSON body, every number at full float64 precision, fits.
    rng = np.random.default_rng(0)
    n = s.max_correspondences
    doc = {"correspondences": (rng.uniform(-1, 1, (n, 4)) * 1e-300).tolist(),
           "ratios": (rng.uniform(0, 1, n) * 1e-300).tolist(), "mutual": [False] * n,
           "K1": (K1 + 1e-13).tolist(), "K2": (K2 + 1e-13).tolist()}
    assert len(json.dumps(doc)) <= s.body_limit


def test_over_long_sets_are_refused_without_parsing(predictor):
    rec = Gated(predictor)
    rows = 838857  # 8 MiB of rows, 100 x the limit
    with Server(Settings(max_body_bytes=16 * 1024 * 1024), rec) as srv:
        body = b'{"correspondences": [' + b",".join([b"[1,2,3,4]"] * rows) + b"]}"

        async def go():
            async with httpx.AsyncClient(timeout=60) as c:
                big = [c.post(srv.url + "/filter", content=body, headers={"content-type": "application/json"})
                       for _ in range(3)]
                tasks = [asyncio.create_task(b) for b in big]
                probes = []
                while not all(t.done() for t in tasks):
                    t0 = time.perf_counter()
                    r = await c.get(srv.url + "/healthz")
                    probes.append((r.status_code, time.perf_counter() - t0))
                return await asyncio.gather(*tasks), probes

        rs, probes = asyncio.run(go())
        assert all(r.status_code == 413 and "rows" in r.json()["detail"] for r in rs), rs[0].text
        assert all(code == 200 for code, _ in probes)
        assert max(dt for _, dt in probes) < 0.5, probes  # the loop stays free (100 ms when quiet)
    # With the default limit the same body is refused from its Content-Length alone.
    with Server(Settings(), Gated(predictor)) as srv:
        r = httpx.post(srv.url + "/filter", content=body, headers={"content-type": "application/json"},
                       timeout=60)
        assert r.status_code == 413 and "exceed the limit" in r.json()["detail"]


def test_client_abort_mid_upload_is_recorded_as_499_not_5xx(gated):
    before = gated.metrics()
    s = gated.raw(_head("/filter", 100000), b'{"correspondences": [[1, 2, 3, 4],')
    gated.wait_for("upload started", lambda: metric(gated.metrics(), "corrmamba_in_flight_requests") >= 1)
    s.close()
    gated.wait_for("abort recorded", lambda: metric(gated.metrics(), "corrmamba_rejections_total",
                                                    reason="client_closed")
                   > metric(before, "corrmamba_rejections_total", reason="client_closed"))
    after = gated.metrics()
    assert metric(after, "corrmamba_request_duration_seconds_count", endpoint="/filter", status="499") \
        > metric(before, "corrmamba_request_duration_seconds_count", endpoint="/filter", status="499")
    assert metric(after, "corrmamba_request_duration_seconds_count", endpoint="/filter", status="500") \
        == metric(before, "corrmamba_request_duration_seconds_count", endpoint="/filter", status="500")


# --------------------------------------------------------------------------- 10, 11: drain, liveness


def test_drain_reports_shutting_down_at_once_and_fits_one_budget(predictor):
    rec = Gated(predictor, hold=True)
    s = Settings(drain_timeout_s=1.5, deadline_ms=600000, max_batch_requests=1)
    srv = Server(s, rec).__enter__()
    holder = _hold_model(srv)
    try:
        docs = [{"correspondences": _norm(16, 600 + i).tolist()} for i in range(3)]
        box = {}
        t = threading.Thread(target=lambda: box.update(rs=asyncio.run(_post_all(srv.url, docs))))
        t.start()
        srv.wait_for("3 queued", lambda: srv.queued() == 3)
        t0 = time.monotonic()
        srv.server.handle_exit(signal.SIGTERM, None)  # what the signal does, without signalling pytest
        assert srv.state.stopping and not srv.state.ready
        srv.thread.join(30)
        elapsed = time.monotonic() - t0
        t.join(30)
        # The deadline was capped inside the drain window: every admitted request got its answer (504) in it,
        # and uvicorn's wait plus the batcher's drain together stayed within the one budget.
        assert [r.status_code for r in box["rs"]] == [504] * 3
        assert f"deadline of {s.deadline_cap_s * 1000:.0f} ms" in box["rs"][0].json()["detail"]  # 80 % of 1.5 s
        assert not srv.thread.is_alive() and elapsed < s.drain_timeout_s + 1.0, elapsed
    finally:
        rec.open.set()
        holder.join(60)
        srv.server.should_exit = True
        srv.thread.join(30)


def test_readyz_and_new_requests_say_shutting_down_once_the_drain_begins(predictor):
    from fastapi.testclient import TestClient

    with TestClient(create_app(Settings(), predictor=Gated(predictor))) as c:
        wait_ready(c.get)
        c.app.state.service.begin_drain()
        r = c.get("/readyz")
        assert r.status_code == 503 and r.json()["detail"] == "shutting down"
        r = c.post("/filter", json={"correspondences": GOOD})
        assert r.status_code == 503 and "shutting down" in r.json()["detail"] and r.headers["retry-after"]
        assert c.get("/healthz").status_code == 200  # draining is not dead


def test_healthz_fails_when_the_model_thread_hangs_or_the_batcher_dies(predictor):
    rec = Gated(predictor, hold=True)
    with Server(Settings(stuck_batch_s=0.2), rec) as srv:
        holder = _hold_model(srv)  # fault injection: the model thread hangs
        srv.wait_for("healthz 503", lambda: httpx.get(srv.url + "/healthz").status_code == 503)
        assert "stuck" in httpx.get(srv.url + "/healthz").json()["detail"]
        rec.open.set()
        holder.join(60)
        srv.wait_for("healthz 200", lambda: httpx.get(srv.url + "/healthz").status_code == 200)
        # The scheduler task dies: liveness says so and requests get a JSON 503 instead of hanging.
        loop = srv.state.batcher._task.get_loop()
        loop.call_soon_threadsafe(srv.state.batcher._task.cancel)
        srv.wait_for("batcher gone", lambda: not srv.state.batcher.alive)
        r = httpx.get(srv.url + "/healthz")
        assert r.status_code == 503 and r.json()["detail"] == "batcher stopped"
        r = httpx.post(srv.url + "/filter", json={"correspondences": GOOD}, timeout=30)
        assert r.status_code == 503 and r.json()["detail"]


def test_process_metrics_are_exported(gated):
    text = gated.metrics()
    for name in ("process_cpu_seconds_total", "process_resident_memory_bytes", "process_open_fds",
                 "python_info"):
        assert name in text


# --------------------------------------------------------------------------- 9: batch-mates


# A set's probabilities in a batch vs alone, realistic scenes of N = 33..256 (the sizes that are batched):
# measured at most 6.4e-3 (1 set of 32 above 1e-4, the rest below 6e-6), with no inlier flip. The cause is
# in the network: GEMM rounding depends on the batch shape (a set batched with copies of itself, no padding,
# moves the same), and the CSLB sort can swap near-tied entries on a ~1e-7 change. Batching only sets of
# one size bucket and running sets above solo_correspondences alone keeps the shapes close; the bound is
# documented in docs/service.md.
BATCH_MATE_TOLERANCE = 0.02


def test_answers_do_not_depend_on_batch_mates(predictor):
    rng = np.random.default_rng(11)
    sizes = rng.integers(33, 257, 64)
    pix = [scene(int(n), 700 + i, outliers=float(rng.uniform(0.2, 0.6))) for i, n in enumerate(sizes)]
    alone = [predictor.predict([MatchInput(geometry.normalize_correspondences(
        p.astype(np.float32).astype(np.float64), K1, K2).astype(np.float32))])[0] for p in pix]
    rec = Gated(predictor)
    with Server(Settings(max_delay_ms=20.0, deadline_ms=120000, drain_timeout_s=120), rec) as srv:
        async def go():
            limits = httpx.Limits(max_connections=48)
            async with httpx.AsyncClient(timeout=120, limits=limits) as c:
                sem = asyncio.Semaphore(48)  # 48 concurrent clients

                async def one(p):
                    async with sem:
                        body = binary.encode_request(p, K1=K1, K2=K2)
                        r = await c.post(srv.url + "/filter", content=body, headers={
                            "content-type": binary.MEDIA_TYPE, "accept": binary.MEDIA_TYPE})
                        assert r.status_code == 200, r.text
                        return binary.decode_response(r.content)
                return await asyncio.gather(*(one(p) for p in pix))

        docs = asyncio.run(go())
    assert max(map(len, rec.batches)) > 1  # they were batched
    worst = 0.0
    for doc, want in zip(docs, alone, strict=True):
        assert doc["inliers"].tolist() == want.inliers.tolist()
        worst = max(worst, float(np.abs(doc["probabilities"] - want.probabilities).max()))
    assert worst <= BATCH_MATE_TOLERANCE, worst
