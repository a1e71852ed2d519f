// The kNN's vector kernels (the brute force and the sorted sweep, knn.cpp), written once in the vocabulary of
// simd.h / simd_avx2.h (kLanes candidates at a time: 16 on AVX-512, 8 on AVX2) and included by knn.cpp inside
// each ISA's namespace, under its target pragma and fp-contract=off: no include guard and no includes of its
// own. Set, offer and kInf are knn.cpp's.

// Anchors per group: each candidate load is shared by them, as many as the registers hold beside it.
constexpr int kGroup = kVfRegs / 8;

// Anchors a .. a + A - 1 broadcast, and their lists' k-th distances as thresholds.
template <int A>
inline void load_anchors(const Set& s, int64_t a, const float* kd, int64_t k, vf (&ax)[A][4], vf (&thr)[A]) {
#pragma GCC unroll 4
  for (int r = 0; r < A; ++r) {
#pragma GCC unroll 4
    for (int c = 0; c < 4; ++c) ax[r][c] = vset(s.c[c][a + r]);
    thr[r] = vset(kd[r * k + k - 1]);
  }
}

// kLanes candidates' squared distances to one anchor: ((e0² + e1²) + e2²) + e3², each term rounded (no fma).
inline vf dist_to(const vf (&cv)[4], const vf (&a)[4]) {
  vf e = vsub(cv[0], a[0]);
  vf d = vmul(e, e);
#pragma GCC unroll 4
  for (int c = 1; c < 4; ++c) {
    e = vsub(cv[c], a[c]);
    d = vadd(d, vmul(e, e));
  }
  return d;
}

// Candidates [j0, j0 + kLanes) (lanes in `valid`; cv their coordinates) offered to A anchors: the lanes that
// pass a threshold (below it; `le`: at or below, ties then decided by index) enter, and it is reloaded.
template <int A, bool le>
inline void offer_block(const Set& s, int64_t j0, vm valid, const vf (&cv)[4], const vf (&ax)[A][4], vf (&thr)[A],
                        float* kd, int32_t* ki, int64_t k) {
  alignas(64) float dist[kLanes];
#pragma GCC unroll 4
  for (int r = 0; r < A; ++r) {
    const vf d = dist_to(cv, ax[r]);
    const vm m = le ? vle(valid, d, thr[r]) : vlt(valid, d, thr[r]);
    if (!m) continue;
    st(dist, d);
    offer(dist, m, s, j0, kd + r * k, ki + r * k, k);
    thr[r] = vset(kd[r * k + k - 1]);
  }
}

// Brute force: every candidate, in index order, for anchors a .. a + A - 1. Full loads: the set is padded.
template <int A>
void group(const Set& s, int64_t a, float* kd, int32_t* ki, int64_t k) {
  vf ax[A][4], thr[A];
  load_anchors<A>(s, a, kd, k, ax, thr);
  for (int64_t j0 = 0; j0 < s.n; j0 += kLanes) {
    vf cv[4];
#pragma GCC unroll 4
    for (int c = 0; c < 4; ++c) cv[c] = ld(s.c[c] + j0);
    offer_block<A, false>(s, j0, tail(s.n - j0), cv, ax, thr, kd, ki, k);
  }
}

void rows(const Set& s, int64_t a, int64_t count, float* kd, int32_t* ki, int64_t k) {
  int64_t r = 0;
  for (; r + kGroup <= count; r += kGroup) group<kGroup>(s, a + r, kd + r * k, ki + r * k, k);
  for (; r < count; ++r) group<1>(s, a + r, kd + r * k, ki + r * k, k);
}

// One block of sorted candidates [j0, j0 + kLanes) (lanes in `valid`) offered to A anchors.
template <int A>
inline void sweep_block(const Set& s, int64_t j0, vm valid, const vf (&ax)[A][4], vf (&thr)[A], float* kd,
                        int32_t* ki, int64_t k) {
  vf cv[4];
#pragma GCC unroll 4
  for (int c = 0; c < 4; ++c) cv[c] = ld(s.c[c] + j0, valid);
  offer_block<A, true>(s, j0, valid, cv, ax, thr, kd, ki, k);
}

// Whether no sorted candidate at or beyond position j (on the side where |c0 - a0| grows) can enter any of
// the A anchors' lists: the first coordinate's rounded square, a lower bound of every such distance, exceeds
// each k-th distance.
template <int A>
inline bool side_done(const Set& s, int64_t j, const float (&a0)[A], const float* kd, int64_t k) {
  for (int r = 0; r < A; ++r) {
    const float e = s.c[0][j] - a0[r];
    if (!(e * e > kd[r * k + k - 1])) return false;
  }
  return true;
}

// Anchors at sorted positions p0 .. p0 + A - 1: candidates from p0 rightwards and from p0 - 1 leftwards, a
// block of kLanes at a time on each side in turn, each side until side_done.
template <int A>
void sweep(const Set& s, int64_t p0, float* kd, int32_t* ki, int64_t k) {
  vf ax[A][4], thr[A];
  load_anchors<A>(s, p0, kd, k, ax, thr);
  float a0[A];
  for (int r = 0; r < A; ++r) a0[r] = s.c[0][p0 + r];
  int64_t right = p0, left = p0;  // next right block starts at `right`; next left block ends before `left`
  bool go_right = right < s.n, go_left = left > 0;
  while (go_right || go_left) {
    if (go_right) {
      const int64_t w = s.n - right < kLanes ? s.n - right : kLanes;
      sweep_block<A>(s, right, tail(w), ax, thr, kd, ki, k);
      right += w;
      go_right = right < s.n && !side_done<A>(s, right, a0, kd, k);
    }
    if (go_left) {
      const int64_t lo = left > kLanes ? left - kLanes : 0;
      sweep_block<A>(s, lo, tail(left - lo), ax, thr, kd, ki, k);
      left = lo;
      go_left = left > 0 && !side_done<A>(s, left - 1, a0, kd, k);
    }
  }
}

void sweep_rows(const Set& s, int64_t p, int64_t count, float* kd, int32_t* ki, int64_t k) {
  int64_t r = 0;
  for (; r + kGroup <= count; r += kGroup) sweep<kGroup>(s, p + r, kd + r * k, ki + r * k, k);
  for (; r < count; ++r) sweep<1>(s, p + r, kd + r * k, ki + r * k, k);
}
