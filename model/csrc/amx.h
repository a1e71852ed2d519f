// bf16 GEMMs on AMX tiles with a fused epilogue (amx.cpp), declared here for the native forward (forward.cpp).
// Arguments as their bindings document them.
#pragma once
#include <torch/extension.h>

#include <vector>

#include "isa.h"

namespace corrmamba {
using OptTensor = c10::optional<at::Tensor>;
// n rounded up to the tiles' 32: a padded K or output extent (model.fast.gemm.tile_multiple).
constexpr int64_t round32(int64_t n) { return (n + 31) / 32 * 32; }
bool bf16_gemm_available();  // the amx_* GEMMs: AMX tiles or AVX512_BF16 dot products
bool int8_gemm_available();  // and their int8 weights (i8_pack): AVX512_VNNI
at::Tensor i8_pack(const at::Tensor& w);
at::Tensor amx_pack(const at::Tensor& w, const OptTensor& pre_a, const OptTensor& pre_s);
at::Tensor amx_pack_t(const at::Tensor& src, int64_t K);
at::Tensor amx_linear(const at::Tensor& x, const at::Tensor& packed, int64_t n_out, const OptTensor& bias,
                      const OptTensor& add, bool out_bf16, const OptTensor& row_scale, const OptTensor& pre_a,
                      const OptTensor& pre_s, const OptTensor& add_row);
std::vector<at::Tensor> amx_linear_softmax(const at::Tensor& x, const at::Tensor& packed, int64_t n_out,
                                           const OptTensor& bias, const at::Tensor& softmax_lengths,
                                           const OptTensor& pre_a, const OptTensor& pre_s);
std::vector<at::Tensor> amx_linear_moments(const at::Tensor& x, const at::Tensor& packed, int64_t n_out,
                                           const OptTensor& bias, const OptTensor& add, bool out_bf16,
                                           const OptTensor& pre_a, const OptTensor& pre_s,
                                           const OptTensor& moments_lengths);
std::vector<at::Tensor> amx_norm_linear(const at::Tensor& x, const at::Tensor& packed, int64_t n_out,
                                        const OptTensor& bias, const OptTensor& add, bool out_bf16,
                                        const OptTensor& lengths, const at::Tensor& bn_scale,
                                        const at::Tensor& bn_shift, double eps,
                                        const std::vector<at::Tensor>& x_moments, bool moments);
at::Tensor channel_gate(const at::Tensor& pooled, const at::Tensor& w1, int64_t n1, const OptTensor& b1,
                        const at::Tensor& w2, int64_t n2, const OptTensor& b2);
}  // namespace corrmamba
