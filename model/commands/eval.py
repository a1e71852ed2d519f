"""`corrmamba eval`: pose AUC of CorrMamba and classical baselines on image pairs or OANet dumps.

The methods, metrics, statistics and units are ``model/evaluation.py``'s; this module only reads flags,
loads the predictor and prints the tables / JSON document.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from model.evaluation import (
    METHODS,
    RESAMPLES,
    calibration_summary,
    evaluate_pairs,
    format_table,
    load_h5,
    load_image_pairs,
    parse_method,
    report,
)
from model.runtime import DTYPES


def add_arguments(parser: argparse.ArgumentParser) -> None:
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--pairs", type=Path, nargs="+",
                     help="pairs-with-GT file(s) (SuperGlue/LoFTR format); several are also pooled")
    src.add_argument("--h5", type=Path, nargs="+", help="OANet HDF5 dump(s); several are also pooled")
    parser.add_argument("--images", type=Path, help="image folder for --pairs (default: each pairs file's)")
    parser.add_argument("--max-pairs", type=int, default=None, help="evaluate only the first N pairs of a set")
    parser.add_argument("--every", type=int, default=1,
                        help="take every K-th pair (an even subsample of a sorted list), before --max-pairs")
    parser.add_argument("--cache", type=Path, default=None, help="folder caching SIFT matches (.npz)")
    parser.add_argument("--max-keypoints", type=int, default=2000)
    parser.add_argument("--intrinsics", choices=("file", "pseudo"), default="file",
                        help="--pairs: normalize with the file's K, or with K guessed from each image's size "
                        "(what /pose does for a client that sends only image sizes: shipped then estimates "
                        "the focal length with the pose, as does ratio_mutual_poselib_focal)")
    parser.add_argument("--weights", default=None, help="checkpoint (default: shipped weights)")
    parser.add_argument("--dtype", default="fp32", choices=DTYPES,
                        help="compute dtype (auto: the CPU class's, model.runtime.CPU_CLASSES)")
    parser.add_argument("--threads", type=int, default=2,
                        help="torch threads for the network (use 1 while another job holds a core: a "
                        "2-thread forward then stalls at every parallel region)")
    parser.add_argument("--methods", default=",".join(METHODS),
                        help=f"comma list of methods (default all: {','.join(METHODS)}); a filter method "
                        "as NAME@T uses logit threshold T, e.g. corrmamba@-1,corrmamba@1 sweeps in one run")
    parser.add_argument("--threshold", type=float, default=None,
                        help="logit threshold for CorrMamba inliers (default: the model card's, else 0)")
    parser.add_argument("--px-threshold", type=float, default=1.0,
                        help="estimator threshold in pixels, divided by the mean focal (default 1)")
    parser.add_argument("--norm-threshold", type=float, default=None,
                        help="estimator threshold in normalized units for --h5 (default 1 px / focal when "
                        "the dump has f1s/f2s, else 1e-3)")
    parser.add_argument("--resamples", type=int, default=RESAMPLES,
                        help="paired-bootstrap resamples of the AUC difference against the best classical "
                        "(0: none)")
    parser.add_argument("--plot", type=Path, default=None, help="PNG of cumulative pose-error curves")
    parser.add_argument("--plot-max", type=float, default=20.0, help="x range of --plot in degrees")
    parser.add_argument("--table", action="store_true", help="print a text table (stderr with --json)")
    parser.add_argument("--json", action="store_true", help="print one JSON document as the last line")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def _model_filter(args: argparse.Namespace):
    """Loads the predictor and returns (logits callable, logit threshold, pose rule, model description)."""
    import torch

    from model.predictor import MatchInput, Predictor

    torch.set_num_threads(args.threads)
    pred = Predictor.load(weights=args.weights, dtype=args.dtype, threshold=args.threshold)
    thr = float(args.threshold if args.threshold is not None else pred.threshold)

    def filt(x: np.ndarray, ratios: np.ndarray | None, mutual: np.ndarray | None) -> np.ndarray:
        # One set per call (batch 1): the per-pair latency is what median_ms reports.
        return pred.predict([MatchInput(x=x, ratios=ratios, mutual=mutual)])[0].logits

    info = pred.info
    weights, here = info.weights, Path.cwd().resolve()
    if info.sha256 is not None and (path := Path(weights).resolve()).is_relative_to(here):
        weights = str(path.relative_to(here))  # a document to commit names no machine
    model = {"name": info.name, "version": info.version, "trained": info.trained, "weights": weights,
             "sha256": info.sha256, "params": info.params, "scan_impl": info.scan_impl, "dtype": info.dtype,
             "pose_rule": info.pose_rule}
    return filt, thr, info.pose_rule, model


def _sets(args: argparse.Namespace, progress: bool) -> dict[str, tuple[list, dict]]:
    """Each set's pairs and source, under a name unique in this run (the file's folder/stem, or stem)."""
    out: dict[str, tuple[list, dict]] = {}
    for path in args.h5 if args.h5 is not None else args.pairs:
        if args.h5 is not None:
            name = path.stem
            pairs = load_h5(path, args.max_pairs, args.px_threshold, args.norm_threshold, args.every)
            source = {"h5": str(path)}
        else:
            name = f"{path.parent.name}/{path.stem}"
            images = args.images if args.images is not None else path.parent
            pairs = load_image_pairs(path, images, args.max_pairs, args.cache, args.max_keypoints,
                                     args.px_threshold, progress, args.every, args.intrinsics)
            source = {"pairs": str(path), "images": str(images), "intrinsics": args.intrinsics}
        if not pairs:
            raise ValueError(f"{path}: no pairs to evaluate")
        unique, k = name, 1
        while unique in out:
            k += 1
            unique = f"{name}#{k}"
        out[unique] = pairs, source
    return out


def main(args: argparse.Namespace) -> int:
    t_start = time.perf_counter()
    methods = list(dict.fromkeys(m.strip() for m in args.methods.split(",") if m.strip()))
    if not methods:
        raise ValueError(f"no methods given; choose from {','.join(METHODS)}")
    spec = {m: METHODS[parse_method(m)[0]] for m in methods}  # validates every name first
    progress = not args.quiet
    if args.every < 1:
        raise ValueError("--every must be >= 1")
    if args.resamples < 0:
        raise ValueError("--resamples must be >= 0")
    sets = _sets(args, progress)
    every_pair = [p for pairs, _ in sets.values() for p in pairs]
    skipped = {}
    if any(p.ratios is None or p.mutual is None for p in every_pair):
        for m in [m for m in methods if spec[m].needs_side]:
            skipped[m] = "ratios/mutuals missing in the data"
            methods.remove(m)
    filt, thr, pose_rule, model = None, None, None, None
    if any(spec[m].needs_model for m in methods):
        filt, thr, pose_rule, model = _model_filter(args)
        warm = max(every_pair, key=lambda p: len(p.x))
        filt(warm.x, warm.ratios, warm.mutual)  # warm-up: the first call builds caches / the kernel
    results, calibrations = {}, {}
    for name, (pairs, _) in sets.items():
        calibrations[name] = []
        results[name] = evaluate_pairs(pairs, methods, filt, 0.0 if thr is None else thr, progress,
                                       calibrations[name], pose_rule)
    docs = {name: report(res, resamples=args.resamples) for name, res in results.items()}
    for name, doc in docs.items():
        doc["calibration"] = calibration_summary(calibrations[name]) if calibrations[name] else None
        doc["source"] = sets[name][1]
    if len(sets) == 1:
        top = next(iter(docs.values()))
    else:  # the pairs of all sets pooled, resampled within each set
        pooled = {m: [r for res in results.values() for r in res[m]] for m in methods}
        top = report(pooled, [len(pairs) for pairs, _ in sets.values()], args.resamples)
        every_cal = [c for cal in calibrations.values() for c in cal]
        top["calibration"] = calibration_summary(every_cal) if every_cal else None
        top["source"] = [doc["source"] for doc in docs.values()]
    out = sys.stderr if args.json else sys.stdout
    if args.table or not args.json:
        for name, doc in docs.items():
            print(format_table(doc, name) + "\n", file=out, flush=True)
        if len(sets) > 1:
            print(format_table(top, f"pooled over {len(sets)} sets ({', '.join(sets)})"), file=out, flush=True)
    if args.plot is not None:
        from model.viz import plot_error_curves

        errors = {m: [r.error for res in results.values() for r in res[m]] for m in methods}
        plot_error_curves(errors, args.plot, args.plot_max, title=f"{', '.join(sets)}: {top['pairs']} pairs")
    if args.json:
        doc = {
            **top,
            "every": args.every,
            "units": "auc, map, precision, recall and bootstrap deltas in percent (0-100); median_ms per pair",
            "logit_threshold": thr,
            "torch_threads": args.threads,
            "estimator_threshold_px": args.px_threshold,
            "estimator_threshold_norm_median": float(np.median([p.threshold for p in every_pair])),
            "model": model,
            "skipped": skipped,
            "wall_s": round(time.perf_counter() - t_start, 2),
        }
        if len(sets) > 1:
            doc["sets"] = docs
        print(json.dumps(doc))
    return 0
