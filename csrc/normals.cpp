// Classical normal estimators over kd-tree neighbourhoods, threaded, GIL released:
//  * PCA plane fit (Hoppe et al. 1992): the least-variance eigenvector of the
//    neighbourhood covariance (about its centroid), accumulated in double.
//  * n-jet fitting (Cazals & Pouget 2005): in the local PCA frame centred at the
//    query point, least-squares fit of a height function z = J(x, y) of order n
//    (monomial basis on coordinates scaled by the neighbourhood radius), solved
//    by Householder QR with column pivoting; the normal is (-J_x, -J_y, 1) at the
//    query point, rotated back. Degenerate fits fall back to the PCA normal.
// Policy (defaults, validation, messages) lives in sne/classical.py.
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

#include "common.h"
#include "eigen3.h"
#include "kdtree.h"
#include "leaftree.h"
#include "morton.h"
#include "parallel.h"

namespace sne {
namespace {

// Per-point status codes returned to Python.
enum Status : uint8_t {
  kOk = 0,           // the requested fit was used
  kJetFallback = 1,  // jet: too few points or ill-conditioned fit -> PCA normal
  kCollinear = 2,    // neighbourhood (numerically) on a line -> a perpendicular
  kIdentical = 3,    // fewer than two distinct points -> (0, 0, 1)
};

constexpr double kJetMaxCond = 1e8;  // |R_00| / |R_mm| of the pivoted QR

// Flip so the component of largest magnitude is positive (first one on ties).
inline void canonical_sign(double n[3]) {
  int m = 0;
  if (std::fabs(n[1]) > std::fabs(n[m])) m = 1;
  if (std::fabs(n[2]) > std::fabs(n[m])) m = 2;
  if (n[m] < 0) {
    n[0] = -n[0];
    n[1] = -n[1];
    n[2] = -n[2];
  }
}

inline bool normalize(double n[3]) {
  const double l = std::sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2]);
  if (!(l > 0) || !std::isfinite(l)) return false;
  n[0] /= l;
  n[1] /= l;
  n[2] /= l;
  return true;
}

struct Scratch {
  std::vector<HeapKNNResult::Entry> heap;
  std::vector<std::pair<uint32_t, float>> rad;
  std::vector<double> local;  // (cnt, 3) neighbour offsets from the query point
  std::vector<double> frame;  // (cnt, 3) scaled coordinates in the local PCA frame
  std::vector<double> A, b;   // jet design matrix (column-major) and heights
};

// Least-squares jet of order `order` through the (cnt, 3) local coordinates
// (already in the PCA frame, centred at the query point, scaled). Writes the
// gradient at the origin. Returns false when the fit is degenerate.
bool fit_jet(const double* xyz, size_t cnt, int order, double& gx, double& gy, Scratch& s) {
  const size_t m = static_cast<size_t>((order + 1) * (order + 2) / 2);
  if (cnt < m) return false;
  s.A.resize(cnt * m);
  s.b.resize(cnt);
  double* A = s.A.data();
  double* b = s.b.data();
  for (size_t i = 0; i < cnt; ++i) {
    const double x = xyz[3 * i], y = xyz[3 * i + 1];
    b[i] = xyz[3 * i + 2];
    // Monomials by degree: 1, x, y, x^2, xy, y^2, x^3, x^2 y, ...
    size_t col = 0;
    double xp[5], yp[5];
    xp[0] = yp[0] = 1.0;
    for (int d = 1; d <= order; ++d) {
      xp[d] = xp[d - 1] * x;
      yp[d] = yp[d - 1] * y;
    }
    for (int d = 0; d <= order; ++d)
      for (int j = 0; j <= d; ++j) A[(col++) * cnt + i] = xp[d - j] * yp[j];
  }
  int perm[15];
  for (size_t j = 0; j < m; ++j) perm[j] = static_cast<int>(j);
  double rdiag[15];
  for (size_t j = 0; j < m; ++j) {
    // Column pivoting on the remaining norms (recomputed exactly: m <= 15).
    size_t best = j;
    double bestn = -1;
    for (size_t c = j; c < m; ++c) {
      const double* col = A + c * cnt;
      double nn = 0;
      for (size_t i = j; i < cnt; ++i) nn += col[i] * col[i];
      if (nn > bestn) {
        bestn = nn;
        best = c;
      }
    }
    if (best != j) {
      std::swap_ranges(A + j * cnt, A + (j + 1) * cnt, A + best * cnt);
      std::swap(perm[j], perm[best]);
    }
    double* cj = A + j * cnt;
    double alpha = std::sqrt(bestn);
    if (!(alpha > 0)) return false;
    if (cj[j] > 0) alpha = -alpha;
    // Householder vector v = cj[j:] - alpha e_j, stored in cj[j:].
    cj[j] -= alpha;
    double vn = 0;
    for (size_t i = j; i < cnt; ++i) vn += cj[i] * cj[i];
    if (vn > 0) {
      for (size_t c = j + 1; c < m; ++c) {
        double* cc = A + c * cnt;
        double dot = 0;
        for (size_t i = j; i < cnt; ++i) dot += cj[i] * cc[i];
        const double f = 2.0 * dot / vn;
        for (size_t i = j; i < cnt; ++i) cc[i] -= f * cj[i];
      }
      double dot = 0;
      for (size_t i = j; i < cnt; ++i) dot += cj[i] * b[i];
      const double f = 2.0 * dot / vn;
      for (size_t i = j; i < cnt; ++i) b[i] -= f * cj[i];
    }
    rdiag[j] = alpha;
  }
  if (!(std::fabs(rdiag[0]) <= kJetMaxCond * std::fabs(rdiag[m - 1]))) return false;
  // Back substitution R c = Q^T b (R's strict upper part lives in A above the diagonal).
  double coef[15];
  for (size_t jj = m; jj-- > 0;) {
    double acc = b[jj];
    for (size_t c = jj + 1; c < m; ++c) acc -= A[c * cnt + jj] * coef[c];
    coef[jj] = acc / rdiag[jj];
  }
  double sol[15];
  for (size_t j = 0; j < m; ++j) sol[perm[j]] = coef[j];
  gx = sol[1];
  gy = sol[2];
  return std::isfinite(gx) && std::isfinite(gy);
}

// Normal of one neighbourhood. `q` is the query point, `nb` the neighbour
// coordinates gathered into s.local as offsets from q (double).
Status estimate_one(size_t cnt, int method, int order, double scale2, double out[3], Scratch& s) {
  const double* L = s.local.data();
  if (cnt == 0) {
    out[0] = 0;
    out[1] = 0;
    out[2] = 1;
    return kIdentical;
  }
  double mean[3], C[3][3];
  centred_scatter(L, cnt, mean, C);
  double extent2 = 0;
  for (size_t i = 0; i < cnt; ++i) {
    const double r2 = L[3 * i] * L[3 * i] + L[3 * i + 1] * L[3 * i + 1] + L[3 * i + 2] * L[3 * i + 2];
    extent2 = std::max(extent2, r2);
  }
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) C[r][c] /= static_cast<double>(cnt);
  double w[3], V[3][3];
  sym_eig3(C, w, V);
  // Degeneracy, relative to the spread and to float32 resolution of the
  // coordinates (scale2 = (4 eps_f32 * |coordinate|)^2).
  if (!(w[2] > scale2) || !(w[2] > 0)) {
    out[0] = 0;
    out[1] = 0;
    out[2] = 1;
    return kIdentical;
  }
  if (!(w[1] > std::max(1e-12 * w[2], scale2))) {
    // On a line: a deterministic perpendicular (line x least-aligned axis).
    const double d[3] = {V[0][2], V[1][2], V[2][2]};
    int a = 0;
    if (std::fabs(d[1]) < std::fabs(d[a])) a = 1;
    if (std::fabs(d[2]) < std::fabs(d[a])) a = 2;
    double e[3] = {0, 0, 0};
    e[a] = 1;
    out[0] = d[1] * e[2] - d[2] * e[1];
    out[1] = d[2] * e[0] - d[0] * e[2];
    out[2] = d[0] * e[1] - d[1] * e[0];
    if (!normalize(out)) {
      out[0] = 0;
      out[1] = 0;
      out[2] = 1;
    }
    canonical_sign(out);
    return kCollinear;
  }
  double n[3] = {V[0][0], V[1][0], V[2][0]};
  Status st = kOk;
  if (method == 1) {
    // Local frame: x = largest, y = middle, z = least-variance direction.
    const double e1[3] = {V[0][2], V[1][2], V[2][2]};
    const double e2[3] = {V[0][1], V[1][1], V[2][1]};
    const double h = std::sqrt(extent2);
    std::vector<double>& frame = s.frame;
    frame.resize(3 * cnt);
    const double inv = 1.0 / h;
    for (size_t i = 0; i < cnt; ++i) {
      const double* p = L + 3 * i;
      frame[3 * i] = (p[0] * e1[0] + p[1] * e1[1] + p[2] * e1[2]) * inv;
      frame[3 * i + 1] = (p[0] * e2[0] + p[1] * e2[1] + p[2] * e2[2]) * inv;
      frame[3 * i + 2] = (p[0] * n[0] + p[1] * n[1] + p[2] * n[2]) * inv;
    }
    double gx, gy;
    if (fit_jet(frame.data(), cnt, order, gx, gy, s)) {
      double m[3];
      for (int d = 0; d < 3; ++d) m[d] = -gx * e1[d] - gy * e2[d] + n[d];
      if (normalize(m)) {
        n[0] = m[0];
        n[1] = m[1];
        n[2] = m[2];
      } else {
        st = kJetFallback;
      }
    } else {
      st = kJetFallback;
    }
  }
  if (!normalize(n)) {
    n[0] = 0;
    n[1] = 0;
    n[2] = 1;
  }
  canonical_sign(n);
  out[0] = n[0];
  out[1] = n[1];
  out[2] = n[2];
  return st;
}

// points: (N, 3) float32. method: 0 = PCA, 1 = jet. k: neighbour cap (0 = none,
// radius only). radius <= 0: pure kNN. Returns (normals (N,3) f32, status (N,)
// uint8, neighbour counts (N,) int32, reach (N,) f32: the radius of the ball the
// neighbourhood was taken from, min(k-th neighbour distance, radius); every point
// of the cloud within it was a candidate, which is what sne.tiles checks a halo by).
py::tuple classical_normals(farray points, int method, int64_t k, double radius, int order, int workers) {
  require_shape(points, "points", {-1, 3});
  const size_t n = static_cast<size_t>(points.shape(0));
  if (method != 0 && method != 1) throw std::invalid_argument("method must be 0 (pca) or 1 (jet)");
  if (order < 1 || order > 4) throw std::invalid_argument("order must be in 1..4");
  if (k < 0 || static_cast<size_t>(k) > n) throw std::invalid_argument("k must be in 0..N");
  if (k == 0 && !(radius > 0)) throw std::invalid_argument("need k >= 1 or radius > 0");
  const int nthreads = resolve_workers(workers);
  require_coordinates(points.data(), n, "points");

  py::array_t<float> normals({static_cast<py::ssize_t>(n), static_cast<py::ssize_t>(3)});
  py::array_t<uint8_t> status(static_cast<py::ssize_t>(n));
  py::array_t<int32_t> counts(static_cast<py::ssize_t>(n));
  py::array_t<float> reach(static_cast<py::ssize_t>(n));
  const float* src = points.data();
  float* out = normals.mutable_data();
  uint8_t* st = status.mutable_data();
  int32_t* cn = counts.mutable_data();
  float* rc = reach.mutable_data();
  {
    py::gil_scoped_release release;
    // No re-centring: sne._validate already puts the cloud in a centred frame with
    // coordinates in [-1, 1], and keeping those exact float32 values is what makes a
    // tile (sne.tiles) see bit for bit the coordinates of the whole-cloud run.
    double mag = 1.0;  // the internal frame's bound; larger raw coordinates raise it
    for (size_t i = 0; i < 3 * n; ++i) mag = std::max(mag, std::fabs(static_cast<double>(src[i])));
    // Float32 resolution of the coordinates: the same for a tile and its whole cloud.
    const double res = 4.0 * 1.1920929e-7 * mag;
    const double scale2 = res * res;
    const float r2 = radius > 0 ? static_cast<float>(radius * radius) : 0.0f;
    if (k > 0) {
      // kNN (and hybrid): the fused path. LeafTree builds in parallel and
      // searches one leaf's points at a time (its leaf order is spatially
      // coherent, so no Morton sort); each neighbourhood is fitted as soon as
      // it is found, so no (N, k) index array exists. Neighbours come sorted by
      // (squared distance, input row), ties for the k-th place included.
      LeafTree tree(src, n, nthreads);
      const float *X = tree.xs(), *Y = tree.ys(), *Z = tree.zs();
      const uint32_t* id = tree.ids();
      const size_t kk = static_cast<size_t>(k);
      parallel_for(tree.leaves(), nthreads, 16, [&](size_t lb, size_t le) {
        Scratch s;
        LeafTree::Batch batch;
        for (size_t j = lb; j < le; ++j) {
          tree.search_leaf(j, kk, batch);
          const uint32_t q0 = tree.leaf_begin(j);
          for (size_t l = 0; l < batch.m; ++l) {
            const uint32_t qi = q0 + static_cast<uint32_t>(l);
            const float* d2 = batch.dist(l);
            const uint32_t* nb = batch.pos(l);
            size_t cnt = kk;
            if (radius > 0)
              while (cnt > 0 && d2[cnt - 1] > r2) --cnt;
            s.local.resize(3 * cnt);
            const double qx = X[qi], qy = Y[qi], qz = Z[qi];
            for (size_t t = 0; t < cnt; ++t) {
              s.local[3 * t] = static_cast<double>(X[nb[t]]) - qx;
              s.local[3 * t + 1] = static_cast<double>(Y[nb[t]]) - qy;
              s.local[3 * t + 2] = static_cast<double>(Z[nb[t]]) - qz;
            }
            double nrm[3];
            const size_t o = id[qi];
            st[o] = estimate_one(cnt, method, order, scale2, nrm, s);
            cn[o] = static_cast<int32_t>(cnt);
            const float kth = std::sqrt(d2[kk - 1]);
            rc[o] = radius > 0 ? std::min(kth, static_cast<float>(radius)) : kth;
            for (int d = 0; d < 3; ++d) out[3 * o + d] = static_cast<float>(nrm[d]);
          }
        }
      });
    } else {
      // Radius only: the nanoflann tree over the points in Morton order (a
      // spatially coherent query sequence); results go back to input order.
      std::vector<uint32_t> order_idx = morton_order(src, n);
      std::vector<float> pts(3 * n);
      for (size_t i = 0; i < n; ++i) {
        const size_t j = order_idx[i];
        for (int d = 0; d < 3; ++d) pts[3 * i + d] = src[3 * j + d];
      }
      KDTree tree(std::move(pts), 10);
      const float* P = tree.data();
      parallel_for(n, nthreads, 512, [&](size_t b, size_t e) {
        Scratch s;
        for (size_t i = b; i < e; ++i) {
          const float* q = P + 3 * i;
          tree.radius(q, r2, s.rad);
          const size_t cnt = s.rad.size();
          s.local.resize(3 * cnt);
          for (size_t j = 0; j < cnt; ++j) {
            const float* p = P + 3 * static_cast<size_t>(s.rad[j].first);
            for (int d = 0; d < 3; ++d)
              s.local[3 * j + d] = static_cast<double>(p[d]) - static_cast<double>(q[d]);
          }
          double nrm[3];
          const size_t o = order_idx[i];
          st[o] = estimate_one(cnt, method, order, scale2, nrm, s);
          cn[o] = static_cast<int32_t>(cnt);
          rc[o] = static_cast<float>(radius);
          for (int d = 0; d < 3; ++d) out[3 * o + d] = static_cast<float>(nrm[d]);
        }
      });
    }
  }
  return py::make_tuple(normals, status, counts, reach);
}

}  // namespace

void register_normals(py::module_& m) {
  m.def("classical_normals", &classical_normals, py::arg("points"), py::arg("method"), py::arg("k"),
        py::arg("radius"), py::arg("order"), py::arg("workers"),
        "PCA / n-jet normals. points (N, 3) float32; method 0 = pca, 1 = jet; k neighbour cap "
        "(0 = radius only); radius <= 0 = pure kNN. Returns (normals (N, 3) float32 unit, "
        "status (N,) uint8: 0 ok, 1 jet fell back to PCA, 2 collinear, 3 identical; "
        "neighbour counts (N,) int32; reach (N,) float32, min(k-th neighbour distance, radius)).");
}

}  // namespace sne
