"""`corrmamba data synth`: random-geometry two-view sets (``model/data/synth.py``) → OANet HDF5."""

from __future__ import annotations

import argparse

from model.data.hdf5 import add_common_arguments, generate_file, print_summary
from model.data.synth import SynthJob
from model.pipeline import MIN_CORRESPONDENCES


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_common_arguments(parser)
    parser.add_argument("--n-min", type=int, default=50, help="smallest set size")
    parser.add_argument("--n-max", type=int, default=2000, help="largest set size")
    parser.add_argument("--outlier-min", type=float, default=0.0, help="smallest designed outlier ratio")
    parser.add_argument("--outlier-max", type=float, default=0.97, help="largest designed outlier ratio")


def main(args: argparse.Namespace) -> int:
    if not (MIN_CORRESPONDENCES <= args.n_min <= args.n_max) or not (
            0.0 <= args.outlier_min <= args.outlier_max < 1.0):
        raise ValueError(f"need {MIN_CORRESPONDENCES} <= n-min <= n-max and 0 <= outlier-min <= outlier-max < 1")
    job = SynthJob((args.n_min, args.n_max), (args.outlier_min, args.outlier_max))
    summary = generate_file(args.out, args.pairs, args.seed, args.workers, job, args.pairs, "synth")
    print_summary(summary, args.json)
    return 0
