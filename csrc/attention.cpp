// Inference-only multi-head self-attention over whole patches (no mask, no
// dropout), reading the fused QKV projection in place.
//
//   attention(qkv (B, P, 3, H, D) float32, scale) -> out (B, P, H, D)
//   out[b, i, h] = sum_j softmax_j(scale * q_i . k_j) v_j
//
// Why: the model's heads are narrow (D = 16) and patches short (P ~ 256), where
// torch's CPU flash kernel spends most of its time in per-block overhead and
// the layout copies around it. Here a thread owns one (batch, head) pair: K is
// transposed into a cache-resident buffer once, a block of query rows shares each K/V
// load, and exp is a vectorised polynomial (in base 2). An AVX2+FMA path is chosen at run
// time (the module itself is built for the baseline ISA); the portable path is
// plain C++ and is also what the tests compare against.
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <optional>
#include <stdexcept>
#include <string>
#include <vector>

#include <pybind11/stl.h>

#include "attention.h"
#include "common.h"
#include "parallel.h"

#include "simd.h"

namespace sne {
namespace {

using carray = py::array_t<float, py::array::c_style>;

constexpr int64_t kMaxRows = 6;  // query rows per block of the AVX2 kernel

struct Shape {
  int64_t B, P, H, D;
  const float* bias;  // (3, H, D) added to q, k, v as they are read, or nullptr
};

// Bias of part t (0 = q, 1 = k, 2 = v) for head h, or nullptr.
inline const float* part_bias(const Shape& sh, int t, int64_t h) {
  return sh.bias ? sh.bias + (t * sh.H + h) * sh.D : nullptr;
}

// Per-thread scratch: K^T (D x Pp), V (Pp x D), up to kMaxRows score rows (kMaxRows x Pp).
struct Scratch {
  std::vector<float> kt, v, s;
  // Zero-filled: the padding columns/rows past P must read as 0 (load_kv writes the rest).
  void resize(int64_t D, int64_t Pp) {
    kt.assign(static_cast<size_t>(D * Pp), 0.f);
    v.assign(static_cast<size_t>(Pp * D), 0.f);
    s.assign(static_cast<size_t>(kMaxRows * Pp), 0.f);
  }
};

// Copies head h of batch b into the scratch: K^T and V, zero-padded to Pp columns/rows.
inline void load_kv(const float* qkv, const Shape& sh, int64_t b, int64_t h, int64_t Pp, Scratch& w) {
  const int64_t row = 3 * sh.H * sh.D;  // floats per point in qkv
  const float* base = qkv + b * sh.P * row;
  const float* bk = part_bias(sh, 1, h);
  const float* bv = part_bias(sh, 2, h);
  for (int64_t j = 0; j < sh.P; ++j) {
    const float* kj = base + j * row + (1 * sh.H + h) * sh.D;
    const float* vj = base + j * row + (2 * sh.H + h) * sh.D;
    float* vd = &w.v[j * sh.D];
    if (bk) {
      for (int64_t d = 0; d < sh.D; ++d) w.kt[d * Pp + j] = kj[d] + bk[d];
      for (int64_t d = 0; d < sh.D; ++d) vd[d] = vj[d] + bv[d];
    } else {
      for (int64_t d = 0; d < sh.D; ++d) w.kt[d * Pp + j] = kj[d];
      std::memcpy(vd, vj, sizeof(float) * sh.D);
    }
  }
}

// ---------------------------------------------------------------- portable path

void attend_portable(const float* qkv, float* out, const Shape& sh, float scale, int64_t b, int64_t h,
                     Scratch& w) {
  const int64_t P = sh.P, D = sh.D, Pp = P;
  const int64_t row = 3 * sh.H * D;
  load_kv(qkv, sh, b, h, Pp, w);
  float* s = w.s.data();
  std::vector<double> acc(static_cast<size_t>(D));
  const float* bq = part_bias(sh, 0, h);
  std::vector<float> q(static_cast<size_t>(D));
  for (int64_t i = 0; i < P; ++i) {
    const float* src = qkv + (b * P + i) * row + h * D;
    for (int64_t d = 0; d < D; ++d) q[d] = bq ? src[d] + bq[d] : src[d];
    float m = -std::numeric_limits<float>::infinity();
    for (int64_t j = 0; j < P; ++j) {
      float z = 0.f;
      for (int64_t d = 0; d < D; ++d) z += q[d] * w.kt[d * Pp + j];
      s[j] = z * scale;
      m = std::max(m, s[j]);
    }
    double sum = 0.0;
    std::fill(acc.begin(), acc.end(), 0.0);
    for (int64_t j = 0; j < P; ++j) {
      const double p = std::exp(static_cast<double>(s[j] - m));
      sum += p;
      const float* vj = &w.v[j * D];
      for (int64_t d = 0; d < D; ++d) acc[d] += p * vj[d];
    }
    float* o = out + ((b * P + i) * sh.H + h) * D;
    for (int64_t d = 0; d < D; ++d) o[d] = static_cast<float>(acc[d] / sum);
  }
}

// ---------------------------------------------------------------- AVX2 + FMA path
#ifdef SNE_X86_SIMD

// NV = D / 8 vectors per head row (D in {8, 16, 24, 32}); R query rows per block.
// Scores come 16 keys at a time, so the score loop keeps 2R independent FMA chains
// (an FMA has a latency of 4 cycles on two pipes: fewer than 8 chains leave the pipes
// idle; the earlier 4-row x 8-key block ran at about half the FMA rate).
template <int NV, int R>
__attribute__((target("avx2,fma"))) void attend_avx2(const float* qkv, float* out, const Shape& sh, float scale,
                                                      int64_t b, int64_t h, Scratch& w) {
  static_assert(R <= kMaxRows, "the scratch holds kMaxRows score rows");
  constexpr int D = 8 * NV;
  const int64_t P = sh.P, Pp = (P + 15) / 16 * 16;
  const int64_t row = 3 * sh.H * D;
  load_kv(qkv, sh, b, h, Pp, w);
  const float* kt = w.kt.data();
  const float* vv = w.v.data();
  float* s = w.s.data();
  const __m256 neg_inf = _mm256_set1_ps(-std::numeric_limits<float>::infinity());
  // Scores in log2 units (q pre-scaled by log2 e) save exp2's multiply.
  const float scale2 = scale * 1.44269504088896341f;
  const float* bq = part_bias(sh, 0, h);
  for (int64_t i0 = 0; i0 < P; i0 += R) {
    const int rows = static_cast<int>(std::min<int64_t>(R, P - i0));
    alignas(32) float q[R][D];
    for (int r = 0; r < R; ++r) {  // a short last block repeats its last row
      const float* src = qkv + (b * P + i0 + std::min(r, rows - 1)) * row + h * D;
      for (int d = 0; d < D; ++d) q[r][d] = (bq ? src[d] + bq[d] : src[d]) * scale2;
    }
    // Scores, R rows x 16 keys at a time; padded columns -> -inf.
    __m256 mx[R];
    for (int r = 0; r < R; ++r) mx[r] = neg_inf;
    for (int64_t j = 0; j < Pp; j += 16) {
      __m256 a[R][2];
      for (int r = 0; r < R; ++r) a[r][0] = a[r][1] = _mm256_setzero_ps();
      for (int d = 0; d < D; ++d) {
        const __m256 k0 = _mm256_loadu_ps(kt + d * Pp + j);
        const __m256 k1 = _mm256_loadu_ps(kt + d * Pp + j + 8);
        for (int r = 0; r < R; ++r) {
          const __m256 qb = _mm256_broadcast_ss(&q[r][d]);
          a[r][0] = _mm256_fmadd_ps(qb, k0, a[r][0]);
          a[r][1] = _mm256_fmadd_ps(qb, k1, a[r][1]);
        }
      }
      if (j + 16 > P) {
        alignas(32) int32_t lane[16];
        for (int t = 0; t < 16; ++t) lane[t] = (j + t < P) ? -1 : 0;
        const __m256 keep0 = _mm256_castsi256_ps(_mm256_load_si256(reinterpret_cast<const __m256i*>(lane)));
        const __m256 keep1 = _mm256_castsi256_ps(_mm256_load_si256(reinterpret_cast<const __m256i*>(lane + 8)));
        for (int r = 0; r < R; ++r) {
          a[r][0] = _mm256_blendv_ps(neg_inf, a[r][0], keep0);
          a[r][1] = _mm256_blendv_ps(neg_inf, a[r][1], keep1);
        }
      }
      for (int r = 0; r < R; ++r) {
        _mm256_storeu_ps(s + r * Pp + j, a[r][0]);
        _mm256_storeu_ps(s + r * Pp + j + 8, a[r][1]);
        mx[r] = _mm256_max_ps(mx[r], _mm256_max_ps(a[r][0], a[r][1]));
      }
    }
    // Softmax numerators in place, and their sums.
    float inv[R];
    for (int r = 0; r < R; ++r) {
      const __m256 m = _mm256_set1_ps(simd::hmax(mx[r]));
      __m256 sum0 = _mm256_setzero_ps(), sum1 = sum0;
      float* sr = s + r * Pp;
      for (int64_t j = 0; j < Pp; j += 16) {
        const __m256 p0 = simd::exp2_nonpos(_mm256_sub_ps(_mm256_loadu_ps(sr + j), m));
        const __m256 p1 = simd::exp2_nonpos(_mm256_sub_ps(_mm256_loadu_ps(sr + j + 8), m));
        _mm256_storeu_ps(sr + j, p0);
        _mm256_storeu_ps(sr + j + 8, p1);
        sum0 = _mm256_add_ps(sum0, p0);
        sum1 = _mm256_add_ps(sum1, p1);
      }
      inv[r] = 1.0f / simd::hsum(_mm256_add_ps(sum0, sum1));
    }
    // Weighted values: R rows x NV vectors of accumulators share each V load.
    __m256 acc[R][NV];
    for (int r = 0; r < R; ++r)
      for (int c = 0; c < NV; ++c) acc[r][c] = _mm256_setzero_ps();
    for (int64_t j = 0; j < P; ++j) {
      const float* vj = vv + j * D;
      __m256 v[NV];
      for (int c = 0; c < NV; ++c) v[c] = _mm256_loadu_ps(vj + 8 * c);
      for (int r = 0; r < R; ++r) {
        const __m256 p = _mm256_broadcast_ss(s + r * Pp + j);
        for (int c = 0; c < NV; ++c) acc[r][c] = _mm256_fmadd_ps(p, v[c], acc[r][c]);
      }
    }
    for (int r = 0; r < rows; ++r) {
      float* o = out + ((b * P + i0 + r) * sh.H + h) * D;
      const __m256 sc = _mm256_set1_ps(inv[r]);
      for (int c = 0; c < NV; ++c) _mm256_storeu_ps(o + 8 * c, _mm256_mul_ps(acc[r][c], sc));
    }
  }
}

#endif  // SNE_X86_SIMD

using Kernel = void (*)(const float*, float*, const Shape&, float, int64_t, int64_t, Scratch&);

Kernel pick_kernel(int64_t D, bool portable) {
#ifdef SNE_X86_SIMD
  if (!portable && simd::cpu_has_avx2_fma()) {
    switch (D) {
      // R: as many rows as 16 ymm registers hold (2R score + R*NV value accumulators).
      case 8: return &attend_avx2<1, 6>;
      case 16: return &attend_avx2<2, 6>;
      case 24: return &attend_avx2<3, 4>;
      case 32: return &attend_avx2<4, 3>;
      default: break;
    }
  }
#endif
  (void)D;
  (void)portable;
  return &attend_portable;
}

carray attention(carray qkv, double scale, int workers, bool portable, std::optional<carray> bias) {
  if (qkv.ndim() != 5 || qkv.shape(2) != 3)
    throw std::invalid_argument("qkv: expected shape (B, P, 3, H, D)");
  const int64_t parts = 3 * qkv.shape(3) * qkv.shape(4);
  if (bias && (bias->ndim() != 1 || bias->shape(0) != parts))
    throw std::invalid_argument("bias: expected shape (" + std::to_string(parts) + ",) = (3 * H * D,)");
  const Shape sh{qkv.shape(0), qkv.shape(1), qkv.shape(3), qkv.shape(4), bias ? bias->data() : nullptr};
  if (sh.P < 1 || sh.H < 1 || sh.D < 1) throw std::invalid_argument("qkv: P, H and D must be >= 1");
  const int nw = resolve_workers(workers);
  carray out({sh.B, sh.P, sh.H, sh.D});
  const float* src = qkv.data();
  float* dst = out.mutable_data();
  const Kernel kernel = pick_kernel(sh.D, portable);
  const int64_t Pp = (sh.P + 15) / 16 * 16;
  const float sc = static_cast<float>(scale);
  {
    py::gil_scoped_release release;
    parallel_for(static_cast<size_t>(sh.B * sh.H), nw, 1, [&](size_t lo, size_t hi) {
      // One scratch per thread, reused across (batch, head) tasks and calls.
      thread_local Scratch w;
      w.resize(sh.D, Pp);
      for (size_t t = lo; t < hi; ++t)
        kernel(src, dst, sh, sc, static_cast<int64_t>(t) / sh.H, static_cast<int64_t>(t) % sh.H, w);
    });
  }
  return out;
}

std::string attention_kernel_name(int64_t D, bool portable) {
  return pick_kernel(D, portable) == &attend_portable ? "portable" : "avx2";
}

}  // namespace

bool attention_patch_supported(int64_t D) { return pick_kernel(D, false) != &attend_portable; }

void attention_patch(const float* qkv, float* out, int64_t P, int64_t H, int64_t D, const float* bias,
                     float scale) {
  const Shape sh{1, P, H, D, bias};
  const Kernel kernel = pick_kernel(D, false);
  const int64_t Pp = (P + 15) / 16 * 16;
  thread_local Scratch w;
  thread_local int64_t shape_d = -1, shape_p = -1;
  if (shape_d != D || shape_p != P) {  // same shape: the zero padding past P is still zero
    w.resize(D, Pp);
    shape_d = D;
    shape_p = P;
  }
  for (int64_t h = 0; h < H; ++h) kernel(qkv, out, sh, scale, 0, h, w);
}

void register_attention(py::module_& m) {
  using namespace pybind11::literals;
  m.def("attention_f32", &attention, "qkv"_a, "scale"_a, "workers"_a = -1, "portable"_a = false,
        "bias"_a = py::none(),
        "out (B,P,H,D) = softmax(scale q k^T) v per (batch, head), from qkv (B,P,3,H,D) float32; "
        "bias (3*H*D,), if given, is added to q, k and v as they are read");
  m.def("attention_kernel", &attention_kernel_name, "D"_a, "portable"_a = false,
        "which attention kernel runs for head dim D: 'avx2' or 'portable'");
}

}  // namespace sne
