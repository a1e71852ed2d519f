"""The shipped weights must reproduce the committed fp32 reference outputs (tests/fixtures), whatever the
implementation underneath.

The network sorts computed values (CSLB scores, LGPL feature distances), so a rounding change of ~1e-7 (even
one thread instead of two) can swap two near-tied entries and move a probability by up to ~0.05. Two checks
follow from that:
- replaying the reference's discrete choices, the continuous arithmetic must agree: fp32 within 1e-4 in
  probability (bf16: see TOL);
- making its own choices, alone or padded into a batch, the implementation must take the same inlier
  decisions on all but a handful of points, with a small mean change.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from model.network import DecisionTrace
from model.predictor import MatchInput, Predictor

from conftest import INT8_GEMMS

FIXTURE = Path(__file__).parent / "fixtures" / "network_fp32.npz"
# bf16 GEMMs carry ~3 significant digits through 4 layers: replaying the same choices, single probabilities
# moved by up to 0.076 with the first weights and 0.047 with the shipped ones (0.045 on the AMX path, whose
# residual adds are fused before rounding). bf16 is judged by pose accuracy instead (docs/model.md, Speed).
# int8 (rows and weights quantized to 8 bits in the layers' GEMMs, bf16 elsewhere), the same way: with the
# shipped weights it moved single probabilities by up to 0.079 replaying (bf16 0.024 there), flipped at most
# 0.9 % of the decisions with its own choices and moved a set by a mean of at most 1.3e-2.
TOL = {"fp32": 1e-4, "bf16": 0.1, "int8": 0.1}
# Fraction of inlier decisions that may flip when the implementation makes its own choices: fp32 flipped
# at most 0.2 % (near-tie swaps); bf16 flipped 6 of 106 on the smallest set with the first weights.
FLIPS = {"fp32": 0.005, "bf16": 0.06, "int8": 0.06}
MIN_WELL_POSED = 16  # with ~8 points the eight-point solve is ill-posed and amplifies any rounding
# Mean |Δp| a set may move by its own choices. One swap of near-tied entries moved single probabilities of
# the reference itself by up to 0.05 (two threads instead of one), and exactly tied duplicate points
# (which real SIFT sets hold) had no defined kNN order before: only the mean and the decisions are stable.
# With the 0.1.0+step5750 weights the reference's own two-thread run moves synth3 by a mean of 2.2e-3, and
# the fast path's swaps there by 5.2e-3 (6 of 1987 decisions).
MEAN_BOUND = {"fp32": 1e-2, "bf16": 2.5e-2, "int8": 2.5e-2}


@pytest.fixture(scope="module")
def reference() -> tuple[list[str], dict]:
    data = np.load(FIXTURE)
    names = sorted({k.split("/")[0] for k in data.files if "/" in k})
    return names, {k: data[k] for k in data.files}


def _input(arrays: dict, name: str) -> MatchInput:
    return MatchInput(arrays[f"{name}/x"], arrays.get(f"{name}/ratios"), arrays.get(f"{name}/mutual"))


def _choices(arrays: dict, name: str) -> dict[str, list[torch.Tensor]]:
    out: dict[str, list[torch.Tensor]] = {}
    for key in ("knn", "order", "groups"):
        i = 0
        while f"{name}/{key}{i}" in arrays:
            out.setdefault(key, []).append(torch.from_numpy(arrays[f"{name}/{key}{i}"].astype(np.int64))[None])
            i += 1
    return out


def _sign_free_diff(a: np.ndarray, b: np.ndarray) -> float:
    return float(min(np.abs(a - b).max(), np.abs(a + b).max()))


@pytest.fixture(scope="module", params=["fp32", "bf16"] + (["int8"] if INT8_GEMMS else []))
def predictor(request) -> Predictor:
    p = Predictor.load(dtype=request.param)
    if not p.info.trained:
        pytest.skip("no shipped weights")
    return p


def test_fixture_is_for_the_shipped_weights(predictor, reference):
    _, arrays = reference
    assert str(arrays["weights_version"]) == predictor.info.version


def test_replaying_the_reference_choices_reproduces_its_outputs(predictor, reference):
    names, arrays = reference
    tol = TOL[predictor.info.dtype]
    for name in names:
        if len(arrays[f"{name}/x"]) < MIN_WELL_POSED:
            continue
        out = predictor.predict([_input(arrays, name)], trace=DecisionTrace(replay=_choices(arrays, name)))[0]
        diff = np.abs(out.probabilities - arrays[f"{name}/probabilities"]).max()
        assert diff <= tol, f"{name}: probabilities differ by {diff:.2e} (> {tol})"
        if predictor.info.dtype == "fp32":
            e = _sign_free_diff(out.essential, arrays[f"{name}/essential"])
            assert e <= 1e-3, f"{name}: essential matrix differs by {e:.2e}"


def test_own_choices_take_the_same_inlier_decisions(predictor, reference):
    names, arrays = reference
    small = [n for n in names if len(arrays[f"{n}/x"]) <= 2000]  # keep the padded batch small
    alone = {n: predictor.predict([_input(arrays, n)])[0] for n in names}
    batched = dict(zip(small, predictor.predict([_input(arrays, n) for n in small]), strict=True))
    for where, outs in (("alone", alone), ("in a batch", batched)):
        for name, out in outs.items():
            if len(out.probabilities) < MIN_WELL_POSED:  # the reference itself moves there by 1e-2 (2 threads)
                continue
            ref = arrays[f"{name}/probabilities"]
            flips = int(((out.probabilities > 0.5) != (ref > 0.5)).sum())
            allowed = max(3, int(FLIPS[predictor.info.dtype] * len(ref)))
            assert flips <= allowed, f"{name} {where}: {flips} inlier decisions flipped (> {allowed})"
            mean = float(np.abs(out.probabilities - ref).mean())
            assert mean <= MEAN_BOUND[predictor.info.dtype], f"{name} {where}: mean |dp| {mean:.2e}"
