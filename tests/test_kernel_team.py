"""The extension's own thread team (model/csrc/pool.h): the same outputs as OpenMP, safe across threads and
forks, and used by a predictor only for its forward."""

from __future__ import annotations

import multiprocessing as mp
import threading

import numpy as np
import pytest
import torch

from model.native import load
from model.predictor import MatchInput, Predictor, pad_batch

ext = load()
pytestmark = pytest.mark.skipif(ext is None, reason="needs the extension")


def _sets(seed: int = 0) -> list[MatchInput]:
    rng = np.random.default_rng(seed)
    return [MatchInput(rng.uniform(-0.6, 0.6, (n, 4)).astype(np.float32), rng.uniform(0.3, 1.0, n),
                       rng.random(n) < 0.5) for n in (700, 64, 333)]


def _run(p: Predictor, team: int, sets: list[MatchInput]) -> list[np.ndarray]:
    prev = ext.set_threads(team)
    try:
        out = p.fast(*pad_batch(sets))  # the forward alone: predict() would set its own team
    finally:
        ext.set_threads(prev)
    return [out["logits"][-1].float().numpy(), out["essentials"][-1].double().numpy()]


@pytest.mark.parametrize("dtype", ["fp32", "bf16"])
@torch.inference_mode()
def test_team_gives_the_openmp_outputs_bit_for_bit(dtype):
    """Every reduction runs in fixed chunks, so the split of the work over threads cannot change a bit."""
    p = Predictor.load(dtype=dtype)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        want = _run(p, 0, _sets())
        torch.set_num_threads(1)  # the service's setting: one torch thread, the team for the kernels
        for team in (2, 3):
            got = _run(p, team, _sets())
            for a, b in zip(want, got, strict=True):
                assert np.array_equal(a, b)
    finally:
        torch.set_num_threads(threads)


@torch.inference_mode()
def test_team_serves_two_calling_threads_at_once():
    """A second thread that finds the team busy runs its region alone: both get their own, exact results."""
    ps = [Predictor.load(dtype="fp32") for _ in range(2)]
    inputs = [_sets(1), _sets(2)]
    want = [_run(p, 0, s)[0] for p, s in zip(ps, inputs, strict=True)]
    got: dict[int, list[np.ndarray]] = {}

    def work(i: int) -> None:
        with torch.inference_mode():
            got[i] = [ps[i].fast(*pad_batch(inputs[i]))["logits"][-1].numpy() for _ in range(3)]

    prev = ext.set_threads(2)  # process-wide: set once, not by each thread
    try:
        threads = [threading.Thread(target=work, args=(i,)) for i in range(2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    finally:
        ext.set_threads(prev)
    for i in range(2):
        for g in got[i]:
            assert np.array_equal(g, want[i])


def test_team_runs_many_short_regions_in_a_row():
    """Regions back to back (the workers join some late, some not at all): every one exact."""
    rng = np.random.default_rng(0)
    w = torch.randn(40, 256)
    wt = torch.zeros(256, 48)
    wt[:, :40] = w.t()
    prev = ext.set_threads(2)
    try:
        for i in range(300):
            x = torch.from_numpy(rng.standard_normal((int(rng.integers(64, 1500)), 256)).astype(np.float32))
            (got,) = ext.linear_f32(x, wt, 40)
            if i % 3 == 0:
                ext.set_threads(0)
                (want,) = ext.linear_f32(x, wt, 40)
                ext.set_threads(2)
                assert torch.equal(got, want)
            assert torch.allclose(got, x @ w.t(), atol=1e-4, rtol=1e-4)
    finally:
        ext.set_threads(prev)


def _child(q) -> None:
    torch.set_num_threads(1)  # libgomp's own team does not survive a fork; this test is about ours
    with torch.inference_mode():
        q.put(_run(Predictor.load(dtype="fp32"), 2, _sets())[0])


@torch.inference_mode()
def test_team_works_in_a_forked_child():
    """A child forked after the parent started its workers has none of them; it starts its own."""
    p = Predictor.load(dtype="fp32")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        want = _run(p, 2, _sets())[0]  # the parent's workers now exist
    finally:
        torch.set_num_threads(threads)
    ctx = mp.get_context("fork")
    q = ctx.Queue()
    child = ctx.Process(target=_child, args=(q,))
    child.start()
    got = q.get(timeout=120)
    child.join(timeout=60)
    assert child.exitcode == 0
    assert np.array_equal(got, want)


def test_predictor_uses_the_team_for_its_forward_only(monkeypatch):
    monkeypatch.setenv("OMP_WAIT_POLICY", "PASSIVE")
    p = Predictor.load(dtype="fp32")
    p.max_threads = 2
    seen = []

    def spying(call):  # the Python fast forward and the native forward's entry alike
        def spy(*args, **kwargs):
            team = ext.set_threads(0)  # the setting, read and put back
            ext.set_threads(team)
            seen.append(team or torch.get_num_threads())
            return call(*args, **kwargs)

        return spy

    monkeypatch.setattr(p.fast, "_forward", spying(p.fast._forward))
    monkeypatch.setattr(p.fast, "native_outputs", spying(p.fast.native_outputs))
    before = torch.get_num_threads()
    try:
        p.predict(_sets()[1:2])
        assert seen == [2] and torch.get_num_threads() == 1  # kernels on the team, torch's ops on one thread
        assert ext.set_threads(0) == 0  # restored after the forward
        monkeypatch.setenv("OMP_WAIT_POLICY", "ACTIVE")
        p.predict(_sets()[1:2])
        assert seen[-1] == torch.get_num_threads() == 2  # spinning OpenMP: the kernels stay on OpenMP
    finally:
        torch.set_num_threads(before)
