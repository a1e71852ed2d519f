"""Training pieces shared by `corrmamba train` (``model/commands/train.py``) and its tests: the paper's
schedule scaled to a step budget, side-channel drop-out, data loading and validation."""

from __future__ import annotations

import math

import numpy as np
import torch
from torch.utils.data import ConcatDataset

from model.geometry import NORMALIZED_POSE_THRESHOLD, pose_auc, pose_error_deg
from model.network import CorrMamba
from model.pipeline import filter_then_pose, precision_recall

# The paper: 500k steps, constant lr for the first 80k, then ×0.999996 per step; geometric loss from 20k.
PAPER_STEPS, PAPER_DECAY_AFTER, PAPER_DECAY, PAPER_GEO_AFTER = 500_000, 80_000, 0.999996, 20_000


def schedule(steps: int, decay_after: int | None = None, decay: float | None = None,
             geo_after: int | None = None) -> tuple[int, float, int]:
    """(decay_after, per-step decay, geo_after) for a run of ``steps``: the paper's fractions of the run
    and its total decay (×0.186 over 420k steps) spread over the decaying steps, unless given."""
    if decay_after is None:
        decay_after = int(PAPER_DECAY_AFTER / PAPER_STEPS * steps)
    if decay is None:
        decay = math.exp(math.log(PAPER_DECAY) * (PAPER_STEPS - PAPER_DECAY_AFTER) / max(steps - decay_after, 1))
    if geo_after is None:
        geo_after = int(PAPER_GEO_AFTER / PAPER_STEPS * steps)
    return decay_after, decay, geo_after


def lr_at(step: int, base: float, decay_after: int, decay: float) -> float:
    return base if step < decay_after else base * decay ** (step - decay_after)


def drop_side(side: torch.Tensor, p: float, gen: torch.Generator) -> torch.Tensor:
    """Withhold side information from random sets (values and available flag zeroed), so one model serves
    clients with and without ratio/mutual."""
    keep = (torch.rand(side.shape[0], generator=gen) >= p).to(side.dtype)
    return side * keep[:, None, None]


def train_step(model: CorrMamba, opt: torch.optim.Optimizer, batch: dict, side: torch.Tensor, beta: float,
               bf16: bool, clip: float = 5.0) -> tuple[torch.Tensor, dict]:
    """One optimizer step: forward (bf16 autocast if asked), loss, backward, gradient clipping, Adam.
    A non-finite loss skips the update. Returns the loss and its parts."""
    from model.loss import corrmamba_loss

    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        out = model(batch["x"], side, batch["mask"])
    loss, parts = corrmamba_loss(out, batch["labels"], batch["E"], batch["mask"], beta)
    opt.zero_grad(set_to_none=True)
    if torch.isfinite(loss):
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), clip)
        opt.step()
    return loss, parts


def datasets(paths: str, max_n: int, seed: int) -> ConcatDataset:
    """Comma-separated OANet HDF5 files as one dataset (a file listed twice is sampled twice as often)."""
    from model.data.dataset import CorrespondenceDataset

    files = [s for s in paths.split(",") if s]
    return ConcatDataset([CorrespondenceDataset(f, max_n=max_n, side_channels=True, seed=seed) for f in files])


def lengths(ds: ConcatDataset, max_n: int) -> list[int]:
    """Set sizes after subsampling, for length bucketing."""
    return [min(n, max_n) for d in ds.datasets for n in d.lengths]


@torch.no_grad()
def validate(model: CorrMamba, loader, max_pairs: int, bf16: bool) -> dict:
    """Pose AUC of ``model.pipeline.filter_then_pose`` on logit > 0 with MAGSAC++ at the normalized
    threshold (the sets carry no focal length), plus the mean per-pair precision/recall of logit > 0
    (fractions)."""
    model.eval()
    errors, precisions, recalls = [], [], []
    for batch in loader:
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            out = model(batch["x"], batch["side"], batch["mask"])
        logits = out["logits"][-1].float()
        for i in range(len(logits)):
            n = int(batch["mask"][i].sum())
            x = batch["x"][i, :n].double().numpy()
            scores = logits[i, :n].numpy()
            p, r = precision_recall(scores > 0, batch["labels"][i, :n].numpy() > 0.5)
            precisions.append(p)
            recalls.append(r)
            res = filter_then_pose(x, scores, 0.0, method="magsac", threshold=NORMALIZED_POSE_THRESHOLD)
            errors.append(pose_error_deg(res.R, res.t, batch["R"][i].numpy(), batch["t"][i].numpy()))
            if len(errors) >= max_pairs:
                break
        if len(errors) >= max_pairs:
            break
    model.train()
    auc = pose_auc(errors)
    return {"val_auc5": 100 * auc[0], "val_auc10": 100 * auc[1], "val_auc20": 100 * auc[2],
            "val_precision": float(np.mean(precisions)) if precisions else 0.0,
            "val_recall": float(np.mean(recalls)) if recalls else 0.0, "val_pairs": len(errors)}
