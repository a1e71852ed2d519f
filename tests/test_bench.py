"""`corrmamba bench model` and `corrmamba bench train` run and print their JSON (figures are not asserted:
speed is measured by the benchmarks on a quiet machine, never by tests)."""

from __future__ import annotations

import argparse
import json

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


def test_bench_model_profile_json(capsys):
    from model.commands import bench_model

    doc = _run(bench_model, ["--n", "64", "--repeats", "1", "--dtype", "fp32", "--profile", "--json"], capsys)
    assert (doc["n"], doc["batch"], doc["dtype"]) == (64, 1, "fp32")
    assert doc["median_ms"] > 0 and doc["params"] > 0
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
