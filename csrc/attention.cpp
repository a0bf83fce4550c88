// Inference-only multi-head self-attention over whole patches (no mask, no
// dropout), reading the fused QKV projection in place.
//
//   attention(qkv (B, P, 3, H, D) float32, scale) -> out (B, P, H, D)
//   out[b, i, h] = sum_j softmax_j(scale * q_i . k_j) v_j
//
// Why: the model's heads are narrow (D = 16) and patches short (P ~ 256), where
// torch's CPU flash kernel spends most of its time in per-block overhead and
// the layout copies around it. Here a thread owns one (batch, head) pair: K is
// transposed into a cache-resident buffer once, four query rows share each K/V
// load, and exp is a vectorised polynomial (in base 2). An AVX2+FMA path is chosen at run
// time (the module itself is built for the baseline ISA); the portable path is
// plain C++ and is also what the tests compare against.
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <stdexcept>
#include <string>
#include <vector>

#include "common.h"
#include "parallel.h"

#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))
#define SNE_ATTN_X86 1
#include <immintrin.h>
#endif

namespace sne {
namespace {

using carray = py::array_t<float, py::array::c_style>;

struct Shape {
  int64_t B, P, H, D;
};

// Per-thread scratch: K^T (D x Pp), V (Pp x D), four score rows (4 x Pp).
struct Scratch {
  std::vector<float> kt, v, s;
  // Zero-filled: the padding columns/rows past P must read as 0 (load_kv writes the rest).
  void resize(int64_t D, int64_t Pp) {
    kt.assign(static_cast<size_t>(D * Pp), 0.f);
    v.assign(static_cast<size_t>(Pp * D), 0.f);
    s.assign(static_cast<size_t>(4 * Pp), 0.f);
  }
};

// Copies head h of batch b into the scratch: K^T and V, zero-padded to Pp columns/rows.
inline void load_kv(const float* qkv, const Shape& sh, int64_t b, int64_t h, int64_t Pp, Scratch& w) {
  const int64_t row = 3 * sh.H * sh.D;  // floats per point in qkv
  const float* base = qkv + b * sh.P * row;
  for (int64_t j = 0; j < sh.P; ++j) {
    const float* kj = base + j * row + (1 * sh.H + h) * sh.D;
    const float* vj = base + j * row + (2 * sh.H + h) * sh.D;
    for (int64_t d = 0; d < sh.D; ++d) w.kt[d * Pp + j] = kj[d];
    std::memcpy(&w.v[j * sh.D], vj, sizeof(float) * sh.D);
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
  for (int64_t i = 0; i < P; ++i) {
    const float* q = qkv + (b * P + i) * row + h * D;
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
#ifdef SNE_ATTN_X86

// 2^x for x <= 0: 2^round(x) * p(f), f = x - round(x) in [-1/2, 1/2], p a degree-5
// near-minimax fit (relative error < 2e-7); x < -125 -> 2^-125. Scores are kept in log2
// units (q is pre-scaled by log2 e), which saves the multiply of a natural exp.
__attribute__((target("avx2,fma"))) inline __m256 exp2_nonpos(__m256 x) {
  x = _mm256_max_ps(x, _mm256_set1_ps(-125.0f));  // keeps the result a normal float
  const __m256 n = _mm256_round_ps(x, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
  const __m256 f = _mm256_sub_ps(x, n);
  __m256 y = _mm256_set1_ps(1.3400432653725147e-3f);
  y = _mm256_fmadd_ps(y, f, _mm256_set1_ps(9.676037356257439e-3f));
  y = _mm256_fmadd_ps(y, f, _mm256_set1_ps(5.550327152013779e-2f));
  y = _mm256_fmadd_ps(y, f, _mm256_set1_ps(2.402210682630539e-1f));
  y = _mm256_fmadd_ps(y, f, _mm256_set1_ps(6.931471824645996e-1f));
  y = _mm256_fmadd_ps(y, f, _mm256_set1_ps(1.0000001192092896f));
  const __m256i e = _mm256_slli_epi32(_mm256_cvtps_epi32(n), 23);
  return _mm256_castsi256_ps(_mm256_add_epi32(_mm256_castps_si256(y), e));
}

__attribute__((target("avx2,fma"))) inline float hmax(__m256 v) {
  __m128 m = _mm_max_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
  m = _mm_max_ps(m, _mm_movehl_ps(m, m));
  m = _mm_max_ss(m, _mm_shuffle_ps(m, m, 1));
  return _mm_cvtss_f32(m);
}

__attribute__((target("avx2,fma"))) inline float hsum(__m256 v) {
  __m128 m = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
  m = _mm_add_ps(m, _mm_movehl_ps(m, m));
  m = _mm_add_ss(m, _mm_shuffle_ps(m, m, 1));
  return _mm_cvtss_f32(m);
}

// NV = D / 8 vectors per head row (D in {8, 16, 24, 32}).
template <int NV>
__attribute__((target("avx2,fma"))) void attend_avx2(const float* qkv, float* out, const Shape& sh, float scale,
                                                      int64_t b, int64_t h, Scratch& w) {
  constexpr int D = 8 * NV;
  const int64_t P = sh.P, Pp = (P + 7) / 8 * 8;
  const int64_t row = 3 * sh.H * D;
  load_kv(qkv, sh, b, h, Pp, w);
  const float* kt = w.kt.data();
  const float* vv = w.v.data();
  float* s = w.s.data();
  const __m256 neg_inf = _mm256_set1_ps(-std::numeric_limits<float>::infinity());
  const float scale2 = scale * 1.44269504088896341f;  // scores in log2 units
  for (int64_t i0 = 0; i0 < P; i0 += 4) {
    const int R = static_cast<int>(std::min<int64_t>(4, P - i0));
    float q[4][D];
    for (int r = 0; r < 4; ++r) {
      const float* src = qkv + (b * P + i0 + std::min(r, R - 1)) * row + h * D;
      for (int d = 0; d < D; ++d) q[r][d] = src[d] * scale2;
    }
    // Scores, four rows at a time; padded columns -> -inf.
    __m256 mx[4] = {neg_inf, neg_inf, neg_inf, neg_inf};
    for (int64_t j = 0; j < Pp; j += 8) {
      __m256 a0 = _mm256_setzero_ps(), a1 = a0, a2 = a0, a3 = a0;
      for (int d = 0; d < D; ++d) {
        const __m256 k = _mm256_loadu_ps(kt + d * Pp + j);
        a0 = _mm256_fmadd_ps(_mm256_set1_ps(q[0][d]), k, a0);
        a1 = _mm256_fmadd_ps(_mm256_set1_ps(q[1][d]), k, a1);
        a2 = _mm256_fmadd_ps(_mm256_set1_ps(q[2][d]), k, a2);
        a3 = _mm256_fmadd_ps(_mm256_set1_ps(q[3][d]), k, a3);
      }
      if (j + 8 > P) {
        alignas(32) int32_t lane[8];
        for (int t = 0; t < 8; ++t) lane[t] = (j + t < P) ? -1 : 0;
        const __m256 keep = _mm256_castsi256_ps(_mm256_load_si256(reinterpret_cast<const __m256i*>(lane)));
        a0 = _mm256_blendv_ps(neg_inf, a0, keep);
        a1 = _mm256_blendv_ps(neg_inf, a1, keep);
        a2 = _mm256_blendv_ps(neg_inf, a2, keep);
        a3 = _mm256_blendv_ps(neg_inf, a3, keep);
      }
      _mm256_storeu_ps(s + 0 * Pp + j, a0);
      _mm256_storeu_ps(s + 1 * Pp + j, a1);
      _mm256_storeu_ps(s + 2 * Pp + j, a2);
      _mm256_storeu_ps(s + 3 * Pp + j, a3);
      mx[0] = _mm256_max_ps(mx[0], a0);
      mx[1] = _mm256_max_ps(mx[1], a1);
      mx[2] = _mm256_max_ps(mx[2], a2);
      mx[3] = _mm256_max_ps(mx[3], a3);
    }
    // Softmax numerators in place, and their sums.
    float inv[4];
    for (int r = 0; r < 4; ++r) {
      const __m256 m = _mm256_set1_ps(hmax(mx[r]));
      __m256 sum = _mm256_setzero_ps();
      float* sr = s + r * Pp;
      for (int64_t j = 0; j < Pp; j += 8) {
        const __m256 p = exp2_nonpos(_mm256_sub_ps(_mm256_loadu_ps(sr + j), m));
        _mm256_storeu_ps(sr + j, p);
        sum = _mm256_add_ps(sum, p);
      }
      inv[r] = 1.0f / hsum(sum);
    }
    // Weighted values: 4 rows x NV vectors of accumulators share each V load.
    __m256 acc[4][NV];
    for (int r = 0; r < 4; ++r)
      for (int c = 0; c < NV; ++c) acc[r][c] = _mm256_setzero_ps();
    for (int64_t j = 0; j < P; ++j) {
      const float* vj = vv + j * D;
      const __m256 p0 = _mm256_set1_ps(s[0 * Pp + j]), p1 = _mm256_set1_ps(s[1 * Pp + j]);
      const __m256 p2 = _mm256_set1_ps(s[2 * Pp + j]), p3 = _mm256_set1_ps(s[3 * Pp + j]);
      for (int c = 0; c < NV; ++c) {
        const __m256 v = _mm256_loadu_ps(vj + 8 * c);
        acc[0][c] = _mm256_fmadd_ps(p0, v, acc[0][c]);
        acc[1][c] = _mm256_fmadd_ps(p1, v, acc[1][c]);
        acc[2][c] = _mm256_fmadd_ps(p2, v, acc[2][c]);
        acc[3][c] = _mm256_fmadd_ps(p3, v, acc[3][c]);
      }
    }
    for (int r = 0; r < R; ++r) {
      float* o = out + ((b * P + i0 + r) * sh.H + h) * D;
      const __m256 sc = _mm256_set1_ps(inv[r]);
      for (int c = 0; c < NV; ++c) _mm256_storeu_ps(o + 8 * c, _mm256_mul_ps(acc[r][c], sc));
    }
  }
}

bool cpu_has_avx2_fma() {
  static const bool ok = __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma");
  return ok;
}
#endif  // SNE_ATTN_X86

using Kernel = void (*)(const float*, float*, const Shape&, float, int64_t, int64_t, Scratch&);

Kernel pick_kernel(int64_t D, bool portable) {
#ifdef SNE_ATTN_X86
  if (!portable && cpu_has_avx2_fma()) {
    switch (D) {
      case 8: return &attend_avx2<1>;
      case 16: return &attend_avx2<2>;
      case 24: return &attend_avx2<3>;
      case 32: return &attend_avx2<4>;
      default: break;
    }
  }
#endif
  (void)D;
  (void)portable;
  return &attend_portable;
}

carray attention(carray qkv, double scale, int workers, bool portable) {
  if (qkv.ndim() != 5 || qkv.shape(2) != 3)
    throw std::invalid_argument("qkv: expected shape (B, P, 3, H, D)");
  const Shape sh{qkv.shape(0), qkv.shape(1), qkv.shape(3), qkv.shape(4)};
  if (sh.P < 1 || sh.H < 1 || sh.D < 1) throw std::invalid_argument("qkv: P, H and D must be >= 1");
  const int nw = resolve_workers(workers);
  carray out({sh.B, sh.P, sh.H, sh.D});
  const float* src = qkv.data();
  float* dst = out.mutable_data();
  const Kernel kernel = pick_kernel(sh.D, portable);
  const int64_t Pp = (sh.P + 7) / 8 * 8;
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

void register_attention(py::module_& m) {
  using namespace pybind11::literals;
  m.def("attention_f32", &attention, "qkv"_a, "scale"_a, "workers"_a = -1, "portable"_a = false,
        "out (B,P,H,D) = softmax(scale q k^T) v per (batch, head), from qkv (B,P,3,H,D) float32");
  m.def("attention_kernel", &attention_kernel_name, "D"_a, "portable"_a = false,
        "which attention kernel runs for head dim D: 'avx2' or 'portable'");
}

}  // namespace sne
