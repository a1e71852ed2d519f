"""`corrmamba match IMG1 IMG2`: one image pair end to end (``match_pair``: SIFT + NN → CorrMamba → the
filter → pose rule of ``model.pipeline``), with the paper's qualitative figure (inlier lines green, outliers
red) and optionally its sequencing figure (the learned CSLB order of the first layer). ``--json`` prints the
/pose response fields (``probabilities``, ``inliers``, ``num_inliers``, ``essential_matrix``,
``model_version``, and ``pose``, ``pose_error`` as the service writes them: ``service.schemas``) plus the
pixel correspondences, intrinsics and timings.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from model import geometry
from model.pipeline import POSE_METHODS, PoseResult, pose_after_filter, precision_recall
from model.runtime import DTYPES

if TYPE_CHECKING:  # torch is imported only when the command runs
    from model.predictor import Predictor


@dataclass
class MatchResult:
    """``match_pair``'s output for one image pair of N putative matches."""

    pix: np.ndarray  # (N, 4) pixel correspondences
    x: np.ndarray  # (N, 4) normalized
    ratios: np.ndarray
    mutual: np.ndarray
    K1: np.ndarray
    K2: np.ndarray
    logits: np.ndarray
    probabilities: np.ndarray
    inliers: np.ndarray  # filter's decision, logit > threshold
    essential: np.ndarray  # the network's weighted 8-point E
    pose: PoseResult
    timing_ms: dict[str, float]


def match_pair(
    image1: np.ndarray,
    image2: np.ndarray,
    predictor: Predictor,
    K1: np.ndarray | None = None,
    K2: np.ndarray | None = None,
    method: str = "magsac",
    px_threshold: float = 1.0,
    max_keypoints: int = 2000,
    side_info: bool = True,
) -> MatchResult:
    """One image pair end to end: SIFT + NN, normalization (K or pseudo-intrinsics from the image size), the
    filter, then ``model.pipeline.pose_after_filter`` under the model card's rule at ``px_threshold`` / mean
    focal."""
    from model.matching import match_images
    from model.predictor import MatchInput

    focal_known = K1 is not None and K2 is not None
    K1 = geometry.pseudo_intrinsics(image1.shape[1], image1.shape[0]) if K1 is None else K1
    K2 = geometry.pseudo_intrinsics(image2.shape[1], image2.shape[0]) if K2 is None else K2
    t0 = time.perf_counter()
    m = match_images(image1, image2, max_keypoints)
    t1 = time.perf_counter()
    n = len(m)
    x = geometry.normalize_correspondences(m.matches, K1, K2) if n else np.zeros((0, 4))
    side = (m.ratios, m.mutual) if side_info else (None, None)  # for the filter and the pose rule alike
    if n == 0:
        logits, probs = np.zeros(0, np.float32), np.zeros(0, np.float32)
        inliers, essential = np.zeros(0, bool), np.zeros((3, 3))
    else:
        out = predictor.predict([MatchInput(x, *side)])[0]
        logits, probs, inliers, essential = out.logits, out.probabilities, out.inliers, out.essential
    t2 = time.perf_counter()
    pose = pose_after_filter(x, inliers, *side, rule=predictor.info.pose_rule, method=method,
                             threshold=px_threshold / geometry.mean_focal(K1, K2), focal_known=focal_known)
    t3 = time.perf_counter()
    timing = {"sift_ms": 1e3 * (t1 - t0), "filter_ms": 1e3 * (t2 - t1), "pose_ms": 1e3 * (t3 - t2)}
    return MatchResult(m.matches, x, m.ratios, m.mutual, K1, K2, logits, probs, inliers, essential, pose,
                       timing)


def parse_intrinsics(text: str) -> np.ndarray:
    """``fx,fy,cx,cy`` (or 9 row-major numbers) → validated 3×3 K."""
    try:
        vals = [float(v) for v in text.replace(" ", ",").split(",") if v]
    except ValueError:
        raise ValueError(f"intrinsics {text!r}: expected numbers fx,fy,cx,cy") from None
    if len(vals) == 4:
        K = geometry.intrinsics_matrix(*vals)
    elif len(vals) == 9:
        K = np.array(vals, dtype=np.float64).reshape(3, 3)
    else:
        raise ValueError(f"intrinsics {text!r}: expected fx,fy,cx,cy or 9 numbers, got {len(vals)}")
    return geometry.validate_intrinsics(K)


def response(res: MatchResult, model_version: str) -> dict:
    """The /pose response fields plus the matches in pixels, the intrinsics and timings."""
    from service.schemas import pose_document

    return {
        "probabilities": [round(float(p), 6) for p in res.probabilities],
        "inliers": [bool(v) for v in res.inliers],
        "num_inliers": int(res.inliers.sum()),
        "essential_matrix": np.asarray(res.essential, dtype=np.float64).tolist(),
        "model_version": model_version,
        **pose_document(res.pose, geometry.mean_focal(res.K1, res.K2)),
        "num_matches": len(res.pix),
        "correspondences": np.round(res.pix, 3).tolist(),
        "K1": res.K1.tolist(),
        "K2": res.K2.tolist(),
        "timing_ms": {k: round(v, 2) for k, v in res.timing_ms.items()},
    }


def gt_report(res: MatchResult, R_gt: np.ndarray, t_gt: np.ndarray) -> tuple[dict, np.ndarray]:
    """Pose error of the estimate and precision/recall (percent) of the filter's kept set against GT-pose
    labels (``geometry.INLIER_THRESHOLD``); returns the report and the (N,) labels."""
    d = geometry.symmetric_epipolar_distance_np(res.x, R_gt, t_gt) if len(res.x) else np.zeros(0)
    correct = d < geometry.INLIER_THRESHOLD
    precision, recall = precision_recall(res.inliers, correct)
    est = res.pose
    return {
        "rotation_error_deg": geometry.rotation_error_deg(est.R, R_gt) if est.ok else 180.0,
        "translation_error_deg": geometry.translation_error_deg(est.t, t_gt) if est.ok else 180.0,
        "pose_error_deg": geometry.pose_error_deg(est.R, est.t, R_gt, t_gt),
        "precision": 100.0 * precision,
        "recall": 100.0 * recall,
        "num_correct": int(correct.sum()),
    }, correct


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("image1", type=Path)
    parser.add_argument("image2", type=Path)
    parser.add_argument("--K1", default=None, help="fx,fy,cx,cy of image 1 (default: pseudo-intrinsics)")
    parser.add_argument("--K2", default=None, help="fx,fy,cx,cy of image 2 (default: --K1 if given, "
                        "else pseudo-intrinsics)")
    parser.add_argument("--gt", type=Path, default=None,
                        help="pairs-with-GT file listing this pair: its K (unless --K1) and GT pose; the "
                        "picture then shows the kept matches, green correct / red false, with the pose "
                        "error (the paper's figure)")
    parser.add_argument("--out", type=Path, default=None,
                        help="PNG: kept matches green, rejected red (with --gt: kept, by correctness)")
    parser.add_argument("--order-out", type=Path, default=None, help="PNG of the learned CSLB ordering")
    parser.add_argument("--order-path", type=int, default=200, help="polyline through the first N in order")
    parser.add_argument("--layout", default="auto", choices=("auto", "horizontal", "vertical"),
                        help="image placement (auto: stack images wider than twice their height)")
    parser.add_argument("--max-outliers", type=int, default=500, help="outlier lines drawn at most (-1: all)")
    parser.add_argument("--method", default="magsac", choices=POSE_METHODS)
    parser.add_argument("--px-threshold", type=float, default=1.0, help="estimator threshold in pixels")
    parser.add_argument("--weights", default=None, help="checkpoint (default: shipped weights)")
    parser.add_argument("--dtype", default="fp32", choices=DTYPES,
                        help="compute dtype (auto: bf16 on CPUs with AMX, else fp32)")
    parser.add_argument("--threads", type=int, default=2, help="torch threads (1 on a busy machine)")
    parser.add_argument("--threshold", type=float, default=None, help="logit threshold (default: model card)")
    parser.add_argument("--max-keypoints", type=int, default=2000)
    parser.add_argument("--coords-only", action="store_true", help="withhold the ratio/mutual side channels")
    parser.add_argument("--json", action="store_true", help="print one JSON document as the last line")


def main(args: argparse.Namespace) -> int:
    import torch

    from model.matching import read_image
    from model.pairs import find_pair
    from model.predictor import MatchInput, Predictor
    from model.viz import draw_matches, draw_order, write_image

    torch.set_num_threads(args.threads)
    gt = find_pair(args.gt, args.image1, args.image2) if args.gt is not None else None
    K1 = parse_intrinsics(args.K1) if args.K1 else (gt.K1 if gt is not None else None)
    K2 = parse_intrinsics(args.K2) if args.K2 else (K1 if args.K1 or gt is None else gt.K2)
    img1, img2 = read_image(args.image1), read_image(args.image2)
    pred = Predictor.load(weights=args.weights, dtype=args.dtype, threshold=args.threshold)
    res = match_pair(img1, img2, pred, K1, K2, args.method, args.px_threshold, args.max_keypoints,
                     side_info=not args.coords_only)
    report, correct = gt_report(res, gt.R, gt.t) if gt is not None else (None, None)
    vertical = {"auto": None, "horizontal": False, "vertical": True}[args.layout]
    if args.out is not None:
        max_out = None if args.max_outliers < 0 else args.max_outliers
        if report is None:
            picture = draw_matches(img1, img2, res.pix, res.inliers, max_out, vertical=vertical)
        else:
            kept = res.inliers
            text = (f"dR {report['rotation_error_deg']:.2f} deg, dt {report['translation_error_deg']:.2f} "
                    f"deg; kept {int(kept.sum())}/{len(kept)}, precision {report['precision']:.1f}%")
            picture = draw_matches(img1, img2, res.pix[kept], correct[kept], None, vertical=vertical,
                                   text=text)
        write_image(args.out, picture)
    if args.order_out is not None:
        if len(res.pix) == 0:
            raise ValueError("no matches: nothing to order")
        side = not args.coords_only
        order = pred.order(MatchInput(x=res.x, ratios=res.ratios if side else None,
                                      mutual=res.mutual if side else None))
        write_image(args.order_out, draw_order(img1, img2, res.pix, order, args.order_path, vertical))
    pose_txt = (f"pose inliers {int(res.pose.inliers.sum())}" if res.pose.ok
                else f"no pose: {res.pose.reason}")
    print(f"{len(res.pix)} matches, {int(res.inliers.sum())} kept by the filter "
          f"(model {pred.info.version}{'' if pred.info.trained else ', UNTRAINED'}), {pose_txt}",
          file=sys.stderr)
    if args.json:
        doc = response(res, pred.info.version)
        doc["out"] = None if args.out is None else str(args.out)
        doc["order_out"] = None if args.order_out is None else str(args.order_out)
        if report is not None:
            doc["gt"] = report
        print(json.dumps(doc))
    return 0
