// In-patch k-NN graph: brute force within each patch (P <= ~1000), threaded
// over patches. Row i lists i itself first (self-loop), then its k-1 nearest
// other points ascending by (squared distance, index): the scalar loop and (AVX2) a
// threshold select give these rows bit for bit; a per-patch kd-tree finds the same
// neighbours but orders exact distance ties its own way.
#include <algorithm>
#include <cstdint>
#include <cstring>
#include <limits>
#include <vector>

#include "common.h"
#include "kdtree.h"
#include "parallel.h"
#include "simd.h"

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

#ifdef SNE_X86_SIMD
constexpr size_t kRankMax = 64;  // candidates ranked by counting (n^2); more are sorted

struct SelectScratch {
  std::vector<float> xs, ys, zs, d2;
  std::vector<uint64_t> keys;
};

// The (squared distance, index) keys of the points nearer than t, into w.keys; their
// count. Every point but the query passes at t = inf (the coordinates are checked, so
// every distance is finite).
__attribute__((target("avx2"))) size_t collect_below(SelectScratch& w, size_t Pp, float t) {
  const __m256 tv = _mm256_set1_ps(t);
  size_t n = 0;
  for (size_t j = 0; j < Pp; j += 8) {
    unsigned mask = static_cast<unsigned>(
        _mm256_movemask_ps(_mm256_cmp_ps(_mm256_loadu_ps(w.d2.data() + j), tv, _CMP_LT_OQ)));
    while (mask) {
      const unsigned b = static_cast<unsigned>(__builtin_ctz(mask));
      mask &= mask - 1;
      uint32_t bits;
      std::memcpy(&bits, &w.d2[j + b], 4);
      w.keys[n++] = (uint64_t(bits) << 32) | uint64_t(j + b);
    }
  }
  return n;
}

// Same result as patch_knn, faster: the squared distances 8 at a time (the same
// float32 operations in the same order: (dx dx + dy dy) + dz dz; the target is avx2
// without fma, so the compiler cannot contract them into FMAs), then only
// the points nearer than a threshold are sorted. A (squared distance, index) pair is
// one uint64 key (a non-negative float's bits order as the float does), so ordering
// the keys orders by distance, ties by index. The threshold is 1.5x the last query's
// (k-1)-th squared distance (patches are evenly sampled, so ~1.5(k-1) points pass;
// the first query takes them all) and grows 4x until at least k-1 points pass. The
// scalar loop's insertions and the per-patch kd-tree's branches, not the distances,
// were their cost (the tree took 0.30 ms a patch at P = 256, k = 16; this 0.15).
__attribute__((target("avx2"))) void patch_knn_select(const float* x, size_t P, size_t k, int64_t* out,
                                                      SelectScratch& w) {
  const size_t Pp = (P + 7) / 8 * 8, kk = k - 1;
  const float nan = std::numeric_limits<float>::quiet_NaN();
  // Padding lanes (and the query itself) read NaN, which passes no comparison.
  w.xs.assign(Pp, nan);
  w.ys.assign(Pp, 0.0f);
  w.zs.assign(Pp, 0.0f);
  w.d2.resize(Pp);
  w.keys.resize(Pp);
  for (size_t j = 0; j < P; ++j) {
    w.xs[j] = x[3 * j];
    w.ys[j] = x[3 * j + 1];
    w.zs[j] = x[3 * j + 2];
  }
  const float inf = std::numeric_limits<float>::infinity();
  float t = inf;  // the first query takes every point; the next ones 1.5x the last (k-1)-th distance
  for (size_t i = 0; i < P; ++i) {
    int64_t* o = out + i * k;
    o[0] = static_cast<int64_t>(i);
    if (kk == 0) continue;
    const __m256 xi = _mm256_set1_ps(x[3 * i]), yi = _mm256_set1_ps(x[3 * i + 1]), zi = _mm256_set1_ps(x[3 * i + 2]);
    for (size_t j = 0; j < Pp; j += 8) {
      const __m256 dx = _mm256_sub_ps(_mm256_loadu_ps(w.xs.data() + j), xi);
      const __m256 dy = _mm256_sub_ps(_mm256_loadu_ps(w.ys.data() + j), yi);
      const __m256 dz = _mm256_sub_ps(_mm256_loadu_ps(w.zs.data() + j), zi);
      const __m256 d =
          _mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(dx, dx), _mm256_mul_ps(dy, dy)), _mm256_mul_ps(dz, dz));
      _mm256_storeu_ps(w.d2.data() + j, d);
    }
    w.d2[i] = nan;  // self goes first, not among the others
    size_t n = collect_below(w, Pp, t);
    while (n < kk) n = collect_below(w, Pp, t = t < std::numeric_limits<float>::max() / 4.0f ? 4.0f * t : inf);
    uint64_t* kb = w.keys.data();
    if (n <= kRankMax) {
      // Each key's rank among the n (keys are distinct: the index is in them), counted
      // without branches; a comparison sort of ~25 keys mispredicted most of its branches.
      const int64_t* sk = reinterpret_cast<const int64_t*>(kb);  // top bit clear: signed order = unsigned
      for (size_t c = 0; c < n; ++c) {
        size_t rank = 0;
        for (size_t j = 0; j < n; ++j) rank += sk[j] < sk[c];
        if (rank < kk) o[1 + rank] = static_cast<int64_t>(kb[c] & 0xffffffffu);
      }
    } else {
      if (n > kk) std::nth_element(kb, kb + (kk - 1), kb + n);
      std::sort(kb, kb + kk);
      for (size_t r = 0; r < kk; ++r) o[1 + r] = static_cast<int64_t>(kb[r] & 0xffffffffu);
    }
    const float dk = w.d2[static_cast<size_t>(o[kk])];  // finite: at most ~1.2e37
    if (dk > 0.0f) t = 1.5f * dk;
  }
}
#endif

bool have_select() {
#ifdef SNE_X86_SIMD
  return simd::cpu_has_avx2_fma();
#else
  return false;
#endif
}

py::array_t<int64_t> patch_graph(const farray& local, size_t k, int workers, int method) {
  require_shape(local, "local", {-1, -1, 3});
  const size_t B = static_cast<size_t>(local.shape(0)), P = static_cast<size_t>(local.shape(1));
  // Finite and at most 1e18, so every squared distance is finite (the select relies on it).
  require_coordinates(local.data(), B * P, "local");
  if (k < 1 || k > P) throw std::invalid_argument("k must be in [1, P], got " + std::to_string(k));
  const int nw = resolve_workers(workers);
  py::array_t<int64_t> out({static_cast<py::ssize_t>(B), static_cast<py::ssize_t>(P), static_cast<py::ssize_t>(k)});
  const float* xp = local.data();
  int64_t* op = out.mutable_data();
  {
    py::gil_scoped_release release;
    // One path for the whole call: 1 and 2 as asked, otherwise (0, or 3) the select
    // where the CPU has AVX2, else the tree above P = 96 and the scalar loop below.
    enum class Path { brute, tree, select };
    const Path path = method == 1   ? Path::brute
                      : method == 2 ? Path::tree
                      : have_select() ? Path::select
                      : P > 96        ? Path::tree
                                      : Path::brute;
    parallel_for(B, nw, 1, [&](size_t lo, size_t hi) {
      std::vector<float> d2;
      std::vector<HeapKNNResult::Entry> scratch;
#ifdef SNE_X86_SIMD
      SelectScratch sel;
#endif
      for (size_t b = lo; b < hi; ++b) {
#ifdef SNE_X86_SIMD
        if (path == Path::select) {
          patch_knn_select(xp + b * P * 3, P, k, op + b * P * k, sel);
          continue;
        }
#endif
        if (path == Path::tree)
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
        "method: 0 auto (3 with AVX2, else 2 above P = 96, else 1), 1 brute force, 2 per-patch kd-tree, 3 AVX2 threshold "
        "select (as auto without AVX2); 1 and 3 agree bit for bit, 2 may order exact distance ties differently. local (B,P,3) f32 -> (B,P,k) int64: self first, then "
        "k-1 nearest in the patch");
}

}  // namespace sne
