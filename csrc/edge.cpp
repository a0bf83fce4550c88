// Edge-feature kernels for the enhanced graph convolution (EdgeConv), with
// their backward passes. Policy (validation, dtype conversion, autograd) lives
// in sne/edgeconv.py; these kernels assume C-contiguous arrays of one float
// type and only re-check what keeps the C++ memory-safe (shapes, index range).
//
//   edge_gather:        (x, f, graph) -> E (B, P, k, 9 + 2F)
//                       E[b,c,s] = [x_j - x_c, x_c, x_j, f_j, f_j - f_c], j = graph[b,c,s]
//   edge_gather_backward: dE -> (dx, df)  (scatter-add; threads own whole batches)
//   gather_max:         (a, centre, graph) -> out (B, P, C), argmax (B, P, C) int32
//                       out[b,c,:] = centre[b,c,:] + max_s a[b, graph[b,c,s], :]
//   gather_max_backward: (dout, argmax) -> da  (scatter to the arg-max; threads own
//                       (batch, channel-block) pairs so no two threads write one element)
#include <cstdint>
#include <cstring>
#include <limits>
#include <stdexcept>
#include <string>

#include "common.h"
#include "parallel.h"

namespace sne {
namespace {

template <class T>
using carray = py::array_t<T, py::array::c_style>;
using garray = py::array_t<int64_t, py::array::c_style>;
using aarray = py::array_t<int32_t, py::array::c_style>;

[[noreturn]] void bad_index(int64_t j, int64_t P) {
  throw std::invalid_argument("graph: neighbour index " + std::to_string(j) + " out of range [0, " +
                              std::to_string(P) + ")");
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
// Variant 2: decomposed first layer, out = centre + max over neighbours of a.

template <class T>
py::tuple gather_max(carray<T> a, carray<T> centre, garray graph, int workers) {
  require_shape(a, "a", {-1, -1, -1});
  const int64_t B = a.shape(0), P = a.shape(1), C = a.shape(2);
  require_shape(centre, "centre", {B, P, C});
  require_shape(graph, "graph", {B, P, -1});
  const int64_t K = graph.shape(2);
  if (K < 1) throw std::invalid_argument("graph: k must be >= 1");
  if (P > std::numeric_limits<int32_t>::max()) throw std::invalid_argument("gather_max: P too large");
  const int nw = resolve_workers(workers);
  carray<T> out({B, P, C});
  aarray arg({B, P, C});
  const T* ap = a.data();
  const T* cp = centre.data();
  const int64_t* gp = graph.data();
  T* op = out.mutable_data();
  int32_t* argp = arg.mutable_data();
  {
    py::gil_scoped_release release;
    parallel_for(static_cast<size_t>(B * P), nw, 64, [&](size_t lo, size_t hi) {
      for (size_t r = lo; r < hi; ++r) {
        const int64_t b = static_cast<int64_t>(r) / P;
        const int64_t* g = gp + r * K;
        T* o = op + r * C;
        int32_t* am = argp + r * C;
        const T* cen = cp + r * C;
        const int64_t j0 = checked(g[0], P);
        const T* src = ap + (b * P + j0) * C;
        const int32_t j0i = static_cast<int32_t>(j0);
        for (int64_t q = 0; q < C; ++q) {
          o[q] = src[q];
          am[q] = j0i;
        }
        for (int64_t s = 1; s < K; ++s) {
          const int64_t j = checked(g[s], P);
          const int32_t ji = static_cast<int32_t>(j);
          src = ap + (b * P + j) * C;
          for (int64_t q = 0; q < C; ++q) {
            const T v = src[q];
            const bool gt = v > o[q];
            o[q] = gt ? v : o[q];
            am[q] = gt ? ji : am[q];
          }
        }
        for (int64_t q = 0; q < C; ++q) o[q] += cen[q];
      }
    });
  }
  return py::make_tuple(out, arg);
}

template <class T>
carray<T> gather_max_backward(carray<T> dout, aarray arg, int workers) {
  require_shape(dout, "grad", {-1, -1, -1});
  const int64_t B = dout.shape(0), P = dout.shape(1), C = dout.shape(2);
  require_shape(arg, "argmax", {B, P, C});
  const int nw = resolve_workers(workers);
  carray<T> da({B, P, C});
  const T* gp = dout.data();
  const int32_t* argp = arg.data();
  T* dap = da.mutable_data();
  {
    py::gil_scoped_release release;
    std::memset(dap, 0, sizeof(T) * B * P * C);
    // A task is one (batch, channel block): every write of a task lands in its
    // own batch and channels, so tasks never race.
    int64_t nblk = 1;
    if (B < nw) nblk = std::min<int64_t>((nw + B - 1) / B, std::max<int64_t>(1, C / 16));
    const int64_t blk = (C + nblk - 1) / nblk;
    parallel_for(static_cast<size_t>(B * nblk), nw, 1, [&](size_t lo, size_t hi) {
      for (size_t t = lo; t < hi; ++t) {
        const int64_t b = static_cast<int64_t>(t) / nblk;
        const int64_t q0 = (static_cast<int64_t>(t) % nblk) * blk;
        const int64_t q1 = std::min(C, q0 + blk);
        T* dab = dap + b * P * C;
        for (int64_t c = 0; c < P; ++c) {
          const int64_t r = b * P + c;
          const T* g = gp + r * C;
          const int32_t* am = argp + r * C;
          for (int64_t q = q0; q < q1; ++q) {
            const int32_t j = am[q];
            if (j < 0 || j >= P) bad_index(j, P);
            dab[static_cast<int64_t>(j) * C + q] += g[q];
          }
        }
      }
    });
  }
  return da;
}

template <class T>
void register_typed(py::module_& m, const char* suffix) {
  using namespace pybind11::literals;
  const std::string s(suffix);
  m.def(("edge_gather_" + s).c_str(), &edge_gather<T>, "x"_a, "f"_a, "graph"_a, "workers"_a = -1,
        "E (B,P,k,9+2F) = [x_j-x_c, x_c, x_j, f_j, f_j-f_c] for j = graph[b,c,:]");
  m.def(("edge_gather_backward_" + s).c_str(), &edge_gather_backward<T>, "grad"_a, "graph"_a, "F"_a,
        "workers"_a = -1, "(dx (B,P,3), df (B,P,F)) from dE (B,P,k,9+2F)");
  m.def(("gather_max_" + s).c_str(), &gather_max<T>, "a"_a, "centre"_a, "graph"_a, "workers"_a = -1,
        "(out, argmax) with out (B,P,C) = centre + max_s a[graph[b,c,s]], argmax int32 point indices");
  m.def(("gather_max_backward_" + s).c_str(), &gather_max_backward<T>, "grad"_a, "argmax"_a,
        "workers"_a = -1, "da (B,P,C): grad scattered to the arg-max points");
}

}  // namespace

void register_edge(py::module_& m) {
  register_typed<float>(m, "f32");
  register_typed<double>(m, "f64");
}

}  // namespace sne
