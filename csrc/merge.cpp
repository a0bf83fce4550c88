// Sign-invariant merge of per-point normal contributions (the cover's merge rule;
// policy and documentation in sne/predict.py):
//
//   merge_add(acc (N,6) f64, best_w (N,) f64, best_n (N,3) f64,
//             indices (E,) i64, normals (E,3) f32, weights (E,) f64)       in place
//       acc[i] += w n n^T (upper triangle xx xy xz yy yz zz); the contribution with
//       the largest weight (the last one among equal weights) is kept in best_*.
//       Non-finite normals or weights, and weights <= 0, are skipped.
//   merge_finish(acc, best_w, best_n, workers) -> (N,3) f32
//       principal eigenvector of acc[i], signed like best_n[i]; NaN where nothing
//       was added.
#include <cmath>
#include <cstdint>
#include <limits>
#include <stdexcept>
#include <string>

#include "common.h"
#include "eigen3.h"
#include "parallel.h"

namespace sne {
namespace {

using dmut = py::array_t<double, py::array::c_style>;
using fin = py::array_t<float, py::array::c_style | py::array::forcecast>;
using din = py::array_t<double, py::array::c_style | py::array::forcecast>;
using iin = py::array_t<int64_t, py::array::c_style | py::array::forcecast>;

void merge_add(dmut acc, dmut best_w, dmut best_n, iin indices, fin normals, din weights) {
  require_shape(acc, "acc", {-1, 6});
  const int64_t N = acc.shape(0);
  require_shape(best_w, "best_w", {N});
  require_shape(best_n, "best_n", {N, 3});
  require_shape(indices, "indices", {-1});
  const int64_t E = indices.shape(0);
  require_shape(normals, "normals", {E, 3});
  require_shape(weights, "weights", {E});
  double* a = acc.mutable_data();
  double* bw = best_w.mutable_data();
  double* bn = best_n.mutable_data();
  const int64_t* ip = indices.data();
  const float* np_ = normals.data();
  const double* wp = weights.data();
  for (int64_t e = 0; e < E; ++e) {
    if (ip[e] < 0 || ip[e] >= N)
      throw std::invalid_argument("indices must lie in [0, " + std::to_string(N) + "), got " +
                                  std::to_string(ip[e]));
  }
  py::gil_scoped_release release;
  // Sequential on purpose: contributions to one point must add in a fixed order
  // (results independent of threads), and the pass is memory-bound anyway.
  for (int64_t e = 0; e < E; ++e) {
    const double w = wp[e];
    const double x = np_[3 * e], y = np_[3 * e + 1], z = np_[3 * e + 2];
    if (!(w > 0.0) || !std::isfinite(w) || !std::isfinite(x) || !std::isfinite(y) || !std::isfinite(z)) continue;
    const int64_t i = ip[e];
    double* r = a + 6 * i;
    r[0] += w * x * x;
    r[1] += w * x * y;
    r[2] += w * x * z;
    r[3] += w * y * y;
    r[4] += w * y * z;
    r[5] += w * z * z;
    if (w >= bw[i]) {
      bw[i] = w;
      bn[3 * i] = x;
      bn[3 * i + 1] = y;
      bn[3 * i + 2] = z;
    }
  }
}

py::array_t<float> merge_finish(din acc, din best_w, din best_n, int workers) {
  require_shape(acc, "acc", {-1, 6});
  const int64_t N = acc.shape(0);
  require_shape(best_w, "best_w", {N});
  require_shape(best_n, "best_n", {N, 3});
  const int nw = resolve_workers(workers);
  py::array_t<float> out({N, int64_t(3)});
  const double* a = acc.data();
  const double* bw = best_w.data();
  const double* bn = best_n.data();
  float* o = out.mutable_data();
  {
    py::gil_scoped_release release;
    parallel_for(static_cast<size_t>(N), nw, 4096, [&](size_t lo, size_t hi) {
      for (size_t i = lo; i < hi; ++i) {
        float* oi = o + 3 * i;
        if (!(bw[i] > 0.0)) {
          oi[0] = oi[1] = oi[2] = std::numeric_limits<float>::quiet_NaN();
          continue;
        }
        const double* r = a + 6 * i;
        const double m[3][3] = {{r[0], r[1], r[2]}, {r[1], r[3], r[4]}, {r[2], r[4], r[5]}};
        double w[3], v[3][3];
        sym_eig3(m, w, v);  // ascending: column 2 is the principal direction
        double x = v[0][2], y = v[1][2], z = v[2][2];
        if (x * bn[3 * i] + y * bn[3 * i + 1] + z * bn[3 * i + 2] < 0.0) x = -x, y = -y, z = -z;
        const double len = std::sqrt(x * x + y * y + z * z);
        const double s = len > 1e-30 ? 1.0 / len : 0.0;
        oi[0] = static_cast<float>(x * s);
        oi[1] = static_cast<float>(y * s);
        oi[2] = static_cast<float>(z * s);
      }
    });
  }
  return out;
}

}  // namespace

void register_merge(py::module_& m) {
  using namespace pybind11::literals;
  // The accumulators are written in place: noconvert() so that a float32 or
  // Fortran-order array is refused instead of silently updating a temporary copy.
  m.def("merge_add", &merge_add, "acc"_a.noconvert(), "best_w"_a.noconvert(), "best_n"_a.noconvert(), "indices"_a, "normals"_a, "weights"_a,
        "in place: acc[i] += w n n^T (xx xy xz yy yz zz), best_* keep the largest-weight contribution");
  m.def("merge_finish", &merge_finish, "acc"_a, "best_w"_a, "best_n"_a, "workers"_a = -1,
        "(N,3) f32: principal eigenvector of acc per point, signed like best_n; NaN where best_w <= 0");
}

}  // namespace sne
