"""Training pieces shared by `corrmamba train` (``model/commands/train.py``) and its tests: the paper's
schedule scaled to a step budget, side-channel drop-out, data loading and validation."""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import ConcatDataset

from model.geometry import INLIER_PX, INLIER_THRESHOLD, OUTLIER_PX, pose_auc, pose_error_deg
from model.network import CorrMamba
from model.pipeline import filter_then_pose, precision_recall

# The paper: 500k steps, geometric loss from 20k; its share of the run is kept when a run is scaled down.
PAPER_STEPS, PAPER_GEO_AFTER = 500_000, 20_000


@dataclass(frozen=True)
class Plan:
    """The learning-rate plan of one run segment: linear warm-up from ``start`` over ``warmup`` steps to
    ``peak``, then cosine decay that reaches ``final`` exactly at the last step (``end`` - 1). A resumed
    run that changes the step budget (or starts from weights with a fresh optimizer) plans its own segment
    from where it is, so every run ends annealed whatever its length."""

    start: int
    end: int
    peak: float
    final: float = 1e-5
    warmup: int = 0

    def lr(self, step: int) -> float:
        if step < self.start + self.warmup:
            return self.peak * (step - self.start + 1) / (self.warmup + 1)
        span = max(self.end - 1 - self.start - self.warmup, 1)
        frac = min(max((step - self.start - self.warmup) / span, 0.0), 1.0)
        return self.final + 0.5 * (self.peak - self.final) * (1.0 + math.cos(math.pi * frac))

    def as_dict(self) -> dict:
        return asdict(self)


def geo_after_default(steps: int) -> int:
    """Steps before the geometric loss is switched on: the paper's share (4 %) of the run."""
    return int(PAPER_GEO_AFTER / PAPER_STEPS * steps)


def drop_side(side: torch.Tensor, p: float, gen: torch.Generator) -> torch.Tensor:
    """Withhold side information from random sets (values and available flag zeroed), so one model serves
    clients with and without ratio/mutual."""
    keep = (torch.rand(side.shape[0], generator=gen) >= p).to(side.dtype)
    return side * keep[:, None, None]


def make_optimizer(params, lr: float, fused: bool = True) -> torch.optim.Adam:
    """The trainer's Adam (``corrmamba train`` and ``corrmamba bench train`` alike). Fused: one kernel for all
    parameters, where the per-tensor loop costs ~16 ms a step (3.5M parameters in 352 tensors)."""
    return torch.optim.Adam(params, lr=lr, fused=fused)


def train_step(model: CorrMamba, opt: torch.optim.Optimizer, batch: dict, side: torch.Tensor, beta: float,
               bf16: bool, clip: float = 5.0) -> tuple[torch.Tensor, dict]:
    """One optimizer step: forward (bf16 autocast if asked), loss, backward, gradient clipping, Adam.
    A non-finite loss or a non-finite gradient norm skips the update (``parts["skipped"]`` = 1), so one
    degenerate set cannot poison the weights or Adam's moments. Returns the loss and its parts."""
    from model.fast import prepare_training
    from model.loss import corrmamba_loss

    prepare_training(model)  # the training kernels (once: a prepared model is kept as it is)
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        out = model(batch["x"], side, batch["mask"])
    loss, parts = corrmamba_loss(out, batch["labels"], batch["E"], batch["mask"], beta,
                                 label_mask=batch.get("label_mask"))
    opt.zero_grad(set_to_none=True)
    parts["skipped"] = 1.0
    if torch.isfinite(loss):
        loss.backward()
        norm = torch.nn.utils.clip_grad_norm_(model.parameters(), clip, foreach=True)
        if torch.isfinite(norm):
            opt.step()
            # Fused Adam writes the parameters without bumping their version counters, on which the fast
            # paths' caches key (model.fast.cache): a fast eval forward (validation) would read stale weights.
            torch.autograd.graph.increment_version([p for g in opt.param_groups for p in g["params"]])
            parts["skipped"] = 0.0
    return loss, parts


def datasets(paths: str, max_n: int, seed: int, augment: bool = True,
             label_threshold: float = INLIER_THRESHOLD, inlier_px: float = INLIER_PX,
             outlier_px: float = OUTLIER_PX) -> ConcatDataset:
    """Comma-separated OANet HDF5 files as one dataset (a file listed twice is sampled twice as often; each
    copy draws its own subsamples and augmentations). ``label_threshold``: the squared symmetric epipolar
    distance below which a training label is an inlier; files with pixel distances (posed photographs) use
    ``inlier_px`` / ``outlier_px`` instead, the band between left out of the classification loss."""
    from model.data.dataset import CorrespondenceDataset

    files = [s for s in paths.split(",") if s]
    return ConcatDataset([CorrespondenceDataset(f, max_n=max_n, side_channels=True, seed=seed, stream=k,
                                                augment=augment, label_threshold=label_threshold,
                                                inlier_px=inlier_px, outlier_px=outlier_px)
                          for k, f in enumerate(files)])


def set_epoch(ds: ConcatDataset, epoch: int) -> None:
    """New draws for a new pass (also after a resume, where the per-item draw counters restart at 0)."""
    for d in ds.datasets:
        d.set_epoch(epoch)


def lengths(ds: ConcatDataset, max_n: int) -> list[int]:
    """Set sizes after subsampling, for length bucketing."""
    return [min(n, max_n) for d in ds.datasets for n in d.lengths]


def validation_pairs(paths: str, max_pairs: int | None = None, max_n: int = 2000, inlier_px: float = INLIER_PX,
                     outlier_px: float = OUTLIER_PX) -> list:
    """The fixed validation set: every pair of the listed dumps (or the first ``max_pairs``, taken evenly
    over the sorted list), larger sets cut to ``max_n`` by a fixed subsample, each with the estimator
    threshold of the reports (1 px / mean focal when the dump has focal lengths); dumps with pixel distances
    are labelled by training's ``inlier_px`` / ``outlier_px``."""
    from model.evaluation import load_h5

    pairs = []
    for path in [s for s in paths.split(",") if s]:
        pairs += load_h5(path, inlier_px=inlier_px, outlier_px=outlier_px)
    if max_pairs is not None and max_pairs < len(pairs):
        pairs = [pairs[i] for i in np.linspace(0, len(pairs) - 1, max_pairs).round().astype(int)]
    out = []
    for k, p in enumerate(pairs):
        if len(p.x) > max_n:
            keep = np.sort(np.random.default_rng(k).choice(len(p.x), max_n, replace=False))
            p = replace(p, x=p.x[keep], ratios=None if p.ratios is None else p.ratios[keep],
                        mutual=None if p.mutual is None else p.mutual[keep],
                        labels=None if p.labels is None else p.labels[keep])
        out.append(p)
    return out


@torch.no_grad()
def validate(model: CorrMamba, pairs: list, bf16: bool, threshold: float = 0.0, method: str = "poselib",
             batch: int = 8) -> dict:
    """Pose AUC of ``model.pipeline.filter_then_pose`` (logit > ``threshold``, ``method`` at each pair's
    threshold: what `corrmamba eval`'s ``corrmamba_poselib`` reports) on the fixed ``pairs``, with side
    information, plus the mean per-pair precision/recall of the filter's selection (fractions)."""
    from model.data.dataset import collate_padded
    from model.fast import FastCorrMamba

    forward = FastCorrMamba(model)  # the plain network where no fast path applies (bf16 autocast)
    model.eval()
    errors, precisions, recalls = [], [], []
    order = sorted(range(len(pairs)), key=lambda i: len(pairs[i].x))  # similar N per batch: little padding
    for b in range(0, len(order), batch):
        chunk = [pairs[i] for i in order[b:b + batch]]
        items = []
        for p in chunk:
            side = np.zeros((len(p.x), 3), np.float32)
            if p.ratios is not None and p.mutual is not None:
                side[:, 0], side[:, 1], side[:, 2] = p.ratios, p.mutual, 1.0
            items.append({"x": torch.from_numpy(p.x.astype(np.float32)), "side": torch.from_numpy(side),
                          "labels": torch.zeros(len(p.x)), "ys": torch.zeros(len(p.x))})
        data = collate_padded(items)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            out = forward(data["x"], data["side"], data["mask"])
        logits = out["logits"][-1].float()
        for i, p in enumerate(chunk):
            scores = logits[i, :len(p.x)].numpy()
            if p.labels is not None:
                pr, rc = precision_recall(scores > threshold, p.labels)
                precisions.append(pr)
                recalls.append(rc)
            res = filter_then_pose(p.x, scores, threshold, method=method, threshold=p.threshold)
            errors.append(pose_error_deg(res.R, res.t, p.R, p.t))
    model.train()
    auc = pose_auc(errors)
    return {"val_auc5": 100 * auc[0], "val_auc10": 100 * auc[1], "val_auc20": 100 * auc[2],
            "val_precision": float(np.mean(precisions)) if precisions else 0.0,
            "val_recall": float(np.mean(recalls)) if recalls else 0.0, "val_pairs": len(errors)}


# Columns of a run's ``log.csv``: one row per logged step (loss, cls, geo empty on a validation row, the
# val_* columns empty on a training row).
LOG_COLUMNS = ("step", "loss", "cls", "geo", "lr", "steps_per_s", "wall_s", "val_auc5", "val_auc10", "val_auc20",
               "val_precision", "val_recall", "sets_seen", "skipped")


def log_row(**fields) -> list:
    """One ``log.csv`` row in ``LOG_COLUMNS`` order, from the fields it has (the others empty)."""
    unknown = set(fields) - set(LOG_COLUMNS)
    if unknown:
        raise ValueError(f"not log columns: {sorted(unknown)}")
    return [fields.get(c, "") for c in LOG_COLUMNS]


def read_log(path: str | Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def write_log(rows: Sequence[dict[str, str]], path: str | Path, columns: Sequence[str] | None = None) -> None:
    """``rows`` as one CSV, with ``columns`` (default: those of the first row)."""
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(columns or rows[0]), extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)


def truncate_log(path: str | Path, step: int) -> None:
    """Keeps the rows up to ``step``: a resumed run redoes the steps after its checkpoint, and the
    interrupted run's rows for them go, so that the log holds each step once."""
    rows = read_log(path)
    kept = [r for r in rows if int(r["step"]) <= step]
    if len(kept) < len(rows):
        write_log(kept, path, LOG_COLUMNS)


def read_logs(log_csvs: Sequence[str]) -> list[tuple[str, list[dict[str, str]]]]:
    """The rows of one training history kept in several run directories' ``log.csv``, oldest first: a run
    that continued from another's weights at step s replaces that one's rows from step s on (an abandoned
    continuation in the older directory drops out). Returns (file, rows) per segment, empty ones left out."""
    segments: list[tuple[str, list[dict[str, str]]]] = []
    for path in log_csvs:
        rows = read_log(path)
        if not rows:
            continue
        first = min(int(r["step"]) for r in rows)
        segments = [(f, kept) for f, old in segments if (kept := [r for r in old if int(r["step"]) < first])]
        segments.append((str(path), rows))
    return segments


def plot_log(log_csvs: str | Sequence[str], path: str, title: str = "") -> None:
    """The learning curve of a training history (``read_logs``: one or more ``log.csv``, each appended
    across resumes): training loss (mean of each logged window) and learning rate against the step,
    validation AUC@5/10/20 on a second panel, one marker per segment (their --val sets may differ)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    segments = read_logs([log_csvs] if isinstance(log_csvs, str) else log_csvs)
    rows = [r for _, seg in segments for r in seg]
    train = [(int(r["step"]), float(r["loss"]), float(r["lr"])) for r in rows if r["loss"]]
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10, 3.8), dpi=120)
    if train:
        s, loss, lr = map(np.asarray, zip(*train, strict=True))
        k = max(1, len(loss) // 40)  # a running mean over ~1/40 of the run: the curve, not the batch noise
        smooth = np.convolve(loss, np.ones(k) / k, mode="valid")
        ax.plot(s, loss, color="0.8", lw=0.6, label="loss")
        ax.plot(s[k - 1:], smooth, color="C0", label=f"loss, mean of {k}")
        ax2 = ax.twinx()
        ax2.plot(s, lr, color="C3", lw=1, label="learning rate")
        ax2.set_ylabel("learning rate", color="C3")
        ax.legend(fontsize=7, loc="upper right")
    for _, seg in segments[1:]:
        for a in (ax, bx):
            a.axvline(int(seg[0]["step"]), color="0.5", lw=0.8, ls=":")
    ax.set_xlabel("step")
    ax.set_ylabel("training loss")
    has_val = False
    for i, (name, seg) in enumerate(segments):
        val = [(int(r["step"]), float(r["val_auc5"]), float(r["val_auc10"]), float(r["val_auc20"]))
               for r in seg if r.get("val_auc10")]
        if not val:
            continue
        has_val = True
        s, a5, a10, a20 = map(np.asarray, zip(*val, strict=True))
        tag = f" ({Path(name).parent.name})" if len(segments) > 1 else ""
        for j, (a, metric) in enumerate(((a5, "AUC@5"), (a10, "AUC@10"), (a20, "AUC@20"))):
            bx.plot(s, a, marker="os^v"[i % 4], color=f"C{j}", ls="-" if i % 2 == 0 else "--",
                    label=metric + tag)
    if has_val:
        bx.legend(fontsize=7)
    bx.set_xlabel("step")
    bx.set_ylabel("validation pose AUC [%]")
    bx.grid(alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(prog="python -m model.training",
                                     description="plot a training history: one or more log.csv, oldest first")
    parser.add_argument("log_csv", nargs="+")
    parser.add_argument("png")
    parser.add_argument("--title", default="")
    parser.add_argument("--merged", default=None, help="also write the history's rows as one CSV")
    a = parser.parse_args()
    plot_log(a.log_csv, a.png, a.title)
    if a.merged:
        write_log([r for _, rows in read_logs(a.log_csv) for r in rows], a.merged)
