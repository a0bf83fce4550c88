// The edge op's inference row kernel, shared with the inference engine (csrc/engine.cpp).
#pragma once
#include <cstdint>

#include "simd.h"

namespace sne {
#ifdef SNE_X86_SIMD
// o[q] = LeakyReLU(cen[q] + max_s a[g[s] * C2 + q]) for q < C (C % 8 == 0), over the K
// indices g (each already checked to lie within a).
__attribute__((target("avx2,fma"))) void gather_max_row_avx2(float* o, const float* a, const int64_t* g, int64_t K,
                                                              int64_t C2, int64_t C, const float* cen, float slope);
#endif
}  // namespace sne
