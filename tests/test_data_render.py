"""`corrmamba data render`: exact geometry of the renders, SIFT on them, labels, CLI and HDF5 output."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from model.cli import main as cli_main
from model.data.cameras import relative_pose
from model.data.hdf5 import pair_rng
from model.data.render import render_scene, scene_pairs, surface_points, true3d_flags
from model.data.textures import TEST_TEXTURES, TRAIN_TEXTURES, VAL_TEXTURES
from model.geometry import symmetric_epipolar_distance_np
from model.matching import match_images


@pytest.fixture(scope="module")
def scene():
    return render_scene(pair_rng(1234, 1), "train", 3)


def test_renders_are_textured_images(scene):
    for v in scene.views:
        assert v.image.dtype == np.uint8 and v.image.shape == (v.cam.height, v.cam.width)
        assert v.image.std() > 10  # photo texture, not a flat fill
        assert (v.label >= 0).mean() > 0.3  # most pixels see a plane


def test_sift_matches_on_render_and_exact_geometry(scene):
    best = None
    for i, j in ((0, 1), (0, 2), (1, 2)):  # a random scene: use the pair of views that overlaps most
        v1, v2 = scene.views[i], scene.views[j]
        pm = match_images(v1.image, v2.image)
        assert len(pm) > 200
        t3 = true3d_flags(scene.planes, v1, v2, pm.matches)
        if best is None or t3.sum() > best[3].sum():
            best = (v1, v2, pm, t3)
    v1, v2, pm, t3 = best
    assert t3.sum() >= 15  # real SIFT matches land on the same surface point
    # Pose convention X2 = R·X1 + t, checked by transforming the 3D surface points directly.
    R, t = relative_pose(v1.cam, v2.cam)
    X, _ = surface_points(scene.planes, v1, pm.matches[t3, :2])
    X1 = X @ v1.cam.R.T + v1.cam.t
    X2 = X1 @ R.T + t
    proj = X2[:, :2] / X2[:, 2:] @ v2.cam.K[:2, :2].T + v2.cam.K[:2, 2]
    assert np.median(np.linalg.norm(proj - pm.matches[t3, 2:], axis=1)) < 1.5


@pytest.fixture(scope="module")
def pairs():
    return scene_pairs(77, 3, "train", 3, min_true=15)


def test_pairs_gt_inliers_satisfy_epipolar_constraint_outliers_do_not(pairs):
    recs = pairs
    assert recs, "no pair with overlap"
    for rec in recs:
        np.testing.assert_allclose(symmetric_epipolar_distance_np(rec.x, rec.R, rec.t), rec.ys, rtol=1e-9)
        t3 = rec.true3d
        assert t3.sum() >= 15
        assert np.mean(rec.ys[t3] < 1e-4) > 0.95  # same 3D point ⇒ on the epipolar line
        assert np.mean(rec.ys[~t3] >= 1e-4) > 0.8  # wrong matches rarely are
        # Real descriptor statistics: true matches have lower ratios and are mutual more often.
        assert np.median(rec.ratios[t3]) < np.median(rec.ratios[~t3])
        assert rec.mutual[t3].mean() > rec.mutual[~t3].mean()


def test_same_seed_same_pairs(pairs):
    again = scene_pairs(77, 3, "train", 3, min_true=15)
    assert len(again) == len(pairs)
    for a, b in zip(pairs, again, strict=True):
        for key in ("x", "ys", "R", "t", "ratios", "mutual", "true3d"):
            np.testing.assert_array_equal(getattr(a, key), getattr(b, key))


def test_test_split_textures_are_held_out():
    assert not set(TEST_TEXTURES) & set(TRAIN_TEXTURES)
    assert not set(VAL_TEXTURES) & (set(TRAIN_TEXTURES) | set(TEST_TEXTURES))


def test_cli_render_writes_oanet_file(tmp_path, capsys):
    out = tmp_path / "r.h5"
    argv = ["data", "render", "--out", str(out), "--pairs", "3", "--seed", "5", "--views", "3",
            "--workers", "1", "--split", "test", "--json"]
    assert cli_main(argv) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["pairs"] == 3 and summary["split"] == "test" and 0 < summary["mean_inlier_ratio"] < 1
    with h5py.File(out, "r") as f:
        for g in ("xs", "ys", "Rs", "ts", "ratios", "mutuals", "true3d", "cx1s", "cy1s", "f1s", "f2s"):
            assert sorted(f[g].keys()) == ["0", "1", "2"]
        for k in f["xs"]:
            x, ys = f["xs"][k][()][0], f["ys"][k][()][:, 0]
            assert 8 <= len(x) <= 2000
            np.testing.assert_allclose(
                symmetric_epipolar_distance_np(x, f["Rs"][k][()], f["ts"][k][()]), ys, rtol=1e-9)
            r = f["ratios"][k][()]
            assert np.all((r > 0) & (r <= 1))
