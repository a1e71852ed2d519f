// The vocabulary of simd.h on AVX2 + FMA CPUs: a vf is 16 fp32 lanes held in two 8-lane registers, so the
// fused ops' kernels (ops_kernels.h) read the same on both ISAs and a lane is the same channel on both (per-lane
// sums come out equal; only sums across lanes, vsum, may differ in their last bits). A vm is a 16-bit lane mask
// as on AVX-512: full masks (the channel loops' common case) take plain loads and stores, partial ones
// AVX2's masked fp32 moves or, for bf16, a copy through a small buffer.
#pragma once
#include <immintrin.h>

#include <cmath>
#include <cstdint>

#pragma GCC push_options
#pragma GCC target("avx2,fma")

namespace corrmamba::simd2 {

struct vf {
  __m256 lo, hi;
};
using vm = uint16_t;
constexpr vm kFull = 0xFFFF;
constexpr int kVfRegs = 8;  // vf values the register file holds (16 ymm)

inline vm tail(int64_t cnt) { return cnt >= 16 ? kFull : (vm)((1u << cnt) - 1u); }

// Eight bits of a mask as an 8-lane vector mask (all ones where set).
inline __m256i lanes(unsigned bits) {
  const __m256i sel = _mm256_setr_epi32(1, 2, 4, 8, 16, 32, 64, 128);
  return _mm256_cmpeq_epi32(_mm256_and_si256(_mm256_set1_epi32((int)bits), sel), sel);
}
inline vm bits(__m256 lo, __m256 hi) {
  return (vm)((unsigned)_mm256_movemask_ps(lo) | ((unsigned)_mm256_movemask_ps(hi) << 8));
}

inline vf vzero() { return {_mm256_setzero_ps(), _mm256_setzero_ps()}; }
inline vf vset(float x) { return {_mm256_set1_ps(x), _mm256_set1_ps(x)}; }
inline vf vadd(vf a, vf b) { return {_mm256_add_ps(a.lo, b.lo), _mm256_add_ps(a.hi, b.hi)}; }
inline vf vsub(vf a, vf b) { return {_mm256_sub_ps(a.lo, b.lo), _mm256_sub_ps(a.hi, b.hi)}; }
inline vf vmul(vf a, vf b) { return {_mm256_mul_ps(a.lo, b.lo), _mm256_mul_ps(a.hi, b.hi)}; }
inline vf vdiv(vf a, vf b) { return {_mm256_div_ps(a.lo, b.lo), _mm256_div_ps(a.hi, b.hi)}; }
inline vf vmax(vf a, vf b) { return {_mm256_max_ps(a.lo, b.lo), _mm256_max_ps(a.hi, b.hi)}; }
inline vf vmin(vf a, vf b) { return {_mm256_min_ps(a.lo, b.lo), _mm256_min_ps(a.hi, b.hi)}; }
inline vf vfma(vf a, vf b, vf c) { return {_mm256_fmadd_ps(a.lo, b.lo, c.lo), _mm256_fmadd_ps(a.hi, b.hi, c.hi)}; }
inline vf vfnma(vf a, vf b, vf c) {
  return {_mm256_fnmadd_ps(a.lo, b.lo, c.lo), _mm256_fnmadd_ps(a.hi, b.hi, c.hi)};
}
inline vf vblend(vf src, vm m, vf a) {
  if (m == kFull) return a;
  return {_mm256_blendv_ps(src.lo, a.lo, _mm256_castsi256_ps(lanes(m & 0xFF))),
          _mm256_blendv_ps(src.hi, a.hi, _mm256_castsi256_ps(lanes(m >> 8)))};
}
inline vf vmaskz(vm m, vf a) { return vblend(vzero(), m, a); }
inline vf vmax_masked(vf acc, vm m, vf a) { return vblend(acc, m, vmax(acc, a)); }
inline vm vgt(vm m, vf a, vf b) {
  return m & bits(_mm256_cmp_ps(a.lo, b.lo, _CMP_GT_OQ), _mm256_cmp_ps(a.hi, b.hi, _CMP_GT_OQ));
}
inline vm visnan(vf a) { return bits(_mm256_cmp_ps(a.lo, a.lo, _CMP_UNORD_Q), _mm256_cmp_ps(a.hi, a.hi, _CMP_UNORD_Q)); }
inline float hsum8(__m256 v) {
  __m128 s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
  s = _mm_add_ps(s, _mm_movehl_ps(s, s));
  s = _mm_add_ss(s, _mm_movehdup_ps(s));
  return _mm_cvtss_f32(s);
}
inline float vsum(vf a) { return hsum8(_mm256_add_ps(a.lo, a.hi)); }
inline float vhmax(vf a) {
  const __m256 m8 = _mm256_max_ps(a.lo, a.hi);
  __m128 s = _mm_max_ps(_mm256_castps256_ps128(m8), _mm256_extractf128_ps(m8, 1));
  s = _mm_max_ps(s, _mm_movehl_ps(s, s));
  s = _mm_max_ss(s, _mm_movehdup_ps(s));
  return _mm_cvtss_f32(s);
}
inline vf vround(vf a) {
  return {_mm256_round_ps(a.lo, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC),
          _mm256_round_ps(a.hi, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC)};
}
// p 2^n for integral n in [-126, 127] (exp_ps and the scan's exp2 keep it there): 2^n built in the exponent
// bits, one exact multiply (AVX-512's scalef, without its wider range).
inline __m256 pow2(__m256 n) {
  return _mm256_castsi256_ps(_mm256_slli_epi32(_mm256_add_epi32(_mm256_cvtps_epi32(n), _mm256_set1_epi32(127)), 23));
}
inline vf vscale2(vf p, vf n) { return {_mm256_mul_ps(p.lo, pow2(n.lo)), _mm256_mul_ps(p.hi, pow2(n.hi))}; }

// 16 lanes from fp32 or bf16 memory (lanes outside m read as 0 and not touched), as fp32.
inline vf ld(const float* p, vm m) {
  if (m == kFull) return {_mm256_loadu_ps(p), _mm256_loadu_ps(p + 8)};
  return {_mm256_maskload_ps(p, lanes(m & 0xFF)), _mm256_maskload_ps(p + 8, lanes(m >> 8))};
}
inline __m256 widen8(__m128i h) { return _mm256_castsi256_ps(_mm256_slli_epi32(_mm256_cvtepu16_epi32(h), 16)); }
inline vf ld(const uint16_t* p, vm m) {
  alignas(32) uint16_t buf[16];
  const uint16_t* src = p;
  if (m != kFull) {
    for (int i = 0; i < 16; ++i) buf[i] = (m >> i) & 1 ? p[i] : 0;
    src = buf;
  }
  const __m256i h = _mm256_loadu_si256(reinterpret_cast<const __m256i*>(src));
  return {widen8(_mm256_castsi256_si128(h)), widen8(_mm256_extracti128_si256(h, 1))};
}
inline void st(float* p, vf v, vm m) {
  if (m == kFull) {
    _mm256_storeu_ps(p, v.lo);
    _mm256_storeu_ps(p + 8, v.hi);
    return;
  }
  _mm256_maskstore_ps(p, lanes(m & 0xFF), v.lo);
  _mm256_maskstore_ps(p + 8, lanes(m >> 8), v.hi);
}
// The top halves of fp32 lanes rounded to nearest even, as AVX-512's integer path does (finite values).
inline __m256i bf16_bits(__m256 v) {
  const __m256i u = _mm256_castps_si256(v);
  const __m256i lsb = _mm256_and_si256(_mm256_srli_epi32(u, 16), _mm256_set1_epi32(1));
  return _mm256_srli_epi32(_mm256_add_epi32(u, _mm256_add_epi32(lsb, _mm256_set1_epi32(0x7FFF))), 16);
}
inline void st(uint16_t* p, vf v, vm m) {
  // packus interleaves the 128-bit halves: the permute puts the 16 values back in order.
  const __m256i h = _mm256_permute4x64_epi64(_mm256_packus_epi32(bf16_bits(v.lo), bf16_bits(v.hi)), 0xD8);
  if (m == kFull) {
    _mm256_storeu_si256(reinterpret_cast<__m256i*>(p), h);
    return;
  }
  alignas(32) uint16_t buf[16];
  _mm256_store_si256(reinterpret_cast<__m256i*>(buf), h);
  for (int i = 0; i < 16; ++i)
    if ((m >> i) & 1) p[i] = buf[i];
}

// v as st(U*, v) rounds it, in fp32 lanes: the identity for fp32, round to nearest even for bf16.
inline vf rounded(const float*, vf v) { return v; }
inline vf rounded(const uint16_t*, vf v) {
  return {_mm256_castsi256_ps(_mm256_slli_epi32(bf16_bits(v.lo), 16)),
          _mm256_castsi256_ps(_mm256_slli_epi32(bf16_bits(v.hi), 16))};
}

#include "simd_common.h"

}  // namespace corrmamba::simd2

#pragma GCC pop_options
