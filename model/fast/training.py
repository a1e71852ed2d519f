"""The training kernels: forward and backward of the plain network's hot layers (model/csrc/ops.cpp,
amx.cpp) as autograd Functions, swapped into a model by ``prepare_training``. Each computes what its plain
module computes (tests/test_fused_ops.py checks values and gradients against autograd of the plain one);
where a Function does not apply (no gradient wanted, the fast paths off, float64), the plain module runs."""

from __future__ import annotations

import torch
import torch.nn as nn

from model.fast.ext import bf16_gemm_ext, fused_enabled, fused_ext
from model.network import CN_EPS, LGPL, Linear, MambaBlock, NormAct

_DTYPES = (torch.float32, torch.bfloat16)
FEW_ROWS = 16  # a GEMM of at most this many rows (the channel gate's pooled vectors) keeps torch's GEMM


def _applies(x: torch.Tensor, param: torch.Tensor) -> bool:
    """The training kernels take fp32/bf16 activations and fp32 parameters (a float64 model, as the gradient
    checks build, runs the plain modules)."""
    return (x.is_cpu and x.dtype in _DTYPES and param.dtype == torch.float32 and torch.is_grad_enabled()
            and fused_enabled() and fused_ext() is not None)


class _AmxLinearTrain(torch.autograd.Function):
    """Training forward and backward of a linear layer under bf16 autocast on the extension's bf16 GEMMs. The
    kernels round fp32 operands to bf16 as they stage them, where autocast writes a bf16 copy of x and W
    first and converts the weight gradient back. Forward y = x Wᵀ + b in bf16, as autocast stores it, or
    residual + x Wᵀ + b in fp32 with an fp32 residual (added in the epilogue). Backward: dx = dy W on the
    tiles (Wᵀ packed; torch's bf16 GEMM where the output width is not a multiple of 32), dW = dyᵀ x and
    db = Σ dy in fp32 from one staged pass (``amx_grad_weight``). W is packed anew each call: the optimizer
    changes it every step."""

    @staticmethod
    def forward(ctx, x, weight, bias, residual):
        # Outputs and gradients keep the input's shape straight from the kernels: a view here would make
        # autograd copy it (a leaf's gradient, an in-place use of the output).
        amx = bf16_gemm_ext()
        x = x.contiguous()
        add = None if residual is None else residual.contiguous()
        y = amx.amx_linear(x, amx.amx_pack(weight.detach()), weight.shape[0],
                           None if bias is None else bias.detach(), add, add is None)
        ctx.save_for_backward(x, weight)
        ctx.has_bias = bias is not None
        return y

    @staticmethod
    def backward(ctx, gy):
        x, weight = ctx.saved_tensors
        amx = bf16_gemm_ext()
        gy = gy.contiguous()
        gx = gw = gb = None
        if ctx.needs_input_grad[0]:
            w16 = weight.detach().to(torch.bfloat16)
            if weight.shape[0] % 32 == 0:  # Wᵀ packed straight from W's rows (amx_pack_t), no transposed copy
                gx = amx.amx_linear(gy, amx.amx_pack_t(w16, weight.shape[0]), weight.shape[1], None, None,
                                    x.dtype == torch.bfloat16)  # stored in x's dtype, not converted after
            else:
                gx = torch.matmul(gy.to(torch.bfloat16), w16).to(x.dtype)
        if ctx.needs_input_grad[1] or (ctx.has_bias and ctx.needs_input_grad[2]):
            gw, gb = amx.amx_grad_weight(gy.view(-1, weight.shape[0]), x.view(-1, weight.shape[1]))
        return gx, gw, gb if ctx.has_bias else None, (gy if ctx.needs_input_grad[3] else None)


class TrainLinear(Linear):
    """Under bf16 autocast, with a gradient wanted, an input width that is a multiple of 32 (the tiles' K) and
    more than a few rows: ``_AmxLinearTrain``."""

    def forward(self, x: torch.Tensor, residual: torch.Tensor | None = None) -> torch.Tensor:
        if (torch.is_autocast_enabled("cpu") and torch.get_autocast_dtype("cpu") == torch.bfloat16
                and (x.requires_grad or self.weight.requires_grad) and self.in_features % 32 == 0
                and x.numel() > FEW_ROWS * x.shape[-1] and _applies(x, self.weight) and bf16_gemm_ext() is not None):
            if residual is None or residual.dtype == torch.float32:
                return _AmxLinearTrain.apply(x, self.weight, self.bias, residual)
            return residual + _AmxLinearTrain.apply(x, self.weight, self.bias, None)
        return super().forward(x, residual)


class _NormActTrain(torch.autograd.Function):
    """Training forward and backward of ``NormAct`` in two memory passes each, where autograd of the plain
    module makes ~10: forward = per-set moments, then relu(a x + s); backward = per-set sums of g and g·x,
    then dx = g·a + [valid]·(α + β·x) with the paths through the set's mean and variance and through BN's
    batch variance (a function of every set's variance) folded into α, β."""

    @staticmethod
    def forward(ctx, x, lengths, gamma, beta, eps_bn):
        ext = fused_ext()
        mean, var = ext.masked_moments(x, lengths)  # (B, 1, C) fp32
        cnt = lengths.to(torch.float32).clamp_min(1.0).view(-1, 1, 1)
        inv = torch.rsqrt(var + CN_EPS)
        w = cnt / cnt.sum()
        var_bn = (var * inv * inv * w).sum(0, keepdim=True)  # (1, 1, C), as the plain module
        r_bn = torch.rsqrt(var_bn + eps_bn)
        a = inv * (gamma * r_bn)
        s = beta - mean * a
        a, s = a.contiguous(), s.contiguous()
        y = ext.affine_relu(x, a, s)
        # y itself is not kept: the backward recomputes the ReLU's mask from x, a, s (one read fewer a pass).
        ctx.save_for_backward(x, lengths, mean, var, inv, a, s, gamma, r_bn, w, cnt)
        ctx.mark_non_differentiable(var_bn)
        return y, var_bn

    @staticmethod
    def backward(ctx, gy, _):
        x, lengths, mean, var, inv, a, s, gamma, r_bn, w, cnt = ctx.saved_tensors
        ext = fused_ext()
        B, _, C = mean.shape
        gy = gy.contiguous()
        G1, G2 = (t.view(B, 1, C) for t in ext.affine_relu_grad_sums(gy, x, a, s))
        da = G2 - mean * G1  # y = relu(a (x − mean) + beta)
        d_mean = -a * G1
        d_inv = da * gamma * r_bn
        d_scale = (da * inv).sum(0, keepdim=True)  # bn_scale = gamma · r_bn
        d_gamma = d_scale * r_bn
        d_var_bn = d_scale * gamma * (-0.5) * r_bn**3
        # var_bn = Σ_b w_b v_b/(v_b + ε): d/dv = ε/(v + ε)² = ε·inv⁴; inv = (v + ε)^-1/2: d/dv = −inv³/2
        d_var = d_var_bn * w * CN_EPS * inv**4 - 0.5 * d_inv * inv**3
        d_var = torch.where(var > 0, d_var, torch.zeros_like(d_var))  # the moments' clamp at 0
        d_mean = d_mean - 2.0 * mean * d_var  # var = E[x²] − mean²
        alpha, beta_x = d_mean / cnt, 2.0 * d_var / cnt
        dx = ext.affine_relu_grad_x(gy, x, a, s, alpha.contiguous(), beta_x.contiguous(), lengths)
        return dx.to(x.dtype), None, d_gamma.view(C), G1.sum(0).view(C), None


class TrainNormAct(NormAct):
    def forward(self, x: torch.Tensor, m: torch.Tensor | None) -> torch.Tensor:
        if not (self.training and _applies(x, self.bn.weight)):
            return super().forward(x, m)
        B, N = x.shape[:2]
        lengths = m.sum(1).view(-1).to(torch.int64) if m is not None else torch.full((B,), N)
        y, var_bn = _NormActTrain.apply(x.contiguous(), lengths.contiguous(), self.bn.weight, self.bn.bias,
                                        self.bn.eps)
        self.bn.update_running(torch.zeros_like(var_bn), var_bn, float(lengths.sum()))
        return y


class _LgplEdgesTrain(torch.autograd.Function):
    """relu(A_i − Σ_p Q_p[j_p]) over the grouped neighbours for training: the fused kernel forward and a
    backward of one masked product plus one scatter of its rows per position (``lgpl_edges_grad_q``), where
    autograd of the plain module scatters through an int64 index per element for each of the k/g gathers."""

    @staticmethod
    def forward(ctx, anchor, q, grouped):
        h = fused_ext().lgpl_edges(anchor.contiguous(), q.contiguous(), grouped)
        ctx.save_for_backward(h, grouped)
        ctx.q_dtype = q.dtype
        return h

    @staticmethod
    def backward(ctx, gh):
        h, grouped = ctx.saved_tensors
        B, N, G, P = grouped.shape
        C = h.shape[-1] // G
        g = (gh.float() * (h > 0)).view(B, N, G, C)
        dq = fused_ext().lgpl_edges_grad_q(g, grouped)
        return g.sum(2).to(gh.dtype), dq.to(ctx.q_dtype), None


class TrainLGPL(LGPL):
    def group(self, f: torch.Tensor, nbr: torch.Tensor) -> torch.Tensor:
        """The plain grouping (a discrete choice, no gradient) in one kernel call, the same indices."""
        if fused_enabled() and fused_ext() is not None and f.is_cpu and f.dtype in _DTYPES:
            return fused_ext().lgpl_group(f.detach().contiguous(), nbr.contiguous(), self.g)
        return super().group(f, nbr)

    def edges(self, anchor: torch.Tensor, f: torch.Tensor, grouped: torch.Tensor) -> torch.Tensor:
        if not (self.training and _applies(anchor, self.w_diff)):
            return super().edges(anchor, f, grouped)
        C = self.w_diff.shape[-1]
        q = torch.nn.functional.linear(f, self.w_diff.reshape(self.p * C, C))  # every position in one GEMM
        return _LgplEdgesTrain.apply(anchor, q, grouped.contiguous())


class _ConvSiluTrain(torch.autograd.Function):
    """SiLU(causal depthwise conv) for training: the fused kernel forward, and a backward of two passes where
    autograd of the plain module's K shifted products makes ~3K."""

    @staticmethod
    def forward(ctx, x, w, b):
        w, b = w.float().contiguous(), b.float().contiguous()
        ctx.save_for_backward(x, w, b)
        return fused_ext().conv_silu(x, w, b)

    @staticmethod
    def backward(ctx, gy):
        x, w, b = ctx.saved_tensors
        dx, dw, db = fused_ext().conv_silu_grad(gy.float().contiguous(), x, w, b)
        return dx.to(x.dtype), dw, db


class TrainMambaBlock(MambaBlock):
    def conv_silu(self, x: torch.Tensor) -> torch.Tensor:
        if not (self.training and _applies(x, self.conv_w)):
            return super().conv_silu(x)
        return _ConvSiluTrain.apply(x, self.conv_w, self.conv_b)


_SWAPS = {Linear: TrainLinear, NormAct: TrainNormAct, LGPL: TrainLGPL, MambaBlock: TrainMambaBlock}


def prepare_training(model: nn.Module) -> nn.Module:
    """Swaps the training kernels into ``model``'s modules in place (their classes become the ``Train*``
    subclasses above; parameters, buffers and the checkpoint format stay as they are) and returns it."""
    if model.__dict__.get("_training_kernels"):
        return model
    model.__dict__["_training_kernels"] = True
    for mod in model.modules():
        swap = _SWAPS.get(type(mod))
        if swap is not None:
            mod.__class__ = swap
    return model
