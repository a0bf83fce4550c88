// Dipole-field interaction between segments of oriented points (policy in
// sne/dipole.py).
//
// Every point i is a dipole of moment m_i = a_i n_i at x_i (a_i an area). For a pair,
//   K_ij = (3 (m_i . d)(m_j . d) - (m_i . m_j) |d|^2) / (|d|^2 + h^2)^(5/2),  d = x_j - x_i,
// which is m_i . grad_x [m_j . (x_j - x) / |x_j - x|^3] at x_i with only the denominator
// smoothed (by h, against the 1/r^3 blow-up of close pairs). Smoothing |d|^2 in the
// numerator as well would make the two sides of a plate thinner than h / sqrt(2)
// prefer parallel normals, the wrong relation. K is symmetric in i and j, and its sum
// over the pairs of an outward-consistent surface's parts is negative.
//
// dipole_segment_matrix: M[S, T] = sum_{i in S, j in T} K_ij for S != T, 0 on the
// diagonal, for the columns T >= first_coupled only (the segments before it are the
// small ones, whose signs follow the field of the others: their mutual block is never
// needed); the points come sorted by segment, segment S holding rows
// [starts[S], starts[S + 1]). One segment's row per task; Python numbers the small
// segments first and the others by ascending size, so that a dominant segment's pairs
// are spread over the many smaller segments' tasks.
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <stdexcept>
#include <vector>

#include "common.h"
#include "parallel.h"
#include "simd.h"
#include "unionfind.h"

namespace sne {
namespace {

struct Dipoles {  // structure of arrays: contiguous coordinates for the vector loop
  std::vector<float> x, y, z, mx, my, mz;
};

// Per segment, the kernel rows of its points are summed into a float buffer over all
// points j of the later segments (flushed to double every kFlush rows in a segment with
// more: its thousands of terms would lose digits in float), and the buffer is reduced per
// target segment at the end: the inner loop runs over contiguous points whatever the
// segment sizes.
constexpr int64_t kFlush = 256;

inline void add_row_scalar(const Dipoles& P, int64_t i, int64_t b, int64_t e, float h2, float* acc) {
  const float xi = P.x[i], yi = P.y[i], zi = P.z[i], mxi = P.mx[i], myi = P.my[i], mzi = P.mz[i];
  for (int64_t j = b; j < e; ++j) {
    const float dx = P.x[j] - xi, dy = P.y[j] - yi, dz = P.z[j] - zi;
    const float d2 = dx * dx + dy * dy + dz * dz, r2 = d2 + h2;
    const float mid = mxi * dx + myi * dy + mzi * dz;
    const float mjd = P.mx[j] * dx + P.my[j] * dy + P.mz[j] * dz;
    const float mm = mxi * P.mx[j] + myi * P.my[j] + mzi * P.mz[j];
    acc[j] += (3.0f * mid * mjd - mm * d2) / (r2 * r2 * std::sqrt(r2));
  }
}

#ifdef SNE_X86_SIMD
// K_ij for 8 points j against one point i (its coordinates and moment broadcast).
struct Source {
  __m256 x, y, z, mx, my, mz;
};

__attribute__((target("avx2,fma"))) inline Source source(const Dipoles& P, int64_t i) {
  return {_mm256_set1_ps(P.x[i]), _mm256_set1_ps(P.y[i]), _mm256_set1_ps(P.z[i]),
          _mm256_set1_ps(P.mx[i]), _mm256_set1_ps(P.my[i]), _mm256_set1_ps(P.mz[i])};
}

__attribute__((target("avx2,fma"))) inline __m256 kernel8(const Source& s, __m256 xj, __m256 yj, __m256 zj,
                                                          __m256 mxj, __m256 myj, __m256 mzj, __m256 h2) {
  const __m256 dx = _mm256_sub_ps(xj, s.x), dy = _mm256_sub_ps(yj, s.y), dz = _mm256_sub_ps(zj, s.z);
  const __m256 d2 = _mm256_fmadd_ps(dz, dz, _mm256_fmadd_ps(dy, dy, _mm256_mul_ps(dx, dx)));
  const __m256 r2 = _mm256_add_ps(d2, h2);
  const __m256 mid = _mm256_fmadd_ps(s.mz, dz, _mm256_fmadd_ps(s.my, dy, _mm256_mul_ps(s.mx, dx)));
  const __m256 mjd = _mm256_fmadd_ps(mzj, dz, _mm256_fmadd_ps(myj, dy, _mm256_mul_ps(mxj, dx)));
  const __m256 mm = _mm256_fmadd_ps(s.mz, mzj, _mm256_fmadd_ps(s.my, myj, _mm256_mul_ps(s.mx, mxj)));
  const __m256 num = _mm256_fmsub_ps(_mm256_mul_ps(_mm256_set1_ps(3.0f), mid), mjd, _mm256_mul_ps(mm, d2));
  // r2^-5/2 from rsqrt (12 bits) and one Newton step (~22 bits): no divide, no sqrt
  __m256 y = _mm256_rsqrt_ps(r2);
  y = _mm256_mul_ps(y, _mm256_fnmadd_ps(_mm256_mul_ps(_mm256_set1_ps(0.5f), r2), _mm256_mul_ps(y, y),
                                        _mm256_set1_ps(1.5f)));
  const __m256 y2 = _mm256_mul_ps(y, y);
  return _mm256_mul_ps(num, _mm256_mul_ps(_mm256_mul_ps(y2, y2), y));
}

// Rows i0 and i1 (same segment) together: each point j is loaded once for both.
__attribute__((target("avx2,fma"))) void add_rows_avx2(const Dipoles& P, int64_t i0, int64_t i1, int64_t b,
                                                       int64_t n, float h2, float* acc) {
  const Source s0 = source(P, i0), s1 = source(P, i1);
  const __m256 vh2 = _mm256_set1_ps(h2);
  int64_t j = b;
  for (; j + 8 <= n; j += 8) {
    const __m256 xj = _mm256_loadu_ps(&P.x[j]), yj = _mm256_loadu_ps(&P.y[j]), zj = _mm256_loadu_ps(&P.z[j]);
    const __m256 mxj = _mm256_loadu_ps(&P.mx[j]), myj = _mm256_loadu_ps(&P.my[j]), mzj = _mm256_loadu_ps(&P.mz[j]);
    __m256 k = kernel8(s0, xj, yj, zj, mxj, myj, mzj, vh2);
    if (i1 != i0) k = _mm256_add_ps(k, kernel8(s1, xj, yj, zj, mxj, myj, mzj, vh2));
    _mm256_storeu_ps(acc + j, _mm256_add_ps(_mm256_loadu_ps(acc + j), k));
  }
  add_row_scalar(P, i0, j, n, h2, acc);
  if (i1 != i0) add_row_scalar(P, i1, j, n, h2, acc);
}
#endif

py::array_t<double> dipole_segment_matrix(const farray& points, const farray& moments, const iarray& starts,
                                          int64_t first_coupled, float h, int workers, bool portable) {
  require_shape(points, "points", {-1, 3});
  const int64_t n = points.shape(0);
  require_shape(moments, "moments", {n, 3});
  require_shape(starts, "starts", {-1});
  if (starts.shape(0) < 1) throw std::invalid_argument("starts: need at least one entry (0)");
  const int64_t S = starts.shape(0) - 1;
  const int64_t* st = starts.data();
  if (st[0] != 0 || st[S] != n) throw std::invalid_argument("starts must begin at 0 and end at the point count");
  for (int64_t s = 0; s < S; ++s)
    if (st[s + 1] < st[s]) throw std::invalid_argument("starts must be non-decreasing");
  if (first_coupled < 0 || first_coupled > S) throw std::invalid_argument("first_coupled must be in [0, S]");
  const int64_t F = first_coupled, B = S - F;
  // h > 0 also keeps coincident points of different segments finite (0 / h^5).
  if (!(h > 0) || !std::isfinite(h)) throw std::invalid_argument("h must be finite and > 0");
  require_coordinates(points.data(), static_cast<size_t>(n), "points");
  for (int64_t t = 0; t < 3 * n; ++t)
    if (!std::isfinite(moments.data()[t])) throw std::invalid_argument("moments: NaN or inf");
  if (static_cast<double>(S) * static_cast<double>(B) > 1.0e9)
    throw std::invalid_argument("too many segments for a dense matrix: " + std::to_string(S));
  const int nw = resolve_workers(workers);
  py::array_t<double> out({static_cast<py::ssize_t>(S), static_cast<py::ssize_t>(B)});
  double* M = out.mutable_data();
  Dipoles P;
  for (auto* v : {&P.x, &P.y, &P.z, &P.mx, &P.my, &P.mz}) v->resize(static_cast<size_t>(n));
  const float* pp = points.data();
  const float* mp = moments.data();
  for (int64_t i = 0; i < n; ++i) {
    P.x[i] = pp[3 * i], P.y[i] = pp[3 * i + 1], P.z[i] = pp[3 * i + 2];
    P.mx[i] = mp[3 * i], P.my[i] = mp[3 * i + 1], P.mz[i] = mp[3 * i + 2];
  }
  const float h2 = h * h;
#ifdef SNE_X86_SIMD
  const bool avx2 = !portable && simd::cpu_has_avx2_fma();
#else
  const bool avx2 = false;
  (void)portable;
#endif
  {
    py::gil_scoped_release release;
    parallel_for(static_cast<size_t>(S), nw, 1, [&](size_t b, size_t e) {
      std::vector<float> acc(static_cast<size_t>(n));
      std::vector<double> sum(static_cast<size_t>(n));
      for (size_t s = b; s < e; ++s) {
        // A segment before F pairs with all of F.. (its row of the (S, B) result); one
        // from F on only with the later ones, as K is symmetric (the block's lower
        // triangle is mirrored afterwards).
        const int64_t si = static_cast<int64_t>(s);
        const int64_t t0 = si < F ? F : si + 1;
        const int64_t j0 = st[t0], rows = st[s + 1] - st[s];
        double* row = M + s * static_cast<size_t>(B);
        std::fill(row, row + B, 0.0);
        if (j0 == n || rows == 0) continue;
        // Small segments (most of them) sum their few rows in float directly; only a
        // segment of more than kFlush rows needs the double buffer.
        const bool wide = rows > kFlush;
        std::fill(acc.begin() + j0, acc.end(), 0.0f);
        if (wide) std::fill(sum.begin() + j0, sum.end(), 0.0);
        auto flush = [&]() {
          for (int64_t j = j0; j < n; ++j) sum[j] += acc[j], acc[j] = 0.0f;
        };
        int64_t since_flush = 0;
        for (int64_t i = st[s]; i < st[s + 1]; i += 2) {
          const int64_t i1 = std::min(i + 1, st[s + 1] - 1);  // == i for an odd last row
#ifdef SNE_X86_SIMD
          if (avx2) {
            add_rows_avx2(P, i, i1, j0, n, h2, acc.data());
          } else {
            add_row_scalar(P, i, j0, n, h2, acc.data());
            if (i1 != i) add_row_scalar(P, i1, j0, n, h2, acc.data());
          }
#else
          add_row_scalar(P, i, j0, n, h2, acc.data());
          if (i1 != i) add_row_scalar(P, i1, j0, n, h2, acc.data());
#endif
          if (wide && (since_flush += 2) >= kFlush) flush(), since_flush = 0;
        }
        if (wide) flush();
        for (int64_t t = t0; t < S; ++t) {
          double v = 0.0;
          if (wide)
            for (int64_t j = st[t]; j < st[t + 1]; ++j) v += sum[j];
          else
            for (int64_t j = st[t]; j < st[t + 1]; ++j) v += acc[j];
          row[t - F] = v;
        }
      }
    });
    // the coupled block's lower triangle from its upper one, in tiles (cache-friendly)
    constexpr int64_t kTile = 64;
    for (int64_t a0 = 0; a0 < B; a0 += kTile)
      for (int64_t b0 = a0; b0 < B; b0 += kTile)
        for (int64_t a = a0; a < std::min(B, a0 + kTile); ++a)
          for (int64_t c = std::max(b0, a + 1); c < std::min(B, b0 + kTile); ++c)
            M[(F + c) * B + a] = M[(F + a) * B + c];
  }
  return out;
}

// Greedy single flips lowering E(s) = s^T M s: the non-frozen segment whose flip lowers E
// most (gain 4 s_j (M s)_j, M symmetric with a zero diagonal) flips, until none does (at
// most 20 S flips). `field` is M s for the given signs (the caller's BLAS computes it).
// Returns the signs and E.
py::tuple dipole_polish(const darray& matrix, const darray& signs, const darray& field_in,
                        const py::array_t<bool>& frozen) {
  require_shape(matrix, "matrix", {-1, -1});
  const int64_t S = matrix.shape(0);
  require_shape(matrix, "matrix", {S, S});
  require_shape(signs, "signs", {S});
  require_shape(field_in, "field", {S});
  require_shape(frozen, "frozen", {S});
  const double* M = matrix.data();
  const bool* fz = frozen.data();
  py::array_t<double> out(static_cast<py::ssize_t>(S));
  double* s = out.mutable_data();
  std::copy(signs.data(), signs.data() + S, s);
  double energy = 0.0;
  {
    py::gil_scoped_release release;
    std::vector<double> field(field_in.data(), field_in.data() + S);
    for (int64_t it = 0; it < 20 * S; ++it) {
      int64_t best = -1;
      double gain = 0.0;
      for (int64_t j = 0; j < S; ++j)
        if (!fz[j] && s[j] * field[j] > gain) gain = s[j] * field[j], best = j;
      if (best < 0) break;
      s[best] = -s[best];
      const double* row = M + best * S;  // symmetric: row best is column best
      const double step = 2.0 * s[best];
      for (int64_t a = 0; a < S; ++a) field[a] += step * row[a];
    }
    for (int64_t a = 0; a < S; ++a) energy += s[a] * field[a];
  }
  return py::make_tuple(out, energy);
}

// Connected components of the undirected graph (n vertices, edges (E, 2)): labels
// 0..C-1 in order of each component's smallest vertex.
py::array_t<int64_t> segment_labels(int64_t n, const iarray& edges) {
  if (n < 0 || static_cast<uint64_t>(n) > kMaxPoints)
    throw std::invalid_argument("n must be in [0, " + std::to_string(kMaxPoints) + "]");
  require_shape(edges, "edges", {-1, 2});
  const int64_t E = edges.shape(0);
  const int64_t* ed = edges.data();
  for (int64_t t = 0; t < 2 * E; ++t)
    if (ed[t] < 0 || ed[t] >= n) throw std::invalid_argument("edges: vertex out of range [0, n)");
  py::array_t<int64_t> out(static_cast<py::ssize_t>(n));
  int64_t* lab = out.mutable_data();
  {
    py::gil_scoped_release release;
    UnionFind uf(static_cast<size_t>(n));
    for (int64_t t = 0; t < E; ++t) uf.unite(static_cast<uint32_t>(ed[2 * t]), static_cast<uint32_t>(ed[2 * t + 1]));
    std::vector<int64_t> root_label(static_cast<size_t>(n), -1);
    int64_t count = 0;
    for (int64_t v = 0; v < n; ++v) {
      int64_t& l = root_label[uf.find(static_cast<uint32_t>(v))];
      if (l < 0) l = count++;  // first seen at the component's smallest vertex
      lab[v] = l;
    }
  }
  return out;
}

}  // namespace

void register_dipole(py::module_& m) {
  m.def("dipole_segment_matrix", &dipole_segment_matrix, py::arg("points"), py::arg("moments"), py::arg("starts"),
        py::arg("first_coupled"), py::arg("h"), py::arg("workers") = -1, py::arg("portable") = false,
        "points (D,3), moments (D,3) float32 sorted by segment, starts (S+1,) int64, F = first_coupled -> "
        "(S, S-F) float64: M[s, t-F] = sum over i in segment s, j in segment t >= F (t != s) of the dipole pair "
        "kernel (3 (m_i.d)(m_j.d) - (m_i.m_j)|d|^2) / (|d|^2 + h^2)^2.5, d = x_j - x_i; zero where t == s "
        "(pairs between two segments before F are not computed); portable: the scalar loop, not AVX2");
  m.def("dipole_polish", &dipole_polish, py::arg("matrix"), py::arg("signs"), py::arg("field"), py::arg("frozen"),
        "(S,S) symmetric zero-diagonal float64, signs (S,) +-1, field = matrix @ signs (S,), frozen (S,) bool "
        "-> (signs (S,), energy): "
        "greedy single flips (largest decrease of s^T M s first) until none lowers it");
  m.def("segment_labels", &segment_labels, py::arg("n"), py::arg("edges"),
        "n, edges (E,2) int64 -> (n,) int64: connected component of each vertex, numbered 0..C-1 "
        "in order of the components' smallest vertices");
}

}  // namespace sne
