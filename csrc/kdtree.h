// The kd-tree shared by every kernel (kNN, patches, classical normals).
// Supports nanoflann 1.4 (SearchParams) and >= 1.5 (SearchParameters).
#pragma once
#include <nanoflann.hpp>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <memory>
#include <utility>
#include <vector>

namespace sne {

#if NANOFLANN_VERSION < 0x150
using SearchParams = nanoflann::SearchParams;
#else
using SearchParams = nanoflann::SearchParameters;
#endif

struct PointCloudAdaptor {
  const float* pts = nullptr;
  size_t n = 0;
  inline size_t kdtree_get_point_count() const { return n; }
  inline float kdtree_get_pt(size_t i, size_t d) const { return pts[3 * i + d]; }
  template <class BBOX>
  bool kdtree_get_bbox(BBOX&) const { return false; }
};

// Replace the max of the max-heap h with e and sift it down (one pass, stops
// early): about half the work of pop_heap + push_heap.
template <class Entry>
inline void heap_replace_top(std::vector<Entry>& heap, const Entry& e) {
  Entry* h = heap.data();
  const size_t n = heap.size();
  size_t i = 0;
  for (;;) {
    size_t c = 2 * i + 1;
    if (c >= n) break;
    if (c + 1 < n && h[c] < h[c + 1]) ++c;
    if (!(e < h[c])) break;
    h[i] = h[c];
    i = c;
  }
  h[i] = e;
}

// k-nearest result set kept as a max-heap of (squared distance, index):
// O(log k) per accepted point, where nanoflann's KNNResultSet does an O(k)
// insertion. That matters for 700-point patches.
class HeapKNNResult {
 public:
  using Entry = std::pair<float, uint32_t>;
  HeapKNNResult(size_t k, std::vector<Entry>& buf) : k_(k), heap_(buf) { heap_.clear(); heap_.reserve(k); }
  inline bool full() const { return heap_.size() == k_; }
  inline bool empty() const { return heap_.empty(); }
  inline size_t size() const { return heap_.size(); }
  inline float worstDist() const {
    return full() ? heap_.front().first : std::numeric_limits<float>::max();
  }
  template <class I>
  inline bool addPoint(float d, I idx) {
    Entry e(d, static_cast<uint32_t>(idx));
    if (heap_.size() < k_) {
      heap_.push_back(e);
      std::push_heap(heap_.begin(), heap_.end());
    } else if (e < heap_.front()) {
      heap_replace_top(heap_, e);
    }
    return true;
  }
  // Sorts ascending by distance, ties broken by index (deterministic).
  void sort() { std::sort_heap(heap_.begin(), heap_.end()); }

 private:
  size_t k_;
  std::vector<Entry>& heap_;
};

// Hybrid search: the (at most) k nearest points with squared distance <= r2.
class HybridResult {
 public:
  using Entry = HeapKNNResult::Entry;
  HybridResult(size_t k, float r2, std::vector<Entry>& buf) : k_(k), r2_(r2), heap_(buf) {
    heap_.clear();
    heap_.reserve(k);
  }
  inline bool full() const { return heap_.size() == k_; }
  inline size_t size() const { return heap_.size(); }
  // nanoflann accepts a point when dist < worstDist(); nextafter keeps d == r2 in.
  inline float worstDist() const {
    return full() ? heap_.front().first : std::nextafter(r2_, std::numeric_limits<float>::max());
  }
  template <class I>
  inline bool addPoint(float d, I idx) {
    if (!(d <= r2_)) return true;
    Entry e(d, static_cast<uint32_t>(idx));
    if (heap_.size() < k_) {
      heap_.push_back(e);
      std::push_heap(heap_.begin(), heap_.end());
    } else if (e < heap_.front()) {
      heap_replace_top(heap_, e);
    }
    return true;
  }
  void sort() { std::sort_heap(heap_.begin(), heap_.end()); }

 private:
  size_t k_;
  float r2_;
  std::vector<Entry>& heap_;
};

// Collects every point with squared distance < bound (unsorted).
class CollectResult {
 public:
  using Entry = HeapKNNResult::Entry;
  CollectResult(float bound, std::vector<Entry>& buf) : bound_(bound), v_(buf) { v_.clear(); }
  inline bool full() const { return true; }
  inline size_t size() const { return v_.size(); }
  inline float worstDist() const { return bound_; }
  template <class I>
  inline bool addPoint(float d, I idx) {
    if (d < bound_) v_.emplace_back(d, static_cast<uint32_t>(idx));
    return true;
  }

 private:
  float bound_;
  std::vector<Entry>& v_;
};

// Sorted-array k-NN result set for small k (<= kSmallK): O(k) insertion but
// branch-cheap and cache-resident, faster than a heap for k ~ 16.
class SmallKNNResult {
 public:
  SmallKNNResult(size_t k, float* d, uint32_t* i) : k_(k), d_(d), i_(i) {}
  inline bool full() const { return n_ == k_; }
  inline size_t size() const { return n_; }
  inline float worstDist() const { return n_ == k_ ? d_[k_ - 1] : std::numeric_limits<float>::max(); }
  template <class I>
  inline bool addPoint(float d, I idx) {
    size_t pos;
    if (n_ < k_) {
      pos = n_++;
    } else {
      if (!(d < d_[k_ - 1])) return true;
      pos = k_ - 1;
    }
    const uint32_t id = static_cast<uint32_t>(idx);
    while (pos > 0 && (d_[pos - 1] > d || (d_[pos - 1] == d && i_[pos - 1] > id))) {
      d_[pos] = d_[pos - 1];
      i_[pos] = i_[pos - 1];
      --pos;
    }
    d_[pos] = d;
    i_[pos] = id;
    return true;
  }

 private:
  size_t k_, n_ = 0;
  float* d_;
  uint32_t* i_;
};

class KDTree {
 public:
  using Metric = nanoflann::L2_Simple_Adaptor<float, PointCloudAdaptor, float>;
  using Index = nanoflann::KDTreeSingleIndexAdaptor<Metric, PointCloudAdaptor, 3>;
  static constexpr size_t kSmallK = 32;

  // Takes ownership of a copy of the (n, 3) float32 points. Internally the
  // points are also stored permuted into tree (leaf) order, so a leaf's points
  // are contiguous in memory; every index this class returns refers to the
  // original order, and data() returns the original order.
  KDTree(std::vector<float> points, size_t leaf_size) : pts_(std::move(points)), leaf_size_(leaf_size) {
    const size_t n = pts_.size() / 3;
    require_coordinates(pts_.data(), n, "points");
    adaptor_.pts = pts_.data();
    adaptor_.n = n;
    index_ = std::make_unique<Index>(3, adaptor_, nanoflann::KDTreeSingleIndexAdaptorParams(leaf_size));
    index_->buildIndex();
#if NANOFLANN_VERSION < 0x150
    auto& vacc = index_->vAcc;
#else
    auto& vacc = index_->vAcc_;
#endif
    if (vacc.size() == n) {
      perm_.resize(n);
      sorted_.resize(3 * n);
      for (size_t pos = 0; pos < n; ++pos) {
        const size_t o = vacc[pos];
        perm_[pos] = static_cast<uint32_t>(o);
        sorted_[3 * pos] = pts_[3 * o];
        sorted_[3 * pos + 1] = pts_[3 * o + 1];
        sorted_[3 * pos + 2] = pts_[3 * o + 2];
        vacc[pos] = pos;
      }
      adaptor_.pts = sorted_.data();
    }
  }
  KDTree(const KDTree&) = delete;
  KDTree& operator=(const KDTree&) = delete;

  size_t size() const { return adaptor_.n; }
  size_t leaf_size() const { return leaf_size_; }
  const float* data() const { return pts_.data(); }

  // k nearest neighbours of q (k <= size()), sorted ascending; equal
  // distances are ordered by (original) index. `out_sqdist` may be null.
  // `scratch` is per-thread storage reused across calls.
  void knn(const float* q, size_t k, int64_t* out_idx, float* out_sqdist,
           std::vector<HeapKNNResult::Entry>& scratch) const {
    if (k <= kSmallK) {
      float d[kSmallK];
      uint32_t id[kSmallK];
      SmallKNNResult res(k, d, id);
      index_->findNeighbors(res, q, SearchParams());
      const size_t n = res.size();
      for (size_t i = 0; i < n; ++i) {
        out_idx[i] = static_cast<int64_t>(orig(id[i]));
        if (out_sqdist) out_sqdist[i] = d[i];
      }
      fix_ties(d, out_idx, n);
      pad(out_idx, out_sqdist, n, k);
      return;
    }
    HeapKNNResult res(k, scratch);
    index_->findNeighbors(res, q, SearchParams());
    res.sort();
    emit(scratch, out_idx, out_sqdist);
    pad(out_idx, out_sqdist, scratch.size(), k);
  }

  // Every result slot is written: slots a search could not fill (only possible
  // with non-finite distances, which the coordinate checks rule out) get -1 / inf.
  static void pad(int64_t* out_idx, float* out_sqdist, size_t filled, size_t k) {
    for (size_t i = filled; i < k; ++i) {
      out_idx[i] = -1;
      if (out_sqdist) out_sqdist[i] = std::numeric_limits<float>::infinity();
    }
  }

  // knn() that also writes the neighbours' coordinates to out_xyz (k, 3),
  // read from the tree-ordered copy (cache-friendly gather).
  void knn_points(const float* q, size_t k, int64_t* out_idx, float* out_sqdist, float* out_xyz,
                  std::vector<HeapKNNResult::Entry>& scratch) const {
    HeapKNNResult res(k, scratch);
    index_->findNeighbors(res, q, SearchParams());
    res.sort();
    emit(scratch, out_idx, out_sqdist);
    const float* P = adaptor_.pts;
    for (size_t i = 0; i < scratch.size(); ++i) {
      const uint32_t pos = scratch[i].second;
      out_xyz[3 * i] = P[3 * pos];
      out_xyz[3 * i + 1] = P[3 * pos + 1];
      out_xyz[3 * i + 2] = P[3 * pos + 2];
    }
  }

  // knn_points() for large k given an upper bound `rmax` on the k-th
  // neighbour distance (e.g. r_prev + |q - q_prev| from a nearby query):
  // collects the ball, then selects. Same result as knn_points(); falls back
  // to it when the ball holds fewer than k points. Returns the k-th distance.
  float knn_points_bounded(const float* q, size_t k, float rmax, int64_t* out_idx, float* out_xyz,
                           std::vector<HeapKNNResult::Entry>& scratch) const {
    const float b2 = std::nextafter(rmax * rmax * 1.0001f, std::numeric_limits<float>::max());
    CollectResult res(b2, scratch);
    if (std::isfinite(b2)) index_->findNeighbors(res, q, SearchParams());
    if (scratch.size() < k) {
      knn_points(q, k, out_idx, nullptr, out_xyz, scratch);
      return std::sqrt(scratch.back().first);
    }
    if (scratch.size() > k) std::nth_element(scratch.begin(), scratch.begin() + (k - 1), scratch.end());
    scratch.resize(k);
    std::sort(scratch.begin(), scratch.end());
    emit(scratch, out_idx, nullptr);
    const float* P = adaptor_.pts;
    for (size_t i = 0; i < k; ++i) {
      const uint32_t pos = scratch[i].second;
      out_xyz[3 * i] = P[3 * pos];
      out_xyz[3 * i + 1] = P[3 * pos + 1];
      out_xyz[3 * i + 2] = P[3 * pos + 2];
    }
    return std::sqrt(scratch.back().first);
  }

  // Hybrid search: the min(k, #within) nearest points with squared distance
  // <= r2, sorted ascending (ties by index); returns how many were written.
  size_t hybrid(const float* q, float r2, size_t k, int64_t* out_idx, float* out_sqdist,
                std::vector<HeapKNNResult::Entry>& scratch) const {
    HybridResult res(k, r2, scratch);
    index_->findNeighbors(res, q, SearchParams());
    res.sort();
    emit(scratch, out_idx, out_sqdist);
    return scratch.size();
  }

  // All points within squared radius r2, sorted ascending (ties by index);
  // returns (original index, squared distance) pairs in `out`.
  void radius(const float* q, float r2, std::vector<std::pair<uint32_t, float>>& out) const {
#if NANOFLANN_VERSION < 0x150
    SearchParams params;
    params.sorted = true;
    std::vector<std::pair<uint32_t, float>>& matches = out;
    index_->radiusSearch(q, r2, matches, params);
#else
    std::vector<nanoflann::ResultItem<uint32_t, float>> matches;
    SearchParams params;
    params.sorted = true;
    index_->radiusSearch(q, r2, matches, params);
    out.clear();
    for (auto& m : matches) out.emplace_back(m.first, m.second);
#endif
    for (auto& m : out) m.first = orig(m.first);
    std::sort(out.begin(), out.end(), [](const std::pair<uint32_t, float>& a, const std::pair<uint32_t, float>& b) {
      return a.second < b.second || (a.second == b.second && a.first < b.first);
    });
  }

 private:
  inline uint32_t orig(uint32_t pos) const { return perm_.empty() ? pos : perm_[pos]; }

  // Writes sorted entries as original indices. Runs of equal distance are
  // first reordered by original index (in `e` itself, so callers that read
  // e[i].second afterwards stay consistent with out_idx).
  void emit(std::vector<HeapKNNResult::Entry>& e, int64_t* out_idx, float* out_sqdist) const {
    const size_t n = e.size();
    size_t i = 0;
    while (i < n) {
      size_t j = i + 1;
      while (j < n && e[j].first == e[i].first) ++j;
      if (j - i > 1)
        std::sort(e.begin() + i, e.begin() + j, [this](const HeapKNNResult::Entry& a, const HeapKNNResult::Entry& b) {
          return orig(a.second) < orig(b.second);
        });
      i = j;
    }
    for (size_t t = 0; t < n; ++t) {
      out_idx[t] = static_cast<int64_t>(orig(e[t].second));
      if (out_sqdist) out_sqdist[t] = e[t].first;
    }
  }
  static void fix_ties(const float* d, int64_t* out_idx, size_t n) {
    size_t i = 0;
    while (i < n) {
      size_t j = i + 1;
      while (j < n && d[j] == d[i]) ++j;
      if (j - i > 1) std::sort(out_idx + i, out_idx + j);
      i = j;
    }
  }

  std::vector<float> pts_;     // original order (data())
  std::vector<float> sorted_;  // tree order (searched)
  std::vector<uint32_t> perm_; // tree position -> original index
  size_t leaf_size_;
  PointCloudAdaptor adaptor_;
  std::unique_ptr<Index> index_;
};

}  // namespace sne
