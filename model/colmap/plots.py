"""The trajectory figure of ``corrmamba bench colmap --figure``."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from model.colmap.groundtruth import centers


def plot_trajectories(gt: dict[str, tuple[np.ndarray, np.ndarray]], aligned: dict[str, dict[str, np.ndarray]],
                      path: str | Path, title: str = "") -> None:
    """Left: top view of the GT camera centres and each method's Sim(3)-aligned centres, in the plane of the
    GT trajectory's two main directions (principal axes), a top view for driving and orbits alike. Right: each
    image's position error after the alignment, which a long straight drive would hide at equal scale."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(gt)
    c = centers(gt, names)
    mean = c.mean(0)
    _, _, vt = np.linalg.svd(c - mean, full_matrices=False)
    axes = vt[:2].T

    def proj(p: np.ndarray) -> np.ndarray:
        return (np.asarray(p).reshape(-1, 3) - mean) @ axes

    fig, (ax, ax_err) = plt.subplots(1, 2, figsize=(11, 4.5), gridspec_kw={"width_ratios": [1.3, 1]})
    g = proj(c)
    ax.plot(g[:, 0], g[:, 1], "k-o", ms=3, lw=1.5, label=f"ground truth ({len(names)})")
    styles = {"colmap": ("tab:blue", "s"), "corrmamba": ("tab:red", "^")}
    gt_index = {n: i for i, n in enumerate(names)}
    for method, pts in aligned.items():
        order = [n for n in names if n in pts]
        if not order:
            continue
        color, marker = styles.get(method, ("tab:green", "x"))
        q = proj(np.array([pts[n] for n in order]))
        ax.plot(q[:, 0], q[:, 1], "--", color=color, marker=marker, ms=4, lw=1, label=f"{method} ({len(order)})")
        err = np.linalg.norm(np.array([pts[n] for n in order]) - c[[gt_index[n] for n in order]], axis=1)
        ax_err.plot([gt_index[n] for n in order], err, "-", color=color, marker=marker, ms=3, lw=1,
                    label=f"{method}: RMSE {np.sqrt(np.mean(err ** 2)):.3g}")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("first principal axis (GT units)")
    ax.set_ylabel("second principal axis")
    ax.set_title(f"{title}: top view" if title else "top view")
    ax.legend(fontsize=8)
    ax_err.set_xlabel("image (GT order)")
    ax_err.set_ylabel("position error after Sim(3) (GT units)")
    ax_err.set_title("per-image position error")
    ax_err.legend(fontsize=8)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
