// Blocked brute-force kNN: each set is transposed once to SoA, candidates are scanned 16 (AVX-512) or 8
// (AVX2) at a time against a few anchors at once (each candidate load is shared), and each anchor keeps a
// sorted k-list whose k-th distance is the vector threshold, so a block with no closer candidate costs one
// compare and insertions are rare. Memory is O(B N + threads * k), never N^2. The vector kernels are
// knn_kernel.h, written once for both ISAs; rows_scalar is the plain copy.
//
// Ties: every k-list is ordered by (distance, index), so equal distances keep the lower index first, exactly
// like a stable sort of the row, in whatever order candidates come.
//
// Sets of kSweepMin points or more are swept instead (on either vector ISA): the points sorted by their first
// coordinate, each group of anchors scans its sorted neighbourhood outward in both directions and stops on a
// side once the first coordinate's rounded square alone exceeds every anchor's k-th distance. Every distance
// is a sum of non-negative rounded terms, so no point past that bound can enter: the result is the brute
// force's, from a fraction of its distances.
#include "knn.h"

#include <algorithm>
#include <atomic>
#include <cmath>
#include <limits>
#include <vector>

#include "bindings.h"
#include "isa_guard.h"
#include "pool.h"
#include "radix.h"
#include "simd.h"
#include "simd_avx2.h"

// The distance must be the plain sum of rounded squares (the Python reference's arithmetic): never let the
// compiler fuse a multiply into the following add.
#pragma GCC optimize("fp-contract=off")

namespace {

constexpr int64_t kAnchorsPerItem = 32;  // one work item = (set, 32 anchors): small enough to balance 2 threads
constexpr int64_t kSweepMin = 256;       // points of a set from which the sorted sweep beats the brute force
constexpr float kInf = std::numeric_limits<float>::infinity();

// (d, j) comes before the k-list entry (kd, ki) in (distance, index) order.
inline bool before(float d, int32_t j, float kd, int32_t ki) { return d < kd || (d == kd && j < ki); }

// Offers candidate (d, j) to one anchor's k-list (distances kd, indices ki, sorted by (distance, index); empty
// slots hold (inf, -1)): it enters when finite and before the last entry. The brute force offers candidates
// in index order, where this is "a strictly smaller distance"; the sweep in any order.
inline void klist_offer(float* kd, int32_t* ki, int64_t k, float d, int32_t j) {
  if (!(d < kInf) || !before(d, j, kd[k - 1], ki[k - 1])) return;
  int64_t p = k - 1;
  while (p > 0 && before(d, j, kd[p - 1], ki[p - 1])) {
    kd[p] = kd[p - 1];
    ki[p] = ki[p - 1];
    --p;
  }
  kd[p] = d;
  ki[p] = j;
}

// Every slot of anchor a's output row holds a itself (no neighbours: padded, non-finite, or past its list).
inline void self_row(int64_t* row, int64_t a, int64_t k) {
  for (int64_t q = 0; q < k; ++q) row[q] = a;
}

// Candidate coordinates of one set, SoA: c[0..3] each hold n floats (zero-padded to a multiple of 16); idx,
// for a sorted set, the original index of each position (nullptr: positions are indices).
struct Set {
  const float* c[4];
  int64_t n;
  const int32_t* idx = nullptr;
};

// The lanes in mask `m` of the candidates j0.. (distances in `dist`) offered to one anchor's k-list: the lanes
// whose distance passed the threshold when tested. Their indices are the set's (idx of the sorted set).
inline void offer(const float* dist, uint32_t m, const Set& s, int64_t j0, float* kd, int32_t* ki, int64_t k) {
  while (m) {
    const int lane = __builtin_ctz(m);
    m &= m - 1;
    klist_offer(kd, ki, k, dist[lane], s.idx ? s.idx[j0 + lane] : static_cast<int32_t>(j0 + lane));
  }
}

void rows_scalar(const Set& s, int64_t a, int64_t count, float* kd, int32_t* ki, int64_t k) {
  for (int64_t r = 0; r < count; ++r) {
    const float a0 = s.c[0][a + r], a1 = s.c[1][a + r], a2 = s.c[2][a + r], a3 = s.c[3][a + r];
    float* d_r = kd + r * k;
    int32_t* i_r = ki + r * k;
    for (int64_t j = 0; j < s.n; ++j) {
      const float e0 = s.c[0][j] - a0, e1 = s.c[1][j] - a1, e2 = s.c[2][j] - a2, e3 = s.c[3][j] - a3;
      float d = e0 * e0;
      d = d + e1 * e1;
      d = d + e2 * e2;
      d = d + e3 * e3;
      klist_offer(d_r, i_r, k, d, static_cast<int32_t>(j));
    }
  }
}

// The vector kernels (knn_kernel.h), compiled twice: for AVX-512 and for AVX2 + FMA, each copy in its own
// namespace under its own target pragma.
#pragma GCC push_options
#pragma GCC target("avx512f,avx512bw,avx512dq,avx512vl,avx512bf16,fma,avx2")
namespace k512 {
using namespace corrmamba::simd;
#include "knn_kernel.h"
}  // namespace k512
#pragma GCC pop_options

#pragma GCC push_options
#pragma GCC target("avx2,fma")
namespace k2 {
using namespace corrmamba::simd8;
#include "knn_kernel.h"
}  // namespace k2
#pragma GCC pop_options

int64_t resolve_isa(int64_t isa) {
  const bool has512 = corrmamba::use_avx512(), has2 = corrmamba::use_avx2();
  if (isa < 0) return has512 ? 2 : (has2 ? 1 : 0);
  TORCH_CHECK(isa <= 2, "knn: unknown isa ", isa);
  TORCH_CHECK(isa != 2 || has512, "knn: AVX-512 is above the ISA level");
  TORCH_CHECK(isa != 1 || has2, "knn: AVX2/FMA is above the ISA level");
  return isa;
}

}  // namespace

namespace corrmamba {

at::Tensor knn(const at::Tensor& x, const c10::optional<at::Tensor>& lengths, int64_t k, int64_t isa) {
  TORCH_CHECK(x.device().is_cpu() && x.scalar_type() == at::kFloat && x.is_contiguous() && x.dim() == 3 &&
                  x.size(2) == 4,
              "knn: x must be a contiguous float32 CPU tensor of shape (B, N, 4), got ", x.sizes());
  TORCH_CHECK(k >= 0, "knn: k must be >= 0");
  const int64_t B = x.size(0), N = x.size(1);
  TORCH_CHECK(N <= std::numeric_limits<int32_t>::max(), "knn: too many points");
  std::vector<int64_t> len(static_cast<size_t>(B), N);
  if (lengths.has_value() && lengths->defined()) {
    const at::Tensor& l = *lengths;
    TORCH_CHECK(l.device().is_cpu() && l.scalar_type() == at::kLong && l.dim() == 1 && l.size(0) == B,
                "knn: lengths must be an int64 CPU tensor of shape (B,)");
    const at::Tensor lc = l.contiguous();
    for (int64_t b = 0; b < B; ++b) {
      len[b] = lc.data_ptr<int64_t>()[b];
      TORCH_CHECK(len[b] >= 0 && len[b] <= N, "knn: lengths[", b, "] = ", len[b], " is outside [0, ", N, "]");
    }
  }
  const int64_t use = resolve_isa(isa);
  at::Tensor out = at::empty({B, N, k}, x.options().dtype(at::kLong));
  if (B == 0 || N == 0 || k == 0) return out;

  // SoA copy (B, 4, Np), zero-padded so full-width loads past n stay inside the buffer.
  const int64_t Np = (N + 15) / 16 * 16;
  at::Tensor soa = at::zeros({B, 4, Np}, x.options());
  const float* xp = x.data_ptr<float>();
  float* sp = soa.data_ptr<float>();
  for (int64_t b = 0; b < B; ++b)
    for (int64_t i = 0; i < len[b]; ++i)
      for (int64_t c = 0; c < 4; ++c) sp[(b * 4 + c) * Np + i] = xp[(b * N + i) * 4 + c];

  int64_t* op = out.data_ptr<int64_t>();
  // Sets to sweep: their points with a finite first coordinate sorted by it (ties by index), SoA, with the
  // original indices. The others (non-finite; every distance to them is non-finite) and padded anchors keep
  // themselves in every slot.
  std::vector<char> sweep(static_cast<size_t>(B), 0);
  std::vector<int64_t> sorted_n(static_cast<size_t>(B), 0);
  at::Tensor sorted_soa, sorted_idx;
  float* ss = nullptr;
  int32_t* si = nullptr;
  for (int64_t b = 0; b < B; ++b) sweep[b] = use >= 1 && len[b] >= kSweepMin;
  if (std::find(sweep.begin(), sweep.end(), 1) != sweep.end()) {
    sorted_soa = at::zeros({B, 4, Np}, x.options());
    sorted_idx = at::empty({B, Np}, x.options().dtype(at::kInt));
    ss = sorted_soa.data_ptr<float>();
    si = sorted_idx.data_ptr<int32_t>();
    corrmamba::parallel_for(0, B, 1, [&](int64_t lo, int64_t hi) {
      for (int64_t b = lo; b < hi; ++b) {
        if (!sweep[b]) continue;
        const float* c0 = sp + b * 4 * Np;
        int32_t* order = si + b * Np;
        std::vector<uint32_t> key(N), key2(N);
        std::vector<int32_t> idx(N), idx2(N);
        int64_t m = 0;
        for (int64_t i = 0; i < N; ++i) {
          if (i < len[b] && std::isfinite(c0[i])) {
            key[m] = float_order_key(c0[i]);
            idx[m++] = static_cast<int32_t>(i);
          } else {
            self_row(op + (b * N + i) * k, i, k);
          }
        }
        radix_sort_stable(key, idx, key2, idx2, m);  // by c0, ties in index order
        std::copy(idx.begin(), idx.begin() + m, order);
        for (int64_t c = 0; c < 4; ++c)
          for (int64_t p = 0; p < m; ++p) ss[(b * 4 + c) * Np + p] = sp[(b * 4 + c) * Np + order[p]];
        sorted_n[b] = m;
      }
    });
  }
  const int64_t per_set = (N + kAnchorsPerItem - 1) / kAnchorsPerItem;
  const int64_t items = B * per_set;
  const int64_t threads = std::max<int64_t>(1, std::min<int64_t>(corrmamba::pool_threads(), items));
  // Dynamic hand-out, as in the scan: on a shared CPU a descheduled thread must not hold a fixed share.
  std::atomic<int64_t> next{0};
  corrmamba::parallel_for(0, threads, 1, [&](int64_t, int64_t) {
    std::vector<float> kd(static_cast<size_t>(kAnchorsPerItem * k));
    std::vector<int32_t> ki(static_cast<size_t>(kAnchorsPerItem * k));
    for (int64_t it = next.fetch_add(1); it < items; it = next.fetch_add(1)) {
      const int64_t b = it / per_set;
      const int64_t a0 = (it % per_set) * kAnchorsPerItem;
      const int64_t a1 = std::min(a0 + kAnchorsPerItem, N);
      // Positions a0 .. a1 of the set: anchors in index order, or the swept points in sorted order.
      const bool swept = sweep[b];
      const int64_t n = swept ? sorted_n[b] : len[b];
      const int64_t count = std::max<int64_t>(0, std::min(a1, n) - a0);  // positions with an anchor's list
      const float* base = (swept ? ss : sp) + b * 4 * Np;
      const Set s{{base, base + Np, base + 2 * Np, base + 3 * Np}, n, swept ? si + b * Np : nullptr};
      if (count > 0) {
        std::fill(kd.begin(), kd.begin() + count * k, kInf);
        std::fill(ki.begin(), ki.begin() + count * k, -1);
        if (use == 2)
          (swept ? k512::sweep_rows : k512::rows)(s, a0, count, kd.data(), ki.data(), k);
        else if (use == 1)
          (swept ? k2::sweep_rows : k2::rows)(s, a0, count, kd.data(), ki.data(), k);
        else
          rows_scalar(s, a0, count, kd.data(), ki.data(), k);
      }
      for (int64_t r = 0; r < count; ++r) {
        const int64_t a = s.idx ? s.idx[a0 + r] : a0 + r;
        int64_t* row = op + (b * N + a) * k;
        for (int64_t q = 0; q < k; ++q) row[q] = ki[r * k + q] >= 0 ? ki[r * k + q] : a;
      }
      if (!swept)  // padded anchors (a swept set's rows without a list were written with its order)
        for (int64_t a = a0 + count; a < a1; ++a) self_row(op + (b * N + a) * k, a, k);
    }
  });
  return out;
}

void register_knn(pybind11::module& m) {
  m.def("knn", &knn, "exact kNN graph of correspondence sets (fp32, no N x N matrix)", pybind11::arg("x"),
        pybind11::arg("lengths"), pybind11::arg("k"), pybind11::arg("isa") = -1);
}

}  // namespace corrmamba
