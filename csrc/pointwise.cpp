// Row-wise and element-wise ops of the model's inference path, each one pass over
// memory where torch needs two or three:
//
//   layer_norm(x (R, C), gamma, beta, eps, bias=None, carry=None) -> y (R, C)
//       y = LayerNorm(x + bias) * gamma + beta, and with either vector given, x is
//       updated in place to x + bias + carry. bias is the pending bias of the linear
//       that produced x (so that linear needs no broadcast copy of it); carry is one
//       that belongs to the residual stream x but not to this norm's input (the next
//       residual branch's output bias, so that branch can accumulate into x in place).
//   bias_gelu_(x (R, C), bias=None)        x = gelu(x + bias), in place (exact, erf form)
//
// Why: at the model's width (C = 64-128) torch's LayerNorm and GELU kernels cost
// 1.5-3.5 ns per element and addmm's bias broadcast is one more pass; together they
// were about a quarter of the model's time on the CPU. float32 only (inference);
// an AVX2+FMA path is chosen at run time, the portable path is plain C++.
#include <pybind11/stl.h>

#include <cmath>
#include <cstdint>
#include <optional>
#include <stdexcept>
#include <string>

#include "common.h"
#include "parallel.h"
#include "pointwise.h"
#include "simd.h"

namespace sne {
#ifdef SNE_X86_SIMD
__attribute__((target("avx2,fma"))) void layer_norm_row_avx2(const float* x, float* y, const float* gamma,
                                                              const float* beta, int64_t C, float eps, bool add) {
  const __m256 inv_c = _mm256_set1_ps(1.0f / static_cast<float>(C));
  __m256 s = _mm256_setzero_ps();
  for (int64_t c = 0; c < C; c += 8) s = _mm256_add_ps(s, _mm256_loadu_ps(x + c));
  const __m256 mean = _mm256_mul_ps(_mm256_set1_ps(simd::hsum(s)), inv_c);
  __m256 q = _mm256_setzero_ps();  // two passes (row in L1): no cancellation in the variance
  for (int64_t c = 0; c < C; c += 8) {
    const __m256 d = _mm256_sub_ps(_mm256_loadu_ps(x + c), mean);
    q = _mm256_fmadd_ps(d, d, q);
  }
  const float var = simd::hsum(q) / static_cast<float>(C);
  const __m256 rstd = _mm256_set1_ps(1.0f / std::sqrt(var + eps));
  for (int64_t c = 0; c < C; c += 8) {
    const __m256 d = _mm256_mul_ps(_mm256_sub_ps(_mm256_loadu_ps(x + c), mean), rstd);
    __m256 v = _mm256_fmadd_ps(d, _mm256_loadu_ps(gamma + c), _mm256_loadu_ps(beta + c));
    if (add) v = _mm256_add_ps(v, _mm256_loadu_ps(y + c));
    _mm256_storeu_ps(y + c, v);
  }
}
#endif

namespace {

using carray = py::array_t<float, py::array::c_style>;

constexpr size_t kRowGrain = 512;

// An array the op writes in place: it must be the caller's own float32 C-contiguous
// buffer (a converted copy would silently lose the writes).
float* inplace_rows(py::array& a, const char* name, int64_t& R, int64_t& C) {
  if (!py::isinstance<py::array_t<float>>(a) || !(a.flags() & py::array::c_style) || !a.writeable())
    throw std::invalid_argument(std::string(name) + ": expected a writeable C-contiguous float32 array");
  if (a.ndim() < 1) throw std::invalid_argument(std::string(name) + ": expected at least 1 dimension");
  C = a.shape(a.ndim() - 1);
  R = C == 0 ? 0 : static_cast<int64_t>(a.size()) / C;
  return static_cast<float*>(a.mutable_data());
}

const float* vector_of(const std::optional<carray>& v, const char* name, int64_t C) {
  if (!v) return nullptr;
  if (v->ndim() != 1 || v->shape(0) != C)
    throw std::invalid_argument(std::string(name) + ": expected shape (" + std::to_string(C) + ",)");
  return v->data();
}

// ---------------------------------------------------------------- portable path

struct NormArgs {
  float* x;
  float* y;
  const float *gamma, *beta, *bias, *carry;
  int64_t C;
  float eps;
};

void layer_norm_portable(const NormArgs& a, int64_t r0, int64_t r1) {
  const int64_t C = a.C;
  for (int64_t r = r0; r < r1; ++r) {
    float* xr = a.x + r * C;
    float* yr = a.y + r * C;
    if (a.bias)
      for (int64_t c = 0; c < C; ++c) xr[c] += a.bias[c];
    double s = 0.0;
    for (int64_t c = 0; c < C; ++c) s += xr[c];
    const double mean = s / static_cast<double>(C);
    double v = 0.0;
    for (int64_t c = 0; c < C; ++c) v += (xr[c] - mean) * (xr[c] - mean);
    const double rstd = 1.0 / std::sqrt(v / static_cast<double>(C) + a.eps);
    for (int64_t c = 0; c < C; ++c) yr[c] = static_cast<float>((xr[c] - mean) * rstd * a.gamma[c] + a.beta[c]);
    if (a.carry)
      for (int64_t c = 0; c < C; ++c) xr[c] += a.carry[c];
  }
}

void bias_gelu_portable(float* x, const float* bias, int64_t C, int64_t r0, int64_t r1) {
  for (int64_t r = r0; r < r1; ++r) {
    float* xr = x + r * C;
    for (int64_t c = 0; c < C; ++c) {
      const double z = bias ? xr[c] + bias[c] : xr[c];
      xr[c] = static_cast<float>(0.5 * z * (1.0 + std::erf(z * 0.70710678118654752)));
    }
  }
}

// ---------------------------------------------------------------- AVX2 + FMA path
#ifdef SNE_X86_SIMD

// Rows whose width is a multiple of 8; the portable path takes the others.
__attribute__((target("avx2,fma"))) void layer_norm_avx2(const NormArgs& a, int64_t r0, int64_t r1) {
  const int64_t C = a.C;
  for (int64_t r = r0; r < r1; ++r) {
    float* xr = a.x + r * C;
    if (a.bias)
      for (int64_t c = 0; c < C; c += 8)
        _mm256_storeu_ps(xr + c, _mm256_add_ps(_mm256_loadu_ps(xr + c), _mm256_loadu_ps(a.bias + c)));
    layer_norm_row_avx2(xr, a.y + r * C, a.gamma, a.beta, C, a.eps, false);
    if (a.carry)
      for (int64_t c = 0; c < C; c += 8)
        _mm256_storeu_ps(xr + c, _mm256_add_ps(_mm256_loadu_ps(xr + c), _mm256_loadu_ps(a.carry + c)));
  }
}

__attribute__((target("avx2,fma"))) void bias_gelu_avx2(float* x, const float* bias, int64_t C, int64_t r0,
                                                         int64_t r1) {
  for (int64_t r = r0; r < r1; ++r) {
    float* xr = x + r * C;
    for (int64_t c = 0; c < C; c += 8) {
      __m256 z = _mm256_loadu_ps(xr + c);
      if (bias) z = _mm256_add_ps(z, _mm256_loadu_ps(bias + c));
      _mm256_storeu_ps(xr + c, simd::gelu8(z));
    }
  }
}
#endif  // SNE_X86_SIMD

bool use_avx2(int64_t C, bool portable) {
#ifdef SNE_X86_SIMD
  return !portable && C % 8 == 0 && simd::cpu_has_avx2_fma();
#else
  (void)C;
  (void)portable;
  return false;
#endif
}

carray layer_norm(py::array x, carray gamma, carray beta, double eps, std::optional<carray> bias,
                  std::optional<carray> carry, int workers, bool portable) {
  int64_t R = 0, C = 0;
  float* xp = nullptr;
  carray xc;
  if (bias || carry) {
    xp = inplace_rows(x, "x", R, C);
  } else {  // read only: any float32-convertible array will do
    xc = carray::ensure(x);
    if (!xc || xc.ndim() < 1) throw std::invalid_argument("x: expected a float32 array of rows (..., C)");
    C = xc.shape(xc.ndim() - 1);
    R = C == 0 ? 0 : static_cast<int64_t>(xc.size()) / C;
    xp = const_cast<float*>(xc.data());  // never written without bias or carry
  }
  if (!(eps >= 0.0)) throw std::invalid_argument("eps must be >= 0");
  std::vector<py::ssize_t> shape(x.shape(), x.shape() + x.ndim());
  carray y(shape);
  const NormArgs args{xp,
                      y.mutable_data(),
                      vector_of(gamma, "gamma", C),
                      vector_of(beta, "beta", C),
                      vector_of(bias, "bias", C),
                      vector_of(carry, "carry", C),
                      C,
                      static_cast<float>(eps)};
  const int nw = resolve_workers(workers);
  const bool avx2 = use_avx2(C, portable);
  {
    py::gil_scoped_release release;
    parallel_for(static_cast<size_t>(R), nw, kRowGrain, [&](size_t lo, size_t hi) {
#ifdef SNE_X86_SIMD
      if (avx2) return layer_norm_avx2(args, static_cast<int64_t>(lo), static_cast<int64_t>(hi));
#endif
      layer_norm_portable(args, static_cast<int64_t>(lo), static_cast<int64_t>(hi));
    });
  }
  (void)avx2;
  return y;
}

void bias_gelu(py::array x, std::optional<carray> bias, int workers, bool portable) {
  int64_t R = 0, C = 0;
  float* xp = inplace_rows(x, "x", R, C);
  const float* bp = vector_of(bias, "bias", C);
  const int nw = resolve_workers(workers);
  const bool avx2 = use_avx2(C, portable);
  py::gil_scoped_release release;
  parallel_for(static_cast<size_t>(R), nw, kRowGrain, [&](size_t lo, size_t hi) {
#ifdef SNE_X86_SIMD
    if (avx2) return bias_gelu_avx2(xp, bp, C, static_cast<int64_t>(lo), static_cast<int64_t>(hi));
#endif
    bias_gelu_portable(xp, bp, C, static_cast<int64_t>(lo), static_cast<int64_t>(hi));
  });
  (void)avx2;
}

}  // namespace

void register_pointwise(py::module_& m) {
  using namespace pybind11::literals;
  m.def("layer_norm_f32", &layer_norm, "x"_a, "gamma"_a, "beta"_a, "eps"_a = 1e-5, "bias"_a = py::none(),
        "carry"_a = py::none(), "workers"_a = -1, "portable"_a = false,
        "y (..., C) = LayerNorm over the last axis of (x + bias), times gamma plus beta; with bias or "
        "carry (C,), x becomes x + bias + carry in place (x must then be a writeable C-contiguous float32 array)");
  m.def("bias_gelu_f32", &bias_gelu, "x"_a, "bias"_a = py::none(), "workers"_a = -1, "portable"_a = false,
        "x = gelu(x + bias), exact (erf) form, in place; x: writeable C-contiguous float32 (..., C)");
}

}  // namespace sne
