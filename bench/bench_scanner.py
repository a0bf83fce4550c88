"""Virtual scanner speed: points/s of `sne.data.scanner.scan` for a 100k-point scan.

    python bench/bench_scanner.py [--mesh PATH] [--subdivide N] [--points 100000] [--repeats 3]

Times (best of --repeats, median shown too): the BVH build (`RayMesh`), one whole
`scan` from a prepared target (as training reuses it), and a `scan` from a bare
(vertices, faces) pair (BVH build included, what `make_variant(..., "scan", ...)`
pays per cloud), at workers 1 and all. Also the analytic torus (Newton projection
onto the exact surface included). Default mesh: a ~50k-triangle sphere.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from sne.data import sampling, scanner


def _time(fn, repeats):
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return min(ts), float(np.median(ts))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--mesh", default=None, help="mesh file (default: an icosphere of ~50k triangles)")
    ap.add_argument("--subdivide", type=int, default=0, help="trimesh subdivisions of --mesh (x4 triangles each)")
    ap.add_argument("--points", type=int, default=100000)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    import trimesh

    if args.mesh is None:
        m = trimesh.creation.icosphere(subdivisions=5)  # 20480 faces; one 4:1 split -> 81920
        v, f = np.asarray(m.vertices), np.asarray(m.faces)
        label = "icosphere"
    else:
        v, f = sampling.load_mesh(args.mesh)
        label = args.mesh
    for _ in range(args.subdivide):
        v, f = trimesh.remesh.subdivide(v, f)
    v = sampling.normalize_vertices(v)
    f = np.asarray(f, dtype=np.int64)
    print(f"mesh {label}: {len(f)} triangles, scan of {args.points} points, best / median of {args.repeats}")
    build = _time(lambda: scanner.RayMesh(v, f), args.repeats)
    print(f"  BVH build: {build[0]*1e3:.0f} / {build[1]*1e3:.0f} ms")
    target = scanner.prepare((v, f))
    for workers in (1, -1):
        tp = _time(lambda w=workers: scanner.scan(target, args.points, 0, workers=w), args.repeats)
        tb = _time(lambda w=workers: scanner.scan((v, f), args.points, 0, workers=w), args.repeats)
        print(f"  workers={workers:2d}: prepared {tp[0]:.3f} / {tp[1]:.3f} s ({args.points / tp[0]:,.0f} points/s); "
              f"with BVH build {tb[0]:.3f} / {tb[1]:.3f} s ({args.points / tb[0]:,.0f} points/s)")
    s = scanner.scan(target, args.points, 0)
    print(f"  a scan: {s.params['views']} views, {np.mean(s.flags == scanner.OUTLIER):.2%} outliers, "
          f"{np.mean(s.flags == scanner.MIXED):.2%} mixed pixels")
    scanner.prepare("torus")  # cached triangulation + BVH
    ta = _time(lambda: scanner.scan("torus", args.points, 0), args.repeats)
    print(f"  analytic torus ({scanner.prepare('torus').mesh.n_triangles} triangles, exact projection): "
          f"{ta[0]:.3f} / {ta[1]:.3f} s ({args.points / ta[0]:,.0f} points/s)")


if __name__ == "__main__":
    main()
