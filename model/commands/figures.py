"""`corrmamba data figures`: report figures for the generated data (``docs/figures``).

- data_histograms.png: inlier-ratio, N and Lowe-ratio histograms of synth vs render vs the real image pairs
  (SIFT 2000 + NN on them, labelled with their GT pose);
- render_pair.png: one rendered pair side by side, GT inliers green, outliers red.
Prints a one-line JSON summary of the compared distributions last on stdout.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import h5py
import numpy as np

from model.geometry import INLIER_THRESHOLD


def h5_stats(path: str | Path, max_pairs: int = 3000) -> dict[str, np.ndarray]:
    """Per-pair inlier ratio and N, and per-match ratios split by label, of an OANet dump."""
    ir, ns, r_in, r_out = [], [], [], []
    with h5py.File(path, "r") as f:
        keys = sorted(f["ys"].keys(), key=int)[:max_pairs]
        for k in keys:
            ys = f["ys"][k][()].reshape(-1)
            inl = ys < INLIER_THRESHOLD
            ir.append(inl.mean() if len(ys) else 0.0)
            ns.append(len(ys))
            if "ratios" in f:
                r = f["ratios"][k][()].reshape(-1)
                r_in.append(r[inl])
                r_out.append(r[~inl])
    cat = lambda a: np.concatenate(a) if a else np.zeros(0)  # noqa: E731
    return {"inlier_ratio": np.array(ir), "n": np.array(ns), "ratio_in": cat(r_in), "ratio_out": cat(r_out)}


def real_stats(root: str | Path) -> dict[str, np.ndarray]:
    from model.data.realpairs import real_sets

    sets = [s for group in real_sets(root).values() for s in group]
    inl = [s.ys < INLIER_THRESHOLD for s in sets]
    return {
        "inlier_ratio": np.array([m.mean() if len(m) else 0.0 for m in inl]),
        "n": np.array([len(s.ys) for s in sets]),
        "ratio_in": np.concatenate([s.ratios[m] for s, m in zip(sets, inl, strict=True)]),
        "ratio_out": np.concatenate([s.ratios[~m] for s, m in zip(sets, inl, strict=True)]),
    }


def plot_histograms(stats: dict[str, dict[str, np.ndarray]], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colors = {"synth": "tab:blue", "render": "tab:orange", "real": "tab:green"}
    fig, ax = plt.subplots(1, 3, figsize=(15, 4.2))
    for name, s in stats.items():
        kw = dict(histtype="step", density=True, lw=2, color=colors.get(name))
        ax[0].hist(s["inlier_ratio"], bins=np.linspace(0, 1, 26), label=f"{name} ({len(s['n'])} pairs)", **kw)
        ax[1].hist(s["n"], bins=np.linspace(0, 2000, 26), label=name, **kw)
        if len(s["ratio_in"]):
            ax[2].hist(s["ratio_in"], bins=np.linspace(0, 1, 41), label=f"{name} inliers", **kw)
            ax[2].hist(s["ratio_out"], bins=np.linspace(0, 1, 41), label=f"{name} outliers", ls="--", **kw)
    ax[0].set(title="inlier ratio per pair (ys < 1e-4)", xlabel="inlier ratio", ylabel="density")
    ax[1].set(title="matches per pair (N)", xlabel="N", yscale="log")
    ax[2].set(title="Lowe ratio d1/d2 by label", xlabel="ratio")
    for a in ax:
        a.legend(fontsize=8)
        a.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def plot_render_pair(out: Path, seed: int = 40, split: str = "val") -> dict:
    """Renders one scene, takes its pair of views with the most same-surface matches, draws the matches."""
    import cv2

    from model.data.cameras import relative_pose
    from model.data.hdf5 import pair_rng
    from model.data.render import render_scene
    from model.geometry import normalize_correspondences, symmetric_epipolar_distance_np
    from model.matching import match_images

    best = None
    for s in range(seed, seed + 5):
        sc = render_scene(pair_rng(s, 0), split, 3)
        for i, j in ((0, 1), (0, 2), (1, 2)):
            v1, v2 = sc.views[i], sc.views[j]
            pm = match_images(v1.image, v2.image)
            R, t = relative_pose(v1.cam, v2.cam)
            x = normalize_correspondences(pm.matches, v1.cam.K, v2.cam.K)
            ys = symmetric_epipolar_distance_np(x, R, t)
            inl = ys < INLIER_THRESHOLD
            if 0.15 < inl.mean() < 0.45 and (best is None or inl.sum() > best[3].sum()):
                best = (v1, v2, pm, inl)
        if best is not None:
            break
    if best is None:
        raise RuntimeError("no rendered pair with 15–45 % inliers in 5 scenes")
    v1, v2, pm, inl = best
    a = cv2.cvtColor(v1.image, cv2.COLOR_GRAY2BGR)
    b = cv2.cvtColor(v2.image, cv2.COLOR_GRAY2BGR)
    h = max(a.shape[0], b.shape[0])
    canvas = np.zeros((h, a.shape[1] + b.shape[1], 3), np.uint8)
    canvas[: a.shape[0], : a.shape[1]] = a
    canvas[: b.shape[0], a.shape[1] :] = b
    # A random subset keeps the picture readable and its colour mix shows the true inlier ratio.
    drawn = np.random.default_rng(0).choice(len(pm), size=min(len(pm), 300), replace=False)
    for idx, color in ((drawn[~inl[drawn]], (40, 40, 230)), (drawn[inl[drawn]], (40, 200, 40))):
        for m in pm.matches[idx]:
            p = (int(round(m[0])), int(round(m[1])))
            q = (int(round(m[2])) + a.shape[1], int(round(m[3])))
            cv2.line(canvas, p, q, color, 1, cv2.LINE_AA)
            cv2.circle(canvas, p, 2, color, -1)
            cv2.circle(canvas, q, 2, color, -1)
    text = (f"render ({split}): N={len(pm)}, GT inliers {int(inl.sum())} (green), "
            f"outliers {int((~inl).sum())} (red); {len(drawn)} random matches drawn")
    cv2.rectangle(canvas, (0, 0), (min(canvas.shape[1], 15 * len(text)), 36), (0, 0, 0), -1)
    cv2.putText(canvas, text, (10, 25), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (255, 255, 255), 2, cv2.LINE_AA)
    cv2.imwrite(str(out), canvas)
    return {"n": len(pm), "inliers": int(inl.sum())}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="docs/figures", help="output folder")
    p.add_argument("--synth", default="data/train_synth.h5", help="a `corrmamba data synth` file")
    p.add_argument("--render", default="data/train_render_0.h5", help="a `corrmamba data render` file")
    p.add_argument("--real", default="../shared/data/realpairs", help="folder of <set>/pairs.txt")
    p.add_argument("--max-pairs", type=int, default=3000, help="pairs read per HDF5 file")


def main(args: argparse.Namespace) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stats: dict[str, dict[str, np.ndarray]] = {}
    for name, path in (("synth", args.synth), ("render", args.render)):
        if Path(path).exists():
            stats[name] = h5_stats(path, args.max_pairs)
        else:
            print(f"skipping {name}: {path} not found", file=sys.stderr)
    if Path(args.real).exists():
        print("matching the real pairs (SIFT + NN) ...", file=sys.stderr)
        stats["real"] = real_stats(args.real)
    plot_histograms(stats, out / "data_histograms.png")
    pair = plot_render_pair(out / "render_pair.png")
    med = lambda a: round(float(np.median(a)), 3) if len(a) else None  # noqa: E731
    summary = {
        name: {
            "pairs": int(len(s["n"])),
            "inlier_ratio_pct10_50_90": np.percentile(s["inlier_ratio"], [10, 50, 90]).round(3).tolist(),
            "n_median": float(np.median(s["n"])),
            "ratio_median_in_out": [med(s["ratio_in"]), med(s["ratio_out"])],
        }
        for name, s in stats.items()
    }
    summary["render_pair"] = pair
    print(json.dumps(summary, separators=(",", ":")))
    return 0

