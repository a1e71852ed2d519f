"""`corrmamba bench colmap --images DIR [--gt POSES] --json`: COLMAP's verification against CorrMamba's on the
same database and the same matches, each followed by incremental mapping.

One database is built (SIFT + matching without verification) and copied; COLMAP's ``geometric_verification``
runs on one copy, ``model.colmap.verify_database`` on the other, with the same thread count. Reported per
verifier: registered images, 3D points, mean track length, mean reprojection error, verification wall time and
ms per pair; with ground truth, ATE RMSE after a Sim(3) alignment, the mean rotation error and the
relative-pose AUC@5/10/20 over the GT pairs. ``--figure`` draws both trajectories against the ground truth.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

from model import colmap
from model.commands.colmap import (
    add_database_arguments,
    add_verification_arguments,
    database_options,
    parse_intrinsics,
    run_verify,
)

VERIFIERS = ("colmap", "corrmamba")


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--images", type=Path, required=True, help="folder of images")
    p.add_argument("--gt", type=Path, default=None,
                   help="ground truth: a pairs-with-GT file (poses chained over its pairs; its K is used unless "
                        "--K is given) or a poses file 'name qw qx qy qz tx ty tz' (cam_from_world)")
    p.add_argument("--work", type=Path, default=None,
                   help="folder for the databases and models (default: a temporary folder, removed)")
    p.add_argument("--figure", type=Path, default=None, help="PNG: top view of the trajectories vs GT")
    p.add_argument("--seed", type=int, default=0, help="mapper random seed")
    add_database_arguments(p)
    add_verification_arguments(p)
    p.add_argument("--json", action="store_true", help="print one JSON document as the last line")


def _bench(args: argparse.Namespace, work: Path) -> dict:
    gt, gt_pairs = colmap.read_ground_truth(args.gt) if args.gt else ({}, [])
    K = parse_intrinsics(args.K) if args.K else None
    if K is None and args.gt and gt_pairs and colmap.is_pairs_file(args.gt):
        K = gt_pairs[0].K1
    opts = database_options(args, K)
    names = set(opts["image_names"])
    if gt:
        gt = {n: v for n, v in gt.items() if n in names}
        gt_pairs = [p for p in gt_pairs if p.name1 in names and p.name2 in names]
    base = work / "matches.db"
    _log(f"{len(names)} images: SIFT (≤ {args.max_features}) and {args.matcher} matching")
    doc: dict = {"images": len(names), "matcher": args.matcher, "max_features": args.max_features,
                 "max_ratio": args.max_ratio, "cross_check": not args.no_cross_check, "threads": args.threads,
                 "pose_method": args.pose_method, "max_error_px": args.max_error, "min_inliers": args.min_inliers,
                 "calibrated": K is not None, "database": colmap.build_database(args.images, base, **opts)}
    doc["matched_pairs"] = doc["database"]["matched_pairs"]
    doc["verifiers"] = {}
    aligned: dict = {}
    for name in VERIFIERS:
        db = work / f"{name}.db"
        colmap.copy_database(base, db)
        _log(f"[{name}] verification")
        if name == "colmap":
            v = colmap.colmap_verify(db, min_inliers=args.min_inliers, max_error_px=args.max_error,
                                     threads=args.threads)
        else:
            v = run_verify(args, db)
        _log(f"[{name}] {v.verified} of {v.pairs} pairs verified, {v.ms_per_pair:.1f} ms/pair; mapping")
        rec = colmap.map_database(db, args.images, work / f"sparse_{name}", threads=args.threads, seed=args.seed,
                                  forward_motion=args.forward_motion)
        row = {"verification": v.to_dict(), "reconstruction": colmap.reconstruction_stats(rec)}
        if gt:
            score = colmap.align_and_score(colmap.camera_poses(rec), gt, gt_pairs)
            aligned[name] = score.pop("_aligned", {})
            row["gt"] = score
        r = row["reconstruction"]
        _log(f"[{name}] {r['registered_images']}/{len(names)} registered, {r['points3d']} points"
             + (f", ATE {row['gt']['ate_rmse']}" if gt else ""))
        doc["verifiers"][name] = row
    if args.figure is not None and gt:
        colmap.plot_trajectories(gt, aligned, args.figure, title=args.images.name)
        doc["figure"] = str(args.figure)
    return doc


def main(args: argparse.Namespace) -> int:
    if args.work is not None:
        args.work.mkdir(parents=True, exist_ok=True)
        if (args.work / "matches.db").exists():
            raise FileExistsError(f"{args.work} holds a previous run (matches.db): use an empty folder")
        doc = _bench(args, args.work)
    else:
        with tempfile.TemporaryDirectory(prefix="bench_colmap_") as tmp:
            doc = _bench(args, Path(tmp))
    if args.json:
        print(json.dumps(doc))
    else:
        for name, row in doc["verifiers"].items():
            _log(f"{name}: {json.dumps(row)}")
    return 0


if __name__ == "__main__":
    _p = argparse.ArgumentParser(prog="corrmamba bench colmap", description=__doc__.splitlines()[0])
    add_arguments(_p)
    sys.exit(main(_p.parse_args()))
