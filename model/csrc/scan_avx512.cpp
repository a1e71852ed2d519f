// AVX-512 instantiation of the selective-scan kernels (16 channels per vector).
#include <immintrin.h>

#include <cstring>

#include "scan_params.h"

// Everything below is compiled for AVX-512; the binding calls it only when the CPU reports avx512f.
#pragma GCC push_options
#pragma GCC target("avx512f,avx512bw,avx512vl,fma,avx2")

namespace corrmamba_avx512 {

struct V {
  using R = __m512;
  using M = __mmask16;
  static constexpr int64_t W = 16;
  static inline M mask(int64_t cnt) { return (M)((1u << cnt) - 1u); }
  static inline R zero() { return _mm512_setzero_ps(); }
  static inline R set1(float x) { return _mm512_set1_ps(x); }
  static inline R load(const float* p) { return _mm512_loadu_ps(p); }
  static inline void store(float* p, R v) { _mm512_storeu_ps(p, v); }
  static inline R loadm(const float* p, M m) { return _mm512_maskz_loadu_ps(m, p); }
  static inline void storem(float* p, R v, M m) { _mm512_mask_storeu_ps(p, m, v); }
  // cnt (<= W) bf16 values as fp32 lanes, zeros after.
  static inline R load_bf16(const uint16_t* p, int64_t cnt) {
    const __m256i h = _mm256_maskz_loadu_epi16(mask(cnt), p);
    return _mm512_castsi512_ps(_mm512_slli_epi32(_mm512_cvtepu16_epi32(h), 16));
  }
  static inline R add(R a, R b) { return _mm512_add_ps(a, b); }
  static inline R sub(R a, R b) { return _mm512_sub_ps(a, b); }
  static inline R mul(R a, R b) { return _mm512_mul_ps(a, b); }
  // 1/x from the 14-bit estimate and one Newton step (~1e-8 relative; vdivps would stall the pipe).
  static inline R rcp(R x) {
    const R r = _mm512_rcp14_ps(x);
    return _mm512_mul_ps(r, _mm512_fnmadd_ps(x, r, _mm512_set1_ps(2.f)));
  }
  static inline R fmadd(R a, R b, R c) { return _mm512_fmadd_ps(a, b, c); }
  static inline R max(R a, R b) { return _mm512_max_ps(a, b); }
  static inline R abs(R a) { return _mm512_abs_ps(a); }
  static inline R select_ge0(R x, R a, R b) {
    return _mm512_mask_blend_ps(_mm512_cmp_ps_mask(x, _mm512_setzero_ps(), _CMP_GE_OQ), b, a);
  }
  static inline float hsum(R v) { return _mm512_reduce_add_ps(v); }
  // Lane r of the result = sum of the 16 lanes of v[r]. Transpose tree: each level pairs vectors and adds
  // adjacent lanes (2 permutes + 1 add), so after four levels lane r holds v[r]'s sum: 15 pair steps
  // instead of 16 full horizontal reductions.
  // One tree step: lanes 0..7 = adjacent-lane sums of a, lanes 8..15 = those of b.
  static inline R pair(R a, R b) {
    const __m512i ev = _mm512_setr_epi32(0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30);
    const __m512i od = _mm512_setr_epi32(1, 3, 5, 7, 9, 11, 13, 15, 17, 19, 21, 23, 25, 27, 29, 31);
    return _mm512_add_ps(_mm512_permutex2var_ps(a, ev, b), _mm512_permutex2var_ps(a, od, b));
  }
  static inline R reduce16(R* v) {
#pragma GCC unroll 16
    for (int w = 16; w > 1; w /= 2)
#pragma GCC unroll 8
      for (int i = 0; i < w / 2; ++i) v[i] = pair(v[2 * i], v[2 * i + 1]);
    return v[0];
  }
  // dst[k] = sum of the 16 lanes of row k of src (rows contiguous), sixteen rows at a time.
  static inline void reduce_rows(const float* src, int64_t rows, float* dst) {
    int64_t k = 0;
    for (; k + 16 <= rows; k += 16) {
      R v[16];
      for (int i = 0; i < 16; ++i) v[i] = _mm512_loadu_ps(src + (k + i) * 16);
      _mm512_storeu_ps(dst + k, reduce16(v));
    }
    for (; k < rows; ++k) dst[k] = _mm512_reduce_add_ps(_mm512_loadu_ps(src + k * 16));
  }
  // 2^x: x = k + f, k = round(x), f in [-1/2, 1/2]; 2^f by a degree-5 polynomial (relative-error minimax
  // fit, 1.9e-7 max in fp32); scalef applies 2^k and saturates to 0 / inf, so no clamping is needed.
  static inline R exp2(R x) {
    const R k = _mm512_roundscale_ps(x, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
    const R f = _mm512_sub_ps(x, k);
    R p = _mm512_set1_ps(1.326472731307149e-3f);
    p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(9.671512991189957e-3f));
    p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(5.550733581185341e-2f));
    p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(0.24022242426872253f));
    p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(0.6931470036506653f));
    p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(1.f));
    return _mm512_scalef_ps(p, k);
  }
};

#include "scan_kernel.h"

void run_item(const corrmamba::ScanParams& p, int64_t item, float* ws, bool bwd) {
  ScanKernel<V>::dispatch(p, item, ws, bwd);
}

}  // namespace corrmamba_avx512

#pragma GCC pop_options
