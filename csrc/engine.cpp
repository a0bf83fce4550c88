// Inference engine for SNEtransformer on the CPU: the whole forward of one patch on
// one thread, every intermediate in that thread's own buffers.
//
//   ModelEngine(dim, heads, hidden, layers, head) -- weights packed once
//   ModelEngine.forward(local (B, P, 3) float32, graph (B, P, k) int64, workers)
//       -> normals (B, P, 3) float32, unit length, in each patch's local frame
//
// Why: run op by op from Python, a batch of 16 patches streams ~20 MB of activations
// through memory per layer, pays ~100 Python-level op calls per forward, and two such
// processes side by side slowed each other down 1.5-2x although their matmuls alone
// did not (the VM's two cores share the L3 and the memory bus). Here one patch's
// working set (P x 192 floats for qkv plus a few P x 64 rows, ~0.4 MB at P = 256)
// stays in the core's L2, the matmuls run on a packed-weight AVX2 kernel with their
// bias, GELU or residual add in the epilogue, and the attention and gather-max kernels
// are the ones the op-by-op path uses (csrc/attention.cpp, csrc/edge.cpp).
//
// The math is the one of sne.nn.model.SNETransformer.forward (float32, different
// summation order: agreement with the torch path is tested to ~1e-5). AVX2 + FMA only;
// without them Python keeps the op-by-op path.
#include <pybind11/stl.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <stdexcept>
#include <string>
#include <vector>

#include "attention.h"
#include "common.h"
#include "edge.h"
#include "parallel.h"
#include "pointwise.h"
#include "simd.h"

namespace sne {
namespace {

using carray = py::array_t<float, py::array::c_style | py::array::forcecast>;
using garray = py::array_t<int64_t, py::array::c_style | py::array::forcecast>;

// W^T of a linear layer (out N, in K), packed in panels of 16 output columns:
// data[p][k][0..15] = W[16 p + 0..15][k], zero past N; the bias padded the same way.
struct Packed {
  int64_t N = 0, K = 0, panels = 0;
  std::vector<float> data, bias;
};

Packed pack_linear(const carray& w, const carray& b, int64_t N, int64_t K, const std::string& name) {
  if (w.ndim() != 2 || w.shape(0) != N || w.shape(1) != K)
    throw std::invalid_argument(name + ".weight: expected shape (" + std::to_string(N) + ", " + std::to_string(K) +
                                ")");
  if (b.ndim() != 1 || b.shape(0) != N)
    throw std::invalid_argument(name + ".bias: expected shape (" + std::to_string(N) + ",)");
  Packed p;
  p.N = N;
  p.K = K;
  p.panels = (N + 15) / 16;
  p.data.assign(static_cast<size_t>(p.panels * K * 16), 0.f);
  p.bias.assign(static_cast<size_t>(p.panels * 16), 0.f);
  const float* wp = w.data();
  for (int64_t n = 0; n < N; ++n) {
    for (int64_t k = 0; k < K; ++k) p.data[static_cast<size_t>(((n / 16) * K + k) * 16 + n % 16)] = wp[n * K + k];
    p.bias[static_cast<size_t>(n)] = b.data()[n];
  }
  return p;
}

struct Norm {
  std::vector<float> gamma, beta;
  float eps = 1e-5f;
};

Norm make_norm(const carray& g, const carray& b, double eps, int64_t C, const std::string& name) {
  if (g.ndim() != 1 || g.shape(0) != C || b.ndim() != 1 || b.shape(0) != C)
    throw std::invalid_argument(name + ": expected gamma and beta of shape (" + std::to_string(C) + ",)");
  if (!(eps >= 0.0)) throw std::invalid_argument(name + ": eps must be >= 0");
  return Norm{std::vector<float>(g.data(), g.data() + C), std::vector<float>(b.data(), b.data() + C),
              static_cast<float>(eps)};
}

struct Layer {
  int64_t in = 0;  // feature width entering the graph conv (3 for the first layer)
  Packed edge;     // (2C, 3 + in): [a | centre] of the decomposed edge linear
  float slope = 0.2f;
  Norm conv_norm, norm1, norm2;
  Packed qkv, proj, ffn1, ffn2;
};

enum class Epilogue { Store, Add, Gelu };  // C = AB + b, C += AB + b, C = gelu(AB + b)

#ifdef SNE_X86_SIMD
// c0 += a * b0, c1 += a * b1 for one row's A value a: one step of a tile row.
__attribute__((target("avx2,fma"), always_inline)) inline void fma_row(const float* a, __m256 b0, __m256 b1,
                                                                        __m256& c0, __m256& c1) {
  const __m256 av = _mm256_broadcast_ss(a);
  c0 = _mm256_fmadd_ps(av, b0, c0);
  c1 = _mm256_fmadd_ps(av, b1, c1);
}

// One R x 16 tile of C (R <= 6): 2R independent FMA chains over the whole K. The
// accumulators are named variables, not an array: GCC kept an __m256 array in registers
// but also stored it to the stack on every k step, at half the FMA rate.
template <int R, Epilogue E>
__attribute__((target("avx2,fma"))) inline void gemm_tile(const float* A, int64_t lda, const float* Bp, int64_t K,
                                                           const float* bias, float* C, int64_t ldc, int ncols) {
  static_assert(R >= 1 && R <= 6, "tiles of 1 to 6 rows");
  __m256 c00 = _mm256_setzero_ps(), c01 = c00, c10 = c00, c11 = c00, c20 = c00, c21 = c00, c30 = c00, c31 = c00,
         c40 = c00, c41 = c00, c50 = c00, c51 = c00;
  const float* a0 = A;
  const float* a1 = A + (R > 1 ? lda : 0);
  const float* a2 = A + (R > 2 ? 2 * lda : 0);
  const float* a3 = A + (R > 3 ? 3 * lda : 0);
  const float* a4 = A + (R > 4 ? 4 * lda : 0);
  const float* a5 = A + (R > 5 ? 5 * lda : 0);
  for (int64_t k = 0; k < K; ++k, Bp += 16) {
    const __m256 b0 = _mm256_loadu_ps(Bp);
    const __m256 b1 = _mm256_loadu_ps(Bp + 8);
    fma_row(a0 + k, b0, b1, c00, c01);
    if constexpr (R > 1) fma_row(a1 + k, b0, b1, c10, c11);
    if constexpr (R > 2) fma_row(a2 + k, b0, b1, c20, c21);
    if constexpr (R > 3) fma_row(a3 + k, b0, b1, c30, c31);
    if constexpr (R > 4) fma_row(a4 + k, b0, b1, c40, c41);
    if constexpr (R > 5) fma_row(a5 + k, b0, b1, c50, c51);
  }
  const __m256 acc[6][2] = {{c00, c01}, {c10, c11}, {c20, c21}, {c30, c31}, {c40, c41}, {c50, c51}};
  const __m256 bias0 = _mm256_loadu_ps(bias), bias1 = _mm256_loadu_ps(bias + 8);
  for (int r = 0; r < R; ++r) {
    __m256 v0 = _mm256_add_ps(acc[r][0], bias0), v1 = _mm256_add_ps(acc[r][1], bias1);
    if constexpr (E == Epilogue::Gelu) {
      v0 = simd::gelu8(v0);
      v1 = simd::gelu8(v1);
    }
    float* c = C + r * ldc;
    if (ncols == 16) {
      if constexpr (E == Epilogue::Add) {
        v0 = _mm256_add_ps(v0, _mm256_loadu_ps(c));
        v1 = _mm256_add_ps(v1, _mm256_loadu_ps(c + 8));
      }
      _mm256_storeu_ps(c, v0);
      _mm256_storeu_ps(c + 8, v1);
    } else {  // the last panel of an N that is not a multiple of 16
      alignas(32) float t[16];
      _mm256_store_ps(t, v0);
      _mm256_store_ps(t + 8, v1);
      for (int q = 0; q < ncols; ++q) c[q] = E == Epilogue::Add ? c[q] + t[q] : t[q];
    }
  }
}

// C (M x N, row stride ldc) = epilogue(A (M x K, row stride lda) W^T + b). Panel-outer:
// a 16-column panel of W (K x 16 floats) stays in L1 while all M rows stream past it.
template <Epilogue E>
__attribute__((target("avx2,fma"))) void gemm(const float* A, int64_t lda, int64_t M, const Packed& W, float* C,
                                               int64_t ldc) {
  for (int64_t p = 0; p < W.panels; ++p) {
    const float* Bp = W.data.data() + p * W.K * 16;
    const float* bias = W.bias.data() + p * 16;
    const int ncols = static_cast<int>(std::min<int64_t>(16, W.N - 16 * p));
    float* Cp = C + 16 * p;
    int64_t m = 0;
    for (; m + 6 <= M; m += 6) gemm_tile<6, E>(A + m * lda, lda, Bp, W.K, bias, Cp + m * ldc, ldc, ncols);
    switch (M - m) {
      case 5: gemm_tile<5, E>(A + m * lda, lda, Bp, W.K, bias, Cp + m * ldc, ldc, ncols); break;
      case 4: gemm_tile<4, E>(A + m * lda, lda, Bp, W.K, bias, Cp + m * ldc, ldc, ncols); break;
      case 3: gemm_tile<3, E>(A + m * lda, lda, Bp, W.K, bias, Cp + m * ldc, ldc, ncols); break;
      case 2: gemm_tile<2, E>(A + m * lda, lda, Bp, W.K, bias, Cp + m * ldc, ldc, ncols); break;
      case 1: gemm_tile<1, E>(A + m * lda, lda, Bp, W.K, bias, Cp + m * ldc, ldc, ncols); break;
      default: break;
    }
  }
}
#endif  // SNE_X86_SIMD

// One thread's buffers, reused across patches and calls.
struct Work {
  std::vector<float> f, x, wide, a, u;
  void reserve(int64_t P, int64_t C, int64_t hidden) {
    const auto n = [&](int64_t w) { return static_cast<size_t>(P * w); };
    if (f.size() < n(C)) {
      f.resize(n(C));
      a.resize(n(C));
    }
    if (x.size() < n(C + 3)) x.resize(n(C + 3));
    if (wide.size() < n(3 * C)) wide.resize(n(3 * C));
    if (u.size() < n(std::max(hidden, C))) u.resize(n(std::max(hidden, C)));
  }
};

class ModelEngine {
 public:
  ModelEngine(int64_t dim, int64_t heads, int64_t hidden, const py::list& layers, const py::dict& head)
      : C_(dim), H_(heads), hidden_(hidden) {
    if (C_ < 8 || C_ % 8) throw std::invalid_argument("dim must be a positive multiple of 8, got " + std::to_string(C_));
    if (H_ < 1 || C_ % H_) throw std::invalid_argument("heads must divide dim");
    if (hidden_ < 1) throw std::invalid_argument("hidden must be >= 1");
    D_ = C_ / H_;
    if (!supported(C_, H_, hidden_))
      throw std::invalid_argument("ModelEngine needs an AVX2+FMA CPU and a head dim of 8, 16, 24 or 32");
    if (layers.empty()) throw std::invalid_argument("layers: expected at least one layer");
    for (size_t i = 0; i < layers.size(); ++i) {
      const py::dict d = layers[i].cast<py::dict>();
      const std::string n = "layers[" + std::to_string(i) + "]";
      const auto arr = [&](const char* key) { return d[key].cast<carray>(); };
      Layer L;
      L.in = i == 0 ? 3 : C_;
      L.edge = pack_linear(arr("edge_weight"), arr("edge_bias"), 2 * C_, 3 + L.in, n + ".edge");
      L.slope = d["slope"].cast<float>();
      if (!(L.slope >= 0.f)) throw std::invalid_argument(n + ".slope must be >= 0 (the max needs a monotone act)");
      L.conv_norm = make_norm(arr("conv_norm_weight"), arr("conv_norm_bias"), d["conv_norm_eps"].cast<double>(), C_,
                              n + ".conv_norm");
      L.norm1 = make_norm(arr("norm1_weight"), arr("norm1_bias"), d["norm1_eps"].cast<double>(), C_, n + ".norm1");
      L.norm2 = make_norm(arr("norm2_weight"), arr("norm2_bias"), d["norm2_eps"].cast<double>(), C_, n + ".norm2");
      L.qkv = pack_linear(arr("qkv_weight"), arr("qkv_bias"), 3 * C_, C_, n + ".qkv");
      L.proj = pack_linear(arr("proj_weight"), arr("proj_bias"), C_, C_, n + ".proj");
      L.ffn1 = pack_linear(arr("ffn1_weight"), arr("ffn1_bias"), hidden_, C_, n + ".ffn1");
      L.ffn2 = pack_linear(arr("ffn2_weight"), arr("ffn2_bias"), C_, hidden_, n + ".ffn2");
      layers_.push_back(std::move(L));
    }
    head1_ = pack_linear(head["head1_weight"].cast<carray>(), head["head1_bias"].cast<carray>(), C_, C_, "head1");
    head2_ = pack_linear(head["head2_weight"].cast<carray>(), head["head2_bias"].cast<carray>(), 3, C_, "head2");
  }

  static bool supported(int64_t dim, int64_t heads, int64_t hidden) {
#ifdef SNE_X86_SIMD
    return simd::cpu_has_avx2_fma() && dim >= 8 && dim % 8 == 0 && heads >= 1 && dim % heads == 0 && hidden >= 1 &&
           attention_patch_supported(dim / heads);
#else
    (void)dim;
    (void)heads;
    (void)hidden;
    return false;
#endif
  }

  carray forward(const carray& local, const garray& graph, int workers) const {
    require_shape(local, "local", {-1, -1, 3});
    const int64_t B = local.shape(0), P = local.shape(1);
    require_shape(graph, "graph", {B, P, -1});
    const int64_t K = graph.shape(2);
    if (P > 0 && K < 1) throw std::invalid_argument("graph: k must be >= 1");
    const float* lp = local.data();
    const int64_t* gp = graph.data();
    for (int64_t i = 0; i < B * P * K; ++i)
      if (gp[i] < 0 || gp[i] >= P)
        throw std::invalid_argument("graph indices must lie in [0, P) = [0, " + std::to_string(P) + "), got " +
                                    std::to_string(gp[i]));
    for (int64_t i = 0; i < B * P * 3; ++i)
      if (!std::isfinite(lp[i])) throw std::invalid_argument("local contains NaN or inf");
    const int nw = resolve_workers(workers);
    carray out({B, P, static_cast<int64_t>(3)});
    float* op = out.mutable_data();
    {
      py::gil_scoped_release release;
      parallel_for(static_cast<size_t>(B), nw, 1, [&](size_t lo, size_t hi) {
        thread_local Work w;
        w.reserve(P, C_, hidden_);
        for (size_t b = lo; b < hi; ++b)
          patch(lp + b * P * 3, gp + b * P * K, P, K, op + b * P * 3, w);
      });
    }
    return out;
  }

  int64_t dim() const { return C_; }
  int64_t heads() const { return H_; }
  int64_t hidden() const { return hidden_; }
  size_t layers() const { return layers_.size(); }

 private:
  // The forward of one patch: local (P, 3), graph (P, K) -> out (P, 3).
  void patch(const float* local, const int64_t* graph, int64_t P, int64_t K, float* out, Work& w) const {
#ifdef SNE_X86_SIMD
    const int64_t C = C_;
    float* f = w.f.data();        // (P, C) the residual stream
    float* x = w.x.data();        // (P, C + 3): the edge linear's input, then norm outputs
    float* wide = w.wide.data();  // (P, 3C): [a | centre] of the edge linear, then qkv
    float* a = w.a.data();        // (P, C): graph conv output, then attention output
    float* u = w.u.data();        // (P, hidden): FFN hidden rows
    const float scale = 1.0f / std::sqrt(static_cast<float>(D_));
    for (size_t l = 0; l < layers_.size(); ++l) {
      const Layer& L = layers_[l];
      // Graph conv: [x | f] W2^T + b2 gives a (per neighbour) and centre, then the max.
      const int64_t ka = 3 + L.in;
      for (int64_t i = 0; i < P; ++i) {
        std::memcpy(x + i * ka, local + i * 3, 3 * sizeof(float));
        std::memcpy(x + i * ka + 3, l == 0 ? local + i * 3 : f + i * C, L.in * sizeof(float));
      }
      gemm<Epilogue::Store>(x, ka, P, L.edge, wide, 2 * C);
      for (int64_t i = 0; i < P; ++i)
        gather_max_row_avx2(a + i * C, wide, graph + i * K, K, 2 * C, C, wide + i * 2 * C + C, L.slope);
      // f = norm(conv) for the first layer, f += norm(conv) after it.
      for (int64_t i = 0; i < P; ++i)
        layer_norm_row_avx2(a + i * C, f + i * C, L.conv_norm.gamma.data(), L.conv_norm.beta.data(), C,
                            L.conv_norm.eps, l > 0);
      // Transformer layer (pre-norm).
      for (int64_t i = 0; i < P; ++i)
        layer_norm_row_avx2(f + i * C, x + i * C, L.norm1.gamma.data(), L.norm1.beta.data(), C, L.norm1.eps, false);
      gemm<Epilogue::Store>(x, C, P, L.qkv, wide, 3 * C);
      attention_patch(wide, a, P, H_, D_, nullptr, scale);
      gemm<Epilogue::Add>(a, C, P, L.proj, f, C);
      for (int64_t i = 0; i < P; ++i)
        layer_norm_row_avx2(f + i * C, x + i * C, L.norm2.gamma.data(), L.norm2.beta.data(), C, L.norm2.eps, false);
      gemm<Epilogue::Gelu>(x, C, P, L.ffn1, u, hidden_);
      gemm<Epilogue::Add>(u, hidden_, P, L.ffn2, f, C);
    }
    gemm<Epilogue::Gelu>(f, C, P, head1_, u, C);
    gemm<Epilogue::Store>(u, C, P, head2_, out, 3);
    for (int64_t i = 0; i < P; ++i) {  // F.normalize(eps=1e-8)
      float* o = out + i * 3;
      const float n = std::max(std::sqrt(o[0] * o[0] + o[1] * o[1] + o[2] * o[2]), 1e-8f);
      o[0] /= n;
      o[1] /= n;
      o[2] /= n;
    }
#else
    (void)local, (void)graph, (void)P, (void)K, (void)out, (void)w;
#endif
  }

  int64_t C_, H_, D_ = 0, hidden_;
  std::vector<Layer> layers_;
  Packed head1_, head2_;
};

}  // namespace

void register_engine(py::module_& m) {
  using namespace pybind11::literals;
  py::class_<ModelEngine>(m, "ModelEngine",
                          "SNEtransformer inference on the CPU, one patch per thread at a time (AVX2+FMA); "
                          "weights packed at construction (see sne.nn.engine)")
      .def(py::init<int64_t, int64_t, int64_t, const py::list&, const py::dict&>(), "dim"_a, "heads"_a, "hidden"_a,
           "layers"_a, "head"_a)
      .def("forward", &ModelEngine::forward, "local"_a, "graph"_a, "workers"_a = -1,
           "normals (B,P,3) float32 from local (B,P,3) float32 and graph (B,P,k) int64 in-patch kNN indices")
      .def_property_readonly("dim", &ModelEngine::dim)
      .def_property_readonly("heads", &ModelEngine::heads)
      .def_property_readonly("hidden", &ModelEngine::hidden)
      .def_property_readonly("layers", &ModelEngine::layers)
      .def_static("supported", &ModelEngine::supported, "dim"_a, "heads"_a, "hidden"_a,
                  "True when this CPU and these sizes can run the engine");
}

}  // namespace sne
