// AVX2 + FMA helpers shared by the vectorised kernels (attention, pointwise).
// Every function carries its own target attribute: the module is built for the
// baseline ISA and the callers pick these paths at run time (cpu_has_avx2_fma).
#pragma once
#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))
#define SNE_X86_SIMD 1
#include <immintrin.h>

namespace sne {
namespace simd {

inline bool cpu_has_avx2_fma() {
  static const bool ok = __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma");
  return ok;
}

// 2^x for x <= 0: 2^round(x) * p(f), f = x - round(x) in [-1/2, 1/2], p a degree-5
// near-minimax fit (relative error < 2e-7); x < -125 -> 2^-125.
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

// gelu(z) = z/2 (1 + erf(z / sqrt 2)), erf by Abramowitz & Stegun 7.1.26 (absolute error
// < 1.5e-7, the formula torch's own vectorised erf uses), exp by exp2_nonpos.
__attribute__((target("avx2,fma"))) inline __m256 gelu8(__m256 z) {
  const __m256 sign = _mm256_set1_ps(-0.0f);
  const __m256 u = _mm256_mul_ps(z, _mm256_set1_ps(0.70710678118654752f));
  const __m256 a = _mm256_andnot_ps(sign, u);  // |u|
  const __m256 one = _mm256_set1_ps(1.0f);
  const __m256 t = _mm256_div_ps(one, _mm256_fmadd_ps(_mm256_set1_ps(0.3275911f), a, one));
  __m256 p = _mm256_set1_ps(1.061405429f);
  p = _mm256_fmadd_ps(p, t, _mm256_set1_ps(-1.453152027f));
  p = _mm256_fmadd_ps(p, t, _mm256_set1_ps(1.421413741f));
  p = _mm256_fmadd_ps(p, t, _mm256_set1_ps(-0.284496736f));
  p = _mm256_fmadd_ps(p, t, _mm256_set1_ps(0.254829592f));
  p = _mm256_mul_ps(p, t);
  const __m256 e = exp2_nonpos(_mm256_mul_ps(_mm256_mul_ps(a, a), _mm256_set1_ps(-1.44269504088896341f)));
  const __m256 erf_abs = _mm256_fnmadd_ps(p, e, one);                       // erf(|u|)
  const __m256 erf_u = _mm256_or_ps(erf_abs, _mm256_and_ps(sign, u));       // sign of u
  return _mm256_mul_ps(_mm256_mul_ps(_mm256_set1_ps(0.5f), z), _mm256_add_ps(one, erf_u));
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

}  // namespace simd
}  // namespace sne
#endif  // x86
