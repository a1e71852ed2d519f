// Vector helpers written once in the vocabulary of simd.h (AVX-512) and simd_avx2.h (AVX2): each of those
// includes this file inside its own namespace, under its own target pragma. No include guard and no includes
// of its own, on purpose: it is text for those two headers only.

// relu(v a + s): a norm unit's per-channel affine and ReLU (the same fma everywhere, so fused and separate
// ops store the same values).
inline vf affine_relu(vf v, vf a, vf s) { return vmax(vfma(v, a, s), vzero()); }

// e^x, |error| ~2e-7 relative: range reduction to 2^n e^r, degree-6 polynomial.
inline vf exp_ps(vf x) {
  x = vmin(vmax(x, vset(-87.f)), vset(87.f));
  const vf n = vround(vmul(x, vset(1.44269504088896341f)));
  vf r = vfnma(n, vset(0.693145751953125f), x);
  r = vfnma(n, vset(1.428606765330187e-06f), r);
  vf p = vset(1.f / 720.f);
  p = vfma(p, r, vset(1.f / 120.f));
  p = vfma(p, r, vset(1.f / 24.f));
  p = vfma(p, r, vset(1.f / 6.f));
  p = vfma(p, r, vset(0.5f));
  p = vfma(p, r, vset(1.f));
  p = vfma(p, r, vset(1.f));
  return vscale2(p, n);  // p * 2^n, exact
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
