"""Every answer validates against the model its route declares (service/schemas.py): /filter and /pose with
JSON and binary bodies (the binary answer decoded), a pose with an estimated focal length and one that failed,
/v1/model, and each error status a route lists. The response models forbid undeclared fields, so a field
the service writes but the schema lacks fails here."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from fastapi.testclient import TestClient
from pydantic import BaseModel, ValidationError
from test_service import wait_ready

from model import geometry
from service import binary, schemas
from service.app import create_app
from service.schemas import Pose, PoseResponse, pose_document
from service.settings import Settings

from conftest import K1, K2
from conftest import pixel_scene as scene

pytestmark = pytest.mark.timeout(300)


@pytest.fixture(scope="module")
def app(predictor):
    app = create_app(Settings(max_correspondences=512), predictor=predictor)
    with TestClient(app) as c:
        wait_ready(c.get)
        app.state.client = c
        yield app


def _declared(app, path: str, status: int) -> type[BaseModel]:
    """The model the route declares for ``status`` in the service's OpenAPI document: its response_model
    for 200, else the error it lists."""
    (op,) = app.openapi()["paths"][path].values()
    assert str(status) in op["responses"], f"{path} answered {status}, which it does not declare"
    ref = op["responses"][str(status)]["content"]["application/json"]["schema"]["$ref"]
    return getattr(schemas, ref.rsplit("/", 1)[1])


def _check(app, path: str, r) -> dict:
    """The answer as the client reads it, validated strictly against its declared model."""
    model = _declared(app, path, r.status_code)
    if r.headers["content-type"] == binary.MEDIA_TYPE:
        doc = binary._jsonable(binary.decode_response(r.content))
        model.model_validate(doc, strict=True)
    else:
        doc = r.json()
        model.model_validate_json(r.content, strict=True)
    return doc


def _body(n: int = 64, seed: int = 0, **extra) -> dict:
    return {"correspondences": scene(n, seed).tolist(), **extra}


CALIBRATED = {"K1": K1.tolist(), "K2": K2.tolist()}
SIZES = {"image_size1": [640, 480], "image_size2": [640, 480]}


@pytest.mark.parametrize("path", ["/filter", "/pose"])
@pytest.mark.parametrize("side", ["K", "sizes", "normalized"])
def test_json_and_binary_answers_validate(app, path, side):
    c = app.state.client
    rng = np.random.default_rng(1)
    pix = scene(64, 2)
    meta = {"K": CALIBRATED, "sizes": SIZES, "normalized": {}}[side]
    x = geometry.normalize_correspondences(pix, K1, K2) if side == "normalized" else pix
    ratios, mutual = rng.uniform(0, 1, 64), rng.random(64) > 0.3
    doc = _check(app, path, c.post(path, json={"correspondences": x.tolist(), "ratios": ratios.tolist(),
                                              "mutual": mutual.tolist(), **meta}))
    body = binary.encode_request(x.astype(np.float32), ratios=ratios.astype(np.float32), mutual=mutual, **meta)
    r = c.post(path, content=body, headers={"content-type": binary.MEDIA_TYPE, "accept": binary.MEDIA_TYPE})
    assert r.headers["content-type"] == binary.MEDIA_TYPE
    assert _check(app, path, r)["probabilities"] == pytest.approx(doc["probabilities"], abs=1e-4)  # f32 input
    if path == "/pose":
        assert doc["pose"] is not None, doc["pose_error"]
        # Image sizes only: the focal length is estimated with the pose and reported.
        assert ("focal_px" in doc["pose"]) == (side == "sizes"), doc["pose"]


def test_a_pose_that_failed_validates(app):
    # Eight copies of one point: the filter answers, MAGSAC++ finds no pose.
    r = app.state.client.post("/pose", json={"correspondences": [[0.1, 0.2, 0.1, 0.2]] * 8,
                                             "ransac": {"method": "magsac"}})
    doc = _check(app, "/pose", r)
    assert doc["pose"] is None and doc["pose_error"], doc


def test_model_info_validates(app):
    doc = _check(app, "/v1/model", app.state.client.get("/v1/model"))
    assert doc["pose_rule"] in ("filter", "pick")


@pytest.mark.parametrize("case", ["422", "413", "415", "504"])
def test_errors_validate(app, case):
    c = app.state.client
    if case == "422":
        r = c.post("/filter", json={"correspondences": [[1.0, 2.0, 3.0]] * 8})
    elif case == "413":
        r = c.post("/filter", json=_body(600))
    elif case == "415":
        r = c.post("/filter", content=b"x", headers={"content-type": "text/plain"})
    else:  # 1 ms cannot cover reading, parsing and a forward
        r = c.post("/pose", json=_body(**CALIBRATED), headers={"x-deadline-ms": "1"})
    assert r.status_code == int(case), r.text
    path = "/pose" if case == "504" else "/filter"
    assert _check(app, path, r)["detail"]


class _Unready:
    """The predictor, whose warm-up waits for ``go``: the service stays not ready until then."""

    def __init__(self, p) -> None:
        self.p, self.info, self.go = p, p.info, threading.Event()

    def warmup(self) -> None:
        self.go.wait(60)

    def predict(self, sets):
        return self.p.predict(sets)


def test_refusals_validate(predictor):
    unready = _Unready(predictor)
    app = create_app(Settings(), predictor=unready)
    with TestClient(app) as c:
        try:
            refused = [(path, c.post(path, json=_body())) for path in ("/filter", "/pose")]
            refused.append(("/v1/model", c.get("/v1/model")))
        finally:
            unready.go.set()
        wait_ready(c.get)
        app.state.service.begin_drain()  # shutting down: /filter and /pose are refused
        refused += [(path, c.post(path, json=_body())) for path in ("/filter", "/pose")]
    for path, r in refused:
        assert r.status_code == 503 and r.headers["retry-after"], (path, r.text)
        _check(app, path, r)
    assert [r.json()["detail"] for _, r in refused] == ["model not ready"] * 3 + ["server is shutting down"] * 2


def test_the_models_refuse_undeclared_fields():
    # What the check relies on: a pose document with a field the schema lacks is invalid.
    pose = {"R": np.eye(3).tolist(), "t": [1.0, 0.0, 0.0], "inliers": [True] * 8, "num_inliers": 8,
            "method": "poselib", "input": "filtered"}
    Pose.model_validate(pose, strict=True)
    with pytest.raises(ValidationError):
        Pose.model_validate({**pose, "scale": 1.0}, strict=True)
    from model.pipeline import PoseResult

    failed = PoseResult(None, None, None, np.zeros(8, bool), np.ones(8, bool), False, "poselib", "no pose")
    doc = {"probabilities": [0.5] * 8, "inliers": [False] * 8, "num_inliers": 0,
           "essential_matrix": np.eye(3).tolist(), "model_version": "v", **pose_document(failed, None)}
    PoseResponse.model_validate(doc, strict=True)
