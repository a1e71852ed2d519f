"""`corrmamba data posed`: real posed photographs → SIFT 2000 + NN sets labelled in pixels
(``model/data/posed.py``) → train and val OANet HDF5 files, split by scene.

    corrmamba data posed ROOT --out-train T.h5 --out-val V.h5 --val-fraction 0.2 --pairs-per-scene 50
    corrmamba data posed --colmap sparse/0 --images DIR --out-train T.h5
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from model.data.hdf5 import command_line, generate_file, print_summary
from model.data.posed import (
    PosedJob,
    PosedScene,
    file_stats,
    find_scenes,
    parse_bins,
    read_colmap_model,
    split_scenes,
)
from model.geometry import INLIER_PX, OUTLIER_PX


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("root", nargs="?", default=None,
                   help="a scene folder (images/ + cameras.json) or a folder of such scene folders")
    p.add_argument("--colmap", action="append", default=[], metavar="MODEL",
                   help="a COLMAP model folder (e.g. sparse/0), read through pycolmap; repeatable, one --images each")
    p.add_argument("--images", action="append", default=[], metavar="DIR", help="the images of each --colmap model")
    p.add_argument("--scenes", default=None, help="comma list: use only these scenes")
    p.add_argument("--out-train", required=True, help="training HDF5 file")
    p.add_argument("--out-val", default=None, help="validation HDF5 file (needed when scenes are held out)")
    p.add_argument("--val-scenes", default=None, help="comma list of scenes to hold out for validation")
    p.add_argument("--val-fraction", type=float, default=0.0,
                   help="else hold out this fraction of the scenes, drawn by --seed, stratified by kind")
    p.add_argument("--pairs-per-scene", type=int, default=50, help="pairs to keep per scene (fewer if it has fewer)")
    p.add_argument("--bins", default="5,15,30,45,60", help="relative rotation bin edges in degrees")
    p.add_argument("--min-covisible", type=int, default=15,
                   help="skip pairs with fewer matches within --inlier-px of the GT geometry")
    p.add_argument("--inlier-px", type=float, default=INLIER_PX,
                   help="the inlier rule of --min-covisible and of the summary (the file keeps the distances)")
    p.add_argument("--outlier-px", type=float, default=OUTLIER_PX, help="the outlier rule of the summary")
    p.add_argument("--seed", type=int, default=0, help="pair order and scene split")
    p.add_argument("--workers", type=int, default=2, help="worker processes (one scene per job)")
    p.add_argument("--json", action="store_true", help="print a one-line JSON summary last on stdout")


def posed_command_line(args: argparse.Namespace) -> str:
    """The command that makes these files again (every option spelled out, defaults included)."""
    words = ["data", "posed"] + ([args.root] if args.root else [])
    for model, images in zip(args.colmap, args.images, strict=True):
        words += ["--colmap", model, "--images", images]
    return command_line(words, args, ("scenes", "out_train", "out_val", "val_scenes", "val_fraction",
                                      "pairs_per_scene", "bins", "min_covisible", "inlier_px", "outlier_px",
                                      "seed"))


def _scenes(args: argparse.Namespace) -> list[PosedScene]:
    if len(args.colmap) != len(args.images):
        raise ValueError("give one --images folder for each --colmap model")
    scenes = find_scenes(args.root) if args.root else []
    scenes += [read_colmap_model(m, d) for m, d in zip(args.colmap, args.images, strict=True)]
    if not scenes:
        raise ValueError("give a scene folder (ROOT) or --colmap MODEL --images DIR")
    if args.scenes:
        wanted = [s for s in args.scenes.split(",") if s]
        missing = sorted(set(wanted) - {s.name for s in scenes})
        if missing:
            raise ValueError(f"--scenes not found: {', '.join(missing)}")
        scenes = [s for s in scenes if s.name in wanted]
    return scenes


def main(args: argparse.Namespace) -> int:
    if args.pairs_per_scene < 1:
        raise ValueError("--pairs-per-scene must be at least 1")
    bins = parse_bins(args.bins)
    scenes = _scenes(args)
    val_names = [s for s in (args.val_scenes or "").split(",") if s]
    split = split_scenes(scenes, args.seed, val_names, args.val_fraction)
    if split.val and not args.out_val:
        raise ValueError(f"scenes are held out ({', '.join(split.val)}): give --out-val")
    if not split.train:
        raise ValueError("no scene is left for training")
    command = posed_command_line(args)
    start = time.perf_counter()
    summary: dict = {"command": command, "train_scenes": split.train, "val_scenes": split.val}
    by_name = {s.name: s for s in scenes}
    for part, names, out in (("train", split.train, args.out_train), ("val", split.val, args.out_val)):
        if not names:
            continue
        part_scenes = [by_name[n] for n in names]
        job = PosedJob(part_scenes, args.pairs_per_scene, args.min_covisible, args.inlier_px, args.outlier_px, bins)
        attrs = {"source": "corrmamba data posed", "split": part, "command": command,
                 "scenes": json.dumps(names),
                 "licenses": json.dumps({s.name: s.license for s in part_scenes}),
                 "kinds": json.dumps({s.name: s.kind for s in part_scenes}),
                 "sources": json.dumps({s.name: s.source for s in part_scenes}),
                 "inlier_px": args.inlier_px, "outlier_px": args.outlier_px}
        res = generate_file(out, args.pairs_per_scene * len(names), args.seed, args.workers, job, len(names),
                            f"posed[{part}]", allow_fewer=True, attrs=attrs)
        res.update(file_stats(out, args.inlier_px, args.outlier_px))
        short = sorted(n for n in names if res["pairs_per_scene"].get(n, 0) < args.pairs_per_scene)
        if short:
            print(f"{part}: fewer than {args.pairs_per_scene} pairs from {', '.join(short)}", file=sys.stderr)
        summary[part] = res
    summary["seconds"] = round(time.perf_counter() - start, 2)
    print_summary(summary, args.json)
    return 0
