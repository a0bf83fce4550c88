"""Benchmark of the C++ core's kNN, patch and in-patch graph kernels.

    python bench/bench_core.py            # full run (N = 100k and 1M)
    python bench/bench_core.py --quick    # smaller sizes, for a smoke test

Every figure is the best of --repeat runs; every ratio is against a baseline
measured in the same run (scipy.spatial.cKDTree(workers=-1), pykdtree, torch).
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
import sne  # noqa: E402
from sne import patches as sp  # noqa: E402


def best(fn, repeat):
    t = float("inf")
    out = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        t = min(t, time.perf_counter() - t0)
    return t, out


def surface(n, rng):
    """Noisy points on a wavy sphere: a 2-manifold like real scans."""
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    r = 1.0 + 0.1 * np.sin(5 * v[:, 0]) * np.cos(3 * v[:, 1]) + 0.002 * rng.normal(size=n)
    return (v * r[:, None]).astype(np.float32)


def bench_knn(n, k, repeat, rng, rows):
    from scipy.spatial import cKDTree

    X = rng.random((n, 3)).astype(np.float32)
    tb_s, st = best(lambda: cKDTree(X), repeat)
    tq_s, (ds, _) = best(lambda: st.query(X, k, workers=-1), repeat)
    tb_n, nt = best(lambda: sne.KDTree(X), repeat)
    tq_n, (dn, _) = best(lambda: nt.query(X, k), repeat)
    assert np.allclose(dn, ds, atol=1e-5), "sne and scipy disagree"
    line = {"n": n, "k": k, "scipy_build": tb_s, "scipy_query": tq_s, "sne_build": tb_n, "sne_query": tq_n}
    try:
        from pykdtree.kdtree import KDTree as PyKD

        tb_p, pt = best(lambda: PyKD(X), repeat)
        tq_p, _ = best(lambda: pt.query(X, k), repeat)
        line.update(pykdtree_build=tb_p, pykdtree_query=tq_p)
    except ImportError:
        pass
    rows.append(line)
    msg = (f"kNN  N={n:>8} k={k}: build sne {tb_n:.3f}s scipy {tb_s:.3f}s (x{tb_s / tb_n:.2f}); "
           f"query sne {n / tq_n / 1e6:.3f} Mq/s scipy {n / tq_s / 1e6:.3f} Mq/s (x{tq_s / tq_n:.2f})")
    if "pykdtree_query" in line:
        msg += (f"; pykdtree build {line['pykdtree_build']:.3f}s query {n / line['pykdtree_query'] / 1e6:.3f} Mq/s "
                f"(sne x{line['pykdtree_query'] / tq_n:.2f})")
    print(msg, flush=True)


def bench_patches(n, b, p, repeat, rng):
    from scipy.spatial import cKDTree

    X = surface(n, rng)
    C = X[rng.choice(n, b, replace=False)]
    st = cKDTree(X)
    nt = sne.KDTree(X)
    t_s, res = best(lambda: st.query(C, p, workers=-1), repeat)
    del res
    t_n, out = best(lambda: sp.extract(None, C, p, tree=nt), repeat)
    del out
    t_k, _ = best(lambda: nt.query(C, p), repeat)
    print(f"patches N={n} B={b} P={p}: sne extract (kNN+PCA+normalise) {t_n:.3f}s, sne bare kNN {t_k:.3f}s, "
          f"scipy bare {p}-NN {t_s:.3f}s -> extract x{t_s / t_n:.2f} vs scipy", flush=True)
    return t_s, t_n


def bench_graph(b, p, k, repeat, rng):
    X = surface(200_000, rng)
    out = sp.extract(X, X[rng.choice(len(X), b, replace=False)], p)
    local = out.local
    t_n, g = best(lambda: sp.graph(local, k), repeat)
    # The exact paths of _core.patch_graph, each checked against the scalar brute force
    # (which tests/test_patches.py checks against a float64 reference) before it counts.
    x32 = np.ascontiguousarray(local, dtype=np.float32)
    brute = sne._core.patch_graph(x32, k, -1, 1)
    assert np.array_equal(g, brute), "auto graph differs from the brute force"
    t_tree, tree = best(lambda: sne._core.patch_graph(x32, k, -1, 2), repeat)
    d2 = ((x32[:, :, None] - x32[:, None]) ** 2).sum(-1)  # the kd-tree orders exact ties its own way
    assert np.array_equal(np.take_along_axis(d2, tree, axis=2), np.take_along_axis(d2, brute, axis=2))
    t_sel, sel = best(lambda: sne._core.patch_graph(x32, k, -1, 3), repeat)
    assert np.array_equal(sel, brute), "threshold select differs from the brute force"
    t_bf, _ = best(lambda: sne._core.patch_graph(x32, k, -1, 1), repeat)
    line = (f"graph B={b} P={p} k={k}: sne {t_n * 1e3:.1f} ms (select {t_sel * 1e3:.1f}, kd-tree {t_tree * 1e3:.1f}, "
            f"brute force {t_bf * 1e3:.1f})")
    try:
        import torch

        lt = torch.from_numpy(local)

        def torch_graph():
            d = torch.cdist(lt, lt)
            return d.topk(k, dim=2, largest=False).indices

        t_t, gt = best(torch_graph, repeat)
        line += f"; torch cdist+topk {t_t * 1e3:.1f} ms (x{t_t / t_n:.2f})"
    except ImportError:
        pass
    from scipy.spatial import cKDTree

    def scipy_graph():
        return np.stack([cKDTree(x).query(x, k, workers=-1)[1] for x in local])

    t_s, _ = best(scipy_graph, repeat)
    line += f"; scipy per-patch cKDTree {t_s * 1e3:.1f} ms (x{t_s / t_n:.2f})"
    print(line, flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--skip", nargs="*", default=[], choices=["knn", "patches", "graph"])
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    print(f"sne build_info: {sne.build_info}; cores {os.cpu_count()}", flush=True)
    if "knn" not in args.skip:
        rows = []
        for n in ([20_000, 100_000] if args.quick else [100_000, 1_000_000]):
            bench_knn(n, 16, args.repeat, rng, rows)
    if "patches" not in args.skip:
        bench_patches(200_000 if args.quick else 1_000_000, 10_000 if args.quick else 100_000, 700,
                      args.repeat, rng)
    if "graph" not in args.skip:
        for b, p in ((64, 256), (32, 700), (64, 700)):  # 256: the shipped model's patch
            bench_graph(b, p, 16, args.repeat, rng)


if __name__ == "__main__":
    main()
