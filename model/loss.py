"""The paper's loss: Σ_l α·L_cls(logits_l, labels) + β·L_geo(Ê_l, E_gt) (docs/model.md)."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from model.geometry import normalize_essential, sampson_epipolar_distance


def classification_loss(logits: torch.Tensor, labels: torch.Tensor, mask: torch.Tensor | None,
                        label_mask: torch.Tensor | None = None) -> torch.Tensor:
    """Class-balanced BCE: per set, 0.5·mean over inliers + 0.5·mean over outliers (a class a set lacks
    gives its weight to the other). ``label_mask`` False: a real point whose label is uncertain (between
    the pixel thresholds of posed data), left out of both means as padding is."""
    m = torch.ones_like(labels) if mask is None else mask.to(labels.dtype)
    if label_mask is not None:
        m = m * label_mask.to(labels.dtype)
    bce = F.binary_cross_entropy_with_logits(logits.float(), labels, reduction="none") * m
    pos, neg = labels * m, (1.0 - labels) * m
    npos, nneg = pos.sum(1), neg.sum(1)
    lpos = (bce * pos).sum(1) / npos.clamp_min(1.0)
    lneg = (bce * neg).sum(1) / nneg.clamp_min(1.0)
    wpos = torch.where(npos > 0, torch.where(nneg > 0, 0.5, 1.0), 0.0)
    return (wpos * lpos + (1.0 - wpos) * lneg).mean()


def virtual_correspondences(E: torch.Tensor, grid: int = 20) -> torch.Tensor:
    """Correspondences (B, grid², 4) that satisfy x2ᵀ E x1 = 0 exactly: a grid in [−1, 1]² for image 1, each
    matched to the foot of the perpendicular from the same coordinates onto its epipolar line in image 2."""
    B = E.shape[0]
    g = torch.linspace(-1.0, 1.0, grid, dtype=E.dtype, device=E.device)
    yy, xx = torch.meshgrid(g, g, indexing="ij")
    p1 = torch.stack([xx.flatten(), yy.flatten(), torch.ones_like(xx.flatten())], -1).expand(B, -1, -1)
    line = p1 @ E.transpose(-1, -2)  # (B, G, 3): a x + b y + c = 0 in image 2
    a, b, c = line.unbind(-1)
    d = (a * p1[..., 0] + b * p1[..., 1] + c) / (a * a + b * b).clamp_min(1e-12)
    p2 = torch.stack([p1[..., 0] - a * d, p1[..., 1] - b * d], -1)
    return torch.cat([p1[..., :2], p2], -1)


def geometric_loss(E_hat: torch.Tensor, E_gt: torch.Tensor, virtual: torch.Tensor, clamp: float = 0.1):
    """Sampson distance of GT-consistent virtual points under Ê (OANet's protocol), clamped per point."""
    d = sampson_epipolar_distance(virtual.to(torch.float64), normalize_essential(E_hat.to(torch.float64)))
    return d.clamp(max=clamp).mean(1).to(torch.float32)


def _usable(E_hat: torch.Tensor) -> torch.Tensor:
    """(B,) True where Ê can enter the geometric loss: finite and not (numerically) zero."""
    E = E_hat.detach()
    return torch.isfinite(E).all(-1).all(-1) & (E.flatten(-2).abs().amax(-1) > 1e-20)


def corrmamba_loss(out: dict, labels: torch.Tensor, E_gt: torch.Tensor, mask: torch.Tensor | None,
                   beta: float, alpha: float = 1.0, label_mask: torch.Tensor | None = None
                   ) -> tuple[torch.Tensor, dict]:
    """Total loss over all layers and its parts (for logging). Unusable Ê (degenerate weighted eight-point
    solves) are skipped rather than poisoning the step: they are replaced by a constant before the loss is
    computed, so neither the value nor the gradient sees them (masking the output alone would still
    back-propagate NaN·0 = NaN through the loss). A non-finite gradient that still arises upstream (inside
    the network's solve) is caught by ``model.training.train_step``, which then skips the update.
    ``label_mask``: see ``classification_loss`` (the geometric loss does not use labels)."""
    cls = torch.stack([classification_loss(lg, labels, mask, label_mask) for lg in out["logits"]]).sum()
    total = alpha * cls
    geo = torch.zeros((), dtype=torch.float32)
    if beta > 0:
        virtual = virtual_correspondences(E_gt.to(torch.float64))
        terms = []
        for E in out["essentials"]:
            ok = _usable(E)
            safe = torch.where(ok[:, None, None], E, torch.eye(3, dtype=E.dtype, device=E.device).expand_as(E))
            per = geometric_loss(safe, E_gt, virtual)
            ok = ok & torch.isfinite(per.detach())
            terms.append(torch.where(ok, per, torch.zeros_like(per)))
        geo = torch.stack(terms).sum(0).mean()
        total = total + beta * geo
    return total, {"loss": float(total.detach()), "cls": float(cls.detach()), "geo": float(geo.detach())}
