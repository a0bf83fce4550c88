// Patch extraction: for each centre, its P nearest points, centred at the
// centre, rotated into the patch's PCA frame and scaled by the patch radius.
// Conventions (documented in sne/patches.py, tested against NumPy):
//   R columns = eigenvectors of the patch covariance (mean-centred, float64),
//   eigenvalues descending; col j (j = 0, 1) signed so sum_i (d_i . e_j)^3 > 0
//   (d_i = p_i - c), falling back to "largest-|.| component positive" when that
//   third moment is ~0 (|m3| <= 1e-6 * sum |d_i . e_j|^3); col 2 = col 0 x col 1.
//   local = (p - c) @ R / r, r = max_i |p_i - c| (r = 0 -> local = 0).
#include <algorithm>
#include <cmath>
#include <vector>

#include "common.h"
#include "eigen3.h"
#include "kdtree.h"
#include "morton.h"
#include "parallel.h"

namespace sne {

namespace {

// One patch: pts (P,3) float32 world points, c the centre. Writes local (P,3),
// R (3,3 row-major, columns = axes) and the radius.
void frame_patch(const float* xyz, size_t P, const float* c, float* local, float* Rout,
                 float* radius, std::vector<double>& d) {
  d.resize(3 * P);
  double r2max = 0.0;
  for (size_t i = 0; i < P; ++i) {
    double x = double(xyz[3 * i]) - c[0], y = double(xyz[3 * i + 1]) - c[1], z = double(xyz[3 * i + 2]) - c[2];
    d[3 * i] = x;
    d[3 * i + 1] = y;
    d[3 * i + 2] = z;
    r2max = std::max(r2max, x * x + y * y + z * z);
  }
  double mean[3], C[3][3];
  centred_scatter(d.data(), P, mean, C);
  double w[3], V[3][3];
  sym_eig3_desc(C, w, V);
  for (int j = 0; j < 2; ++j) {
    double m3 = 0.0, a3 = 0.0;
    for (size_t i = 0; i < P; ++i) {
      const double t = d[3 * i] * V[0][j] + d[3 * i + 1] * V[1][j] + d[3 * i + 2] * V[2][j];
      const double t3 = t * t * t;
      m3 += t3;
      a3 += std::fabs(t3);
    }
    bool flip;
    if (std::fabs(m3) > 1e-6 * a3) {
      flip = m3 < 0;
    } else {
      int best = 0;
      for (int i = 1; i < 3; ++i)
        if (std::fabs(V[i][j]) > std::fabs(V[best][j])) best = i;
      flip = V[best][j] < 0;
    }
    if (flip)
      for (int i = 0; i < 3; ++i) V[i][j] = -V[i][j];
  }
  // Third axis = e0 x e1 (proper rotation), renormalised.
  V[0][2] = V[1][0] * V[2][1] - V[2][0] * V[1][1];
  V[1][2] = V[2][0] * V[0][1] - V[0][0] * V[2][1];
  V[2][2] = V[0][0] * V[1][1] - V[1][0] * V[0][1];
  {
    const double nn = std::sqrt(V[0][2] * V[0][2] + V[1][2] * V[1][2] + V[2][2] * V[2][2]);
    for (int i = 0; i < 3; ++i) V[i][2] /= nn;
  }
  const double r = std::sqrt(r2max);
  const double inv = r > 0 ? 1.0 / r : 0.0;
  for (size_t i = 0; i < P; ++i) {
    const double x = d[3 * i], y = d[3 * i + 1], z = d[3 * i + 2];
    for (int j = 0; j < 3; ++j)
      local[3 * i + j] = static_cast<float>((x * V[0][j] + y * V[1][j] + z * V[2][j]) * inv);
  }
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) Rout[3 * i + j] = static_cast<float>(V[i][j]);
  *radius = static_cast<float>(r);
}

py::tuple extract_patches(const KDTree& tree, const farray& centers, size_t P, int workers) {
  require_shape(centers, "centers", {-1, 3});
  require_coordinates(centers.data(), static_cast<size_t>(centers.shape(0)), "centers");
  if (P < 1 || P > tree.size())
    throw std::invalid_argument("patch_size must be in [1, n_points], got " + std::to_string(P));
  const int nw = resolve_workers(workers);
  const py::ssize_t B = centers.shape(0), Ps = static_cast<py::ssize_t>(P);
  py::array_t<int64_t> idx({B, Ps});
  py::array_t<float> local({B, Ps, py::ssize_t(3)});
  py::array_t<float> rot({B, py::ssize_t(3), py::ssize_t(3)});
  py::array_t<float> rad(B);
  const float* cp = centers.data();
  int64_t* ip = idx.mutable_data();
  float* lp = local.mutable_data();
  float* rp = rot.mutable_data();
  float* dp = rad.mutable_data();
  {
    py::gil_scoped_release release;
    std::vector<uint32_t> order;
    if (B > 256) order = morton_order(cp, static_cast<size_t>(B));
    parallel_for(static_cast<size_t>(B), nw, 16, [&](size_t lo, size_t hi) {
      std::vector<HeapKNNResult::Entry> scratch;
      std::vector<double> d;
      std::vector<float> xyz(3 * P);
      float rprev = -1.0f;
      const float* cprev = nullptr;
      for (size_t bb = lo; bb < hi; ++bb) {
        const size_t b = order.empty() ? bb : order[bb];
        const float* c = cp + 3 * b;
        float delta = 0.0f;
        if (cprev) {
          const float dx = c[0] - cprev[0], dy = c[1] - cprev[1], dz = c[2] - cprev[2];
          delta = std::sqrt(dx * dx + dy * dy + dz * dz);
        }
        // Neighbouring (Morton-ordered) centres: the previous patch bounds this one.
        if (P > 32 && cprev && delta <= 0.5f * rprev) {
          rprev = tree.knn_points_bounded(c, P, (rprev + delta) * 1.0001f, ip + b * P, xyz.data(), scratch);
        } else {
          tree.knn_points(c, P, ip + b * P, nullptr, xyz.data(), scratch);
          rprev = std::sqrt(scratch.back().first);
        }
        cprev = c;
        frame_patch(xyz.data(), P, cp + 3 * b, lp + b * P * 3, rp + 9 * b, dp + b, d);
      }
    });
  }
  return py::make_tuple(idx, local, rot, rad);
}

py::array_t<double> eig_sym3_py(const darray& A) {
  require_shape(A, "A", {3, 3});
  double a[3][3], w[3], V[3][3];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) a[i][j] = A.at(i, j);
  sym_eig3_desc(a, w, V);
  py::array_t<double> out({4, 3});
  auto o = out.mutable_unchecked<2>();
  for (int j = 0; j < 3; ++j) o(0, j) = w[j];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) o(1 + i, j) = V[i][j];
  return out;
}

}  // namespace

void register_patches(py::module_& m) {
  m.def("extract_patches", &extract_patches, py::arg("tree"), py::arg("centers"), py::arg("patch_size"),
        py::arg("workers"),
        "(tree, centers (B,3), P, workers) -> (indices (B,P) int64, local (B,P,3) f32, "
        "rotations (B,3,3) f32, radii (B,) f32)");
  m.def("eig_sym3", &eig_sym3_py, py::arg("A"),
        "symmetric 3x3 -> (4,3): row 0 eigenvalues (descending), rows 1..3 eigenvectors as columns");
}

}  // namespace sne
