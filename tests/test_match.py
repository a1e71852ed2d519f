"""`corrmamba match` and the drawing helpers, on a synthetic pair (a photo and a homography-warped copy)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from skimage import data

from model import geometry
from model.cli import main as cli_main
from model.commands.match import parse_intrinsics
from model.pairs import find_pair
from model.pipeline import MIN_CORRESPONDENCES
from model.viz import GREEN, RED, draw_matches, draw_order, rank_colors
from service.schemas import PoseResponse

POSE_KEYS = {"probabilities", "inliers", "num_inliers", "essential_matrix", "model_version", "pose", "pose_error"}


@pytest.fixture(scope="module")
def image_pair(tmp_path_factory):
    """Astronaut photo (bundled with scikit-image) as a plane seen by camera 1, and its view from camera 2
    (homography induced by the plane and a known pose), with a pairs-with-GT file listing the pair."""
    d = tmp_path_factory.mktemp("pair")
    img1 = cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2BGR)
    img1 = cv2.resize(img1, (384, 384), interpolation=cv2.INTER_AREA)
    K = geometry.intrinsics_matrix(400.0, 400.0, 192.0, 192.0)
    R = geometry.angle_axis_to_rotation(np.array([0.02, -0.06, 0.03]))
    t = np.array([0.08, -0.02, 0.03])
    # Plane z = 1 in camera 1: X2 = (R + t n^T / d) X1 with n = (0, 0, 1), d = 1.
    H = K @ (R + np.outer(t, [0.0, 0.0, 1.0])) @ np.linalg.inv(K)
    img2 = cv2.warpPerspective(img1, H / H[2, 2], (384, 384), borderMode=cv2.BORDER_REFLECT)
    cv2.imwrite(str(d / "a.png"), img1)
    cv2.imwrite(str(d / "b.png"), img2)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    nums = np.concatenate([K.ravel(), K.ravel(), T.ravel()])
    (d / "pairs.txt").write_text("a.png b.png 0 0 " + " ".join(f"{v:.12g}" for v in nums) + "\n")
    return d / "a.png", d / "b.png", d / "pairs.txt"


def _has_color(img: np.ndarray, bgr: tuple[int, int, int], tol: int = 40) -> bool:
    return bool(np.any(np.all(np.abs(img.astype(int) - np.array(bgr)) < tol, axis=-1)))


def test_match_writes_pictures_and_pose_json(image_pair, tmp_path, capsys):
    a, b, _ = image_pair
    out, order = tmp_path / "viz.png", tmp_path / "order.png"
    rc = cli_main(["match", "--threads", "1", str(a), str(b), "--out", str(out), "--order-out", str(order),
                   "--json", "--max-keypoints", "300"])
    assert rc == 0
    doc = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert POSE_KEYS <= set(doc)
    PoseResponse.model_validate({k: doc[k] for k in POSE_KEYS}, strict=True)  # the /pose fields, as /pose has them
    n = doc["num_matches"]
    assert n > 50
    assert len(doc["probabilities"]) == n == len(doc["inliers"]) == len(doc["correspondences"])
    assert doc["num_inliers"] == sum(doc["inliers"])
    assert np.array(doc["essential_matrix"]).shape == (3, 3)
    assert all(0.0 <= p <= 1.0 for p in doc["probabilities"])
    # A warped photo is an easy pair: the filter -> pose rule finds a pose, in the /pose response's shape.
    assert doc["pose"] is not None and doc["pose_error"] is None, doc["pose_error"]
    assert set(doc["pose"]) == {"R", "t", "inliers", "num_inliers", "method", "input"}
    assert doc["pose"]["method"] == "magsac"
    R = np.array(doc["pose"]["R"])
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-6)
    assert len(doc["pose"]["inliers"]) == n and doc["pose"]["num_inliers"] == sum(doc["pose"]["inliers"]) > 0
    if doc["pose"]["input"] in ("filtered", "agreeing"):  # the estimator only saw (part of) what was kept
        assert doc["num_inliers"] >= MIN_CORRESPONDENCES
        assert all(f for f, p in zip(doc["inliers"], doc["pose"]["inliers"], strict=True) if p)
    else:  # too few kept: the estimator saw every match
        assert doc["pose"]["input"] == "all" and doc["num_inliers"] < MIN_CORRESPONDENCES
    # Pseudo-intrinsics from the image size: f = max(w, h) - 1, centre of the image.
    np.testing.assert_allclose(doc["K1"], [[383, 0, 191.5], [0, 383, 191.5], [0, 0, 1]])
    viz = cv2.imread(str(out))
    assert viz.shape == (384, 384 + 10 + 384, 3)
    if doc["num_inliers"]:
        assert _has_color(viz, GREEN)
    if doc["num_inliers"] < n:
        assert _has_color(viz, (60, 60, 230), tol=60)  # translucent red lines
    assert cv2.imread(str(order)).shape == viz.shape


def test_match_with_intrinsics_and_poselib(image_pair, tmp_path, capsys):
    a, b, _ = image_pair
    rc = cli_main(["match", "--threads", "1", str(a), str(b), "--K1", "400,400,192,192", "--method",
                   "poselib", "--threshold=-1e9", "--max-keypoints", "300", "--coords-only", "--json"])
    assert rc == 0
    doc = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    # A threshold below every logit keeps every match, so the estimator runs on all of them.
    assert doc["num_inliers"] == doc["num_matches"]
    assert doc["pose"] is not None and doc["pose"]["num_inliers"] >= 5
    np.testing.assert_allclose(doc["K2"], doc["K1"])
    assert doc["K1"][0][0] == 400.0


@pytest.mark.parametrize("order", ["forward", "reversed"])
def test_match_with_gt_pairs_file(image_pair, tmp_path, capsys, order):
    a, b, pairs = image_pair
    first, second = (a, b) if order == "forward" else (b, a)
    out = tmp_path / "gt.png"
    rc = cli_main(["match", "--threads", "1", str(first), str(second), "--gt", str(pairs), "--out", str(out),
                   "--json", "--max-keypoints", "400", "--threshold=-1e9", "--method", "poselib"])
    assert rc == 0
    doc = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert doc["K1"][0][0] == 400.0 and doc["K2"][1][2] == 192.0  # intrinsics from the pairs file
    g = doc["gt"]
    # SIFT on a warped copy: most NN matches are right, which only holds when the GT (inverted for the
    # reversed order) is applied in the right direction.
    assert g["num_correct"] > 0.5 * doc["num_matches"]
    assert g["precision"] == pytest.approx(100.0 * g["num_correct"] / doc["num_matches"])  # all kept
    # A plane seen twice: MAGSAC's five-point E can pick the mirror solution; poselib's refined pose is exact.
    assert g["pose_error_deg"] < 2.0, g
    assert cv2.imread(str(out)) is not None
    with pytest.raises(ValueError, match="not listed"):
        find_pair(pairs, a, a)


def test_match_bad_input_fails_with_reason(image_pair, tmp_path, capsys):
    a, _, _ = image_pair
    assert cli_main(["match", str(a), str(tmp_path / "missing.png"), "--json"]) != 0
    assert "cannot read image" in capsys.readouterr().err
    assert cli_main(["match", str(a), str(a), "--K1", "1,2,3"]) != 0
    assert "fx,fy,cx,cy" in capsys.readouterr().err


def test_parse_intrinsics():
    K = parse_intrinsics("500,510,320,240")
    np.testing.assert_allclose(K, [[500, 0, 320], [0, 510, 240], [0, 0, 1]])
    assert parse_intrinsics("1 0 2 0 1 3 0 0 1")[1, 2] == 3.0
    with pytest.raises(ValueError, match="singular"):
        parse_intrinsics("0,0,1,1")


def test_draw_matches_colours_inliers_and_outliers():
    img = np.full((60, 80), 128, np.uint8)
    pix = np.array([[10, 10, 70, 50], [10, 50, 70, 55]], dtype=float)
    canvas = draw_matches(img, img, pix, np.array([True, False]))
    assert canvas.shape == (60, 170, 3)
    # Midpoint of the inlier line (image 2 starts at x = 90): green; of the outlier line: reddish.
    mid_in = canvas[30, (10 + 160) // 2].astype(int)
    assert mid_in[1] > 150 and mid_in[2] < 100
    only_out = draw_matches(img, img, pix[1:], np.array([False]))
    assert _has_color(only_out, RED, tol=80) and not _has_color(only_out, GREEN, tol=40)
    with pytest.raises(ValueError):
        draw_matches(img, img, pix, np.array([True]))
    wide = np.zeros((20, 100), np.uint8)  # wider than twice its height: stacked top/bottom
    assert draw_matches(wide, wide, pix, np.array([True, False])).shape == (50, 100, 3)
    assert draw_matches(wide, wide, pix, np.array([True, False]), vertical=False).shape == (20, 210, 3)


def test_draw_order_and_rank_colors():
    img = np.zeros((80, 80, 3), np.uint8)
    pix = np.array([[10, 40, 10, 40], [40, 60, 40, 60], [70, 70, 70, 70]], dtype=float)
    order = np.array([2, 0, 1])
    c = rank_colors(3).astype(int)
    dots = draw_order(img, img, pix, order, n_path=1).astype(int)  # no path lines: clean dots
    # Each keypoint carries its rank's colour: input 2 is visited first, input 1 last.
    assert np.abs(dots[70, 70] - c[0]).max() < 30
    assert np.abs(dots[40, 10] - c[1]).max() < 30
    assert np.abs(dots[60, 40] - c[2]).max() < 30
    path = draw_order(img, img, pix, order, n_path=3).astype(int)
    assert np.abs(path[55, 40] - c[0]).max() < 60  # midpoint of the first segment (70,70) -> (10,40)
    with pytest.raises(ValueError, match="permutation"):
        draw_order(img, img, pix, np.array([0, 0, 1]))
