"""`corrmamba data synth`: layout, labels, requested ranges, determinism, side channels."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from model.cli import main as cli_main
from model.data.hdf5 import GROUPS
from model.data.synth import make_pair
from model.geometry import symmetric_epipolar_distance_np


def _run(capsys, *argv: str) -> dict:
    assert cli_main(["data", "synth", *argv, "--json"]) == 0
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def _datasets(path) -> dict[str, np.ndarray]:
    out = {}
    with h5py.File(path, "r") as f:
        for g in f:
            for k in f[g]:
                out[f"{g}/{k}"] = f[g][k][()]
    return out


@pytest.fixture(scope="module")
def synth_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("synth") / "s.h5"
    argv = ["data", "synth", "--out", str(path), "--pairs", "8", "--seed", "3", "--workers", "2",
            "--n-min", "100", "--n-max", "300", "--outlier-min", "0.3", "--outlier-max", "0.6", "--json"]
    return path, argv


def test_layout_labels_and_ranges(synth_file, capsys):
    path, argv = synth_file
    assert cli_main(argv) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["pairs"] == 8 and summary["pairs_per_s"] > 0
    with h5py.File(path, "r") as f:
        assert set(GROUPS) <= set(f.keys())
        assert sorted(f["xs"].keys(), key=int) == [str(i) for i in range(8)]
        for k in f["xs"]:
            x, ys = f["xs"][k][()], f["ys"][k][()]
            R, t = f["Rs"][k][()], f["ts"][k][()]
            n = x.shape[1]
            assert x.shape == (1, n, 4) and ys.shape == (n, 1) and R.shape == (3, 3) and t.shape == (3, 1)
            assert f["ratios"][k].shape == (n, 1) and f["mutuals"][k].shape == (n, 1)
            assert 100 <= n <= 300
            np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
            # Stored labels agree with a recomputation from the stored pose.
            np.testing.assert_allclose(symmetric_epipolar_distance_np(x[0], R, t), ys[:, 0], rtol=1e-9)
            inlier = float(np.mean(ys < 1e-4))
            # Designed outlier ratio 0.3–0.6; a few outliers land on the epipolar band by chance and noisy
            # inliers seen with a short focal length leave it (the label is the epipolar one).
            assert 0.2 <= inlier <= 0.8, inlier
            assert 400 <= f["f1s"][k][()] <= 2000 and 400 <= f["f2s"][k][()] <= 2000


def test_same_seed_identical_file_any_worker_count(synth_file, tmp_path, capsys):
    path, argv = synth_file
    if not path.exists():
        assert cli_main(argv) == 0
    other = tmp_path / "again.h5"
    _run(capsys, "--out", str(other), "--pairs", "8", "--seed", "3", "--workers", "1", "--n-min", "100",
         "--n-max", "300", "--outlier-min", "0.3", "--outlier-max", "0.6")
    a, b = _datasets(path), _datasets(other)
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    diff = make_pair(4, 0, (100, 300), (0.3, 0.6))
    assert not np.array_equal(diff.x.shape, a["xs/0"].shape[1:]) or not np.allclose(diff.x, a["xs/0"][0])


def test_designed_ranges_hold_exactly():
    for i in range(6):
        rec = make_pair(5, i, (60, 90), (0.5, 0.8))
        assert 60 <= len(rec.x) <= 90
        assert 0.2 - 1e-9 <= rec.extra["designed_inlier_ratio"] <= 0.5 + 1e-9
        assert len(rec.ratios) == len(rec.mutual) == len(rec.ys) == len(rec.x)


def test_extreme_outlier_ratio_and_side_channels():
    rec = make_pair(7, 1, (1500, 2000), (0.95, 0.97))
    assert 1500 <= len(rec.x) <= 2000
    assert np.mean(rec.ys < 1e-4) < 0.12
    inl = rec.ys < 1e-4
    # Simulated descriptors: true matches pass the ratio test and are mutual far more often.
    many = [make_pair(11, i, (500, 800), (0.4, 0.6)) for i in range(3)]
    r_in = np.concatenate([m.ratios[m.ys < 1e-5] for m in many])
    r_out = np.concatenate([m.ratios[m.ys > 1e-2] for m in many])
    mu_in = np.concatenate([m.mutual[m.ys < 1e-5] for m in many])
    mu_out = np.concatenate([m.mutual[m.ys > 1e-2] for m in many])
    assert np.median(r_in) < 0.75 < np.median(r_out)
    assert mu_in.mean() > 0.7 and mu_out.mean() < 0.4
    assert inl.sum() > 0 and np.all((rec.ratios > 0) & (rec.ratios <= 1))


def test_bad_ranges_rejected(tmp_path):
    assert cli_main(["data", "synth", "--out", str(tmp_path / "x.h5"), "--pairs", "1", "--n-min", "5"]) == 1


def test_data_card_makes_the_missing_files_with_the_cards_commands(tmp_path, monkeypatch, capsys):
    """`corrmamba data card` runs a card's recorded data commands for missing files only (paths relative to
    the working directory, as in the card), byte-identical to running the command itself, never overwriting."""
    monkeypatch.chdir(tmp_path)
    def synth(out: str, seed: int) -> str:
        return f"corrmamba data synth --out {out} --pairs 3 --seed {seed} --n-min 40 --n-max 60"

    cmd = synth("data/a.h5", 5)
    card = {"data": [{"file": "data/a.h5", "command": cmd}, {"file": "data/b.h5", "command": synth("data/b.h5", 6)}]}
    (tmp_path / "card.json").write_text(json.dumps(card))

    def card_cmd(*extra: str) -> dict:
        assert cli_main(["data", "card", "--card", "card.json", "--json", *extra]) == 0
        return json.loads(capsys.readouterr().out.strip().splitlines()[-1])

    assert [f["status"] for f in card_cmd("--dry-run")["files"]] == ["planned", "planned"]
    assert not (tmp_path / "data").exists()
    assert [f["status"] for f in card_cmd("--only", "data/a.h5")["files"]] == ["made"]
    assert cli_main(synth("direct.h5", 5).split()[1:]) == 0
    assert _datasets(tmp_path / "data/a.h5").keys() == _datasets(tmp_path / "direct.h5").keys()
    for k, v in _datasets(tmp_path / "direct.h5").items():
        np.testing.assert_array_equal(_datasets(tmp_path / "data/a.h5")[k], v)
    before = (tmp_path / "data/a.h5").stat().st_mtime_ns
    assert [f["status"] for f in card_cmd()["files"]] == ["kept", "made"]
    assert (tmp_path / "data/a.h5").stat().st_mtime_ns == before
    assert cli_main(["data", "card", "--card", "card.json", "--only", "data/c.h5"]) != 0  # not the card's


def test_the_shipped_cards_data_commands_are_data_card_plans():
    from model import checkpoint as ck
    from model.commands.data_card import planned

    card = json.loads(ck.DEFAULT_WEIGHTS.with_suffix(".json").read_text())
    plan = planned(card)
    assert [f for f, _, _ in plan] == [d["file"] for d in card["data"]]
    assert all(argv[:2] in (["data", "synth"], ["data", "render"], ["data", "posed"]) for _, argv, _ in plan)
