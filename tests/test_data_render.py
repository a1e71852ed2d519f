"""`corrmamba data render`: exact geometry of the renders, SIFT on them, labels, CLI and HDF5 output, and
the render profiles (the default one pinned to its original output)."""

from __future__ import annotations

import hashlib
import itertools
import json
import shlex
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest

from model.cli import main as cli_main
from model.commands import build_parser
from model.data.cameras import relative_pose, rotation_angle_deg, sample_intrinsics, sample_wide_baseline
from model.data.hdf5 import GROUPS, pair_rng
from model.data.render import (
    MIXED,
    PROFILE_NAMES,
    PROFILES,
    WIDE_SIZES,
    motion_blur,
    render_scene,
    resolve_profile,
    scene_pairs,
    surface_points,
    true3d_flags,
)
from model.data.scenes import kitchen_scene
from model.data.textures import (
    TEST_TEXTURES,
    TRAIN_TEXTURES,
    VAL_TEXTURES,
    facade_texture,
    load_texture,
    plain_texture,
    random_texture,
    stripe_texture,
    tile_texture,
)
from model.geometry import symmetric_epipolar_distance_np
from model.matching import match_images

# Fingerprints of the default profile, recorded with the code before render profiles existed. SAMPLING
# covers every random draw (scene, cameras, rng state afterwards) and is machine-independent; the full
# outputs also go through OpenCV's float kernels and SIFT, so they are pinned for the OpenCV build they
# were recorded with.
SAMPLING_PIN = {
    (1234, 1, 3): "1c778c0f330c9d0b4976490cd0b7936052ad88c4a05c21027f09cbb6191d1b71",
    (5, 0, 5): "4606e701ce34de208334a8a0caf7df4dadd62a144994d0b718e435c02c441b78",
}
# The full outputs (renders, SIFT, matches) go through OpenCV's float kernels, whose SIMD dispatch differs
# between CPUs: they are compared with the summaries recorded with the code before render profiles existed
# (tests/fixtures/render_default.json), the geometry exactly and the matching within tolerances.
RENDER_SUMMARIES = json.loads((Path(__file__).parent / "fixtures" / "render_default.json").read_text())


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


def _summary(x, ys, R, t, true3d, K1, K2) -> dict:
    return {"n": len(x), "inliers": float(np.mean(ys < 1e-4)), "true3d": float(np.mean(true3d)),
            "geometry": np.concatenate([np.ravel(R), np.ravel(t), np.ravel(K1), np.ravel(K2)]).tolist()}


def _records_summary(recs) -> list[dict]:
    return [_summary(r.x, r.ys, r.R, r.t, r.true3d, r.K1, r.K2) for r in recs]


def _h5_summary(path) -> list[dict]:
    with h5py.File(path, "r") as f:
        out = []
        for k in sorted(f["xs"].keys(), key=int):
            K = [np.array([[f[f"f{i}s"][k][()], 0, f[f"cx{i}s"][k][()]], [0, f[f"f{i}s"][k][()], f[f"cy{i}s"][k][()]],
                           [0, 0, 1]]) for i in (1, 2)]
            out.append(_summary(f["xs"][k][()][0], f["ys"][k][()][:, 0], f["Rs"][k][()], f["ts"][k][()],
                                f["true3d"][k][()][:, 0], *K))
        return out


def _assert_like(got: list[dict], want: list[dict]) -> None:
    """The same pairs: geometry (sampled, machine-independent) to 1e-9; match counts within 5 % and the
    inlier and same-point fractions within 0.05 (SIFT's float kernels round differently per CPU)."""
    assert len(got) == len(want)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_allclose(g["geometry"], w["geometry"], rtol=1e-9, atol=1e-9)
        assert abs(g["n"] - w["n"]) <= max(10, 0.05 * w["n"])
        assert abs(g["inliers"] - w["inliers"]) <= 0.05 and abs(g["true3d"] - w["true3d"]) <= 0.05


def _r6(a) -> bytes:
    return (np.round(np.asarray(a, np.float64), 6) + 0.0).tobytes()  # + 0.0: no −0.0


@pytest.mark.parametrize("seed,index,views", list(SAMPLING_PIN))
def test_default_profile_samples_as_before(seed, index, views):
    rng = pair_rng(seed, index)
    sc = render_scene(rng, "train", views)  # no profile given: the default
    h = hashlib.sha256()
    for pl in sc.planes:
        h.update(_r6(np.concatenate([pl.P0, pl.U, pl.V, [pl.texel]])))
        h.update(repr(pl.tex.shape).encode())
    for v in sc.views:
        h.update(_r6(v.cam.K))
        h.update(_r6(v.cam.R))
        h.update(_r6(v.cam.t))
        h.update(repr((v.cam.width, v.cam.height)).encode())
    h.update(json.dumps(rng.bit_generator.state, sort_keys=True).encode())  # every draw, photometric too
    assert sc.profile == "default"
    assert h.hexdigest() == SAMPLING_PIN[(seed, index, views)]


def test_default_profile_first_pairs_unchanged(pairs):
    _assert_like(_records_summary(pairs), RENDER_SUMMARIES["scene_pairs(77, 3, train, 3)"])


def test_same_seed_same_pairs(pairs):
    again = scene_pairs(77, 3, "train", 3, min_true=15)
    assert len(again) == len(pairs)
    for a, b in zip(pairs, again, strict=True):
        for key in ("x", "ys", "R", "t", "ratios", "mutual", "true3d"):
            np.testing.assert_array_equal(getattr(a, key), getattr(b, key))


def test_test_split_textures_are_held_out():
    assert not set(TEST_TEXTURES) & set(TRAIN_TEXTURES)
    assert not set(VAL_TEXTURES) & (set(TRAIN_TEXTURES) | set(TEST_TEXTURES))


def _check_oanet_file(out, n: int) -> None:
    with h5py.File(out, "r") as f:
        assert set(f.keys()) == {*GROUPS, "true3d"}
        for g in f:
            assert sorted(f[g].keys(), key=int) == [str(i) for i in range(n)]
        for k in f["xs"]:
            x, ys = f["xs"][k][()][0], f["ys"][k][()][:, 0]
            assert 8 <= len(x) <= 2000
            np.testing.assert_allclose(
                symmetric_epipolar_distance_np(x, f["Rs"][k][()], f["ts"][k][()]), ys, rtol=1e-9)
            r = f["ratios"][k][()]
            assert np.all((r > 0) & (r <= 1))


def _render_cli(out, capsys, pairs: int, seed: int, views: int, *extra: str) -> dict:
    argv = ["data", "render", "--out", str(out), "--pairs", str(pairs), "--seed", str(seed), "--views", str(views),
            "--workers", "1", *extra, "--json"]
    assert cli_main(argv) == 0
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_cli_render_writes_oanet_file(tmp_path, capsys):
    out = tmp_path / "r.h5"
    summary = _render_cli(out, capsys, 3, 5, 3, "--split", "test")
    assert summary["pairs"] == 3 and summary["split"] == "test" and 0 < summary["mean_inlier_ratio"] < 1
    assert summary["profile"] == "default"
    _check_oanet_file(out, 3)
    _assert_like(_h5_summary(out), RENDER_SUMMARIES["render --pairs 3 --seed 5 --views 3 --split test"])
    # The file records the command that remakes it, every option spelled out (what `ship` writes to the card).
    with h5py.File(out, "r") as f:
        assert f.attrs["source"] == "corrmamba data render" and f.attrs["split"] == "test"
        argv = shlex.split(f.attrs["command"])
    assert argv[0] == "corrmamba"
    recorded = vars(build_parser(argv[1:]).parse_args(argv[1:]))
    called = vars(build_parser(["data", "render"]).parse_args(
        ["data", "render", "--out", str(out), "--pairs", "3", "--seed", "5", "--views", "3", "--split", "test"]))
    assert {k: v for k, v in recorded.items() if k not in ("workers", "json")} == \
        {k: v for k, v in called.items() if k not in ("workers", "json")}


def test_cli_mixed_profile_writes_the_same_layout(tmp_path, capsys):
    out = tmp_path / "m.h5"
    summary = _render_cli(out, capsys, 2, 3, 2, "--profile", "mixed")
    assert summary["pairs"] == 2 and summary["profile"] == "mixed"
    _check_oanet_file(out, 2)


def test_profile_option_is_validated(capsys):
    args = build_parser(["data", "render"]).parse_args(["data", "render", "--out", "x.h5", "--pairs", "1"])
    assert args.profile == "default"
    with pytest.raises(SystemExit) as exc:
        cli_main(["data", "render", "--out", "x.h5", "--pairs", "1", "--profile", "cave"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "--profile" in err and "invalid choice: 'cave'" in err
    with pytest.raises(ValueError, match="unknown render profile 'cave'"):
        resolve_profile(np.random.default_rng(0), "cave")


# --------------------------------------------------------------------------- profiles


@pytest.mark.parametrize("profile", [p for p in PROFILE_NAMES if p != "default"])
def test_profile_renders_valid_labelled_pairs(profile):
    recs = []
    for index in range(4):  # a scene may have no overlapping pair; a few scenes give a couple of pairs
        recs += scene_pairs(21, index, "train", 3, min_true=15, profile=profile)
        if len(recs) >= 2:
            break
    assert len(recs) >= 2
    for rec in recs:
        assert 8 <= len(rec.x) <= 2000
        np.testing.assert_allclose(symmetric_epipolar_distance_np(rec.x, rec.R, rec.t), rec.ys, rtol=1e-9)
        t3 = rec.true3d
        assert t3.sum() >= 15
        assert np.mean(rec.ys[t3] < 1e-4) > 0.95  # same 3D point ⇒ on the epipolar line
        assert np.mean(rec.ys[~t3] >= 1e-4) > 0.8
        assert np.median(rec.ratios[t3]) < np.median(rec.ratios[~t3])


def test_mixed_draws_every_profile_per_scene():
    drawn = {resolve_profile(pair_rng(3, i), "mixed") for i in range(60)}
    assert drawn == set(MIXED) == set(PROFILES) - {"kitchen"}  # kept as before kitchen existed
    sc = render_scene(pair_rng(3, 0), "train", 2, "mixed")
    assert sc.profile == resolve_profile(pair_rng(3, 0), "mixed")


def _camera_sets(profile: str, n_sets: int, n_views: int = 5):
    """Cameras of ``n_sets`` scenes of a profile, without textures or rendering."""
    pr = PROFILES[profile]
    rng = np.random.default_rng(7)
    for _ in range(n_sets):
        K, w, h = sample_intrinsics(rng, pr.sizes, pr.f_range, pr.fov_deg)
        yield pr.cameras(rng, K, w, h, float(rng.uniform(1.0, 6.0)), n_views)


def _pair_rotations(cams):
    for a, b in itertools.combinations(cams, 2):
        yield relative_pose(a, b)[0]


def test_indoor_views_differ_by_strong_roll():
    rolls = np.array([abs(np.degrees(np.arctan2(R[1, 0], R[0, 0])))
                      for cams in _camera_sets("indoor", 60) for R in _pair_rotations(cams)])
    assert np.mean(rolls > 20) > 0.1 and rolls.max() > 30  # handheld: often strongly turned
    assert rolls.max() < 50  # two views ±20° about a common tilt, plus the gaze change
    default = np.array([abs(np.degrees(np.arctan2(R[1, 0], R[0, 0])))
                        for cams in _camera_sets("default", 60) for R in _pair_rotations(cams)])
    assert np.mean(default > 20) < 0.05


def test_object_views_orbit_within_30_degrees():
    rot = np.array([rotation_angle_deg(R) for cams in _camera_sets("object", 60) for R in _pair_rotations(cams)])
    assert rot.max() <= 30.0 + 1e-9
    assert np.median(rot) > 8  # a real viewpoint change, not a jitter
    pr, rng = PROFILES["object"], np.random.default_rng(8)
    for depth in (0.5, 1.0, 1.5):  # every view looks at the object, centred on (0, 0, depth)
        K, w, h = sample_intrinsics(rng, pr.sizes, pr.f_range, pr.fov_deg)
        for c in pr.cameras(rng, K, w, h, depth, 5):
            ray = np.array([0.0, 0.0, depth]) - c.center()
            assert c.R[2] @ ray > np.cos(np.radians(10)) * np.linalg.norm(ray)


def test_facade_textures_are_periodic():
    def corr(t: np.ndarray, shift: int, axis: int) -> float:
        a, b = (t[:, :-shift], t[:, shift:]) if axis else (t[:-shift], t[shift:])
        return float(np.corrcoef(a.ravel(), b.ravel())[0, 1])

    at_period, photo = [], []
    for seed in range(6):
        rng = np.random.default_rng(seed)
        tex = facade_texture(rng, "train", (400, 640), grid=(5, 8))  # bays 80 × 80 texels
        for axis in (0, 1):
            at_period.append(corr(tex, 80, axis))
            assert at_period[-1] - corr(tex, 40, axis) > 0.3  # windows line up at the bay, not between
        photo.append(corr(random_texture(rng, "train", (400, 640)), 80, 1))
    assert np.mean(at_period) > 0.8 and min(at_period) > 0.6
    assert np.mean(photo) < np.mean(at_period) - 0.2


def test_tile_textures_repeat_at_the_tile():
    rng = np.random.default_rng(4)
    tex = tile_texture(rng, "train", (300, 600), grid=(6, 12))  # tiles 50 × 50 texels
    lag = lambda k: float(np.corrcoef(tex[:, :-k].ravel(), tex[:, k:].ravel())[0, 1])  # noqa: E731
    assert lag(50) > 0.7 and lag(50) - lag(25) > 0.2  # grout lines line up a tile apart, not between


def test_stripe_textures_repeat_along_one_axis():
    for seed in range(6):
        tex = stripe_texture(np.random.default_rng(seed), "train", (200, 300))
        across = min(np.std(tex, axis=1).mean(), np.std(tex, axis=0).mean())  # along the stripes: flat
        assert across < 0.5 * max(np.std(tex, axis=1).mean(), np.std(tex, axis=0).mean())


def test_kitchen_views_look_down_at_the_table():
    down = []
    for i in range(20):
        planes, depth, _ = kitchen_scene(pair_rng(11, i), "train", 500.0)
        floor, top = planes[0], planes[1]  # the upright frame's first two planes: floor and table top
        down.append(np.degrees(np.arcsin(-floor.normal[2])))  # optical axis below the horizon, degrees
        assert abs(floor.normal @ top.normal) > 1 - 1e-9  # the table top is level with the floor
        assert 0.5 < depth < 6.0
    down = np.array(down)
    assert down.min() > -5 and np.mean(down > 20) > 0.4  # at the table from above, or level at the counter


def test_facade_cameras_have_wide_baselines_at_eye_height():
    rng = np.random.default_rng(1)
    for _ in range(50):
        R, t = sample_wide_baseline(rng, 20.0)
        c = -R.T @ t
        assert np.linalg.norm(c) >= 0.15 * 20.0 and abs(c[1]) <= 1.0
        assert rotation_angle_deg(R) <= 40.0


def test_plain_textures_are_weakly_textured():
    def grad(t: np.ndarray) -> float:
        return float(np.mean(np.hypot(cv2.Sobel(t, cv2.CV_32F, 1, 0), cv2.Sobel(t, cv2.CV_32F, 0, 1))))

    rng = np.random.default_rng(2)
    plain = sum(grad(plain_texture(rng, "train", (480, 640))) for _ in range(6))
    photo = sum(grad(random_texture(rng, "train", (480, 640))) for _ in range(6))
    assert plain < 0.25 * photo


def test_motion_blur_spreads_along_its_direction():
    img = np.zeros((31, 31), np.float32)
    img[15, 15] = 1.0
    horizontal, vertical = motion_blur(img, 9, 0.0), motion_blur(img, 9, 90.0)
    assert np.isclose(horizontal.sum(), 1.0, atol=1e-4)
    assert np.count_nonzero(horizontal[15] > 1e-3) == 9 and np.count_nonzero(horizontal[:, 15] > 1e-3) == 1
    assert np.count_nonzero(vertical[:, 15] > 1e-3) == 9 and np.count_nonzero(vertical[15] > 1e-3) == 1


def test_wide_profile_spans_focal_lengths_and_shapes():
    pr = PROFILES["wide"]
    rng = np.random.default_rng(4)
    draws = [sample_intrinsics(rng, pr.sizes, pr.f_range, pr.fov_deg) for _ in range(400)]
    fov = np.array([np.degrees(2 * np.arctan(w / 2 / K[0, 0])) for K, w, _ in draws])
    assert fov.min() < 35 and fov.max() > 95
    assert any(h > w for _, w, h in draws) and any(w / h > 1.7 for _, w, h in draws)
    assert max(w * h for w, h in WIDE_SIZES) <= 0.6e6  # SIFT time stays near the default profile's


def test_val_textures_are_fixed_images():
    load_texture.cache_clear()
    a = load_texture("binary_blobs")
    load_texture.cache_clear()
    assert np.array_equal(a, load_texture("binary_blobs"))  # generated at random unless seeded
