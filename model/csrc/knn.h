// Exact k-nearest-neighbour graph of correspondence sets (CPU, fp32), without an N x N distance matrix.
#pragma once

#include <torch/extension.h>

namespace corrmamba {

// x (B, N, 4) float32 contiguous; lengths (B,) int64 or None: the valid points of set b are its first
// lengths[b]. Returns (B, N, k) int64: for each valid anchor, the k nearest valid points by squared distance
// ((d0^2 + d1^2) + d2^2) + d3^2 in fp32 (self included), ascending by (distance, index); slots left when a
// set has fewer than k valid points (or only non-finite distances) hold the anchor itself, and so does every
// slot of a padded anchor. isa: -1 = best available, 0 = scalar, 1 = AVX2, 2 = AVX-512 (same result).
at::Tensor knn(const at::Tensor& x, const c10::optional<at::Tensor>& lengths, int64_t k, int64_t isa);

}  // namespace corrmamba
