"""`corrmamba eval`: metrics, the paired bootstrap, the method registry, pairs files, OANet dumps, the
shipped method against the service's /pose, and the real-pairs path."""

from __future__ import annotations

import json
import math

import h5py
import numpy as np
import pytest

from model import geometry
from model.cli import main as cli_main
from model.evaluation import (
    METHODS,
    EvalPair,
    PairResult,
    auc_difference,
    bootstrap_indices,
    evaluate_pairs,
    format_table,
    load_h5,
    report,
    summarize,
)
from model.pairs import parse_pair_line, read_pairs

from conftest import REALPAIRS
from conftest import write_oanet_dump as make_synthetic_dump


def _run_json(argv: list[str], capsys) -> dict:
    assert cli_main(argv) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    return json.loads(lines[-1])


def _trapezoid_auc(errors, thr: float) -> float:
    """SuperGlue's pose_auc as written there (sorted errors, np.trapezoid): the reference."""
    e = np.concatenate([[0.0], np.sort(errors)])
    r = np.arange(len(e)) / (len(e) - 1)
    last = int(np.searchsorted(e, thr))
    return float(np.trapezoid(np.r_[r[:last], r[last - 1]], x=np.r_[e[:last], thr]) / thr)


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


def test_pose_auc_rows_equal_the_trapezoids():
    """The closed form scores each row as SuperGlue's trapezoids do, ties, errors equal to a threshold and
    failures included."""
    rng = np.random.default_rng(1)
    rows = np.stack([rng.uniform(0, 30, 40), np.round(rng.uniform(0, 25, 40)), np.full(40, 180.0),
                     np.where(rng.random(40) < 0.3, 180.0, rng.exponential(4, 40)), np.r_[np.full(39, 5.0), 0.5]])
    got = geometry.pose_auc_rows(rows)
    assert got.shape == (5, 3)
    want = [[_trapezoid_auc(r, t) for t in (5.0, 10.0, 20.0)] for r in rows]
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-13)
    assert got[2].tolist() == [0.0, 0.0, 0.0]
    # One error of 0.5 below 5, 39 at exactly 5 (not below): (4.5 + 0.5 / 2) / (40 * 5).
    assert got[4, 0] == pytest.approx(4.75 / 200, abs=1e-15)
    assert geometry.pose_auc_rows(np.zeros((3, 0))).tolist() == [[0.0] * 3] * 3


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


# --------------------------------------------------------------------------- the paired bootstrap


def test_identical_methods_differ_by_exactly_zero():
    errors = np.random.default_rng(2).exponential(6.0, 150)
    d = auc_difference(errors, errors.copy())
    assert d == {"delta": [0.0, 0.0, 0.0], "ci95": [[0.0, 0.0]] * 3}


def test_uniformly_smaller_errors_give_an_interval_above_zero():
    """Every error below 5°: AUC_T = 1 − mean(e)/T + max(e)/(2nT), so the difference is known in closed form,
    and halving every error raises the AUC of every resample."""
    b = np.random.default_rng(3).uniform(0.5, 4.9, 80)
    a = b / 2
    d = auc_difference(a, b)
    for k, T in enumerate((5.0, 10.0, 20.0)):
        want = 100 * ((b.mean() - a.mean()) / T + (a.max() - b.max()) / (2 * len(a) * T))
        assert d["delta"][k] == pytest.approx(round(want, 3), abs=1e-9)
        lo, hi = d["ci95"][k]
        assert 0 < lo < d["delta"][k] < hi
    worse = auc_difference(b, a)
    assert worse["delta"] == [-v for v in d["delta"]] and all(hi < 0 for _, hi in worse["ci95"])


def test_bootstrap_interval_matches_the_normal_approximation():
    """Errors of 0° or 180° only: every AUC is the fraction of exact poses, so the AUC difference is the
    mean of per-pair differences in {−1, 0, 1}, whose 95 % interval is mean ± 1.96·sd/√n."""
    rng = np.random.default_rng(4)
    n = 1000
    good_b = rng.random(n) < 0.6
    good_a = np.where(rng.random(n) < 0.8, good_b, rng.random(n) < 0.75)  # paired: mostly the same pairs
    a, b = np.where(good_a, 0.0, 180.0), np.where(good_b, 0.0, 180.0)
    diff = 100.0 * (good_a.astype(float) - good_b)
    se = diff.std() / math.sqrt(n)
    d = auc_difference(a, b)
    for k in range(3):
        assert d["delta"][k] == pytest.approx(diff.mean(), abs=1e-9)
        lo, hi = d["ci95"][k]
        assert lo == pytest.approx(diff.mean() - 1.96 * se, abs=0.15 * se)
        assert hi == pytest.approx(diff.mean() + 1.96 * se, abs=0.15 * se)


def test_pooled_bootstrap_resamples_within_each_set():
    """Set 1 (10 pairs): method a exact, b failed; set 2 (30 pairs): both exact. Drawn within each set, every
    resample holds 10 pairs of set 1, so the pooled difference is 10/40 = 25 points in each; drawn over the
    pool, it is not."""
    idx = bootstrap_indices([10, 30], resamples=50)
    assert idx.shape == (50, 40) and (idx[:, :10] < 10).all() and (idx[:, 10:] >= 10).all()
    a = np.zeros(40)
    b = np.r_[np.full(10, 180.0), np.zeros(30)]
    assert auc_difference(a, b, sizes=[10, 30]) == {"delta": [25.0] * 3, "ci95": [[25.0, 25.0]] * 3}
    lo, hi = auc_difference(a, b)["ci95"][1]
    assert lo < 25.0 < hi
    with pytest.raises(ValueError, match="add up"):
        auc_difference(a, b, sizes=[10, 20])


def test_report_compares_with_the_best_classical_by_auc10():
    """poselib has the higher AUC@10 (but the lower AUC@5 and mean): it is the reference; each other
    method's delta is its AUC minus poselib's."""
    def rows(errors):
        return [PairResult(e, 1.0, None, None, None, None, 8) for e in errors]

    results = {"ratio_mutual_poselib": rows([1.0, 1.0, 30.0, 30.0]), "poselib": rows([4.0, 4.0, 6.0, 30.0]),
               "corrmamba_poselib": rows([1.0, 2.0, 3.0, 30.0])}
    doc = report(results, resamples=200)
    auc = {m: s["auc"] for m, s in doc["methods"].items()}
    assert auc["ratio_mutual_poselib"][0] > auc["poselib"][0] and auc["poselib"][1] > auc["ratio_mutual_poselib"][1]
    assert doc["best_classical"] == "poselib" and doc["bootstrap"]["against"] == "poselib"
    assert doc["bootstrap"]["among"] == ["ratio_mutual_poselib", "poselib"]
    assert set(doc["bootstrap"]["methods"]) == {"ratio_mutual_poselib", "corrmamba_poselib"}
    for m, d in doc["bootstrap"]["methods"].items():
        assert d["delta"] == pytest.approx([x - y for x, y in zip(auc[m], auc["poselib"], strict=True)], abs=2e-3)
    table = format_table(doc, "toy")
    assert "poselib *" in table and "AUC difference against poselib" in table
    line = [row for row in table.splitlines() if row.startswith("corrmamba_poselib ")][-1]  # the delta row
    d = doc["bootstrap"]["methods"]["corrmamba_poselib"]
    assert f"{d['delta'][1]:+.1f} [{d['ci95'][1][0]:+.1f}, {d['ci95'][1][1]:+.1f}]" in line
    assert report(results, resamples=0)["bootstrap"] is None
    assert report({"corrmamba_poselib": rows([1.0])})["bootstrap"] is None  # no classical method ran


# --------------------------------------------------------------------------- OANet dump


def test_load_h5_reads_labels_side_info_and_threshold(tmp_path):
    path = tmp_path / "syn.h5"
    make_synthetic_dump(path, n_pairs=3, n=100)
    pairs = load_h5(path)
    with h5py.File(path, "r") as f:
        ys = np.ravel(f["ys"]["0"])
        ratios = np.ravel(f["ratios"]["0"])
    assert len(pairs) == 3 and pairs[0].x.shape == (100, 4)
    assert pairs[0].threshold == 1.0 / 500.0
    assert pairs[0].labels.tolist() == (ys < 1e-4).tolist()
    assert pairs[0].ratios.tolist() == ratios.tolist() and pairs[0].mutual.dtype == bool
    assert load_h5(path, norm_threshold=1e-3)[0].threshold == 1e-3
    assert [p.name for p in load_h5(path, max_pairs=2)] == ["0", "1"]
    assert [p.name for p in load_h5(path, every=2)] == ["0", "2"]


def test_load_h5_labels_pixel_distances_by_the_training_rule(tmp_path):
    """A dump with ys_px (``corrmamba data posed``) is labelled as training labels it: inlier at ≤ 2 px; the
    band up to 10 px and beyond are not correct. Its ys (normalized) would say otherwise."""
    path = tmp_path / "posed.h5"
    make_synthetic_dump(path, n_pairs=1, n=240)
    d_px = np.r_[np.full(30, 1.0), [2.0, 2.5, 9.9, 10.0], np.full(206, 50.0)]
    with h5py.File(path, "a") as f:
        f.create_group("ys_px")["0"] = d_px[:, None]
        assert (np.ravel(f["ys"]["0"]) < 1e-4).sum() > 100
    labels = load_h5(path)[0].labels
    assert labels.tolist() == [True] * 31 + [False] * 209
    assert load_h5(path, inlier_px=3.0)[0].labels.tolist() == [True] * 32 + [False] * 208
    with pytest.raises(ValueError, match="inlier_px"):
        load_h5(path, inlier_px=20.0)


# --------------------------------------------------------------------------- methods


def test_registry_holds_the_kept_methods_only():
    assert list(METHODS) == ["shipped", "corrmamba_poselib", "corrmamba_pick_poselib", "corrmamba", "ransac",
                             "magsac", "poselib", "ratio_mutual_poselib", "ratio85_mutual_poselib",
                             "ratio_mutual_magsac", "ratio_mutual_poselib_focal"]
    from model.pipeline import pose_method_for

    assert pose_method_for("poselib", focal_known=False) == "poselib_shared_focal"
    assert pose_method_for("poselib", focal_known=True) == "poselib"
    assert pose_method_for("magsac", focal_known=False) == "magsac"


def _first_120(x, ratios, mutual):
    """A stand-in filter: logit +3 for the first 120 correspondences (the dump's true matches at
    inlier_frac 0.5), −3 for the rest."""
    return np.where(np.arange(len(x)) < 120, 3.0, -3.0).astype(np.float32)


def test_selections_keep_what_they_say(tmp_path):
    """With a known filter every selection's kept set is known: the filter's first 120, ratio < 0.8 or
    < 0.85 with mutual NN; a threshold above every logit keeps fewer than 8 and hands over all 240."""
    path = tmp_path / "syn.h5"
    make_synthetic_dump(path, n_pairs=2, n=240, inlier_frac=0.5)
    pairs = load_h5(path)
    methods = ["corrmamba_poselib", "corrmamba_poselib@5", "ratio_mutual_poselib", "ratio85_mutual_poselib",
               "ratio_mutual_magsac", "poselib"]
    res = evaluate_pairs(pairs, methods, _first_120, progress=False)
    doc = report(res, resamples=0)["methods"]
    first = np.arange(240) < 120
    assert doc["corrmamba_poselib"]["mean_selected"] == 120.0 and doc["corrmamba_poselib@5"]["mean_selected"] == 240.0
    prec = np.mean([(p.labels & first).sum() / 120 for p in pairs])
    rec = np.mean([(p.labels & first).sum() / p.labels.sum() for p in pairs])
    assert doc["corrmamba_poselib"]["selection_precision"] == round(100 * prec, 3)
    assert doc["corrmamba_poselib"]["selection_recall"] == round(100 * rec, 3)
    for name, max_ratio in (("ratio_mutual_poselib", 0.8), ("ratio85_mutual_poselib", 0.85)):
        want = [(p.ratios < max_ratio) & p.mutual for p in pairs]
        assert doc[name]["mean_selected"] == round(float(np.mean([w.sum() for w in want])), 1)
    assert all(r.kept == 240 for r in res["poselib"]) and "mean_selected" not in doc["poselib"]
    # The same selection into two estimators: the same selection statistics, each its own pose.
    for key in ("mean_selected", "selection_precision", "selection_recall"):
        assert doc["ratio_mutual_poselib"][key] == doc["ratio_mutual_magsac"][key]
    # Clean synthetic geometry (0.3 px noise): poselib on the true matches is within 5° on every pair.
    assert doc["corrmamba_poselib"]["map"][0] == 100.0


def test_filter_methods_run_the_pipeline_on_the_filters_set(tmp_path):
    """Each filter method is the pipeline's function on the filter's kept set, pair by pair."""
    from model.pipeline import filter_then_pose, pose_after_filter

    path = tmp_path / "syn.h5"
    make_synthetic_dump(path, n_pairs=2, n=240, inlier_frac=0.5)
    pairs = load_h5(path)
    res = evaluate_pairs(pairs, ["corrmamba", "corrmamba_poselib", "corrmamba_pick_poselib", "shipped"], _first_120,
                         progress=False, pose_rule="pick")
    keep = np.arange(240) < 120
    for i, p in enumerate(pairs):
        want = {
            "corrmamba": filter_then_pose(p.x, keep, method="ransac", threshold=p.threshold),
            "corrmamba_poselib": filter_then_pose(p.x, keep, method="poselib", threshold=p.threshold),
            "corrmamba_pick_poselib": pose_after_filter(p.x, keep, p.ratios, p.mutual, rule="pick",
                                                        threshold=p.threshold),
            "shipped": pose_after_filter(p.x.astype(np.float32), keep, p.ratios, p.mutual, rule="pick",
                                         threshold=p.threshold),
        }
        for name, w in want.items():
            assert res[name][i].error == geometry.pose_error_deg(w.R, w.t, p.R, p.t), name
            assert res[name][i].kept == int(w.kept.sum()), name
    with pytest.raises(ValueError, match="pose_rule"):
        evaluate_pairs(pairs, ["shipped"], _first_120, progress=False)


def test_shipped_is_what_pose_answers(tmp_path, predictor):
    """``shipped`` against the service itself: each pair sent to /pose as a client would (normalized with
    the estimator threshold, or pixels with image sizes only) gives the pose error and inliers eval found."""
    from fastapi.testclient import TestClient

    from model.pipeline import precision_recall
    from model.predictor import MatchInput
    from service.app import create_app
    from service.settings import Settings

    from conftest import pixel_scene

    class Served:  # the shipped predictor without its start-up warm-up (N up to 2000)
        def __init__(self, p):
            self.predict, self.info = p.predict, p.info

    path = tmp_path / "syn.h5"
    make_synthetic_dump(path, n_pairs=2, n=200)
    pairs = load_h5(path)
    size, pixels = (640, 480), {}
    K = geometry.pseudo_intrinsics(*size)
    for seed in (1, 2):  # clients that send image sizes only: the focal length is estimated with the pose
        pix = pixel_scene(150, seed)
        x = geometry.normalize_correspondences(pix, K, K)
        rng = np.random.default_rng(seed)
        # Any reference pose will do: the errors compare the two answers.
        pairs.append(EvalPair(f"pix{seed}", x, np.eye(3), np.array([1.0, 0.0, 0.0]), 1.0 / geometry.mean_focal(K, K),
                              rng.uniform(0.3, 1.0, 150).astype(np.float32), rng.random(150) < 0.7,
                              labels=rng.random(150) < 0.5, focal_known=False))
        pixels[pairs[-1].name] = pix

    def filt(x, ratios, mutual):
        return predictor.predict([MatchInput(x=x, ratios=ratios, mutual=mutual)])[0].logits

    got = evaluate_pairs(pairs, ["shipped"], filt, predictor.threshold, progress=False,
                         pose_rule=predictor.info.pose_rule)["shipped"]
    with TestClient(create_app(Settings(), predictor=Served(predictor))) as client:
        for p, g in zip(pairs, got, strict=True):
            body = {"ratios": p.ratios.astype(float).tolist(), "mutual": p.mutual.tolist()}
            if p.focal_known:
                body |= {"correspondences": p.x.astype(np.float32).astype(float).tolist(),
                         "ransac": {"threshold_normalized": p.threshold}}
            else:
                body |= {"correspondences": pixels[p.name].tolist(), "image_size1": size, "image_size2": size}
            r = client.post("/pose", json=body)
            assert r.status_code == 200, r.text
            pose = r.json()["pose"]
            assert pose["method"] == ("poselib" if p.focal_known else "poselib_shared_focal")
            assert g.error == geometry.pose_error_deg(np.array(pose["R"]), np.array(pose["t"]), p.R, p.t), p.name
            assert g.precision == precision_recall(np.array(pose["inliers"]), p.labels)[0], p.name


# --------------------------------------------------------------------------- the command


def test_eval_h5_classical_methods_recover_clean_poses(tmp_path, capsys):
    path = tmp_path / "syn.h5"
    make_synthetic_dump(path)
    plot = tmp_path / "auc.png"
    doc = _run_json(["eval", "--h5", str(path), "--methods", "ransac,magsac,ratio_mutual_magsac", "--json",
                     "--quiet", "--table", "--plot", str(plot), "--resamples", "300"], capsys)
    assert doc["pairs"] == 4 and list(doc["methods"]) == ["ransac", "magsac", "ratio_mutual_magsac"]
    # Clean synthetic geometry: RANSAC on all matches gets every pose within 5°, and its inliers are
    # the true matches.
    ransac = doc["methods"]["ransac"]
    assert ransac["map"] == [100.0, 100.0, 100.0] and ransac["auc"][0] > 60.0
    assert ransac["precision"] > 90.0 and ransac["recall"] > 90.0
    # The only classical method run is the reference; the others are compared with it.
    assert doc["best_classical"] == "ratio_mutual_magsac" and doc["bootstrap"]["resamples"] == 300
    assert set(doc["bootstrap"]["methods"]) == {"ransac", "magsac"}
    for m, d in doc["bootstrap"]["methods"].items():
        want = [x - y for x, y in zip(doc["methods"][m]["auc"], doc["methods"]["ratio_mutual_magsac"]["auc"],
                                      strict=True)]
        assert d["delta"] == pytest.approx(want, abs=2e-3)
        assert all(lo <= v <= hi for v, (lo, hi) in zip(d["delta"], d["ci95"], strict=True))
    assert plot.stat().st_size > 1000


def test_eval_pools_several_sets(tmp_path, capsys):
    """The same dump twice: pooled, every pair appears twice, so the means over pairs (mAP, precision,
    recall) are the set's."""
    a, b = tmp_path / "a.h5", tmp_path / "b.h5"
    make_synthetic_dump(a, n_pairs=3, n=160)
    b.write_bytes(a.read_bytes())
    one = _run_json(["eval", "--h5", str(a), "--methods", "ransac,magsac", "--json", "--quiet"], capsys)
    assert cli_main(["eval", "--h5", str(a), str(b), "--methods", "ransac,magsac", "--json", "--quiet",
                     "--table"]) == 0
    out = capsys.readouterr()
    both = json.loads(out.out.strip().splitlines()[-1])
    assert list(both["sets"]) == ["a", "b"] and both["pairs"] == 6
    for m in ("ransac", "magsac"):
        assert both["sets"]["b"]["methods"][m]["auc"] == one["methods"][m]["auc"]
        for key in ("map", "precision", "recall"):
            assert both["methods"][m][key] == one["methods"][m][key], (m, key)
    assert both["bootstrap"] is None  # no classical reference among ransac and magsac
    assert "pooled over 2 sets (a, b)" in out.err


def test_eval_h5_without_side_info_skips_ratio_methods(tmp_path, capsys):
    path = tmp_path / "noside.h5"
    make_synthetic_dump(path, n_pairs=2, side=False)
    doc = _run_json(["eval", "--h5", str(path), "--methods", "magsac,ratio_mutual_magsac", "--json",
                     "--quiet"], capsys)
    assert list(doc["methods"]) == ["magsac"]
    assert doc["skipped"] == {"ratio_mutual_magsac": "ratios/mutuals missing in the data"}


@pytest.mark.parametrize("bad,reason", [("nonsense", "unknown methods"), ("corrmamba_topk_poselib", "unknown methods"),
                                        ("ransac@1", "only the filter methods"), ("shipped@1", "only the filter"),
                                        ("corrmamba@x", "not a number")])
def test_bad_method_fails_with_reason(tmp_path, capsys, bad, reason):
    path = tmp_path / "syn.h5"
    make_synthetic_dump(path, n_pairs=1, n=50)
    assert cli_main(["eval", "--h5", str(path), "--methods", bad, "--json"]) != 0
    assert reason in capsys.readouterr().err


def test_eval_h5_filter_methods_at_extreme_thresholds(tmp_path, capsys):
    """The shipped weights at a logit threshold below every logit keep everything, and above every logit the
    < 8 fallback hands over all matches: either way each filter method is its estimator on all matches
    (same data, same seeds)."""
    path = tmp_path / "syn.h5"
    make_synthetic_dump(path, n_pairs=1, n=120)
    methods = "corrmamba,corrmamba_poselib,ransac,poselib,corrmamba_poselib@-1e9,corrmamba_poselib@1e9"
    doc = _run_json(["eval", "--h5", str(path), "--methods", methods, "--threshold=-1e9", "--json", "--quiet",
                     "--threads", "1"], capsys)
    m = doc["methods"]
    assert doc["logit_threshold"] == -1e9 and doc["model"]["pose_rule"] in ("filter", "pick")
    assert m["corrmamba"]["auc"] == m["ransac"]["auc"] and m["corrmamba"]["precision"] == m["ransac"]["precision"]
    for name in ("corrmamba_poselib", "corrmamba_poselib@-1e9", "corrmamba_poselib@1e9"):
        assert m[name]["auc"] == m["poselib"]["auc"] and m[name]["mean_selected"] == 120.0, name
    if doc["model"]["sha256"] is not None:  # the shipped file, named relative to the working directory
        from pathlib import Path

        from model import checkpoint as ck

        w, shipped = Path(doc["model"]["weights"]), ck.DEFAULT_WEIGHTS.resolve()
        assert (Path.cwd() / w).resolve() == shipped and doc["model"]["sha256"] == ck.file_sha256(shipped)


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


# --------------------------------------------------------------------------- the rules after the filter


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
    from model.pipeline import pose_after_filter, pose_by_agreement

    x, R, t, Rb, tb = _two_motions()
    keep = np.ones(260, dtype=bool)
    ratios = np.where(np.arange(260) < 70, 0.5, 0.9).astype(np.float32)
    mutual = np.ones(260, dtype=bool)
    thr = geometry.NORMALIZED_POSE_THRESHOLD
    picked = pose_after_filter(x, keep, ratios, mutual, rule="pick", threshold=thr)
    assert geometry.pose_error_deg(picked.R, picked.t, R, t) < 2.0
    assert picked.agreeing and picked.kept.sum() == 70
    direct = pose_by_agreement(x, keep, ratios < 0.8, threshold=thr)
    np.testing.assert_array_equal(picked.R, direct.R)
    plain = pose_after_filter(x, keep, ratios, mutual, rule="filter", threshold=thr)
    assert geometry.pose_error_deg(plain.R, plain.t, Rb, tb) < 2.0
    assert not plain.agreeing and plain.filtered and plain.kept.all()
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
