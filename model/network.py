"""CorrMamba: Mamba-based two-view correspondence filter (ICCV 2025), as we read the paper (docs/model.md).

This file is the network and only the network, in plain PyTorch: the reference every faster path is
tested against, and what training differentiates. The fast paths (the extension's fused kernels, packed
GEMM weights, the native forward) live in ``model.fast``, which reads these modules and their weights;
nothing here imports from it.

Layout: every tensor is (B, N, C) channel-last and every point-wise layer is ``F.linear``. ``mask`` (B, N)
marks valid correspondences of a padded batch (``m`` (B, N, 1) float, ``lengths`` (B,) its counts; valid
points come first); every reduction (sort, kNN, norms, pooling, softmaxes) honours it, so that a set
padded into a batch gives the same outputs as the set alone.

One layer (L = 4):
  CSLB   learned scorer → order I (Gumbel soft values + straight-through R while training)
  LGPL   kNN graph on spatial adjacency, grouped edges [f ‖ f − f_j], group-wise graph conv, IN→BN→ReLU
  CAMF   Mamba block (causal depthwise conv + selective scan) + context norm + channel attention
  reorder back with I⁻¹ → PointCN → order-aware block (DiffPool → OAFilter → DiffUnpool) → PointCN
  → inlier predictor → weighted eight-point Ê_l; its epipolar residual and weights feed the next layer.

Deviations from the paper (its supplementary is not public): the scorer, the residual connections around
the CSLB/LGPL/CAMF path and the order-aware block, the two PointCN blocks before and after the order-aware
block and the log-scaled residual fed forward are our choices, documented in docs/model.md and the model
card.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from model.geometry import symmetric_epipolar_distance, weighted_eight_point
from model.knn import spatial_knn
from model.scan import selective_scan_channels_last

# The forward's stages in order (what ``corrmamba bench model --profile`` times).
STAGES = ("knn", "cslb", "lgpl", "camf", "pointcn", "order_aware", "eight_point")


@dataclass
class CorrMambaConfig:
    width: int = 128
    layers: int = 4
    side_channels: int = 3  # [ratio, mutual, available]; 0 = coordinates only
    knn: int = 9  # neighbours in the LGPL graph (self included)
    groups: int = 3  # neighbour groups (k / g each)
    clusters: int = 500  # order-aware block (OANet's value; also brings the size near the paper's 3.646 M)
    d_state: int = 16
    expand: int = 2
    d_conv: int = 4
    tau: float = 1.0  # Gumbel-softmax temperature
    pointcn_blocks: int = 2  # PointCN blocks before the order-aware block and before the predictor
    attention_reduction: int = 4

    @property
    def dt_rank(self) -> int:
        return math.ceil(self.width / 16)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> CorrMambaConfig:
        return cls(**{k: v for k, v in d.items() if k in cls.__dataclass_fields__})


# --------------------------------------------------------------------------- building blocks


def take_rows(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``x[b, idx[b, i]]`` for x (B, N, ...) and idx (B, M) → (B, M, ...): one index per row (index_select),
    where ``torch.gather`` with an expanded index would read an int64 per element."""
    B, N = x.shape[:2]
    flat = idx if B == 1 else idx + torch.arange(0, B * N, N, device=idx.device)[:, None]
    return x.reshape(B * N, *x.shape[2:]).index_select(0, flat.reshape(-1)).view(B, idx.shape[1], *x.shape[2:])


def inverse_permutation(order: torch.Tensor) -> torch.Tensor:
    """inv (B, N) with inv[b, order[b, i]] = i: a scatter, O(N), instead of a second sort."""
    ar = torch.arange(order.shape[1], device=order.device).expand_as(order)
    return torch.empty_like(order).scatter_(1, order, ar)


def sequence_graph(order: torch.Tensor, nbr: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The kNN graph in sequence positions after CSLB's ``order`` (B, N): (inv, nbr_seq) with inv the inverse
    permutation and nbr_seq[b, p] = inv[b, nbr[b, order[b, p]]] (B, N, k)."""
    inv = inverse_permutation(order)
    seq = take_rows(nbr, order)
    return inv, torch.gather(inv, 1, seq.reshape(order.shape[0], -1)).view_as(seq)


class Linear(nn.Linear):
    """``nn.Linear`` that runs in its weights' dtype whatever the input's (``set_compute_dtype``);
    ``residual``: returns residual + linear(x)."""

    def forward(self, x: torch.Tensor, residual: torch.Tensor | None = None) -> torch.Tensor:
        y = F.linear(x.to(self.weight.dtype), self.weight, self.bias)
        return y if residual is None else residual + y


def masked_moments(x: torch.Tensor, m: torch.Tensor | None, dims: tuple[int, ...]):
    """fp32 mean and variance (B, 1, C) over ``dims`` from E[x] and E[x²] (one pass). Masked per-set moments
    over N are GEMVs (mᵀx, mᵀx²): one read of x, no masked temporaries."""
    x = x.float()
    if m is None:
        mean = x.mean(dims, keepdim=True)
        var = (x * x).mean(dims, keepdim=True) - mean * mean
        return mean, var.clamp_min(0.0)
    with torch.autocast("cpu", enabled=False):
        mt = m.float().transpose(1, 2)  # (B, 1, N)
        cnt = mt.sum(-1, keepdim=True).clamp_min(1.0)  # (B, 1, 1)
        s1, s2 = torch.bmm(mt, x), torch.bmm(mt, x * x)  # (B, 1, C)
        if dims == (1,):
            mean, ex2 = s1 / cnt, s2 / cnt
        else:  # over batch and points
            tot = cnt.sum()
            mean, ex2 = s1.sum(0, keepdim=True) / tot, s2.sum(0, keepdim=True) / tot
    return mean, (ex2 - mean * mean).clamp_min(0.0)


CN_EPS = 1e-3


def context_norm(x: torch.Tensor, m: torch.Tensor | None, eps: float = CN_EPS) -> torch.Tensor:
    """Context normalization (PointCN): per set and channel over the N points, no affine."""
    x = x.float()
    mean, var = masked_moments(x, m, (1,))
    return (x - mean) * torch.rsqrt(var + eps)


def masked_mean(x: torch.Tensor, m: torch.Tensor | None) -> torch.Tensor:
    """(B, N, C) → (B, 1, C) mean over each set's valid points."""
    if m is None:
        return x.mean(1, keepdim=True)
    return (x * m).sum(1, keepdim=True) / m.sum(1, keepdim=True).clamp_min(1.0)


class MaskedBatchNorm(nn.BatchNorm1d):
    """BatchNorm over all valid points of the batch for (B, N, C) inputs; eval mode is a per-channel affine."""

    def update_running(self, mean: torch.Tensor, var: torch.Tensor, n: float) -> None:
        with torch.no_grad():
            mom = self.momentum
            self.running_mean.mul_(1 - mom).add_(mom * mean.flatten())
            self.running_var.mul_(1 - mom).add_(mom * (var * (n / max(n - 1.0, 1.0))).flatten())
            self.num_batches_tracked += 1

    def eval_affine(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-channel (scale, shift) (C,) of eval mode."""
        scale = self.weight * torch.rsqrt(self.running_var + self.eps)
        return scale, self.bias - self.running_mean * scale

    def forward(self, x: torch.Tensor, m: torch.Tensor | None = None) -> torch.Tensor:
        x = x.float()
        if self.training:
            mean, var = masked_moments(x, m, (0, 1))
            n = float(m.sum()) if m is not None else float(x.shape[0] * x.shape[1])
            self.update_running(mean, var, n)
            scale = self.weight * torch.rsqrt(var + self.eps)
            return (x - mean) * scale + self.bias
        scale, shift = self.eval_affine()
        return x * scale + shift


class NormAct(nn.Module):
    """ReLU(BN(CN(x))): the context-norm unit of the OANet family, (B, N, C) → (B, N, C) fp32.

    With context norm, BN's statistics follow from CN's without another pass: every set has zero mean
    after CN, so the batch mean is 0 and the batch variance is the count-weighted mean of v/(v + ε) over
    sets (v the per-set variance). CN and BN then fold into one per-set affine + ReLU (exact, not an
    approximation), in training and inference alike.
    """

    def __init__(self, c: int):
        super().__init__()
        self.bn = MaskedBatchNorm(c, eps=1e-5)

    def forward(self, x: torch.Tensor, m: torch.Tensor | None) -> torch.Tensor:
        x = x.float()
        mean, var = masked_moments(x, m, (1,))  # (B, 1, C)
        inv = torch.rsqrt(var + CN_EPS)
        if self.training:
            cnt = (m.sum(1, keepdim=True) if m is not None else x.new_full((x.shape[0], 1, 1), x.shape[1]))
            cnt = cnt.float()
            var_bn = (var * inv * inv * cnt).sum(0, keepdim=True) / cnt.sum()  # (1, 1, C)
            self.bn.update_running(torch.zeros_like(var_bn), var_bn, float(cnt.sum()))
            bn_scale, bn_shift = self.bn.weight * torch.rsqrt(var_bn + self.bn.eps), self.bn.bias
        else:
            bn_scale, bn_shift = self.bn.eval_affine()
        a = inv * bn_scale
        return torch.relu(torch.addcmul(bn_shift - mean * a, x, a))


class PointCN(nn.Module):
    """Residual PointCN block: 2 × (CN → BN → ReLU → Linear) + identity."""

    def __init__(self, c: int):
        super().__init__()
        self.n1, self.n2 = NormAct(c), NormAct(c)
        self.l1, self.l2 = Linear(c, c), Linear(c, c)

    def forward(self, x: torch.Tensor, m: torch.Tensor | None) -> torch.Tensor:
        h = self.l1(self.n1(x, m))
        return self.l2(self.n2(h, m), residual=x)


# --------------------------------------------------------------------------- CSLB


class CSLB(nn.Module):
    """Causal Sequence Learning Block: learned scores → sequence order.

    Training: y = softmax((g + log s)/τ) over the valid points with Gumbel noise g; Y = y[I];
    R = 1 − detach(Y) + Y (value 1, gradient of Y), F' = F[I]·R. Inference: no noise, R ≡ 1.
    """

    def __init__(self, c: int, tau: float):
        super().__init__()
        self.tau = tau
        self.l1 = Linear(c, c)
        self.norm = NormAct(c)
        self.l2 = Linear(c, 1)

    def forward(self, f: torch.Tensor, m: torch.Tensor | None, order: torch.Tensor | None = None):
        """f (B, N, C) → (F' (B, N, C) in sequence order, order I (B, N), scores s (B, N)); ``order``: a
        replayed I (``DecisionTrace``)."""
        s = self.l2(self.norm(self.l1(f), m))
        s = torch.sigmoid(s.float())[..., 0]  # (B, N) in (0, 1)
        if order is None:
            key = s if m is None else torch.where(m[..., 0] > 0, s, torch.full_like(s, -1.0))
            # Stable sort: equal scores (identical inputs) keep input order, so eval is deterministic.
            order = torch.sort(key, dim=1, descending=True, stable=True).indices  # (B, N)
        f_sorted = take_rows(f, order)
        if self.training:
            logit = torch.log(s.clamp_min(1e-12))
            u = torch.rand_like(logit).clamp(1e-10, 1.0 - 1e-7)
            z = (logit - torch.log(-torch.log(u))) / self.tau
            if m is not None:
                z = z.masked_fill(m[..., 0] <= 0, float("-inf"))
            y = torch.softmax(z, dim=1)
            Y = torch.gather(y, 1, order)
            R = 1.0 - Y.detach() + Y
            f_sorted = f_sorted * R[..., None].to(f_sorted.dtype)
        return f_sorted, order, s


# --------------------------------------------------------------------------- LGPL


class LGPL(nn.Module):
    """Local Graph Pattern Learning with group-wise graph convolution.

    The k neighbours of each anchor are sorted by feature distance to the anchor and split into g groups
    of k/g. The 1×(k/g) convolution over edges e_ij = [f_i ‖ f_i − f_ij] is computed in factored form:
    W_a f_i + W_b (f_i − f_j) = (W_a + W_b) f_i − W_b f_j, so the 2C-wide edge tensor is never built.
    Then ReLU, the 1×g convolution, and IN → BN → ReLU.
    """

    def __init__(self, c: int, k: int, groups: int):
        super().__init__()
        assert k % groups == 0, "knn must be a multiple of groups"
        self.k, self.g, self.p = k, groups, k // groups
        # conv1: per position p in a group, weights on [f_i, f_i - f_j] (2C → C).
        self.w_anchor = nn.Parameter(torch.empty(self.p, c, c))
        self.w_diff = nn.Parameter(torch.empty(self.p, c, c))
        self.b1 = nn.Parameter(torch.zeros(c))
        self.conv2 = Linear(groups * c, c)  # 1×g convolution
        self.norm = NormAct(c)
        bound = 1.0 / math.sqrt(2 * c * self.p)
        nn.init.uniform_(self.w_anchor, -bound, bound)
        nn.init.uniform_(self.w_diff, -bound, bound)

    def group(self, f: torch.Tensor, nbr: torch.Tensor) -> torch.Tensor:
        """(B, N, g, k/g) neighbour indices: the k neighbours nbr (B, N, k) sorted by feature distance."""
        B, N, C = f.shape
        with torch.no_grad():  # grouping by feature similarity is a discrete choice: no gradient
            fn = take_rows(f, nbr.reshape(B, N * self.k)).view(B, N, self.k, C)
            dist = (fn.float() - f[:, :, None].float()).pow(2).sum(-1)  # (B, N, k)
            rank = torch.sort(dist, dim=-1, stable=True).indices
            return torch.gather(nbr, 2, rank).view(B, N, self.g, self.p)

    def anchor_weight(self) -> torch.Tensor:
        return (self.w_anchor + self.w_diff).sum(0)  # Σ_p (W_a,p + W_b,p)

    def edges(self, anchor: torch.Tensor, f: torch.Tensor, grouped: torch.Tensor) -> torch.Tensor:
        """ReLU(anchor_i − Σ_p W_b,p f_j(p)) over each group's neighbours: (B, N, g·C)."""
        B, N, C = anchor.shape
        out = anchor[:, :, None, :].expand(B, N, self.g, C)
        for p in range(self.p):
            q = F.linear(f, self.w_diff[p])  # W_b,p f_j for every j
            out = out - take_rows(q, grouped[..., p].reshape(B, N * self.g)).view(B, N, self.g, C)
        return F.relu(out).reshape(B, N, self.g * C)

    def forward(self, f: torch.Tensor, grouped: torch.Tensor, m: torch.Tensor | None) -> torch.Tensor:
        fw = f.to(self.w_diff.dtype)
        anchor = F.linear(fw, self.anchor_weight(), self.b1)  # (B, N, C)
        return self.norm(self.conv2(self.edges(anchor, fw, grouped)), m)


# --------------------------------------------------------------------------- CAMF


class MambaBlock(nn.Module):
    """F_M = F + M1(SSM(CNN(M2(F))) ⊙ SiLU(M3(F))) with a causal depthwise conv and the selective scan."""

    def __init__(self, c: int, cfg: CorrMambaConfig):
        super().__init__()
        di, n, r = cfg.expand * c, cfg.d_state, cfg.dt_rank
        self.di, self.n, self.r = di, n, r
        self.in_proj = Linear(c, 2 * di)  # M2 and M3 in one GEMM
        self.conv_w = nn.Parameter(torch.empty(cfg.d_conv, di))
        self.conv_b = nn.Parameter(torch.zeros(di))
        self.x_proj = Linear(di, r + 2 * n, bias=False)
        self.dt_proj = Linear(r, di, bias=False)
        self.dt_bias = nn.Parameter(torch.empty(di))
        self.A_log = nn.Parameter(torch.log(torch.arange(1, n + 1, dtype=torch.float32)).repeat(di, 1))
        self.D = nn.Parameter(torch.ones(di))
        self.out_proj = Linear(di, c)  # M1
        nn.init.uniform_(self.conv_w, -1.0 / math.sqrt(cfg.d_conv), 1.0 / math.sqrt(cfg.d_conv))
        nn.init.uniform_(self.dt_proj.weight, -(r**-0.5), r**-0.5)
        # Mamba's Δ initialisation: softplus(bias) log-uniform in [1e-3, 1e-1].
        dt = torch.exp(torch.rand(di) * (math.log(0.1) - math.log(1e-3)) + math.log(1e-3))
        with torch.no_grad():
            self.dt_bias.copy_(dt + torch.log(-torch.expm1(-dt)))

    def causal_conv(self, x: torch.Tensor) -> torch.Tensor:
        """Depthwise causal conv along the sequence, channel-last: y_t = b + Σ_j w_j x_{t−K+1+j}."""
        K = self.conv_w.shape[0]
        xp = F.pad(x, (0, 0, K - 1, 0))
        L = x.shape[1]
        y = self.conv_b + xp[:, K - 1 : K - 1 + L] * self.conv_w[K - 1]
        for j in range(K - 1):
            y = y + xp[:, j : j + L] * self.conv_w[j]
        return y

    def conv_silu(self, x: torch.Tensor) -> torch.Tensor:
        return F.silu(self.causal_conv(x))

    def forward(self, f: torch.Tensor, lengths: torch.Tensor | None) -> torch.Tensor:
        """f (B, L, C) in sequence order → F_M (B, L, C); steps past ``lengths`` are padding."""
        xz = self.in_proj(f)  # (B, L, 2·d_inner)
        x, z = xz[..., : self.di], xz[..., self.di :]
        x = self.conv_silu(x)
        dbc = self.x_proj(x)  # (B, L, dt_rank + 2·d_state): Δ's low-rank input, B, C
        Bm = dbc[..., self.r : self.r + self.n]
        Cm = dbc[..., self.r + self.n :]
        A = -torch.exp(self.A_log.float())  # (d_inner, d_state)
        y = selective_scan_channels_last(
            x.contiguous(), dbc[..., : self.r], A, Bm, Cm, self.D.float(), z=z, delta_bias=self.dt_bias.float(),
            delta_softplus=True, lengths=lengths, delta_proj=self.dt_proj.weight,
        )
        return self.out_proj(y, residual=f)


class CAMF(nn.Module):
    """Channel-Aware Mamba Filter: Mamba block, then F_CA = ReLU(BN(CN(F_M))) ⊙ σ(M(ReLU(M(AvgPool))))."""

    def __init__(self, c: int, cfg: CorrMambaConfig):
        super().__init__()
        self.mamba = MambaBlock(c, cfg)
        self.norm = NormAct(c)
        self.att1 = Linear(c, c // cfg.attention_reduction)
        self.att2 = Linear(c // cfg.attention_reduction, c)

    def forward(self, f: torch.Tensor, m: torch.Tensor | None, lengths: torch.Tensor | None) -> torch.Tensor:
        fcn = self.norm(self.mamba(f, lengths), m)  # (B, L, C)
        return fcn * self.gate(masked_mean(fcn, m))

    def gate(self, pooled: torch.Tensor) -> torch.Tensor:
        """The channel attention σ(M(ReLU(M(pooled)))): (B, 1, C) → (B, 1, C)."""
        return torch.sigmoid(self.att2(F.relu(self.att1(pooled))))


# --------------------------------------------------------------------------- order-aware block


def map_softmax(logits: torch.Tensor) -> torch.Tensor:
    """The order-aware block's row softmax. Under bf16 autocast the (B, N, k) maps stay bf16 from their GEMM
    to the next (the softmax's statistics are fp32 inside the kernel), where autocast would take them to fp32
    and back, and their gradients the same way: about a quarter of the block's training time."""
    if logits.dtype == torch.bfloat16 and torch.is_autocast_enabled("cpu"):
        with torch.autocast("cpu", enabled=False):
            return torch.softmax(logits, dim=-1)
    return torch.softmax(logits.float(), dim=-1)


class OAFilter(nn.Module):
    """OANet's order-aware filter on the k clusters: point-wise, cluster-wise ("spatial") and point-wise."""

    def __init__(self, c: int, k: int):
        super().__init__()
        self.n1 = NormAct(c)
        self.l1 = Linear(c, c)
        self.bn2 = MaskedBatchNorm(k)
        self.l2 = Linear(k, k)
        self.n3 = NormAct(c)
        self.l3 = Linear(c, c)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, k, C) → (B, k, C)."""
        h = self.l1(self.n1(x, None))
        ht = h.float().transpose(1, 2)  # clusters as channels, (B, C, k)
        ht = ht + self.l2(F.relu(self.bn2(ht, None)))
        return self.l3(self.n3(ht.transpose(1, 2), None), residual=x)


class OrderAwareBlock(nn.Module):
    """DiffPool (softmax over points) → OAFilter → DiffUnpool (softmax over clusters) → fuse with input."""

    def __init__(self, c: int, k: int):
        super().__init__()
        self.pool_norm = NormAct(c)
        self.pool = Linear(c, k)
        self.filter = OAFilter(c, k)
        self.unpool_norm = NormAct(c)
        self.unpool = Linear(c, k)
        self.fuse = Linear(2 * c, c)

    def forward(self, f: torch.Tensor, m: torch.Tensor | None) -> torch.Tensor:
        """f (B, N, C) → f + fuse([f ‖ unpooled]) (B, N, C)."""
        B = f.shape[0]
        # DiffPool's logits made transposed, (B, k, N), so that its softmax over the points runs along
        # contiguous rows. The pool bias is constant along each row: it cancels and its gradient is 0, so
        # it is left out (``cancelling_parameters``). The mask goes in place: the product keeps its inputs
        # for the backward, not its output.
        hT = self.pool_norm(f, m).to(self.pool.weight.dtype).transpose(1, 2)  # (B, C, N)
        St = torch.bmm(self.pool.weight.expand(B, -1, -1), hT)  # (B, k, N) (a matmul would return a transpose)
        St = map_softmax(St if m is None else St.masked_fill_(m.transpose(1, 2) <= 0, float("-inf")))
        pooled = self.filter(St @ f.to(St.dtype))  # (B, k, C)
        S2 = map_softmax(self.unpool(self.unpool_norm(f, m)))  # (B, N, k), over clusters
        up = S2 @ pooled.to(S2.dtype)  # (B, N, C)
        return f + self.fuse(torch.cat([f.to(up.dtype), up], dim=-1))


# --------------------------------------------------------------------------- predictor and eight-point


def layer_geometry(x: torch.Tensor, logits: torch.Tensor, mask: torch.Tensor | None
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """A layer's weighted eight-point Ê (B, 3, 3) from its weights w = ReLU(tanh(logits)) (B, N), and what it
    feeds the next layer (B, N, 2): the epipolar residual under Ê, log-scaled (raw values span 1e-8 … 1e2),
    and w, both detached as in OANet and zero at padded points."""
    x = x.float()
    w = F.relu(torch.tanh(logits.float()))
    E = weighted_eight_point(x, w, mask)
    r = torch.log1p(symmetric_epipolar_distance(x, E).detach() * 1e4).clamp(max=20.0) / 5.0
    extra = torch.stack([r, w.detach()], dim=-1)
    return E, extra if mask is None else extra * mask[..., None]


# --------------------------------------------------------------------------- the network


class DecisionTrace:
    """Records, or replays, the network's discrete choices: the kNN graph, each layer's CSLB order and
    LGPL grouping.

    Those choices are sorts of computed values, so rounding at the level of 1e-7 (thread count, batch
    shape, a fused kernel) can swap two near-tied entries and move outputs by up to ~0.05. Replaying the
    choices of a reference run isolates the continuous arithmetic, which must then agree to ~1e-5.
    """

    def __init__(self, replay: dict[str, list[torch.Tensor]] | None = None):
        self.recorded: dict[str, list[torch.Tensor]] = {"knn": [], "order": [], "groups": []}
        self.replay = replay
        self._pos = {"knn": 0, "order": 0, "groups": 0}

    def record(self, **choices: torch.Tensor) -> None:
        for k, v in choices.items():
            self.recorded[k].append(v.clone())

    def replayed(self, key: str, advance: bool = True) -> torch.Tensor | None:
        if self.replay is None:
            return None
        i = self._pos[key]
        if advance:
            self._pos[key] = i + 1
        return self.replay[key][i]


class CorrMambaLayer(nn.Module):
    def __init__(self, cfg: CorrMambaConfig, in_channels: int):
        super().__init__()
        c = cfg.width
        self.embed = Linear(in_channels, c)
        self.cslb = CSLB(c, cfg.tau)
        self.lgpl = LGPL(c, cfg.knn, cfg.groups)
        self.camf = CAMF(c, cfg)
        self.pre = nn.ModuleList([PointCN(c) for _ in range(cfg.pointcn_blocks)])
        self.oa = OrderAwareBlock(c, cfg.clusters)
        self.post = nn.ModuleList([PointCN(c) for _ in range(cfg.pointcn_blocks)])
        self.predictor = Linear(c, 1)

    def forward(self, f_prev: torch.Tensor | None, inputs: torch.Tensor, nbr_orig: torch.Tensor,
                m: torch.Tensor | None, lengths: torch.Tensor | None, trace: DecisionTrace | None = None):
        """f_prev (B, N, C) or None, inputs (B, N, C_in), nbr_orig (B, N, k) → (f (B, N, C), logits (B, N),
        order (B, N), scores (B, N))."""
        # Coordinates in fp32 also under bf16 autocast (training): bf16 rounds them by ~1 px at f ≈ 600.
        with torch.autocast("cpu", enabled=False):
            f = self.embed(inputs.float(), residual=f_prev)
        f_sorted, order, scores = self.cslb(f, m, trace.replayed("order") if trace is not None else None)
        inv, nbr = sequence_graph(order, nbr_orig)
        m_sorted = None if m is None else take_rows(m, order)
        grouped = trace.replayed("groups") if trace is not None else None
        if grouped is None:
            grouped = self.lgpl.group(f_sorted, nbr)
        if trace is not None:
            trace.record(order=order, groups=grouped)
        h = self.lgpl(f_sorted, grouped, m_sorted)
        # f + F_CA taken back to input order: (f[order] + F_CA)[inv] = f + F_CA[inv].
        f = f + take_rows(self.camf(h, m_sorted, lengths), inv)
        for blk in self.pre:
            f = blk(f, m)
        f = self.oa(f, m)
        for blk in self.post:
            f = blk(f, m)
        logits = self.predictor(f).float()[..., 0]
        return f, logits, order, scores


class CorrMamba(nn.Module):
    """Inputs: x (B, N, 4) normalized coordinates, side (B, N, 3) or None, mask (B, N) bool or None.

    Returns a dict with per-layer ``logits`` (list of (B, N)) and ``essentials`` (list of (B, 3, 3)), and the
    first layer's CSLB ``order`` (B, N) and ``scores``. Outputs are in input order; padded entries are
    meaningless (logits there are set to −1e4).
    """

    def __init__(self, config: CorrMambaConfig | None = None):
        super().__init__()
        self.config = cfg = config or CorrMambaConfig()
        base = 4 + cfg.side_channels
        self.layers = nn.ModuleList(
            [CorrMambaLayer(cfg, base if i == 0 else base + 2) for i in range(cfg.layers)]
        )

    def inputs(self, x: torch.Tensor, side: torch.Tensor | None, mask: torch.Tensor | None):
        """The first layer's inputs [x, side] (B, N, 4 + side channels), zero at padded points, and the mask
        as (mask, m (B, N, 1), lengths (B,)): all None where nothing is padded."""
        B, N, _ = x.shape
        if self.config.side_channels:
            if side is None:  # not available: zero values, available flag 0
                side = x.new_zeros(B, N, self.config.side_channels)
            inputs0 = torch.cat([x, side.to(x.dtype)], dim=-1)
        else:
            inputs0 = x
        if mask is not None and bool(mask.all()):
            mask = None  # nothing padded (a set alone): the unmasked path skips every masking op
        if mask is None:
            return inputs0, None, None, None
        mask = mask.bool()
        return inputs0 * mask[..., None], mask, mask[..., None].float(), mask.sum(1).to(torch.int64)

    def forward(self, x: torch.Tensor, side: torch.Tensor | None = None, mask: torch.Tensor | None = None,
                trace: DecisionTrace | None = None) -> dict:
        inputs0, mask, m, lengths = self.inputs(x, side, mask)
        nbr = trace.replayed("knn", advance=False) if trace is not None else None
        if nbr is None:
            nbr = spatial_knn(x, mask, self.config.knn)  # coordinates never change: one graph for all layers
        if trace is not None:
            trace.record(knn=nbr)
        out = {"logits": [], "essentials": [], "order": None, "scores": None}
        f, inputs = None, inputs0
        for layer in self.layers:
            f, logits, order, scores = layer(f, inputs, nbr, m, lengths, trace)
            E, extra = layer_geometry(x, logits, mask)
            inputs = self.collect(out, inputs0, logits, E, extra, mask, order, scores)
        return out

    @staticmethod
    def collect(out: dict, inputs0: torch.Tensor, logits: torch.Tensor, E: torch.Tensor, extra: torch.Tensor,
                mask: torch.Tensor | None, order: torch.Tensor, scores: torch.Tensor) -> torch.Tensor:
        """Adds one layer's outputs to ``out`` (padded logits set to −1e4; the first layer's order and
        scores) and returns the next layer's inputs [inputs0, extra]."""
        if out["order"] is None:
            out["order"], out["scores"] = order, scores
        out["logits"].append(logits if mask is None else logits.masked_fill(~mask, -1e4))
        out["essentials"].append(E)
        return torch.cat([inputs0, extra.to(inputs0.dtype)], dim=-1)


def set_compute_dtype(model: CorrMamba, dtype: torch.dtype) -> CorrMamba:
    """Inference in ``dtype`` (fp32, or bf16 for bf16 GEMMs), converted once instead of autocast per call.

    GEMM weights (every ``Linear`` and the LGPL edge weights) take ``dtype``; statistics (norm moments,
    softmaxes), the scan, the residual stream and the eight-point solve stay fp32/float64."""
    for mod in model.modules():
        if isinstance(mod, Linear):
            mod.to(dtype)
        elif isinstance(mod, LGPL):
            for name in ("w_anchor", "w_diff", "b1"):
                getattr(mod, name).data = getattr(mod, name).data.to(dtype)
    for layer in model.layers:
        layer.embed.float()  # coordinates in bf16 would be off by ~1e-3 (a pixel): embed them in fp32
        # Δ's projections are tiny GEMMs on the scan's fp32 input, and Δ, B and C set the scan's every step:
        # in bf16 one fixture set's probabilities moved by up to 0.096 instead of 0.035.
        layer.camf.mamba.x_proj.float()
        layer.camf.mamba.dt_proj.float()
    return model


def compute_dtype(model: CorrMamba) -> torch.dtype:
    """The dtype ``set_compute_dtype`` gave the GEMM weights (fp32 for a model never converted)."""
    return model.layers[0].cslb.l1.weight.dtype


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def cancelling_parameters(model: nn.Module) -> set[str]:
    """Parameters that take no part in the computation and so get no gradient (nor Adam state): each
    order-aware block's DiffPool bias, constant along every row of its softmax over the points. They stay
    for the checkpoint format."""
    return {f"{name}.pool.bias" for name, mod in model.named_modules() if isinstance(mod, OrderAwareBlock)}
