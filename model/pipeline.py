"""The filter → pose rule: the one place that decides what the robust estimator sees.

Used by the service's /pose, ``corrmamba eval``, ``corrmamba match``, training validation and the service
benchmark, so all of them measure the same pipeline:

1. keep the correspondences the filter accepts (score > ``score_threshold``, among ``candidates``);
2. when fewer than ``MIN_CORRESPONDENCES`` are kept, the estimator sees all candidates instead
   (a filter that rejects nearly everything must not turn a solvable pair into a failure);
3. run the robust estimator (``model.geometry.estimate_relative_pose``) and map its inliers back onto
   all N input correspondences.

``pose_after_filter`` applies the model card's rule (``POSE_RULES``): that chain alone ("filter"), or, where
the client sent Lowe ratios and mutual flags and K is known, the better of two such poses per pair
("pick", ``pose_by_agreement``).

Precision and recall have one definition here too (``precision_recall``), and the estimators one list
(``POSE_METHODS``). The module works on numpy arrays and returns dataclasses; it imports neither the network
nor the service.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from model import geometry
from model.geometry import NORMALIZED_POSE_THRESHOLD, POSE_METHODS, UNKNOWN_FOCAL_METHODS, estimate_relative_pose
from model.matching import ratio_mutual_mask

__all__ = ["DEFAULT_POSE_METHOD", "MIN_CORRESPONDENCES", "POSE_METHODS", "POSE_RULES", "PoseResult",
           "agreeing_selection", "check_pose_rule", "filter_then_pose", "pose_after_filter", "pose_by_agreement",
           "pose_method_for", "precision_recall", "select_for_pose"]

# The eight-point minimum: fewer kept correspondences than this and the estimator sees all candidates.
# Also the smallest set a client may send (service request validation).
MIN_CORRESPONDENCES = geometry.EIGHT_POINT_MIN
# What runs after the filter (the model card's ``pose_rule``, chosen on the validation sets): "filter" = the
# estimator on the kept set; "pick" = ``pose_by_agreement`` with Lowe ratio + mutual NN as the second signal.
POSE_RULES = ("filter", "pick")
# /pose's estimator unless the request or the service settings name another.
DEFAULT_POSE_METHOD = "poselib"


def check_pose_rule(rule: str, what: str = "pose rule") -> str:
    """``rule`` if it is one of ``POSE_RULES``, else a ValueError naming ``what`` (a request, a card, a flag)."""
    if rule not in POSE_RULES:
        raise ValueError(f"{what} {rule!r} is unknown; expected one of {POSE_RULES}")
    return rule


@dataclass(frozen=True)
class PoseResult:
    """Outcome of ``filter_then_pose`` for one set of N correspondences."""

    R: np.ndarray | None  # (3, 3) camera 1 → camera 2; None when no pose was found
    t: np.ndarray | None  # (3,) unit translation
    E: np.ndarray | None  # (3, 3) essential matrix (None also for estimators that return none, e.g. poselib)
    inliers: np.ndarray  # (N,) bool: the estimator's inliers over all N (all False on failure)
    kept: np.ndarray  # (N,) bool: what the estimator was given (the filter's kept set, or the fallback)
    filtered: bool  # True: the estimator saw the filter's kept set; False: the fallback to all candidates
    method: str  # the estimator that ran
    reason: str | None = None  # why there is no pose; None on success
    # poselib_shared_focal only: the estimated focal length in units of the normalization's focal
    focal: float | None = None
    # pose_by_agreement only: the pose came from the kept set's part that ratio + mutual also pass
    agreeing: bool = False

    @property
    def ok(self) -> bool:
        return self.R is not None


def select_for_pose(keep: np.ndarray, candidates: np.ndarray | None = None) -> tuple[np.ndarray, bool]:
    """The fallback rule alone: (what the estimator sees as an (N,) bool mask, whether that is the kept
    set). The kept set when at least ``MIN_CORRESPONDENCES`` are kept, else all candidates."""
    keep = np.asarray(keep, dtype=bool).reshape(-1)
    pool = np.ones(len(keep), dtype=bool) if candidates is None else np.asarray(candidates, dtype=bool).reshape(-1)
    if len(pool) != len(keep):
        raise ValueError(f"{len(keep)} keep flags but {len(pool)} candidate flags")
    keep = keep & pool
    filtered = int(keep.sum()) >= MIN_CORRESPONDENCES
    return (keep if filtered else pool), filtered


def agreeing_selection(keep: np.ndarray, agree: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """What the filter keeps and a second signal (``agree``: ratio + mutual) also accepts, and the pool a
    fallback hands over instead when fewer than ``MIN_CORRESPONDENCES`` agree: the filter's own choice."""
    keep = np.asarray(keep, dtype=bool).reshape(-1)
    agree = np.asarray(agree, dtype=bool).reshape(-1)
    if len(agree) != len(keep):
        raise ValueError(f"{len(keep)} keep flags but {len(agree)} agreement flags")
    pool, _ = select_for_pose(keep)
    return keep & agree, pool


def filter_then_pose(
    x: np.ndarray,
    scores: np.ndarray,
    score_threshold: float = 0.0,
    method: str = "magsac",
    threshold: float = NORMALIZED_POSE_THRESHOLD,
    confidence: float = 0.99999,
    candidates: np.ndarray | None = None,
    progressive: bool = False,
) -> PoseResult:
    """Robust relative pose on the correspondences a filter keeps, with the one fallback rule.

    Args:
        x: (N, 4) correspondences (x1, y1, x2, y2) in normalized camera coordinates (K⁻¹·pixel).
        scores: (N,) filter scores, kept where ``scores > score_threshold``: logits with threshold 0 (the
            paper's), probabilities with 0.5, or a boolean keep mask (used as is; the threshold is ignored).
        score_threshold: see ``scores``.
        method: robust estimator, one of ``POSE_METHODS``.
        threshold: estimator inlier threshold in normalized units (pixels / mean focal).
        confidence: estimator success probability.
        candidates: optional (N,) bool mask of the correspondences the filter chose from (e.g. a
            ratio-test prefilter); only these can be kept, and the fallback hands over these, not all N.
        progressive: hand the estimator its correspondences best score first and let it sample them in
            that order (PROSAC; poselib only; needs numeric scores).

    Returns:
        A ``PoseResult``; on failure R, t and E are None, ``inliers`` is all False and ``reason`` says why.
    """
    x = np.asarray(x, dtype=np.float64).reshape(-1, 4)
    n = len(x)
    scores = np.asarray(scores).reshape(-1)
    if len(scores) != n:
        raise ValueError(f"{n} correspondences but {len(scores)} scores")
    kept, filtered = select_for_pose(scores if scores.dtype == bool else scores > score_threshold, candidates)
    idx = np.flatnonzero(kept)
    if progressive and scores.dtype != bool:
        idx = idx[np.argsort(-scores[idx], kind="stable")]
    est = estimate_relative_pose(x[idx], threshold, method=method, confidence=confidence, progressive=progressive)
    inliers = np.zeros(n, dtype=bool)
    if est is None:
        return PoseResult(None, None, None, inliers, kept, filtered, method,
                          f"{method} found no pose from {len(idx)} correspondences")
    inliers[idx[np.asarray(est.inliers, dtype=bool)]] = True
    return PoseResult(np.asarray(est.R, dtype=np.float64), np.asarray(est.t, dtype=np.float64).reshape(3),
                      None if est.E is None else np.asarray(est.E, dtype=np.float64), inliers, kept, filtered,
                      method, focal=est.focal)


def pose_by_agreement(
    x: np.ndarray,
    keep: np.ndarray,
    agree: np.ndarray,
    method: str = "poselib",
    threshold: float = NORMALIZED_POSE_THRESHOLD,
    confidence: float = 0.99999,
) -> PoseResult:
    """Two poses and the one that fits the surest correspondences better.

    One pose comes from the filter's kept set (``keep``), by ``filter_then_pose`` with its fallback rule; the
    other from its part that a second signal also accepts (``agree``: Lowe ratio + mutual NN), when at least
    ``MIN_CORRESPONDENCES`` agree (with fewer, the fallback would hand the estimator the first pose's input
    again, and the seeded estimators would return the same pose). The pose with the lower median Sampson
    error over keep ∧ agree wins; ties and a failed second pose go to the first. Indoors the agreeing part is
    cleaner; on easy pairs the whole kept set gives more support, and the median over the agreeing part
    tells the two cases apart per pair."""
    x = np.asarray(x, dtype=np.float64).reshape(-1, 4)
    both, _ = agreeing_selection(keep, agree)
    first = filter_then_pose(x, keep, method=method, threshold=threshold, confidence=confidence)
    if int(both.sum()) < MIN_CORRESPONDENCES:
        return first
    second = filter_then_pose(x, both, method=method, threshold=threshold, confidence=confidence)

    def fit(res: PoseResult) -> float:
        return float(np.median(geometry.sampson_distance_np(x[both], res.R, res.t))) if res.ok else np.inf

    return replace(second, agreeing=True) if fit(second) < fit(first) else first


def pose_after_filter(
    x: np.ndarray,
    keep: np.ndarray,
    ratios: np.ndarray | None = None,
    mutual: np.ndarray | None = None,
    rule: str = "filter",
    method: str = "poselib",
    threshold: float = NORMALIZED_POSE_THRESHOLD,
    confidence: float = 0.99999,
    focal_known: bool = True,
) -> PoseResult:
    """The pose for the filter's decisions ``keep`` under ``rule`` (one of ``POSE_RULES``).

    "pick" needs the ratio/mutual side information and known intrinsics: without the first there is no
    second signal, and with a guessed focal length (``focal_known`` False: pseudo-intrinsics from the image
    size; or an estimator that estimates it, ``geometry.UNKNOWN_FOCAL_METHODS``) the Sampson error that
    compares the two poses is in the wrong units. Either way it falls back to "filter"."""
    check_pose_rule(rule)
    calibrated = focal_known and method not in UNKNOWN_FOCAL_METHODS
    if rule == "pick" and ratios is not None and mutual is not None and calibrated:
        return pose_by_agreement(x, keep, ratio_mutual_mask(ratios, mutual), method=method, threshold=threshold,
                                 confidence=confidence)
    return filter_then_pose(x, keep, method=method, threshold=threshold, confidence=confidence)


def pose_method_for(method: str, focal_known: bool) -> str:
    """The estimator /pose runs for ``method``: with a guessed focal length (image sizes only:
    f = max(w, h) - 1, often 10-25 % off, which wrecks a calibrated pose) poselib estimates one shared focal
    length with the pose."""
    return "poselib_shared_focal" if method == "poselib" and not focal_known else method


def precision_recall(selected: np.ndarray, labels: np.ndarray) -> tuple[float, float]:
    """Precision and recall of one pair's selected set against its labels, as fractions in [0, 1].

    precision = |selected ∧ correct| / |selected|, recall = |selected ∧ correct| / |correct|; an empty
    denominator gives 0. Labels are "squared symmetric epipolar distance under the GT pose <
    ``geometry.INLIER_THRESHOLD``". Over several pairs the metric is the mean of the per-pair values
    (OANet's protocol), never pooled counts.
    """
    selected = np.asarray(selected, dtype=bool)
    labels = np.asarray(labels, dtype=bool)
    tp = float(np.sum(selected & labels))
    return tp / max(int(selected.sum()), 1), tp / max(int(labels.sum()), 1)
