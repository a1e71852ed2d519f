"""Relative-pose accuracy of CorrMamba against classical baselines (the library of `corrmamba eval`).

Data: a pairs-with-GT file + image folder (SIFT up to 2000 keypoints + plain NN, as the paper) or an OANet
HDF5 dump. Every method (``METHODS``) is a selection (``SELECTIONS``) followed by a pose step from
``model.pipeline`` (the code the service's /pose and `corrmamba match` run too); the pose error is
max(angle(R), angle(t)) with a sign-free translation angle, a failed pair counts 180°.

Units: AUC, mAP, precision and recall are in **percent** (0–100), as in the paper's tables; ``median_ms``
is the median per-pair wall time of the method (selection/filter + estimator, SIFT excluded).
Precision/recall are of the method's final kept set (the estimator's inliers, mapped back to all putative
matches; empty when the estimator fails) against the labels, per pair as ``model.pipeline.precision_recall``
defines them, averaged over pairs as OANet does. Labels: squared symmetric epipolar distance under the GT
pose < 1e-4 (normalized coordinates); for dumps with pixel distances (``ys_px``) the training rule,
``geometry.pixel_labels``.

Statistics: against the best classical pipeline of a set (``best_classical``), each method's AUC
difference with its paired-bootstrap 95 % interval (``auc_difference``); over several sets the same on the
pooled pairs, resampled within each set.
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
from model.geometry import INLIER_PX, OUTLIER_PX, pixel_labels
from model.geometry import INLIER_THRESHOLD as LABEL_THRESHOLD
from model.matching import ratio_mutual_mask
from model.pairs import read_pairs
from model.pipeline import (
    DEFAULT_POSE_METHOD,
    MIN_CORRESPONDENCES,
    PoseResult,
    filter_then_pose,
    pose_after_filter,
    pose_method_for,
    precision_recall,
)

# The paired bootstrap: resamples and seed are fixed, so a rerun gives the same interval.
RESAMPLES = 2000
SEED = 0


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
    focal_known: bool = True  # False: normalized with a focal length guessed from the image size


# --------------------------------------------------------------------------- data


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
    inlier_px: float = INLIER_PX,
    outlier_px: float = OUTLIER_PX,
) -> list[EvalPair]:
    """Pairs of an OANet HDF5 dump (layout: docs/architecture.md). The estimator threshold is
    ``norm_threshold`` when given, else ``px_threshold`` / mean focal when the dump has f1s/f2s, else the
    paper's 1e-3. Labels: ys < 1e-4, or where the dump has pixel distances (``ys_px``) training's rule
    ``geometry.pixel_labels(ys_px, inlier_px, outlier_px)`` (the band between counts as not correct)."""
    import h5py

    pairs: list[EvalPair] = []
    with h5py.File(path, "r") as f:
        for g in ("xs", "Rs", "ts"):
            if g not in f:
                raise ValueError(f"{path}: not an OANet dump (group {g!r} missing)")
        keys = sorted(f["xs"].keys(), key=lambda k: (len(k), k))[::every]  # "0", "1", ..., "10" in order
        if max_pairs is not None:
            keys = keys[:max_pairs]
        grp = {g: f[g] if g in f else None for g in ("ys", "ys_px", "ratios", "mutuals", "f1s", "f2s")}
        for k in keys:
            x = np.asarray(f["xs"][k], dtype=np.float64).reshape(-1, 4)
            n = len(x)
            ys = _pair_dataset(grp["ys"], k, n)
            ys_px = _pair_dataset(grp["ys_px"], k, n)
            ratios = _pair_dataset(grp["ratios"], k, n)
            mutual = _pair_dataset(grp["mutuals"], k, n)
            if norm_threshold is not None:
                thr = norm_threshold
            elif grp["f1s"] is not None and grp["f2s"] is not None and k in grp["f1s"] and k in grp["f2s"]:
                focal = float(np.mean(np.concatenate([np.ravel(grp["f1s"][k]), np.ravel(grp["f2s"][k])])))
                thr = px_threshold / focal
            else:
                thr = geometry.NORMALIZED_POSE_THRESHOLD
            if ys_px is not None:
                labels = pixel_labels(ys_px, inlier_px, outlier_px)[0]
            else:
                labels = None if ys is None else ys < LABEL_THRESHOLD
            pairs.append(
                EvalPair(
                    name=k,
                    x=x,
                    R=np.asarray(f["Rs"][k], dtype=np.float64).reshape(3, 3),
                    t=np.asarray(f["ts"][k], dtype=np.float64).reshape(3),
                    threshold=thr,
                    ratios=None if ratios is None else ratios.astype(np.float32),
                    mutual=None if mutual is None else mutual.astype(bool),
                    labels=labels,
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
                            ls.ys < LABEL_THRESHOLD, focal_known=intrinsics == "file"))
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


Filter = Callable[[np.ndarray, np.ndarray | None, np.ndarray | None], np.ndarray]


class _Run:
    """One pair under evaluation: the network runs at most once, timed (its logits serve every method and
    threshold)."""

    def __init__(self, pair: EvalPair, filt: Filter | None, pose_rule: str | None):
        self.pair, self.filt, self.pose_rule = pair, filt, pose_rule
        self.logits: np.ndarray | None = None
        self.filter_ms = 0.0

    def run_filter(self) -> np.ndarray:
        """The filter's logits (N,) with side information where the pair has it."""
        if self.logits is None:
            p = self.pair
            t0 = time.perf_counter()
            self.logits = np.asarray(self.filt(p.x, p.ratios, p.mutual), dtype=np.float32).reshape(len(p.x))
            self.filter_ms = 1e3 * (time.perf_counter() - t0)
        return self.logits


# A selection: the (N,) keep mask handed to the pose step, given the run and the logit threshold.
Selection = Callable[[_Run, float], np.ndarray]


def _all(run: _Run, threshold: float) -> np.ndarray:
    return np.ones(len(run.pair.x), dtype=bool)


def _ratio_mutual(max_ratio: float) -> Selection:
    def select(run: _Run, threshold: float) -> np.ndarray:
        return ratio_mutual_mask(run.pair.ratios, run.pair.mutual, max_ratio)

    return select


def _filter(run: _Run, threshold: float) -> np.ndarray:
    if len(run.pair.x) < MIN_CORRESPONDENCES:  # the fallback hands over everything: no need for the network
        return np.zeros(len(run.pair.x), dtype=bool)
    return run.run_filter() > threshold


SELECTIONS: dict[str, Selection] = {
    "all": _all,
    "ratio_mutual": _ratio_mutual(0.8),
    "ratio85_mutual": _ratio_mutual(0.85),
    "filter": _filter,
}

# A pose step: the pose from the run's pair and the selection's keep mask.
PoseStep = Callable[[_Run, np.ndarray], PoseResult]


def _estimator(method: str) -> PoseStep:
    """``method`` (a ``geometry`` estimator) on the selection, with the pipeline's fallback rule."""

    def step(run: _Run, keep: np.ndarray) -> PoseResult:
        return filter_then_pose(run.pair.x, keep, method=method, threshold=run.pair.threshold)

    return step


def _pick(run: _Run, keep: np.ndarray) -> PoseResult:
    p = run.pair
    return pose_after_filter(p.x, keep, p.ratios, p.mutual, rule="pick", method="poselib", threshold=p.threshold)


def _shipped(run: _Run, keep: np.ndarray) -> PoseResult:
    """What /pose answers: the model card's rule (``pose_rule``), the served estimator for the way K is known,
    on the float32 coordinates of a validated request (``service.schemas.MatchSet``)."""
    p = run.pair
    method = pose_method_for(DEFAULT_POSE_METHOD, p.focal_known)
    return pose_after_filter(p.x.astype(np.float32), keep, p.ratios, p.mutual, rule=run.pose_rule, method=method,
                             threshold=p.threshold, focal_known=p.focal_known)


@dataclass(frozen=True)
class Method:
    selection: str  # a key of SELECTIONS
    pose: PoseStep
    needs_side: bool = False  # skipped on data without ratios/mutual flags

    @property
    def needs_model(self) -> bool:
        return self.selection == "filter"


METHODS: dict[str, Method] = {
    # What /pose answers with these weights: their card's pose rule, at the run's logit threshold (the card's
    # unless --threshold, as for the service's own threshold setting).
    "shipped": Method("filter", _shipped),
    # The plain rule: poselib on the filter's kept set.
    "corrmamba_poselib": Method("filter", _estimator("poselib")),
    # The "pick" rule (``model.pipeline.pose_by_agreement``), whatever the card's rule.
    "corrmamba_pick_poselib": Method("filter", _pick, needs_side=True),
    # The paper's protocol: RANSAC after the filter.
    "corrmamba": Method("filter", _estimator("ransac")),
    "ransac": Method("all", _estimator("ransac")),
    "magsac": Method("all", _estimator("magsac")),
    "poselib": Method("all", _estimator("poselib")),
    "ratio_mutual_poselib": Method("ratio_mutual", _estimator("poselib"), needs_side=True),
    "ratio85_mutual_poselib": Method("ratio85_mutual", _estimator("poselib"), needs_side=True),
    "ratio_mutual_magsac": Method("ratio_mutual", _estimator("magsac"), needs_side=True),
    # Pose and one shared focal length, for correspondences normalized with a guessed K (--intrinsics pseudo).
    "ratio_mutual_poselib_focal": Method("ratio_mutual", _estimator("poselib_shared_focal"), needs_side=True),
}
# The classical pipelines; the best of them by AUC@10 is what every method is compared with.
CLASSICAL = ("ratio_mutual_poselib", "ratio85_mutual_poselib", "poselib", "ratio_mutual_magsac")


def parse_method(name: str) -> tuple[str, float | None]:
    """``corrmamba`` → ("corrmamba", None); ``corrmamba@0.5`` → ("corrmamba", 0.5): a filter method at its
    own logit threshold, so one run (one forward per pair) can sweep thresholds."""
    base, _, thr = name.partition("@")
    if base not in METHODS:
        raise ValueError(f"unknown methods [{name!r}]; choose from {','.join(METHODS)} (filter methods "
                         "also as NAME@THRESHOLD)")
    if not thr:
        return base, None
    if not METHODS[base].needs_model or base == "shipped":  # shipped runs /pose's threshold, no other
        raise ValueError(f"method {name!r}: only the filter methods other than shipped take a @threshold")
    try:
        return base, float(thr)
    except ValueError:
        raise ValueError(f"method {name!r}: threshold {thr!r} is not a number") from None


def _labelled(selected: np.ndarray, labels: np.ndarray | None) -> tuple[float | None, float | None]:
    return (None, None) if labels is None else precision_recall(selected, labels)


def evaluate_pairs(
    pairs: Sequence[EvalPair],
    methods: Sequence[str],
    filt: Filter | None = None,
    threshold: float = 0.0,
    progress: bool = True,
    calibration: list | None = None,
    pose_rule: str | None = None,
) -> dict[str, list[PairResult]]:
    """Runs every method (names as ``parse_method`` reads them) on every pair; returns each method's
    per-pair results, in pair order. ``filt(x, ratios, mutual) -> logits (N,)`` is the learned filter,
    needed by the filter methods, which keep logit > ``threshold`` (or the method's own @threshold).
    ``pose_rule``: the model card's (``Predictor.info.pose_rule``), needed by ``shipped``.
    ``calibration``: a list that receives (logits, labels) of each labelled pair the filter ran on (for
    ``calibration_summary``)."""
    from tqdm import tqdm

    parsed = {name: parse_method(name) for name in methods}
    if pose_rule is None and any(base == "shipped" for base, _ in parsed.values()):
        raise ValueError("method 'shipped' needs the model card's pose_rule")
    results: dict[str, list[PairResult]] = {m: [] for m in methods}
    for pair in tqdm(pairs, desc="evaluating", file=sys.stderr, disable=not progress):
        run = _Run(pair, filt, pose_rule)
        kept: dict[tuple[str, float], tuple[np.ndarray, float]] = {}  # selections the methods share
        for name in methods:
            base, own = parsed[name]
            method = METHODS[base]
            thr = (threshold if own is None else own) if method.needs_model else 0.0
            if (method.selection, thr) not in kept:
                t0 = time.perf_counter()
                keep = SELECTIONS[method.selection](run, thr)
                kept[method.selection, thr] = keep, 1e3 * (time.perf_counter() - t0)
            keep, ms = kept[method.selection, thr]
            if method.needs_model:
                ms = run.filter_ms  # the forward, counted for every method that uses it
            t0 = time.perf_counter()
            res = method.pose(run, keep)
            ms += 1e3 * (time.perf_counter() - t0)
            err = geometry.pose_error_deg(res.R, res.t, pair.R, pair.t)
            p, r = _labelled(res.inliers, pair.labels)
            sp, sr = _labelled(res.kept, pair.labels)
            results[name].append(PairResult(err, ms, p, r, sp, sr, int(res.kept.sum())))
        if calibration is not None and pair.labels is not None and run.logits is not None:
            calibration.append((run.logits, pair.labels))
    return results


def _mean_pct(values: list[float | None]) -> float | None:
    vals = [v for v in values if v is not None]
    return round(100.0 * float(np.mean(vals)), 3) if vals else None


def summarize(rows: Sequence[PairResult], selection: str = "all") -> dict:
    """The `corrmamba eval --json` record of one method (percent units) plus, for a method that selects
    (``selection`` other than "all"), what the selection handed to the estimator."""
    errors = [r.error for r in rows]
    out = {
        "auc": [round(100.0 * a, 3) for a in geometry.pose_auc(errors)],
        "map": [round(100.0 * a, 3) for a in geometry.pose_map(errors)],
        "precision": _mean_pct([r.precision for r in rows]),
        "recall": _mean_pct([r.recall for r in rows]),
        "median_ms": round(float(np.median([r.ms for r in rows])), 3) if rows else None,
    }
    if selection != "all":
        # What the selection (filter / prefilter) handed to the estimator, before its own inlier test.
        out["selection_precision"] = _mean_pct([r.sel_precision for r in rows])
        out["selection_recall"] = _mean_pct([r.sel_recall for r in rows])
        out["mean_selected"] = round(float(np.mean([r.kept for r in rows])), 1) if rows else None
    return out


# --------------------------------------------------------------------------- statistics


def bootstrap_indices(sizes: Sequence[int], resamples: int = RESAMPLES, seed: int = SEED) -> np.ndarray:
    """(resamples, Σ sizes) pair indices of a paired bootstrap: pairs drawn with replacement, each set of
    ``sizes`` (consecutive blocks of the pooled pairs) within itself, so a resample keeps every set's size."""
    rng = np.random.default_rng(seed)
    blocks, start = [], 0
    for n in sizes:
        blocks.append(start + rng.integers(0, n, size=(resamples, n)))
        start += n
    return np.concatenate(blocks, axis=1) if blocks else np.zeros((resamples, 0), dtype=np.int64)


def auc_difference(
    errors: Sequence[float],
    reference: Sequence[float],
    sizes: Sequence[int] | None = None,
    resamples: int = RESAMPLES,
    seed: int = SEED,
) -> dict:
    """AUC@5/10/20 of ``errors`` minus those of ``reference`` (pose errors of two methods on the same pairs),
    in percent, with the 95 % percentile interval of a paired bootstrap: both are scored on the same
    resampled pairs (``bootstrap_indices``; ``sizes``: the sets pooled, default one set)."""
    a, b = np.asarray(errors, dtype=np.float64), np.asarray(reference, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError(f"paired errors must be two equal 1-D arrays, got {a.shape} and {b.shape}")
    idx = bootstrap_indices([len(a)] if sizes is None else sizes, resamples, seed)
    if idx.shape[1] != len(a):
        raise ValueError(f"set sizes {list(sizes)} do not add up to {len(a)} pairs")
    diff = np.concatenate([100.0 * (geometry.pose_auc_rows(a[rows]) - geometry.pose_auc_rows(b[rows]))
                           for rows in np.array_split(idx, max(1, resamples // 250))])  # bounded memory
    lo, hi = np.percentile(diff, [2.5, 97.5], axis=0)
    delta = 100.0 * (np.asarray(geometry.pose_auc(a)) - np.asarray(geometry.pose_auc(b)))
    return {"delta": [round(float(d), 3) for d in delta],
            "ci95": [[round(float(lo_), 3), round(float(hi_), 3)] for lo_, hi_ in zip(lo, hi, strict=True)]}


def best_classical(summary: dict[str, dict]) -> str | None:
    """The classical pipeline (``CLASSICAL``) with the highest AUC@10 among those evaluated, or None."""
    rows = [m for m in CLASSICAL if m in summary]
    return max(rows, key=lambda m: summary[m]["auc"][1]) if rows else None


def report(results: dict[str, list[PairResult]], sizes: Sequence[int] | None = None,
           resamples: int = RESAMPLES) -> dict:
    """The `corrmamba eval --json` record of one set, or of several pooled (``sizes``: their pair counts,
    in the order their results are concatenated): each method's summary, the best classical and every other
    method's AUC difference against it (``auc_difference``; none when no classical method ran or
    ``resamples`` is 0)."""
    summary = {m: summarize(rows, METHODS[parse_method(m)[0]].selection) for m, rows in results.items()}
    best = best_classical(summary)
    doc = {"pairs": len(next(iter(results.values()))) if results else 0, "methods": summary,
           "best_classical": best, "bootstrap": None}
    if best is None or resamples <= 0:
        return doc
    errors = {m: [r.error for r in rows] for m, rows in results.items()}
    doc["bootstrap"] = {
        "against": best, "chosen_by": "AUC@10", "among": [m for m in CLASSICAL if m in summary],
        "resamples": resamples, "seed": SEED, "stratified_by_set": sizes is not None and len(sizes) > 1,
        "methods": {m: auc_difference(e, errors[best], sizes, resamples) for m, e in errors.items() if m != best},
    }
    return doc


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


# --------------------------------------------------------------------------- text


def format_table(doc: dict, title: str = "") -> str:
    """A ``report`` record as text: the metrics per method (* = the best classical), then each method's AUC
    difference against it with its bootstrap interval."""
    summary, best = doc["methods"], doc["best_classical"]
    w = max([24, *(len(n) + 2 for n in summary)])
    head = (
        f"{'method':<{w}}{'AUC@5':>8}{'@10':>8}{'@20':>8}{'mAP@5':>8}{'@10':>8}{'@20':>8}"
        f"{'prec':>8}{'rec':>8}{'ms':>9}"
    )
    lines = [f"{title or 'pose accuracy'} on {doc['pairs']} pairs (percent; ms = median per pair; "
             "* = best classical by AUC@10)", head, "-" * len(head)]

    def f(v, w=8):
        return f"{'-':>{w}}" if v is None else f"{v:>{w}.1f}"

    for name, s in summary.items():
        lines.append(
            f"{name + (' *' if name == best else ''):<{w}}" + "".join(f(v) for v in s["auc"])
            + "".join(f(v) for v in s["map"])
            + f(s["precision"]) + f(s["recall"]) + f(s["median_ms"], 9)
        )
    boot = doc.get("bootstrap")
    if boot:
        within = ", resampled within each set" if boot["stratified_by_set"] else ""
        lines += ["", f"AUC difference against {boot['against']} (best of {', '.join(boot['among'])} by AUC@10): "
                  f"percent, paired bootstrap 95 % interval, {boot['resamples']} resamples{within}",
                  f"{'method':<{w}}" + "".join(f"{h:>24}" for h in ("dAUC@5", "dAUC@10", "dAUC@20"))]
        for name, d in boot["methods"].items():
            cells = [f"{v:+.1f} [{lo:+.1f}, {hi:+.1f}]" for v, (lo, hi) in zip(d["delta"], d["ci95"], strict=True)]
            lines.append(f"{name:<{w}}" + "".join(f"{c:>24}" for c in cells))
    return "\n".join(lines)
