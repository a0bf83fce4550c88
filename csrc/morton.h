// Morton (Z-order) bit interleaving, shared by the kernels that reorder queries
// or points for cache locality (knn.cpp, normals.cpp).
#pragma once
#include <cstdint>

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

}  // namespace sne
