"""The C++ kNN kernel against the plain reference ``spatial_knn_ref`` (same fp32 arithmetic, stable sort):
random, tied, padded, tiny and maximum-size sets, on every vector ISA the CPU has."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from model.knn import spatial_knn, spatial_knn_ref
from model.native import load

FIXTURE = Path(__file__).parent / "fixtures" / "network_fp32.npz"


@pytest.fixture(scope="module")
def ext():
    e = load()
    if e is None:
        pytest.skip("C++ kernel unavailable: spatial_knn runs the reference")
    return e


@pytest.fixture(scope="module")
def isas(ext) -> list[int]:
    return list(range(int(ext.best_isa()) + 1))  # 0 = scalar, 1 = AVX2, 2 = AVX-512


def _prefix_mask(lengths: list[int], n: int) -> torch.Tensor:
    return torch.arange(n)[None, :] < torch.tensor(lengths)[:, None]


def _kernel(ext, x: torch.Tensor, mask: torch.Tensor | None, k: int, isa: int) -> torch.Tensor:
    lengths = None if mask is None else mask.sum(1)
    return ext.knn(x, lengths, k, isa)


def _check_sorted_by_distance_then_index(x: torch.Tensor, idx: torch.Tensor, n: int) -> None:
    """Rows of valid anchors are strictly increasing in (distance, index) and hold only valid points."""
    xd = x[:n].double()
    rows = idx[:n]
    assert int(rows.max()) < n
    d = ((xd[rows] - xd[:, None]) ** 2).sum(-1)
    later = (d[:, 1:] > d[:, :-1]) | ((d[:, 1:] == d[:, :-1]) & (rows[:, 1:] > rows[:, :-1]))
    assert bool(later.all())


@pytest.mark.parametrize("n", [17, 300, 2000])
def test_random_sets_match_reference(ext, isas, n):
    g = torch.Generator().manual_seed(n)
    x = torch.rand(2, n, 4, generator=g) * 2 - 1
    ref = spatial_knn_ref(x, None, 9)
    for isa in isas:
        assert torch.equal(_kernel(ext, x, None, 9, isa), ref), f"isa {isa}"
    _check_sorted_by_distance_then_index(x[0], ref[0], n)


@pytest.mark.parametrize("case", ["duplicates", "grid", "identical"])
def test_exact_ties_go_to_the_lower_index(ext, isas, case):
    g = torch.Generator().manual_seed(1)
    if case == "duplicates":  # every point three times, shuffled
        base = torch.rand(100, 4, generator=g)
        x = base.repeat(3, 1)[torch.randperm(300, generator=g)][None]
    elif case == "grid":  # small integers: many exactly equal distances
        x = torch.randint(0, 4, (1, 500, 4), generator=g).float()
    else:
        x = torch.full((1, 50, 4), 0.25)
    ref = spatial_knn_ref(x, None, 9)
    for isa in isas:
        assert torch.equal(_kernel(ext, x, None, 9, isa), ref), f"isa {isa}"
    _check_sorted_by_distance_then_index(x[0], ref[0], x.shape[1])
    if case == "identical":  # all distances 0: the first nine points, in order, for every anchor
        assert torch.equal(ref[0], torch.arange(9).expand(50, 9))


def test_padded_set_equals_set_alone(ext, isas):
    g = torch.Generator().manual_seed(2)
    lengths = [700, 5, 0, 333]
    n = max(lengths)
    x = torch.rand(len(lengths), n, 4, generator=g)
    mask = _prefix_mask(lengths, n)
    x = x * mask[..., None]  # padding as pad_batch writes it (zeros), which must never be picked
    ref = spatial_knn_ref(x, mask, 9)
    for isa in isas:
        assert torch.equal(_kernel(ext, x, mask, 9, isa), ref), f"isa {isa}"
    batched = spatial_knn(x, mask, 9)
    assert torch.equal(batched, ref)
    for b, nb in enumerate(lengths):
        alone = spatial_knn(x[b : b + 1, :nb].contiguous(), None, 9)[0]
        assert torch.equal(batched[b, :nb], alone)
        assert torch.equal(batched[b, nb:], torch.arange(nb, n)[:, None].expand(-1, 9))  # padded anchors: self


@pytest.mark.parametrize(("n", "k"), [(1, 9), (5, 9), (9, 9), (10, 9), (40, 64), (3, 1)])
def test_tiny_sets_and_k_above_n(ext, isas, n, k):
    x = torch.rand(1, n, 4, generator=torch.Generator().manual_seed(n + k))
    ref = spatial_knn_ref(x, None, k)
    assert ref.shape == (1, n, k)
    for isa in isas:
        assert torch.equal(_kernel(ext, x, None, k, isa), ref), f"isa {isa}"
    if k > n:  # all n points, then the anchor itself
        assert torch.equal(torch.sort(ref[0, :, :n], dim=-1).values, torch.arange(n).expand(n, n))
        assert torch.equal(ref[0, :, n:], torch.arange(n)[:, None].expand(-1, k - n))


def test_empty_and_non_finite_points(ext, isas):
    assert ext.knn(torch.zeros(2, 0, 4), None, 9).shape == (2, 0, 9)
    x = torch.rand(1, 64, 4, generator=torch.Generator().manual_seed(3))
    x[0, 3, 1] = float("nan")
    x[0, 7, 0] = float("inf")
    x[0, 11, 2] = 3e38  # finite, but every squared distance overflows
    ref = spatial_knn_ref(x, None, 9)
    for isa in isas:
        assert torch.equal(_kernel(ext, x, None, 9, isa), ref), f"isa {isa}"
    for bad in (3, 7, 11):
        assert torch.equal(ref[0, bad], torch.full((9,), bad))
        assert not bool((ref[0, torch.arange(64) != bad] == bad).any())


def test_maximum_size_set(ext):
    n = 8192
    g = torch.Generator().manual_seed(4)
    x = torch.rand(2, n, 4, generator=g)
    mask = _prefix_mask([n, 6000], n)
    got = spatial_knn(x, mask, 9)
    alone = spatial_knn(x[1:, :6000].contiguous(), None, 9)[0]
    assert torch.equal(got[1, :6000], alone)
    assert torch.equal(got[1, 6000:], torch.arange(6000, n)[:, None].expand(-1, 9))
    assert torch.equal(got[0], spatial_knn_ref(x[:1], None, 9)[0])


def test_other_dtypes_use_the_fp32_graph():
    x = torch.rand(1, 200, 4, generator=torch.Generator().manual_seed(5)).to(torch.bfloat16)
    assert torch.equal(spatial_knn(x, None, 9), spatial_knn_ref(x.float(), None, 9))


def test_non_prefix_mask_is_rejected():
    mask = torch.ones(1, 10, dtype=torch.bool)
    mask[0, 4] = False
    with pytest.raises(ValueError, match="prefix"):
        spatial_knn(torch.rand(1, 10, 4), mask, 9)


def test_same_graph_as_the_previous_implementation_up_to_ties():
    """The committed fixture recorded the graph of the former cdist/topk kNN. Its rows may differ only where
    that version broke exact ties arbitrarily or its |a|² + |b|² − 2ab distances misranked a near tie: in exact
    (float64) distances the new neighbours are never farther, and the sets agree on almost every anchor."""
    if not FIXTURE.exists():
        pytest.skip(f"fixture {FIXTURE} missing")
    data = np.load(FIXTURE)
    for name in sorted({key.split("/")[0] for key in data.files if "/" in key}):
        x = torch.from_numpy(data[f"{name}/x"])
        old = torch.from_numpy(data[f"{name}/knn0"].astype(np.int64))
        new = spatial_knn(x[None], None, old.shape[1])[0]
        xd = x.double()
        d_new = ((xd[new] - xd[:, None]) ** 2).sum(-1).sort(-1).values
        d_old = ((xd[old] - xd[:, None]) ** 2).sum(-1).sort(-1).values
        assert bool((d_new <= d_old * (1 + 1e-6) + 1e-12).all()), name
        differ = (new.sort(-1).values != old.sort(-1).values).any(-1)
        assert float(differ.float().mean()) <= 0.05, f"{name}: {int(differ.sum())} neighbour sets differ"


@pytest.mark.parametrize("n", [256, 1000])
def test_swept_sets_match_the_reference_on_clustered_and_non_finite_points(ext, isas, n):
    """Sets of 256 points or more are swept in the order of their first coordinate: correspondences near a
    plane (inliers) among uniform outliers, points sharing a first coordinate, and non-finite points."""
    g = torch.Generator().manual_seed(n)
    x = torch.rand(1, n, 4, generator=g) * 2 - 1
    inl = torch.arange(0, n, 4)
    x[0, inl, 2:] = x[0, inl, :2] + 0.01 * torch.randn(len(inl), 2, generator=g)  # x2 ≈ x1: a 2-D sheet
    x[0, 1::10, 0] = x[0, 0, 0]  # a tenth share one first coordinate: ties in the sort
    x[0, 5, 0] = float("nan")
    x[0, 6, 0] = float("inf")
    x[0, 7, 3] = float("nan")
    x[0, 8, 0] = 3e38  # finite first coordinate whose square overflows
    ref = spatial_knn_ref(x, None, 16)
    for isa in isas:
        assert torch.equal(_kernel(ext, x, None, 16, isa), ref), f"isa {isa}"
    for bad in (5, 6, 7, 8):
        assert torch.equal(ref[0, bad], torch.full((16,), bad))
