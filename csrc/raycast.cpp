// sne._core.TriangleBVH: closest-hit ray casting against a triangle mesh, for the
// virtual range scanner (policy, validation and documentation in sne/scanner.py).
//
//   TriangleBVH(vertices (V,3) f64, faces (F,3) i64, leaf_size)   own copy of the triangles
//   .intersect(origins (R,3) f64, directions (R,3) f64, t_min, t_max, workers)
//       -> (t (R,) f64, tri (R,) i64, bary (R,2) f64)
//       closest hit with t_min < t <= t_max along origin + t * direction (t in units of
//       the direction's length); misses give t = inf, tri = -1, bary = 0. The hit point
//       is (1-u-v) a + u b + v c of triangle tri = (a, b, c), bary = (u, v).
//
// The tree is a binned-SAH BVH in double precision. Node boxes are padded by a relative
// 1e-9 so that rays through an edge or vertex lying on a box face are not lost to
// rounding, and the triangle test (Moller-Trumbore) accepts barycentrics down to -1e-12,
// so a ray through a shared edge hits at least one of its triangles. Equal-t hits keep
// the lower triangle index, so results do not depend on traversal order.
#include <algorithm>
#include <array>
#include <cmath>
#include <cstdint>
#include <limits>
#include <memory>
#include <stdexcept>
#include <string>
#include <vector>

#include "common.h"
#include "parallel.h"

namespace sne {
namespace {

constexpr double kInf = std::numeric_limits<double>::infinity();
constexpr int kBins = 16;
constexpr int kMaxDepth = 60;  // traversal stack holds 2 entries per level

struct Box {
  double lo[3] = {kInf, kInf, kInf};
  double hi[3] = {-kInf, -kInf, -kInf};
  void grow(const double* p) {
    for (int d = 0; d < 3; ++d) {
      lo[d] = std::min(lo[d], p[d]);
      hi[d] = std::max(hi[d], p[d]);
    }
  }
  void grow(const Box& b) {
    for (int d = 0; d < 3; ++d) {
      lo[d] = std::min(lo[d], b.lo[d]);
      hi[d] = std::max(hi[d], b.hi[d]);
    }
  }
  double area() const {
    if (lo[0] > hi[0]) return 0.0;
    const double x = hi[0] - lo[0], y = hi[1] - lo[1], z = hi[2] - lo[2];
    return 2.0 * (x * y + y * z + z * x);
  }
};

struct Node {
  Box box;
  int64_t start = 0;  // leaf: first entry in order_; inner: index of the left child (right = left + 1)
  int32_t count = 0;  // > 0: leaf with this many triangles
};

class TriangleBVH {
 public:
  TriangleBVH(std::vector<double> tri, size_t leaf_size) : tri_(std::move(tri)), leaf_size_(leaf_size) {
    const size_t n = tri_.size() / 9;
    order_.resize(n);
    centroid_.resize(3 * n);
    tbox_.resize(n);
    for (size_t i = 0; i < n; ++i) {
      order_[i] = static_cast<int64_t>(i);
      for (int k = 0; k < 3; ++k) tbox_[i].grow(&tri_[9 * i + 3 * k]);
      for (int d = 0; d < 3; ++d) centroid_[3 * i + d] = (tbox_[i].lo[d] + tbox_[i].hi[d]) * 0.5;
    }
    nodes_.reserve(2 * n / std::max<size_t>(leaf_size_, 1) + 16);
    nodes_.emplace_back();
    build(0, 0, n, 0);
    for (Node& nd : nodes_) {  // pad against rounding (see the header)
      for (int d = 0; d < 3; ++d) {
        const double pad = 1e-9 * (std::fabs(nd.box.lo[d]) + std::fabs(nd.box.hi[d]) + (nd.box.hi[d] - nd.box.lo[d])) + 1e-300;
        nd.box.lo[d] -= pad;
        nd.box.hi[d] += pad;
      }
    }
    centroid_.clear();
    centroid_.shrink_to_fit();
    tbox_.clear();
    tbox_.shrink_to_fit();
  }

  size_t n_triangles() const { return order_.size(); }
  size_t n_nodes() const { return nodes_.size(); }
  int depth() const { return depth_; }
  size_t leaf_size() const { return leaf_size_; }

  // Closest hit of one ray; returns false on a miss.
  bool cast(const double* o, const double* dir, double t_min, double t_max, double& t_out, int64_t& tri_out,
            double& u_out, double& v_out) const {
    double inv[3];
    for (int d = 0; d < 3; ++d) {
      const double x = dir[d];
      // 1/0 would give inf and 0*inf = NaN in the slab test; a huge finite value does not.
      inv[d] = 1.0 / (std::fabs(x) > 1e-300 ? x : std::copysign(1e-300, x));
    }
    double best = t_max;
    int64_t best_tri = -1;
    double bu = 0.0, bv = 0.0;
    int64_t stack[2 * kMaxDepth + 4];
    int sp = 0;
    double tn;
    if (!slab(nodes_[0].box, o, inv, t_min, best, tn)) return false;
    stack[sp++] = 0;
    while (sp > 0) {
      const Node& nd = nodes_[stack[--sp]];
      double tnode;
      if (!slab(nd.box, o, inv, t_min, best, tnode)) continue;
      if (nd.count > 0) {
        for (int64_t k = nd.start; k < nd.start + nd.count; ++k) {
          const int64_t id = order_[k];
          double t, u, v;
          if (hit_triangle(&tri_[9 * id], o, dir, t, u, v) && t > t_min &&
              (t < best || (t == best && (best_tri < 0 || id < best_tri)))) {
            best = t;
            best_tri = id;
            bu = u;
            bv = v;
          }
        }
        continue;
      }
      const int64_t l = nd.start, r = nd.start + 1;
      double tl, tr;
      const bool hl = slab(nodes_[l].box, o, inv, t_min, best, tl);
      const bool hr = slab(nodes_[r].box, o, inv, t_min, best, tr);
      // Push the far child first so the near one is popped (and tightens `best`) first.
      if (hl && hr) {
        if (tl <= tr) {
          stack[sp++] = r;
          stack[sp++] = l;
        } else {
          stack[sp++] = l;
          stack[sp++] = r;
        }
      } else if (hl) {
        stack[sp++] = l;
      } else if (hr) {
        stack[sp++] = r;
      }
    }
    if (best_tri < 0) return false;
    t_out = best;
    tri_out = best_tri;
    u_out = bu;
    v_out = bv;
    return true;
  }

 private:
  static bool slab(const Box& b, const double* o, const double* inv, double t_min, double t_max, double& t_near) {
    double t0 = t_min, t1 = t_max;
    for (int d = 0; d < 3; ++d) {
      double a = (b.lo[d] - o[d]) * inv[d];
      double c = (b.hi[d] - o[d]) * inv[d];
      if (a > c) std::swap(a, c);
      t0 = a > t0 ? a : t0;
      t1 = c < t1 ? c : t1;
      if (t0 > t1) return false;
    }
    t_near = t0;
    return true;
  }

  static bool hit_triangle(const double* p, const double* o, const double* d, double& t, double& u, double& v) {
    const double e1[3] = {p[3] - p[0], p[4] - p[1], p[5] - p[2]};
    const double e2[3] = {p[6] - p[0], p[7] - p[1], p[8] - p[2]};
    const double q[3] = {d[1] * e2[2] - d[2] * e2[1], d[2] * e2[0] - d[0] * e2[2], d[0] * e2[1] - d[1] * e2[0]};
    const double det = e1[0] * q[0] + e1[1] * q[1] + e1[2] * q[2];
    if (det == 0.0 || !std::isfinite(det)) return false;  // parallel ray or degenerate triangle
    const double inv = 1.0 / det;
    const double s[3] = {o[0] - p[0], o[1] - p[1], o[2] - p[2]};
    u = (s[0] * q[0] + s[1] * q[1] + s[2] * q[2]) * inv;
    constexpr double eps = 1e-12;
    if (u < -eps || u > 1.0 + eps) return false;
    const double r[3] = {s[1] * e1[2] - s[2] * e1[1], s[2] * e1[0] - s[0] * e1[2], s[0] * e1[1] - s[1] * e1[0]};
    v = (d[0] * r[0] + d[1] * r[1] + d[2] * r[2]) * inv;
    if (v < -eps || u + v > 1.0 + eps) return false;
    t = (e2[0] * r[0] + e2[1] * r[1] + e2[2] * r[2]) * inv;
    return std::isfinite(t);
  }

  void make_leaf(size_t node, size_t lo, size_t hi) {
    nodes_[node].start = static_cast<int64_t>(lo);
    nodes_[node].count = static_cast<int32_t>(hi - lo);
  }

  // Binned SAH over triangle centroids (kBins bins per axis); recursion depth is
  // capped at kMaxDepth so the fixed traversal stack cannot overflow.
  void build(size_t node, size_t lo, size_t hi, int depth) {
    depth_ = std::max(depth_, depth);
    Box box, cbox;
    for (size_t k = lo; k < hi; ++k) {
      box.grow(tbox_[order_[k]]);
      cbox.grow(&centroid_[3 * order_[k]]);
    }
    nodes_[node].box = box;
    const size_t n = hi - lo;
    if (n <= leaf_size_ || depth >= kMaxDepth) return make_leaf(node, lo, hi);
    int best_axis = -1, best_split = 0;
    double best_cost = kInf;
    for (int d = 0; d < 3; ++d) {
      const double ext = cbox.hi[d] - cbox.lo[d];
      if (!(ext > 0)) continue;
      std::array<Box, kBins> bins;
      std::array<size_t, kBins> cnt{};
      const double scale = kBins / ext;
      for (size_t k = lo; k < hi; ++k) {
        const int64_t id = order_[k];
        int b = static_cast<int>((centroid_[3 * id + d] - cbox.lo[d]) * scale);
        b = std::min(std::max(b, 0), kBins - 1);
        cnt[b]++;
        bins[b].grow(tbox_[id]);
      }
      std::array<double, kBins> left_area{};
      std::array<size_t, kBins> left_cnt{};
      Box acc;
      size_t c = 0;
      for (int b = 0; b < kBins - 1; ++b) {
        acc.grow(bins[b]);
        c += cnt[b];
        left_area[b] = acc.area();
        left_cnt[b] = c;
      }
      acc = Box();
      c = 0;
      for (int b = kBins - 1; b > 0; --b) {
        acc.grow(bins[b]);
        c += cnt[b];
        const size_t nl = left_cnt[b - 1];
        if (nl == 0 || c == 0) continue;
        const double cost = left_area[b - 1] * nl + acc.area() * c;
        if (cost < best_cost) {
          best_cost = cost;
          best_axis = d;
          best_split = b;
        }
      }
    }
    const double leaf_cost = box.area() * n;
    // SAH with traversal cost ~ 1 triangle test per node: split only if it pays, but
    // always split nodes too big to be a leaf.
    if (best_axis < 0) return make_leaf(node, lo, hi);  // all centroids coincide
    if (best_cost + box.area() >= leaf_cost && n <= 4 * leaf_size_) return make_leaf(node, lo, hi);
    const double ext = cbox.hi[best_axis] - cbox.lo[best_axis];
    const double scale = kBins / ext;
    auto mid_it = std::partition(order_.begin() + lo, order_.begin() + hi, [&](int64_t id) {
      int b = static_cast<int>((centroid_[3 * id + best_axis] - cbox.lo[best_axis]) * scale);
      b = std::min(std::max(b, 0), kBins - 1);
      return b < best_split;
    });
    size_t mid = static_cast<size_t>(mid_it - order_.begin());
    if (mid == lo || mid == hi) mid = lo + n / 2;  // cannot happen with non-empty sides; kept as a guard
    const size_t left = nodes_.size();
    nodes_.emplace_back();
    nodes_.emplace_back();
    nodes_[node].start = static_cast<int64_t>(left);
    nodes_[node].count = 0;
    build(left, lo, mid, depth + 1);
    build(left + 1, mid, hi, depth + 1);
  }

  std::vector<double> tri_;  // (F, 9): a, b, c per triangle
  std::vector<int64_t> order_;
  std::vector<Node> nodes_;
  std::vector<double> centroid_;
  std::vector<Box> tbox_;
  size_t leaf_size_;
  int depth_ = 0;
};

std::unique_ptr<TriangleBVH> make_bvh(const darray& vertices, const iarray& faces, size_t leaf_size) {
  require_shape(vertices, "vertices", {-1, 3});
  require_shape(faces, "faces", {-1, 3});
  if (leaf_size < 1) throw std::invalid_argument("leaf_size must be >= 1");
  const int64_t nv = vertices.shape(0), nf = faces.shape(0);
  if (nf == 0) throw std::invalid_argument("faces: empty");
  const double* v = vertices.data();
  const int64_t* f = faces.data();
  std::vector<double> tri(9 * static_cast<size_t>(nf));
  for (int64_t i = 0; i < nf; ++i)
    for (int k = 0; k < 3; ++k) {
      const int64_t j = f[3 * i + k];
      if (j < 0 || j >= nv)
        throw std::invalid_argument("faces must index vertices in [0, " + std::to_string(nv) + "), got " +
                                    std::to_string(j));
      for (int d = 0; d < 3; ++d) tri[9 * i + 3 * k + d] = v[3 * j + d];
    }
  py::gil_scoped_release release;
  return std::make_unique<TriangleBVH>(std::move(tri), leaf_size);
}

py::tuple intersect(const TriangleBVH& bvh, const darray& origins, const darray& directions, double t_min,
                    double t_max, int workers) {
  require_shape(origins, "origins", {-1, 3});
  const py::ssize_t R = origins.shape(0);
  require_shape(directions, "directions", {R, 3});
  if (!(t_max >= t_min)) throw std::invalid_argument("t_max must be >= t_min");
  const int nw = resolve_workers(workers);
  py::array_t<double> t(R);
  py::array_t<int64_t> tri(R);
  py::array_t<double> bary({R, py::ssize_t(2)});
  const double* op = origins.data();
  const double* dp = directions.data();
  double* tp = t.mutable_data();
  int64_t* ip = tri.mutable_data();
  double* bp = bary.mutable_data();
  {
    py::gil_scoped_release release;
    parallel_for(static_cast<size_t>(R), nw, 512, [&](size_t lo, size_t hi) {
      for (size_t i = lo; i < hi; ++i) {
        double th, u, v;
        int64_t id;
        if (bvh.cast(op + 3 * i, dp + 3 * i, t_min, t_max, th, id, u, v)) {
          tp[i] = th;
          ip[i] = id;
          bp[2 * i] = u;
          bp[2 * i + 1] = v;
        } else {
          tp[i] = kInf;
          ip[i] = -1;
          bp[2 * i] = bp[2 * i + 1] = 0.0;
        }
      }
    });
  }
  return py::make_tuple(t, tri, bary);
}

}  // namespace

void register_raycast(py::module_& m) {
  py::class_<TriangleBVH>(m, "TriangleBVH",
                          "BVH over (F,3) triangles of (V,3) float64 vertices (own copy). Private: use "
                          "sne.scanner.RayMesh.")
      .def(py::init(&make_bvh), py::arg("vertices"), py::arg("faces"), py::arg("leaf_size") = 4)
      .def_property_readonly("n_triangles", &TriangleBVH::n_triangles)
      .def_property_readonly("n_nodes", &TriangleBVH::n_nodes)
      .def_property_readonly("depth", &TriangleBVH::depth)
      .def_property_readonly("leaf_size", &TriangleBVH::leaf_size)
      .def("intersect", &intersect, py::arg("origins"), py::arg("directions"), py::arg("t_min"),
           py::arg("t_max"), py::arg("workers"),
           "(R,3) origins, (R,3) directions -> (t (R,) f64, tri (R,) i64, bary (R,2) f64); "
           "closest hit in (t_min, t_max], misses t=inf, tri=-1");
}

}  // namespace sne
