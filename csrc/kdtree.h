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
      std::pop_heap(heap_.begin(), heap_.end());
      heap_.back() = e;
      std::push_heap(heap_.begin(), heap_.end());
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
      std::pop_heap(heap_.begin(), heap_.end());
      heap_.back() = e;
      std::push_heap(heap_.begin(), heap_.end());
    }
    return true;
  }
  void sort() { std::sort_heap(heap_.begin(), heap_.end()); }

 private:
  size_t k_;
  float r2_;
  std::vector<Entry>& heap_;
};

class KDTree {
 public:
  using Metric = nanoflann::L2_Simple_Adaptor<float, PointCloudAdaptor, float>;
  using Index = nanoflann::KDTreeSingleIndexAdaptor<Metric, PointCloudAdaptor, 3>;

  // Takes ownership of a copy of the (n, 3) float32 points.
  KDTree(std::vector<float> points, size_t leaf_size) : pts_(std::move(points)), leaf_size_(leaf_size) {
    adaptor_.pts = pts_.data();
    adaptor_.n = pts_.size() / 3;
    index_ = std::make_unique<Index>(3, adaptor_, nanoflann::KDTreeSingleIndexAdaptorParams(leaf_size));
    index_->buildIndex();
  }
  KDTree(const KDTree&) = delete;
  KDTree& operator=(const KDTree&) = delete;

  size_t size() const { return adaptor_.n; }
  size_t leaf_size() const { return leaf_size_; }
  const float* data() const { return pts_.data(); }

  // k nearest neighbours of q (k <= size()), sorted ascending, ties by index.
  // `scratch` is per-thread storage reused across calls.
  void knn(const float* q, size_t k, int64_t* out_idx, float* out_sqdist,
           std::vector<HeapKNNResult::Entry>& scratch) const {
    HeapKNNResult res(k, scratch);
    index_->findNeighbors(res, q, SearchParams());
    res.sort();
    for (size_t i = 0; i < scratch.size(); ++i) {
      out_idx[i] = static_cast<int64_t>(scratch[i].second);
      if (out_sqdist) out_sqdist[i] = scratch[i].first;
    }
  }

  // Hybrid search: the min(k, #within) nearest points with squared distance
  // <= r2, sorted ascending (ties by index); returns how many were written.
  size_t hybrid(const float* q, float r2, size_t k, int64_t* out_idx, float* out_sqdist,
                std::vector<HeapKNNResult::Entry>& scratch) const {
    HybridResult res(k, r2, scratch);
    index_->findNeighbors(res, q, SearchParams());
    res.sort();
    for (size_t i = 0; i < scratch.size(); ++i) {
      out_idx[i] = static_cast<int64_t>(scratch[i].second);
      if (out_sqdist) out_sqdist[i] = scratch[i].first;
    }
    return scratch.size();
  }

  // All points within squared radius r2, sorted ascending; returns them in `out`.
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
  }

 private:
  std::vector<float> pts_;
  size_t leaf_size_;
  PointCloudAdaptor adaptor_;
  std::unique_ptr<Index> index_;
};

}  // namespace sne
