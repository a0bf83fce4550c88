"""The C++ patch-attention kernel against torch's SDPA, on the shipped model's shapes.

    python bench/bench_attention.py [--threads 2] [--reps 20]

Times `sne.nn.attention.attention(qkv, heads)` (C++; AVX2 path where the CPU has it)
and the SDPA reference including its permute/transpose (what the model ran before),
for (B, P, heads, head_dim) = (16|32, 256, 4, 16), and the whole shipped model
forward with either implementation. Best of 3 rounds of `--reps` calls.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def best_ms(fn, reps):
    fn()
    best = float("inf")
    for _ in range(3):
        t = time.perf_counter()
        for _ in range(reps):
            fn()
        best = min(best, (time.perf_counter() - t) / reps * 1e3)
    return best


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--reps", type=int, default=20)
    args = ap.parse_args()
    import numpy as np
    import torch

    import sne.nn.model as model_mod
    from sne import patches
    from sne.nn.attention import attention, attention_sdpa, kernel_name
    from sne.nn.checkpoint import load_model

    torch.set_num_threads(args.threads)
    print(f"threads={args.threads} kernel(head_dim=16)={kernel_name(16)}")
    with torch.inference_mode():
        for B in (16, 32):
            qkv = torch.randn(B, 256, 3 * 64)
            # Time only what agrees with the reference.
            diff = (attention(qkv, 4) - attention_sdpa(qkv, 4)).abs().max().item()
            assert diff < 1e-4, f"attention kernel disagrees with SDPA by {diff}"
            a = best_ms(lambda: attention(qkv, 4), args.reps)
            b = best_ms(lambda: attention_sdpa(qkv, 4), args.reps)
            print(f"attention B={B} P=256 H=4 D=16: sne {a:.2f} ms, SDPA {b:.2f} ms (x{b / a:.2f})")
        model, _ = load_model(None)
        model.eval()
        rng = np.random.default_rng(0)
        pts = rng.normal(size=(20000, 3)).astype(np.float32)
        pts[:, 2] *= 0.05
        for B in (16, 32):
            pt = patches.extract_at(pts, np.arange(B) * 100, 256)
            local = torch.from_numpy(np.asarray(pt.local))
            g = torch.from_numpy(np.asarray(patches.graph(np.asarray(pt.local), 16)))
            res, out = {}, {}
            for impl in ("auto", "sdpa"):
                for blk in model.blocks:
                    blk.attention_impl = impl
                out[impl] = model(local, g)
                res[impl] = best_ms(lambda: model(local, g), max(2, args.reps // 4))
            diff = (out["auto"] - out["sdpa"]).abs().max().item()
            assert diff < 1e-4, f"model output differs between attention implementations by {diff}"
            print(f"model forward B={B}: sne attention {B / res['auto'] * 1e3:.0f} patches/s, "
                  f"SDPA {B / res['sdpa'] * 1e3:.0f} patches/s (x{res['sdpa'] / res['auto']:.2f})")
            # The fused CPU path (sne.nn.fused) against the plain torch modules, both with sne attention.
            for blk in model.blocks:
                blk.attention_impl = "auto"
            real = model_mod.fused_ok
            model_mod.fused_ok = lambda t, m: False
            try:
                plain = model(local, g)
                t_plain = best_ms(lambda: model(local, g), max(2, args.reps // 4))
            finally:
                model_mod.fused_ok = real
            diff = (out["auto"] - plain).abs().max().item()
            assert diff < 1e-4, f"fused path differs from the torch modules by {diff}"
            print(f"model forward B={B}: fused ops {B / res['auto'] * 1e3:.0f} patches/s, "
                  f"torch modules {B / t_plain * 1e3:.0f} patches/s (x{t_plain / res['auto']:.2f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
