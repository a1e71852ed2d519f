// The vocabulary of simd.h on AVX2 + FMA CPUs, at two widths:
//  - simd8: a vf is one 8-lane register, the width of the kernels that keep many vectors live (the scan's
//    states, the kNN's anchors) and would spill at 16 lanes;
//  - simd2: a vf is 16 fp32 lanes held in two simd8 vectors, so the fused ops' kernels (ops_kernels.h) read
//    the same on both ISAs and a lane is the same channel on both (per-lane sums come out equal; only sums
//    across lanes, vsum, may differ in their last bits).
// A vm is a lane bit mask as on AVX-512: full masks (the channel loops' common case) take plain loads and
// stores, partial ones AVX2's masked fp32 moves or, for bf16, a copy through a small buffer.
#pragma once
#include <immintrin.h>

#include <cmath>
#include <cstdint>
#include <cstring>

#pragma GCC push_options
#pragma GCC target("avx2,fma")

namespace corrmamba::simd8 {

using vf = __m256;
using vm = uint8_t;
constexpr int kLanes = 8;
constexpr vm kFull = 0xFF;
constexpr int kVfRegs = 16;  // vf values the register file holds

inline vm tail(int64_t cnt) { return cnt >= 8 ? kFull : (vm)((1u << cnt) - 1u); }

// The bits of a mask as a vector mask (all ones where set), and back.
inline __m256i lanes(vm m) {
  const __m256i sel = _mm256_setr_epi32(1, 2, 4, 8, 16, 32, 64, 128);
  return _mm256_cmpeq_epi32(_mm256_and_si256(_mm256_set1_epi32(m), sel), sel);
}
inline vm bits(__m256 v) { return (vm)_mm256_movemask_ps(v); }

inline vf vzero() { return _mm256_setzero_ps(); }
inline vf vset(float x) { return _mm256_set1_ps(x); }
inline vf vadd(vf a, vf b) { return _mm256_add_ps(a, b); }
inline vf vsub(vf a, vf b) { return _mm256_sub_ps(a, b); }
inline vf vmul(vf a, vf b) { return _mm256_mul_ps(a, b); }
inline vf vdiv(vf a, vf b) { return _mm256_div_ps(a, b); }
inline vf vmax(vf a, vf b) { return _mm256_max_ps(a, b); }
inline vf vmin(vf a, vf b) { return _mm256_min_ps(a, b); }
inline vf vabs(vf a) { return _mm256_andnot_ps(_mm256_set1_ps(-0.f), a); }
inline vf vfma(vf a, vf b, vf c) { return _mm256_fmadd_ps(a, b, c); }
inline vf vfnma(vf a, vf b, vf c) { return _mm256_fnmadd_ps(a, b, c); }
// 1/x from the 12-bit estimate and one Newton step (~1e-7 relative; vdivps would stall the pipe).
inline vf vrcp(vf x) {
  const vf r = _mm256_rcp_ps(x);
  return vmul(r, vfnma(x, r, vset(2.f)));
}
inline vf vblend(vf src, vm m, vf a) {
  if (m == kFull) return a;
  return _mm256_blendv_ps(src, a, _mm256_castsi256_ps(lanes(m)));
}
inline vf vselect_ge0(vf x, vf a, vf b) { return _mm256_blendv_ps(b, a, _mm256_cmp_ps(x, vzero(), _CMP_GE_OQ)); }
inline vf vmaskz(vm m, vf a) { return vblend(vzero(), m, a); }
inline vf vmax_masked(vf acc, vm m, vf a) { return vblend(acc, m, vmax(acc, a)); }
inline vm vgt(vm m, vf a, vf b) { return m & bits(_mm256_cmp_ps(a, b, _CMP_GT_OQ)); }
inline vm vlt(vm m, vf a, vf b) { return m & bits(_mm256_cmp_ps(a, b, _CMP_LT_OQ)); }
inline vm vle(vm m, vf a, vf b) { return m & bits(_mm256_cmp_ps(a, b, _CMP_LE_OQ)); }
inline vm visnan(vf a) { return bits(_mm256_cmp_ps(a, a, _CMP_UNORD_Q)); }
inline float vsum(vf v) {
  __m128 s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
  s = _mm_add_ps(s, _mm_movehl_ps(s, s));
  s = _mm_add_ss(s, _mm_movehdup_ps(s));
  return _mm_cvtss_f32(s);
}
inline float vhmax(vf v) {
  __m128 s = _mm_max_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
  s = _mm_max_ps(s, _mm_movehl_ps(s, s));
  s = _mm_max_ss(s, _mm_movehdup_ps(s));
  return _mm_cvtss_f32(s);
}
// Lanes 0..3 = the adjacent-lane sums of a, lanes 4..7 = those of b (hadd interleaves the 128-bit halves).
inline vf vpair(vf a, vf b) {
  return _mm256_castpd_ps(_mm256_permute4x64_pd(_mm256_castps_pd(_mm256_hadd_ps(a, b)), 0xD8));
}
// dst[k] = vsum of row k of src (rows of 8 contiguous floats).
inline void vsum_rows(const float* src, int64_t rows, float* dst) {
  for (int64_t k = 0; k < rows; ++k) dst[k] = vsum(_mm256_loadu_ps(src + k * 8));
}
inline vf vround(vf a) { return _mm256_round_ps(a, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC); }
// p 2^n for integral n in [-126, 127] (vscale2_domain keeps exp2_ps there): 2^n built in the exponent bits,
// one exact multiply (AVX-512's scalef, without its wider range).
inline vf vscale2(vf p, vf n) {
  const __m256i e = _mm256_add_epi32(_mm256_cvtps_epi32(n), _mm256_set1_epi32(127));
  return vmul(p, _mm256_castsi256_ps(_mm256_slli_epi32(e, 23)));
}
// x clamped to the exponents vscale2 takes (results below 2^-126 flush to about 1e-38).
inline vf vscale2_domain(vf x) { return vmin(vmax(x, vset(-126.f)), vset(127.f)); }

// 8 lanes from fp32 or bf16 memory (lanes outside m read as 0 and not touched), as fp32; without a mask, all.
inline vf ld(const float* p) { return _mm256_loadu_ps(p); }
inline vf ld(const float* p, vm m) { return m == kFull ? ld(p) : _mm256_maskload_ps(p, lanes(m)); }
inline vf widen_bf16(__m128i h) { return _mm256_castsi256_ps(_mm256_slli_epi32(_mm256_cvtepu16_epi32(h), 16)); }
inline vf ld(const uint16_t* p, vm m) {
  alignas(16) uint16_t buf[8];
  const uint16_t* src = p;
  if (m != kFull) {
    for (int i = 0; i < 8; ++i) buf[i] = (m >> i) & 1 ? p[i] : 0;
    src = buf;
  }
  return widen_bf16(_mm_loadu_si128(reinterpret_cast<const __m128i*>(src)));
}
inline void st(float* p, vf v) { _mm256_storeu_ps(p, v); }
inline void st(float* p, vf v, vm m) {
  if (m == kFull)
    st(p, v);
  else
    _mm256_maskstore_ps(p, lanes(m), v);
}
// The top halves of fp32 lanes rounded to nearest even, as AVX-512's integer path does (finite values).
inline __m256i bf16_bits(vf v) {
  const __m256i u = _mm256_castps_si256(v);
  const __m256i lsb = _mm256_and_si256(_mm256_srli_epi32(u, 16), _mm256_set1_epi32(1));
  return _mm256_srli_epi32(_mm256_add_epi32(u, _mm256_add_epi32(lsb, _mm256_set1_epi32(0x7FFF))), 16);
}
// Stores the lanes of the bf16 values h (n of them) in m; all n when m is full.
template <int n, typename H>
inline void st_bf16(uint16_t* p, H h, unsigned m, unsigned full) {
  if (m == full) {
    std::memcpy(p, &h, sizeof h);
    return;
  }
  alignas(32) uint16_t buf[n];
  std::memcpy(buf, &h, sizeof h);
  for (int i = 0; i < n; ++i)
    if ((m >> i) & 1) p[i] = buf[i];
}
inline void st(uint16_t* p, vf v, vm m) {
  const __m256i b = bf16_bits(v);
  st_bf16<8>(p, _mm_packus_epi32(_mm256_castsi256_si128(b), _mm256_extracti128_si256(b, 1)), m, kFull);
}

// v as st(U*, v) rounds it, in fp32 lanes: the identity for fp32, round to nearest even for bf16.
inline vf rounded(const float*, vf v) { return v; }
inline vf rounded(const uint16_t*, vf v) { return _mm256_castsi256_ps(_mm256_slli_epi32(bf16_bits(v), 16)); }

#include "simd_common.h"

}  // namespace corrmamba::simd8

namespace corrmamba::simd2 {

namespace s8 = corrmamba::simd8;

struct vf {
  __m256 lo, hi;
};
using vm = uint16_t;
constexpr int kLanes = 16;
constexpr vm kFull = 0xFFFF;
constexpr int kVfRegs = 8;  // vf values the register file holds (16 ymm)

inline vm tail(int64_t cnt) { return cnt >= 16 ? kFull : (vm)((1u << cnt) - 1u); }
inline s8::vm lo8(vm m) { return (s8::vm)(m & 0xFF); }
inline s8::vm hi8(vm m) { return (s8::vm)(m >> 8); }
inline vm join(s8::vm lo, s8::vm hi) { return (vm)(lo | (unsigned)hi << 8); }

// Each op is simd8's on both halves.
inline vf vzero() { return {s8::vzero(), s8::vzero()}; }
inline vf vset(float x) { return {s8::vset(x), s8::vset(x)}; }
inline vf vadd(vf a, vf b) { return {s8::vadd(a.lo, b.lo), s8::vadd(a.hi, b.hi)}; }
inline vf vsub(vf a, vf b) { return {s8::vsub(a.lo, b.lo), s8::vsub(a.hi, b.hi)}; }
inline vf vmul(vf a, vf b) { return {s8::vmul(a.lo, b.lo), s8::vmul(a.hi, b.hi)}; }
inline vf vdiv(vf a, vf b) { return {s8::vdiv(a.lo, b.lo), s8::vdiv(a.hi, b.hi)}; }
inline vf vmax(vf a, vf b) { return {s8::vmax(a.lo, b.lo), s8::vmax(a.hi, b.hi)}; }
inline vf vmin(vf a, vf b) { return {s8::vmin(a.lo, b.lo), s8::vmin(a.hi, b.hi)}; }
inline vf vfma(vf a, vf b, vf c) { return {s8::vfma(a.lo, b.lo, c.lo), s8::vfma(a.hi, b.hi, c.hi)}; }
inline vf vfnma(vf a, vf b, vf c) { return {s8::vfnma(a.lo, b.lo, c.lo), s8::vfnma(a.hi, b.hi, c.hi)}; }
inline vf vblend(vf src, vm m, vf a) { return {s8::vblend(src.lo, lo8(m), a.lo), s8::vblend(src.hi, hi8(m), a.hi)}; }
inline vf vmaskz(vm m, vf a) { return vblend(vzero(), m, a); }
inline vf vmax_masked(vf acc, vm m, vf a) { return vblend(acc, m, vmax(acc, a)); }
inline vm vgt(vm m, vf a, vf b) { return join(s8::vgt(lo8(m), a.lo, b.lo), s8::vgt(hi8(m), a.hi, b.hi)); }
inline vm visnan(vf a) { return join(s8::visnan(a.lo), s8::visnan(a.hi)); }
inline float vsum(vf a) { return s8::vsum(s8::vadd(a.lo, a.hi)); }
inline float vhmax(vf a) { return s8::vhmax(s8::vmax(a.lo, a.hi)); }
inline vf vround(vf a) { return {s8::vround(a.lo), s8::vround(a.hi)}; }
inline vf vscale2(vf p, vf n) { return {s8::vscale2(p.lo, n.lo), s8::vscale2(p.hi, n.hi)}; }
inline vf vscale2_domain(vf x) { return {s8::vscale2_domain(x.lo), s8::vscale2_domain(x.hi)}; }

// 16 lanes from fp32 or bf16 memory (lanes outside m read as 0 and not touched), as fp32.
inline vf ld(const float* p, vm m) { return {s8::ld(p, lo8(m)), s8::ld(p + 8, hi8(m))}; }
inline vf ld(const uint16_t* p, vm m) {
  if (m != kFull) return {s8::ld(p, lo8(m)), s8::ld(p + 8, hi8(m))};
  const __m256i h = _mm256_loadu_si256(reinterpret_cast<const __m256i*>(p));
  return {s8::widen_bf16(_mm256_castsi256_si128(h)), s8::widen_bf16(_mm256_extracti128_si256(h, 1))};
}
inline void st(float* p, vf v, vm m) {
  s8::st(p, v.lo, lo8(m));
  s8::st(p + 8, v.hi, hi8(m));
}
inline void st(uint16_t* p, vf v, vm m) {
  // packus interleaves the 128-bit halves: the permute puts the 16 values back in order.
  const __m256i h = _mm256_permute4x64_epi64(_mm256_packus_epi32(s8::bf16_bits(v.lo), s8::bf16_bits(v.hi)), 0xD8);
  s8::st_bf16<16>(p, h, m, kFull);
}

inline vf rounded(const float*, vf v) { return v; }
inline vf rounded(const uint16_t* p, vf v) { return {s8::rounded(p, v.lo), s8::rounded(p, v.hi)}; }

#include "simd_common.h"

}  // namespace corrmamba::simd2

#pragma GCC pop_options
