// Eigen-decomposition of a symmetric 3x3 matrix, in double, by cyclic Jacobi
// rotations. Jacobi is slower than the closed-form (trigonometric) solution but
// stays accurate for repeated and tiny eigenvalues, where the closed form loses
// the eigenvectors (flat and near-degenerate neighbourhoods are exactly the
// cases normal estimation cares about). Header-only so other kernels may include it.
#pragma once
#include <algorithm>
#include <cmath>
#include <cstddef>
#include <utility>

namespace sne {

// a: symmetric matrix (only read). On return w[0] <= w[1] <= w[2] are the
// eigenvalues and column i of v (v[r][i]) is the unit eigenvector of w[i].
inline void sym_eig3(const double a_in[3][3], double w[3], double v[3][3]) {
  double a[3][3];
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) {
      a[r][c] = 0.5 * (a_in[r][c] + a_in[c][r]);
      v[r][c] = (r == c) ? 1.0 : 0.0;
    }
  static const int P[3] = {0, 0, 1}, Q[3] = {1, 2, 2}, R[3] = {2, 1, 0};
  for (int sweep = 0; sweep < 32; ++sweep) {
    const double off = std::fabs(a[0][1]) + std::fabs(a[0][2]) + std::fabs(a[1][2]);
    const double diag = std::fabs(a[0][0]) + std::fabs(a[1][1]) + std::fabs(a[2][2]);
    if (off == 0.0 || off <= 1e-17 * diag) break;
    for (int t = 0; t < 3; ++t) {
      const int p = P[t], q = Q[t], r = R[t];
      const double apq = a[p][q];
      if (apq == 0.0) continue;
      const double theta = (a[q][q] - a[p][p]) / (2.0 * apq);
      double tn;
      if (std::fabs(theta) > 1e150) {
        tn = 0.5 / theta;
      } else {
        tn = 1.0 / (std::fabs(theta) + std::sqrt(theta * theta + 1.0));
        if (theta < 0) tn = -tn;
      }
      const double c = 1.0 / std::sqrt(tn * tn + 1.0), s = tn * c;
      a[p][p] -= tn * apq;
      a[q][q] += tn * apq;
      a[p][q] = a[q][p] = 0.0;
      const double arp = a[r][p], arq = a[r][q];
      a[r][p] = a[p][r] = c * arp - s * arq;
      a[r][q] = a[q][r] = s * arp + c * arq;
      for (int i = 0; i < 3; ++i) {
        const double vip = v[i][p], viq = v[i][q];
        v[i][p] = c * vip - s * viq;
        v[i][q] = s * vip + c * viq;
      }
    }
  }
  w[0] = a[0][0];
  w[1] = a[1][1];
  w[2] = a[2][2];
  // Sort ascending (three elements: insertion sort), carrying the columns.
  for (int i = 1; i < 3; ++i)
    for (int j = i; j > 0 && w[j - 1] > w[j]; --j) {
      std::swap(w[j - 1], w[j]);
      for (int r = 0; r < 3; ++r) std::swap(v[r][j - 1], v[r][j]);
    }
}

// sym_eig3 with the eigenvalues in DESCENDING order, re-sorted stably so equal
// eigenvalues keep their order (an all-duplicate patch gets the identity frame).
inline void sym_eig3_desc(const double A[3][3], double w[3], double V[3][3]) {
  double wa[3], Va[3][3];
  sym_eig3(A, wa, Va);
  int order[3] = {0, 1, 2};
  std::stable_sort(order, order + 3, [&](int x, int y) { return wa[x] > wa[y]; });
  for (int j = 0; j < 3; ++j) {
    w[j] = wa[order[j]];
    for (int i = 0; i < 3; ++i) V[i][j] = Va[i][order[j]];
  }
}

// The covariance accumulation every kernel shares (patch frames, PCA normals):
// mean of the n rows of d (n, 3) and the scatter sum_i (d_i - mean)(d_i - mean)^T
// about it, in double, both triangles filled. Not divided by n.
inline void centred_scatter(const double* d, size_t n, double mean[3], double C[3][3]) {
  mean[0] = mean[1] = mean[2] = 0.0;
  for (size_t i = 0; i < n; ++i)
    for (int k = 0; k < 3; ++k) mean[k] += d[3 * i + k];
  for (int k = 0; k < 3; ++k) mean[k] /= static_cast<double>(n);
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) C[r][c] = 0.0;
  for (size_t i = 0; i < n; ++i) {
    const double x = d[3 * i] - mean[0], y = d[3 * i + 1] - mean[1], z = d[3 * i + 2] - mean[2];
    C[0][0] += x * x;
    C[0][1] += x * y;
    C[0][2] += x * z;
    C[1][1] += y * y;
    C[1][2] += y * z;
    C[2][2] += z * z;
  }
  C[1][0] = C[0][1];
  C[2][0] = C[0][2];
  C[2][1] = C[1][2];
}

}  // namespace sne
