// Plain-data description of one selective-scan call, shared by the torch binding (scan.cpp) and the
// ISA-specific kernels (scan_kernels.cpp). No torch headers here: the kernel translation units
// are compiled under `#pragma GCC target`, and any inline torch/std code they instantiated could be picked by
// the linker for the generic build (illegal instruction on a CPU without that ISA).
#pragma once
#include <cstdint>

namespace corrmamba {

// Largest d_state the generic (runtime-n) kernel keeps on the stack.
constexpr int64_t kMaxState = 64;

struct ScanParams {
  int64_t b = 0, l = 0, d = 0, n = 0;
  int64_t K = 64;          // checkpoint interval == time tile (steps)
  int64_t nchunks = 0;     // ceil(l / K)
  int64_t nblocks = 0;     // ceil(d / W), W = vector width of the ISA in use
  int64_t ngroups = 1;     // work items per batch element; each owns a contiguous range of channel blocks
  int64_t blocks_per_group = 0;
  bool softplus = false;
  bool prefetch = true;  // software prefetch of the next (block, chunk) rows

  // Forward inputs, channel-last: u, delta, z (b, l, d); B, C (b, l, n); At, A2 (n, d); D, bias (d).
  const float* u = nullptr;
  const float* delta = nullptr;
  const float* At = nullptr;   // A transposed to (n, d)
  const float* A2 = nullptr;   // At * log2(e): exp(dt*A) = exp2(dt*A2)
  const float* B = nullptr;
  const float* C = nullptr;
  const float* D = nullptr;
  const float* z = nullptr;
  const uint16_t* z16 = nullptr;  // z as bf16 instead (forward only)
  int64_t ld_bc = 0;             // row stride of B and C: n, or wider where the forward reads column slices
  int64_t ld_z = 0;              // row stride of z: d, or wider where the forward reads a column slice
  // Forward: delta = dt_in · dt_w computed per step (Δ's last projection fused): dt_in (b, l, dt_rank) with
  // row stride ld_dt, dt_w (dt_rank, d); delta is then unused.
  const float* dt_in = nullptr;
  const float* dt_w = nullptr;
  int64_t dt_rank = 0, ld_dt = 0;
  const float* bias = nullptr;
  const int64_t* lengths = nullptr;  // (b); steps t >= lengths[b] are skipped

  // Forward outputs.
  float* out = nullptr;  // (b, l, d)
  float* ck = nullptr;   // (b, nchunks, n, d): state before step c*K, written when grads are needed

  // Backward.
  const float* dout = nullptr;
  float* du = nullptr;          // (b, l, d)
  float* ddelta = nullptr;      // (b, l, d), w.r.t. the raw delta (before bias/softplus)
  float* dz = nullptr;          // (b, l, d)
  float* dA_part = nullptr;     // (b, n, d), summed over b by the binding
  float* dD_part = nullptr;     // (b, d)
  float* dbias_part = nullptr;  // (b, d)
  float* dB_part = nullptr;     // (b, ngroups, l, n), summed over groups by the binding
  float* dC_part = nullptr;     // (b, ngroups, l, n)
};

inline int64_t scan_len(const ScanParams& p, int64_t bi) {
  if (!p.lengths) return p.l;
  const int64_t v = p.lengths[bi];
  return v < 0 ? 0 : (v > p.l ? p.l : v);
}

// Floats of per-thread scratch the backward needs, for vector width w.
inline int64_t bwd_scratch_floats(const ScanParams& p, int64_t w) {
  const int64_t per_chunk = ((p.K + 1) + 3 * p.K) * p.n * w  // h, abar, dB and dC vector partials
                            + 5 * p.K * w;                   // dt, dt*u, softplus', dout*silu'(z), dL/dy
  const int64_t per_block = (2 * p.n + 2) * w;               // adjoint carry, dA, dD, dbias
  return per_chunk + 2 * p.n * w + p.blocks_per_group * per_block + 64;  // + A, A*log2(e) of a block
}

inline int64_t fwd_scratch_floats(const ScanParams& p, int64_t w) {
  return 3 * p.K * w + p.n * w + p.blocks_per_group * p.n * w + 64;  // dt, dt*u, silu(z); A; states
}

}  // namespace corrmamba
