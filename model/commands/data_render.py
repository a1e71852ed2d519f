"""`corrmamba data render`: photo-textured renders → SIFT → NN sets (``model/data/render.py``) → OANet HDF5."""

from __future__ import annotations

import argparse
import math

from model.data.hdf5 import add_common_arguments, command_line, generate_file, print_summary
from model.data.render import PROFILE_NAMES, RenderJob
from model.data.textures import textures_for


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_common_arguments(parser)
    parser.add_argument("--split", choices=("train", "val", "test"), default="train",
                        help="texture set: test uses held-out photographs")
    parser.add_argument("--views", type=int, default=5, help="views per scene (all pairs are used)")
    parser.add_argument("--min-true", type=int, default=15,
                        help="drop pairs with fewer same-surface-point matches (no overlap)")
    parser.add_argument("--profile", choices=PROFILE_NAMES, default="default",
                        help="scene / camera sampling: default (the original renders), indoor (plain rooms, "
                             "roll, motion blur), object (textured objects on a plain table, orbit ≤ 30°), "
                             "facade (window grids, wide baseline), wide (more sizes and focal lengths), "
                             "kitchen (a table seen from above, cupboards, tiled backsplash; handheld), "
                             "mixed (one of the first five per scene)")
    parser.add_argument("--part", type=int, default=0,
                        help="piece K of a large set: scenes K*1e6... of the same seed (files can be merged)")


def main(args: argparse.Namespace) -> int:
    textures_for(args.split)
    if args.views < 2:
        raise ValueError("--views must be at least 2")
    per_scene = args.views * (args.views - 1) // 2
    # Some pairs are dropped for lack of overlap: schedule spare scenes, write the first --pairs in order.
    jobs = int(math.ceil(args.pairs / per_scene * 1.6)) + 4
    # Split offsets the seed space so val/test scenes differ from train scenes for equal seeds.
    seed = args.seed * 10 + {"train": 0, "val": 1, "test": 2}[args.split]
    job = RenderJob(args.split, args.views, args.min_true, offset=args.part * 1_000_000, profile=args.profile)
    # Provenance in the file: `corrmamba ship` lists it in the card's data with the command that remakes it.
    command = command_line(["data", "render"], args, ("out", "pairs", "seed", "split", "views", "min_true",
                                                       "profile", "part"))
    summary = generate_file(args.out, args.pairs, seed, args.workers, job, jobs,
                            f"render[{args.split}, {args.profile}]",
                            attrs={"source": "corrmamba data render", "split": args.split, "command": command})
    summary.update(split=args.split, part=args.part, profile=args.profile)
    print_summary(summary, args.json)
    return 0
