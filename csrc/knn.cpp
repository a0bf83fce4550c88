// sne._core.KDTree: the shared kd-tree (kdtree.h) exposed to Python, with
// threaded k-NN and hybrid (radius-capped k-NN) queries. Validation and
// dtype policy live in sne/knn.py; this file only keeps C++ safe.
#include <algorithm>
#include <cmath>
#include <cstring>
#include <limits>
#include <vector>

#include "common.h"
#include "kdtree.h"
#include "leaftree.h"
#include "morton.h"
#include "parallel.h"

namespace sne {

namespace {

std::vector<float> copy_points(const farray& pts) {
  require_shape(pts, "points", {-1, 3});
  const size_t n = static_cast<size_t>(pts.shape(0));
  std::vector<float> v(3 * n);
  if (n) std::memcpy(v.data(), pts.data(), 3 * n * sizeof(float));
  return v;
}

}  // namespace

namespace {

py::tuple knn_query(const KDTree& tree, const farray& q, size_t k, int workers, bool zorder) {
  require_shape(q, "queries", {-1, 3});
  if (k < 1 || k > tree.size())
    throw std::invalid_argument("k must be in [1, n_points], got " + std::to_string(k));
  const int nw = resolve_workers(workers);
  const size_t m = static_cast<size_t>(q.shape(0));
  require_coordinates(q.data(), m, "queries");
  py::array_t<float> dist({static_cast<py::ssize_t>(m), static_cast<py::ssize_t>(k)});
  py::array_t<int64_t> idx({static_cast<py::ssize_t>(m), static_cast<py::ssize_t>(k)});
  const float* qp = q.data();
  float* dp = dist.mutable_data();
  int64_t* ip = idx.mutable_data();
  {
    py::gil_scoped_release release;
    std::vector<uint32_t> order;
    if (zorder && m > 2048) order = morton_order(qp, m);
    parallel_for(m, nw, 256, [&](size_t lo, size_t hi) {
      std::vector<HeapKNNResult::Entry> scratch;
      for (size_t ii = lo; ii < hi; ++ii) {
        const size_t i = order.empty() ? ii : order[ii];
        tree.knn(qp + 3 * i, k, ip + i * k, dp + i * k, scratch);
        for (size_t j = 0; j < k; ++j) dp[i * k + j] = std::sqrt(dp[i * k + j]);
      }
    });
  }
  return py::make_tuple(dist, idx);
}

py::tuple hybrid_query(const KDTree& tree, const farray& q, float r, size_t max_nn, int workers) {
  require_shape(q, "queries", {-1, 3});
  if (max_nn < 1) throw std::invalid_argument("max_nn must be >= 1");
  if (!(r >= 0.0f)) throw std::invalid_argument("r must be >= 0");
  const int nw = resolve_workers(workers);
  const size_t m = static_cast<size_t>(q.shape(0));
  require_coordinates(q.data(), m, "queries");
  const size_t k = std::min(max_nn, tree.size());
  py::array_t<float> dist({static_cast<py::ssize_t>(m), static_cast<py::ssize_t>(max_nn)});
  py::array_t<int64_t> idx({static_cast<py::ssize_t>(m), static_cast<py::ssize_t>(max_nn)});
  py::array_t<int64_t> cnt(static_cast<py::ssize_t>(m));
  const float* qp = q.data();
  float* dp = dist.mutable_data();
  int64_t* ip = idx.mutable_data();
  int64_t* cp = cnt.mutable_data();
  const float r2 = r * r;
  {
    py::gil_scoped_release release;
    parallel_for(m, nw, 256, [&](size_t lo, size_t hi) {
      std::vector<HeapKNNResult::Entry> scratch;
      for (size_t i = lo; i < hi; ++i) {
        size_t c = tree.hybrid(qp + 3 * i, r2, k, ip + i * max_nn, dp + i * max_nn, scratch);
        for (size_t j = 0; j < c; ++j) dp[i * max_nn + j] = std::sqrt(dp[i * max_nn + j]);
        for (size_t j = c; j < max_nn; ++j) {
          dp[i * max_nn + j] = std::numeric_limits<float>::infinity();
          ip[i * max_nn + j] = -1;
        }
        cp[i] = static_cast<int64_t>(c);
      }
    });
  }
  return py::make_tuple(dist, idx, cnt);
}

// Every point's k nearest points of the same cloud (LeafTree: parallel build,
// leaf-batched search); rows in input order, ties by input row.
py::tuple knn_self(const farray& pts, size_t k, int workers) {
  require_shape(pts, "points", {-1, 3});
  const size_t n = static_cast<size_t>(pts.shape(0));
  require_coordinates(pts.data(), n, "points");
  if (k < 1 || k > n) throw std::invalid_argument("k must be in [1, n_points], got " + std::to_string(k));
  const int nw = resolve_workers(workers);
  py::array_t<float> dist({static_cast<py::ssize_t>(n), static_cast<py::ssize_t>(k)});
  py::array_t<int64_t> idx({static_cast<py::ssize_t>(n), static_cast<py::ssize_t>(k)});
  float* dp = dist.mutable_data();
  int64_t* ip = idx.mutable_data();
  const float* p = pts.data();
  {
    py::gil_scoped_release release;
    LeafTree tree(p, n, nw);
    const uint32_t* id = tree.ids();
    parallel_for(tree.leaves(), nw, 16, [&](size_t lb, size_t le) {
      LeafTree::Batch b;
      for (size_t j = lb; j < le; ++j) {
        tree.search_leaf(j, k, b);
        const uint32_t q0 = tree.leaf_begin(j);
        for (size_t l = 0; l < b.m; ++l) {
          const size_t row = id[q0 + l];
          const float* d = b.dist(l);
          const uint32_t* ps = b.pos(l);
          for (size_t t = 0; t < k; ++t) {
            dp[row * k + t] = d[t];
            ip[row * k + t] = static_cast<int64_t>(id[ps[t]]);
          }
        }
      }
    });
  }
  return py::make_tuple(dist, idx);
}

}  // namespace

void register_knn(py::module_& m) {
  m.def("knn_self", &knn_self, py::arg("points"), py::arg("k"), py::arg("workers"),
        "(N,3) f32 -> (sqdist (N,k) f32, idx (N,k) int64): each point's k nearest points of the same "
        "cloud (itself included), ascending by (squared distance, row); exact, independent of workers");
  m.def(
      "morton_order",
      [](const farray& pts) {
        require_shape(pts, "points", {-1, 3});
        const size_t n = static_cast<size_t>(pts.shape(0));
        require_coordinates(pts.data(), n, "points");
        py::array_t<int64_t> out(static_cast<py::ssize_t>(n));
        int64_t* o = out.mutable_data();
        const float* p = pts.data();
        {
          py::gil_scoped_release release;
          std::vector<uint32_t> order = morton_order(p, n);
          for (size_t i = 0; i < n; ++i) o[i] = order[i];
        }
        return out;
      },
      py::arg("points"), "(N,3) f32 -> (N,) int64: the points' order along a Z-order curve (ties by index)");
  py::class_<KDTree>(m, "KDTree",
                     "kd-tree over (N, 3) float32 points (own copy). Private: use sne.KDTree.")
      .def(py::init([](const farray& pts, size_t leaf_size) {
             if (leaf_size < 1) throw std::invalid_argument("leaf_size must be >= 1");
             std::vector<float> v = copy_points(pts);
             if (v.empty()) throw std::invalid_argument("points: empty");
             py::gil_scoped_release release;
             return std::make_unique<KDTree>(std::move(v), leaf_size);
           }),
           py::arg("points"), py::arg("leaf_size"))
      .def_property_readonly("n", &KDTree::size)
      .def_property_readonly("leaf_size", &KDTree::leaf_size)
      .def_property_readonly(
          "data",
          [](py::object self) {
            const KDTree& t = self.cast<const KDTree&>();
            py::array_t<float> a({static_cast<py::ssize_t>(t.size()), py::ssize_t(3)},
                                 {py::ssize_t(3 * sizeof(float)), py::ssize_t(sizeof(float))}, t.data(), self);
            py::detail::array_proxy(a.ptr())->flags &= ~py::detail::npy_api::NPY_ARRAY_WRITEABLE_;
            return a;
          },
          "(N, 3) float32 read-only view of the tree's points (original order)")
      .def("query", &knn_query, py::arg("queries"), py::arg("k"), py::arg("workers"),
           py::arg("zorder") = true,
           "(M,3) -> (dist (M,k) float32, idx (M,k) int64), ascending")
      .def("query_hybrid", &hybrid_query, py::arg("queries"), py::arg("r"), py::arg("max_nn"),
           py::arg("workers"),
           "(M,3) -> (dist (M,max_nn), idx (M,max_nn), count (M,)): up to max_nn nearest within r, "
           "padded with inf / -1");
}

}  // namespace sne
