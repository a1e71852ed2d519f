// Fused inference ops of the network (ops.cpp), registered into the one extension module (scan.cpp).
#pragma once
#include <torch/extension.h>

#include <vector>

namespace corrmamba {
void register_ops(pybind11::module& m);
// Eval-mode norm units as per-set affines [a0, s0, ...] (B, C), from x's moments or the given [mean, var].
std::vector<at::Tensor> norm_coeffs(const at::Tensor& x, const c10::optional<at::Tensor>& lengths,
                                    const std::vector<at::Tensor>& bn_scales, const std::vector<at::Tensor>& bn_shifts,
                                    double eps, const std::vector<at::Tensor>& moments);
}
