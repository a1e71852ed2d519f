// bf16 GEMMs on AMX tiles with the network's epilogue fused: y = x Wᵀ + bias (+ add), stored as bf16 or fp32.
//
// Why not oneDNN's linear: each of its calls costs ~20 µs of set-up (primitive descriptor, cache lookup,
// execution context), which is most of a small set's GEMM time; and a residual add after it is one more pass
// over memory, where here it happens while the tile is in registers (and before any rounding to bf16).
//
// Layout: W (n_out, K) is packed once (amx_pack) into B tiles of 16 K-pairs x 16 columns x 2 bf16
// ((K/32, Np/16, 16, 32), Np = n_out rounded up to 32, zero columns past n_out). x is (B, M, K) bf16 with
// K % 32 == 0, its rows taken in blocks of 32 (two A tiles); each block computes 32 x 32 outputs at a time
// in four accumulator tiles. Results are exact fp32 sums of bf16 products, as oneDNN's.
#include <ATen/Parallel.h>
#include <torch/extension.h>
#include <immintrin.h>
#include <sys/syscall.h>
#include <unistd.h>

#include <algorithm>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <vector>

#include "amx.h"

namespace corrmamba {

namespace {

constexpr long kArchReqXcompPerm = 0x1023;  // arch_prctl: ask the kernel for an extended state component
constexpr long kXfeatureXtiledata = 18;      // the AMX tile data

bool request_amx() {
  __builtin_cpu_init();
  if (!__builtin_cpu_supports("amx-bf16") || !__builtin_cpu_supports("avx512bf16")) return false;
  return syscall(SYS_arch_prctl, kArchReqXcompPerm, kXfeatureXtiledata) == 0;
}

uint16_t to_bf16(float f) {  // round to nearest even (packing only; weights are finite)
  uint32_t u;
  std::memcpy(&u, &f, 4);
  return static_cast<uint16_t>((u + 0x7FFFu + ((u >> 16) & 1u)) >> 16);
}

}  // namespace

bool amx_available() {
  static const bool ok = request_amx();
  return ok;
}

at::Tensor amx_pack(const at::Tensor& w) {
  TORCH_CHECK(w.dim() == 2 && w.device().is_cpu(), "w must be a CPU matrix (n_out, K)");
  const int64_t N = w.size(0), K = w.size(1);
  TORCH_CHECK(K % 32 == 0 && K > 0 && N > 0, "amx_pack: K must be a positive multiple of 32, got ", K);
  const int64_t Np = (N + 31) / 32 * 32, NB = Np / 16, KB = K / 32;
  auto wf = w.to(at::kFloat).contiguous();
  const float* src = wf.data_ptr<float>();
  auto out = at::zeros({KB, NB, 16, 32}, w.options().dtype(at::kBFloat16));
  auto* dst = reinterpret_cast<uint16_t*>(out.data_ptr());
  for (int64_t kb = 0; kb < KB; ++kb)
    for (int64_t nb = 0; nb < NB; ++nb)
      for (int64_t i = 0; i < 16; ++i)
        for (int64_t c = 0; c < 16; ++c) {
          const int64_t n = nb * 16 + c;
          if (n >= N) continue;
          for (int64_t j = 0; j < 2; ++j)
            dst[((kb * NB + nb) * 16 + i) * 32 + c * 2 + j] = to_bf16(src[n * K + kb * 32 + 2 * i + j]);
        }
  return out;
}

}  // namespace corrmamba

#pragma GCC push_options
#pragma GCC target("amx-tile,amx-bf16,avx512f,avx512bw,avx512dq,avx512vl,avx512bf16,fma,avx2")

namespace corrmamba {
namespace {

struct alignas(64) TileConfig {
  uint8_t palette = 1;
  uint8_t start_row = 0;
  uint8_t reserved[14] = {};
  uint16_t colsb[16] = {};
  uint8_t rows[16] = {};
};

inline __mmask16 tail16(int64_t cnt) { return cnt >= 16 ? (__mmask16)0xFFFF : (__mmask16)((1u << cnt) - 1u); }

inline __m512 load16(const float* p, __mmask16 m) { return _mm512_maskz_loadu_ps(m, p); }
inline __m512 load16(const uint16_t* p, __mmask16 m) {
  return _mm512_castsi512_ps(_mm512_slli_epi32(_mm512_cvtepu16_epi32(_mm256_maskz_loadu_epi16(m, p)), 16));
}
inline void store16(float* p, __m512 v, __mmask16 m) { _mm512_mask_storeu_ps(p, m, v); }
inline void store16(uint16_t* p, __m512 v, __mmask16 m) {
  _mm256_mask_storeu_epi16(p, m, (__m256i)_mm512_cvtneps_pbh(v));
}

// One thread's row blocks [b0, b1): A tiles 4/5 (rows 0-15 / 16-31), B tiles 6/7, accumulators 0-3.
template <typename AddT, typename OutT>
void gemm_blocks(const uint16_t* x, const uint16_t* wp, const float* bias, const AddT* add, OutT* y, int64_t R,
                 int64_t K, int64_t N, int64_t b0, int64_t b1) {
  TileConfig cfg;
  for (int t = 0; t < 8; ++t) {
    cfg.rows[t] = 16;
    cfg.colsb[t] = 64;
  }
  _tile_loadconfig(&cfg);
  const int64_t Np = (N + 31) / 32 * 32, NB = Np / 16, KB = K / 32;
  alignas(64) float acc[32 * 32];
  uint16_t* stage = nullptr;  // a last block of fewer than 32 rows, zero-padded
  for (int64_t blk = b0; blk < b1; ++blk) {
    const int64_t r0 = blk * 32, rows = R - r0 < 32 ? R - r0 : 32;
    const uint16_t* a = x + r0 * K;
    if (rows < 32) {
      if (stage == nullptr) stage = static_cast<uint16_t*>(std::aligned_alloc(64, 32 * K * 2));
      std::memset(stage, 0, 32 * K * 2);
      std::memcpy(stage, a, rows * K * 2);
      a = stage;
    }
    for (int64_t n0 = 0; n0 < Np; n0 += 32) {
      _tile_zero(0);
      _tile_zero(1);
      _tile_zero(2);
      _tile_zero(3);
      const uint16_t* b = wp + (n0 / 16) * 16 * 32;
      for (int64_t kb = 0; kb < KB; ++kb) {
        _tile_loadd(4, a + kb * 32, K * 2);
        _tile_loadd(5, a + 16 * K + kb * 32, K * 2);
        _tile_loadd(6, b + kb * NB * 16 * 32, 64);
        _tile_loadd(7, b + kb * NB * 16 * 32 + 16 * 32, 64);
        _tile_dpbf16ps(0, 4, 6);
        _tile_dpbf16ps(1, 4, 7);
        _tile_dpbf16ps(2, 5, 6);
        _tile_dpbf16ps(3, 5, 7);
      }
      _tile_stored(0, acc, 128);
      _tile_stored(1, acc + 16, 128);
      _tile_stored(2, acc + 16 * 32, 128);
      _tile_stored(3, acc + 16 * 32 + 16, 128);
      for (int64_t h = 0; h < 2; ++h) {
        const int64_t c0 = n0 + 16 * h;
        if (c0 >= N) break;
        const __mmask16 m = tail16(N - c0);
        const __m512 bv = bias ? load16(bias + c0, m) : _mm512_setzero_ps();
        for (int64_t r = 0; r < rows; ++r) {
          __m512 v = _mm512_add_ps(_mm512_load_ps(acc + r * 32 + 16 * h), bv);
          const int64_t o = (r0 + r) * N + c0;
          if (add) v = _mm512_add_ps(v, load16(add + o, m));
          store16(y + o, v, m);
        }
      }
    }
  }
  std::free(stage);
  _tile_release();
}

template <typename AddT, typename OutT>
void amx_gemm(const uint16_t* x, const uint16_t* wp, const float* bias, const AddT* add, OutT* y, int64_t R,
              int64_t K, int64_t N) {
  const int64_t blocks = (R + 31) / 32;
  // ~64 rows x 128 outputs per grain: small GEMMs stay on one thread (no parallel region to wake).
  const int64_t grain = std::max<int64_t>(1, (2 * 64 * 128 * 128) / std::max<int64_t>(1, 32 * K * N));
  at::parallel_for(0, blocks, grain, [&](int64_t b0, int64_t b1) {
    gemm_blocks(x, wp, bias, add, y, R, K, N, b0, b1);
  });
}

}  // namespace

at::Tensor amx_linear(const at::Tensor& x, const at::Tensor& packed, int64_t n_out, const c10::optional<at::Tensor>& bias,
                      const c10::optional<at::Tensor>& add, bool out_bf16) {
  TORCH_CHECK(amx_available(), "amx_linear: this CPU (or kernel) does not run AMX-BF16");
  TORCH_CHECK(x.device().is_cpu() && x.scalar_type() == at::kBFloat16 && x.is_contiguous() && x.dim() >= 2,
              "x must be a contiguous bf16 CPU tensor (..., K)");
  const int64_t K = x.size(-1), R = x.numel() / std::max<int64_t>(K, 1);
  const int64_t Np = (n_out + 31) / 32 * 32;
  TORCH_CHECK(packed.scalar_type() == at::kBFloat16 && packed.is_contiguous() && packed.dim() == 4 &&
                  packed.size(0) * 32 == K && packed.size(1) * 16 == Np && packed.size(2) == 16 && packed.size(3) == 32,
              "packed must come from amx_pack of a (", n_out, ", ", K, ") weight");
  const float* bp = nullptr;
  at::Tensor bias_f;
  if (bias.has_value() && bias->defined()) {
    TORCH_CHECK(bias->numel() == n_out, "bias must have n_out elements");
    bias_f = bias->to(at::kFloat).contiguous();
    bp = bias_f.data_ptr<float>();
  }
  std::vector<int64_t> shape(x.sizes().begin(), x.sizes().end());
  shape.back() = n_out;
  auto y = at::empty(shape, x.options().dtype(out_bf16 ? at::kBFloat16 : at::kFloat));
  const auto* xp = reinterpret_cast<const uint16_t*>(x.data_ptr());
  const auto* wp = reinterpret_cast<const uint16_t*>(packed.data_ptr());
  auto run = [&](auto* out) {
    if (add.has_value() && add->defined()) {
      TORCH_CHECK(add->is_contiguous() && add->numel() == R * n_out &&
                      (add->scalar_type() == at::kFloat || add->scalar_type() == at::kBFloat16),
                  "add must be a contiguous fp32 or bf16 tensor of the output's shape");
      if (add->scalar_type() == at::kFloat)
        amx_gemm(xp, wp, bp, add->data_ptr<float>(), out, R, K, n_out);
      else
        amx_gemm(xp, wp, bp, reinterpret_cast<const uint16_t*>(add->data_ptr()), out, R, K, n_out);
    } else {
      amx_gemm(xp, wp, bp, static_cast<const float*>(nullptr), out, R, K, n_out);
    }
  };
  if (out_bf16)
    run(reinterpret_cast<uint16_t*>(y.data_ptr()));
  else
    run(y.data_ptr<float>());
  return y;
}

}  // namespace corrmamba

#pragma GCC pop_options

namespace corrmamba {

void register_amx(pybind11::module& m) {
  m.def("amx_available", &amx_available, "AMX-BF16 tiles usable by this process");
  m.def("amx_pack", &amx_pack, "pack a (n_out, K) weight into AMX B tiles (bf16, K % 32 == 0)");
  m.def("amx_linear", &amx_linear, "x W^T + bias (+ add) on AMX tiles, bf16 or fp32 out",
        pybind11::arg("x"), pybind11::arg("packed"), pybind11::arg("n_out"), pybind11::arg("bias") = pybind11::none(),
        pybind11::arg("add") = pybind11::none(), pybind11::arg("out_bf16") = true);
}

}  // namespace corrmamba
