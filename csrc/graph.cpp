// In-patch k-NN graph: brute force within each patch (P <= ~1000), threaded
// over patches. Row i lists i itself first (self-loop), then its k-1 nearest
// other points ascending by (squared distance, index).
#include <algorithm>
#include <vector>

#include "common.h"
#include "kdtree.h"
#include "parallel.h"

namespace sne {

namespace {

void patch_knn(const float* x, size_t P, size_t k, int64_t* out, std::vector<float>& d2) {
  d2.resize(P);
  const size_t kk = k - 1;  // neighbours besides self
  std::vector<float> bd(kk + 1);
  std::vector<uint32_t> bi(kk + 1);
  for (size_t i = 0; i < P; ++i) {
    const float xi = x[3 * i], yi = x[3 * i + 1], zi = x[3 * i + 2];
    for (size_t j = 0; j < P; ++j) {
      const float dx = x[3 * j] - xi, dy = x[3 * j + 1] - yi, dz = x[3 * j + 2] - zi;
      d2[j] = dx * dx + dy * dy + dz * dz;
    }
    int64_t* o = out + i * k;
    o[0] = static_cast<int64_t>(i);
    if (kk == 0) continue;
    size_t n = 0;
    float worst = 0.0f;
    for (size_t j = 0; j < P; ++j) {
      if (j == i) continue;
      const float v = d2[j];
      if (n == kk && !(v < worst)) continue;
      // insertion after all entries with distance <= v (ties keep index order)
      size_t pos = (n < kk) ? n : kk - 1;
      while (pos > 0 && bd[pos - 1] > v) {
        bd[pos] = bd[pos - 1];
        bi[pos] = bi[pos - 1];
        --pos;
      }
      bd[pos] = v;
      bi[pos] = static_cast<uint32_t>(j);
      if (n < kk) ++n;
      worst = bd[n - 1];
    }
    for (size_t t = 0; t < kk; ++t) o[1 + t] = bi[t];
  }
}

// Same result through a small kd-tree over the patch: k nearest (ties by
// index), then self moved to the front (or inserted, dropping the last, when
// more than k-1 lower-index duplicates tie with it at distance 0).
void patch_knn_tree(const float* x, size_t P, size_t k, int64_t* out, std::vector<HeapKNNResult::Entry>& scratch) {
  KDTree tree(std::vector<float>(x, x + 3 * P), 8);
  for (size_t i = 0; i < P; ++i) {
    int64_t* o = out + i * k;
    tree.knn(x + 3 * i, k, o, nullptr, scratch);
    size_t pos = k;
    for (size_t t = 0; t < k; ++t)
      if (o[t] == static_cast<int64_t>(i)) {
        pos = t;
        break;
      }
    if (pos == k) pos = k - 1;
    for (size_t t = pos; t > 0; --t) o[t] = o[t - 1];
    o[0] = static_cast<int64_t>(i);
  }
}

py::array_t<int64_t> patch_graph(const farray& local, size_t k, int workers, int method) {
  require_shape(local, "local", {-1, -1, 3});
  const size_t B = static_cast<size_t>(local.shape(0)), P = static_cast<size_t>(local.shape(1));
  if (k < 1 || k > P) throw std::invalid_argument("k must be in [1, P], got " + std::to_string(k));
  const int nw = resolve_workers(workers);
  py::array_t<int64_t> out({static_cast<py::ssize_t>(B), static_cast<py::ssize_t>(P), static_cast<py::ssize_t>(k)});
  const float* xp = local.data();
  int64_t* op = out.mutable_data();
  {
    py::gil_scoped_release release;
    parallel_for(B, nw, 1, [&](size_t lo, size_t hi) {
      std::vector<float> d2;
      std::vector<HeapKNNResult::Entry> scratch;
      const bool use_tree = method == 2 || (method == 0 && P > 96);
      for (size_t b = lo; b < hi; ++b) {
        if (use_tree)
          patch_knn_tree(xp + b * P * 3, P, k, op + b * P * k, scratch);
        else
          patch_knn(xp + b * P * 3, P, k, op + b * P * k, d2);
      }
    });
  }
  return out;
}

}  // namespace

void register_graph(py::module_& m) {
  m.def("patch_graph", &patch_graph, py::arg("local"), py::arg("k"), py::arg("workers"), py::arg("method") = 0,
        "method: 0 auto, 1 brute force, 2 per-patch kd-tree. local (B,P,3) f32 -> (B,P,k) int64: self first, then k-1 nearest in the patch");
}

}  // namespace sne
