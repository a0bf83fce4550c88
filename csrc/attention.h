// Per-patch entry to the attention kernel, for the inference engine (csrc/engine.cpp).
#pragma once
#include <cstdint>

namespace sne {
// True when the AVX2 kernel serves head dim D on this CPU (D in {8, 16, 24, 32}).
bool attention_patch_supported(int64_t D);
// out (P, H, D) = softmax(scale q k^T) v per head of one patch, qkv (P, 3, H, D), on the
// calling thread; bias (3 H D,) is added to q, k and v as they are read, or nullptr.
// Only for a D that attention_patch_supported accepts.
void attention_patch(const float* qkv, float* out, int64_t P, int64_t H, int64_t D, const float* bias,
                     float scale);
}  // namespace sne
