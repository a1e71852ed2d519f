// The selective scan's forward (scan.cpp), declared for the native forward (forward.cpp).
#pragma once
#include <torch/extension.h>

#include <vector>

namespace corrmamba {
// Channel-last: u (b, l, d); delta (b, l, d), or (b, l, r) with delta_proj (r, d); B, C (b, l, n) column slices
// allowed; A (d, n); returns (out, checkpoints), checkpoints empty unless save_checkpoints.
std::vector<at::Tensor> scan_fwd(const at::Tensor& u, const at::Tensor& delta, const at::Tensor& A,
                                 const at::Tensor& B, const at::Tensor& C, const c10::optional<at::Tensor>& D,
                                 const c10::optional<at::Tensor>& z, const c10::optional<at::Tensor>& bias,
                                 bool softplus, const c10::optional<at::Tensor>& lengths, bool save_checkpoints,
                                 int64_t isa, int64_t K, const c10::optional<at::Tensor>& delta_proj);
}  // namespace corrmamba
