// Morton (Z-order) codes: the one query/point reordering every kernel uses for
// cache locality (knn.cpp, patches.cpp, normals.cpp). Consecutive entries of the
// order are near each other in space, so they touch the same tree nodes.
#pragma once
#include <algorithm>
#include <cstddef>
#include <cstdint>
#include <utility>
#include <vector>

namespace sne {

// Spread the low 21 bits of x to every third bit.
inline uint64_t morton_spread3(uint64_t x) {
  x &= 0x1fffff;
  x = (x | x << 32) & 0x1f00000000ffffULL;
  x = (x | x << 16) & 0x1f0000ff0000ffULL;
  x = (x | x << 8) & 0x100f00f00f00f00fULL;
  x = (x | x << 4) & 0x10c30c30c30c30c3ULL;
  x = (x | x << 2) & 0x1249249249249249ULL;
  return x;
}

// The order of the m points q (m, 3) along a Z-order curve over their bounding
// box, on a 2^21 grid per axis; equal codes keep index order (deterministic).
inline std::vector<uint32_t> morton_order(const float* q, size_t m) {
  std::vector<uint32_t> order(m);
  if (m == 0) return order;
  double lo[3] = {q[0], q[1], q[2]}, hi[3] = {q[0], q[1], q[2]};
  for (size_t i = 1; i < m; ++i)
    for (int d = 0; d < 3; ++d) {
      lo[d] = std::min(lo[d], static_cast<double>(q[3 * i + d]));
      hi[d] = std::max(hi[d], static_cast<double>(q[3 * i + d]));
    }
  double ext = 0;
  for (int d = 0; d < 3; ++d) ext = std::max(ext, hi[d] - lo[d]);
  const double inv = ext > 0 ? 2097151.0 / ext : 0.0;
  std::vector<std::pair<uint64_t, uint32_t>> keys(m);
  for (size_t i = 0; i < m; ++i) {
    uint64_t code = 0;
    for (int d = 0; d < 3; ++d) {
      const double t = (static_cast<double>(q[3 * i + d]) - lo[d]) * inv;
      code |= morton_spread3(static_cast<uint64_t>(std::min(std::max(t, 0.0), 2097151.0))) << d;
    }
    keys[i] = {code, static_cast<uint32_t>(i)};
  }
  std::sort(keys.begin(), keys.end());
  for (size_t i = 0; i < m; ++i) order[i] = keys[i].second;
  return order;
}

}  // namespace sne
