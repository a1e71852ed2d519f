// bf16 GEMMs on AMX tiles with the network's epilogue fused: y = x Wᵀ + bias (+ add), stored as bf16 or fp32.
// CPUs with AVX512_BF16 but no AMX (Zen 4/5, Cooper Lake) run the same code on the same packed operands, each
// tile product done by VDPBF16PS in registers (dp_block); only the accumulation order differs.
//
// Why not oneDNN's linear: each of its calls costs ~20 µs of set-up (primitive descriptor, cache lookup,
// execution context), which is most of a small set's GEMM time; and a residual add after it is one more pass
// over memory, where here it happens while the tile is in registers (and before any rounding to bf16).
//
// Layout: W (n_out, K) is packed once (amx_pack) into B tiles of 16 K-pairs x 16 columns x 2 bf16
// ((K/32, Np/16, 16, 32), Np = n_out rounded up to 32, zero columns past n_out). x is (B, M, K) bf16 with
// K % 32 == 0, its rows taken in blocks of 32 (two A tiles); each block computes 32 x 32 outputs at a time
// in four accumulator tiles. Results are exact fp32 sums of bf16 products, as oneDNN's. Operands that change
// per call (the order-aware block's point features and clusters) are packed on the fly, W = src (amx_pack) or
// W = srcᵀ (amx_pack_t), and a row softmax can replace the plain epilogue (the DiffPool/unpool maps).
//
// int8 (i8_pack): a layer's weight quantized per output column, x per row as it is staged (symmetric, scale =
// max |row| / 127), products by VPDPBUSD (u8 x s8, 64 MACs an instruction, twice VDPBF16PS's 32 at the same
// rate) into exact int32 sums, dequantized into the same fp32 block the bf16 products fill: every epilogue
// is shared. x is staged offset by 128 (u8); 128 · Σ_k w is subtracted per column. Never on tiles.
#include <torch/extension.h>
#include <immintrin.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <type_traits>
#include <vector>

#include "amx.h"
#include "bindings.h"
#include "isa_guard.h"
#include "ops.h"
#include "pool.h"
#include "simd.h"

namespace corrmamba {

bool bf16_gemm_available() { return use_bf16_dot(); }

bool int8_gemm_available() { return use_bf16_dot() && __builtin_cpu_supports("avx512vnni"); }

}  // namespace corrmamba

#pragma GCC push_options
#pragma GCC target("amx-tile,amx-bf16,avx512f,avx512bw,avx512dq,avx512vl,avx512bf16,avx512vnni,fma,avx2")

namespace corrmamba {
namespace {

struct alignas(64) TileConfig {
  uint8_t palette = 1;
  uint8_t start_row = 0;
  uint8_t reserved[14] = {};
  uint16_t colsb[16] = {};
  uint8_t rows[16] = {};
};

using namespace simd;  // tail, ld, st, exp_row (simd.h)

// The tile products of one 32 x 32 output block without AMX: C (32 x 32 fp32, row stride ldc) = Σ over KB K
// steps of A (32 rows x 32 bf16, row r at a + r lda, step kb at a + kb a_step) times two B tiles (16 K pairs x
// 16 columns, the second 512 elements after the first, step kb at b + kb b_step): what tiles 0-3 hold after
// the loop of _tile_dpbf16ps(0..3, 4/5, 6/7). Eight rows at a time keep 16 accumulators in registers; each A
// pair is broadcast once for both column halves.
inline void dp_block(const uint16_t* a, int64_t lda, int64_t a_step, const uint16_t* b, int64_t b_step,
                     int64_t KB, float* c, int64_t ldc) {
  for (int r0 = 0; r0 < 32; r0 += 8) {
    __m512 acc[8][2];
    for (int i = 0; i < 8; ++i) acc[i][0] = acc[i][1] = _mm512_setzero_ps();
    for (int64_t kb = 0; kb < KB; ++kb) {
      const uint16_t* bk = b + kb * b_step;
      const uint16_t* ak = a + r0 * lda + kb * a_step;
      for (int p = 0; p < 16; ++p) {
        const __m512bh b0 = (__m512bh)_mm512_loadu_si512(bk + p * 32);
        const __m512bh b1 = (__m512bh)_mm512_loadu_si512(bk + 512 + p * 32);
        for (int i = 0; i < 8; ++i) {
          int32_t pair;
          std::memcpy(&pair, ak + i * lda + 2 * p, 4);
          const __m512bh av = (__m512bh)_mm512_set1_epi32(pair);
          acc[i][0] = _mm512_dpbf16_ps(acc[i][0], av, b0);
          acc[i][1] = _mm512_dpbf16_ps(acc[i][1], av, b1);
        }
      }
    }
    for (int i = 0; i < 8; ++i) {
      _mm512_storeu_ps(c + (r0 + i) * ldc, acc[i][0]);
      _mm512_storeu_ps(c + (r0 + i) * ldc + 16, acc[i][1]);
    }
  }
}

// An i8_pack'ed weight: int8 (Np/16, KQ + 2, 16, 4), KQ = K/4: per group of 16 output columns, its K quads
// (quad q, lane j: W_q[column j][4q .. 4q+3]), then the 16 columns' scales (fp32) and 128 · Σ_k W_q (int32).
constexpr int64_t kI8Extra = 2;

// The int8 twin of dp_block: C (32 x 32 fp32, row stride ldc) = the dequantized products of 32 staged rows
// (u8, x_q + 128, row r at a + r lda, scales rs) and the two column groups g0, g1 (each KQ quads, then scales
// and sums). (Σ_k a w − 128 Σ_k w) is exact in int32 and in fp32 (|Σ| < 2^24 for K <= 1024).
//
// acc += u8 a · s8 b by one VPDPBUSD in place: with the intrinsic, GCC 12 copied all 16 accumulators to new
// registers on every step, which made the int8 products slower than the bf16 ones.
inline __m512i dpbusd(__m512i acc, __m512i a, __m512i b) {
  asm("vpdpbusd %2, %1, %0" : "+v"(acc) : "v"(a), "v"(b));
  return acc;
}

void dp_block_i8(const uint8_t* a, int64_t lda, const float* rs, const int8_t* g0, const int8_t* g1, int64_t KQ,
                 float* c, int64_t ldc) {
  const int8_t* g[2] = {g0, g1};
  for (int r0 = 0; r0 < 32; r0 += 8) {
    __m512i acc[8][2];
    for (int i = 0; i < 8; ++i) acc[i][0] = acc[i][1] = _mm512_setzero_si512();
    const uint8_t* ar = a + r0 * lda;
    for (int64_t q = 0; q < KQ; ++q) {
      const __m512i b0 = _mm512_loadu_si512(g0 + q * 64);
      const __m512i b1 = _mm512_loadu_si512(g1 + q * 64);
      for (int i = 0; i < 8; ++i) {
        int32_t quad;
        std::memcpy(&quad, ar + i * lda + 4 * q, 4);
        const __m512i av = _mm512_set1_epi32(quad);
        acc[i][0] = dpbusd(acc[i][0], av, b0);
        acc[i][1] = dpbusd(acc[i][1], av, b1);
      }
    }
    for (int h = 0; h < 2; ++h) {  // the scales and sums are read here: live in the loop above, they spill
      const __m512 cs = _mm512_loadu_ps(g[h] + KQ * 64);
      const __m512i sums = _mm512_loadu_si512(g[h] + KQ * 64 + 64);
      for (int i = 0; i < 8; ++i) {
        const __m512 v = _mm512_cvtepi32_ps(_mm512_sub_epi32(acc[i][h], sums));
        const __m512 scale = _mm512_mul_ps(cs, _mm512_set1_ps(rs[r0 + i]));
        _mm512_storeu_ps(c + (r0 + i) * ldc + 16 * h, _mm512_mul_ps(v, scale));
      }
    }
  }
}

// One row of K values as u8 (x_q + 128) with its scale (max |v| / 127; 0 for a zero row, NaN for a row
// holding NaN or inf, so that they reach the output as the bf16 products would carry them).
inline void quantize_row(const float* v, int64_t K, uint8_t* out, float& scale) {
  __m512 mx = _mm512_setzero_ps();
  __mmask16 bad = 0;
  for (int64_t k = 0; k < K; k += 16) {
    const __m512 x = _mm512_loadu_ps(v + k);
    mx = _mm512_max_ps(mx, _mm512_abs_ps(x));
    bad |= _mm512_fpclass_ps_mask(x, 0x99);  // QNaN, SNaN, +inf, -inf
  }
  const float m = _mm512_reduce_max_ps(mx);
  scale = bad ? NAN : m / 127.f;
  const __m512 inv = _mm512_set1_ps(m > 0.f && !bad ? 127.f / m : 0.f);
  const __m512i off = _mm512_set1_epi32(128);
  for (int64_t k = 0; k < K; k += 16) {
    const __m512i q = _mm512_add_epi32(_mm512_cvtps_epi32(_mm512_mul_ps(_mm512_loadu_ps(v + k), inv)), off);
    _mm_storeu_si128(reinterpret_cast<__m128i*>(out + k), _mm512_cvtepi32_epi8(q));
  }
}

// This thread's tiles, every one 16 rows x 64 bytes (A: 16 x 32 bf16, B: 16 K pairs x 16 columns, C: 16 x 16
// fp32); released with _tile_release.
inline void load_tile_config() {
  TileConfig cfg;
  for (int t = 0; t < 8; ++t) {
    cfg.rows[t] = 16;
    cfg.colsb[t] = 64;
  }
  _tile_loadconfig(&cfg);
}

// In-register transpose of a 16 x 16 block of 32-bit elements (r[i] = row i in, column i out).
inline void transpose16(__m512i r[16]) {
  __m512i t[16];
  for (int i = 0; i < 16; i += 2) {
    t[i] = _mm512_unpacklo_epi32(r[i], r[i + 1]);
    t[i + 1] = _mm512_unpackhi_epi32(r[i], r[i + 1]);
  }
  for (int i = 0; i < 16; i += 4) {
    r[i] = _mm512_unpacklo_epi64(t[i], t[i + 2]);
    r[i + 1] = _mm512_unpackhi_epi64(t[i], t[i + 2]);
    r[i + 2] = _mm512_unpacklo_epi64(t[i + 1], t[i + 3]);
    r[i + 3] = _mm512_unpackhi_epi64(t[i + 1], t[i + 3]);
  }
  for (int i = 0; i < 16; i += 8)
    for (int j = 0; j < 4; ++j) {
      t[i + j] = _mm512_shuffle_i32x4(r[i + j], r[i + j + 4], 0x88);
      t[i + j + 4] = _mm512_shuffle_i32x4(r[i + j], r[i + j + 4], 0xdd);
    }
  for (int j = 0; j < 8; ++j) {
    r[j] = _mm512_shuffle_i32x4(t[j], t[j + 8], 0x88);
    r[j + 8] = _mm512_shuffle_i32x4(t[j], t[j + 8], 0xdd);
  }
}

// lo, hi as 32 bf16 (lo first), rounded to nearest even in one instruction, as st rounds on these CPUs (AMX
// implies AVX512-BF16).
inline __m512i bf16x32(__m512 lo, __m512 hi) { return (__m512i)_mm512_cvtne2ps_pbh(hi, lo); }
// The first / last 16 of 32 bf16 as fp32 (exact).
inline __m512 widen_lo(__m512i v) {
  return _mm512_castsi512_ps(_mm512_slli_epi32(_mm512_cvtepu16_epi32(_mm512_castsi512_si256(v)), 16));
}
inline __m512 widen_hi(__m512i v) {
  return _mm512_castsi512_ps(_mm512_slli_epi32(_mm512_cvtepu16_epi32(_mm512_extracti64x4_epi64(v, 1)), 16));
}

// 32 bf16 of row n from column k0 of src (R, K): bf16 as stored, or fp32 rounded, or relu(src a + s) with a
// norm unit's per-channel affine (a, s of K each), rounded as norm_act stores it.
template <typename T>
__m512i load32(const T* src, int64_t K, int64_t n, int64_t k0, const float* a, const float* s) {
  if constexpr (std::is_same_v<T, uint16_t>) {
    if (a == nullptr) return _mm512_loadu_si512(src + n * K + k0);
  }
  __m512 v[2];
  for (int h = 0; h < 2; ++h) {
    v[h] = ld(src + n * K + k0 + 16 * h, (__mmask16)0xFFFF);
    if (a != nullptr) v[h] = affine_relu(v[h], _mm512_loadu_ps(a + k0 + 16 * h), _mm512_loadu_ps(s + k0 + 16 * h));
  }
  return bf16x32(v[0], v[1]);
}

// W = src (n_out = R rows, K columns; see load32): a tile row i holds the K pair i of 16 output columns, so
// each 16 x 16 block of 32-bit K pairs is transposed. Rows past R are zero.
template <typename T>
void pack_rows(const T* src, int64_t R, int64_t K, uint16_t* dst, const float* a = nullptr,
               const float* s = nullptr) {
  const int64_t NB = round32(R) / 16, KB = K / 32;
  corrmamba::parallel_for(0, KB * NB, 16, [&](int64_t lo, int64_t hi) {
    for (int64_t t = lo; t < hi; ++t) {
      const int64_t kb = t / NB, nb = t % NB;
      __m512i r[16];
      for (int c = 0; c < 16; ++c) {
        const int64_t n = nb * 16 + c;
        r[c] = n < R ? load32(src, K, n, kb * 32, a, s) : _mm512_setzero_si512();
      }
      transpose16(r);
      uint16_t* out = dst + t * 16 * 32;
      for (int i = 0; i < 16; ++i) _mm512_storeu_si512(out + i * 32, r[i]);
    }
  });
}

// 16 values of a row (masked) as fp32 (f: bf16 widened, fp32 as it is) and as bf16 in the low half of 32-bit
// lanes (e: fp32 rounded to nearest even).
inline void row16(const uint16_t* p, __mmask16 m, __m512& f, __m512i& e) {
  e = _mm512_cvtepu16_epi32(_mm256_maskz_loadu_epi16(m, p));
  f = _mm512_castsi512_ps(_mm512_slli_epi32(e, 16));
}
inline void row16(const float* p, __mmask16 m, __m512& f, __m512i& e) {
  f = ld(p, m);
  e = _mm512_cvtepu16_epi32((__m256i)_mm512_cvtneps_pbh(f));
}

// Rows ra and rb (nullptr: zeros), 16 columns (masked), as one bf16 pair (ra[i], rb[i]) per 32-bit lane: a
// tile's K pairs; fa, fb: the two rows as fp32.
template <typename T>
inline __m512i row_pair(const T* ra, const T* rb, __mmask16 m, __m512& fa, __m512& fb) {
  __m512i ea = _mm512_setzero_si512(), eb = ea;
  fa = fb = _mm512_setzero_ps();
  if (ra != nullptr) row16(ra, m, fa, ea);
  if (rb != nullptr) row16(rb, m, fb, eb);
  return _mm512_or_si512(ea, _mm512_slli_epi32(eb, 16));
}

// W = srcᵀ (n_out = D columns of src, K rows, the first R of them from src (R, D), the rest zero): a tile row
// is two consecutive src rows interleaved, no transpose.
void pack_cols(const uint16_t* src, int64_t R, int64_t D, int64_t K, uint16_t* dst) {
  const int64_t NB = round32(D) / 16, KB = K / 32;
  corrmamba::parallel_for(0, KB * NB, 16, [&](int64_t lo, int64_t hi) {
    for (int64_t t = lo; t < hi; ++t) {
      const int64_t kb = t / NB, nb = t % NB, c0 = nb * 16;
      const __mmask16 m = c0 < D ? tail(D - c0) : (__mmask16)0;
      uint16_t* out = dst + t * 16 * 32;
      for (int i = 0; i < 16; ++i) {
        const int64_t k = kb * 32 + 2 * i;
        __m512 fa, fb;
        _mm512_storeu_si512(out + i * 32, row_pair(k < R ? src + k * D + c0 : nullptr,
                                                   k + 1 < R ? src + (k + 1) * D + c0 : nullptr, m, fa, fb));
      }
    }
  });
}

// What the epilogue does besides y = x Wᵀ + bias (+ add), for the rows of one run (one set).
// - row_scale: each output row's products times row_scale[r] first (a softmax's normalization, folded into
//   the GEMM that consumes its unnormalized exponentials).
// - mom: per row block, fp32 sums of the stored outputs and of their squares over the rows below mom_rows,
//   (blocks, 2, Np): the moments of the next norm unit, taken while the tile is in registers.
// - softmax_n >= 0: each output row is exp(v - max) of v = x Wᵀ + bias over its first softmax_n columns (the
//   rest 0), unnormalized, and row_inv[r] = 1 / (the sum of the stored values), from the fp32 accumulators
//   of a whole row block (32 x Np floats of scratch); add is unused. The consumer scales by row_inv.
// - add_row: add's row r plus add_row[r] (fp32) is added, that sum rounded to fp32 first (a per-row bias on
//   the residual, as a separate fp32 add would make it, without writing that sum).
struct Epilogue {
  const float* row_scale = nullptr;
  const float* add_row = nullptr;
  float* mom = nullptr;
  int64_t mom_rows = 0;
  int64_t softmax_n = -1;
  float* row_inv = nullptr;
};

// One thread's row blocks [b0, b1): A tiles 4/5 (rows 0-15 / 16-31), B tiles 6/7, accumulators 0-3.
// The bias (fp32 or bf16, as the layer holds it), 16 lanes from column c0.
struct Bias {
  const void* p = nullptr;
  bool bf16 = false;
  __m512 at(int64_t c0, __mmask16 m) const {
    if (p == nullptr) return _mm512_setzero_ps();
    return bf16 ? ld(static_cast<const uint16_t*>(p) + c0, m) : ld(static_cast<const float*>(p) + c0, m);
  }
};

// The A operand: rows of x, bf16 as the tiles read them, or fp32 rounded to bf16 while a row block is staged;
// with a norm unit's per-set, per-channel affine (a, s: (sets, K) fp32), relu(x a + s) is staged instead, so
// the unit's output is never written to memory. Staging computes exactly what the separate ops store.
struct AOperand {
  const void* x = nullptr;
  bool f32 = false;
  const float* a = nullptr;
  const float* s = nullptr;
  int64_t rows_per_set = 1;  // rows of one set of x, whose affine is that set's
  bool staged() const { return f32 || a != nullptr; }
  // 32 lanes a step (K % 32 == 0), as amx_pack stages its rows (load32).
  template <typename T>
  void stage_rows(const T* src, int64_t r0, int64_t rows, int64_t K, uint16_t* out) const {
    for (int64_t i = 0; i < rows; ++i) {
      const int64_t set = (r0 + i) / rows_per_set;
      const float* ar = a != nullptr ? a + set * K : nullptr;
      const float* sr = a != nullptr ? s + set * K : nullptr;
      for (int64_t c0 = 0; c0 < K; c0 += 32)
        _mm512_storeu_si512(out + i * K + c0, load32(src, K, r0 + i, c0, ar, sr));
    }
  }
  // The 32 x K bf16 block of rows r0.. (rows of them, zeros after) for the tiles: x itself where it can be.
  const uint16_t* block(int64_t r0, int64_t rows, int64_t K, uint16_t*& stage) const {
    if (!staged() && rows == 32) return static_cast<const uint16_t*>(x) + r0 * K;
    if (stage == nullptr) stage = static_cast<uint16_t*>(std::aligned_alloc(64, 32 * K * 2));
    if (rows < 32) std::memset(stage + rows * K, 0, (32 - rows) * K * 2);
    if (!staged())
      std::memcpy(stage, static_cast<const uint16_t*>(x) + r0 * K, rows * K * 2);
    else if (f32)
      stage_rows(static_cast<const float*>(x), r0, rows, K, stage);
    else
      stage_rows(static_cast<const uint16_t*>(x), r0, rows, K, stage);
    return stage;
  }
  // The block of rows r0.. for dp_block_i8: each row, the bf16 values block stages, quantized by quantize_row
  // into stage (32 x K u8), its scale into rs (32); rows past ``rows`` are x_q = 0 with scale 0. vals: K floats
  // of scratch. Allocated on first use, freed by the caller.
  const uint8_t* block_i8(int64_t r0, int64_t rows, int64_t K, uint8_t*& stage, float*& vals, float* rs) const {
    if (stage == nullptr) {
      stage = static_cast<uint8_t*>(std::aligned_alloc(64, 32 * K));
      vals = static_cast<float*>(std::aligned_alloc(64, K * 4));
    }
    for (int64_t i = 0; i < rows; ++i) {
      const int64_t set = (r0 + i) / rows_per_set;
      const float* ar = a != nullptr ? a + set * K : nullptr;
      const float* sr = a != nullptr ? s + set * K : nullptr;
      for (int64_t k = 0; k < K; k += 32) {  // load32: the bf16 values block stages, widened to fp32
        const __m512i v = f32 ? load32(static_cast<const float*>(x), K, r0 + i, k, ar, sr)
                              : load32(static_cast<const uint16_t*>(x), K, r0 + i, k, ar, sr);
        _mm512_storeu_ps(vals + k, widen_lo(v));
        _mm512_storeu_ps(vals + k + 16, widen_hi(v));
      }
      quantize_row(vals, K, stage + i * K, rs[i]);
    }
    for (int64_t i = rows; i < 32; ++i) {
      std::memset(stage + i * K, 128, K);
      rs[i] = 0.f;
    }
    return stage;
  }
};

// The addend's 16 lanes at o (masked by m), plus output row r's add_row value where one is given: the fp32
// sum that a separate add of the row value would store.
template <typename AddT>
inline __m512 addend(const AddT* add, int64_t o, __mmask16 m, const Epilogue& ep, int64_t r) {
  const __m512 a = ld(add + o, m);
  return ep.add_row != nullptr ? _mm512_add_ps(a, _mm512_set1_ps(ep.add_row[r])) : a;
}

// The plain epilogue of one 32 x 32 output block with bf16 output and both 16-column halves inside the
// output: each row's two halves rounded by one conversion and stored by one 64-byte store. The same values
// as the per-half loop in gemm_blocks (same operations per lane, same rounding, same moment order).
template <typename AddT>
void bf16_epilogue_pair(const float* acc, Bias bias, const AddT* add, uint16_t* y, int64_t r0, int64_t rows,
                        int64_t N, int64_t n0, int64_t blk, int64_t Np, const Epilogue& ep) {
  const __m512 bv0 = bias.at(n0, (__mmask16)0xFFFF), bv1 = bias.at(n0 + 16, (__mmask16)0xFFFF);
  __m512 s1a = _mm512_setzero_ps(), s2a = s1a, s1b = s1a, s2b = s1a;
  for (int64_t r = 0; r < rows; ++r) {
    __m512 v0 = _mm512_load_ps(acc + r * 32), v1 = _mm512_load_ps(acc + r * 32 + 16);
    if (ep.row_scale != nullptr) {
      const __m512 sc = _mm512_set1_ps(ep.row_scale[r0 + r]);
      v0 = _mm512_mul_ps(v0, sc);
      v1 = _mm512_mul_ps(v1, sc);
    }
    v0 = _mm512_add_ps(v0, bv0);
    v1 = _mm512_add_ps(v1, bv1);
    const int64_t o = (r0 + r) * N + n0;
    if (add) {
      if (std::is_same_v<AddT, uint16_t>) {  // the product as stored, then the add (see gemm_blocks)
        v0 = rounded(y, v0);
        v1 = rounded(y, v1);
      }
      v0 = _mm512_add_ps(v0, addend(add, o, (__mmask16)0xFFFF, ep, r0 + r));
      v1 = _mm512_add_ps(v1, addend(add, o + 16, (__mmask16)0xFFFF, ep, r0 + r));
    }
    const __m512i packed = bf16x32(v0, v1);
    if (ep.mom != nullptr && r0 + r < ep.mom_rows) {  // the values stored
      const __m512 q0 = widen_bf16(_mm512_castsi512_si256(packed));
      const __m512 q1 = widen_bf16(_mm512_extracti64x4_epi64(packed, 1));
      s1a = _mm512_add_ps(s1a, q0);
      s2a = _mm512_fmadd_ps(q0, q0, s2a);
      s1b = _mm512_add_ps(s1b, q1);
      s2b = _mm512_fmadd_ps(q1, q1, s2b);
    }
    _mm512_storeu_si512(y + o, packed);
  }
  if (ep.mom != nullptr) {
    _mm512_storeu_ps(ep.mom + blk * 2 * Np + n0, s1a);
    _mm512_storeu_ps(ep.mom + (blk * 2 + 1) * Np + n0, s2a);
    _mm512_storeu_ps(ep.mom + blk * 2 * Np + n0 + 16, s1b);
    _mm512_storeu_ps(ep.mom + (blk * 2 + 1) * Np + n0 + 16, s2b);
  }
}

// wp: amx_pack'ed bf16 tiles, or with i8 an i8_pack'ed weight (dp_block_i8, never on tiles).
template <typename AddT, typename OutT>
void gemm_blocks(const AOperand& x, const void* wv, bool i8, Bias bias, const AddT* add, OutT* y, int64_t R,
                 int64_t K, int64_t N, int64_t b0, int64_t b1, const Epilogue& ep) {
  const int64_t softmax_n = ep.softmax_n, mom_rows = ep.mom_rows;
  float* mom = ep.mom;
  const bool tiles = use_amx() && !i8;
  if (tiles) load_tile_config();
  const int64_t Np = round32(N), NB = Np / 16, KB = K / 32, KQ = K / 4;
  const auto* wp = static_cast<const uint16_t*>(wv);
  const auto* w8 = static_cast<const int8_t*>(wv);
  alignas(64) float acc[32 * 32];
  alignas(64) float rs[32];
  uint16_t* stage = nullptr;  // a last block of fewer than 32 rows, zero-padded
  uint8_t* stage8 = nullptr;  // int8: every block, quantized
  float* vals = nullptr;
  float* rowbuf = softmax_n >= 0 ? static_cast<float*>(std::aligned_alloc(64, 32 * Np * 4)) : nullptr;
  for (int64_t blk = b0; blk < b1; ++blk) {
    const int64_t r0 = blk * 32, rows = R - r0 < 32 ? R - r0 : 32;
    const uint16_t* a = i8 ? nullptr : x.block(r0, rows, K, stage);
    const uint8_t* a8 = i8 ? x.block_i8(r0, rows, K, stage8, vals, rs) : nullptr;
    for (int64_t n0 = 0; n0 < Np; n0 += 32) {
      const uint16_t* b = wp + (n0 / 16) * 16 * 32;
      if (i8) {
        const int8_t* g0 = w8 + (n0 / 16) * (KQ + kI8Extra) * 64;
        if (rowbuf != nullptr) {
          dp_block_i8(a8, K, rs, g0, g0 + (KQ + kI8Extra) * 64, KQ, rowbuf + n0, Np);
          continue;
        }
        dp_block_i8(a8, K, rs, g0, g0 + (KQ + kI8Extra) * 64, KQ, acc, 32);
      } else if (!tiles) {
        if (rowbuf != nullptr) {
          dp_block(a, K, 32, b, NB * 16 * 32, KB, rowbuf + n0, Np);
          continue;
        }
        dp_block(a, K, 32, b, NB * 16 * 32, KB, acc, 32);
      } else {
      _tile_zero(0);
      _tile_zero(1);
      _tile_zero(2);
      _tile_zero(3);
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
      if (rowbuf != nullptr) {
        _tile_stored(0, rowbuf + n0, Np * 4);
        _tile_stored(1, rowbuf + n0 + 16, Np * 4);
        _tile_stored(2, rowbuf + 16 * Np + n0, Np * 4);
        _tile_stored(3, rowbuf + 16 * Np + n0 + 16, Np * 4);
        continue;
      }
      _tile_stored(0, acc, 128);
      _tile_stored(1, acc + 16, 128);
      _tile_stored(2, acc + 16 * 32, 128);
      _tile_stored(3, acc + 16 * 32 + 16, 128);
      }
      if constexpr (std::is_same_v<OutT, uint16_t>) {
        if (n0 + 32 <= N) {
          bf16_epilogue_pair(acc, bias, add, y, r0, rows, N, n0, blk, Np, ep);
          continue;
        }
      }
      for (int64_t h = 0; h < 2; ++h) {
        const int64_t c0 = n0 + 16 * h;
        if (c0 >= N) break;
        const __mmask16 m = tail(N - c0);
        const __m512 bv = bias.at(c0, m);
        __m512 s1 = _mm512_setzero_ps(), s2 = _mm512_setzero_ps();
        for (int64_t r = 0; r < rows; ++r) {
          __m512 v = _mm512_load_ps(acc + r * 32 + 16 * h);
          if (ep.row_scale != nullptr) v = _mm512_mul_ps(v, _mm512_set1_ps(ep.row_scale[r0 + r]));
          v = _mm512_add_ps(v, bv);
          const int64_t o = (r0 + r) * N + c0;
          if (add) {
            // A bf16 sum of bf16 operands: the product as the layer stores it, then the add (a separate
            // bf16 add's values, without its pass over memory).
            if (std::is_same_v<AddT, uint16_t> && std::is_same_v<OutT, uint16_t>) v = rounded(y, v);
            v = _mm512_add_ps(v, addend(add, o, m, ep, r0 + r));
          }
          if (mom != nullptr && r0 + r < mom_rows) {
            const __m512 q = rounded(y, v);  // the value stored
            s1 = _mm512_add_ps(s1, q);
            s2 = _mm512_fmadd_ps(q, q, s2);
          }
          st(y + o, v, m);
        }
        if (mom != nullptr) {
          _mm512_storeu_ps(mom + blk * 2 * Np + c0, s1);
          _mm512_storeu_ps(mom + (blk * 2 + 1) * Np + c0, s2);
        }
      }
    }
    if (rowbuf != nullptr)
      for (int64_t r = 0; r < rows; ++r) {
        // The bias and the row's maximum over its first softmax_n columns in one pass.
        float* row = rowbuf + r * Np;
        __m512 mx = _mm512_set1_ps(-INFINITY);
        for (int64_t c0 = 0; c0 < N; c0 += 16) {
          const __mmask16 m = tail(N - c0);
          const __mmask16 valid = c0 < softmax_n ? tail(softmax_n - c0) & m : (__mmask16)0;
          __m512 v = ld(row + c0, m);
          if (bias.p != nullptr) {
            v = _mm512_add_ps(v, bias.at(c0, m));
            st(row + c0, v, m);
          }
          mx = _mm512_mask_max_ps(mx, valid, mx, v);
        }
        ep.row_inv[r0 + r] = exp_row(row, _mm512_reduce_max_ps(mx), softmax_n < N ? softmax_n : N, N, y + (r0 + r) * N);
      }
  }
  std::free(stage);
  std::free(stage8);
  std::free(vals);
  std::free(rowbuf);
  if (tiles) _tile_release();
}

template <typename AddT, typename OutT>
void amx_gemm(const AOperand& x, const void* wp, bool i8, Bias bias, const AddT* add, OutT* y, int64_t R,
              int64_t K, int64_t N, const Epilogue& ep = Epilogue()) {
  const int64_t blocks = (R + 31) / 32;
  // ~64 rows x 128 outputs per grain: small GEMMs stay on one thread (no parallel region to wake). A row
  // block costs at least a 128-wide one (its staging and tile loads do not shrink with N): the one-output
  // heads at 2000 rows took 60-90 µs on one thread.
  const int64_t width = std::max<int64_t>(N, 128);
  const int64_t grain = std::max<int64_t>(1, (2 * 64 * 128 * 128) / std::max<int64_t>(1, 32 * K * width));
  corrmamba::parallel_for(0, blocks, grain, [&](int64_t b0, int64_t b1) {
    gemm_blocks(x, wp, i8, bias, add, y, R, K, N, b0, b1, ep);
  });
}

// Packs each matrix of src (R, D) or (B, R, D), bf16, into tiles of a weight with n_out outputs and K inputs,
// one (KB, NB, 16, 32) block per matrix, by pack(matrix, out).
template <typename Pack>
at::Tensor pack_batched(const at::Tensor& src_in, int64_t n_out, int64_t K, Pack pack) {
  TORCH_CHECK(bf16_gemm_available(), "amx packing: AVX512_BF16 or AMX-BF16 is above the ISA level");
  TORCH_CHECK(src_in.device().is_cpu() && (src_in.dim() == 2 || src_in.dim() == 3),
              "src must be a CPU matrix or batch of matrices");
  auto src = src_in.contiguous();
  const int64_t B = src.dim() == 3 ? src.size(0) : 1, per = src.size(-2) * src.size(-1);
  const int64_t tiles = K / 32 * (round32(n_out) / 16) * 16 * 32;
  std::vector<int64_t> shape = {K / 32, round32(n_out) / 16, 16, 32};
  if (src.dim() == 3) shape.insert(shape.begin(), B);
  auto out = at::empty(shape, src.options().dtype(at::kBFloat16));
  for (int64_t b = 0; b < B; ++b) {
    auto* o = reinterpret_cast<uint16_t*>(out.data_ptr()) + b * tiles;
    if (src.scalar_type() == at::kFloat)
      pack(src.data_ptr<float>() + b * per, o, b);
    else
      pack(reinterpret_cast<const uint16_t*>(src.data_ptr()) + b * per, o, b);
  }
  return out;
}

}  // namespace

at::Tensor amx_pack(const at::Tensor& w, const c10::optional<at::Tensor>& pre_a, const c10::optional<at::Tensor>& pre_s) {
  // Weights of any float dtype, rounded to nearest even; fp32 and bf16 are read as they are.
  auto src = w.scalar_type() == at::kFloat || w.scalar_type() == at::kBFloat16 ? w : w.to(at::kFloat);
  const int64_t R = src.size(-2), K = src.size(-1);
  TORCH_CHECK(K % 32 == 0 && K > 0 && R > 0, "amx_pack: K must be a positive multiple of 32, got ", K);
  const bool pre = pre_a.has_value() && pre_a->defined();
  const int64_t B = src.dim() == 3 ? src.size(0) : 1;
  TORCH_CHECK(pre == (pre_s.has_value() && pre_s->defined()), "amx_pack: pre_a and pre_s go together");
  if (pre)
    TORCH_CHECK(pre_a->scalar_type() == at::kFloat && pre_s->scalar_type() == at::kFloat && pre_a->is_contiguous() &&
                    pre_s->is_contiguous() && pre_a->numel() == B * K && pre_s->numel() == B * K,
                "pre_a and pre_s must be contiguous fp32 with one K-vector per matrix");
  const float* a = pre ? pre_a->data_ptr<float>() : nullptr;
  const float* s = pre ? pre_s->data_ptr<float>() : nullptr;
  return pack_batched(src, R, K, [&](const auto* in, uint16_t* out, int64_t b) {
    pack_rows(in, R, K, out, a ? a + b * K : nullptr, s ? s + b * K : nullptr);
  });
}

at::Tensor amx_pack_t(const at::Tensor& src, int64_t K) {
  TORCH_CHECK(src.dim() >= 2, "amx_pack_t: src must be (R, D) or (B, R, D)");
  const int64_t R = src.size(-2), D = src.size(-1);
  TORCH_CHECK(K % 32 == 0 && K >= R && D > 0, "amx_pack_t: K must be a multiple of 32 and >= the rows of src");
  TORCH_CHECK(src.scalar_type() == at::kBFloat16, "amx_pack_t: src must be bf16");
  return pack_batched(src, D, K, [&](const auto* in, uint16_t* out, int64_t) {
    if constexpr (std::is_same_v<std::decay_t<decltype(*in)>, uint16_t>) pack_cols(in, R, D, K, out);
  });
}

at::Tensor i8_pack(const at::Tensor& w_in) {
  TORCH_CHECK(int8_gemm_available(), "i8_pack: the int8 GEMMs need AVX512_VNNI and AVX512_BF16 (CPU or ISA cap)");
  TORCH_CHECK(w_in.dim() == 2 && w_in.is_floating_point(), "i8_pack: w must be a float matrix (n_out, K)");
  const at::Tensor w = w_in.to(at::kFloat).contiguous();
  const int64_t R = w.size(0), K = w.size(1), Np = round32(R), KQ = K / 4;
  TORCH_CHECK(K % 32 == 0 && K > 0 && R > 0, "i8_pack: K must be a positive multiple of 32, got ", K);
  TORCH_CHECK(K <= 1024, "i8_pack: K must be at most 1024 (the dequantized sums are exact in fp32 there), got ", K);
  TORCH_CHECK(at::isfinite(w).all().item<bool>(), "i8_pack: w must be finite");
  at::Tensor out = at::zeros({Np / 16, KQ + kI8Extra, 16, 4}, w.options().dtype(at::kChar));
  auto* o = out.data_ptr<int8_t>();
  const float* src = w.data_ptr<float>();
  for (int64_t c = 0; c < R; ++c) {
    const float* row = src + c * K;
    float m = 0.f;
    for (int64_t k = 0; k < K; ++k) m = std::max(m, std::fabs(row[k]));
    const float inv = m > 0.f ? 127.f / m : 0.f;
    int8_t* grp = o + (c / 16) * (KQ + kI8Extra) * 64;
    const int64_t lane = c % 16;
    int32_t sum = 0;
    for (int64_t k = 0; k < K; ++k) {
      const auto q = static_cast<int8_t>(std::max(-127.f, std::min(127.f, std::nearbyint(row[k] * inv))));
      grp[(k / 4) * 64 + lane * 4 + k % 4] = q;
      sum += q;
    }
    const float scale = m / 127.f;
    const int32_t sum128 = 128 * sum;
    std::memcpy(grp + KQ * 64 + lane * 4, &scale, 4);
    std::memcpy(grp + (KQ + 1) * 64 + lane * 4, &sum128, 4);
  }
  return out;
}

using OptT = c10::optional<at::Tensor>;

namespace {

// One chunk of rows [r0, r0 + rows) of the weight gradient dW = gyᵀ x (gy (R, O), x (R, I)): its partial
// (Op, Ip) product into part and its column sums of gy (the bias gradient) into bpart (Op). The chunk is
// staged once: gyᵀ as A tiles (16 outputs x 32 rows, abuf[kc][ob]) by one 16 x 16 transpose of row-pair words,
// x as B tiles of row pairs (bbuf[kc][ib]); rows past R and columns past O, I are zero.
template <typename G, typename X>
void grad_weight_chunk(const G* gy, const X* x, int64_t O, int64_t I, int64_t r0, int64_t rows, uint16_t* abuf,
                       uint16_t* bbuf, float* part, float* bpart) {
  const int64_t Op = round32(O), Ip = round32(I), OB = Op / 16, IB = Ip / 16, KC = (rows + 31) / 32;
  for (int64_t kc = 0; kc < KC; ++kc) {
    for (int64_t ob = 0; ob < OB; ++ob) {
      const int64_t o0 = ob * 16;
      const __mmask16 m = o0 < O ? tail(O - o0) : (__mmask16)0;
      __m512 bsum = _mm512_setzero_ps();  // rows summed in order, as gy holds them
      __m512i v[16];
      for (int p = 0; p < 16; ++p) {  // v[p]: rows 2p and 2p + 1 as bf16 pairs, one 32-bit word per output
        const int64_t r = kc * 32 + 2 * p;
        __m512 fa, fb;
        v[p] = row_pair(r < rows ? gy + (r0 + r) * O + o0 : nullptr,
                        r + 1 < rows ? gy + (r0 + r + 1) * O + o0 : nullptr, m, fa, fb);
        bsum = _mm512_add_ps(_mm512_add_ps(bsum, fa), fb);
      }
      transpose16(v);  // v[j]: output o0 + j over the 32 rows, in order: the A tile's row j
      uint16_t* out = abuf + (kc * OB + ob) * 16 * 32;
      for (int j = 0; j < 16; ++j) _mm512_storeu_si512(out + j * 32, v[j]);
      _mm512_storeu_ps(bpart + o0, _mm512_add_ps(_mm512_loadu_ps(bpart + o0), bsum));
    }
    for (int64_t ib = 0; ib < IB; ++ib) {
      const int64_t i0 = ib * 16;
      const __mmask16 m = i0 < I ? tail(I - i0) : (__mmask16)0;
      uint16_t* out = bbuf + (kc * IB + ib) * 16 * 32;
      for (int kp = 0; kp < 16; ++kp) {
        const int64_t r = kc * 32 + 2 * kp;
        __m512 fa, fb;
        _mm512_storeu_si512(out + kp * 32, row_pair(r < rows ? x + (r0 + r) * I + i0 : nullptr,
                                                    r + 1 < rows ? x + (r0 + r + 1) * I + i0 : nullptr, m, fa, fb));
      }
    }
  }
  for (int64_t ob = 0; ob < OB; ob += 2)
    for (int64_t ib = 0; ib < IB; ib += 2) {
      float* c = part + ob * 16 * Ip + ib * 16;
      if (!use_amx()) {  // A rows: 16 outputs a tile, the two tiles adjacent (row stride 32)
        dp_block(abuf + ob * 16 * 32, 32, OB * 16 * 32, bbuf + ib * 16 * 32, IB * 16 * 32, KC, c, Ip);
        continue;
      }
      _tile_zero(0);
      _tile_zero(1);
      _tile_zero(2);
      _tile_zero(3);
      for (int64_t kc = 0; kc < KC; ++kc) {
        _tile_loadd(4, abuf + (kc * OB + ob) * 16 * 32, 64);
        _tile_loadd(5, abuf + (kc * OB + ob + 1) * 16 * 32, 64);
        _tile_loadd(6, bbuf + (kc * IB + ib) * 16 * 32, 64);
        _tile_loadd(7, bbuf + (kc * IB + ib + 1) * 16 * 32, 64);
        _tile_dpbf16ps(0, 4, 6);
        _tile_dpbf16ps(1, 4, 7);
        _tile_dpbf16ps(2, 5, 6);
        _tile_dpbf16ps(3, 5, 7);
      }
      _tile_stored(0, c, Ip * 4);
      _tile_stored(1, c + 16, Ip * 4);
      _tile_stored(2, c + 16 * Ip, Ip * 4);
      _tile_stored(3, c + 16 * Ip + 16, Ip * 4);
    }
}

constexpr int64_t kGradRows = 512;  // rows per chunk: its staged operands (~2 x 128 KB at 128 wide) stay in L2

}  // namespace

// The weight and bias gradients of y = x Wᵀ + b: [gyᵀ x (O, I), Σ_r gy[r] (O)], fp32, from gy (R, O) and
// x (R, I), each fp32 or bf16 (rounded to bf16 for the tiles; the bias sums take gy as it is). Chunks of
// kGradRows rows make partials that are summed in chunk order, so the result does not depend on the thread
// count.
std::vector<at::Tensor> amx_grad_weight(const at::Tensor& gy_in, const at::Tensor& x_in) {
  TORCH_CHECK(bf16_gemm_available(), "amx_grad_weight: AVX512_BF16 or AMX-BF16 is above the ISA level");
  TORCH_CHECK(gy_in.dim() == 2 && x_in.dim() == 2 && gy_in.size(0) == x_in.size(0) && gy_in.is_cpu() &&
                  x_in.is_cpu(), "amx_grad_weight: gy (R, O) and x (R, I) CPU matrices");
  for (const auto* t : {&gy_in, &x_in})
    TORCH_CHECK(t->scalar_type() == at::kFloat || t->scalar_type() == at::kBFloat16,
                "amx_grad_weight: fp32 or bf16 operands");
  auto gy = gy_in.contiguous(), x = x_in.contiguous();
  const int64_t R = gy.size(0), O = gy.size(1), I = x.size(1), Op = round32(O), Ip = round32(I);
  const int64_t chunks = std::max<int64_t>(1, (R + kGradRows - 1) / kGradRows);
  std::vector<float> part(static_cast<size_t>(chunks * Op * Ip)), bpart(static_cast<size_t>(chunks * Op), 0.f);
  corrmamba::parallel_for(0, chunks, 1, [&](int64_t c0, int64_t c1) {
    const bool tiles = use_amx();
    if (tiles) load_tile_config();
    const int64_t rows_max = std::max<int64_t>(32, std::min<int64_t>(kGradRows, round32(R)));
    auto* abuf = static_cast<uint16_t*>(std::aligned_alloc(64, rows_max * Op * 2));
    auto* bbuf = static_cast<uint16_t*>(std::aligned_alloc(64, rows_max * Ip * 2));
    for (int64_t c = c0; c < c1; ++c) {
      const int64_t r0 = c * kGradRows, rows = std::min<int64_t>(kGradRows, R - r0);
      float* p = part.data() + c * Op * Ip;
      float* bp = bpart.data() + c * Op;
      if (rows <= 0) {
        std::memset(p, 0, Op * Ip * 4);
        continue;
      }
      auto run = [&](const auto* g, const auto* xs) { grad_weight_chunk(g, xs, O, I, r0, rows, abuf, bbuf, p, bp); };
      const bool gf = gy.scalar_type() == at::kFloat, xf = x.scalar_type() == at::kFloat;
      const auto* gb16 = reinterpret_cast<const uint16_t*>(gy.data_ptr());
      const auto* xb16 = reinterpret_cast<const uint16_t*>(x.data_ptr());
      if (gf && xf) run(gy.data_ptr<float>(), x.data_ptr<float>());
      else if (gf) run(gy.data_ptr<float>(), xb16);
      else if (xf) run(gb16, x.data_ptr<float>());
      else run(gb16, xb16);
    }
    std::free(abuf);
    std::free(bbuf);
    if (tiles) _tile_release();
  });
  auto gw = at::empty({O, I}, gy.options().dtype(at::kFloat));
  auto gb = at::empty({O}, gy.options().dtype(at::kFloat));
  float* w = gw.data_ptr<float>();
  for (int64_t o = 0; o < O; ++o)
    for (int64_t i0 = 0; i0 < I; i0 += 16) {
      const __mmask16 m = tail(I - i0);
      __m512 acc = _mm512_setzero_ps();
      for (int64_t c = 0; c < chunks; ++c) acc = _mm512_add_ps(acc, ld(part.data() + (c * Op + o) * Ip + i0, m));
      st(w + o * I + i0, acc, m);
    }
  float* b = gb.data_ptr<float>();
  for (int64_t o = 0; o < O; ++o) {
    float acc = 0.f;
    for (int64_t c = 0; c < chunks; ++c) acc += bpart[c * Op + o];
    b[o] = acc;
  }
  return {gw, gb};
}


// moments: also the per-set mean and variance (sets, 1, n_out) of the output as stored, over the first
// moments_lengths[b] rows of each set (all rows when absent), in masked_moments' layout: [y, mean, var].
// softmax_lengths (one count per set): the unnormalized softmax epilogue, and [y, row_inv (sets, rows)].
// row_scale (sets, rows): each output row's products scaled first (a row_inv of the GEMM that made x).
// add_row (rows): a per-row value added to add (the same for every set).
std::vector<at::Tensor> amx_linear_impl(const at::Tensor& x, const at::Tensor& packed, int64_t n_out,
                                        const OptT& bias, const OptT& add, bool out_bf16, const OptT& softmax_lengths,
                                        const OptT& pre_a, const OptT& pre_s, bool moments,
                                        const OptT& moments_lengths,
                                        const OptT& row_scale, const OptT& add_row = c10::nullopt) {
  TORCH_CHECK(bf16_gemm_available(), "amx_linear: AVX512_BF16 or AMX-BF16 is above the ISA level");
  TORCH_CHECK(x.device().is_cpu() && (x.scalar_type() == at::kBFloat16 || x.scalar_type() == at::kFloat) &&
                  x.is_contiguous() && x.dim() >= 2, "x must be a contiguous bf16 or fp32 CPU tensor (..., K)");
  TORCH_CHECK(x.size(-2) > 0, "amx_linear: x has no rows");  // (its sets are counted per row below)
  const int64_t K = x.size(-1), Np = round32(n_out);
  // One weight for all rows (packed (K/32, Np/16, 16, 32)), or one per set (B, ...): then x is (B, M, K), or
  // one (M, K) matrix shared by every set (a layer's weight times per-set operands), and y is (B, M, n_out).
  const bool per_set = packed.dim() == 5;
  const bool shared_x = per_set && x.dim() == 2;
  const bool softmax = softmax_lengths.has_value() && softmax_lengths->defined();
  TORCH_CHECK(!(softmax && moments), "amx_linear: softmax and moments are exclusive");
  // A per-set softmax or moments length also splits a shared weight's rows by set.
  const int64_t sets = per_set ? packed.size(0) : ((softmax || moments) && x.dim() == 3 ? x.size(0) : 1);
  const bool i8 = packed.scalar_type() == at::kChar;
  if (i8)
    TORCH_CHECK(int8_gemm_available() && packed.is_contiguous() && packed.dim() == 4 && packed.size(0) * 16 == Np &&
                    packed.size(1) == K / 4 + kI8Extra && packed.size(2) == 16 && packed.size(3) == 4,
                "an int8 packed weight must come from i8_pack of a (", n_out, ", ", K, ") weight, on a CPU with "
                "AVX512_VNNI");
  TORCH_CHECK(i8 || packed.scalar_type() == at::kBFloat16 && packed.is_contiguous() && (packed.dim() == 4 || per_set) &&
                  packed.size(-4) * 32 == K && packed.size(-3) * 16 == Np && packed.size(-2) == 16 &&
                  packed.size(-1) == 32 && (!per_set || shared_x || (x.dim() == 3 && x.size(0) == sets)),
              "packed must come from amx_pack of a (", n_out, ", ", K, ") weight (one per set when 5-d)");
  const int64_t rows = shared_x ? x.size(0) : x.numel() / std::max<int64_t>(K, 1) / sets;
  // x's sets (its leading dimensions) as the prologue's affine sees them.
  const int64_t x_sets = shared_x ? 1 : x.numel() / std::max<int64_t>(K, 1) / x.size(-2);
  const bool pre = pre_a.has_value() && pre_a->defined();
  TORCH_CHECK(pre == (pre_s.has_value() && pre_s->defined()), "amx_linear: pre_a and pre_s go together");
  if (pre)
    TORCH_CHECK(pre_a->scalar_type() == at::kFloat && pre_s->scalar_type() == at::kFloat && pre_a->is_contiguous() &&
                    pre_s->is_contiguous() && pre_a->numel() == x_sets * K && pre_s->numel() == x_sets * K,
                "pre_a and pre_s must be contiguous fp32 with one K-vector per set of x");
  Bias bp;
  if (bias.has_value() && bias->defined()) {
    TORCH_CHECK(bias->numel() == n_out && bias->is_contiguous() &&
                    (bias->scalar_type() == at::kFloat || bias->scalar_type() == at::kBFloat16),
                "bias must be contiguous fp32 or bf16 with n_out elements");
    bp = Bias{bias->data_ptr(), bias->scalar_type() == at::kBFloat16};
  }
  const bool has_add = add.has_value() && add->defined();
  if (has_add)
    TORCH_CHECK(add->is_contiguous() && add->numel() == sets * rows * n_out &&
                    (add->scalar_type() == at::kFloat || add->scalar_type() == at::kBFloat16),
                "add must be a contiguous fp32 or bf16 tensor of the output's shape");
  const bool row_added = add_row.has_value() && add_row->defined();
  if (row_added)
    TORCH_CHECK(has_add && add_row->scalar_type() == at::kFloat && add_row->is_contiguous() &&
                    add_row->numel() == rows, "add_row must be contiguous fp32 with one value per output row, with add");
  // (A bf16 addend into a bf16 output is a bf16 add of the rounded product: no fp32 sum to fold a row value into.)
  TORCH_CHECK(!row_added || !out_bf16 || add->scalar_type() == at::kFloat, "add_row with a bf16 add needs fp32 out");
  std::vector<int64_t> sm_len;
  if (softmax) {
    TORCH_CHECK(!has_add, "amx_linear: softmax_lengths and add are exclusive");
    TORCH_CHECK(softmax_lengths->scalar_type() == at::kLong && softmax_lengths->numel() == sets &&
                    softmax_lengths->is_contiguous(), "softmax_lengths must be int64 with one count per set");
    const int64_t* lp = softmax_lengths->data_ptr<int64_t>();
    sm_len.assign(lp, lp + sets);
  }
  const bool scaled = row_scale.has_value() && row_scale->defined();
  if (scaled)
    TORCH_CHECK(row_scale->scalar_type() == at::kFloat && row_scale->is_contiguous() &&
                    row_scale->numel() == sets * rows, "row_scale must be contiguous fp32 with one value per output row");
  at::Tensor row_inv = softmax ? at::empty({sets, rows}, x.options().dtype(at::kFloat)) : at::Tensor();
  std::vector<int64_t> mom_len;
  at::Tensor mean, var;
  std::vector<float> mom;
  std::vector<double> s1, s2;  // per-channel totals of one set's partials, reused set to set
  const int64_t blocks = (rows + 31) / 32;
  if (moments) {
    if (moments_lengths.has_value() && moments_lengths->defined()) {
      TORCH_CHECK(moments_lengths->scalar_type() == at::kLong && moments_lengths->numel() == sets &&
                      moments_lengths->is_contiguous(), "moments_lengths must be int64 with one count per set");
      const int64_t* lp = moments_lengths->data_ptr<int64_t>();
      for (int64_t b = 0; b < sets; ++b) mom_len.push_back(std::min<int64_t>(std::max<int64_t>(lp[b], 0), rows));
    } else {
      mom_len.assign(sets, rows);
    }
    mean = at::empty({sets, 1, n_out}, x.options().dtype(at::kFloat));
    var = at::empty({sets, 1, n_out}, x.options().dtype(at::kFloat));
    mom.assign(static_cast<size_t>(blocks * 2 * Np), 0.f);
  }
  std::vector<int64_t> shape(x.sizes().begin(), x.sizes().end());
  if (shared_x) shape.insert(shape.begin(), sets);
  shape.back() = n_out;
  auto y = at::empty(shape, x.options().dtype(out_bf16 ? at::kBFloat16 : at::kFloat));
  const int64_t wsize = per_set ? K * Np : 0, xstep = shared_x ? 0 : rows * K;
  const bool x_f32 = x.scalar_type() == at::kFloat;
  const auto* wp = reinterpret_cast<const uint16_t*>(packed.data_ptr());
  for (int64_t b = 0; b < sets; ++b) {
    const int64_t xo = b * xstep, yo = b * rows * n_out;
    AOperand xa;
    xa.x = static_cast<const char*>(x.data_ptr()) + xo * x.element_size();
    xa.f32 = x_f32;
    xa.rows_per_set = x.size(-2);
    if (pre) {  // a run over one set of several (per-set weights or softmax) starts at that set's affine
      const int64_t first = xstep > 0 ? b : 0;
      xa.a = pre_a->data_ptr<float>() + first * K;
      xa.s = pre_s->data_ptr<float>() + first * K;
    }
    Epilogue ep;
    ep.mom = moments ? mom.data() : nullptr;
    ep.mom_rows = moments ? mom_len[b] : 0;
    ep.row_scale = scaled ? row_scale->data_ptr<float>() + b * rows : nullptr;
    ep.add_row = row_added ? add_row->data_ptr<float>() : nullptr;
    if (softmax) {
      ep.softmax_n = std::max<int64_t>(sm_len[b], 0);
      ep.row_inv = row_inv.data_ptr<float>() + b * rows;
    }
    const void* wb = i8 ? packed.data_ptr() : static_cast<const void*>(wp + b * wsize);
    auto run = [&](auto* out) {
      if (has_add && add->scalar_type() == at::kFloat)
        amx_gemm(xa, wb, i8, bp, add->data_ptr<float>() + yo, out + yo, rows, K, n_out, ep);
      else if (has_add)
        amx_gemm(xa, wb, i8, bp, reinterpret_cast<const uint16_t*>(add->data_ptr()) + yo, out + yo, rows, K,
                 n_out, ep);
      else
        amx_gemm(xa, wb, i8, bp, static_cast<const float*>(nullptr), out + yo, rows, K, n_out, ep);
    };
    if (out_bf16)
      run(reinterpret_cast<uint16_t*>(y.data_ptr()));
    else
      run(y.data_ptr<float>());
    if (moments) {  // the block partials in a fixed order, in double: independent of the thread count
      // Blocks outer, channels inner: each channel still sums its blocks in order, but the channels' add
      // chains run side by side (channels outer walked 1 KB strides one dependent add at a time: ~12 µs a
      // call at 2000 rows, on one thread while the other waited).
      const double cnt = mom_len[b] > 1 ? static_cast<double>(mom_len[b]) : 1.0;
      s1.assign(static_cast<size_t>(n_out), 0.0);
      s2.assign(static_cast<size_t>(n_out), 0.0);
      for (int64_t k = 0; k < blocks; ++k) {
        const float* p1 = mom.data() + k * 2 * Np;
        const float* p2 = p1 + Np;
        for (int64_t c = 0; c < n_out; ++c) {
          s1[c] += p1[c];
          s2[c] += p2[c];
        }
      }
      float* mu = mean.data_ptr<float>() + b * n_out;
      float* va = var.data_ptr<float>() + b * n_out;
      for (int64_t c = 0; c < n_out; ++c) {
        const double m1 = s1[c] / cnt, v = s2[c] / cnt - m1 * m1;
        mu[c] = static_cast<float>(m1);
        va[c] = static_cast<float>(v > 0.0 ? v : 0.0);
      }
    }
  }
  if (moments) return {y, mean, var};
  if (softmax) return {y, row_inv};
  return {y};
}

at::Tensor amx_linear(const at::Tensor& x, const at::Tensor& packed, int64_t n_out, const OptT& bias,
                      const OptT& add, bool out_bf16, const OptT& row_scale, const OptT& pre_a, const OptT& pre_s,
                      const OptT& add_row) {
  return amx_linear_impl(x, packed, n_out, bias, add, out_bf16, c10::nullopt, pre_a, pre_s, false, c10::nullopt,
                         row_scale, add_row)[0];
}

std::vector<at::Tensor> amx_linear_softmax(const at::Tensor& x, const at::Tensor& packed, int64_t n_out,
                                           const OptT& bias, const at::Tensor& softmax_lengths, const OptT& pre_a,
                                           const OptT& pre_s) {
  return amx_linear_impl(x, packed, n_out, bias, c10::nullopt, true, softmax_lengths, pre_a, pre_s, false,
                         c10::nullopt, c10::nullopt);
}

std::vector<at::Tensor> amx_linear_moments(const at::Tensor& x, const at::Tensor& packed, int64_t n_out,
                                           const OptT& bias, const OptT& add, bool out_bf16, const OptT& pre_a,
                                           const OptT& pre_s, const OptT& moments_lengths) {
  return amx_linear_impl(x, packed, n_out, bias, add, out_bf16, c10::nullopt, pre_a, pre_s, true, moments_lengths,
                         c10::nullopt);
}

// norm_linear's AMX path in one call: the norm unit's per-set affine (norm_coeffs, from x's moments or the
// given [mean, var]) as the GEMM's prologue, and with ``moments`` the output's per-set moments:
// [y] or [y, mean, var]. Values of norm_coeffs then amx_linear(_moments); one call instead of two.
std::vector<at::Tensor> amx_norm_linear(const at::Tensor& x, const at::Tensor& packed, int64_t n_out,
                                        const OptT& bias, const OptT& add, bool out_bf16, const OptT& lengths,
                                        const at::Tensor& bn_scale, const at::Tensor& bn_shift, double eps,
                                        const std::vector<at::Tensor>& x_moments, bool moments) {
  const auto as = norm_coeffs(x, lengths, {bn_scale}, {bn_shift}, eps, x_moments);
  return amx_linear_impl(x, packed, n_out, bias, add, out_bf16, c10::nullopt, as[0], as[1], moments, lengths,
                         c10::nullopt);
}

// CAMF's channel gate sigmoid(att2(relu(att1(pooled)))) (model/network.py, CAMF.gate) in one call: the two
// one-row GEMMs on the tiles, the ReLU on att1's bf16 output in place and the sigmoid of att2's in one pass,
// where the module made five ops (~40 µs a layer, nearly all dispatch on the caller). pooled (B, 1, C) fp32;
// returns fp32 (B, 1, C). sigmoid_ps (simd_common.h): 1 / (1 + e^-x) with exp_ps (~2e-7 from torch.sigmoid).
at::Tensor channel_gate(const at::Tensor& pooled, const at::Tensor& w1, int64_t n1, const OptT& b1,
                        const at::Tensor& w2, int64_t n2, const OptT& b2) {
  at::Tensor h = amx_linear(pooled, w1, n1, b1, c10::nullopt, true, c10::nullopt, c10::nullopt, c10::nullopt,
                            c10::nullopt);
  auto* hp = reinterpret_cast<uint16_t*>(h.data_ptr());
  for (int64_t i = 0; i < h.numel(); ++i)  // ReLU of bf16 bits: negative (not NaN) -> +0
    if ((hp[i] & 0x8000u) && (hp[i] & 0x7FFFu) <= 0x7F80u) hp[i] = 0;
  const at::Tensor y = amx_linear(h, w2, n2, b2, c10::nullopt, true, c10::nullopt, c10::nullopt, c10::nullopt,
                                  c10::nullopt);
  auto out = at::empty(y.sizes(), y.options().dtype(at::kFloat));
  const auto* yp = reinterpret_cast<const uint16_t*>(y.data_ptr());
  float* op = out.data_ptr<float>();
  const int64_t n = y.numel();
  for (int64_t i = 0; i < n; i += 16) {
    const __mmask16 m = tail(n - i);
    st(op + i, sigmoid_ps(ld(yp + i, m)), m);
  }
  return out;
}

}  // namespace corrmamba

#pragma GCC pop_options

namespace corrmamba {

void register_amx(pybind11::module& m) {
  m.def("bf16_gemm_available", &bf16_gemm_available,
        "the amx_* bf16 GEMMs run here: on AMX tiles, or on AVX512_BF16 dot products without AMX");
  m.def("int8_gemm_available", &int8_gemm_available,
        "the amx_* GEMMs take i8_pack'ed weights here: VPDPBUSD (AVX512_VNNI) beside the bf16 GEMMs");
  m.def("i8_pack", amx_only<&i8_pack>, "quantize W (n_out, K) per output column to int8 for the amx_* GEMMs "
        "(K % 32 == 0); x is then quantized per row as it is staged", pybind11::arg("w"));
  m.def("amx_pack", amx_only<&amx_pack>, "pack W (n_out, K), or one per set (B, n_out, K), into AMX B tiles (K % 32 == 0); "
        "pre_a, pre_s (one K-vector per matrix): relu(W pre_a + pre_s) in place of W",
        pybind11::arg("w"), pybind11::arg("pre_a") = pybind11::none(), pybind11::arg("pre_s") = pybind11::none());
  m.def("amx_pack_t", amx_only<&amx_pack_t>, "pack W = src^T for src (R, D) or (B, R, D), K >= R rows (zero past R)");
  m.def("amx_linear", amx_only<&amx_linear>,
        "x W^T + bias (+ add) on AMX tiles, x bf16 or fp32, bf16 or fp32 out; row_scale (one per output row): "
        "the products scaled per row first; pre_a, pre_s (per set of x, K each): relu(x pre_a + pre_s) in place "
        "of x; per-set weights take x (B, M, K) or one shared (M, K); add_row (one per output row): added to add first",
        pybind11::arg("x"), pybind11::arg("packed"), pybind11::arg("n_out"), pybind11::arg("bias") = pybind11::none(),
        pybind11::arg("add") = pybind11::none(), pybind11::arg("out_bf16") = true,
        pybind11::arg("row_scale") = pybind11::none(), pybind11::arg("pre_a") = pybind11::none(),
        pybind11::arg("pre_s") = pybind11::none(), pybind11::arg("add_row") = pybind11::none());
  m.def("amx_norm_linear", amx_only<&amx_norm_linear>,
        "amx_linear with an eval-mode norm unit (bn_scale, bn_shift, eps; x_moments [mean, var] or []) as its "
        "prologue; with moments also the output's per-set moments over lengths: [y] or [y, mean, var]",
        pybind11::arg("x"), pybind11::arg("packed"), pybind11::arg("n_out"), pybind11::arg("bias"),
        pybind11::arg("add"), pybind11::arg("out_bf16"), pybind11::arg("lengths"), pybind11::arg("bn_scale"),
        pybind11::arg("bn_shift"), pybind11::arg("eps"), pybind11::arg("x_moments"), pybind11::arg("moments"));
  m.def("amx_grad_weight", amx_only<&amx_grad_weight>,
        "[gy^T x (O, I), column sums of gy (O)] in fp32 for gy (R, O), x (R, I) fp32 or bf16: a linear layer's "
        "weight and bias gradients on AMX tiles");
  m.def("amx_linear_softmax", amx_only<&amx_linear_softmax>,
        "the row softmax of x W^T + bias over the first softmax_lengths[b] columns, unnormalized: "
        "[exp(v - max) in bf16, 1 / row sums (sets, rows)], the sums to be applied by the consumer (row_scale)",
        pybind11::arg("x"), pybind11::arg("packed"), pybind11::arg("n_out"), pybind11::arg("bias"),
        pybind11::arg("softmax_lengths"), pybind11::arg("pre_a") = pybind11::none(),
        pybind11::arg("pre_s") = pybind11::none());
  m.def("amx_linear_moments", amx_only<&amx_linear_moments>,
        "amx_linear, and the per-set mean and variance of its output over the first moments_lengths[b] rows "
        "(None: all) "
        "(as masked_moments returns them): [y, mean, var]",
        pybind11::arg("x"), pybind11::arg("packed"), pybind11::arg("n_out"), pybind11::arg("bias"),
        pybind11::arg("add"), pybind11::arg("out_bf16"), pybind11::arg("pre_a"), pybind11::arg("pre_s"),
        pybind11::arg("moments_lengths") = pybind11::none());
  m.def("channel_gate", amx_only<&channel_gate>, "CAMF's sigmoid(att2(relu(att1(pooled)))) on AMX tiles, fp32 (B, 1, C)",
        pybind11::arg("pooled"), pybind11::arg("w1"), pybind11::arg("n1"), pybind11::arg("b1"), pybind11::arg("w2"),
        pybind11::arg("n2"), pybind11::arg("b2"));
}

}  // namespace corrmamba
