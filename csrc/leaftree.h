// LeafTree: a balanced kd-tree built in parallel, for exact all-points k-NN
// ("every point's k nearest points of the same cloud"), the neighbourhoods of
// the classical normals (normals.cpp) and of _core.knn_self (knn.cpp).
//
// Why not the nanoflann KDTree (kdtree.h) here: its build is single-threaded
// (a third of a PCA call's time at 1M points on 2 cores) and it searches one
// query at a time. This tree
//  * builds level by level with parallel_for (the top split runs alone, the
//    levels below on all workers, then whole subtrees per worker);
//  * stores its points in leaf order (SoA), so a leaf is contiguous;
//  * searches one leaf's points (<= 16 queries) together: one traversal per
//    leaf, pruned by the box-to-box distance against the worst current k-th
//    distance of the batch, with a 16-wide distance loop the compiler
//    vectorises. The tree's own leaf order is spatially coherent, so no
//    separate Morton sort of the queries is needed.
//
// Exact result contract (independent of the tree's shape, of the worker count
// and of the traversal order): the k smallest (squared distance, input row)
// pairs in lexicographic order, distances computed in float32 exactly as
// nanoflann's L2_Simple_Adaptor does ((dx*dx + dy*dy) + dz*dz, dx = q - p).
// So ties, including ties for the k-th place, are settled by input row.
#pragma once
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <utility>
#include <vector>
#if defined(__SSE2__)
#include <immintrin.h>
#endif

#include "parallel.h"

namespace sne {

class LeafTree {
 public:
  static constexpr size_t kLeafMax = 16;  // leaves hold 8..16 points (all at one depth)

  // pts: (n, 3) float32, finite (callers check). workers: resolved thread count.
  LeafTree(const float* pts, size_t n, int workers) : n_(n) {
    depth_ = 0;
    while ((n_ >> depth_) + ((n_ & ((size_t(1) << depth_) - 1)) ? 1 : 0) > kLeafMax) ++depth_;
    const size_t nodes = (size_t(2) << depth_) - 1;
    lo_.resize(nodes);
    hi_.resize(nodes);
    box_.resize(6 * nodes);
    std::vector<Item> items(n_);
    parallel_for(n_, workers, 1 << 18, [&](size_t b, size_t e) {
      for (size_t i = b; i < e; ++i) items[i] = {pts[3 * i], pts[3 * i + 1], pts[3 * i + 2], static_cast<uint32_t>(i)};
    });
    x_.resize(n_);
    y_.resize(n_);
    z_.resize(n_);
    id_.resize(n_);
    lo_[0] = 0;
    hi_[0] = static_cast<uint32_t>(n_);
    // Level by level while there are fewer nodes than a few per worker, then
    // one block per subtree: its splits, its leaves (SoA copy, boxes) and its
    // inner boxes, so the whole build is a handful of parallel regions (each
    // ends at a barrier, and under load a barrier waits for a descheduled thread).
    int d = 0;
    const size_t want = static_cast<size_t>(std::max(workers, 1)) * 4;
    for (; d < depth_ && (size_t(1) << d) < want; ++d) {
      const size_t first = (size_t(1) << d) - 1, count = size_t(1) << d;
      parallel_for(count, workers, 1, [&](size_t b, size_t e) {
        for (size_t j = b; j < e; ++j) split(items, first + j);
      });
    }
    const size_t first = (size_t(1) << d) - 1, count = size_t(1) << d;
    parallel_for(count, workers, 1, [&](size_t b, size_t e) {
      for (size_t j = b; j < e; ++j) {
        build_subtree(items, first + j, d);
        finish_subtree(items, j, d);
      }
    });
    for (int lv = d - 1; lv >= 0; --lv) inner_boxes(lv, 0, size_t(1) << lv);
  }

  size_t size() const { return n_; }
  size_t leaves() const { return size_t(1) << depth_; }
  // Tree position -> input row, and the leaf-ordered coordinates.
  const uint32_t* ids() const { return id_.data(); }
  const float* xs() const { return x_.data(); }
  const float* ys() const { return y_.data(); }
  const float* zs() const { return z_.data(); }
  // Tree positions [begin, end) of leaf j (0 <= j < leaves()).
  uint32_t leaf_begin(size_t j) const { return lo_[(size_t(1) << depth_) - 1 + j]; }
  uint32_t leaf_end(size_t j) const { return hi_[(size_t(1) << depth_) - 1 + j]; }

  // Per-batch search state: for each of the leaf's queries, its k best
  // (squared distance, tree position) so far, sorted by (distance, input row).
  // k <= kSmallK keeps a sorted array (cheap inserts); larger k a max-heap.
  struct Batch {
    static constexpr size_t kSmallK = 32;
    size_t k = 0, m = 0;
    float qx[kLeafMax], qy[kLeafMax], qz[kLeafMax];
    float worst[kLeafMax];  // current k-th distance per query (inf until full; -1 for unused lanes)
    size_t cnt[kLeafMax];
    std::vector<float> d;      // (kLeafMax, k)
    std::vector<uint32_t> p;   // (kLeafMax, k) tree positions
    struct Pending {
      uint32_t node;
      float gap;
    };
    std::vector<Pending> stack;
    std::vector<std::pair<float, uint32_t>> tmp;
    // Sorted results of lane l after finish(): d[l*k .. l*k+k), p[...].
    const float* dist(size_t l) const { return d.data() + l * k; }
    const uint32_t* pos(size_t l) const { return p.data() + l * k; }
  };

  // The k nearest tree points (k <= size()) of each point of leaf j, into b.
  void search_leaf(size_t j, size_t k, Batch& b) const {
    const size_t leaf = (size_t(1) << depth_) - 1 + j;
    const uint32_t q0 = lo_[leaf];
    b.k = k;
    b.m = hi_[leaf] - q0;
    b.d.resize(kLeafMax * k);
    b.p.resize(kLeafMax * k);
    for (size_t l = 0; l < kLeafMax; ++l) {
      const size_t s = q0 + std::min(l, b.m - 1);  // unused lanes repeat a query, never accept
      b.qx[l] = x_[s];
      b.qy[l] = y_[s];
      b.qz[l] = z_[s];
      b.worst[l] = l < b.m ? std::numeric_limits<float>::infinity() : -1.0f;
      b.cnt[l] = 0;
    }
    const float* qb = &box_[6 * leaf];
    float bound = std::numeric_limits<float>::infinity();  // max over the batch of worst[]
    // First fill: the smallest subtree around the query leaf that holds k
    // points (small k), ranked in one branch-free pass; else the query leaf.
    size_t seed = leaf;
    bool ranked = false;
    if (k <= Batch::kSmallK) {
      while (seed > 0 && hi_[seed] - lo_[seed] < k) seed = (seed - 1) / 2;
      ranked = hi_[seed] - lo_[seed] >= k && hi_[seed] - lo_[seed] <= kRankMax;
      if (ranked) rank_fill(seed, b, bound);
      else seed = leaf;
    }
    if (!ranked) scan_leaf(leaf, b, bound);
    // Depth first, nearer child first; the farther one waits on the stack with
    // its box gap. Pruning compares the box-to-box distance (a lower bound, also
    // in float rounding, of every query-point distance; the margin covers
    // compilers that contract into FMA) with the batch's worst k-th distance.
    // Equal distances are kept: they may win a tie.
    const size_t first_leaf = (size_t(1) << depth_) - 1;
    b.stack.clear();
    b.stack.push_back({0, 0.0f});
    while (!b.stack.empty()) {
      const Batch::Pending e = b.stack.back();
      b.stack.pop_back();
      if (e.gap * 0.99999f > bound) continue;
      size_t node = e.node;
      bool pruned = node == seed;
      while (!pruned && node < first_leaf) {
        const size_t l = 2 * node + 1, r = l + 1;
        const float dl = box_gap2(qb, &box_[6 * l]), dr = box_gap2(qb, &box_[6 * r]);
        const bool left = dl <= dr;
        const float dn = left ? dl : dr, df = left ? dr : dl;
        if (df * 0.99999f <= bound) b.stack.push_back({static_cast<uint32_t>(left ? r : l), df});
        if (dn * 0.99999f > bound) {
          pruned = true;
          break;
        }
        node = left ? l : r;
        pruned = node == seed;
      }
      if (!pruned && node != leaf) scan_leaf(node, b, bound);
    }
    if (k > Batch::kSmallK)
      for (size_t l = 0; l < b.m; ++l) {
        float* d = b.d.data() + l * k;
        uint32_t* p = b.p.data() + l * k;
        // The heap, sorted by (distance, input row).
        std::vector<std::pair<float, uint32_t>>& tmp = b.tmp;
        tmp.resize(k);
        for (size_t t = 0; t < k; ++t) tmp[t] = {d[t], p[t]};
        std::sort(tmp.begin(), tmp.end(), [this](const std::pair<float, uint32_t>& a, const std::pair<float, uint32_t>& c) {
          return a.first < c.first || (a.first == c.first && id_[a.second] < id_[c.second]);
        });
        for (size_t t = 0; t < k; ++t) {
          d[t] = tmp[t].first;
          p[t] = tmp[t].second;
        }
      }
  }

 private:
  typedef float V4 __attribute__((vector_size(16)));
  typedef int32_t V4i __attribute__((vector_size(16)));
  struct Item {
    float p[3];
    uint32_t id;
  };

  // Bit l set where lane l of the four comparison vectors is true.
  static inline unsigned lane_mask(const V4i* h) {
#if defined(__SSE2__)
    unsigned m = 0;
    for (int v = 0; v < 4; ++v) m |= static_cast<unsigned>(_mm_movemask_ps(reinterpret_cast<__m128>(h[v]))) << (4 * v);
    return m;
#else
    unsigned m = 0;
    for (int v = 0; v < 4; ++v)
      for (int t = 0; t < 4; ++t) m |= (h[v][t] ? 1u : 0u) << (4 * v + t);
    return m;
#endif
  }

  // Squared distance between two boxes (0 where they overlap), same operation
  // order as the point distance.
  static inline float box_gap2(const float* a, const float* c) {
    float s = 0.0f;
    for (int t = 0; t < 3; ++t) {
      float g = 0.0f;
      if (c[t] > a[3 + t]) g = c[t] - a[3 + t];
      else if (a[t] > c[3 + t]) g = a[t] - c[3 + t];
      s += g * g;
    }
    return s;
  }

  // Splits node (its range of items) at the median of the widest axis of its
  // points' bounding box; ties in the coordinate are ordered by input row, so
  // the partition is a function of the points alone.
  void split(std::vector<Item>& items, size_t node) {
    const uint32_t lo = lo_[node], hi = hi_[node];
    float mn[3] = {items[lo].p[0], items[lo].p[1], items[lo].p[2]};
    float mx[3] = {mn[0], mn[1], mn[2]};
    for (uint32_t i = lo + 1; i < hi; ++i)
      for (int a = 0; a < 3; ++a) {
        mn[a] = std::min(mn[a], items[i].p[a]);
        mx[a] = std::max(mx[a], items[i].p[a]);
      }
    int axis = 0;
    for (int a = 1; a < 3; ++a)
      if (mx[a] - mn[a] > mx[axis] - mn[axis]) axis = a;
    const uint32_t mid = lo + (hi - lo) / 2;
    std::nth_element(items.begin() + lo, items.begin() + mid, items.begin() + hi,
                     [axis](const Item& a, const Item& b) {
                       return a.p[axis] < b.p[axis] || (a.p[axis] == b.p[axis] && a.id < b.id);
                     });
    lo_[2 * node + 1] = lo;
    hi_[2 * node + 1] = mid;
    lo_[2 * node + 2] = mid;
    hi_[2 * node + 2] = hi;
  }

  void build_subtree(std::vector<Item>& items, size_t node, int d) {
    if (d >= depth_) return;
    split(items, node);
    build_subtree(items, 2 * node + 1, d + 1);
    build_subtree(items, 2 * node + 2, d + 1);
  }

  // The j-th subtree at depth d: leaf-ordered SoA copy and boxes of its
  // leaves, then the boxes of its inner nodes, bottom-up.
  void finish_subtree(const std::vector<Item>& items, size_t j, int d) {
    const int below = depth_ - d;
    const size_t first_leaf = (size_t(1) << depth_) - 1;
    for (size_t t = j << below, te = (j + 1) << below; t < te; ++t) {
      const size_t node = first_leaf + t;
      float* bx = &box_[6 * node];
      bx[0] = bx[1] = bx[2] = std::numeric_limits<float>::infinity();
      bx[3] = bx[4] = bx[5] = -std::numeric_limits<float>::infinity();
      for (uint32_t i = lo_[node]; i < hi_[node]; ++i) {
        const Item& it = items[i];
        x_[i] = it.p[0];
        y_[i] = it.p[1];
        z_[i] = it.p[2];
        id_[i] = it.id;
        for (int a = 0; a < 3; ++a) {
          bx[a] = std::min(bx[a], it.p[a]);
          bx[3 + a] = std::max(bx[3 + a], it.p[a]);
        }
      }
    }
    for (int lv = depth_ - 1; lv >= d; --lv) inner_boxes(lv, j << (lv - d), (j + 1) << (lv - d));
  }

  // Boxes of the nodes [b, e) of level lv from their children's.
  void inner_boxes(int lv, size_t b, size_t e) {
    const size_t first = (size_t(1) << lv) - 1;
    for (size_t t = b; t < e; ++t) {
      const size_t node = first + t;
      const float* l = &box_[6 * (2 * node + 1)];
      const float* r = &box_[6 * (2 * node + 2)];
      float* bx = &box_[6 * node];
      for (int a = 0; a < 3; ++a) {
        bx[a] = std::min(l[a], r[a]);
        bx[3 + a] = std::max(l[3 + a], r[3 + a]);
      }
    }
  }

  // (distance, tree position) a before b in (distance, input row) order.
  inline bool before(float da, uint32_t pa, float db, uint32_t pb) const {
    return da < db || (da == db && id_[pa] < id_[pb]);
  }

  static constexpr size_t kRankMax = 96;

  // Fills every lane with its k best among the points of subtree `node`
  // (k <= that count <= kRankMax): each candidate's place is the number of
  // candidates before it in (distance, input row) order, counted without
  // branches; the k first are kept, sorted. Same result as offering them.
  void rank_fill(size_t node, Batch& b, float& bound) const {
    const size_t k = b.k;
    const uint32_t lo = lo_[node];
    const size_t c = hi_[node] - lo;
    float dl[kRankMax];
    float mx = -1.0f;
    for (size_t l = 0; l < b.m; ++l) {
      const float qx = b.qx[l], qy = b.qy[l], qz = b.qz[l];
      for (size_t j = 0; j < c; ++j) {
        const float dx = qx - x_[lo + j], dy = qy - y_[lo + j], dz = qz - z_[lo + j];
        float s = dx * dx;
        s += dy * dy;
        s += dz * dz;
        dl[j] = s;
      }
      float* d = b.d.data() + l * k;
      uint32_t* p = b.p.data() + l * k;
      const uint32_t* ids = id_.data() + lo;
      for (size_t j = 0; j < c; ++j) {
        const float dj = dl[j];
        const uint32_t ij = ids[j];
        uint32_t r = 0;
        for (size_t i = 0; i < c; ++i) r += (dl[i] < dj) | ((dl[i] == dj) & (ids[i] < ij));
        if (r < k) {
          d[r] = dj;
          p[r] = lo + static_cast<uint32_t>(j);
        }
      }
      b.cnt[l] = k;
      b.worst[l] = d[k - 1];
      mx = std::max(mx, d[k - 1]);
    }
    bound = mx;
  }

  // Offers every point of leaf `node` to every query of the batch. The 16
  // lanes are computed as four 4-wide vectors (GCC/Clang vector extensions:
  // SSE on x86-64, NEON on ARM; plain IEEE float lanes, bit-identical to the
  // scalar formula).
  inline void scan_leaf(size_t node, Batch& b, float& bound) const {
    const size_t k = b.k;
    const uint32_t e = hi_[node];
    bool changed = false;
    V4 qx[4], qy[4], qz[4], w[4];
    for (int v = 0; v < 4; ++v) {
      std::memcpy(&qx[v], b.qx + 4 * v, sizeof(V4));
      std::memcpy(&qy[v], b.qy + 4 * v, sizeof(V4));
      std::memcpy(&qz[v], b.qz + 4 * v, sizeof(V4));
      std::memcpy(&w[v], b.worst + 4 * v, sizeof(V4));
    }
    for (uint32_t i = lo_[node]; i < e; ++i) {
      const float px = x_[i], py = y_[i], pz = z_[i];
      V4 dd[4];
      V4i hit[4];
      for (int v = 0; v < 4; ++v) {
        const V4 dx = qx[v] - px, dy = qy[v] - py, dz = qz[v] - pz;
        V4 s = dx * dx;
        s += dy * dy;
        s += dz * dz;
        dd[v] = s;
        hit[v] = (s <= w[v]);
      }
      unsigned mask = lane_mask(hit);
      if (!mask) continue;
      float dl[kLeafMax];
      std::memcpy(dl, dd, sizeof(dl));
      do {
        const unsigned l = static_cast<unsigned>(__builtin_ctz(mask));
        mask &= mask - 1;
        if (offer(b, l, k, dl[l], i)) changed = true;
      } while (mask);
      for (int v = 0; v < 4; ++v) std::memcpy(&w[v], b.worst + 4 * v, sizeof(V4));
    }
    if (changed) {
      float mx = -1.0f;
      for (size_t l = 0; l < b.m; ++l) mx = std::max(mx, b.worst[l]);
      bound = mx;
    }
  }

  // Inserts (dist, pos) into lane l's k best when it belongs there; updates
  // worst[l]. Returns whether worst[l] may have changed.
  inline bool offer(Batch& b, size_t l, size_t k, float dist, uint32_t pos) const {
    float* d = b.d.data() + l * k;
    uint32_t* p = b.p.data() + l * k;
    size_t& c = b.cnt[l];
    if (k <= Batch::kSmallK) {
      size_t at;
      if (c < k) {
        at = c++;
      } else {
        if (!before(dist, pos, d[k - 1], p[k - 1])) return false;
        at = k - 1;
      }
      while (at > 0 && before(dist, pos, d[at - 1], p[at - 1])) {
        d[at] = d[at - 1];
        p[at] = p[at - 1];
        --at;
      }
      d[at] = dist;
      p[at] = pos;
      if (c == k) b.worst[l] = d[k - 1];
      return c == k;
    }
    // Max-heap on (distance, input row) in d/p.
    if (c < k) {
      size_t at = c++;
      while (at > 0) {
        const size_t up = (at - 1) / 2;
        if (!before(d[up], p[up], dist, pos)) break;
        d[at] = d[up];
        p[at] = p[up];
        at = up;
      }
      d[at] = dist;
      p[at] = pos;
      if (c == k) b.worst[l] = d[0];
      return c == k;
    }
    if (!before(dist, pos, d[0], p[0])) return false;
    size_t at = 0;
    for (;;) {
      size_t ch = 2 * at + 1;
      if (ch >= k) break;
      if (ch + 1 < k && before(d[ch], p[ch], d[ch + 1], p[ch + 1])) ++ch;
      if (!before(dist, pos, d[ch], p[ch])) break;
      d[at] = d[ch];
      p[at] = p[ch];
      at = ch;
    }
    d[at] = dist;
    p[at] = pos;
    b.worst[l] = d[0];
    return true;
  }

  size_t n_;
  int depth_;
  std::vector<uint32_t> lo_, hi_;  // node -> tree-position range (implicit heap layout)
  std::vector<float> box_;         // node -> (min xyz, max xyz)
  std::vector<float> x_, y_, z_;   // leaf-ordered coordinates
  std::vector<uint32_t> id_;       // tree position -> input row
};

}  // namespace sne
