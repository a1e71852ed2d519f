"""Relative-pose accuracy of CorrMamba against classical baselines (the library of `corrmamba eval`).

Data: a pairs-with-GT file + image folder (SIFT up to 2000 keypoints + plain NN, as the paper) or an OANet
HDF5 dump. Every method is a selection followed by ``model.pipeline.filter_then_pose`` (the rule the
service's /pose and `corrmamba match` use too); the pose error is
max(angle(R), angle(t)) with a sign-free translation angle, a failed pair counts 180°.

Units: AUC, mAP, precision and recall are in **percent** (0–100), as in the paper's tables; ``median_ms``
is the median per-pair wall time of the method (selection/filter + estimator, SIFT excluded).
Precision/recall are of the method's final kept set (the estimator's inliers, mapped back to all putative
matches; empty when the estimator fails) against the labels "squared symmetric epipolar distance under the
GT pose < 1e-4" (normalized coordinates), per pair as ``model.pipeline.precision_recall`` defines them,
averaged over pairs as OANet does.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from model import geometry
from model.data.realpairs import label_pair
from model.geometry import INLIER_THRESHOLD as LABEL_THRESHOLD
from model.matching import ratio_mutual_mask
from model.pairs import read_pairs
from model.pipeline import (
    MIN_CORRESPONDENCES,
    agreeing_selection,
    filter_then_pose,
    pose_after_filter,
    precision_recall,
    select_for_pose,
)

# method -> (how the correspondences reaching the estimator are selected, estimator). An estimator
# "poselib+prosac" is poselib sampling the selection best logit first (PROSAC).
METHODS: dict[str, tuple[str, str]] = {
    "corrmamba": ("filter", "ransac"),
    "corrmamba_coords_only": ("filter_coords", "ransac"),
    "ransac": ("all", "ransac"),
    "magsac": ("all", "magsac"),
    "ratio_mutual_magsac": ("ratio_mutual", "magsac"),
    "ratio_mutual_poselib": ("ratio_mutual", "poselib"),
    "ratio_mutual_corrmamba": ("ratio_mutual_filter", "ransac"),
    "poselib": ("all", "poselib"),
    "corrmamba_poselib": ("filter", "poselib"),
    # The filter's kept set into the estimator of ratio_mutual_magsac: the two selections side by side.
    "corrmamba_magsac": ("filter", "magsac"),
    # Estimator variants after the filter: its ranking as PROSAC's sampling order, the filter's inliers
    # that also pass ratio + mutual, and a top-k floor (at least the TOP_K best logits are kept).
    "corrmamba_prosac_poselib": ("filter", "poselib+prosac"),
    "corrmamba_and_ratio_mutual_poselib": ("filter_and_ratio_mutual", "poselib"),
    "corrmamba_topk_poselib": ("filter_topk", "poselib"),
    # Both poses (the filter's set, its part that ratio + mutual also pass), the one with the lower median
    # Sampson error on that part (``model.pipeline.pose_by_agreement``).
    "corrmamba_pick_poselib": ("filter_pick", "poselib"),
    # Pose with the focal length unknown (pose and one shared focal, for clients that send image sizes
    # only; use with `corrmamba eval --intrinsics pseudo`).
    "corrmamba_poselib_focal": ("filter", "poselib_shared_focal"),
    "ratio_mutual_poselib_focal": ("ratio_mutual", "poselib_shared_focal"),
}
# Selections that run the network, and those that need the ratio/mutual side information.
NEEDS_MODEL = {"filter", "filter_coords", "ratio_mutual_filter", "filter_and_ratio_mutual", "filter_topk",
               "filter_pick"}
NEEDS_SIDE = {"ratio_mutual", "ratio_mutual_filter", "filter_and_ratio_mutual", "filter_pick"}
# The classical pipelines; the best of them (mean AUC@5/10/20) is marked in the table and the JSON.
CLASSICAL = ("ratio_mutual_poselib", "poselib", "ratio_mutual_magsac")
# corrmamba_topk_poselib keeps at least this many correspondences (the best logits) when the threshold
# keeps fewer: enough for LO-RANSAC's refinement on hard pairs where the filter is unsure.
TOP_K = 100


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
    """Pairs of an OANet HDF5 dump (layout: docs/architecture.md). The estimator threshold is
    ``norm_threshold`` when given, else ``px_threshold`` / mean focal when the dump has f1s/f2s, else the
    paper's 1e-3."""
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


def load_image_pairs(
    pairs_file: str | Path,
    images: str | Path,
    max_pairs: int | None = None,
    cache_dir: str | Path | None = None,
    max_keypoints: int = 2000,
    px_threshold: float = 1.0,
    progress: bool = True,
    every: int = 1,
    intrinsics: str = "file",
) -> list[EvalPair]:
    """Matches every listed pair (SIFT + NN), normalizes with the file's intrinsics (``intrinsics="file"``)
    or, as for a client that sends only image sizes, with ``geometry.pseudo_intrinsics`` of each image's
    size (``"pseudo"``), and labels each match from the GT pose and the file's intrinsics."""
    from tqdm import tqdm

    gt = read_pairs(pairs_file)[::every][:max_pairs]
    root = Path(images)
    cache = None if cache_dir is None else Path(cache_dir)
    out: list[EvalPair] = []
    for p in tqdm(gt, desc="matching", file=sys.stderr, disable=not progress):
        ls = label_pair(root, p, max_keypoints, cache)
        K1, K2, x = p.K1, p.K2, ls.x
        if intrinsics == "pseudo":
            K1, K2 = (geometry.pseudo_intrinsics(*image_size(root / name)) for name in (p.name1, p.name2))
            x = geometry.normalize_correspondences(ls.pixels, K1, K2) if len(ls.pixels) else ls.x
        elif intrinsics != "file":
            raise ValueError(f"intrinsics must be 'file' or 'pseudo', not {intrinsics!r}")
        thr = px_threshold / geometry.mean_focal(K1, K2)
        out.append(EvalPair(p.label, x, p.R, p.t, thr, ls.ratios.astype(np.float32), ls.mutual.astype(bool),
                            ls.ys < LABEL_THRESHOLD))
    return out


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) of an image file."""
    from model.matching import read_image

    h, w = read_image(path, gray=True).shape[:2]
    return w, h


# --------------------------------------------------------------------------- methods


@dataclass
class PairResult:
    """One method on one pair (fractions; ``summarize`` turns them into percent)."""

    error: float  # pose error in degrees, 180 for a failure
    ms: float  # selection + filter + estimator wall time
    precision: float | None  # of the estimator's inliers (None without labels)
    recall: float | None
    sel_precision: float | None  # of what the selection handed to the estimator
    sel_recall: float | None
    kept: int  # correspondences the estimator saw


def parse_method(name: str) -> tuple[str, float | None]:
    """``corrmamba`` → ("corrmamba", None); ``corrmamba@0.5`` → ("corrmamba", 0.5): a filter method at its
    own logit threshold, so one run (one forward per pair) can sweep thresholds."""
    base, _, thr = name.partition("@")
    if base not in METHODS:
        raise ValueError(f"unknown methods [{name!r}]; choose from {','.join(METHODS)} (filter methods "
                         "also as NAME@THRESHOLD)")
    if not thr:
        return base, None
    if METHODS[base][0] not in NEEDS_MODEL:
        raise ValueError(f"method {name!r}: only the filter methods take a @threshold")
    try:
        return base, float(thr)
    except ValueError:
        raise ValueError(f"method {name!r}: threshold {thr!r} is not a number") from None


@dataclass
class _Selection:
    keep: np.ndarray  # (N,) bool: what the selection accepts
    candidates: np.ndarray | None  # (N,) bool: what it chose from (None: all)
    ms: float  # its wall time
    scores: np.ndarray | None = None  # (N,) the filter's logits (-inf off the pool), for a ranked estimator


class _Selector:
    """Computes each selection of one pair once (methods share them) with its wall time; the network runs
    once per input set, its logits are reused for every threshold."""

    def __init__(self, pair: EvalPair, filt: Callable | None, threshold: float):
        self.pair = pair
        self.filt = filt
        self.threshold = threshold
        self.cache: dict[tuple[str, float], _Selection] = {}
        self.logits: dict[str, tuple[np.ndarray, float]] = {}

    def __call__(self, kind: str, threshold: float | None = None) -> _Selection:
        key = (kind, self.threshold if threshold is None else threshold)
        if key not in self.cache:
            self.cache[key] = self._select(*key)
        return self.cache[key]

    def _filter(self, kind: str, pool: np.ndarray, side: bool, thr: float) -> _Selection:
        """The filter run on the ``pool`` correspondences; its logits scattered back onto all N."""
        p = self.pair
        idx = np.flatnonzero(pool)
        if len(idx) < MIN_CORRESPONDENCES:  # the fallback hands over the pool: no need to run the network
            return _Selection(np.zeros(len(p.x), dtype=bool), pool, 0.0)
        if kind not in self.logits:
            r = p.ratios[idx] if side and p.ratios is not None else None
            m = p.mutual[idx] if side and p.mutual is not None else None
            t0 = time.perf_counter()
            logits = np.full(len(p.x), -np.inf, dtype=np.float32)
            logits[idx] = np.asarray(self.filt(p.x[idx], r, m))
            self.logits[kind] = logits, 1e3 * (time.perf_counter() - t0)
        logits, ms = self.logits[kind]
        return _Selection(logits > thr, pool, ms, logits)

    def _select(self, kind: str, thr: float) -> _Selection:
        p = self.pair
        every = np.ones(len(p.x), dtype=bool)
        if kind == "all":
            return _Selection(every, None, 0.0)
        if kind == "ratio_mutual":
            t0 = time.perf_counter()
            keep = ratio_mutual_mask(p.ratios, p.mutual)
            return _Selection(keep, None, 1e3 * (time.perf_counter() - t0))
        if kind == "filter":
            return self._filter(kind, every, True, thr)
        if kind == "filter_coords":
            return self._filter(kind, every, False, thr)
        if kind == "filter_and_ratio_mutual":
            # Both signals must agree; with fewer than 8 left, the fallback hands over the filter's set.
            sel, rm = self("filter", thr), self("ratio_mutual")
            both, pool = agreeing_selection(sel.keep, rm.keep)
            return _Selection(both, pool, sel.ms + rm.ms, sel.scores)
        if kind == "filter_topk":
            sel = self("filter", thr)
            keep = sel.keep.copy()
            if sel.scores is not None and int(keep.sum()) < TOP_K:
                keep[np.argsort(-sel.scores, kind="stable")[:TOP_K]] = True
                keep &= np.isfinite(sel.scores)
            return _Selection(keep, sel.candidates, sel.ms, sel.scores)
        if kind == "ratio_mutual_filter":
            prefilter = self("ratio_mutual")
            pool, _ = select_for_pose(prefilter.keep)  # what ratio_mutual_magsac hands to its estimator
            sel = self._filter(kind, pool, True, thr)
            return _Selection(sel.keep, sel.candidates, prefilter.ms + sel.ms)
        raise ValueError(f"unknown selection {kind!r}")


def evaluate_pairs(
    pairs: Sequence[EvalPair],
    methods: Sequence[str],
    filt: Callable[[np.ndarray, np.ndarray | None, np.ndarray | None], np.ndarray] | None = None,
    threshold: float = 0.0,
    progress: bool = True,
    calibration: list | None = None,
) -> tuple[dict[str, dict], dict[str, list[float]]]:
    """Runs every method (names as ``parse_method`` reads them) on every pair. ``filt(x, ratios, mutual)
    -> logits (N,)`` is the learned filter, needed by the corrmamba methods, which keep logit >
    ``threshold`` (or the method's own @threshold). Returns (summary per method, pose errors per method).
    ``calibration``: a list that receives (logits, labels) of the filter with side information for each
    labelled pair it ran on (for ``calibration_summary``)."""
    from tqdm import tqdm

    parsed = {name: parse_method(name) for name in methods}
    results: dict[str, list[PairResult]] = {m: [] for m in methods}
    for pair in tqdm(pairs, desc="evaluating", file=sys.stderr, disable=not progress):
        select = _Selector(pair, filt, threshold)
        for name in methods:
            base, thr = parsed[name]
            kind, estimator = METHODS[base]
            method, _, variant = estimator.partition("+")
            if kind == "filter_pick":  # /pose's rule "pick" (it makes the ratio/mutual selection itself)
                sel = select("filter", thr)
                t0 = time.perf_counter()
                res = pose_after_filter(pair.x, sel.keep, pair.ratios, pair.mutual, rule="pick", method=method,
                                        threshold=pair.threshold)
                ms = sel.ms + 1e3 * (time.perf_counter() - t0)
            else:
                sel = select(kind, thr)
                progressive = variant == "prosac" and sel.scores is not None
                # Ranked: the kept set as scores (-inf elsewhere), so the estimator can order it best first.
                scores = np.where(sel.keep, sel.scores, -np.inf) if progressive else sel.keep
                t0 = time.perf_counter()
                res = filter_then_pose(pair.x, scores, -np.inf, method=method, threshold=pair.threshold,
                                       candidates=sel.candidates, progressive=progressive)
                ms = sel.ms + 1e3 * (time.perf_counter() - t0)
            err = geometry.pose_error_deg(res.R, res.t, pair.R, pair.t)
            p, r = precision_recall(res.inliers, pair.labels) if pair.labels is not None else (None, None)
            sp, sr = precision_recall(res.kept, pair.labels) if pair.labels is not None else (None, None)
            results[name].append(PairResult(err, ms, p, r, sp, sr, int(res.kept.sum())))
        if calibration is not None and pair.labels is not None and "filter" in select.logits:
            calibration.append((select.logits["filter"][0], pair.labels))
    summary = {m: summarize(results[m], kind=METHODS[parsed[m][0]][0]) for m in methods}
    errors = {m: [r.error for r in results[m]] for m in methods}
    return summary, errors


def _mean_pct(values: list[float | None]) -> float | None:
    vals = [v for v in values if v is not None]
    return round(100.0 * float(np.mean(vals)), 3) if vals else None


def summarize(rows: Sequence[PairResult], kind: str = "all") -> dict:
    """The `corrmamba eval --json` record of one method (percent units) plus selection diagnostics."""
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


def calibration_summary(pairs: Sequence[tuple[np.ndarray, np.ndarray]], bins: int = 10) -> dict:
    """Reliability of the filter's probabilities sigmoid(logit) against the labels, pooled over all
    correspondences of all pairs: per equal-width probability bin its count, mean probability and inlier
    fraction, and the expected calibration error ECE = Σ_b (n_b / n)·|frac_b − conf_b| (fractions)."""
    logits = np.concatenate([np.asarray(lg, np.float64) for lg, _ in pairs]) if pairs else np.zeros(0)
    labels = np.concatenate([np.asarray(lab, bool) for _, lab in pairs]) if pairs else np.zeros(0, bool)
    ok = np.isfinite(logits)
    prob, labels = 1.0 / (1.0 + np.exp(-logits[ok])), labels[ok]
    which = np.minimum((prob * bins).astype(int), bins - 1)
    rows, ece = [], 0.0
    for b in range(bins):
        m = which == b
        n = int(m.sum())
        conf = float(prob[m].mean()) if n else None
        frac = float(labels[m].mean()) if n else None
        if n:
            ece += n / max(len(prob), 1) * abs(frac - conf)
        rows.append({"lo": b / bins, "hi": (b + 1) / bins, "count": n, "mean_probability": conf,
                     "inlier_fraction": frac})
    return {"ece": ece, "correspondences": int(len(prob)), "bins": rows}


def plot_reliability(calibrations: dict[str, dict], path: str | Path) -> None:
    """Reliability diagram (inlier fraction against mean probability per bin), one curve per set."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.2, 4.6), dpi=120)
    ax.plot([0, 1], [0, 1], color="0.6", lw=1, ls="--", label="perfect calibration")
    for name, cal in calibrations.items():
        pts = [(b["mean_probability"], b["inlier_fraction"]) for b in cal["bins"] if b["count"]]
        ax.plot(*zip(*pts, strict=True), marker="o", ms=3, label=f"{name} (ECE {100 * cal['ece']:.1f}%)")
    ax.set_xlabel("filter probability sigmoid(logit), bin mean")
    ax.set_ylabel("fraction of correct correspondences")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def best_classical(summary: dict[str, dict]) -> str | None:
    """The strongest classical pipeline evaluated (highest mean of AUC@5/10/20), or None."""
    rows = [m for m in CLASSICAL if m in summary]
    return max(rows, key=lambda m: float(np.mean(summary[m]["auc"]))) if rows else None


def format_table(summary: dict[str, dict], pairs: int) -> str:
    w = max([24, *(len(n) + 2 for n in summary)])
    head = (
        f"{'method':<{w}}{'AUC@5':>8}{'@10':>8}{'@20':>8}{'mAP@5':>8}{'@10':>8}{'@20':>8}"
        f"{'prec':>8}{'rec':>8}{'ms':>9}"
    )
    best = best_classical(summary)
    lines = [f"pose accuracy on {pairs} pairs (percent; ms = median per pair; * = best classical)", head,
             "-" * len(head)]

    def f(v, w=8):
        return f"{'-':>{w}}" if v is None else f"{v:>{w}.1f}"

    for name, s in summary.items():
        lines.append(
            f"{name + (' *' if name == best else ''):<{w}}" + "".join(f(v) for v in s["auc"])
            + "".join(f(v) for v in s["map"])
            + f(s["precision"]) + f(s["recall"]) + f(s["median_ms"], 9)
        )
    return "\n".join(lines)
