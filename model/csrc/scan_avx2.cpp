// AVX2 + FMA instantiation of the selective-scan kernels (8 channels per vector).
#include <immintrin.h>

#include <cstring>

#include "scan_params.h"
#include "simd_avx2.h"

#pragma GCC push_options
#pragma GCC target("avx2,fma")

namespace corrmamba_avx2 {

struct V {
  using R = __m256;
  using M = __m256i;
  static constexpr int64_t W = 8;
  static inline M mask(int64_t cnt) {
    return _mm256_cmpgt_epi32(_mm256_set1_epi32((int)cnt), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7));
  }
  static inline R zero() { return _mm256_setzero_ps(); }
  static inline R set1(float x) { return _mm256_set1_ps(x); }
  static inline R load(const float* p) { return _mm256_loadu_ps(p); }
  static inline void store(float* p, R v) { _mm256_storeu_ps(p, v); }
  static inline R loadm(const float* p, M m) { return _mm256_maskload_ps(p, m); }
  static inline void storem(float* p, R v, M m) { _mm256_maskstore_ps(p, m, v); }
  // cnt (<= W) bf16 values as fp32 lanes, zeros after.
  static inline R load_bf16(const uint16_t* p, int64_t cnt) {
    alignas(16) uint16_t tmp[8] = {0, 0, 0, 0, 0, 0, 0, 0};
    for (int64_t i = 0; i < cnt; ++i) tmp[i] = p[i];
    const __m128i h = _mm_load_si128(reinterpret_cast<const __m128i*>(tmp));
    return corrmamba::simd2::widen8(h);
  }
  static inline R add(R a, R b) { return _mm256_add_ps(a, b); }
  static inline R sub(R a, R b) { return _mm256_sub_ps(a, b); }
  static inline R mul(R a, R b) { return _mm256_mul_ps(a, b); }
  // 1/x from the 12-bit estimate and one Newton step (~1e-7 relative; vdivps would stall the pipe).
  static inline R rcp(R x) {
    const R r = _mm256_rcp_ps(x);
    return _mm256_mul_ps(r, _mm256_fnmadd_ps(x, r, _mm256_set1_ps(2.f)));
  }
  static inline R fmadd(R a, R b, R c) { return _mm256_fmadd_ps(a, b, c); }
  static inline R max(R a, R b) { return _mm256_max_ps(a, b); }
  static inline R abs(R a) { return _mm256_andnot_ps(_mm256_set1_ps(-0.f), a); }
  static inline R select_ge0(R x, R a, R b) {
    return _mm256_blendv_ps(b, a, _mm256_cmp_ps(x, _mm256_setzero_ps(), _CMP_GE_OQ));
  }
  static inline float hsum(R v) { return corrmamba::simd2::hsum8(v); }
  static inline void reduce_rows(const float* src, int64_t rows, float* dst) {
    for (int64_t k = 0; k < rows; ++k) dst[k] = hsum(_mm256_loadu_ps(src + k * 8));
  }
  // 2^x as in the AVX-512 path; without scalef, x is clamped to the normal range and 2^k is built in the
  // exponent bits (results below 2^-126 flush to about 1e-38, harmless for a decay factor).
  static inline R exp2(R x) {
    x = _mm256_min_ps(_mm256_max_ps(x, _mm256_set1_ps(-126.f)), _mm256_set1_ps(127.f));
    const R k = _mm256_round_ps(x, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
    const R f = _mm256_sub_ps(x, k);
    R p = _mm256_set1_ps(1.326472731307149e-3f);
    p = _mm256_fmadd_ps(p, f, _mm256_set1_ps(9.671512991189957e-3f));
    p = _mm256_fmadd_ps(p, f, _mm256_set1_ps(5.550733581185341e-2f));
    p = _mm256_fmadd_ps(p, f, _mm256_set1_ps(0.24022242426872253f));
    p = _mm256_fmadd_ps(p, f, _mm256_set1_ps(0.6931470036506653f));
    p = _mm256_fmadd_ps(p, f, _mm256_set1_ps(1.f));
    return _mm256_mul_ps(p, corrmamba::simd2::pow2(k));
  }
};

#include "scan_kernel.h"

void run_item(const corrmamba::ScanParams& p, int64_t item, float* ws, bool bwd) {
  ScanKernel<V>::dispatch(p, item, ws, bwd);
}

}  // namespace corrmamba_avx2

#pragma GCC pop_options
