"""Throughput of sne's PCA normals vs Open3D's estimate_normals (same k, same points).

    python bench/bench_classical.py [--sizes 100000 1000000] [--ks 16 30] [--repeat 2]

Points: a uniformly sampled torus, shuffled (file order in real scans is not
spatially coherent either). Both libraries use all cores. Falls back to a
scipy cKDTree + NumPy PCA baseline when open3d is not importable. Also times
sne's jet (order 2) for reference.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from sne.classical import classical_normals


def torus(n, rng, R=1.0, r=0.35):
    u, v = rng.uniform(0, 2 * np.pi, (2, n))
    p = np.column_stack([(R + r * np.cos(v)) * np.cos(u), (R + r * np.cos(v)) * np.sin(u), r * np.sin(v)])
    return p.astype(np.float32)


def best(fn, repeat):
    t = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        t.append(time.perf_counter() - t0)
    return min(t), out


def scipy_pca(p, k):
    from scipy.spatial import cKDTree

    _, idx = cKDTree(p).query(p, k=k, workers=-1)
    nb = p[idx].astype(np.float64)
    nb -= nb.mean(1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", nb, nb)
    return np.linalg.eigh(cov)[1][:, :, 0]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[100_000, 1_000_000])
    ap.add_argument("--ks", type=int, nargs="+", default=[16, 30])
    ap.add_argument("--repeat", type=int, default=2)
    args = ap.parse_args()
    try:
        import open3d as o3d

        baseline = f"open3d {o3d.__version__}"
    except ImportError:
        o3d = None
        baseline = "scipy cKDTree + NumPy PCA"
    rng = np.random.default_rng(0)
    print(f"baseline: {baseline}")
    print(f"{'N':>9} {'k':>3} {'base s':>8} {'sne pca s':>9} {'ratio':>6} {'sne jet s':>9} {'angle(sne,base) deg':>20}")
    for n in args.sizes:
        p = torus(n, rng)
        for k in args.ks:
            if o3d is not None:
                def run_base():
                    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p.astype(np.float64)))
                    pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(k))
                    return np.asarray(pc.normals)
            else:
                def run_base():
                    return scipy_pca(p, k)
            tb, nb = best(run_base, args.repeat)
            ts, ns = best(lambda: classical_normals(p, "pca", k=k), args.repeat)
            tj, _ = best(lambda: classical_normals(p, "jet", k=k), 1)
            cos = np.abs((ns * nb).sum(1)) / np.linalg.norm(nb, axis=1)
            angles = np.degrees(np.arccos(np.clip(cos, 0, 1)))
            ang = float(np.median(angles))
            # Time only what agrees: the same k-NN PCA, up to float rounding of near-ties.
            assert np.percentile(angles, 99) < 0.5, f"sne PCA disagrees with {baseline}: p99 {np.percentile(angles, 99):.3f} deg"
            print(f"{n:>9} {k:>3} {tb:8.3f} {ts:9.3f} {tb / ts:6.2f} {tj:9.3f} {ang:20.4f}", flush=True)


if __name__ == "__main__":
    main()
