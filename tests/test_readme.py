"""The README's instructions work as written: its Python example runs against a served app, and the Makefile
takes torch from TORCH_INDEX_URL only when it is set."""

from __future__ import annotations

import os
import re
import shutil
import subprocess

import numpy as np
import pytest

from conftest import K1, K2, ROOT, LiveServer, pixel_scene

README_URL = "http://localhost:8000"


def _python_blocks() -> list[str]:
    return re.findall(r"^```python\n(.*?)^```", (ROOT / "README.md").read_text(), re.MULTILINE | re.DOTALL)


def test_readme_python_example_runs_against_the_service(predictor):
    from model.predictor import MatchInput

    blocks = _python_blocks()
    assert len(blocks) == 1 and README_URL in blocks[0], "the README's one Python example talks to :8000"
    rng = np.random.default_rng(3)
    matches_px = pixel_scene(300, 11)
    ratios = rng.uniform(0.3, 1.0, len(matches_px)).astype(np.float32)
    mutual = rng.random(len(matches_px)) < 0.6
    ns = {"matches_px": matches_px, "K1": K1, "K2": K2, "ratios": ratios, "mutual": mutual}
    with LiveServer(predictor, max_delay_ms=2.0) as srv:
        exec(compile(blocks[0].replace(README_URL, srv.url), "README.md", "exec"), ns)
    result, pose = ns["result"], ns["pose"]
    # The service's answer is the in-process predictor's on the same normalized input, up to the padding of
    # its size bucket and float rounding (measured: 1e-3 at most, no inlier flipped).
    x = np.c_[(np.c_[matches_px[:, :2], np.ones(300)] @ np.linalg.inv(K1).T)[:, :2],
              (np.c_[matches_px[:, 2:], np.ones(300)] @ np.linalg.inv(K2).T)[:, :2]].astype(np.float32)
    local = predictor.predict([MatchInput(x, ratios, mutual)])[0]
    assert result.inliers.shape == (300,) and result.inliers.dtype == bool
    assert np.abs(result.probabilities - local.probabilities).max() < 0.01
    assert np.mean(result.inliers == local.inliers) > 0.99
    assert 0 < result.num_inliers == int(result.inliers.sum()) < 300
    assert np.array_equal(ns["inliers"], matches_px[result.inliers])
    assert pose.R is not None and np.allclose(pose.R @ pose.R.T, np.eye(3), atol=1e-6)


@pytest.mark.skipif(shutil.which("make") is None, reason="make not installed")
@pytest.mark.parametrize("index", [None, "https://download.pytorch.org/whl/cpu"])
def test_make_takes_torch_from_torch_index_url_only_when_set(index):
    argv = ["make", "-n", "-B", "-C", str(ROOT), "install"] + ([f"TORCH_INDEX_URL={index}"] if index else [])
    env = {k: v for k, v in os.environ.items() if k != "TORCH_INDEX_URL"}  # the variable, not the caller's
    recipe = subprocess.run(argv, capture_output=True, text=True, check=True, env=env).stdout
    torch_lines = [ln for ln in recipe.splitlines() if re.search(r"pip install .*torch==", ln)]
    assert len(torch_lines) == 1, recipe
    expect = f"-m pip install --index-url {index} torch==" if index else "-m pip install torch=="
    assert expect in torch_lines[0], torch_lines[0]
