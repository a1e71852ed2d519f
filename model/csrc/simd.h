// AVX-512 helpers shared by the fused ops (ops.cpp) and the AMX GEMM epilogues (amx.cpp). Include it where
// avx512f/bw/dq/vl/bf16 code may be compiled; callers run these only on AVX-512 CPUs.
#pragma once
#include <immintrin.h>

#include <cmath>
#include <cstdint>

#pragma GCC push_options
#pragma GCC target("avx512f,avx512bw,avx512dq,avx512vl,avx512bf16,fma,avx2")

namespace corrmamba::simd {

// AVX512-BF16 (Cooper Lake, Sapphire Rapids and later) rounds fp32 to bf16 in one instruction; older
// AVX-512 CPUs take the integer rounding below. Only intrinsics emit these instructions, never the compiler.
inline const bool kNativeBf16 = [] {
  __builtin_cpu_init();
  return __builtin_cpu_supports("avx512bf16");
}();

inline __mmask16 tail(int64_t cnt) { return cnt >= 16 ? (__mmask16)0xFFFF : (__mmask16)((1u << cnt) - 1u); }

// 16 bf16 values as fp32 (exact: a bf16 is the top half of an fp32).
inline __m512 widen_bf16(__m256i h) { return _mm512_castsi512_ps(_mm512_slli_epi32(_mm512_cvtepu16_epi32(h), 16)); }

// 16 lanes from fp32 or bf16 memory (masked tail), as fp32.
inline __m512 ld(const float* p, __mmask16 m) { return _mm512_maskz_loadu_ps(m, p); }
inline __m512 ld(const uint16_t* p, __mmask16 m) { return widen_bf16(_mm256_maskz_loadu_epi16(m, p)); }
inline void st(float* p, __m512 v, __mmask16 m) { _mm512_mask_storeu_ps(p, m, v); }
inline void st(uint16_t* p, __m512 v, __mmask16 m) {  // round to nearest even (values here are finite)
  if (kNativeBf16) {  // the same rounding, except that it flushes subnormals to zero
    _mm256_mask_storeu_epi16(p, m, (__m256i)_mm512_cvtneps_pbh(v));
    return;
  }
  __m512i u = _mm512_castps_si512(v);
  __m512i lsb = _mm512_and_si512(_mm512_srli_epi32(u, 16), _mm512_set1_epi32(1));
  u = _mm512_add_epi32(u, _mm512_add_epi32(lsb, _mm512_set1_epi32(0x7FFF)));
  _mm256_mask_storeu_epi16(p, m, _mm512_cvtepi32_epi16(_mm512_srli_epi32(u, 16)));
}

// relu(v a + s): a norm unit's per-channel affine and ReLU (the same fma everywhere, so fused and separate
// ops store the same values).
inline __m512 affine_relu(__m512 v, __m512 a, __m512 s) {
  return _mm512_max_ps(_mm512_fmadd_ps(v, a, s), _mm512_setzero_ps());
}

// e^x, |error| ~2e-7 relative: range reduction to 2^n e^r, degree-6 polynomial.
inline __m512 exp_ps(__m512 x) {
  x = _mm512_min_ps(_mm512_max_ps(x, _mm512_set1_ps(-87.f)), _mm512_set1_ps(87.f));
  __m512 n = _mm512_roundscale_ps(_mm512_mul_ps(x, _mm512_set1_ps(1.44269504088896341f)),
                                  _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
  __m512 r = _mm512_fnmadd_ps(n, _mm512_set1_ps(0.693145751953125f), x);
  r = _mm512_fnmadd_ps(n, _mm512_set1_ps(1.428606765330187e-06f), r);
  __m512 p = _mm512_set1_ps(1.f / 720.f);
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.f / 120.f));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.f / 24.f));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.f / 6.f));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(0.5f));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.f));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.f));
  return _mm512_scalef_ps(p, n);  // p * 2^n, exact
}

// v as st(U*, v) rounds it, in fp32 lanes: the identity for fp32, round to nearest even for bf16.
inline __m512 rounded(const float*, __m512 v) { return v; }
inline __m512 rounded(const uint16_t*, __m512 v) {
  __m256i h;
  if (kNativeBf16) {
    h = (__m256i)_mm512_cvtneps_pbh(v);
  } else {
    __m512i u = _mm512_castps_si512(v);
    __m512i lsb = _mm512_and_si512(_mm512_srli_epi32(u, 16), _mm512_set1_epi32(1));
    u = _mm512_add_epi32(u, _mm512_add_epi32(lsb, _mm512_set1_epi32(0x7FFF)));
    h = _mm512_cvtepi32_epi16(_mm512_srli_epi32(u, 16));
  }
  return widen_bf16(h);
}

// The unnormalized softmax of a row whose maximum over its first n values is known: y = e^(x - max) over
// those (rounded to U), 0 after; returns 1 / the sum of the stored values (0 for an empty row).
template <typename U>
inline float exp_row(const float* row, float max, int64_t n, int64_t L, U* yr) {
  const __m512 vmax = _mm512_set1_ps(max);
  __m512 sum = _mm512_setzero_ps();
  for (int64_t c0 = 0; c0 < L; c0 += 16) {
    const __mmask16 m = tail(L - c0);
    const __mmask16 valid = c0 < n ? tail(n - c0) & m : (__mmask16)0;
    const __m512 e = rounded(yr, _mm512_maskz_mov_ps(valid, exp_ps(_mm512_sub_ps(ld(row + c0, m), vmax))));
    st(yr + c0, e, m);
    sum = _mm512_add_ps(sum, e);
  }
  const float total = _mm512_reduce_add_ps(sum);
  return total > 0.f ? 1.f / total : 0.f;
}

// Softmax of one row of L values over its first n (fp32 statistics; the rest, and the whole row when n = 0,
// get 0). When U is bf16 the sum is of the rounded values, so what is stored sums to 1 as closely as it can.
template <typename T, typename U>
inline void softmax_row(const T* xr, int64_t n, int64_t L, U* yr) {
  __m512 mx = _mm512_set1_ps(-INFINITY);
  for (int64_t c0 = 0; c0 < n; c0 += 16) {
    const __mmask16 m = tail(n - c0);
    mx = _mm512_mask_max_ps(mx, m, mx, ld(xr + c0, m));
  }
  const __m512 vmax = _mm512_set1_ps(_mm512_reduce_max_ps(mx));
  __m512 sum = _mm512_setzero_ps();
  // First pass writes e^(x - max) (rounded to U when U is bf16: the sum then matches what is stored).
  for (int64_t c0 = 0; c0 < L; c0 += 16) {
    const __mmask16 m = tail(L - c0);
    const __mmask16 valid = c0 < n ? tail(n - c0) & m : (__mmask16)0;
    __m512 e = _mm512_maskz_mov_ps(valid, exp_ps(_mm512_sub_ps(ld(xr + c0, m), vmax)));
    st(yr + c0, e, m);
    sum = _mm512_add_ps(sum, ld(yr + c0, m));
  }
  const float total = _mm512_reduce_add_ps(sum);
  const __m512 inv = _mm512_set1_ps(total > 0.f ? 1.f / total : 0.f);
  for (int64_t c0 = 0; c0 < L; c0 += 16) {
    const __mmask16 m = tail(L - c0);
    st(yr + c0, _mm512_mul_ps(ld(yr + c0, m), inv), m);
  }
}

}  // namespace corrmamba::simd

#pragma GCC pop_options
