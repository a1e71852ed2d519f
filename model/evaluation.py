"""`corrmamba eval`: relative-pose accuracy of CorrMamba against classical baselines (design §3).

Data: a pairs-with-GT file + image folder (SIFT up to 2000 keypoints + plain NN, as the paper) or an OANet
HDF5 dump. Every method ends in a robust estimator from ``model.geometry``; the pose error is
max(angle(R), angle(t)) with a sign-free translation angle, a failed pair counts 180°.

Units: AUC, mAP, precision and recall are in **percent** (0–100), as in the paper's tables; ``median_ms``
is the median per-pair wall time of the method (selection/filter + estimator, SIFT excluded).
Precision/recall are of the method's final kept set (the estimator's inliers, mapped back to all putative
matches; empty when the estimator fails) against the labels "squared symmetric epipolar distance under the
GT pose < 1e-4" (normalized coordinates), averaged over pairs as OANet does.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from model import geometry
from model.geometry import INLIER_THRESHOLD as LABEL_THRESHOLD
from model.matching import match_images, ratio_mutual_mask
from model.pairs import read_pairs

# method -> (how the correspondences reaching the estimator are selected, estimator)
METHODS: dict[str, tuple[str, str]] = {
    "corrmamba": ("filter", "ransac"),
    "corrmamba_coords_only": ("filter_coords", "ransac"),
    "ransac": ("all", "ransac"),
    "magsac": ("all", "magsac"),
    "ratio_mutual_magsac": ("ratio_mutual", "magsac"),
    "ratio_mutual_corrmamba": ("ratio_mutual_filter", "ransac"),
    "poselib": ("all", "poselib"),
    "corrmamba_poselib": ("filter", "poselib"),
}
_NEEDS_MODEL = {"filter", "filter_coords", "ratio_mutual_filter"}
_NEEDS_SIDE = {"ratio_mutual", "ratio_mutual_filter"}
MIN_KEPT = 8  # below this a selection falls back to the set it selected from (8-point minimum)


@dataclass
class EvalPair:
    name: str
    x: np.ndarray  # (N, 4) normalized correspondences
    R: np.ndarray  # (3, 3) GT, camera 1 → camera 2
    t: np.ndarray  # (3,)
    threshold: float  # estimator threshold in normalized units (1 px / mean focal)
    ratios: np.ndarray | None = None
    mutual: np.ndarray | None = None
    labels: np.ndarray | None = None  # (N,) bool


# --------------------------------------------------------------------------- data


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _pair_dataset(group, key: str, n: int) -> np.ndarray | None:
    if group is None or key not in group:
        return None
    a = np.asarray(group[key])
    if a.size == n:
        return a.reshape(n)
    # OANet-lineage dumps sometimes store (N, k) with the value of interest first.
    return a.reshape(n, -1)[:, 0]


def load_h5(
    path: str | Path,
    max_pairs: int | None = None,
    px_threshold: float = 1.0,
    norm_threshold: float | None = None,
    every: int = 1,
) -> list[EvalPair]:
    """Pairs of an OANet HDF5 dump (design §5). The estimator threshold is ``norm_threshold`` when given,
    else ``px_threshold`` / mean focal when the dump has f1s/f2s, else the paper's 1e-3."""
    import h5py

    pairs: list[EvalPair] = []
    with h5py.File(path, "r") as f:
        for g in ("xs", "Rs", "ts"):
            if g not in f:
                raise ValueError(f"{path}: not an OANet dump (group {g!r} missing)")
        keys = sorted(f["xs"].keys(), key=lambda k: (len(k), k))[::every]  # "0", "1", ..., "10" in order
        if max_pairs is not None:
            keys = keys[:max_pairs]
        grp = {g: f[g] if g in f else None for g in ("ys", "ratios", "mutuals", "f1s", "f2s")}
        for k in keys:
            x = np.asarray(f["xs"][k], dtype=np.float64).reshape(-1, 4)
            n = len(x)
            ys = _pair_dataset(grp["ys"], k, n)
            ratios = _pair_dataset(grp["ratios"], k, n)
            mutual = _pair_dataset(grp["mutuals"], k, n)
            if norm_threshold is not None:
                thr = norm_threshold
            elif grp["f1s"] is not None and grp["f2s"] is not None and k in grp["f1s"] and k in grp["f2s"]:
                focal = float(np.mean(np.concatenate([np.ravel(grp["f1s"][k]), np.ravel(grp["f2s"][k])])))
                thr = px_threshold / focal
            else:
                thr = geometry.NORMALIZED_POSE_THRESHOLD
            pairs.append(
                EvalPair(
                    name=k,
                    x=x,
                    R=np.asarray(f["Rs"][k], dtype=np.float64).reshape(3, 3),
                    t=np.asarray(f["ts"][k], dtype=np.float64).reshape(3),
                    threshold=thr,
                    ratios=None if ratios is None else ratios.astype(np.float32),
                    mutual=None if mutual is None else mutual.astype(bool),
                    labels=None if ys is None else ys < LABEL_THRESHOLD,
                )
            )
    return pairs


def _read_gray(path: Path) -> np.ndarray:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise FileNotFoundError(f"cannot read image {path}")
    return img


def cached_matches(
    path1: Path, path2: Path, cache_dir: Path | None, max_keypoints: int = 2000
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """SIFT + NN matches (pixels (N, 4), ratios, mutual) of an image pair, cached as .npz when
    ``cache_dir`` is given. The cache key covers both files' path, size and mtime and the keypoint budget,
    so an edited image is re-matched."""
    cache_file = None
    if cache_dir is not None:
        parts = []
        for p in (path1, path2):
            st = p.stat()
            parts.append(f"{p.resolve()}:{st.st_size}:{st.st_mtime_ns}")
        key = hashlib.sha1(("|".join(parts) + f"|sift{max_keypoints}").encode()).hexdigest()[:16]
        cache_file = Path(cache_dir) / f"{path1.stem}_{path2.stem}_{key}.npz"
        if cache_file.exists():
            z = np.load(cache_file)
            return z["matches"], z["ratios"], z["mutual"]
    m = match_images(_read_gray(path1), _read_gray(path2), max_keypoints)
    if cache_file is not None:
        cache_file.parent.mkdir(parents=True, exist_ok=True)
        tmp = cache_file.with_suffix(".tmp.npz")
        np.savez(tmp, matches=m.matches, ratios=m.ratios, mutual=m.mutual)
        tmp.replace(cache_file)  # atomic: a killed run never leaves a truncated cache entry
    return m.matches, m.ratios, m.mutual


def load_image_pairs(
    pairs_file: str | Path,
    images: str | Path,
    max_pairs: int | None = None,
    cache_dir: str | Path | None = None,
    max_keypoints: int = 2000,
    px_threshold: float = 1.0,
    progress: bool = True,
    every: int = 1,
) -> list[EvalPair]:
    """Matches every listed pair (SIFT + NN), normalizes with the file's intrinsics and labels each match
    from the GT pose."""
    from tqdm import tqdm

    gt = read_pairs(pairs_file)[::every][:max_pairs]
    root = Path(images)
    cache = None if cache_dir is None else Path(cache_dir)
    out: list[EvalPair] = []
    for p in tqdm(gt, desc="matching", file=sys.stderr, disable=not progress):
        pix, ratios, mutual = cached_matches(root / p.name1, root / p.name2, cache, max_keypoints)
        x = geometry.normalize_correspondences(pix, p.K1, p.K2) if len(pix) else np.zeros((0, 4))
        labels = geometry.symmetric_epipolar_distance_np(x, p.R, p.t) < LABEL_THRESHOLD
        thr = px_threshold / geometry.mean_focal(p.K1, p.K2)
        out.append(EvalPair(p.label, x, p.R, p.t, thr, ratios.astype(np.float32), mutual.astype(bool),
                            labels))
    return out


# --------------------------------------------------------------------------- methods


@dataclass
class _PairResult:
    error: float
    ms: float
    precision: float | None
    recall: float | None
    sel_precision: float | None
    sel_recall: float | None
    kept: int


def _pr(kept: np.ndarray, labels: np.ndarray | None) -> tuple[float | None, float | None]:
    if labels is None:
        return None, None
    tp = float(np.sum(kept & labels))
    return tp / max(int(kept.sum()), 1), tp / max(int(labels.sum()), 1)


def parse_method(name: str) -> tuple[str, float | None]:
    """``corrmamba`` → ("corrmamba", None); ``corrmamba@0.5`` → ("corrmamba", 0.5): a filter method at its
    own logit threshold, so one run (one forward per pair) can sweep thresholds."""
    base, _, thr = name.partition("@")
    if base not in METHODS:
        raise ValueError(f"unknown methods [{name!r}]; choose from {','.join(METHODS)} (filter methods "
                         "also as NAME@THRESHOLD)")
    if not thr:
        return base, None
    if METHODS[base][0] not in _NEEDS_MODEL:
        raise ValueError(f"method {name!r}: only the filter methods take a @threshold")
    try:
        return base, float(thr)
    except ValueError:
        raise ValueError(f"method {name!r}: threshold {thr!r} is not a number") from None


class _Selector:
    """Computes each selection of one pair once (methods share them) with its wall time; the network runs
    once per input set, its logits are reused for every threshold."""

    def __init__(self, pair: EvalPair, filt: Callable | None, threshold: float):
        self.pair = pair
        self.filt = filt
        self.threshold = threshold
        self.cache: dict[tuple[str, float], tuple[np.ndarray, float]] = {}
        self.logits: dict[str, tuple[np.ndarray, float]] = {}

    def __call__(self, kind: str, threshold: float | None = None) -> tuple[np.ndarray, float]:
        key = (kind, self.threshold if threshold is None else threshold)
        if key not in self.cache:
            self.cache[key] = self._select(*key)
        return self.cache[key]

    def _filter(self, kind: str, idx: np.ndarray, side: bool, thr: float) -> tuple[np.ndarray, float]:
        p = self.pair
        if len(idx) < MIN_KEPT:  # nothing to filter; the network is not run on near-empty sets
            return idx, 0.0
        if kind not in self.logits:
            r = p.ratios[idx] if side and p.ratios is not None else None
            m = p.mutual[idx] if side and p.mutual is not None else None
            t0 = time.perf_counter()
            logits = np.asarray(self.filt(p.x[idx], r, m))
            self.logits[kind] = logits, 1e3 * (time.perf_counter() - t0)
        logits, ms = self.logits[kind]
        sel = idx[logits > thr]
        return (sel if len(sel) >= MIN_KEPT else idx), ms

    def _select(self, kind: str, thr: float) -> tuple[np.ndarray, float]:
        p = self.pair
        every = np.arange(len(p.x))
        if kind == "all":
            return every, 0.0
        if kind == "ratio_mutual":
            t0 = time.perf_counter()
            sel = np.flatnonzero(ratio_mutual_mask(p.ratios, p.mutual))
            ms = 1e3 * (time.perf_counter() - t0)
            return (sel if len(sel) >= MIN_KEPT else every), ms
        if kind == "filter":
            return self._filter(kind, every, True, thr)
        if kind == "filter_coords":
            return self._filter(kind, every, False, thr)
        if kind == "ratio_mutual_filter":
            parent, ms0 = self("ratio_mutual")
            sel, ms = self._filter(kind, parent, True, thr)
            return sel, ms0 + ms
        raise ValueError(f"unknown selection {kind!r}")


def evaluate_pairs(
    pairs: Sequence[EvalPair],
    methods: Sequence[str],
    filt: Callable[[np.ndarray, np.ndarray | None, np.ndarray | None], np.ndarray] | None = None,
    threshold: float = 0.0,
    progress: bool = True,
) -> tuple[dict[str, dict], dict[str, list[float]]]:
    """Runs every method (names as ``parse_method`` reads them) on every pair. ``filt(x, ratios, mutual)
    -> logits (N,)`` is the learned filter, needed by the corrmamba methods, which keep logit >
    ``threshold`` (or the method's own @threshold). Returns (summary per method, pose errors per method)."""
    from tqdm import tqdm

    parsed = {name: parse_method(name) for name in methods}
    results: dict[str, list[_PairResult]] = {m: [] for m in methods}
    for pair in tqdm(pairs, desc="evaluating", file=sys.stderr, disable=not progress):
        select = _Selector(pair, filt, threshold)
        for name in methods:
            base, thr = parsed[name]
            kind, estimator = METHODS[base]
            idx, sel_ms = select(kind, thr)
            t0 = time.perf_counter()
            est = geometry.estimate_relative_pose(pair.x[idx], pair.threshold, estimator)
            ms = sel_ms + 1e3 * (time.perf_counter() - t0)
            final = np.zeros(len(pair.x), dtype=bool)
            if est is None:
                err = 180.0
            else:
                err = geometry.pose_error_deg(est.R, est.t, pair.R, pair.t)
                final[idx[est.inliers]] = True
            selected = np.zeros(len(pair.x), dtype=bool)
            selected[idx] = True
            p, r = _pr(final, pair.labels)
            sp, sr = _pr(selected, pair.labels)
            results[name].append(_PairResult(err, ms, p, r, sp, sr, len(idx)))
    summary = {m: summarize(results[m], kind=METHODS[parsed[m][0]][0]) for m in methods}
    errors = {m: [r.error for r in results[m]] for m in methods}
    return summary, errors


def _mean_pct(values: list[float | None]) -> float | None:
    vals = [v for v in values if v is not None]
    return round(100.0 * float(np.mean(vals)), 3) if vals else None


def summarize(rows: Sequence[_PairResult], kind: str = "all") -> dict:
    """The design §3 record of one method (percent units) plus selection diagnostics."""
    errors = [r.error for r in rows]
    out = {
        "auc": [round(100.0 * a, 3) for a in geometry.pose_auc(errors)],
        "map": [round(100.0 * a, 3) for a in geometry.pose_map(errors)],
        "precision": _mean_pct([r.precision for r in rows]),
        "recall": _mean_pct([r.recall for r in rows]),
        "median_ms": round(float(np.median([r.ms for r in rows])), 3) if rows else None,
    }
    if kind != "all":
        # What the selection (filter / prefilter) handed to the estimator, before its own inlier test.
        out["selection_precision"] = _mean_pct([r.sel_precision for r in rows])
        out["selection_recall"] = _mean_pct([r.sel_recall for r in rows])
        out["mean_selected"] = round(float(np.mean([r.kept for r in rows])), 1) if rows else None
    return out


def format_table(summary: dict[str, dict], pairs: int) -> str:
    w = max([24, *(len(n) + 2 for n in summary)])
    head = (
        f"{'method':<{w}}{'AUC@5':>8}{'@10':>8}{'@20':>8}{'mAP@5':>8}{'@10':>8}{'@20':>8}"
        f"{'prec':>8}{'rec':>8}{'ms':>9}"
    )
    lines = [f"pose accuracy on {pairs} pairs (percent; ms = median per pair)", head, "-" * len(head)]

    def f(v, w=8):
        return f"{'-':>{w}}" if v is None else f"{v:>{w}.1f}"

    for name, s in summary.items():
        lines.append(
            f"{name:<{w}}" + "".join(f(v) for v in s["auc"]) + "".join(f(v) for v in s["map"])
            + f(s["precision"]) + f(s["recall"]) + f(s["median_ms"], 9)
        )
    return "\n".join(lines)


# --------------------------------------------------------------------------- command line


def add_arguments(parser: argparse.ArgumentParser) -> None:
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--pairs", type=Path, help="pairs-with-GT file (SuperGlue/LoFTR format, design §5)")
    src.add_argument("--h5", type=Path, help="OANet HDF5 dump (design §5)")
    parser.add_argument("--images", type=Path, help="image folder for --pairs (default: the pairs file's)")
    parser.add_argument("--max-pairs", type=int, default=None, help="evaluate only the first N pairs")
    parser.add_argument("--every", type=int, default=1,
                        help="take every K-th pair (an even subsample of a sorted list), before --max-pairs")
    parser.add_argument("--cache", type=Path, default=None, help="folder caching SIFT matches (.npz)")
    parser.add_argument("--max-keypoints", type=int, default=2000)
    parser.add_argument("--weights", default=None, help="checkpoint (default: shipped weights)")
    parser.add_argument("--dtype", default="fp32", choices=("fp32", "bf16"))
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
    parser.add_argument("--plot", type=Path, default=None, help="PNG of cumulative pose-error curves")
    parser.add_argument("--plot-max", type=float, default=20.0, help="x range of --plot in degrees")
    parser.add_argument("--table", action="store_true", help="print a text table (stderr with --json)")
    parser.add_argument("--json", action="store_true", help="print one JSON document as the last line")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def _model_filter(args: argparse.Namespace):
    """Loads the predictor and returns (logits callable, logit threshold, model description)."""
    import torch

    from model.predictor import MatchInput, Predictor

    torch.set_num_threads(args.threads)
    pred = Predictor.load(weights=args.weights, dtype=args.dtype, threshold=args.threshold)
    thr = float(args.threshold if args.threshold is not None else pred.threshold)

    def filt(x: np.ndarray, ratios: np.ndarray | None, mutual: np.ndarray | None) -> np.ndarray:
        # One set per call (batch 1): the per-pair latency is what median_ms reports.
        return pred.predict([MatchInput(x=x, ratios=ratios, mutual=mutual)])[0].logits

    info = pred.info
    model = {"name": info.name, "version": info.version, "trained": info.trained, "weights": info.weights,
             "params": info.params, "scan_impl": info.scan_impl, "dtype": info.dtype}
    return filt, thr, model


def main(args: argparse.Namespace) -> int:
    t_start = time.perf_counter()
    methods = list(dict.fromkeys(m.strip() for m in args.methods.split(",") if m.strip()))
    if not methods:
        raise ValueError(f"no methods given; choose from {','.join(METHODS)}")
    kinds = {m: METHODS[parse_method(m)[0]][0] for m in methods}  # validates every name first
    progress = not args.quiet
    if args.every < 1:
        raise ValueError("--every must be >= 1")
    if args.h5 is not None:
        pairs = load_h5(args.h5, args.max_pairs, args.px_threshold, args.norm_threshold, args.every)
        source = {"h5": str(args.h5)}
    else:
        images = args.images if args.images is not None else args.pairs.parent
        pairs = load_image_pairs(args.pairs, images, args.max_pairs, args.cache, args.max_keypoints,
                                 args.px_threshold, progress, args.every)
        source = {"pairs": str(args.pairs), "images": str(images)}
    if not pairs:
        raise ValueError("no pairs to evaluate")
    skipped = {}
    if any(p.ratios is None or p.mutual is None for p in pairs):
        for m in [m for m in methods if kinds[m] in _NEEDS_SIDE]:
            skipped[m] = "ratios/mutuals missing in the data"
            methods.remove(m)
    filt, thr, model = None, None, None
    if any(kinds[m] in _NEEDS_MODEL for m in methods):
        filt, thr, model = _model_filter(args)
        warm = max(pairs, key=lambda p: len(p.x))
        filt(warm.x, warm.ratios, warm.mutual)  # warm-up: the first call builds caches / the kernel
    summary, errors = evaluate_pairs(pairs, methods, filt, 0.0 if thr is None else thr, progress)
    if args.plot is not None:
        from model.viz import plot_error_curves

        name = args.h5.name if args.h5 is not None else f"{args.pairs.parent.name}/{args.pairs.name}"
        plot_error_curves(errors, args.plot, args.plot_max, title=f"{name}: {len(pairs)} pairs")
    if args.table or not args.json:
        print(format_table(summary, len(pairs)), file=sys.stderr if args.json else sys.stdout, flush=True)
    if args.json:
        doc = {
            "pairs": len(pairs),
            "methods": summary,
            "every": args.every,
            "units": "auc, map, precision, recall in percent (0-100); median_ms per pair",
            "source": source,
            "logit_threshold": thr,
            "torch_threads": args.threads,
            "estimator_threshold_px": args.px_threshold,
            "estimator_threshold_norm_median": float(np.median([p.threshold for p in pairs])),
            "model": model,
            "skipped": skipped,
            "wall_s": round(time.perf_counter() - t_start, 2),
        }
        print(json.dumps(doc))
    return 0
