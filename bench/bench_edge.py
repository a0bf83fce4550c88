"""Forward+backward of the EdgeConv edge op: C++ impls against plain torch.

    python bench/bench_edge.py                 # B=32, P=700 and 256, k=16, F=64, out=64, 2 threads
    python bench/bench_edge.py --P 256 --reps 5

Each configuration runs `--reps` times after a warm-up; the best time counts.
Ratios are against impl="torch" (the literal gather/cat/Linear/max formula)
measured in the same run. "torch-decomposed" is the fused algorithm written in
plain torch (per-point matmuls + torch.gather + max), to separate the gain of
the algorithm from the gain of the C++ gather-max kernel.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))  # run from a checkout

import torch  # noqa: E402
import torch.nn.functional as F_  # noqa: E402

from sne.nn.edgeconv import EdgeConv, gather_max_torch  # noqa: E402


def decomposed_torch(m: EdgeConv, x, f, graph):
    W, b, Fd = m.linear.weight, m.linear.bias, m.in_features
    Wa, Wb, Wc, Wd, We = W[:, 0:3], W[:, 3:6], W[:, 6:9], W[:, 9:9 + Fd], W[:, 9 + Fd:]
    h = torch.cat([x, f], dim=-1)
    a = F_.linear(h, torch.cat([Wa + Wc, Wd + We], dim=1))
    centre = F_.linear(h, torch.cat([Wb - Wa, -We], dim=1), b)
    return F_.leaky_relu(gather_max_torch(a, centre, graph), m.negative_slope)


def time_fb(fn, x, f, m, reps):
    gout = None
    best = float("inf")
    for i in range(reps + 1):
        m.zero_grad(set_to_none=True)
        x.grad = f.grad = None
        t = time.perf_counter()
        y = fn()
        if gout is None:
            gout = torch.randn_like(y)
        y.backward(gout)
        dt = time.perf_counter() - t
        if i > 0:
            best = min(best, dt)
    return best


def time_fwd(fn, reps):
    best = float("inf")
    with torch.no_grad():
        for i in range(reps + 1):
            t = time.perf_counter()
            fn()
            dt = time.perf_counter() - t
            if i > 0:
                best = min(best, dt)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--B", type=int, default=32)
    ap.add_argument("--P", type=int, nargs="+", default=[700, 256])
    ap.add_argument("--k", type=int, default=16)
    ap.add_argument("--F", type=int, default=64)
    ap.add_argument("--out", type=int, default=64)
    ap.add_argument("--threads", type=int, default=2, help="torch threads and C++ workers")
    ap.add_argument("--reps", type=int, default=3)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    print(f"B={args.B} k={args.k} F={args.F} out={args.out} threads={args.threads} (best of {args.reps})")
    for P in args.P:
        x = torch.randn(args.B, P, 3, requires_grad=True)
        f = torch.randn(args.B, P, args.F, requires_grad=True)
        graph = torch.randint(0, P, (args.B, P, args.k))
        graph[:, :, 0] = torch.arange(P)
        m = EdgeConv(args.F, args.out, workers=args.threads)
        cases = []
        for impl in ("torch", "gather", "fused"):
            cases.append((impl, impl, args.threads))
        cases.append(("fused workers=1", "fused", 1))
        rows = []
        m.impl = "torch"
        ref = m(x, f, graph).detach()
        for name, impl, workers in cases:
            m.impl, m.workers = impl, workers
            # Time only what agrees with the literal formula.
            diff = (m(x, f, graph).detach() - ref).abs().max().item()
            assert diff < 1e-4, f"{name} disagrees with impl='torch' by {diff}"
            fb = time_fb(lambda: m(x, f, graph), x, f, m, args.reps)
            fw = time_fwd(lambda: m(x, f, graph), args.reps)
            rows.append((name, fw, fb))
        diff = (decomposed_torch(m, x, f, graph).detach() - ref).abs().max().item()
        assert diff < 1e-4, f"torch-decomposed disagrees with impl='torch' by {diff}"
        fb = time_fb(lambda: decomposed_torch(m, x, f, graph), x, f, m, args.reps)
        fw = time_fwd(lambda: decomposed_torch(m, x, f, graph), args.reps)
        rows.append(("torch-decomposed", fw, fb))
        base_fw, base_fb = rows[0][1], rows[0][2]
        print(f"\nP={P}")
        print(f"{'impl':<18} {'fwd ms':>8} {'fwd+bwd ms':>11} {'speed-up fwd+bwd':>17} {'speed-up fwd':>13}")
        for name, fw, fb in rows:
            print(f"{name:<18} {fw * 1e3:8.1f} {fb * 1e3:11.1f} {base_fb / fb:16.1f}x {base_fw / fw:12.1f}x")


if __name__ == "__main__":
    main()
