// Row primitives of sne/pointwise.cpp that other kernels (the inference engine) call
// on their own buffers. AVX2 + FMA only: callers check simd::cpu_has_avx2_fma().
#pragma once
#include <cstdint>

#include "simd.h"

namespace sne {
#ifdef SNE_X86_SIMD
// y = LayerNorm(x) * gamma + beta over one row of C floats (C % 8 == 0); with add,
// y += that instead. x and y must not overlap.
__attribute__((target("avx2,fma"))) void layer_norm_row_avx2(const float* x, float* y, const float* gamma,
                                                              const float* beta, int64_t C, float eps, bool add);
#endif
}  // namespace sne
