"""The HTTP service (docs/service.md): endpoints equal direct Predictor calls, validation, batching,
overload/deadline behaviour, metrics, clients, OpenAPI fuzzing. Small N keeps it fast on 2 cores."""

from __future__ import annotations

import asyncio
import inspect
import json
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
import uvicorn
from fastapi.testclient import TestClient

from model import geometry
from model.predictor import MatchInput, Predictor
from service import binary
from service.app import create_app
from service.batcher import size_bucket
from service.client import AsyncClient, Client, ServiceError
from service.metrics import ServiceMetrics
from service.settings import Settings, cpu_limit, settings_table

from conftest import K1, K2, ROOT
from conftest import pixel_scene as scene

METRIC_NAMES = [
    "corrmamba_request_duration_seconds", "corrmamba_queue_wait_seconds", "corrmamba_batch_compute_seconds",
    "corrmamba_batch_size_requests", "corrmamba_batch_correspondences", "corrmamba_batch_padding_ratio",
    "corrmamba_request_correspondences", "corrmamba_queue_depth_requests",
    "corrmamba_queue_depth_correspondences", "corrmamba_in_flight_requests", "corrmamba_rejections_total",
    "corrmamba_pose_duration_seconds", "corrmamba_model_info",
]


class Recorder:
    """The real predictor, plus a record of the batches it ran. With ``hold``, every call waits until the test
    sets ``open``, so the order in which requests reach the batcher is fixed by the test, not by timing."""

    def __init__(self, p: Predictor, hold: bool = False) -> None:
        self.p, self.info, self.batches = p, p.info, []
        self.entered, self.open = threading.Event(), threading.Event()
        if not hold:
            self.open.set()

    def wait_open(self) -> None:
        self.entered.set()
        if not self.open.wait(60):
            raise TimeoutError("the test never opened the gate")

    def predict(self, sets):
        self.wait_open()
        self.batches.append([len(s) for s in sets])
        return self.p.predict(sets)

    def warmup(self) -> None:  # the real warmup runs N up to 2000; the tests only need one call
        self.p.predict([MatchInput(np.zeros((8, 4), np.float32))])


async def until(cond, what: str, timeout: float = 30.0) -> None:
    """Poll an async condition without blocking the event loop the requests run on."""
    t_end = time.monotonic() + timeout
    while not (await r if inspect.isawaitable(r := cond()) else r):
        if time.monotonic() > t_end:
            raise TimeoutError(what)
        await asyncio.sleep(0.01)


def direct(p: Predictor, pix: np.ndarray, **kw):
    x = geometry.normalize_correspondences(pix, K1, K2).astype(np.float32)
    return p.predict([MatchInput(x, **kw)])[0], x


def wait_ready(get, timeout: float = 240.0) -> None:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        try:
            if get("/readyz").status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.1)
    raise TimeoutError("service not ready")


class LiveServer:
    """Real uvicorn on 127.0.0.1 with an ephemeral port, in a thread (no signal handlers there)."""

    def __init__(self, app, server=None) -> None:
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.url = f"http://127.0.0.1:{self.port}"
        self.app = app
        self.server = server or uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="on"))
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self.sock]}, daemon=True)

    def __enter__(self) -> LiveServer:
        self.thread.start()
        wait_ready(lambda path: httpx.get(self.url + path, timeout=5))
        return self

    def __exit__(self, *exc) -> None:
        self.server.should_exit = True
        self.thread.join(60)


def metric(text: str, name: str, **labels) -> float:
    want = ",".join(f'{k}="{v}"' for k, v in labels.items())
    total = 0.0
    for line in text.splitlines():
        if line.startswith(name + ("{" if labels else "")) and (not labels or want in line):
            if line.startswith(name + " ") or line.startswith(name + "{"):
                total += float(line.rsplit(" ", 1)[1])
    return total


@pytest.fixture(scope="module")
def client(predictor):
    s = Settings(max_correspondences=512, max_body_bytes=256 * 1024)
    app = create_app(s, predictor=Recorder(predictor))
    with TestClient(app) as c:
        wait_ready(c.get)
        yield c


@pytest.fixture(scope="module")
def live(predictor):
    rec = Recorder(predictor)
    # A generous deadline: the answers matter here, not the latency of a shared 2-core machine.
    app = create_app(Settings(max_delay_ms=5.0, queue_max_requests=512, deadline_ms=300000), predictor=rec)
    with LiveServer(app) as srv:
        srv.recorder = rec
        yield srv


# --------------------------------------------------------------------------- endpoints = direct calls


def test_filter_equals_direct_call_all_coordinate_modes(client, predictor):
    pix = scene(96, 0)
    want, x = direct(predictor, pix)
    r = client.post("/filter", json={"correspondences": pix.tolist(), "K1": K1.tolist(), "K2": K2.tolist()})
    assert r.status_code == 200, r.text
    doc = r.json()
    assert set(doc) == {"probabilities", "inliers", "num_inliers", "essential_matrix", "model_version"}
    np.testing.assert_allclose(doc["probabilities"], want.probabilities, atol=1e-6)
    assert doc["inliers"] == want.inliers.tolist() and doc["num_inliers"] == int(want.inliers.sum())
    np.testing.assert_allclose(doc["essential_matrix"], want.essential, atol=1e-6)
    assert doc["model_version"] == predictor.info.version
    # Normalized input: the same numbers sent without K give the same answer.
    r = client.post("/filter", json={"correspondences": x.astype(np.float64).tolist()})
    np.testing.assert_allclose(r.json()["probabilities"], want.probabilities, atol=1e-6)
    # Image sizes: pseudo-intrinsics f = max(w, h) - 1, principal point at the centre.
    Kp = geometry.pseudo_intrinsics(640, 480)
    xp = geometry.normalize_correspondences(pix, Kp, Kp).astype(np.float32)
    want_p = predictor.predict([MatchInput(xp)])[0]
    r = client.post("/filter", json={"correspondences": pix.tolist(), "image_size1": [640, 480],
                                     "image_size2": [640, 480]})
    np.testing.assert_allclose(r.json()["probabilities"], want_p.probabilities, atol=1e-6)


def test_side_channels_and_binary_body_equal_json(client, predictor):
    pix = scene(80, 1)
    rng = np.random.default_rng(2)
    ratios = rng.uniform(0.3, 1.0, 80).astype(np.float32)
    mutual = rng.random(80) < 0.5
    want, _ = direct(predictor, pix, ratios=ratios, mutual=mutual)
    without, _ = direct(predictor, pix)
    assert not np.allclose(want.probabilities, without.probabilities)  # the side channels matter
    j = client.post("/filter", json={"correspondences": pix.tolist(), "K1": K1.tolist(), "K2": K2.tolist(),
                                     "ratios": ratios.astype(float).tolist(), "mutual": mutual.tolist()})
    np.testing.assert_allclose(j.json()["probabilities"], want.probabilities, atol=1e-6)
    body = binary.encode_request(pix, ratios=ratios, mutual=mutual, K1=K1, K2=K2)
    b = client.post("/filter", content=body, headers={"content-type": binary.MEDIA_TYPE,
                                                       "accept": binary.MEDIA_TYPE})
    assert b.headers["content-type"] == binary.MEDIA_TYPE
    doc = binary.decode_response(b.content)
    # float32 pixels on the wire: same answer as the float32-rounded input sent as JSON.
    want32, _ = direct(predictor, pix.astype(np.float32).astype(np.float64), ratios=ratios, mutual=mutual)
    np.testing.assert_allclose(doc["probabilities"], want32.probabilities, atol=1e-6)
    assert doc["inliers"].tolist() == want32.inliers.tolist()


@pytest.mark.parametrize("method", ["magsac", "poselib"])
def test_pose_equals_direct_estimate(client, predictor, method):
    pix = scene(128, 3)
    want, x = direct(predictor, pix)
    r = client.post("/pose", json={"correspondences": pix.tolist(), "K1": K1.tolist(), "K2": K2.tolist(),
                                   "ransac": {"method": method, "threshold_px": 1.0}})
    assert r.status_code == 200, r.text
    doc = r.json()
    np.testing.assert_allclose(doc["probabilities"], want.probabilities, atol=1e-6)
    use = want.inliers if want.inliers.sum() >= 8 else np.ones(len(x), bool)
    idx = np.flatnonzero(use)
    est = geometry.estimate_relative_pose(x[idx].astype(np.float64), 1.0 / geometry.mean_focal(K1, K2),
                                          method=method)
    if est is None:
        assert doc["pose"] is None and doc["pose_error"]
        return
    pose = doc["pose"]
    assert pose["method"] == method and pose["input"] == ("filtered" if want.inliers.sum() >= 8 else "all")
    np.testing.assert_allclose(pose["R"], est.R, atol=1e-9)
    np.testing.assert_allclose(pose["t"], est.t, atol=1e-9)
    full = np.zeros(len(x), bool)
    full[idx[est.inliers]] = True
    assert pose["inliers"] == full.tolist() and pose["num_inliers"] == int(full.sum())


@pytest.mark.parametrize("rule", [None, "filter", "pick"])
def test_pose_rule_equals_direct_rule(client, predictor, rule):
    """/pose runs ``model.pipeline.pose_after_filter`` under the request's rule, else the model card's (also
    in /v1/model); "pick" uses the ratios and mutual flags the client sent."""
    from model.pipeline import pose_after_filter

    pix = scene(160, 5)
    rng = np.random.default_rng(5)
    ratios = rng.uniform(0.3, 1.0, 160).astype(np.float32)
    mutual = rng.random(160) < 0.7
    want, x = direct(predictor, pix, ratios=ratios, mutual=mutual)
    ransac = {"method": "poselib"} | ({} if rule is None else {"rule": rule})
    r = client.post("/pose", json={"correspondences": pix.tolist(), "K1": K1.tolist(), "K2": K2.tolist(),
                                   "ratios": ratios.astype(float).tolist(), "mutual": mutual.tolist(),
                                   "ransac": ransac})
    assert r.status_code == 200, r.text
    used = rule or client.get("/v1/model").json()["pose_rule"]
    assert used == (rule or predictor.info.pose_rule)
    res = pose_after_filter(x.astype(np.float64), want.inliers, ratios, mutual, rule=used, method="poselib",
                            threshold=1.0 / geometry.mean_focal(K1, K2))
    pose = r.json()["pose"]
    np.testing.assert_allclose(pose["R"], res.R, atol=1e-9)
    assert pose["inliers"] == res.inliers.tolist()
    assert pose["input"] == ("agreeing" if res.agreeing else "filtered" if res.filtered else "all")
    bad = client.post("/pose", json={"correspondences": pix.tolist(), "ransac": {"rule": "best"}})
    assert bad.status_code == 422 and "rule" in bad.text


def test_degenerate_and_extreme_inputs_still_answer_finite_json(client):
    same = {"correspondences": [[0.1, 0.2, 0.1, 0.2]] * 8}  # all points identical, N = 8
    # Just inside the bounds: |x| < 10 without K, |K^-1 pixel| < 1000 with a 1-pixel focal length.
    rng = np.random.default_rng(0)
    edge = {"correspondences": rng.uniform(-9.99, 9.99, (16, 4)).tolist()}
    k_tiny = [[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1]]
    huge = {"correspondences": rng.uniform(-999, 999, (16, 4)).tolist(), "K1": k_tiny, "K2": k_tiny}
    for doc in (same, edge, huge):
        for path in ("/filter", "/pose"):
            r = client.post(path, json=doc)
            assert r.status_code == 200, r.text
            assert np.all(np.isfinite(r.json()["probabilities"]))


def test_info_endpoints(client, predictor):
    assert client.get("/healthz").json() == {"status": "ok"}
    assert client.get("/readyz").status_code == 200
    info = client.get("/v1/model").json()
    i = predictor.info
    assert (info["name"], info["version"], info["params"], info["scan_impl"], info["dtype"], info["trained"],
            info["weights"]) == (i.name, i.version, i.params, i.scan_impl, i.dtype, i.trained, str(i.weights))
    if i.trained:  # the deployed file is the one the card describes
        card = json.loads(Path(i.weights).with_suffix(".json").read_text())
        assert info["sha256"] == card["sha256"]
    text = client.get("/metrics").text
    for name in METRIC_NAMES:
        assert f"# TYPE {name.removesuffix('_total')}" in text, name
    assert f'corrmamba_model_info{{dtype="{i.dtype}",scan_impl="{i.scan_impl}"' in text


def test_readyz_is_503_until_the_model_is_warm(predictor):
    gate = threading.Event()

    class Slow(Recorder):
        def warmup(self):
            gate.wait(30)
            super().warmup()

    with TestClient(create_app(Settings(), predictor=Slow(predictor))) as c:
        r = c.get("/readyz")
        assert r.status_code == 503 and "loading" in r.json()["detail"]
        assert c.post("/filter", json={"correspondences": [[0.0] * 4] * 8}).status_code == 503
        gate.set()
        wait_ready(c.get)
        assert c.post("/filter", json={"correspondences": GOOD}).status_code == 200
        assert metric(c.get("/metrics").text, "corrmamba_rejections_total", reason="not_ready") == 1


# --------------------------------------------------------------------------- bad input


def _json(doc) -> bytes:
    return json.dumps(doc).encode()


GOOD = geometry.normalize_correspondences(scene(16, 5), K1, K2).tolist()  # normalized: no K needed
BAD_CASES = {
    "nan": (b'{"correspondences": [[NaN, 1, 2, 3]' + b", [1, 2, 3, 4]" * 8 + b"]}", 422,
            "correspondences[0]"),
    "inf": (_json({"correspondences": [[1e999, 1, 2, 3]] + GOOD[1:]}).replace(b"Infinity", b"1e999"), 422,
            "correspondences[0]"),
    "too_few": (_json({"correspondences": GOOD[:7]}), 422, "correspondences"),
    "too_many": (_json({"correspondences": scene(600, 0).tolist()}), 413, "correspondences"),
    "ragged": (_json({"correspondences": GOOD[:8] + [[1.0, 2.0, 3.0]]}), 422, "correspondences[8]"),
    "string": (_json({"correspondences": [["1", 2, 3, 4]] + GOOD[1:]}), 422, "correspondences[0][0]"),
    "bool": (_json({"correspondences": [[True, 2, 3, 4]] + GOOD[1:]}), 422, "correspondences[0][0]"),
    "k_shape": (_json({"correspondences": GOOD, "K1": [[1, 0], [0, 1]], "K2": K2.tolist()}), 422, "K1"),
    "k_singular": (_json({"correspondences": GOOD, "K1": K1.tolist(),
                          "K2": [[0, 0, 0], [0, 0, 0], [0, 0, 1]]}), 422, "K2"),
    "k_alone": (_json({"correspondences": GOOD, "K1": K1.tolist()}), 422, "K2"),
    "ratios_len": (_json({"correspondences": GOOD, "ratios": [0.5] * 3}), 422, "ratios"),
    "ratios_range": (_json({"correspondences": GOOD, "ratios": [1.5] * 16}), 422, "ratios[0]"),
    "mutual_len": (_json({"correspondences": GOOD, "mutual": [True]}), 422, "mutual"),
    "unknown_field": (_json({"correspondences": GOOD, "colour": 1}), 422, "colour"),
    "not_json": (b"{correspondences", 422, "body"),
    "empty": (b"", 422, "body"),
    "oversized": (b" " * (300 * 1024), 413, "body"),
    "binary_garbage": (b"CMB1garbage", 422, "body"),
    "binary_short": (binary.encode_request(np.zeros((16, 4)))[:-4], 422, "body"),
    "binary_nan": (binary.encode_request(np.full((16, 4), np.nan)), 422, "correspondences[0]"),
    "binary_k": (binary.encode_request(np.zeros((16, 4)), K1=[[1, 2, 3]]), 422, "K1"),
}


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_bad_input_is_4xx_naming_the_field_and_counted(client, case):
    body, status, field = BAD_CASES[case]
    ctype = binary.MEDIA_TYPE if case.startswith("binary") else "application/json"
    reason = "too_large" if status == 413 else "invalid"
    before = metric(client.get("/metrics").text, "corrmamba_rejections_total", reason=reason)
    r = client.post("/filter", content=body, headers={"content-type": ctype})
    assert r.status_code == status, r.text
    detail = r.json()["detail"]
    assert detail.startswith(field), detail
    after = metric(client.get("/metrics").text, "corrmamba_rejections_total", reason=reason)
    assert after == before + 1
    assert metric(client.get("/metrics").text, "corrmamba_request_duration_seconds_count",
                  endpoint="/filter", status=str(status)) >= 1


def test_unsupported_content_type_and_bad_deadline_header(client, good_body):
    r = client.post("/filter", content=b"x", headers={"content-type": "text/plain"})
    assert r.status_code == 415 and r.json()["detail"].startswith("content-type")
    r = client.post("/filter", json={"correspondences": good_body}, headers={"X-Deadline-Ms": "-5"})
    assert r.status_code == 422 and "X-Deadline-Ms" in r.json()["detail"]


# --------------------------------------------------------------------------- batching, load, overload


def test_200_concurrent_clients_each_get_their_own_answer(live, predictor):
    rng = np.random.default_rng(7)
    sets = [scene(int(rng.integers(33, 65)), 100 + i) for i in range(200)]
    live.recorder.batches.clear()

    async def go():
        limits = httpx.Limits(max_connections=200, max_keepalive_connections=200)
        async with AsyncClient(live.url, limits=limits, timeout=300) as c:
            return await asyncio.gather(*(c.filter(s, K1=K1, K2=K2) for s in sets))

    results = asyncio.run(go())
    xs = [geometry.normalize_correspondences(s.astype(np.float32).astype(np.float64), K1, K2)
          .astype(np.float32) for s in sets]
    for i in range(0, 200, 25):  # direct calls in chunks (batch invariance is the Predictor's contract)
        for res, want in zip(results[i:i + 25], predictor.predict([MatchInput(x) for x in xs[i:i + 25]]),
                             strict=True):
            np.testing.assert_allclose(res.probabilities, want.probabilities, atol=1e-5)
            assert (res.inliers == want.inliers).mean() > 0.99  # a logit within 1e-5 of 0 may flip
    batches = live.recorder.batches
    assert sum(map(len, batches)) == 200 and max(map(len, batches)) > 1  # requests were batched
    for b in batches:  # never mixes size buckets, never over budget
        assert len({size_bucket(n) for n in b}) == 1 and len(b) * max(b) <= 4096 and len(b) <= 16
    text = httpx.get(live.url + "/metrics").text
    assert metric(text, "corrmamba_batch_padding_ratio_count") >= len(batches)
    assert metric(text, "corrmamba_queue_depth_requests") == 0
    assert metric(text, "corrmamba_in_flight_requests") == 0


def test_large_sets_run_alone_and_buckets_do_not_mix(predictor):
    rec = Recorder(predictor, hold=True)  # the first batch holds the model until all the rest are queued
    s = Settings(max_batch_requests=8, max_batch_correspondences=1024, solo_correspondences=200)
    sizes = [40, 100, 120, 250, 300, 110, 60, 64, 128]
    with LiveServer(create_app(s, predictor=rec)) as srv:
        rec.batches.clear()

        async def go():
            async with httpx.AsyncClient(timeout=60) as c:
                def post(n):
                    return asyncio.create_task(c.post(srv.url + "/filter", json={
                        "correspondences": scene(n, n).tolist(), "K1": K1.tolist(), "K2": K2.tolist()}))

                async def queued():
                    return metric((await c.get(srv.url + "/metrics")).text,
                                  "corrmamba_queue_depth_requests") == len(sizes) - 1

                first = post(sizes[0])
                await until(rec.entered.is_set, "the first batch never started")
                rest = [post(n) for n in sizes[1:]]
                await until(queued, "the other requests never queued")
                rec.open.set()
                return [await t for t in (first, *rest)]

        rs = asyncio.run(go())
        assert all(r.status_code == 200 for r in rs)
        text = httpx.get(srv.url + "/metrics").text
    # Sets above solo_correspondences alone; the rest grouped by power-of-two bucket within the budget.
    assert sorted(sorted(b) for b in rec.batches) == [[40], [60, 64], [100, 110, 120, 128], [250], [300]]
    want_padding = (4 * 128 - (100 + 110 + 120 + 128)) / (4 * 128)
    assert metric(text, "corrmamba_batch_padding_ratio_count") == 5
    assert metric(text, "corrmamba_batch_padding_ratio_sum") == pytest.approx(
        want_padding + (2 * 64 - 124) / 128)


def test_overload_fast_503_then_recovery(predictor):
    rec = Recorder(predictor, hold=True)
    s = Settings(max_batch_requests=1, queue_max_requests=3, retry_after_s=2)
    with LiveServer(create_app(s, predictor=rec)) as srv:
        async def go():
            limits = httpx.Limits(max_connections=40)
            async with httpx.AsyncClient(limits=limits, timeout=60) as c:
                def post():
                    return asyncio.create_task(c.post(srv.url + "/filter", json={"correspondences": GOOD}))

                async def queued():
                    return metric((await c.get(srv.url + "/metrics")).text, "corrmamba_queue_depth_requests") == 2

                # queue_max_requests counts requests in progress: the one on the model and two queued.
                admitted = [post()]  # holds the model until the gate opens
                await until(rec.entered.is_set, "the first batch never started")
                admitted += [post() for _ in range(2)]
                await until(queued, "the queue never filled")
                # Rejected at once, while the model is still held: nothing waits for a slot.
                rejected = await asyncio.wait_for(asyncio.gather(*(post() for _ in range(20))), 10)
                rec.open.set()
                return [await t for t in admitted], rejected

        ok, rejected = asyncio.run(go())
        assert [r.status_code for r in ok] == [200] * 3
        assert [r.status_code for r in rejected] == [503] * 20
        assert all(r.headers["retry-after"] == "2" for r in rejected)
        text = httpx.get(srv.url + "/metrics").text
        assert metric(text, "corrmamba_rejections_total", reason="queue_full") == len(rejected)
        # Recovery: once the queue drained, requests are served again.
        assert httpx.post(srv.url + "/filter", json={"correspondences": GOOD}, timeout=30).status_code == 200


def test_deadline_passes_while_queued_gives_504(predictor):
    rec = Recorder(predictor, hold=True)
    with LiveServer(create_app(Settings(max_batch_requests=1), predictor=rec)) as srv:
        async def go():
            async with httpx.AsyncClient(timeout=30) as c:
                async def one(headers):
                    t0 = time.perf_counter()
                    r = await c.post(srv.url + "/filter", json={"correspondences": GOOD}, headers=headers)
                    return r, time.perf_counter() - t0

                first = asyncio.create_task(one({}))  # holds the model until the gate opens
                await until(rec.entered.is_set, "the first batch never started")
                # Answered at their deadline while the batch ahead of them still holds the model.
                short = await asyncio.wait_for(
                    asyncio.gather(*(one({"X-Deadline-Ms": "150"}) for _ in range(2))), 10)
                rec.open.set()
                return [await first, *short]

        rs = asyncio.run(go())
        codes = [r.status_code for r, _ in rs]
        assert codes == [200, 504, 504], codes
        assert "deadline" in rs[1][0].json()["detail"]
        assert all(0.15 <= dt < 1.0 for _, dt in rs[1:]), rs
        text = httpx.get(srv.url + "/metrics").text
        assert metric(text, "corrmamba_rejections_total", reason="deadline") == 2
        assert rec.batches == [[16]]  # the expired ones never ran


# --------------------------------------------------------------------------- clients, bench, settings, docs


def test_sync_client_numpy_results_and_errors(live, predictor):
    pix = scene(100, 9)
    want, _ = direct(predictor, pix.astype(np.float32).astype(np.float64))
    for use_binary in (True, False):
        with Client(live.url, use_binary=use_binary) as c:
            assert c.ready()
            r = c.filter(pix.astype(np.float32), K1=K1, K2=K2)
            assert r.probabilities.dtype == np.float32 and r.inliers.dtype == bool
            assert r.essential_matrix.shape == (3, 3)
            np.testing.assert_allclose(r.probabilities, want.probabilities, atol=1e-5)
            p = c.pose(pix.astype(np.float32), K1=K1, K2=K2, method="magsac")
            assert (p.R is None) == (p.pose_error is not None)
            if p.R is not None:
                assert p.R.shape == (3, 3) and p.pose_inliers.shape == (100,)
            with pytest.raises(ServiceError) as e:
                c.filter(pix[:5])
            assert e.value.status == 422 and e.value.field == "correspondences"
            assert c.model()["version"] == predictor.info.version


def test_bench_service_json_contract(live):
    cmd = [sys.executable, "-m", "model.cli", "bench", "service", "--url", live.url, "--clients", "4",
           "--n", "64", "--seconds", "1.5", "--warmup-s", "0.2", "--json"]
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    doc = json.loads(out.stdout.strip().splitlines()[-1])
    for key in ("clients", "n", "requests", "errors", "throughput_rps", "p50_ms", "p95_ms", "p99_ms"):
        assert key in doc
    assert doc["clients"] == 4 and doc["n"] == 64 and doc["requests"] > 0 and doc["errors"] == 0
    assert doc["p50_ms"] <= doc["p95_ms"] <= doc["p99_ms"]
    assert doc["batching"]["batches"] > 0


def test_settings_env_flags_and_docs(monkeypatch):
    s = Settings.from_env({"CORRMAMBA_MAX_BATCH_REQUESTS": "4", "CORRMAMBA_MAX_DELAY_MS": "1.5",
                           "CORRMAMBA_WEIGHTS": ""}, port=9000)
    assert (s.max_batch_requests, s.max_delay_ms, s.weights, s.port) == (4, 1.5, None, 9000)
    with pytest.raises(ValueError, match="CORRMAMBA_PORT"):
        Settings.from_env({"CORRMAMBA_PORT": "eighty"})
    with pytest.raises(ValueError, match="dtype"):
        Settings(dtype="fp16")
    import argparse

    from model.commands import serve
    from service.settings import settings_from_args

    parser = argparse.ArgumentParser()
    serve.add_arguments(parser)
    monkeypatch.setenv("CORRMAMBA_QUEUE_MAX_REQUESTS", "7")
    s = settings_from_args(parser.parse_args(["--max-batch", "1", "--port", "8123"]))
    assert (s.max_batch_requests, s.port, s.queue_max_requests) == (1, 8123, 7)
    assert cpu_limit() >= 1
    doc = (ROOT / "docs" / "service.md").read_text()
    assert settings_table() in doc  # the settings table in the docs is the generated one
    for name in METRIC_NAMES:
        assert name in doc
    assert "CMB1" in doc and "CMR1" in doc


def test_metrics_registries_are_per_app():
    a, b = ServiceMetrics(), ServiceMetrics()
    a.reject("invalid")
    assert b"corrmamba_rejections_total{reason=\"invalid\"} 1.0" in a.render()
    assert b"corrmamba_rejections_total{reason=\"invalid\"} 0.0" in b.render()


# --------------------------------------------------------------------------- OpenAPI fuzzing


def test_openapi_documents_both_bodies(client):
    spec = client.get("/openapi.json").json()
    for path, schema in (("/filter", "FilterRequest"), ("/pose", "PoseRequest")):
        content = spec["paths"][path]["post"]["requestBody"]["content"]
        assert content["application/json"]["schema"]["$ref"].endswith(schema)
        assert "CMB1" in content[binary.MEDIA_TYPE]["schema"]["description"]
        assert schema in spec["components"]["schemas"]
    assert spec["components"]["schemas"]["FilterRequest"].get("examples")


def test_schemathesis_finds_no_5xx(live):
    import schemathesis
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    schema = schemathesis.openapi.from_url(live.url + "/openapi.json")
    ops = [r.ok() for r in schema.get_all_operations()]
    assert {op.path for op in ops} >= {"/filter", "/pose", "/v1/model", "/readyz", "/metrics"}
    strategy = st.one_of(*[op.as_strategy() for op in ops])
    failures = []

    @given(case=strategy)
    @settings(max_examples=60, deadline=None, derandomize=True, database=None,
              suppress_health_check=list(HealthCheck))
    def run(case):
        # A generous deadline: a documented 504 for a 1 ms deadline on a busy machine is not a server error.
        r = case.call(base_url=live.url, timeout=60, headers={"X-Deadline-Ms": "300000"})
        if r.status_code >= 500:
            failures.append((case.operation.path, r.status_code, r.text[:200]))

    run()
    assert not failures, failures


def test_pose_with_image_sizes_only_estimates_the_focal_length(client):
    # Image sizes alone guess f = 639 for both views; /pose then estimates one focal length with the pose
    # (its accuracy on real pairs is in docs/model.md; on this synthetic motion it is poorly conditioned).
    pix = scene(300, 5, outliers=0.2)
    r = client.post("/pose", json={"correspondences": pix.tolist(), "image_size1": [640, 480],
                                   "image_size2": [640, 480], "ransac": {"method": "poselib"}})
    assert r.status_code == 200, r.text
    pose = r.json()["pose"]
    assert pose is not None and pose["method"] == "poselib_shared_focal"
    assert np.isfinite(pose["focal_px"]) and pose["focal_px"] > 0, pose["focal_px"]
    with_k = client.post("/pose", json={"correspondences": pix.tolist(), "K1": K1.tolist(), "K2": K2.tolist(),
                                        "ransac": {"method": "poselib"}}).json()["pose"]
    assert with_k["method"] == "poselib" and "focal_px" not in with_k  # known K: the calibrated estimator


def test_start_up_objects_are_frozen_out_of_the_collector(predictor):
    """Once the model is loaded, a full collection no longer walks start-up's objects; closing gives them back."""
    import gc

    with TestClient(create_app(Settings(), predictor=Recorder(predictor))) as c:
        wait_ready(c.get)
        assert gc.get_freeze_count() > 10000
    assert gc.get_freeze_count() == 0
