"""`corrmamba match IMG1 IMG2`: one image pair end to end (SIFT + NN → CorrMamba → robust pose), with the
paper's qualitative figure (inlier lines green, outliers red) and optionally its sequencing figure (the
learned CSLB order of the first layer). ``--json`` prints a document shaped like the /pose response
(design §4) plus the pixel correspondences and timings.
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
from model.matching import match_images

if TYPE_CHECKING:  # torch is imported only when a command runs
    from model.predictor import Predictor

MIN_POSE_POINTS = 5  # the five-point solver's minimum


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


def find_gt(pairs_file: str | Path, image1: Path, image2: Path):
    """The GT line of a pairs-with-GT file (design §5) for this image pair, matched by path relative to
    the file's folder or by file name. A line listed the other way round is inverted. Returns a GTPair
    oriented image1 → image2, or raises ValueError."""
    from model.pairs import GTPair, read_pairs

    root = Path(pairs_file).parent

    def same(name: str, img: Path) -> bool:
        return (root / name).resolve() == img.resolve() or Path(name).name == img.name

    for p in read_pairs(pairs_file):
        if same(p.name1, image1) and same(p.name2, image2):
            return p
        if same(p.name1, image2) and same(p.name2, image1):
            return GTPair(p.name2, p.name1, p.K2, p.K1, p.R.T, -p.R.T @ p.t)
    raise ValueError(f"{image1.name} / {image2.name} not listed in {pairs_file}")


def read_image(path: str | Path) -> np.ndarray:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise FileNotFoundError(f"cannot read image {path}")
    return img


@dataclass
class MatchResult:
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
    pose: geometry.PoseEstimate | None
    pose_error: str | None
    timing_ms: dict[str, float]
    correct: np.ndarray | None = None  # (N,) GT-pose labels, when a GT pose is known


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
    """SIFT + NN, normalization (K or pseudo-intrinsics from the image size), the filter, then the robust
    estimator on the filter's inliers."""
    from model.predictor import MatchInput

    K1 = geometry.pseudo_intrinsics(image1.shape[1], image1.shape[0]) if K1 is None else K1
    K2 = geometry.pseudo_intrinsics(image2.shape[1], image2.shape[0]) if K2 is None else K2
    t0 = time.perf_counter()
    m = match_images(image1, image2, max_keypoints)
    t1 = time.perf_counter()
    n = len(m)
    x = geometry.normalize_correspondences(m.matches, K1, K2) if n else np.zeros((0, 4))
    if n == 0:
        logits = np.zeros(0, np.float32)
        essential = np.zeros((3, 3))
    else:
        out = predictor.predict([MatchInput(x=x, ratios=m.ratios if side_info else None,
                                            mutual=m.mutual if side_info else None)])[0]
        logits, essential = out.logits, out.essential
    t2 = time.perf_counter()
    inliers = logits > predictor.threshold
    pose, reason = None, None
    idx = np.flatnonzero(inliers)
    if len(idx) < MIN_POSE_POINTS:
        reason = f"only {len(idx)} correspondences kept by the filter (need {MIN_POSE_POINTS})"
    else:
        est = geometry.estimate_relative_pose(x[idx], px_threshold / geometry.mean_focal(K1, K2), method)
        if est is None:
            reason = f"{method} found no pose on the {len(idx)} kept correspondences"
        else:
            full = np.zeros(n, dtype=bool)
            full[idx[est.inliers]] = True
            pose = geometry.PoseEstimate(R=est.R, t=est.t, inliers=full, E=est.E)
    t3 = time.perf_counter()
    timing = {"sift_ms": 1e3 * (t1 - t0), "filter_ms": 1e3 * (t2 - t1), "pose_ms": 1e3 * (t3 - t2)}
    probs = (1.0 / (1.0 + np.exp(-logits.astype(np.float64)))).astype(np.float32)
    return MatchResult(m.matches, x, m.ratios, m.mutual, K1, K2, logits, probs, inliers, essential, pose,
                       reason, timing)


def response(res: MatchResult, model_version: str) -> dict:
    """The /pose-shaped JSON document (design §4) plus the matches in pixels and timings."""
    doc = {
        "probabilities": [round(float(p), 6) for p in res.probabilities],
        "inliers": [bool(v) for v in res.inliers],
        "num_inliers": int(res.inliers.sum()),
        "essential_matrix": np.asarray(res.essential, dtype=np.float64).tolist(),
        "model_version": model_version,
        "pose": None,
        "num_matches": len(res.pix),
        "correspondences": np.round(res.pix, 3).tolist(),
        "K1": res.K1.tolist(),
        "K2": res.K2.tolist(),
        "timing_ms": {k: round(v, 2) for k, v in res.timing_ms.items()},
    }
    if res.pose is not None:
        doc["pose"] = {"R": res.pose.R.tolist(), "t": res.pose.t.reshape(3).tolist(),
                       "inliers": [bool(v) for v in res.pose.inliers],
                       "num_inliers": int(res.pose.inliers.sum())}
    else:
        doc["pose_error"] = res.pose_error
    return doc


def gt_report(res: MatchResult, R_gt: np.ndarray, t_gt: np.ndarray) -> dict:
    """Pose error of the estimate and precision/recall of the filter's kept set against GT-pose labels
    (squared symmetric epipolar distance < 1e-4, normalized coordinates); sets ``res.correct``."""
    d = geometry.symmetric_epipolar_distance_np(res.x, R_gt, t_gt) if len(res.x) else np.zeros(0)
    res.correct = d < geometry.INLIER_THRESHOLD
    tp = int(np.sum(res.correct & res.inliers))
    est = res.pose
    return {
        "rotation_error_deg": 180.0 if est is None else geometry.rotation_error_deg(est.R, R_gt),
        "translation_error_deg": 180.0 if est is None else geometry.translation_error_deg(est.t, t_gt),
        "pose_error_deg": geometry.pose_error_deg(None if est is None else est.R,
                                                  None if est is None else est.t, R_gt, t_gt),
        "precision": 100.0 * tp / max(int(res.inliers.sum()), 1),
        "recall": 100.0 * tp / max(int(res.correct.sum()), 1),
        "num_correct": int(res.correct.sum()),
    }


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
    parser.add_argument("--method", default="magsac", choices=geometry.POSE_METHODS)
    parser.add_argument("--px-threshold", type=float, default=1.0, help="estimator threshold in pixels")
    parser.add_argument("--weights", default=None, help="checkpoint (default: shipped weights)")
    parser.add_argument("--dtype", default="fp32", choices=("fp32", "bf16"))
    parser.add_argument("--threads", type=int, default=2, help="torch threads (1 on a busy machine)")
    parser.add_argument("--threshold", type=float, default=None, help="logit threshold (default: model card)")
    parser.add_argument("--max-keypoints", type=int, default=2000)
    parser.add_argument("--coords-only", action="store_true", help="withhold the ratio/mutual side channels")
    parser.add_argument("--json", action="store_true", help="print one JSON document as the last line")


def main(args: argparse.Namespace) -> int:
    import torch

    from model.predictor import MatchInput, Predictor
    from model.viz import draw_matches, draw_order, write_image

    torch.set_num_threads(args.threads)
    gt = find_gt(args.gt, args.image1, args.image2) if args.gt is not None else None
    K1 = parse_intrinsics(args.K1) if args.K1 else (gt.K1 if gt is not None else None)
    K2 = parse_intrinsics(args.K2) if args.K2 else (K1 if args.K1 or gt is None else gt.K2)
    img1, img2 = read_image(args.image1), read_image(args.image2)
    pred = Predictor.load(weights=args.weights, dtype=args.dtype, threshold=args.threshold)
    res = match_pair(img1, img2, pred, K1, K2, args.method, args.px_threshold, args.max_keypoints,
                     side_info=not args.coords_only)
    report = gt_report(res, gt.R, gt.t) if gt is not None else None
    vertical = {"auto": None, "horizontal": False, "vertical": True}[args.layout]
    if args.out is not None:
        max_out = None if args.max_outliers < 0 else args.max_outliers
        if report is None:
            picture = draw_matches(img1, img2, res.pix, res.inliers, max_out, vertical=vertical)
        else:
            kept = res.inliers
            text = (f"dR {report['rotation_error_deg']:.2f} deg, dt {report['translation_error_deg']:.2f} "
                    f"deg; kept {int(kept.sum())}/{len(kept)}, precision {report['precision']:.1f}%")
            picture = draw_matches(img1, img2, res.pix[kept], res.correct[kept], None, vertical=vertical,
                                   text=text)
        write_image(args.out, picture)
    if args.order_out is not None:
        if len(res.pix) == 0:
            raise ValueError("no matches: nothing to order")
        side = not args.coords_only
        order = pred.order(MatchInput(x=res.x, ratios=res.ratios if side else None,
                                      mutual=res.mutual if side else None))
        write_image(args.order_out, draw_order(img1, img2, res.pix, order, args.order_path, vertical))
    pose_txt = (f"pose inliers {int(res.pose.inliers.sum())}" if res.pose is not None
                else f"no pose: {res.pose_error}")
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
