"""Pictures: the paper's qualitative match figure, its sequencing (CSLB order) figure, pose-error curves.

Images are OpenCV BGR uint8 arrays; correspondences are (N, 4) pixel coordinates (x1, y1, x2, y2).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import cv2
import numpy as np

GREEN = (0, 200, 0)
RED = (0, 0, 255)


def _bgr(image: np.ndarray) -> np.ndarray:
    if image.ndim == 2:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    if image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    return image.copy()


def side_by_side(
    image1: np.ndarray, image2: np.ndarray, gap: int = 10, vertical: bool | None = None
) -> tuple[np.ndarray, tuple[int, int]]:
    """Both images on one white canvas; returns the canvas and image 2's (x, y) offset. ``vertical`` None
    stacks wide images (width > 2 × height, e.g. KITTI) top/bottom so the lines stay readable."""
    a, b = _bgr(image1), _bgr(image2)
    if vertical is None:
        vertical = a.shape[1] > 2 * a.shape[0]
    if vertical:
        canvas = np.full((a.shape[0] + gap + b.shape[0], max(a.shape[1], b.shape[1]), 3), 255, np.uint8)
        off = (0, a.shape[0] + gap)
    else:
        canvas = np.full((max(a.shape[0], b.shape[0]), a.shape[1] + gap + b.shape[1], 3), 255, np.uint8)
        off = (a.shape[1] + gap, 0)
    canvas[: a.shape[0], : a.shape[1]] = a
    canvas[off[1] : off[1] + b.shape[0], off[0] : off[0] + b.shape[1]] = b
    return canvas, off


def _pt(x: float, y: float, off: tuple[int, int] = (0, 0)) -> tuple[int, int]:
    # 4 fractional bits: cv2's sub-pixel drawing keeps short lines where keypoints put them.
    return int(round((x + off[0]) * 16)), int(round((y + off[1]) * 16))


def draw_matches(
    image1: np.ndarray,
    image2: np.ndarray,
    pix: np.ndarray,
    inliers: np.ndarray,
    max_outliers: int | None = 500,
    seed: int = 0,
    vertical: bool | None = None,
    text: str | None = None,
) -> np.ndarray:
    """Both images side by side (or stacked, see side_by_side): inlier lines green, outlier lines red
    (thin, translucent, drawn first so the inliers stay visible). With thousands of NN outliers the
    picture turns solid red, so at most ``max_outliers`` random ones are drawn (None = all). ``text``
    replaces the default "inliers k / N" caption (e.g. with the pose error, as in the paper)."""
    canvas, off = side_by_side(image1, image2, vertical=vertical)
    pix = np.asarray(pix, dtype=np.float64).reshape(-1, 4)
    inliers = np.asarray(inliers, dtype=bool).reshape(-1)
    if len(inliers) != len(pix):
        raise ValueError(f"{len(pix)} correspondences but {len(inliers)} inlier flags")
    out_idx = np.flatnonzero(~inliers)
    if max_outliers is not None and len(out_idx) > max_outliers:
        out_idx = np.sort(np.random.default_rng(seed).choice(out_idx, max_outliers, replace=False))
    layer = canvas.copy()
    for i in out_idx:
        x1, y1, x2, y2 = pix[i]
        cv2.line(layer, _pt(x1, y1), _pt(x2, y2, off), RED, 1, cv2.LINE_AA, shift=4)
    canvas = cv2.addWeighted(layer, 0.6, canvas, 0.4, 0.0)
    for i in np.flatnonzero(inliers):
        x1, y1, x2, y2 = pix[i]
        cv2.line(canvas, _pt(x1, y1), _pt(x2, y2, off), GREEN, 1, cv2.LINE_AA, shift=4)
        cv2.circle(canvas, _pt(x1, y1), 2 * 16, GREEN, -1, cv2.LINE_AA, shift=4)
        cv2.circle(canvas, _pt(x2, y2, off), 2 * 16, GREEN, -1, cv2.LINE_AA, shift=4)
    _label(canvas, text if text is not None else f"inliers {int(inliers.sum())} / {len(pix)}")
    return canvas


def _label(canvas: np.ndarray, text: str) -> None:
    """White text on a dark box in the top-left corner (readable on any photo)."""
    font, scale = cv2.FONT_HERSHEY_SIMPLEX, 0.5
    (w, h), base = cv2.getTextSize(text, font, scale, 1)
    cv2.rectangle(canvas, (0, 0), (w + 12, h + base + 10), (0, 0, 0), -1)
    cv2.putText(canvas, text, (6, h + 5), font, scale, (255, 255, 255), 1, cv2.LINE_AA)


def rank_colors(n: int) -> np.ndarray:
    """(n, 3) BGR colours from the turbo colormap, first rank (highest CSLB score) red → last rank blue,
    the paper's convention in its sequencing figure."""
    if n == 0:
        return np.zeros((0, 3), np.uint8)
    ramp = np.linspace(255, 0, n).astype(np.uint8).reshape(-1, 1)
    return cv2.applyColorMap(ramp, cv2.COLORMAP_TURBO).reshape(n, 3)


def draw_order(
    image1: np.ndarray,
    image2: np.ndarray,
    pix: np.ndarray,
    order: np.ndarray,
    n_path: int = 200,
    vertical: bool | None = None,
) -> np.ndarray:
    """The sequencing figure: every correspondence's keypoints coloured by its rank in the learned CSLB
    order (``order[r]`` = input index at sequence position r), and a polyline through the first
    ``n_path`` positions in each image, so one sees which matches the scan visits first."""
    canvas, off = side_by_side(image1, image2, vertical=vertical)
    pix = np.asarray(pix, dtype=np.float64).reshape(-1, 4)
    order = np.asarray(order, dtype=np.int64).reshape(-1)
    if len(order) != len(pix) or (len(order) and not np.array_equal(np.sort(order), np.arange(len(pix)))):
        raise ValueError("order must be a permutation of the correspondence indices")
    colors = rank_colors(len(order))
    # Late ranks first so the early (path) ones end up on top.
    for r in range(len(order) - 1, -1, -1):
        x1, y1, x2, y2 = pix[order[r]]
        c = tuple(int(v) for v in colors[r])
        cv2.circle(canvas, _pt(x1, y1), 3 * 16, c, -1, cv2.LINE_AA, shift=4)
        cv2.circle(canvas, _pt(x2, y2, off), 3 * 16, c, -1, cv2.LINE_AA, shift=4)
    head = order[: min(n_path, len(order))]
    for r in range(len(head) - 1):
        a, b = pix[head[r]], pix[head[r + 1]]
        c = tuple(int(v) for v in colors[r])
        cv2.line(canvas, _pt(a[0], a[1]), _pt(b[0], b[1]), c, 1, cv2.LINE_AA, shift=4)
        cv2.line(canvas, _pt(a[2], a[3], off), _pt(b[2], b[3], off), c, 1, cv2.LINE_AA, shift=4)
    _label(canvas, f"CSLB order: red = first (high score), blue = last; path through first {len(head)}")
    return canvas


def write_image(path: str | Path, image: np.ndarray) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), image):
        raise OSError(f"could not write image {path} (unknown extension or unwritable folder)")


def plot_error_curves(
    errors: Mapping[str, Sequence[float]], path: str | Path, max_deg: float = 20.0, title: str = ""
) -> None:
    """Cumulative pose-error curves (percent of pairs with error ≤ x), one per method, up to ``max_deg``."""
    import matplotlib

    matplotlib.use("Agg")  # headless: no display on the service machines
    import matplotlib.pyplot as plt

    from model.geometry import pose_auc

    fig, ax = plt.subplots(figsize=(8.6, 4.4), dpi=120)
    for name, errs in errors.items():
        e = np.sort(np.asarray(errs, dtype=np.float64))
        if len(e) == 0:
            continue
        k = int(np.searchsorted(e, max_deg, side="right"))
        frac = np.arange(1, k + 1) / len(e)
        xs = np.concatenate([[0.0], e[:k], [max_deg]])
        ys = np.concatenate([[0.0], frac, [frac[-1] if k else 0.0]]) * 100.0
        auc = 100.0 * pose_auc(e, (max_deg,))[0]
        ax.step(xs, ys, where="post", label=f"{name} (AUC@{max_deg:g} {auc:.1f})")
    ax.set_xlim(0, max_deg)
    ax.set_ylim(0, 100)
    ax.set_xlabel("pose error max(ΔR, Δt) [deg]")
    ax.set_ylabel("pairs with error ≤ x [%]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0)  # off the curves
    if title:
        ax.set_title(title)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
