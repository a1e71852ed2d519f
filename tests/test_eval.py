"""`corrmamba eval`: metrics, pairs files, the OANet-dump path on synthetic data, the real-pairs path."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from model import geometry
from model.cli import main as cli_main
from model.evaluation import METHODS, PairResult, load_h5, summarize
from model.pairs import parse_pair_line, read_pairs

from conftest import REALPAIRS
from conftest import write_oanet_dump as make_synthetic_dump

METRIC_KEYS = {"auc", "map", "precision", "recall", "median_ms"}


def _run_json(argv: list[str], capsys) -> dict:
    assert cli_main(argv) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    return json.loads(lines[-1])


# --------------------------------------------------------------------------- metrics


def test_pose_auc_of_hand_made_errors():
    # Curve through (0,0) (1,.25) (3,.5) (6,.75) (12,1), recall held flat to each threshold:
    # @5: 0.125 + 0.75 + 2*0.5 = 1.875 -> 0.375; @10: 0.875 + 1.875 + 4*0.75 = 5.75 -> 0.575;
    # @20: 2.75 + 5.25 + 8*1 = 16 -> 0.8.
    errors = [6.0, 1.0, 12.0, 3.0]
    assert geometry.pose_auc(errors) == pytest.approx([0.375, 0.575, 0.8], abs=1e-12)
    rows = [PairResult(e, 1.0, None, None, None, None, 4) for e in errors]
    s = summarize(rows)
    assert s["auc"] == pytest.approx([37.5, 57.5, 80.0])
    # mAP: mean over 5° bins of the fraction below the bin edge: @5 1/2, @10 (1/2+3/4)/2, @20 (...+1+1)/4.
    assert s["map"] == pytest.approx([50.0, 62.5, 81.25])
    assert s["precision"] is None and s["recall"] is None


def test_failed_pairs_count_180_degrees():
    s = summarize([PairResult(180.0, 1.0, 0.0, 0.0, None, None, 0),
                   PairResult(0.0, 3.0, 1.0, 0.5, None, None, 9)])
    assert s["auc"] == pytest.approx([50.0, 50.0, 50.0])
    assert s["precision"] == pytest.approx(50.0) and s["recall"] == pytest.approx(25.0)
    assert s["median_ms"] == pytest.approx(2.0)


def test_pose_error_of_known_rotations():
    R_gt = np.eye(3)
    t_gt = np.array([1.0, 0.0, 0.0])
    R3 = geometry.angle_axis_to_rotation(np.array([0.0, 0.0, math.radians(3.0)]))
    assert geometry.pose_error_deg(R3, t_gt, R_gt, t_gt) == pytest.approx(3.0, abs=1e-9)
    # Translation sign is free; the worse of the two angles wins.
    assert geometry.pose_error_deg(R_gt, -t_gt, R_gt, t_gt) == pytest.approx(0.0, abs=1e-6)
    assert geometry.pose_error_deg(R3, np.array([0.0, 1.0, 0.0]), R_gt, t_gt) == pytest.approx(90.0)
    t30 = np.array([math.cos(math.radians(30)), math.sin(math.radians(30)), 0.0])
    assert geometry.pose_error_deg(R3, 5 * t30, R_gt, t_gt) == pytest.approx(30.0)
    assert geometry.pose_error_deg(None, None, R_gt, t_gt) == 180.0


# --------------------------------------------------------------------------- pairs file


def _pair_line(a: str, b: str, K1, K2, R, t, rots=(0, 0)) -> str:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    nums = np.concatenate([np.ravel(K1), np.ravel(K2), np.ravel(T)])
    return f"{a} {b} {rots[0]} {rots[1]} " + " ".join(f"{v:.10g}" for v in nums)


def test_pairs_file_parsing(tmp_path):
    K1 = geometry.intrinsics_matrix(500, 510, 320, 240)
    K2 = geometry.intrinsics_matrix(700, 700, 300, 200)
    R = geometry.angle_axis_to_rotation(np.array([0.1, -0.2, 0.05]))
    t = np.array([0.3, -0.1, 1.2])
    f = tmp_path / "pairs.txt"
    f.write_text("# comment\n\n" + _pair_line("a/1.png", "b/2.png", K1, K2, R, t) + "\n"
                 + _pair_line("3.png", "4.png", K2, K1, R.T, -t) + "\n")
    pairs = read_pairs(f)
    assert [(p.name1, p.name2) for p in pairs] == [("a/1.png", "b/2.png"), ("3.png", "4.png")]
    np.testing.assert_allclose(pairs[0].K1, K1)
    np.testing.assert_allclose(pairs[0].K2, K2)
    np.testing.assert_allclose(pairs[0].R, R, atol=1e-9)
    np.testing.assert_allclose(pairs[0].t, t)
    assert len(read_pairs(f, max_pairs=1)) == 1
    with pytest.raises(ValueError, match="expected 38 fields"):
        parse_pair_line("a.png b.png 0 0 1 2 3", 7)
    with pytest.raises(ValueError, match="non-numeric"):
        parse_pair_line(_pair_line("a", "b", K1, K2, R, t).replace("500", "x5", 1))
    (tmp_path / "rot.txt").write_text(_pair_line("a", "b", K1, K2, R, t, rots=(1, 0)) + "\n")
    with pytest.raises(ValueError, match="rotations"):
        read_pairs(tmp_path / "rot.txt")


def test_real_pairs_file_parses():
    f = REALPAIRS / "slambook_ch5" / "pairs.txt"
    if not f.exists():
        pytest.skip(f"real image pairs absent: {REALPAIRS} (../shared/data/realpairs beside the repo)")
    pairs = read_pairs(f)
    assert len(pairs) == 10
    for p in pairs:
        np.testing.assert_allclose(p.R @ p.R.T, np.eye(3), atol=1e-6)
        assert p.K1[0, 0] == pytest.approx(518.0)


# --------------------------------------------------------------------------- OANet dump


def test_load_h5_reads_labels_side_info_and_threshold(tmp_path):
    path = tmp_path / "syn.h5"
    make_synthetic_dump(path, n_pairs=3, n=100)
    pairs = load_h5(path)
    assert len(pairs) == 3 and pairs[0].x.shape == (100, 4)
    assert pairs[0].threshold == pytest.approx(1.0 / 500.0)
    assert pairs[0].labels[:60].mean() > 0.95 and pairs[0].labels[60:].mean() < 0.2
    assert pairs[0].ratios.shape == (100,) and pairs[0].mutual.dtype == bool
    assert load_h5(path, norm_threshold=1e-3)[0].threshold == 1e-3
    assert len(load_h5(path, max_pairs=2)) == 2
    assert [p.name for p in load_h5(path, every=2)] == ["0", "2"]


def test_eval_h5_classical_methods_recover_clean_poses(tmp_path, capsys):
    path = tmp_path / "syn.h5"
    make_synthetic_dump(path)
    plot = tmp_path / "auc.png"
    doc = _run_json(["eval", "--h5", str(path), "--methods", "ransac,magsac,ratio_mutual_magsac", "--json",
                     "--quiet", "--table", "--plot", str(plot)], capsys)
    assert doc["pairs"] == 4
    assert set(doc["methods"]) == {"ransac", "magsac", "ratio_mutual_magsac"}
    for name, m in doc["methods"].items():
        assert METRIC_KEYS <= set(m), name
        assert len(m["auc"]) == 3 and len(m["map"]) == 3
    # Clean synthetic geometry: RANSAC on all matches gets every pose within a degree or two.
    assert doc["methods"]["ransac"]["auc"][0] > 60.0
    assert doc["methods"]["ransac"]["map"][0] == 100.0
    assert doc["methods"]["ransac"]["precision"] > 90.0 and doc["methods"]["ransac"]["recall"] > 90.0
    assert doc["methods"]["ratio_mutual_magsac"]["selection_precision"] > 90.0
    assert plot.stat().st_size > 1000


def test_eval_h5_without_side_info_skips_ratio_methods(tmp_path, capsys):
    path = tmp_path / "noside.h5"
    make_synthetic_dump(path, n_pairs=2, side=False)
    doc = _run_json(["eval", "--h5", str(path), "--methods", "magsac,ratio_mutual_magsac", "--json",
                     "--quiet"], capsys)
    assert set(doc["methods"]) == {"magsac"}
    assert "ratio_mutual_magsac" in doc["skipped"]


def test_unknown_method_fails_with_reason(tmp_path, capsys):
    path = tmp_path / "syn.h5"
    make_synthetic_dump(path, n_pairs=1, n=50)
    assert cli_main(["eval", "--h5", str(path), "--methods", "nonsense", "--json"]) != 0
    assert "unknown methods" in capsys.readouterr().err


def test_method_registry_covers_the_contract():
    assert {"corrmamba", "ransac", "magsac", "ratio_mutual_magsac", "corrmamba_coords_only",
            "ratio_mutual_corrmamba", "poselib", "corrmamba_poselib", "corrmamba_magsac"} <= set(METHODS)
    assert {"ratio_mutual_poselib", "corrmamba_prosac_poselib", "corrmamba_and_ratio_mutual_poselib",
            "corrmamba_topk_poselib", "corrmamba_pick_poselib"} <= set(METHODS)


def test_ratio_mutual_poselib_selects_exactly_ratio_and_mutual(tmp_path, capsys):
    """The selection is known: Lowe ratio < 0.8 and mutual NN, the same as ratio_mutual_magsac's; poselib
    on it recovers the clean synthetic poses and is marked when it is the best classical row."""
    import h5py

    from model.matching import ratio_mutual_mask

    path = tmp_path / "syn.h5"
    make_synthetic_dump(path, n_pairs=3, n=200)
    with h5py.File(path, "r") as f:
        want = [ratio_mutual_mask(np.ravel(f["ratios"][k]), np.ravel(f["mutuals"][k])) for k in ("0", "1", "2")]
        labels = [np.ravel(f["ys"][k]) < geometry.INLIER_THRESHOLD for k in ("0", "1", "2")]
    doc = _run_json(["eval", "--h5", str(path), "--methods", "ratio_mutual_poselib,ratio_mutual_magsac,poselib",
                     "--json", "--quiet"], capsys)
    rm = doc["methods"]["ratio_mutual_poselib"]
    assert rm["mean_selected"] == pytest.approx(np.mean([w.sum() for w in want]), abs=0.05)
    precision = np.mean([(w & lab).sum() / w.sum() for w, lab in zip(want, labels, strict=True)])
    assert rm["selection_precision"] == pytest.approx(100 * precision, abs=1e-3)
    for key in ("mean_selected", "selection_precision", "selection_recall"):
        assert rm[key] == doc["methods"]["ratio_mutual_magsac"][key]
    assert rm["auc"][0] > 60.0 and rm["map"][0] == 100.0
    assert doc["best_classical"] in ("ratio_mutual_poselib", "ratio_mutual_magsac", "poselib")
    from model.evaluation import format_table

    table = format_table(doc["methods"], doc["pairs"])
    assert f"{doc['best_classical']} *" in table


def test_estimator_variants_after_the_filter(tmp_path, capsys):
    """At a threshold below every logit: the intersection keeps exactly ratio + mutual, PROSAC sees all
    matches; above every logit the top-k floor keeps the TOP_K best."""
    from model.evaluation import TOP_K

    path = tmp_path / "syn.h5"
    make_synthetic_dump(path, n_pairs=1, n=240)
    methods = "corrmamba_and_ratio_mutual_poselib,corrmamba_prosac_poselib,corrmamba_topk_poselib,ratio_mutual_poselib"
    low = _run_json(["eval", "--h5", str(path), "--methods", methods, "--threshold=-1e9", "--json", "--quiet",
                     "--threads", "1"], capsys)["methods"]
    assert low["corrmamba_and_ratio_mutual_poselib"]["mean_selected"] == low["ratio_mutual_poselib"]["mean_selected"]
    assert low["corrmamba_prosac_poselib"]["mean_selected"] == 240.0
    assert low["corrmamba_prosac_poselib"]["auc"][0] > 60.0
    high = _run_json(["eval", "--h5", str(path), "--methods", methods, "--threshold=1e9", "--json", "--quiet",
                      "--threads", "1"], capsys)["methods"]
    assert high["corrmamba_topk_poselib"]["mean_selected"] == float(TOP_K)
    # Every match kept: the pick is between all matches and ratio + mutual, and both give the clean pose.
    pick = _run_json(["eval", "--h5", str(path), "--methods", "corrmamba_pick_poselib", "--threshold=-1e9",
                      "--json", "--quiet", "--threads", "1"], capsys)["methods"]["corrmamba_pick_poselib"]
    assert pick["auc"][0] > 60.0
    assert pick["mean_selected"] in (240.0, low["ratio_mutual_poselib"]["mean_selected"])


def test_corrmamba_magsac_is_magsac_on_the_filters_selection(tmp_path, capsys):
    """The filter's kept set into ratio_mutual_magsac's estimator: with every match kept it is MAGSAC++ on
    all matches, with the filter's selection statistics."""
    path = tmp_path / "syn.h5"
    make_synthetic_dump(path, n_pairs=2, n=200)
    doc = _run_json(["eval", "--h5", str(path), "--methods", "corrmamba_magsac,magsac,corrmamba", "--threshold=-1e9",
                     "--json", "--quiet", "--threads", "1"], capsys)["methods"]  # fmt: skip
    assert doc["corrmamba_magsac"]["auc"] == doc["magsac"]["auc"] and doc["magsac"]["auc"][0] > 60.0
    for key in ("mean_selected", "selection_precision", "selection_recall"):
        assert doc["corrmamba_magsac"][key] == doc["corrmamba"][key]
    assert doc["corrmamba_magsac"]["mean_selected"] == 200.0


def _two_motions():
    """60 true matches (motion R, t) then 200 that fit another motion (Rb, tb): x (260, 4), R, t, Rb, tb."""
    from conftest import two_view_set

    rng = np.random.default_rng(3)
    good, R, t, _ = two_view_set(rng, 60, noise=1e-4)
    bad, Rb, tb, _ = two_view_set(rng, 200, noise=1e-4)
    return np.concatenate([good, bad]), R, t, Rb, tb


def test_pose_by_agreement_takes_the_pose_the_agreeing_part_fits():
    """The filter keeps 60 true matches and 200 that fit another motion; ratio + mutual pass the 60 and 10
    of the others. The kept set alone gives the wrong motion; the agreeing part's median picks the right."""
    from model.pipeline import pose_by_agreement

    x, R, t, Rb, tb = _two_motions()
    keep = np.ones(260, dtype=bool)
    agree = np.arange(260) < 70
    thr = geometry.NORMALIZED_POSE_THRESHOLD
    first = pose_by_agreement(x, keep, np.zeros(260, dtype=bool), threshold=thr)  # nothing agrees: the first
    assert geometry.pose_error_deg(first.R, first.t, Rb, tb) < 2.0
    picked = pose_by_agreement(x, keep, agree, threshold=thr)
    assert geometry.pose_error_deg(picked.R, picked.t, R, t) < 2.0
    assert picked.kept.sum() == 70 and picked.filtered
    with pytest.raises(ValueError, match="agreement flags"):
        pose_by_agreement(x, keep, agree[:10])


def test_pose_after_filter_applies_the_rule():
    """The same two motions as above, with ratios and mutual flags that make ratio + mutual pass the 60 true
    matches and 10 others: "pick" finds the true motion from the agreeing part, "filter" follows the kept
    set; without side information or with an unknown focal length "pick" is "filter"."""
    from model.pipeline import pose_after_filter, pose_by_agreement, pose_document

    x, R, t, Rb, tb = _two_motions()
    keep = np.ones(260, dtype=bool)
    ratios = np.where(np.arange(260) < 70, 0.5, 0.9).astype(np.float32)
    mutual = np.ones(260, dtype=bool)
    thr = geometry.NORMALIZED_POSE_THRESHOLD
    picked = pose_after_filter(x, keep, ratios, mutual, rule="pick", threshold=thr)
    assert geometry.pose_error_deg(picked.R, picked.t, R, t) < 2.0
    assert picked.agreeing and pose_document(picked)["pose"]["input"] == "agreeing"
    direct = pose_by_agreement(x, keep, ratios < 0.8, threshold=thr)
    np.testing.assert_array_equal(picked.R, direct.R)
    plain = pose_after_filter(x, keep, ratios, mutual, rule="filter", threshold=thr)
    assert geometry.pose_error_deg(plain.R, plain.t, Rb, tb) < 2.0
    assert not plain.agreeing and pose_document(plain)["pose"]["input"] == "filtered"
    for res in (pose_after_filter(x, keep, None, None, rule="pick", threshold=thr),
                pose_after_filter(x, keep, ratios, mutual, rule="pick", method="poselib_shared_focal",
                                  threshold=thr),
                pose_after_filter(x, keep, ratios, mutual, rule="pick", threshold=thr, focal_known=False)):
        assert res.kept.all() and not res.agreeing
    with pytest.raises(ValueError, match="pose rule"):
        pose_after_filter(x, keep, rule="best")


# --------------------------------------------------------------------------- real image pairs


@pytest.mark.parametrize("folder,min_precision", [("slambook_ch5", 5.0), ("kitti_seq1", 90.0)])
def test_eval_real_pairs_with_cache(tmp_path, capsys, folder, min_precision):
    folder = REALPAIRS / folder
    if not (folder / "pairs.txt").exists():
        pytest.skip(f"real image pairs absent: {REALPAIRS} (../shared/data/realpairs beside the repo)")
    argv = ["eval", "--pairs", str(folder / "pairs.txt"), "--images", str(folder), "--max-pairs", "2",
            "--methods", "ratio_mutual_magsac", "--cache", str(tmp_path / "cache"), "--json", "--quiet"]
    doc = _run_json(argv, capsys)
    assert doc["pairs"] == 2
    assert len(list((tmp_path / "cache").glob("*.npz"))) == 2
    m = doc["methods"]["ratio_mutual_magsac"]
    # The classical pipeline gets these pairs within 10° (README reference numbers).
    assert m["map"][1] == 100.0
    # slambook's RGB-D GT poses are ~2° off what the images support, so its GT-pose labels (< 1e-4, ~5 px)
    # reject many true matches; KITTI's GT is precise.
    assert m["precision"] > min_precision
    cached = {f: f.stat().st_mtime_ns for f in (tmp_path / "cache").glob("*.npz")}
    again = _run_json(argv, capsys)["methods"]["ratio_mutual_magsac"]
    assert {f: f.stat().st_mtime_ns for f in (tmp_path / "cache").glob("*.npz")} == cached  # read, not redone
    assert {k: v for k, v in again.items() if k != "median_ms"} == {
        k: v for k, v in m.items() if k != "median_ms"}


def test_eval_h5_corrmamba_methods_plumbing(tmp_path, capsys):
    """With a logit threshold below every logit the filter keeps everything, and with one above every
    logit the < 8 fallback hands over all matches: both must then equal the estimator on all matches
    (same data, same seed), whatever the weights."""
    path = tmp_path / "syn.h5"
    make_synthetic_dump(path, n_pairs=1, n=120)
    methods = "corrmamba,corrmamba_coords_only,ransac,ratio_mutual_corrmamba,ratio_mutual_magsac"
    for thr in ("-1e9", "1e9"):
        doc = _run_json(["eval", "--h5", str(path), "--methods", methods, f"--threshold={thr}", "--json",
                         "--quiet", "--threads", "1"], capsys)
        m = doc["methods"]
        assert set(m) == set(methods.split(","))
        assert doc["logit_threshold"] == float(thr)
        assert doc["model"]["params"] > 0 and "trained" in doc["model"]
        if doc["model"]["sha256"] is not None:  # the shipped file, named relative to the working directory
            from model import checkpoint as ck

            w, shipped = Path(doc["model"]["weights"]), ck.DEFAULT_WEIGHTS.resolve()
            assert (Path.cwd() / w).resolve() == shipped and doc["model"]["sha256"] == ck.file_sha256(shipped)
            assert not w.is_absolute() or not shipped.is_relative_to(Path.cwd())
        for name in ("corrmamba", "corrmamba_coords_only"):
            assert m[name]["auc"] == m["ransac"]["auc"] and m[name]["precision"] == m["ransac"]["precision"]
            assert m[name]["mean_selected"] == 120.0
        # The filter on top of the prefilter keeps / falls back to the prefiltered set.
        assert m["ratio_mutual_corrmamba"]["mean_selected"] == m["ratio_mutual_magsac"]["mean_selected"]
        assert m["corrmamba"]["median_ms"] > 0.0


def test_threshold_sweep_in_one_run(tmp_path, capsys):
    path = tmp_path / "syn.h5"
    make_synthetic_dump(path, n_pairs=1, n=120)
    doc = _run_json(["eval", "--h5", str(path), "--methods", "corrmamba@-1e9,corrmamba@1e9,corrmamba,ransac",
                     "--threshold=-1e9", "--json", "--quiet", "--threads", "1"], capsys)
    m = doc["methods"]
    assert list(m) == ["corrmamba@-1e9", "corrmamba@1e9", "corrmamba", "ransac"]
    assert m["corrmamba@-1e9"]["auc"] == m["corrmamba"]["auc"] == m["ransac"]["auc"]
    assert m["corrmamba@1e9"]["mean_selected"] == 120.0  # nothing kept: falls back to all
    for bad in ("ransac@1", "corrmamba@x", "bogus@1"):
        assert cli_main(["eval", "--h5", str(path), "--methods", bad, "--json"]) != 0


def test_shared_focal_pose_recovers_a_wrong_focal_guess():
    """Correspondences normalized with a guessed focal f0 = 639 (pseudo-intrinsics of 640×480) when the
    camera has f = 520: the shared-focal estimator finds the pose and f / f0; the calibrated one, fed the
    same wrong normalization, does worse."""
    from model.pipeline import filter_then_pose

    from conftest import two_view_set

    rng = np.random.default_rng(3)
    R = geometry.angle_axis_to_rotation(np.array([0.05, 0.25, -0.03]))
    t = np.array([0.8, 0.1, 0.3])
    t /= np.linalg.norm(t)
    f, f0 = 520.0, 639.0
    x, _, _, _ = two_view_set(rng, 400, (R, t), noise=0.5 / f, width=3.0, depth=(3.0, 8.0), outliers=0.3)
    x_guess = x * (f / f0)
    keep = np.ones(len(x), dtype=bool)
    res = filter_then_pose(x_guess, keep, method="poselib_shared_focal", threshold=1.0 / f0)
    assert res.ok and res.focal == pytest.approx(f / f0, rel=0.03)
    err = geometry.pose_error_deg(res.R, res.t, R, t)
    assert err < 2.0
    calibrated = filter_then_pose(x_guess, keep, method="poselib", threshold=1.0 / f0)
    assert geometry.pose_error_deg(calibrated.R, calibrated.t, R, t) > err
    with pytest.raises(ValueError):
        filter_then_pose(x_guess, keep, method="no_such_estimator")


def test_calibration_summary_hand_made():
    from model.evaluation import calibration_summary

    # logit 0 → p 0.5 (bin 5), half correct: calibrated; logit log(9) → p 0.9 (bin 9), all correct: off by 0.1
    logits = np.array([0.0, 0.0, 0.0, 0.0, math.log(9.0), math.log(9.0), -np.inf])
    labels = np.array([1, 0, 1, 0, 1, 1, 0], bool)
    cal = calibration_summary([(logits[:3], labels[:3]), (logits[3:], labels[3:])])
    assert cal["correspondences"] == 6  # -inf (not run through the filter) is left out
    assert cal["bins"][5]["count"] == 4 and cal["bins"][5]["inlier_fraction"] == pytest.approx(0.5)
    assert cal["bins"][9]["mean_probability"] == pytest.approx(0.9)
    assert cal["ece"] == pytest.approx(2 / 6 * 0.1)


def test_match_cache_survives_two_writers_of_the_same_pair(tmp_path, monkeypatch):
    """Two evaluations matching the same uncached pair at once (two streams of `corrmamba eval`) both get
    the matches, and the cache holds one complete entry (a shared temporary name made one rename fail)."""
    import threading

    from model.data import realpairs
    from model.matching import PutativeMatches

    img1, img2 = tmp_path / "a.png", tmp_path / "b.png"
    img1.write_bytes(b"1")
    img2.write_bytes(b"2")
    want = PutativeMatches(np.arange(20, dtype=np.float64).reshape(5, 4), np.full(5, 0.5), np.ones(5, bool))
    both_matching, both_written = threading.Barrier(2), threading.Barrier(2)
    savez = np.savez

    def slow_match(*_args):
        both_matching.wait(10)  # both writers are past the cache lookup before either writes
        return want

    def savez_then_wait(*args, **kwargs):
        savez(*args, **kwargs)
        both_written.wait(10)  # both temporaries written before either is renamed into place

    monkeypatch.setattr(realpairs, "read_image", lambda *a, **k: None)
    monkeypatch.setattr(realpairs, "match_images", slow_match)
    monkeypatch.setattr(np, "savez", savez_then_wait)
    cache, results, errors = tmp_path / "cache", [], []

    def run():
        try:
            results.append(realpairs.cached_matches(img1, img2, cache))
        except Exception as exc:  # noqa: BLE001 - the test reports any failure of either writer
            errors.append(exc)

    threads = [threading.Thread(target=run) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    assert not errors, errors
    assert len(results) == 2 and all(np.array_equal(r[0], want.matches) for r in results)
    entries = list(cache.iterdir())
    assert len(entries) == 1 and not entries[0].name.endswith(".tmp.npz")
    assert np.array_equal(realpairs.cached_matches(img1, img2, cache)[0], want.matches)  # served from cache
