"""`corrmamba data posed` on tiny posed scenes rendered here (textured boxes on a table, known K, R, t,
written as jpgs + cameras.json): pixel labels against geometry recomputed independently and against the
renderer's surface points, the scene split, the Dataset's ignore band through the loss (and old files
unchanged), and the COLMAP input."""

from __future__ import annotations

import contextlib
import functools
import io
import json
import math
import shutil
import signal

import cv2
import h5py
import numpy as np
import pytest
import torch

from model.cli import main as cli_main
from model.commands import build_parser
from model.data.cameras import Camera, look_at
from model.data.dataset import CorrespondenceDataset, collate_padded
from model.data.hdf5 import _Call
from model.data.posed import (
    ROTATION_BINS,
    PosedImage,
    PosedScene,
    candidate_pairs,
    find_scenes,
    parse_bins,
    rotation_angle_deg,
    split_scenes,
)
from model.data.render import render_view, true3d_flags
from model.data.scenes import box_planes, textured_plane
from model.data.textures import random_texture
from model.geometry import intrinsics_matrix, pixel_labels
from model.loss import classification_loss, corrmamba_loss

from conftest import ROOT, write_oanet_dump

REALTRAIN = ROOT.parent / "shared" / "data" / "realtrain"
W, H = 640, 480
AZIMUTHS = (0.0, 11.0, 24.0, 38.0, 52.0)  # no two differ by a bin edge (15, 30, 45, 60)


def _render_scene(folder, seed: int, kind: str, license_: str) -> dict:
    """Five views orbiting a textured box on a textured table; images + cameras.json (K in COLMAP's pixel
    convention, as the format has it). Returns the planes and views by image name."""
    rng = np.random.default_rng(seed)
    K = intrinsics_matrix(520.0, 520.0, (W - 1) / 2, (H - 1) / 2)  # OpenCV pixel centres, as the renderer
    light = np.array([0.3, -1.0, 0.4]) / np.linalg.norm([0.3, -1.0, 0.4])
    table_y, target = 0.4, np.array([0.0, 0.15, 1.6])
    planes = [textured_plane(rng, "train", (-3.0, table_y, -1.5), (6.0, 0, 0), (0, 0, 6.0), 520.0, 2.0, light)]
    planes += box_planes(rng, "train", (0.0, table_y, 1.6), (0.6, 0.5, 0.6), 0.3, 520.0, light,
                         texture=functools.partial(random_texture, low_contrast_p=0.0))
    (folder / "images").mkdir(parents=True)
    cams, views = {}, {}
    for k, az in enumerate(AZIMUTHS):
        a, el = math.radians(az), math.radians(25.0)
        center = target + 1.8 * np.array([math.sin(a) * math.cos(el), -math.sin(el), -math.cos(a) * math.cos(el)])
        R, t = look_at(center, target)
        view = render_view(planes, Camera(K, W, H, R, t), 0.3, rng)
        name = f"v{k}.jpg"
        cv2.imwrite(str(folder / "images" / name), view.image, [cv2.IMWRITE_JPEG_QUALITY, 95])
        Kc = K.copy()
        Kc[:2, 2] += 0.5
        cams[name] = {"K": Kc.tolist(), "R": R.tolist(), "t": t.tolist()}
        views[name] = view
    (folder / "cameras.json").write_text(json.dumps({"source": "test render", "license": license_, "kind": kind,
                                                     "images": cams}))
    return {"planes": planes, "views": views}


def _run(argv: list[str]) -> dict:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert cli_main(argv) == 0
    return json.loads(out.getvalue().strip().splitlines()[-1])


@pytest.fixture(scope="module")
def posed(tmp_path_factory):
    root = tmp_path_factory.mktemp("posed")
    renders = {"box_a": _render_scene(root / "box_a", 1, "object", "CC0"),
               "box_b": _render_scene(root / "box_b", 2, "indoor (tabletop)", "CC BY 4.0")}
    train, val = root / "train.h5", root / "val.h5"
    summary = _run(["data", "posed", str(root), "--out-train", str(train), "--out-val", str(val), "--val-scenes",
                    "box_b", "--pairs-per-scene", "4", "--workers", "1", "--json"])
    return {"root": root, "renders": renders, "train": train, "val": val, "summary": summary}


def _pairs(path):
    with h5py.File(path, "r") as f:
        for k in sorted(f["xs"], key=int):
            scene, n1, n2 = f["names"][k][()].decode().split("\t")
            yield {"scene": scene, "names": (n1, n2), "x": np.asarray(f["xs"][k]).reshape(-1, 4),
                   "ys": np.asarray(f["ys"][k]).reshape(-1), "ys_px": np.asarray(f["ys_px"][k]).reshape(-1),
                   "R": np.asarray(f["Rs"][k]), "t": np.asarray(f["ts"][k]).reshape(3),
                   "cx1": float(f["cx1s"][k][()]), "f1": float(f["f1s"][k][()])}


def test_labels_agree_with_geometry(posed):
    s = posed["summary"]
    assert s["train"]["pairs"] >= 3 and s["train"]["pairs_per_scene"] == {"box_a": s["train"]["pairs"]}
    for part in ("train", "val"):
        for p in _pairs(posed[part]):
            cams = json.loads((posed["root"] / p["scene"] / "cameras.json").read_text())["images"]
            c1, c2 = (cams[n] for n in p["names"])
            K1, K2 = (np.array(c["K"]) - np.array([[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]]) for c in (c1, c2))
            R1, R2 = np.array(c1["R"]), np.array(c2["R"])
            R = R2 @ R1.T
            t = np.array(c2["t"]) - R @ np.array(c1["t"])
            np.testing.assert_allclose(p["R"], R, atol=1e-12)
            np.testing.assert_allclose(p["t"], t / np.linalg.norm(t), atol=1e-12)
            assert p["cx1"] == pytest.approx(K1[0, 2]) and p["f1"] == pytest.approx(520.0)
            assert 5.0 <= rotation_angle_deg(R) < 60.0
            # Sampson distance in pixels, written out here with numpy alone.
            pix = np.c_[p["x"][:, :2] @ K1[:2, :2].T + K1[:2, 2], p["x"][:, 2:] @ K2[:2, :2].T + K2[:2, 2]]
            tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
            F = np.linalg.inv(K2).T @ tx @ R @ np.linalg.inv(K1)
            h1, h2 = np.c_[pix[:, :2], np.ones(len(pix))], np.c_[pix[:, 2:], np.ones(len(pix))]
            Fx1, Ftx2 = h1 @ F.T, h2 @ F
            num = np.sum(h2 * Fx1, 1)
            d = np.abs(num) / np.sqrt(Fx1[:, 0] ** 2 + Fx1[:, 1] ** 2 + Ftx2[:, 0] ** 2 + Ftx2[:, 1] ** 2)
            np.testing.assert_allclose(p["ys_px"], d, rtol=1e-6, atol=1e-9)
            # The renderer's own surface points: a match of the same 3D point seen twice is an inlier (a wrong
            # match can be one too, when it lies near its epipolar line), an outlier never is one.
            r = posed["renders"][p["scene"]]
            same = true3d_flags(r["planes"], r["views"][p["names"][0]], r["views"][p["names"][1]], pix)
            inl, out = p["ys_px"] <= 2.0, p["ys_px"] >= 10.0
            assert inl.sum() >= 15 and not (same & out).any()
            if same.sum() >= 10:
                assert inl[same].mean() > 0.95 and np.median(p["ys_px"][same]) < 1.0, p["names"]


def test_split_by_scene_with_provenance(posed):
    scenes, licenses = {}, {}
    for part in ("train", "val"):
        with h5py.File(posed[part], "r") as f:
            scenes[part] = json.loads(f.attrs["scenes"])
            licenses[part] = json.loads(f.attrs["licenses"])
            assert f.attrs["command"].startswith("corrmamba data posed ") and f.attrs["split"] == part
        assert {p["scene"] for p in _pairs(posed[part])} == set(scenes[part])
    assert scenes == {"train": ["box_a"], "val": ["box_b"]}
    assert licenses == {"train": {"box_a": "CC0"}, "val": {"box_b": "CC BY 4.0"}}
    assert posed["summary"]["val_scenes"] == ["box_b"]
    with h5py.File(posed["train"], "r") as f:
        command = f.attrs["command"]
    assert "--val-scenes box_b" in command and "--pairs-per-scene 4" in command


def test_split_scenes_by_fraction_is_stratified_and_deterministic():
    kinds = ["object"] * 15 + ["indoor"] * 4 + ["outdoor"]
    scenes = [PosedScene(f"s{i:02d}", [], kind=k) for i, k in enumerate(kinds)]
    a = split_scenes(scenes, 0, val_fraction=0.2)
    assert a == split_scenes(scenes, 0, val_fraction=0.2)
    assert len(a.val) == 4 and not set(a.val) & set(a.train) and set(a.val) | set(a.train) == {s.name for s in scenes}
    by = {s.name: s.kind for s in scenes}
    assert sorted(by[n] for n in a.val) == ["indoor", "object", "object", "object"]
    assert any(split_scenes(scenes, seed, val_fraction=0.2).val != a.val for seed in range(1, 5))
    assert split_scenes(scenes, 0, ["s03", "s19"]).val == ["s03", "s19"]
    with pytest.raises(ValueError):
        split_scenes(scenes, 0, ["nope"])


def _orbit_scene(name: str, n: int, step_deg: float) -> PosedScene:
    K = intrinsics_matrix(500.0, 500.0, 320.0, 240.0)
    ims = []
    for k in range(n):
        a = math.radians(step_deg * k)
        R, t = look_at(np.array([2 * math.sin(a), 0.0, -2 * math.cos(a)]), np.zeros(3))
        ims.append(PosedImage(f"{k}.jpg", ROOT / "none", K, R, t))
    return PosedScene(name, ims)


def test_candidate_pairs_are_binned_balanced_and_seeded():
    scene = _orbit_scene("orbit", 30, 2.5)
    cands = candidate_pairs(scene, 0)
    bins = [next(b for b, (lo, hi) in enumerate(ROTATION_BINS) if lo <= a < hi)
            for a in (rotation_angle_deg(scene.images[j].R @ scene.images[i].R.T) for i, j in cands)]
    assert len(set(map(frozenset, cands))) == len(cands)
    assert np.bincount(bins[:40], minlength=4).tolist() == [10, 10, 10, 10]  # round-robin over the bins
    assert cands == candidate_pairs(scene, 0) and cands != candidate_pairs(scene, 1)
    assert {frozenset(c) for c in cands} == {frozenset(c) for c in candidate_pairs(scene, 1)}
    assert any(i > j for i, j in cands) and any(i < j for i, j in cands)  # both directions
    assert parse_bins("5,15,30") == ((5.0, 15.0), (15.0, 30.0))
    with pytest.raises(ValueError):
        parse_bins("10,5")


def test_dataset_ignore_band_reaches_the_loss(posed):
    ds = CorrespondenceDataset(str(posed["train"]), max_n=1500, seed=3)
    with h5py.File(posed["train"], "r") as f:
        d_px = np.asarray(f["ys_px"]["0"]).reshape(-1)
    it = CorrespondenceDataset(str(posed["train"]))[0]
    labels, valid = pixel_labels(d_px)
    np.testing.assert_array_equal(it["labels"].numpy(), labels.astype(np.float32))
    np.testing.assert_array_equal(it["label_mask"].numpy(), valid)
    assert 0 < (~valid).sum() < len(valid)
    wide = CorrespondenceDataset(str(posed["train"]), inlier_px=1.0, outlier_px=30.0)[0]
    assert wide["label_mask"].sum() < it["label_mask"].sum()

    batch = collate_padded([ds[0], ds[1]])
    assert batch["label_mask"].shape == batch["mask"].shape and not batch["label_mask"][~batch["mask"]].any()
    ignored = batch["mask"] & ~batch["label_mask"]
    assert ignored.any()
    logits = torch.randn(batch["labels"].shape, generator=torch.Generator().manual_seed(0), requires_grad=True)
    loss = classification_loss(logits, batch["labels"], batch["mask"], batch["label_mask"])
    loss.backward()
    assert torch.all(logits.grad[ignored] == 0) and logits.grad[batch["label_mask"]].abs().sum() > 0
    # Ignored matches change nothing: any logits or labels there give the same loss ...
    other = logits.detach().clone()
    other[ignored] = 50.0
    flipped = batch["labels"].clone()
    flipped[ignored] = 1.0 - flipped[ignored]
    assert torch.equal(classification_loss(other, flipped, batch["mask"], batch["label_mask"]), loss.detach())
    # ... the loss of the sets without them.
    assert torch.equal(classification_loss(logits.detach(), batch["labels"], batch["mask"] & batch["label_mask"]),
                       loss.detach())
    assert not torch.equal(classification_loss(logits.detach(), batch["labels"], batch["mask"]), loss.detach())


def test_files_without_pixel_distances_are_unchanged(tmp_path):
    path = tmp_path / "old.h5"
    write_oanet_dump(path, n_pairs=3, n=200)
    ds = CorrespondenceDataset(str(path))
    items = [ds[i] for i in range(3)]
    with h5py.File(path, "r") as f:
        for i, it in enumerate(items):
            ys = np.asarray(f["ys"][str(i)], np.float32).reshape(-1)
            np.testing.assert_array_equal(it["labels"].numpy(), (ys < 1e-4).astype(np.float32))
            assert it["label_mask"].all()
    batch = collate_padded(items)
    gen = torch.Generator().manual_seed(1)
    out = {"logits": [torch.randn(batch["labels"].shape, generator=gen) for _ in range(2)],
           "essentials": [torch.randn(3, 3, 3, generator=gen) for _ in range(2)]}
    before, _ = corrmamba_loss(out, batch["labels"], batch["E"], batch["mask"], 0.5)
    after, _ = corrmamba_loss(out, batch["labels"], batch["E"], batch["mask"], 0.5, label_mask=batch["label_mask"])
    assert torch.equal(before, after)


def test_colmap_model_input_gives_the_folder_labels(posed, tmp_path):
    pycolmap = pytest.importorskip("pycolmap")
    folder = posed["root"] / "box_a"
    cams = json.loads((folder / "cameras.json").read_text())["images"]
    rec = pycolmap.Reconstruction()
    for k, name in enumerate(sorted(cams), 1):
        K = np.array(cams[name]["K"])
        # SIMPLE_RADIAL with k = 0: the undistortion path, which must give the pinhole labels.
        rec.add_camera_with_trivial_rig(pycolmap.Camera(model="SIMPLE_RADIAL", width=W, height=H,
                                                        params=[K[0, 0], K[0, 2], K[1, 2], 0.0], camera_id=k))
        T = np.c_[np.array(cams[name]["R"]), np.array(cams[name]["t"])]
        rec.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=k, image_id=k), pycolmap.Rigid3d(T))
    model = tmp_path / "sparse" / "0"
    model.mkdir(parents=True)
    rec.write(str(model))
    # An unposed collection's layout: images/ and source.json (license, kind, source) side by side.
    collection = tmp_path / "box_a"
    shutil.copytree(folder / "images", collection / "images")
    (collection / "source.json").write_text(json.dumps({"source": "lab/box", "license": "CC0", "kind": "object"}))
    out = tmp_path / "colmap.h5"
    s = _run(["data", "posed", "--colmap", str(model), "--images", str(collection / "images"), "--out-train",
              str(out), "--pairs-per-scene", "2", "--workers", "1", "--json"])
    assert s["train_scenes"] == ["box_a"] and s["val_scenes"] == [] and s["train"]["pairs"] == 2
    with h5py.File(out, "r") as f:
        assert json.loads(f.attrs["licenses"]) == {"box_a": "CC0"}
        assert json.loads(f.attrs["kinds"]) == {"box_a": "object"}
        assert json.loads(f.attrs["sources"]) == {"box_a": f"lab/box, reconstructed as {model}"}
    ref = {p["names"]: p for p in _pairs(posed["train"])}
    for p in _pairs(out):
        q = ref[p["names"]]  # the same pairs: the scene's name keys its pair order
        np.testing.assert_allclose(p["ys_px"], q["ys_px"], atol=1e-6)
        np.testing.assert_allclose(p["x"], q["x"], atol=1e-9)


def _job_with_a_sigterm_handler(seed: int, j: int) -> list:
    signal.signal(signal.SIGTERM, lambda *_: None)  # as pycolmap's glog does on import
    return [seed, j]


def test_pool_jobs_leave_sigterm_to_the_pool():
    # The pool stops its workers with SIGTERM: a handler a job's library installed would print a trace.
    before = signal.getsignal(signal.SIGTERM)
    try:
        assert _Call(_job_with_a_sigterm_handler, 7)(3) == [7, 3]
        assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL
    finally:
        signal.signal(signal.SIGTERM, before)


def test_train_has_the_pixel_label_flags():
    args = build_parser(["train"]).parse_args(["train", "--data", "a.h5", "--val", "b.h5", "--out", "r",
                                               "--inlier-px", "1.5", "--outlier-px", "8"])
    assert (args.inlier_px, args.outlier_px) == (1.5, 8.0)
    with pytest.raises(ValueError):
        pixel_labels(np.zeros(1), 3.0, 2.0)


@pytest.mark.skipif(not REALTRAIN.is_dir(), reason="real posed scenes are not beside the repository")
def test_real_posed_scenes_read_split_and_have_pairs():
    scenes = find_scenes(REALTRAIN)
    assert len(scenes) >= 20
    split = split_scenes(scenes, 0, val_fraction=0.2)
    assert not set(split.train) & set(split.val) and len(split.val) == round(0.2 * len(scenes))
    for s in scenes:
        assert s.images and s.license
        assert candidate_pairs(s, 0), s.name


def test_ship_records_the_real_scenes_and_the_rule_and_data_card_replans_them(posed, tmp_path):
    """A card shipped from a run on `data posed` files lists each scene with its pairs and license (read from
    the files), the rule /pose runs and the replaced card; `data card` plans one posed command for both files."""
    from model import checkpoint as ck
    from model.commands.data_card import planned
    from model.commands.ship import ship
    from model.network import CorrMamba, CorrMambaConfig
    from model.predictor import Predictor

    train, val = str(posed["train"]), str(posed["val"])
    torch.manual_seed(0)
    render = tmp_path / "r.h5"  # a render file the run added: listed from the command it records
    assert cli_main(["data", "render", "--out", str(render), "--pairs", "1", "--seed", "2", "--views", "2",
                     "--workers", "1"]) == 0
    meta = {"command": "corrmamba train", "data": f"{train},{train},{render}", "val": val}
    src = ck.save_checkpoint(tmp_path / "best.pt", CorrMamba(CorrMambaConfig(width=32, layers=2, clusters=16)),
                             version="0.0.1+step3", step=3, meta=meta)
    synth = {"file": "data/s.h5", "command": "corrmamba data synth --out data/s.h5 --pairs 3 --seed 1"}
    previous = {"version": "0.0.1+step1", "weights_file": "corrmamba.pt", "sha256": "ab" * 32, "pose_rule": "pick",
                "data": [synth, {"file": val, "command": f"corrmamba data synth --out {val} --pairs 1"}]}
    out = tmp_path / "w" / "corrmamba.pt"
    out.parent.mkdir()
    card = ship(src, out, pose_rule="filter", previous=previous)
    assert card["pose_rule"] == "filter" and Predictor.load(out).info.pose_rule == "filter"
    assert card["previous_model"] == {"version": "0.0.1+step1", "sha256": "ab" * 32, "pose_rule": "pick"}
    assert card["training"]["init"] == "corrmamba.pt 0.0.1+step1" and "step 3" in card["training"]["checkpoint"]
    files = [d["file"] for d in card["data"]]
    assert files == ["data/s.h5", train, str(render), val]  # the lineage kept, a file the run replaced not twice
    assert card["data"][2]["command"].startswith(f"corrmamba data render --out {render} --pairs 1 --seed 2")
    assert card["data"][2]["pairs"] == 1 and "scenes" not in card["data"][2]
    real = {d["split"]: d for d in card["data"][1:] if "scenes" in d}
    assert real["train"]["scenes"] == {"box_a": {"pairs": real["train"]["pairs"], "license": "CC0",
                                                 "kind": "object", "source": "test render"}}
    assert real["val"]["scenes"]["box_b"]["license"] == "CC BY 4.0" and real["val"]["pairs"] > 0
    assert real["train"]["command"] == real["val"]["command"]
    plan = planned(card)
    assert [(f, argv[:2], exists) for f, argv, exists in plan] == [
        ("data/s.h5", ["data", "synth"], False), (train, ["data", "posed"], True),
        (str(render), ["data", "render"], True), (val, ["data", "posed"], True)]
    with pytest.raises(ValueError, match="pose_rule 'vote'"):
        ship(src, out, pose_rule="vote")
