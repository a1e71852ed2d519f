"""OANet HDF5 layout (docs/architecture.md) and the shared parallel generation driver of `data synth` / `data render`.

One dataset per pair, named "0", "1", ... in groups xs (1, N, 4), ys (N, 1), Rs (3, 3), ts (3, 1), ratios,
mutuals (N, 1), cx1s, cy1s, f1s, cx2s, cy2s, f2s (scalars). Extra optional groups: `true3d` (N, 1) uint8,
1 where the match is the same 3D surface point visible in both views (renders only); `ys_px` (N, 1), the
Sampson distance in pixels under the GT fundamental matrix, and `names` (a string: scene, image 1, image 2,
tab-separated), both from posed photographs (`data posed`).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import resource
import shlex
import signal
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from model.geometry import INLIER_THRESHOLD

GROUPS = ("xs", "ys", "Rs", "ts", "ratios", "mutuals", "cx1s", "cy1s", "f1s", "cx2s", "cy2s", "f2s")


@dataclass
class PairRecord:
    x: np.ndarray  # (N, 4) normalized (x1, y1, x2, y2)
    ys: np.ndarray  # (N,) squared symmetric epipolar distance under GT
    R: np.ndarray  # (3, 3) camera 1 → camera 2
    t: np.ndarray  # (3,)
    ratios: np.ndarray  # (N,) Lowe ratio d1/d2
    mutual: np.ndarray  # (N,) bool
    K1: np.ndarray
    K2: np.ndarray
    true3d: np.ndarray | None = None  # (N,) bool, renders only
    ys_px: np.ndarray | None = None  # (N,) Sampson distance in pixels under GT, posed photographs only
    name: str | None = None  # "scene\timage1\timage2", posed photographs only
    extra: dict = field(default_factory=dict)  # per-pair stats for the summary, not stored


def write_record(f: h5py.File, name: str, rec: PairRecord) -> None:
    n = len(rec.x)

    def put(group: str, value: np.ndarray) -> None:
        # track_times=False: same seed ⇒ byte-identical datasets (no creation timestamps).
        f.require_group(group).create_dataset(name, data=value, track_times=False)

    put("xs", rec.x.reshape(1, n, 4).astype(np.float64))
    put("ys", rec.ys.reshape(n, 1).astype(np.float64))
    put("Rs", rec.R.reshape(3, 3).astype(np.float64))
    put("ts", rec.t.reshape(3, 1).astype(np.float64))
    put("ratios", rec.ratios.reshape(n, 1).astype(np.float32))
    put("mutuals", rec.mutual.reshape(n, 1).astype(np.uint8))
    for key, K in (("1", rec.K1), ("2", rec.K2)):
        put(f"cx{key}s", np.float64(K[0, 2]))
        put(f"cy{key}s", np.float64(K[1, 2]))
        put(f"f{key}s", np.float64((K[0, 0] + K[1, 1]) / 2.0))
    if rec.true3d is not None:
        put("true3d", rec.true3d.reshape(n, 1).astype(np.uint8))
    if rec.ys_px is not None:
        put("ys_px", rec.ys_px.reshape(n, 1).astype(np.float64))
    if rec.name is not None:
        put("names", np.array(rec.name, dtype=h5py.string_dtype()))


def pair_rng(seed: int, index: int) -> np.random.Generator:
    """Independent stream per (seed, item): results do not depend on worker count or scheduling."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(index)]))


def _init_worker() -> None:
    import cv2

    cv2.setNumThreads(1)


def generate_file(
    out: str | Path,
    pairs: int,
    seed: int,
    workers: int,
    job: Callable[[int, int], list[PairRecord]],
    jobs: int,
    desc: str,
    allow_fewer: bool = False,
    attrs: dict | None = None,
) -> dict:
    """Runs ``job(seed, j)`` for j < jobs in a process pool (each returns ≥ 0 pair records), writes the first
    ``pairs`` records in job order, and returns the summary dict of the CLI. ``allow_fewer``: fewer than
    ``pairs`` records is a result, not an error (sources whose usable pairs are only known once matched).
    ``attrs``: file attributes (provenance) to store."""
    from tqdm import tqdm

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".part")
    # One BLAS thread per worker (spawned children read these at import): both cores, no oversubscription,
    # and GEMM results independent of the number of workers.
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = "1"
    start = time.perf_counter()
    cpu0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    written = 0
    inlier_ratios: list[float] = []
    ns: list[int] = []
    extras: dict[str, list[float]] = {}
    ctx = mp.get_context("spawn")
    pool = ctx.Pool(max(1, workers), initializer=_init_worker)
    with h5py.File(tmp, "w", track_order=True) as f, pool:
        f.attrs.update(attrs or {})
        bar = tqdm(total=pairs, desc=desc, unit="pair", file=sys.stderr, dynamic_ncols=True)
        it: Iterator[list[PairRecord]] = pool.imap(_Call(job, seed), range(jobs), chunksize=1)
        for recs in it:
            for rec in recs:
                if written >= pairs:
                    break
                write_record(f, str(written), rec)
                written += 1
                ns.append(len(rec.x))
                inlier_ratios.append(float(np.mean(rec.ys < INLIER_THRESHOLD)) if len(rec.x) else 0.0)
                for k, v in rec.extra.items():
                    extras.setdefault(k, []).append(float(v))
                bar.update(1)
            if written >= pairs:
                pool.terminate()
                break
        bar.close()
    if written == 0 or (written < pairs and not allow_fewer):
        raise RuntimeError(f"only {written} of {pairs} pairs were generated")
    tmp.replace(out)
    seconds = time.perf_counter() - start
    # Worker CPU time (reaped pool children): the rate on free cores when the machine is shared.
    cpu1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (cpu1.ru_utime - cpu0.ru_utime) + (cpu1.ru_stime - cpu0.ru_stime)
    summary = {
        "out": str(out),
        "pairs": written,
        "seconds": round(seconds, 2),
        "pairs_per_s": round(written / max(seconds, 1e-9), 3),
        "mean_inlier_ratio": round(float(np.mean(inlier_ratios)), 4),
        "n_min": int(min(ns)),
        "n_max": int(max(ns)),
        "n_mean": round(float(np.mean(ns)), 1),
        "workers": workers,
        "worker_cpu_s_per_pair": round(cpu / written, 4),
    }
    summary.update({f"mean_{k}": round(float(np.nanmean(v)), 4) for k, v in extras.items()})
    return summary


class _Call:
    """Picklable job binding for the spawned pool."""

    def __init__(self, job: Callable[[int, int], list[PairRecord]], seed: int) -> None:
        self.job, self.seed = job, seed

    def __call__(self, j: int) -> list[PairRecord]:
        records = self.job(self.seed, j)
        # A library the job imports may install its own SIGTERM handler (pycolmap's glog prints a stack
        # trace); the pool stops its workers with SIGTERM, which is no failure.
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        return records


def command_line(words: list[str], args: argparse.Namespace, keys: tuple[str, ...]) -> str:
    """``corrmamba WORDS --key value ...`` for the options ``keys`` of ``args`` that are set: the command that
    makes a file again (defaults spelled out), which the file records and the model card quotes."""
    argv = ["corrmamba", *words]
    for key in keys:
        value = getattr(args, key)
        if value is not None:
            argv += ["--" + key.replace("_", "-"), str(value)]
    return shlex.join(argv)


def add_common_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, help="output HDF5 file (OANet layout)")
    parser.add_argument("--pairs", type=int, required=True, help="number of pairs to write")
    parser.add_argument("--seed", type=int, default=0, help="base seed (each pair/scene gets its own stream)")
    parser.add_argument("--workers", type=int, default=2, help="worker processes")
    parser.add_argument("--json", action="store_true", help="print a one-line JSON summary last on stdout")


def print_summary(summary: dict, as_json: bool) -> None:
    if as_json:
        print(json.dumps(summary, separators=(",", ":")))
    else:
        for k, v in summary.items():
            print(f"{k}: {v}")
