// Union-find with union by size and path halving, over uint32 vertex ids (clouds are
// indexed with uint32, common.h's kMaxPoints). Shared by the spanning forest
// (orient.cpp) and the dipole segments (dipole.cpp).
#pragma once
#include <cstdint>
#include <numeric>
#include <utility>
#include <vector>

namespace sne {

// A hint that *p will be read soon (no effect where the compiler has no such builtin).
inline void prefetch(const void* p) {
#if defined(__GNUC__) || defined(__clang__)
  __builtin_prefetch(p);
#else
  (void)p;
#endif
}

struct UnionFind {
  std::vector<uint32_t> parent, size;
  uint64_t steps = 0;  // parent-pointer hops, the work that could degrade
  explicit UnionFind(size_t n) : parent(n), size(n, 1) {
    std::iota(parent.begin(), parent.end(), 0u);
  }
  uint32_t find(uint32_t x) {
    while (parent[x] != x) {
      parent[x] = parent[parent[x]];
      x = parent[x];
      ++steps;
    }
    return x;
  }
  bool unite(uint32_t x, uint32_t y) {
    x = find(x);
    y = find(y);
    if (x == y) return false;
    if (size[x] < size[y]) std::swap(x, y);
    parent[y] = x;
    size[x] += size[y];
    return true;
  }
};

}  // namespace sne
