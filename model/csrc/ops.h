// Fused inference ops of the network (ops.cpp), declared here for the native forward (forward.cpp), which calls
// them as the Python fast forward does.
#pragma once
#include <torch/extension.h>

#include <vector>

namespace corrmamba {
using OptTensor = c10::optional<at::Tensor>;
// Eval-mode norm units as per-set affines [a0, s0, ...] (B, C), from x's moments or the given [mean, var].
std::vector<at::Tensor> norm_coeffs(const at::Tensor& x, const OptTensor& lengths, const std::vector<at::Tensor>& bn_scales,
                                    const std::vector<at::Tensor>& bn_shifts, double eps,
                                    const std::vector<at::Tensor>& moments);
std::vector<at::Tensor> masked_moments(const at::Tensor& x, const OptTensor& lengths);
at::Tensor take_rows(const at::Tensor& x, const at::Tensor& idx);
at::Tensor eight_point_solve(const at::Tensor& XwX);
std::vector<at::Tensor> sequence_graph(const at::Tensor& order, const at::Tensor& nbr);
at::Tensor sort_desc(const at::Tensor& keys);
std::vector<at::Tensor> cslb_order(const at::Tensor& s, const OptTensor& lengths);
at::Tensor norm_act(const at::Tensor& x, const OptTensor& lengths, const at::Tensor& bn_scale,
                    const at::Tensor& bn_shift, double eps, bool out_bf16, const std::vector<at::Tensor>& moments);
at::Tensor affine_relu_t(const at::Tensor& x, const at::Tensor& a, const at::Tensor& s, int64_t np);
at::Tensor row_affine_relu(const at::Tensor& x, const at::Tensor& scale, const at::Tensor& shift, bool out_bf16);
at::Tensor lgpl_group(const at::Tensor& f, const at::Tensor& nbr, int64_t groups);
at::Tensor lgpl_edges(const at::Tensor& A, const at::Tensor& Q, const at::Tensor& grouped);
at::Tensor conv_silu(const at::Tensor& x, const at::Tensor& w, const at::Tensor& bias);
at::Tensor add_residual(const at::Tensor& a, const at::Tensor& b, const OptTensor& bias, const OptTensor& scale,
                        const OptTensor& b_rows);
std::vector<at::Tensor> linear_f32_fused(const at::Tensor& x, const at::Tensor& wt, int64_t n, const OptTensor& bias,
                                         const OptTensor& add, const OptTensor& pre_a, const OptTensor& pre_s,
                                         bool moments, const OptTensor& lengths,
                                         const OptTensor& row_bias = c10::nullopt, bool softmax = false,
                                         const OptTensor& softmax_lengths = c10::nullopt);
at::Tensor cast(const at::Tensor& x, bool to_bf16);
at::Tensor eight_point_normal(const at::Tensor& x, const at::Tensor& w, const OptTensor& lengths);
std::vector<at::Tensor> layer_geometry(const at::Tensor& x, const at::Tensor& logits, const OptTensor& lengths,
                                       bool features);
}  // namespace corrmamba
