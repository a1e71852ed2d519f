// Vector helpers written once in the vocabulary of simd.h (AVX-512) and simd_avx2.h (AVX2, 8 and 16 lanes):
// each of those includes this file inside its own namespace, under its own target pragma. No include guard
// and no includes of its own, on purpose: it is text for those headers only.

// relu(v a + s): a norm unit's per-channel affine and ReLU (the same fma everywhere, so fused and separate
// ops store the same values).
inline vf affine_relu(vf v, vf a, vf s) { return vmax(vfma(v, a, s), vzero()); }

// 2^f for f in [-1/2, 1/2]: degree-5 relative-error minimax fit, 1.8e-7 max in fp32.
inline vf exp2_frac(vf f) {
  vf p = vset(1.326472731307149e-3f);
  p = vfma(p, f, vset(9.671512991189957e-3f));
  p = vfma(p, f, vset(5.550733581185341e-2f));
  p = vfma(p, f, vset(0.24022242426872253f));
  p = vfma(p, f, vset(0.6931470036506653f));
  return vfma(p, f, vset(1.f));
}

// 2^x = 2^k 2^f, k = round(x), f = x - k (exact).
inline vf exp2_ps(vf x) {
  x = vscale2_domain(x);
  const vf k = vround(x);
  return vscale2(exp2_frac(vsub(x, k)), k);
}

// e^x, |error| < 2e-7 relative, by the same polynomial: e^x = 2^n e^r, r = x - n ln 2 with ln 2 in two parts
// (r good to a few of its ulp; exp2_ps(x log2 e) would carry that product's rounding, up to 2^-24 |x log2 e|,
// into the result), e^r = 2^(r log2 e).
inline vf exp_ps(vf x) {
  const vf log2e = vset(1.44269504088896341f);
  x = vmin(vmax(x, vset(-87.f)), vset(87.f));
  const vf n = vround(vmul(x, log2e));
  vf r = vfnma(n, vset(0.693145751953125f), x);
  r = vfnma(n, vset(1.428606765330187e-06f), r);
  return vscale2(exp2_frac(vmul(r, log2e)), n);  // exact scaling
}

// 1 / (1 + e^-v)
inline vf sigmoid_ps(vf v) {
  const vf one = vset(1.f);
  return vdiv(one, vadd(one, exp_ps(vsub(vzero(), v))));
}

// The unnormalized softmax of a row whose maximum over its first n values is known: y = e^(x - max) over
// those (rounded to U), 0 after; returns 1 / the sum of the stored values (0 for an empty row).
template <typename U>
inline float exp_row(const float* row, float max, int64_t n, int64_t L, U* yr) {
  const vf vmx = vset(max);
  vf sum = vzero();
  for (int64_t c0 = 0; c0 < L; c0 += 16) {
    const vm m = tail(L - c0);
    const vm valid = c0 < n ? tail(n - c0) & m : (vm)0;
    const vf e = rounded(yr, vmaskz(valid, exp_ps(vsub(ld(row + c0, m), vmx))));
    st(yr + c0, e, m);
    sum = vadd(sum, e);
  }
  const float total = vsum(sum);
  return total > 0.f ? 1.f / total : 0.f;
}

// Softmax of one row of L values over its first n (fp32 statistics; the rest, and the whole row when n = 0,
// get 0). When U is bf16 the sum is of the rounded values, so what is stored sums to 1 as closely as it can.
template <typename T, typename U>
inline void softmax_row(const T* xr, int64_t n, int64_t L, U* yr) {
  vf mx = vset(-INFINITY);
  for (int64_t c0 = 0; c0 < n; c0 += 16) {
    const vm m = tail(n - c0);
    mx = vmax_masked(mx, m, ld(xr + c0, m));
  }
  const vf vmx = vset(vhmax(mx));
  vf sum = vzero();
  // First pass writes e^(x - max) (rounded to U when U is bf16: the sum then matches what is stored).
  for (int64_t c0 = 0; c0 < L; c0 += 16) {
    const vm m = tail(L - c0);
    const vm valid = c0 < n ? tail(n - c0) & m : (vm)0;
    const vf e = vmaskz(valid, exp_ps(vsub(ld(xr + c0, m), vmx)));
    st(yr + c0, e, m);
    sum = vadd(sum, ld(yr + c0, m));
  }
  const float total = vsum(sum);
  const vf inv = vset(total > 0.f ? 1.f / total : 0.f);
  for (int64_t c0 = 0; c0 < L; c0 += 16) {
    const vm m = tail(L - c0);
    st(yr + c0, vmul(ld(yr + c0, m), inv), m);
  }
}
