"""CorrespondenceDataset / collate_padded / BucketBatchSampler on small hand-made OANet files."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from model.data.dataset import BucketBatchSampler, CorrespondenceDataset, collate_padded
from model.data.hdf5 import PairRecord, write_record
from model.geometry import angle_axis_to_rotation, skew, symmetric_epipolar_distance_np

SIZES = [5, 12, 9, 30, 7, 12]


def _record(rng: np.random.Generator, n: int) -> PairRecord:
    R = angle_axis_to_rotation(rng.normal(0, 0.2, 3))
    t = rng.normal(size=3)
    x = rng.normal(0, 0.5, (n, 4))
    return PairRecord(x, symmetric_epipolar_distance_np(x, R, t), R, t, rng.uniform(0.2, 1, n),
                      rng.random(n) < 0.5, np.eye(3), np.eye(3))


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("ds")
    rng = np.random.default_rng(0)
    recs = [_record(rng, n) for n in SIZES]
    recs[0].ys[:2] = 1e-6  # guaranteed inliers
    ours, plain = d / "ours.h5", d / "yfcc_like.h5"
    with h5py.File(ours, "w") as f:
        for i, r in enumerate(recs):
            write_record(f, str(i), r)
    with h5py.File(plain, "w") as f:  # a dump without side information
        for i, r in enumerate(recs):
            for g, v in (("xs", r.x[None]), ("ys", r.ys[:, None]), ("Rs", r.R), ("ts", r.t[:, None])):
                f.require_group(g).create_dataset(str(i), data=v)
    return ours, plain, recs


def test_items(files):
    ours, plain, recs = files
    ds = CorrespondenceDataset(str(ours))
    assert len(ds) == len(SIZES) and ds.lengths == SIZES
    it = ds[0]
    assert it["x"].shape == (5, 4) and it["x"].dtype == torch.float32
    np.testing.assert_allclose(it["x"].numpy(), recs[0].x, rtol=1e-6)
    np.testing.assert_allclose(it["side"][:, 0].numpy(), recs[0].ratios, rtol=1e-6)
    np.testing.assert_array_equal(it["side"][:, 1].numpy(), recs[0].mutual.astype(np.float32))
    assert torch.all(it["side"][:, 2] == 1)
    np.testing.assert_array_equal(it["labels"].numpy(), (recs[0].ys < 1e-4).astype(np.float32))
    assert it["labels"][:2].sum() == 2
    E = skew(it["t"]) @ it["R"]
    torch.testing.assert_close(it["E"], E)
    assert it["R"].shape == (3, 3) and it["t"].shape == (3,)

    no_side = CorrespondenceDataset(str(plain))[1]
    assert no_side["side"].shape == (12, 3) and torch.all(no_side["side"] == 0)
    switched_off = CorrespondenceDataset(str(ours), side_channels=False)[1]
    assert torch.all(switched_off["side"] == 0)


def test_subsampling_to_max_n(files):
    ours, _, recs = files
    ds = CorrespondenceDataset(str(ours), max_n=8, seed=3)
    it = ds[3]
    assert it["x"].shape == (8, 4)
    # Subsampled rows are rows of the set, with their own labels.
    full = recs[3].x.astype(np.float32)
    rows = [int(np.flatnonzero(np.all(np.isclose(full, r), axis=1))[0]) for r in it["x"].numpy()]
    np.testing.assert_array_equal(it["ys"].numpy(), recs[3].ys[rows].astype(np.float32))
    assert ds[0]["x"].shape == (5, 4)  # small sets untouched


def test_collate_pads_and_masks(files):
    ours, _, _ = files
    ds = CorrespondenceDataset(str(ours))
    batch = collate_padded([ds[0], ds[3], ds[1]])
    assert batch["x"].shape == (3, 30, 4) and batch["side"].shape == (3, 30, 3)
    assert batch["mask"].dtype == torch.bool
    assert batch["mask"].sum(1).tolist() == [5, 30, 12]
    for key in ("x", "side", "labels", "ys"):
        assert torch.all(batch[key][~batch["mask"]] == 0)
    torch.testing.assert_close(batch["x"][2, :12], ds[1]["x"])
    assert batch["R"].shape == (3, 3, 3) and batch["t"].shape == (3, 3) and batch["E"].shape == (3, 3, 3)


def test_bucket_sampler_and_loader(files):
    ours, _, _ = files
    lengths = [int(v) for v in np.random.default_rng(1).integers(50, 2000, 200)]
    s = BucketBatchSampler(lengths, 8, shuffle=True, seed=0)
    batches = list(s)
    assert len(batches) == len(s) == 25
    assert sorted(i for b in batches for i in b) == list(range(200))
    pad = np.mean([max(lengths[i] for i in b) * len(b) - sum(lengths[i] for i in b) for b in batches])
    rng = np.random.default_rng(2)
    perm = rng.permutation(200)
    rand_pad = np.mean([max(lengths[i] for i in b) * 8 - sum(lengths[i] for i in b)
                        for b in np.split(perm, 25)])
    assert pad < 0.25 * rand_pad
    s.set_epoch(1)
    assert list(s) != batches  # new order each epoch
    assert list(BucketBatchSampler(lengths, 8, shuffle=True, seed=0)) == batches  # reproducible

    ds = CorrespondenceDataset(str(ours))
    sampler = BucketBatchSampler(ds.lengths, 2, seed=0)
    loader = DataLoader(ds, batch_sampler=sampler, collate_fn=collate_padded, num_workers=2)
    seen = []
    for b in loader:
        assert b["x"].shape[1] == int(b["mask"].sum(1).max())
        seen += b["index"].tolist()
    assert sorted(seen) == list(range(len(SIZES)))


def test_every_draw_is_fresh_and_copies_differ(files):
    ours, _, _ = files
    a = CorrespondenceDataset(str(ours), max_n=8, seed=3, stream=0)
    b = CorrespondenceDataset(str(ours), max_n=8, seed=3, stream=1)
    first, again, copy = a[3]["x"], a[3]["x"], b[3]["x"]
    assert not torch.equal(first, again) and not torch.equal(first, copy)
    a.set_epoch(1)
    a._draws[:] = 0  # a resumed run: counters restart, the epoch differs
    assert not torch.equal(first, a[3]["x"])
    c = CorrespondenceDataset(str(ours), max_n=8, seed=3, stream=0)
    assert torch.equal(first, c[3]["x"])  # reproducible


def test_roll_augmentation_keeps_the_labels_exact(files):
    ours, _, recs = files
    ds = CorrespondenceDataset(str(ours), augment=True, seed=1)
    ds.ROLL_P = 1.0
    it = ds[3]
    assert not np.allclose(it["x"].numpy(), recs[3].x, atol=1e-3)  # turned
    d = symmetric_epipolar_distance_np(it["x"].numpy().astype(np.float64), it["R"].numpy().astype(np.float64),
                                       it["t"].numpy().astype(np.float64))
    np.testing.assert_allclose(d, recs[3].ys, rtol=1e-3, atol=1e-6)


def test_label_threshold_sets_the_training_labels(tmp_path):
    """A tighter label threshold relabels only the points between the two thresholds as outliers."""
    rec = _record(np.random.default_rng(1), 12)
    rec.ys[:3] = [1e-6, 1e-6, 5e-5]  # inliers at both thresholds; an inlier at 1e-4, an outlier at 2e-5
    path = tmp_path / "labels.h5"
    with h5py.File(path, "w") as f:
        write_record(f, "0", rec)
    loose = CorrespondenceDataset(str(path))[0]["labels"].numpy()
    tight = CorrespondenceDataset(str(path), label_threshold=2e-5)[0]["labels"].numpy()
    np.testing.assert_array_equal(tight, (rec.ys < 2e-5).astype(np.float32))
    assert loose[2] == 1 and tight[2] == 0 and tight[:2].sum() == 2
    assert np.all(tight <= loose)
    with pytest.raises(ValueError, match="label_threshold"):
        CorrespondenceDataset(str(path), label_threshold=0.0)
