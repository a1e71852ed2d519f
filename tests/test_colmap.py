"""COLMAP backend: CorrMamba's verification written into a COLMAP database and mapped by pycolmap.

The integration tests use the first 10 frames of ../shared/data/realpairs/kitti_seq1 (skipped when absent)
with SIFT capped at 1000 features; the unit tests need only pycolmap.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pycolmap = pytest.importorskip("pycolmap", reason="pycolmap not installed (pip install -e '.[colmap]')")

from model import colmap, geometry  # noqa: E402
from model.commands.colmap import filter_over_http  # noqa: E402
from model.matching import nn_match  # noqa: E402
from model.pairs import GTPair  # noqa: E402

from conftest import LiveServer  # noqa: E402

KITTI = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "realpairs" / "kitti_seq1"
FRAMES = 10


def _random_rotation(rng: np.random.Generator, scale: float = 0.3) -> np.ndarray:
    return geometry.angle_axis_to_rotation(rng.normal(0, scale, 3))


# --------------------------------------------------------------------------- unit tests (no data)


def test_side_information_matches_nn_match():
    rng = np.random.default_rng(0)
    d1 = rng.random((40, 128)).astype(np.float32)
    d2 = rng.random((50, 128)).astype(np.float32)
    _, nn2, ratio, mutual = nn_match(d1, d2)
    # Every image-1 keypoint with its NN, plus three matches that are not NN matches.
    not_nn = np.array([[i, (nn2[i] + 1) % 50] for i in range(3)])
    m = np.concatenate([np.stack([np.arange(40), nn2], 1), not_nn]).astype(np.uint32)
    r, mu = colmap.side_information(d1, d2, m)
    np.testing.assert_allclose(r[:40], ratio)
    np.testing.assert_array_equal(mu[:40], mutual)
    assert np.all(r[40:] == 1.0) and not mu[40:].any()
    r0, mu0 = colmap.side_information(d1, np.zeros((0, 128), np.float32), np.zeros((0, 2), np.uint32))
    assert len(r0) == 0 and len(mu0) == 0


def test_chain_pairs_recovers_absolute_poses_up_to_the_first_frame():
    rng = np.random.default_rng(1)
    names = [f"{i:03d}.png" for i in range(6)]
    poses = {n: (_random_rotation(rng), rng.normal(0, 1, 3)) for n in names}

    def rel(a, b):
        (Ra, ta), (Rb, tb) = poses[a], poses[b]
        return GTPair(a, b, np.eye(3), np.eye(3), Rb @ Ra.T, tb - Rb @ Ra.T @ ta)

    # Pairs out of order and one reversed: chaining must still reach every image.
    pairs = [rel(names[0], names[1]), rel(names[2], names[3]), rel(names[2], names[1]), rel(names[3], names[4]),
             rel(names[0], names[5])]
    chained = colmap.chain_pairs(pairs)
    assert set(chained) == set(names)
    R0, t0 = poses[names[0]]
    for n in names:  # chained = true pose ∘ (first pose)⁻¹
        R, t = poses[n]
        np.testing.assert_allclose(chained[n][0], R @ R0.T, atol=1e-9)
        np.testing.assert_allclose(chained[n][1], t - R @ R0.T @ t0, atol=1e-9)


def test_align_and_score_is_invariant_to_a_similarity_and_sees_errors():
    rng = np.random.default_rng(2)
    names = [f"{i}" for i in range(8)]
    gt = {n: (_random_rotation(rng), rng.normal(0, 2, 3)) for n in names}
    pairs = [GTPair(a, b, np.eye(3), np.eye(3), gt[b][0] @ gt[a][0].T,
                    gt[b][1] - gt[b][0] @ gt[a][0].T @ gt[a][1]) for a, b in zip(names[:-1], names[1:], strict=True)]
    # est world = a similarity of the GT world: cam_from_est = cam_from_gt ∘ (gt_from_est).
    s, Rw, tw = 3.0, _random_rotation(rng, 1.0), rng.normal(0, 5, 3)
    est = {n: (R @ Rw.T, s * t - s * R @ Rw.T @ tw) for n, (R, t) in gt.items()}
    out = colmap.align_and_score(est, gt, pairs)
    assert out["ate_rmse"] < 1e-6 and out["rot_err_mean_deg"] < 1e-5
    assert out["auc"] == pytest.approx([100.0, 100.0, 100.0], abs=1e-3)
    # A missing image fails its pairs (180°) and a displaced one raises the ATE.
    del est[names[-1]]
    R3, t3 = est[names[3]]
    est[names[3]] = (R3, t3 + np.array([0.0, 0.0, 4.0 * s]))
    bad = colmap.align_and_score(est, gt, pairs)
    assert bad["aligned_images"] == len(names) - 1 and bad["pairs_registered"] == len(pairs) - 1
    assert bad["ate_rmse"] > 0.1 and bad["auc"][2] < 100.0 * (len(pairs) - 1) / len(pairs)


def test_read_pair_list_and_camera_params(tmp_path):
    f = tmp_path / "pairs.txt"
    f.write_text("# comment\na.png b.png\n\nb.png c.png 0 0 1 2 3\n")
    assert colmap.read_pair_list(f) == {frozenset(("a.png", "b.png")), frozenset(("b.png", "c.png"))}
    f.write_text("a.png\n")
    with pytest.raises(ValueError, match="line 1"):
        colmap.read_pair_list(f)
    params = colmap.colmap_camera_params(geometry.intrinsics_matrix(700.0, 710.0, 600.0, 180.0))
    assert [float(v) for v in params.split(",")] == [700.0, 710.0, 600.5, 180.5]


def test_poses_file_ground_truth(tmp_path):
    rng = np.random.default_rng(3)
    lines = []
    truth = {}
    for i in range(4):
        R, t = _random_rotation(rng), rng.normal(0, 1, 3)
        x, y, z, w = pycolmap.Rotation3d(R).quat
        lines.append(f"im{i}.jpg {w} {x} {y} {z} {t[0]} {t[1]} {t[2]}")
        truth[f"im{i}.jpg"] = (R, t)
    f = tmp_path / "poses.txt"
    f.write_text("\n".join(lines) + "\n")
    assert not colmap.is_pairs_file(f)
    poses, pairs = colmap.read_ground_truth(f)
    assert len(pairs) == 3
    for n, (R, t) in truth.items():
        np.testing.assert_allclose(poses[n][0], R, atol=1e-9)
        np.testing.assert_allclose(poses[n][1], t, atol=1e-12)


# --------------------------------------------------------------------------- integration (kitti_seq1)

need_data = pytest.mark.skipif(not (KITTI / "pairs.txt").exists(),
                               reason=f"real image pairs not found at {KITTI} (shared data absent)")


@pytest.fixture(scope="module")
def predictor():
    import torch

    from model.predictor import Predictor

    # One thread: on a shared 2-core machine two OpenMP threads can be several times slower.
    torch.set_num_threads(1)
    return Predictor.load()


@pytest.fixture(scope="module")
def base_db(tmp_path_factory) -> Path:
    if not (KITTI / "pairs.txt").exists():
        pytest.skip(f"real image pairs not found at {KITTI} (shared data absent)")
    gt_pairs = colmap.read_ground_truth(KITTI / "pairs.txt")[1]
    db = tmp_path_factory.mktemp("colmap") / "matches.db"
    colmap.build_database(KITTI, db, camera_params=colmap.colmap_camera_params(gt_pairs[0].K1),
                          max_features=1000, image_names=colmap.list_images(KITTI)[:FRAMES], threads=2)
    return db


@pytest.fixture(scope="module")
def verified(base_db, predictor, tmp_path_factory):
    db = tmp_path_factory.mktemp("verified") / "db.db"
    colmap.copy_database(base_db, db)
    summary = colmap.verify_database(db, filter_fn=colmap.filter_in_process(predictor), progress=False)
    return db, summary


def _geometries(db: Path) -> dict[int, object]:
    """Every matched pair's stored geometry (read_two_view_geometries would leave out those without inliers)."""
    out = {}
    with pycolmap.Database.open(str(db)) as d:
        for pid in d.read_all_matches()[0]:
            pair = pycolmap.pair_id_to_image_pair(pid)
            if d.exists_two_view_geometry(*pair):
                out[pid] = d.read_two_view_geometry(*pair)
    return out


@need_data
def test_verify_writes_geometries_that_pycolmap_reads(verified):
    db, s = verified
    assert s.pairs == FRAMES * (FRAMES - 1) // 2 and s.skipped == 0 and s.invalid == 0
    assert s.verified + s.failed == s.pairs and s.verified >= s.pairs // 2
    geoms = _geometries(db)
    assert len(geoms) == s.pairs
    good = [g for g in geoms.values() if g.config == pycolmap.TwoViewGeometryConfiguration.CALIBRATED]
    assert len(good) == s.verified
    for g in good:
        assert len(g.inlier_matches) >= colmap.MIN_INLIERS
        E = np.asarray(g.E)
        R, t = np.asarray(g.cam2_from_cam1.rotation.matrix()), np.asarray(g.cam2_from_cam1.translation)
        skew_t = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
        Ep = skew_t @ R
        assert np.allclose(E / np.linalg.norm(E), Ep / np.linalg.norm(Ep), atol=1e-6)


@need_data
def test_inliers_are_a_subset_of_the_raw_matches(verified):
    db, _ = verified
    geoms = _geometries(db)
    with pycolmap.Database.open(str(db)) as d:
        for pid, g in geoms.items():
            id1, id2 = pycolmap.pair_id_to_image_pair(pid)
            raw = {tuple(r) for r in np.asarray(d.read_matches(id1, id2)).tolist()}
            inl = np.asarray(g.inlier_matches)
            assert {tuple(r) for r in inl.tolist()} <= raw
            if len(inl):
                assert inl[:, 0].max() < d.num_keypoints_for_image(id1)
                assert inl[:, 1].max() < d.num_keypoints_for_image(id2)


@need_data
def test_reverify_is_idempotent(verified, predictor):
    db, first = verified
    before = {k: (np.asarray(g.inlier_matches).copy(), g.config) for k, g in _geometries(db).items()}
    again = colmap.verify_database(db, filter_fn=colmap.filter_in_process(predictor), progress=False)
    assert again.skipped == first.pairs and again.verified == 0 and again.failed == 0
    after = _geometries(db)
    assert set(after) == set(before)
    for k, (inl, cfg) in before.items():
        assert after[k].config == cfg
        np.testing.assert_array_equal(np.asarray(after[k].inlier_matches), inl)


@need_data
def test_incremental_mapping_registers_all_frames(verified, tmp_path):
    db, _ = verified
    rec = colmap.map_database(db, KITTI, tmp_path / "sparse", forward_motion=True)
    stats = colmap.reconstruction_stats(rec)
    assert stats["registered_images"] == FRAMES and stats["points3d"] > 100
    gt, gt_pairs = colmap.read_ground_truth(KITTI / "pairs.txt")
    names = set(colmap.list_images(KITTI)[:FRAMES])
    score = colmap.align_and_score(colmap.camera_poses(rec), {n: p for n, p in gt.items() if n in names},
                                   [p for p in gt_pairs if p.name1 in names and p.name2 in names])
    # About 1.2 m between frames: a working map is within a few cm and a degree of the ground truth.
    assert score["ate_rmse"] < 0.5 and score["rot_err_mean_deg"] < 2.0 and score["auc"][1] > 50.0


@need_data
def test_short_pairs_and_images_without_keypoints_do_not_break_other_pairs(base_db, predictor, tmp_path):
    db = tmp_path / "db.db"
    colmap.copy_database(base_db, db)
    with pycolmap.Database.open(str(db)) as d:
        images = sorted(d.read_all_images(), key=lambda im: im.image_id)
        a, b = images[0].image_id, images[1].image_id
        raw_ab = np.asarray(d.read_matches(a, b))
        d.delete_matches(a, b)
        d.write_matches(a, b, raw_ab[:5])  # fewer than 8 matches
        # An image without keypoints, and a pair whose match indices point past an image's keypoints.
        empty = pycolmap.Image(name="no_keypoints.png", camera_id=images[0].camera_id)
        d.write_image(empty)
        c = images[2].image_id
        raw_ac = np.asarray(d.read_matches(a, c)).copy()
        raw_ac[0, 1] = d.num_keypoints_for_image(c) + 10
        d.delete_matches(a, c)
        d.write_matches(a, c, raw_ac)
    s = colmap.verify_database(db, filter_fn=colmap.filter_in_process(predictor), progress=False)
    assert s.pairs == FRAMES * (FRAMES - 1) // 2 and s.invalid == 1
    with pycolmap.Database.open(str(db)) as d:
        short = d.read_two_view_geometry(a, b)
        assert short.config == pycolmap.TwoViewGeometryConfiguration.DEGENERATE and len(short.inlier_matches) == 0
        assert not d.exists_two_view_geometry(a, c)
        ids, _ = d.read_all_matches()
        pairs = [pycolmap.pair_id_to_image_pair(pid) for pid in ids]
        written = [d.read_two_view_geometry(*p) for p in pairs if d.exists_two_view_geometry(*p)]
    assert len(written) == s.pairs - 1
    calibrated = sum(g.config == pycolmap.TwoViewGeometryConfiguration.CALIBRATED for g in written)
    assert calibrated == s.verified >= s.pairs // 2


@need_data
def test_verify_through_the_service_agrees_with_in_process(base_db, predictor, verified, tmp_path):
    db = tmp_path / "db.db"
    colmap.copy_database(base_db, db)
    with pycolmap.Database.open(str(db)) as d:
        reader = colmap.DatabaseReader(d)
        ids, matches = d.read_all_matches()
        pairs = [reader.pair(pid, m) for pid, m in zip(ids, matches, strict=True)]
    with LiveServer(predictor) as srv:
        remote = filter_over_http(srv.url, concurrency=8)(pairs)
        s = colmap.verify_database(db, filter_fn=filter_over_http(srv.url, concurrency=8),
                                   progress=False, backend="http")
    local = colmap.filter_in_process(predictor)(pairs)
    agree = np.mean(np.concatenate([r == lo for r, lo in zip(remote, local, strict=True)]))
    assert agree > 0.99
    assert s.pairs == verified[1].pairs and abs(s.verified - verified[1].verified) <= 1


@need_data
def test_pairs_list_restricts_verification(base_db, predictor, tmp_path):
    db = tmp_path / "db.db"
    colmap.copy_database(base_db, db)
    names = colmap.list_images(KITTI)[:FRAMES]
    lst = tmp_path / "pairs.txt"
    lst.write_text(f"{names[0]} {names[1]}\n{names[4]} {names[3]}\nnot_there.png {names[0]}\n")
    s = colmap.verify_database(db, filter_fn=colmap.filter_in_process(predictor), pairs=colmap.read_pair_list(lst),
                               progress=False)
    assert s.pairs == 2 and s.verified + s.failed == 2
    written = {frozenset((g_name1, g_name2)) for g_name1, g_name2 in _written_names(db)}
    assert written == {frozenset((names[0], names[1])), frozenset((names[3], names[4]))}


def _written_names(db: Path) -> list[tuple[str, str]]:
    with pycolmap.Database.open(str(db)) as d:
        by_id = {im.image_id: im.name for im in d.read_all_images()}
        out = []
        for pid in _geometries(db):
            a, b = pycolmap.pair_id_to_image_pair(pid)
            out.append((by_id[a], by_id[b]))
    return out
