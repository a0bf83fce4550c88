// Edge-feature kernels for the enhanced graph convolution (EdgeConv), with
// their backward passes. Policy (validation, dtype conversion, autograd) lives
// in sne/edgeconv.py; these kernels assume C-contiguous arrays of one float
// type and only re-check what keeps the C++ memory-safe (shapes, index range).
//
//   edge_gather:        (x, f, graph) -> E (B, P, k, 9 + 2F)
//                       E[b,c,s] = [x_j - x_c, x_c, x_j, f_j, f_j - f_c], j = graph[b,c,s]
//   edge_gather_backward: dE -> (dx, df)  (scatter-add; threads own whole batches)
//   gather_max:         (ac (B, P, 2C), graph, slope) -> out (B, P, C), argmax (B, P, C) int32
//                       with a = ac[..., :C], centre = ac[..., C:] (one matmul output):
//                       out[b,c,:] = act(centre[b,c,:] + max_s a[b, graph[b,c,s], :]),
//                       act = LeakyReLU(slope) (slope 1 = identity)
//   gather_max_backward: (dout, out, argmax, slope) -> dac (B, P, 2C)  (scatter to the
//                       arg-max; threads own (batch, channel-block) pairs, so no two
//                       threads write one element)
#include <cstdint>
#include <algorithm>
#include <cstring>
#include <vector>
#include <limits>
#include <stdexcept>
#include <string>

#include <type_traits>

#include "common.h"
#include "edge.h"
#include "parallel.h"
#include "simd.h"

namespace sne {
#ifdef SNE_X86_SIMD
// One output row of the inference gather-max, float32, C % 8 == 0, indices already checked: the max over the K
// neighbour rows of a (row stride C2), plus the centre term, then LeakyReLU. The module is
// built for the baseline ISA, where the generic loop ran 8-wide at best; this keeps four
// 8-wide running maxima in registers across the neighbours.
__attribute__((target("avx2,fma"))) void gather_max_row_avx2(float* o, const float* a, const int64_t* g, int64_t K,
                                                              int64_t C2, int64_t C, const float* cen, float slope) {
  const __m256 zero = _mm256_setzero_ps(), sl = _mm256_set1_ps(slope);
  for (int64_t q0 = 0; q0 < C; q0 += 32) {
    const int nv = static_cast<int>(std::min<int64_t>(4, (C - q0) / 8));
    __m256 m[4];
    const float* src = a + g[0] * C2 + q0;
    for (int v = 0; v < nv; ++v) m[v] = _mm256_loadu_ps(src + 8 * v);
    for (int64_t s = 1; s < K; ++s) {
      src = a + g[s] * C2 + q0;
      for (int v = 0; v < nv; ++v) m[v] = _mm256_max_ps(m[v], _mm256_loadu_ps(src + 8 * v));
    }
    for (int v = 0; v < nv; ++v) {
      const __m256 z = _mm256_add_ps(m[v], _mm256_loadu_ps(cen + q0 + 8 * v));
      const __m256 pos = _mm256_cmp_ps(z, zero, _CMP_GT_OQ);
      _mm256_storeu_ps(o + q0 + 8 * v, _mm256_blendv_ps(_mm256_mul_ps(sl, z), z, pos));
    }
  }
}
#endif

namespace {

template <class T>
using carray = py::array_t<T, py::array::c_style>;
using garray = py::array_t<int64_t, py::array::c_style>;
using aarray = py::array_t<int32_t, py::array::c_style>;

[[noreturn]] void bad_index(int64_t j, int64_t P) {
  throw std::invalid_argument("graph indices must lie in [0, P) = [0, " + std::to_string(P) + "), got " +
                              std::to_string(j));
}

inline int64_t checked(int64_t j, int64_t P) {
  if (j < 0 || j >= P) bad_index(j, P);
  return j;
}

// ---------------------------------------------------------------------------
// Variant 1: materialise the edge tensor.

template <class T>
carray<T> edge_gather(carray<T> x, carray<T> f, garray graph, int workers) {
  require_shape(x, "x", {-1, -1, 3});
  const int64_t B = x.shape(0), P = x.shape(1);
  require_shape(f, "f", {B, P, -1});
  require_shape(graph, "graph", {B, P, -1});
  const int64_t F = f.shape(2), K = graph.shape(2);
  const int64_t D = 9 + 2 * F;
  const int nw = resolve_workers(workers);
  carray<T> E({B, P, K, D});
  const T* xp = x.data();
  const T* fp = f.data();
  const int64_t* gp = graph.data();
  T* ep = E.mutable_data();
  {
    py::gil_scoped_release release;
    parallel_for(static_cast<size_t>(B * P), nw, 64, [&](size_t lo, size_t hi) {
      for (size_t r = lo; r < hi; ++r) {
        const int64_t b = static_cast<int64_t>(r) / P;
        const T* xc = xp + r * 3;
        const T* fc = fp + r * F;
        const int64_t* g = gp + r * K;
        T* e = ep + r * K * D;
        for (int64_t s = 0; s < K; ++s, e += D) {
          const int64_t j = checked(g[s], P);
          const T* xj = xp + (b * P + j) * 3;
          const T* fj = fp + (b * P + j) * F;
          for (int d = 0; d < 3; ++d) {
            e[d] = xj[d] - xc[d];
            e[3 + d] = xc[d];
            e[6 + d] = xj[d];
          }
          T* e1 = e + 9;
          T* e2 = e + 9 + F;
          for (int64_t q = 0; q < F; ++q) {
            e1[q] = fj[q];
            e2[q] = fj[q] - fc[q];
          }
        }
      }
    });
  }
  return E;
}

template <class T>
py::tuple edge_gather_backward(carray<T> dE, garray graph, int64_t F, int workers) {
  require_shape(graph, "graph", {-1, -1, -1});
  const int64_t B = graph.shape(0), P = graph.shape(1), K = graph.shape(2);
  const int64_t D = 9 + 2 * F;
  require_shape(dE, "grad", {B, P, K, D});
  const int nw = resolve_workers(workers);
  carray<T> dx({B, P, int64_t(3)});
  carray<T> df({B, P, F});
  const T* ep = dE.data();
  const int64_t* gp = graph.data();
  T* dxp = dx.mutable_data();
  T* dfp = df.mutable_data();
  {
    py::gil_scoped_release release;
    std::memset(dxp, 0, sizeof(T) * B * P * 3);
    std::memset(dfp, 0, sizeof(T) * B * P * F);
    // Neighbour terms scatter within a batch, so a thread owns whole batches.
    parallel_for(static_cast<size_t>(B), nw, 1, [&](size_t lo, size_t hi) {
      for (size_t b = lo; b < hi; ++b) {
        for (int64_t c = 0; c < P; ++c) {
          const int64_t r = static_cast<int64_t>(b) * P + c;
          const int64_t* g = gp + r * K;
          const T* e = ep + r * K * D;
          T* dxc = dxp + r * 3;
          T* dfc = dfp + r * F;
          for (int64_t s = 0; s < K; ++s, e += D) {
            const int64_t j = checked(g[s], P);
            T* dxj = dxp + (static_cast<int64_t>(b) * P + j) * 3;
            T* dfj = dfp + (static_cast<int64_t>(b) * P + j) * F;
            for (int d = 0; d < 3; ++d) {
              dxc[d] += e[3 + d] - e[d];
              dxj[d] += e[d] + e[6 + d];
            }
            const T* e1 = e + 9;
            const T* e2 = e + 9 + F;
            for (int64_t q = 0; q < F; ++q) {
              dfj[q] += e1[q] + e2[q];
              dfc[q] -= e2[q];
            }
          }
        }
      }
    });
  }
  return py::make_tuple(dx, df);
}

// ---------------------------------------------------------------------------
// Variant 2: decomposed first layer, out = act(centre + max over neighbours of a).

// o = max(o, src) channel-wise, am = ji where src won (first wins ties). Written
// branch-free with restrict so that it vectorises.
template <class T>
inline void max_update(T* __restrict o, int32_t* __restrict am, const T* __restrict src, int32_t ji,
                       int64_t C) {
  for (int64_t q = 0; q < C; ++q) {
    const T v = src[q];
    const T cur = o[q];
    const int32_t mask = -static_cast<int32_t>(v > cur);  // all ones where v wins
    o[q] = cur < v ? v : cur;
    am[q] = (ji & mask) | (am[q] & ~mask);
  }
}

// Inference path: o = max(o, src) without tracking the winner.
template <class T>
inline void max_only(T* __restrict o, const T* __restrict src, int64_t C) {
  for (int64_t q = 0; q < C; ++q) o[q] = o[q] < src[q] ? src[q] : o[q];
}


template <class T>
py::tuple gather_max(carray<T> ac, garray graph, double slope, int workers, bool with_argmax) {
  require_shape(ac, "ac", {-1, -1, -1});
  const int64_t B = ac.shape(0), P = ac.shape(1), C2 = ac.shape(2);
  if (C2 % 2) throw std::invalid_argument("ac: last dimension must be even (a and centre), got " + std::to_string(C2));
  const int64_t C = C2 / 2;
  require_shape(graph, "graph", {B, P, -1});
  const int64_t K = graph.shape(2);
  if (K < 1) throw std::invalid_argument("graph: k must be >= 1");
  if (P > std::numeric_limits<int32_t>::max()) throw std::invalid_argument("gather_max: P too large");
  const int nw = resolve_workers(workers);
  carray<T> out({B, P, C});
  aarray arg(with_argmax ? std::vector<py::ssize_t>{B, P, C} : std::vector<py::ssize_t>{0, 0, 0});
  const T* ap = ac.data();
  const int64_t* gp = graph.data();
  T* op = out.mutable_data();
  int32_t* argp = arg.mutable_data();
  const T sl = static_cast<T>(slope);
  [[maybe_unused]] bool avx2 = false;
#ifdef SNE_X86_SIMD
  avx2 = std::is_same_v<T, float> && !with_argmax && C % 8 == 0 && simd::cpu_has_avx2_fma();
#endif
  {
    py::gil_scoped_release release;
    parallel_for(static_cast<size_t>(B * P), nw, 64, [&](size_t lo, size_t hi) {
      for (size_t r = lo; r < hi; ++r) {
        const int64_t b = static_cast<int64_t>(r) / P;
        const int64_t* g = gp + r * K;
        T* o = op + r * C;
        const T* cen = ap + r * C2 + C;
#ifdef SNE_X86_SIMD
        if constexpr (std::is_same_v<T, float>) {
          if (avx2) {
            for (int64_t s = 0; s < K; ++s) checked(g[s], P);
            gather_max_row_avx2(o, ap + b * P * C2, g, K, C2, C, cen, sl);
            continue;
          }
        }
#endif
        const int64_t j0 = checked(g[0], P);
        const T* src = ap + (b * P + j0) * C2;
        std::memcpy(o, src, sizeof(T) * C);
        if (with_argmax) {
          int32_t* am = argp + r * C;
          std::fill(am, am + C, static_cast<int32_t>(j0));
          for (int64_t s = 1; s < K; ++s) {
            const int64_t j = checked(g[s], P);
            max_update(o, am, ap + (b * P + j) * C2, static_cast<int32_t>(j), C);
          }
        } else {
          for (int64_t s = 1; s < K; ++s) max_only(o, ap + (b * P + checked(g[s], P)) * C2, C);
        }
        for (int64_t q = 0; q < C; ++q) {
          const T z = o[q] + cen[q];
          o[q] = z > T(0) ? z : sl * z;
        }
      }
    });
  }
  return py::make_tuple(out, arg);
}

template <class T>
carray<T> gather_max_backward(carray<T> dout, carray<T> out, aarray arg, double slope, int workers) {
  require_shape(dout, "grad", {-1, -1, -1});
  const int64_t B = dout.shape(0), P = dout.shape(1), C = dout.shape(2), C2 = 2 * C;
  require_shape(out, "out", {B, P, C});
  require_shape(arg, "argmax", {B, P, C});
  const int nw = resolve_workers(workers);
  carray<T> dac({B, P, C2});
  const T* gp = dout.data();
  const T* outp = out.data();
  const int32_t* argp = arg.data();
  T* dp = dac.mutable_data();
  const T sl = static_cast<T>(slope);
  {
    py::gil_scoped_release release;
    // A task is one (batch, channel block): every write of a task lands in its
    // own batch and channels, so tasks never race.
    int64_t nblk = 1;
    if (B < nw) nblk = std::min<int64_t>((nw + B - 1) / B, std::max<int64_t>(1, C / 16));
    const int64_t blk = (C + nblk - 1) / nblk;
    parallel_for(static_cast<size_t>(B * nblk), nw, 1, [&](size_t lo, size_t hi) {
      for (size_t t = lo; t < hi; ++t) {
        const int64_t b = static_cast<int64_t>(t) / nblk;
        const int64_t q0 = std::min(C, (static_cast<int64_t>(t) % nblk) * blk);
        const int64_t q1 = std::min(C, q0 + blk);
        T* db = dp + b * P * C2;
        for (int64_t c = 0; c < P; ++c) std::memset(db + c * C2 + q0, 0, sizeof(T) * (q1 - q0));
        for (int64_t c = 0; c < P; ++c) {
          const int64_t r = b * P + c;
          const T* g = gp + r * C;
          const T* o = outp + r * C;
          const int32_t* am = argp + r * C;
          T* dcen = db + c * C2 + C;
          for (int64_t q = q0; q < q1; ++q) {
            const T dz = o[q] > T(0) ? g[q] : sl * g[q];
            dcen[q] = dz;
            const int32_t j = am[q];
            if (j < 0 || j >= P) bad_index(j, P);
            db[static_cast<int64_t>(j) * C2 + q] += dz;
          }
        }
      }
    });
  }
  return dac;
}

template <class T>
void register_typed(py::module_& m, const char* suffix) {
  using namespace pybind11::literals;
  const std::string s(suffix);
  m.def(("edge_gather_" + s).c_str(), &edge_gather<T>, "x"_a, "f"_a, "graph"_a, "workers"_a = -1,
        "E (B,P,k,9+2F) = [x_j-x_c, x_c, x_j, f_j, f_j-f_c] for j = graph[b,c,:]");
  m.def(("edge_gather_backward_" + s).c_str(), &edge_gather_backward<T>, "grad"_a, "graph"_a, "F"_a,
        "workers"_a = -1, "(dx (B,P,3), df (B,P,F)) from dE (B,P,k,9+2F)");
  m.def(("gather_max_" + s).c_str(), &gather_max<T>, "ac"_a, "graph"_a, "negative_slope"_a = 1.0,
        "workers"_a = -1, "with_argmax"_a = true,
        "(out, argmax): out (B,P,C) = leaky_relu(ac[...,C:] + max_s ac[graph[b,c,s], :C]), "
        "argmax (B,P,C) int32 point indices (shape (0,0,0) when with_argmax is false)");
  m.def(("gather_max_backward_" + s).c_str(), &gather_max_backward<T>, "grad"_a, "out"_a, "argmax"_a,
        "negative_slope"_a = 1.0, "workers"_a = -1, "d ac (B,P,2C) from d out (B,P,C)");
}

}  // namespace

void register_edge(py::module_& m) {
  register_typed<float>(m, "f32");
  register_typed<double>(m, "f64");
}

}  // namespace sne
