// AVX-512 vectors: 16 fp32 lanes (vf) and a 16-bit lane mask (vm), with the vocabulary that simd_common.h and
// the kernels written once for every ISA (ops_kernels.h: the fused ops and AMX epilogues; scan_kernel.h;
// knn_kernel.h) are written in; simd_avx2.h gives the same vocabulary on AVX2. Callers run these only on
// AVX-512 CPUs.
#pragma once
#include <immintrin.h>

#include <cmath>
#include <cstdint>

#include "isa.h"

#pragma GCC push_options
#pragma GCC target("avx512f,avx512bw,avx512dq,avx512vl,avx512bf16,fma,avx2")

namespace corrmamba::simd {

// AVX512-BF16 (Cooper Lake, Sapphire Rapids and later) rounds fp32 to bf16 in one instruction; older
// AVX-512 CPUs take the integer rounding below. Only intrinsics emit these instructions, never the compiler.
inline bool native_bf16() { return use_bf16_dot(); }

inline __mmask16 tail(int64_t cnt) { return cnt >= 16 ? (__mmask16)0xFFFF : (__mmask16)((1u << cnt) - 1u); }

// 16 bf16 values as fp32 (exact: a bf16 is the top half of an fp32).
inline __m512 widen_bf16(__m256i h) { return _mm512_castsi512_ps(_mm512_slli_epi32(_mm512_cvtepu16_epi32(h), 16)); }

// 16 lanes from fp32 or bf16 memory (masked tail), as fp32; without a mask, all 16.
inline __m512 ld(const float* p) { return _mm512_loadu_ps(p); }
inline __m512 ld(const float* p, __mmask16 m) { return _mm512_maskz_loadu_ps(m, p); }
inline __m512 ld(const uint16_t* p, __mmask16 m) { return widen_bf16(_mm256_maskz_loadu_epi16(m, p)); }
inline void st(float* p, __m512 v) { _mm512_storeu_ps(p, v); }
inline void st(float* p, __m512 v, __mmask16 m) { _mm512_mask_storeu_ps(p, m, v); }
inline void st(uint16_t* p, __m512 v, __mmask16 m) {  // round to nearest even (values here are finite)
  if (native_bf16()) {  // the same rounding, except that it flushes subnormals to zero
    _mm256_mask_storeu_epi16(p, m, (__m256i)_mm512_cvtneps_pbh(v));
    return;
  }
  __m512i u = _mm512_castps_si512(v);
  __m512i lsb = _mm512_and_si512(_mm512_srli_epi32(u, 16), _mm512_set1_epi32(1));
  u = _mm512_add_epi32(u, _mm512_add_epi32(lsb, _mm512_set1_epi32(0x7FFF)));
  _mm256_mask_storeu_epi16(p, m, _mm512_cvtepi32_epi16(_mm512_srli_epi32(u, 16)));
}

// The vocabulary (simd_avx2.h has the same names): each is the one AVX-512 instruction it names.
using vf = __m512;
using vm = __mmask16;
constexpr int kLanes = 16;
constexpr vm kFull = 0xFFFF;
constexpr int kVfRegs = 32;  // vf values the register file holds
inline vf vzero() { return _mm512_setzero_ps(); }
inline vf vset(float x) { return _mm512_set1_ps(x); }
inline vf vadd(vf a, vf b) { return _mm512_add_ps(a, b); }
inline vf vsub(vf a, vf b) { return _mm512_sub_ps(a, b); }
inline vf vmul(vf a, vf b) { return _mm512_mul_ps(a, b); }
inline vf vdiv(vf a, vf b) { return _mm512_div_ps(a, b); }
inline vf vmax(vf a, vf b) { return _mm512_max_ps(a, b); }
inline vf vmin(vf a, vf b) { return _mm512_min_ps(a, b); }
inline vf vfma(vf a, vf b, vf c) { return _mm512_fmadd_ps(a, b, c); }    // a b + c
inline vf vfnma(vf a, vf b, vf c) { return _mm512_fnmadd_ps(a, b, c); }  // c - a b
inline vf vabs(vf a) { return _mm512_abs_ps(a); }
// 1/x from the 14-bit estimate and one Newton step (~1e-8 relative; vdivps would stall the pipe).
inline vf vrcp(vf x) {
  const vf r = _mm512_rcp14_ps(x);
  return vmul(r, vfnma(x, r, vset(2.f)));
}
inline vf vmaskz(vm m, vf a) { return _mm512_maskz_mov_ps(m, a); }      // a where m, else 0
inline vf vblend(vf src, vm m, vf a) { return _mm512_mask_mov_ps(src, m, a); }  // a where m, else src
inline vf vselect_ge0(vf x, vf a, vf b) { return vblend(b, _mm512_cmp_ps_mask(x, vzero(), _CMP_GE_OQ), a); }
inline vf vmax_masked(vf acc, vm m, vf a) { return _mm512_mask_max_ps(acc, m, acc, a); }
inline vm vgt(vm m, vf a, vf b) { return _mm512_mask_cmp_ps_mask(m, a, b, _CMP_GT_OQ); }  // a > b, within m
inline vm vlt(vm m, vf a, vf b) { return _mm512_mask_cmp_ps_mask(m, a, b, _CMP_LT_OQ); }
inline vm vle(vm m, vf a, vf b) { return _mm512_mask_cmp_ps_mask(m, a, b, _CMP_LE_OQ); }
inline vm visnan(vf a) { return _mm512_cmp_ps_mask(a, a, _CMP_UNORD_Q); }
inline float vsum(vf a) { return _mm512_reduce_add_ps(a); }
inline float vhmax(vf a) { return _mm512_reduce_max_ps(a); }
inline vf vround(vf a) { return _mm512_roundscale_ps(a, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC); }
inline vf vscale2(vf p, vf n) { return _mm512_scalef_ps(p, n); }  // p 2^n, n integral; saturates to 0 / inf
inline vf vscale2_domain(vf x) { return x; }  // the exponents vscale2 takes: all

// Lanes 0..7 = the adjacent-lane sums of a, lanes 8..15 = those of b: one step of a transpose tree, whose
// four levels sum sixteen vectors' lanes into one (15 pair steps instead of 16 horizontal reductions).
inline vf vpair(vf a, vf b) {
  const __m512i ev = _mm512_setr_epi32(0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30);
  const __m512i od = _mm512_setr_epi32(1, 3, 5, 7, 9, 11, 13, 15, 17, 19, 21, 23, 25, 27, 29, 31);
  return vadd(_mm512_permutex2var_ps(a, ev, b), _mm512_permutex2var_ps(a, od, b));
}
// dst[k] = vsum of row k of src (rows of 16 contiguous floats), sixteen rows at a time by the tree.
inline void vsum_rows(const float* src, int64_t rows, float* dst) {
  int64_t k = 0;
  for (; k + 16 <= rows; k += 16) {
    vf v[16];
    for (int i = 0; i < 16; ++i) v[i] = ld(src + (k + i) * 16);
#pragma GCC unroll 16
    for (int w = 16; w > 1; w /= 2)
#pragma GCC unroll 8
      for (int i = 0; i < w / 2; ++i) v[i] = vpair(v[2 * i], v[2 * i + 1]);
    st(dst + k, v[0]);
  }
  for (; k < rows; ++k) dst[k] = vsum(ld(src + k * 16));
}

// v as st(U*, v) rounds it, in fp32 lanes: the identity for fp32, round to nearest even for bf16.
inline vf rounded(const float*, vf v) { return v; }
inline vf rounded(const uint16_t*, vf v) {
  __m256i h;
  if (native_bf16()) {
    h = (__m256i)_mm512_cvtneps_pbh(v);
  } else {
    __m512i u = _mm512_castps_si512(v);
    __m512i lsb = _mm512_and_si512(_mm512_srli_epi32(u, 16), _mm512_set1_epi32(1));
    u = _mm512_add_epi32(u, _mm512_add_epi32(lsb, _mm512_set1_epi32(0x7FFF)));
    h = _mm512_cvtepi32_epi16(_mm512_srli_epi32(u, 16));
  }
  return widen_bf16(h);
}

#include "simd_common.h"

}  // namespace corrmamba::simd

#pragma GCC pop_options
