"""`corrmamba bench model` and `corrmamba bench train`: what they time and report, on a scripted clock (the
median of the timed calls, warm-up left out, the rates derived from it), and the commands run end to end and
print their JSON. Real speed is measured by the benchmarks on a quiet machine, never by tests."""

from __future__ import annotations

import argparse
import json
import types

import numpy as np
import pytest
import torch

from model.network import STAGES


def _run(module, argv: list[str], capsys) -> dict | list:
    parser = argparse.ArgumentParser()
    module.add_arguments(parser)
    threads = torch.get_num_threads()
    try:
        assert module.main(parser.parse_args(argv)) == 0
    finally:
        torch.set_num_threads(threads)
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


class ScriptedClock:
    """``time.perf_counter`` for the benchmark module: advances only when the timed work says so."""

    def __init__(self) -> None:
        self.now = 100.0

    def perf_counter(self) -> float:
        return self.now


# Seconds of each call: the warm-up is slow, the timed ones take 5, 1, 3, 2, 9 ms: median 3 ms (mean 4; with a
# warm-up call counted the median would be 4 too).
WARM_UP_S, TIMED_S = 1.5, [0.005, 0.001, 0.003, 0.002, 0.009]


def test_bench_model_reports_the_median_of_the_timed_forwards(monkeypatch):
    from model.commands import bench_model as bm
    from model.runtime import forward_threads, team_threads

    clock = ScriptedClock()
    monkeypatch.setattr(bm, "time", types.SimpleNamespace(perf_counter=clock.perf_counter))
    durations = iter([WARM_UP_S, *TIMED_S])
    calls = []

    def predict(sets):
        calls.append(sets)
        clock.now += next(durations)
        return []

    info = types.SimpleNamespace(dtype="fp32", cpu_class="c", cpu_isa="i", gemms="g", params=1234, scan_impl="s")
    predictor = types.SimpleNamespace(predict=predict, info=info, forward_path="python", max_threads=2)
    doc = bm.bench_model(predictor, n=50, batch=3, repeats=len(TIMED_S))
    assert len(calls) == 1 + len(TIMED_S) and all(c is calls[0] for c in calls)  # the same sets every time
    assert len(calls[0]) == 3 and all(s.x.shape == (50, 4) and len(s.ratios) == len(s.mutual) == 50 for s in calls[0])
    assert doc["median_ms"] == pytest.approx(3.0) and doc["pairs_per_s"] == pytest.approx(3 / 0.003, abs=5e-3)
    assert (doc["n"], doc["batch"], doc["params"], doc["forward"], doc["threads"]) == (50, 3, 1234, "python", 2)
    assert doc["threads_used"] == forward_threads(150, 2, "fp32") and doc["team_threads"] == team_threads(2)


def test_bench_model_interleaved_alternates_forwards_and_gives_ratios(monkeypatch, capsys):
    """--interleave: one forward of each predictor a round, on the same sets, each median over the timed
    rounds and its ratio to the first predictor's; the command prints one object a dtype and size."""
    from model.commands import bench_model as bm

    clock = ScriptedClock()
    monkeypatch.setattr(bm, "time", types.SimpleNamespace(perf_counter=clock.perf_counter))
    order = []

    def fake(name: str, scale: float):
        durations = iter([WARM_UP_S, *(scale * t for t in TIMED_S)])

        def predict(sets):
            order.append((name, id(sets)))
            clock.now += next(durations)
            return []

        info = types.SimpleNamespace(dtype=name, cpu_class="c", cpu_isa="i", gemms="g", params=1, scan_impl="s")
        return types.SimpleNamespace(predict=predict, info=info, forward_path="native", max_threads=2)

    docs = bm.bench_interleaved([fake("bf16", 1.0), fake("int8", 0.5)], n=20, batch=1, repeats=len(TIMED_S))
    assert [name for name, _ in order] == ["bf16", "int8"] * (1 + len(TIMED_S))
    assert len({sets for _, sets in order}) == 1
    assert [d["dtype"] for d in docs] == ["bf16", "int8"]
    assert docs[0]["median_ms"] == pytest.approx(3.0) and docs[1]["median_ms"] == pytest.approx(1.5)
    assert [d["ratio_to_first"] for d in docs] == [1.0, 0.5] and all(d["interleaved"] for d in docs)
    monkeypatch.undo()
    rows = _run(bm, ["--n", "32,64", "--repeats", "2", "--dtype", "fp32,fp32", "--interleave", "--json"], capsys)
    assert [(r["n"], r["dtype"]) for r in rows] == [(32, "fp32"), (32, "fp32"), (64, "fp32"), (64, "fp32")]
    assert all(r["ratio_to_first"] > 0 for r in rows) and rows[0]["ratio_to_first"] == 1.0
    with pytest.raises(SystemExit, match="--interleave"):
        _run(bm, ["--interleave", "--profile"], capsys)


def test_bench_train_reports_the_median_of_the_timed_steps(monkeypatch):
    import model.training
    from model.commands import bench_train as bt

    clock = ScriptedClock()
    monkeypatch.setattr(bt, "time", types.SimpleNamespace(perf_counter=clock.perf_counter))
    durations = iter([WARM_UP_S, WARM_UP_S, *TIMED_S])
    calls = []

    def train_step(model, opt, batch, side, beta, bf16):
        calls.append((batch, bf16))
        clock.now += next(durations)
        return torch.zeros(()), {}

    monkeypatch.setattr(model.training, "train_step", train_step)
    doc = bt.bench_train(n_max=40, batch=2, bf16=True, steps=len(TIMED_S))
    assert len(calls) == 2 + len(TIMED_S) and all(bf16 for _, bf16 in calls)
    for b, _ in calls:
        n = b["mask"].sum(1).numpy()
        assert b["x"].shape[0] == 2 and np.all((n >= 20) & (n <= 40))  # N in [n_max / 2, n_max]
    # (The JSON rounds the rates to 2-3 decimals.)
    assert doc["ms_per_step"] == pytest.approx(3.0) and doc["steps_per_s"] == pytest.approx(1 / 0.003, abs=5e-3)
    assert doc["sets_per_s"] == pytest.approx(2 / 0.003, abs=5e-3) and doc["dtype"] == "bf16"


def test_bench_model_profile_json(capsys):
    from model.checkpoint import DEFAULT_WEIGHTS, load_model
    from model.commands import bench_model
    from model.network import count_parameters

    doc = _run(bench_model, ["--n", "64", "--repeats", "1", "--dtype", "fp32", "--profile", "--json"], capsys)
    assert (doc["n"], doc["batch"], doc["dtype"]) == (64, 1, "fp32")
    if DEFAULT_WEIGHTS.exists():
        assert doc["params"] == count_parameters(load_model(DEFAULT_WEIGHTS)[0])
    assert doc["pairs_per_s"] == pytest.approx(1000 / doc["median_ms"], rel=1e-2)
    assert set(doc["stages_ms"]) == set(STAGES)
    assert doc["top_ops"] and all(op["calls"] > 0 for op in doc["top_ops"])


@pytest.mark.parametrize("dtypes", ["fp32,bf16"])
def test_bench_train_json(capsys, dtypes):
    from model.commands import bench_train

    docs = _run(bench_train, ["--n", "48", "--batch", "2", "--steps", "1", "--dtype", dtypes, "--threads", "1",
                              "--json"], capsys)  # fmt: skip
    assert [d["dtype"] for d in docs] == dtypes.split(",")
    for d in docs:
        assert (d["n_max"], d["batch"], d["threads"]) == (48, 2, 1)
        assert d["ms_per_step"] > 0 and d["steps_per_s"] == pytest.approx(1000 / d["ms_per_step"], rel=1e-2)
