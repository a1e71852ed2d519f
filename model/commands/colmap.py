"""`corrmamba colmap verify` and `corrmamba colmap reconstruct`: CorrMamba as COLMAP's geometric verification.

One module serves both subcommands: ``add_arguments`` reads which from the parser's name
("corrmamba colmap verify" / "... reconstruct") and ``main`` from ``args.subcommand``.

    corrmamba colmap verify --database DB [--url URL] [--pairs PAIRS] [--min-inliers 15] [--pose-method poselib]
    corrmamba colmap reconstruct IMAGES --out DIR [--verifier corrmamba|colmap] [--matcher exhaustive|sequential]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
from pathlib import Path

import numpy as np

from model import colmap, geometry
from model.pipeline import POSE_RULES

SUBCOMMANDS = ("verify", "reconstruct")


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def parse_intrinsics(text: str) -> np.ndarray:
    """"fx,fy,cx,cy" (OpenCV pixel convention) → K, or ValueError naming the problem."""
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise ValueError(f"--K must be fx,fy,cx,cy (numbers), got {text!r}") from None
    if len(vals) != 4:
        raise ValueError(f"--K must have 4 values fx,fy,cx,cy, got {len(vals)}")
    return geometry.validate_intrinsics(geometry.intrinsics_matrix(*vals))


def add_verification_arguments(p: argparse.ArgumentParser) -> None:
    """Options of our verification, shared by verify, reconstruct and bench colmap."""
    p.add_argument("--url", default=None, help="filter through a running service (POST /filter) instead of "
                   "in-process")
    p.add_argument("--concurrency", type=int, default=16, help="requests in flight with --url")
    p.add_argument("--min-inliers", type=int, default=colmap.MIN_INLIERS,
                   help="inliers for a pair to count as verified (COLMAP's default 15)")
    p.add_argument("--pose-method", default="poselib", choices=geometry.POSE_METHODS,
                   help="robust estimator run on what the filter kept")
    p.add_argument("--pose-rule", default="card", choices=("card", *POSE_RULES),
                   help="what runs after the filter: the model card's rule (default; with --url the service's), "
                   "'filter', or 'pick' (also the part that ratio + mutual pass)")
    p.add_argument("--max-error", type=float, default=colmap.MAX_ERROR_PX,
                   help="estimator threshold in pixels (COLMAP's verification default 4)")
    p.add_argument("--weights", default=None, help="checkpoint (default: shipped weights)")
    p.add_argument("--threads", type=int, default=2, help="torch and COLMAP threads")


def filter_over_http(url: str, concurrency: int = 16) -> colmap.FilterFn:
    """Keep-masks from a running service's ``POST /filter``, ``concurrency`` requests in flight so the
    server's batcher sees concurrent work. Coordinates are sent normalized (no K): the camera model,
    distortion included, was applied when the database was read (``model.colmap.DatabaseReader``)."""
    from service.client import AsyncClient, ServiceError

    async def one(client: AsyncClient, sem: asyncio.Semaphore, p: colmap.PairData) -> np.ndarray:
        async with sem:
            for attempt in range(5):
                try:
                    r = await client.filter(p.x, ratios=p.ratios, mutual=p.mutual)
                    return r.inliers
                except ServiceError as exc:  # a full queue says when to come back
                    if exc.status != 503 or attempt == 4:
                        raise
                    await asyncio.sleep(exc.retry_after or 0.5)
        raise RuntimeError("unreachable")

    async def run_all(pairs: list[colmap.PairData]) -> list[np.ndarray]:
        sem = asyncio.Semaphore(max(1, concurrency))
        async with AsyncClient(url) as client:
            return list(await asyncio.gather(*(one(client, sem, p) for p in pairs)))

    return lambda pairs: asyncio.run(run_all(pairs))


def make_filter(args: argparse.Namespace):
    """(filter function, backend name, pose rule) from --url / --weights / --pose-rule; ``card`` resolves to
    the loaded model card's rule, with --url to the service's (``/v1/model``)."""
    rule = None if args.pose_rule == "card" else args.pose_rule
    if args.url:
        if rule is None:
            from service.client import Client

            with Client(args.url) as client:
                rule = client.model()["pose_rule"]
        return filter_over_http(args.url, args.concurrency), f"http {args.url}", rule
    import torch

    from model.predictor import Predictor

    torch.set_num_threads(max(1, args.threads))
    predictor = Predictor.load(args.weights)
    if not predictor.info.trained:
        _log("warning: no trained weights: verification runs an UNTRAINED network")
    return colmap.filter_in_process(predictor), "in-process", rule or predictor.info.pose_rule


def run_verify(args: argparse.Namespace, database: Path, pairs=None) -> colmap.VerifySummary:
    filter_fn, backend, rule = make_filter(args)
    return colmap.verify_database(database, filter_fn=filter_fn, pairs=pairs, min_inliers=args.min_inliers,
                                  pose_method=args.pose_method, pose_rule=rule, max_error_px=args.max_error,
                                  overwrite=getattr(args, "overwrite", False), backend=backend)


def _summary_line(s: dict) -> str:
    return (f"{s['pairs']} pairs: {s['verified']} verified, {s['failed']} failed, {s['skipped']} skipped "
            f"(already verified), {s['invalid']} invalid; {s['mean_inliers']:.1f} inliers per verified pair, "
            f"{s['mean_matches']:.1f} raw matches per pair; {s['wall_s']:.1f} s, {s['ms_per_pair']:.1f} ms/pair")


# --------------------------------------------------------------------------- verify


def _add_verify(p: argparse.ArgumentParser) -> None:
    p.add_argument("--database", type=Path, required=True, help="COLMAP database with matches")
    p.add_argument("--pairs", type=Path, default=None,
                   help="only these image pairs: first two names of each line (COLMAP pairs list or pairs-with-GT)")
    p.add_argument("--overwrite", action="store_true", help="re-verify pairs that already have a geometry")
    add_verification_arguments(p)
    p.add_argument("--json", action="store_true", help="print one JSON document as the last line")


def _main_verify(args: argparse.Namespace) -> int:
    pairs = colmap.read_pair_list(args.pairs) if args.pairs else None
    s = run_verify(args, args.database, pairs).to_dict()
    _log(_summary_line(s))
    if args.json:
        print(json.dumps(s))
    return 0


# --------------------------------------------------------------------------- reconstruct


def add_database_arguments(p: argparse.ArgumentParser) -> None:
    """How the database is built: camera, SIFT and matching (shared with bench colmap)."""
    p.add_argument("--matcher", default="exhaustive", choices=("exhaustive", "sequential"))
    p.add_argument("--overlap", type=int, default=10, help="sequential matcher: neighbours per image")
    p.add_argument("--K", default=None, help="shared intrinsics fx,fy,cx,cy (OpenCV convention; "
                   "default: COLMAP's guess from the image size, uncalibrated)")
    p.add_argument("--max-features", type=int, default=2000, help="SIFT features per image")
    p.add_argument("--max-ratio", type=float, default=0.8, help="COLMAP matcher's Lowe ratio (1: plain NN)")
    p.add_argument("--no-cross-check", action="store_true", help="COLMAP matcher without mutual check")
    p.add_argument("--max-images", type=int, default=None, help="only the first N images (sorted by name)")
    p.add_argument("--forward-motion", action="store_true",
                   help="relax COLMAP's initial-pair rules for driving sequences (forward motion)")


def database_options(args: argparse.Namespace, K: np.ndarray | None) -> dict:
    names = colmap.list_images(args.images)
    if args.max_images:
        names = names[: args.max_images]
    return dict(camera_params=colmap.colmap_camera_params(K) if K is not None else None,
                max_features=args.max_features, matcher=args.matcher, overlap=args.overlap,
                max_ratio=args.max_ratio, cross_check=not args.no_cross_check, threads=args.threads,
                image_names=names)


def _add_reconstruct(p: argparse.ArgumentParser) -> None:
    p.add_argument("images", type=Path, help="folder of images")
    p.add_argument("--out", type=Path, required=True,
                   help="output folder: database.db and sparse/<n> (an existing database.db is resumed)")
    p.add_argument("--verifier", default="corrmamba", choices=("corrmamba", "colmap"))
    add_database_arguments(p)
    add_verification_arguments(p)
    p.add_argument("--json", action="store_true", help="print one JSON document as the last line")


def _main_reconstruct(args: argparse.Namespace) -> int:
    K = parse_intrinsics(args.K) if args.K else None
    db = args.out / "database.db"
    doc: dict = {"images_dir": str(args.images), "verifier": args.verifier, "matcher": args.matcher}
    if db.exists():
        _log(f"resuming with the existing {db} (features and matches kept)")
    else:
        _log("extracting SIFT and matching (COLMAP, no geometric verification)")
        doc["database"] = colmap.build_database(args.images, db, **database_options(args, K))
    if args.verifier == "colmap":
        s = colmap.colmap_verify(db, min_inliers=args.min_inliers, max_error_px=args.max_error,
                                 threads=args.threads).to_dict()
    else:
        s = run_verify(args, db).to_dict()
    _log(_summary_line(s))
    doc["verification"] = s
    rec = colmap.map_database(db, args.images, args.out / "sparse", threads=args.threads,
                              forward_motion=args.forward_motion)
    doc["reconstruction"] = colmap.reconstruction_stats(rec)
    r = doc["reconstruction"]
    _log(f"model: {r['registered_images']} images registered, {r['points3d']} points, "
         f"in {args.out / 'sparse'}")
    if args.json:
        print(json.dumps(doc))
    return 0 if rec is not None else 1


# --------------------------------------------------------------------------- dispatch


def add_arguments(parser: argparse.ArgumentParser) -> None:
    which = parser.prog.split()[-1]
    if which not in SUBCOMMANDS:
        raise ValueError(f"model.commands.colmap serves {SUBCOMMANDS}, not {which!r}")
    (_add_verify if which == "verify" else _add_reconstruct)(parser)


def main(args: argparse.Namespace) -> int:
    which = getattr(args, "subcommand", None)
    if which == "verify":
        return _main_verify(args)
    if which == "reconstruct":
        return _main_reconstruct(args)
    raise ValueError(f"unknown colmap subcommand {which!r}; expected one of {SUBCOMMANDS}")


def _standalone(argv: list[str] | None = None) -> int:
    """``python -m model.commands.colmap verify|reconstruct ...`` without the main CLI."""
    parser = argparse.ArgumentParser(prog="corrmamba colmap")
    sub = parser.add_subparsers(dest="subcommand", required=True)
    for name in SUBCOMMANDS:
        add_arguments(sub.add_parser(name))
    return main(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(_standalone())
