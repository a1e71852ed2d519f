"""What the fast paths derive from the plain model's parameters (packed weights, batch-norm affines, the
scan's operands), cached on the plain modules themselves until a parameter changes, or for good once
``freeze`` marked the model (a ``Predictor``'s)."""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn as nn

from model.network import MambaBlock, MaskedBatchNorm


def freeze(model: nn.Module) -> nn.Module:
    """Marks every module's parameters and statistics as fixed for good (a ``Predictor``'s network): what is
    derived from them (packed weights, batch-norm affines) is built once and no longer re-checked against
    their versions on every call."""
    for mod in model.modules():
        d = mod.__dict__
        d["_frozen"] = True
        # Submodules, parameters and buffers as plain attributes: each ``self.l1`` or ``lin.bias`` then skips
        # ``Module.__getattr__`` (~550 lookups a forward). ``Module.__setattr__`` drops such a copy when the
        # name is assigned again; a frozen model's tensors are never replaced otherwise.
        for table in ("_modules", "_parameters", "_buffers"):
            d.update(d[table])
    return model


def frozen_hit(owner: nn.Module, slot: str):
    d = owner.__dict__
    if d.get("_frozen"):
        hit = d.get("_packed", {}).get(slot)
        if hit is not None:
            return hit[1]
    return None


def derived(owner: nn.Module, slot: str, sources: tuple[torch.Tensor, ...], make: Callable[[], object]):
    """``make()`` (a tensor derived from parameters: a packed or padded weight), cached on ``owner`` until
    one of ``sources`` changes (in-place updates bump a tensor's version, ``.to()`` replaces its storage), or
    for good once ``freeze`` marked the owner."""
    hit = frozen_hit(owner, slot)
    if hit is not None:
        return hit
    key = tuple((t.data_ptr(), t._version) for t in sources)
    cache = owner.__dict__.setdefault("_packed", {})
    hit = cache.get(slot)
    if hit is None or hit[0] != key:
        with torch.no_grad():
            hit = cache[slot] = (key, make())
    return hit[1]


def eval_affine(bn: MaskedBatchNorm) -> tuple[torch.Tensor, torch.Tensor]:
    """``bn.eval_affine()``, kept until a parameter or statistic changes (inference tensors, which have no
    version counter, and a wanted gradient compute it anew)."""
    tensors = (bn.weight, bn.bias, bn.running_mean, bn.running_var)
    if frozen_hit(bn, "affine") is None and (torch.is_grad_enabled() or any(t.is_inference() for t in tensors)):
        return bn.eval_affine()
    return derived(bn, "affine", tensors, lambda: tuple(t.contiguous() for t in bn.eval_affine()))


def state_matrix(mb: MambaBlock) -> torch.Tensor:
    """The Mamba block's A = −exp(A_log) (d_inner, d_state) fp32, kept."""
    if mb.A_log.is_inference():
        return -torch.exp(mb.A_log.float())
    return derived(mb, "A", (mb.A_log,), lambda: -torch.exp(mb.A_log.float()))


def delta_projection(mb: MambaBlock) -> torch.Tensor:
    """Δ's second projection (d_inner, dt_rank) for the scan: a view of a kept (dt_rank, d_inner) copy, the
    layout the kernel reads."""
    w = mb.dt_proj.weight
    if w.is_inference():
        return w
    return derived(mb, "dt_proj_t", (w,), lambda: w.t().contiguous()).t()
