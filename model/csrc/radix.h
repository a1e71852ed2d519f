// A stable LSD radix sort of 32-bit keys (three counting passes of 11 bits), shared by the CSLB order
// (ops.cpp, sort_desc) and the kNN's sweep order (knn.cpp): O(N), where a comparison sort of 2000 floats took
// ~100-150 µs on the caller alone while the other thread waited.
#pragma once
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <vector>

namespace corrmamba {

// Unsigned order = float order (-0 equal to +0, every NaN as one quiet NaN above +inf).
inline uint32_t float_order_key(float v) {
  v += 0.0f;  // -0 -> +0
  if (std::isnan(v)) v = std::numeric_limits<float>::quiet_NaN();
  uint32_t u;
  std::memcpy(&u, &v, 4);
  return (u & 0x80000000u) ? ~u : (u | 0x80000000u);
}

// Sorts (key, idx) pairs by key, equal keys keeping their order; key2 and idx2 are scratch of the same size.
template <class I>
void radix_sort_stable(std::vector<uint32_t>& key, std::vector<I>& idx, std::vector<uint32_t>& key2,
                       std::vector<I>& idx2, int64_t n) {
  for (int shift = 0; shift < 32; shift += 11) {
    int64_t count[2049] = {0};
    for (int64_t i = 0; i < n; ++i) ++count[((key[i] >> shift) & 2047u) + 1];
    for (int d = 0; d < 2048; ++d) count[d + 1] += count[d];
    for (int64_t i = 0; i < n; ++i) {
      const int64_t at = count[(key[i] >> shift) & 2047u]++;
      key2[at] = key[i];
      idx2[at] = idx[i];
    }
    key.swap(key2);
    idx.swap(idx2);
  }
}

}  // namespace corrmamba
