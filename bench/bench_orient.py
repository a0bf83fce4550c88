"""Normal orientation: accuracy and speed of sne.orient_normals against Open3D.

    python bench/bench_orient.py --meshes ../shared/data/meshes [--points 10000]
        [--o3d-timeout 20] [--speed 100000,1000000] [--o3d-speed-timeout 300] [--k 10]
        [--input pca|sne] [--split test|val|train,...] [--seedbase 0]

Accuracy: the held-out test split (`sampling.shape_catalog(meshes, seed=0)["test"]`:
meshes and analytic shapes; --split picks others) in the six PCPNet variants (`sampling.make_variant`) and
the virtual scan (`sne.data.scanner.scan`, surface points only). Every method orients the
same unoriented input: sne PCA normals (k=30), or with --input sne the default model's
normals, which adds the column "auto+guide" (auto over `guide="pca"`, what `sne estimate
--orient` and `sne reconstruct` do with the model's normals). Reported per cloud as the fraction of
points whose normal has the ground truth's sign, as is ("out") and up to one global
flip per connected component of sne's k-NN graph ("cons"). Methods: sne mst, sne auto
(no viewpoint), sne auto without its dipole step ("auto-dipole"), for scans sne auto with the per-point scanner positions, and Open3D's
`orient_normals_consistent_tangent_plane(k)` (same k; run in a child process that is
killed after --o3d-timeout seconds).

Speed: sne auto / mst and Open3D on the same PCA normals, for a sphere and a 2 x 2 x 0.6
box with a square through-hole (large flat faces), at each --speed size.

Memory (--memory 1000000,2000000): peak RSS of one sne auto call beyond what the process held
before (`ru_maxrss`, a fresh child process per cloud), in bytes a point, against
`sne.orient.BYTES_PER_POINT` (what `sne estimate --orient` plans with); exits 1 if a cloud
needs more.
"""
from __future__ import annotations

import argparse
import multiprocessing as mp
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the checkout, not an installed sne

import numpy as np  # noqa: E402

import sne  # noqa: E402
from sne.classical import classical_normals  # noqa: E402
from sne.data import sampling, scanner  # noqa: E402
from sne.data.shapes import sample_analytic  # noqa: E402


def box_with_hole(n, rng):
    """Area-uniform sample of a 2 x 2 x 0.6 slab with a 0.8 x 0.8 square through-hole
    (ten flat faces), with outward normals. Same shape as tests/test_orient.py."""
    rng = np.random.default_rng(rng)
    a, h, t = 1.0, 0.4, 0.3
    faces = []
    for axis in (0, 1):
        for sign in (-1, 1):
            for half, inward in ((a, False), (h, True)):
                faces.append(((2 * half) * (2 * t), ("side", axis, sign, half, inward)))
    for sign in (-1, 1):
        faces.append(((2 * a) ** 2 - (2 * h) ** 2, ("cap", sign)))
    areas = np.array([f[0] for f in faces])
    counts = rng.multinomial(n, areas / areas.sum())
    pts, nrm = [], []
    for (_, spec), m in zip(faces, counts):
        if spec[0] == "side":
            _, axis, sign, half, inward = spec
            p = np.zeros((m, 3))
            p[:, axis] = sign * half
            p[:, 1 - axis] = rng.uniform(-half, half, m)
            p[:, 2] = rng.uniform(-t, t, m)
            q = np.zeros((m, 3))
            q[:, axis] = -sign if inward else sign
        else:
            sign = spec[1]
            xy = np.empty((0, 2))
            while len(xy) < m:
                c = rng.uniform(-a, a, (2 * m + 8, 2))
                xy = np.vstack([xy, c[np.abs(c).max(axis=1) > h]])
            p = np.column_stack([xy[:m], np.full(m, sign * t)])
            q = np.tile([0.0, 0.0, float(sign)], (m, 1))
        pts.append(p)
        nrm.append(q)
    return np.vstack(pts).astype(np.float32), np.vstack(nrm).astype(np.float32)


def shape_source(source):
    """A shape catalogue entry as `sampling.make_variant` / `scanner.scan` take it: an
    analytic shape's name as is, a mesh path loaded with its vertices normalised."""
    if isinstance(source, str):
        return source
    v, f = sampling.load_mesh(source)
    return sampling.normalize_vertices(v), f


def winding_consistent(src) -> bool:
    """Whether a shape's face normals can judge an orientation: False for a mesh whose
    faces' winding disagrees across shared edges (truck.obj: 70 % of its area; multibody.stl),
    where even a perfect orientation cannot match every face normal's sign."""
    if isinstance(src, str):
        return True
    import trimesh

    return bool(trimesh.Trimesh(*src, process=True).is_winding_consistent)


def variant_cloud(src, variant, n, rng):
    """One benchmark cloud: a PCPNet variant (`sampling.make_variant`) or, for "scan", the
    virtual scan. Returns points, true normals, the mask of points to score (a scan's
    surface returns) and the scan's per-point sensor positions (None otherwise)."""
    if variant == "scan":
        s = scanner.scan(src, n, rng)
        mask = (s.flags == scanner.SURFACE) & (np.linalg.norm(s.normals, axis=1) > 0.5)
        return s.points, s.normals, mask, s.origins[s.view]
    p, truth = sampling.make_variant(src, variant, n, rng)
    return p, truth, np.ones(len(p), dtype=bool), None


def _o3d_child(conn, points, normals, k):
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    pc.normals = o3d.utility.Vector3dVector(np.asarray(normals, dtype=np.float64))
    t0 = time.perf_counter()
    pc.orient_normals_consistent_tangent_plane(k)
    dt = time.perf_counter() - t0
    conn.send((np.asarray(pc.normals, dtype=np.float32), dt))
    conn.close()


def open3d_orient(points, normals, k, timeout):
    """(oriented normals or None, seconds or None) from Open3D, killed after `timeout` s."""
    parent, child = mp.Pipe(duplex=False)
    proc = mp.get_context("fork").Process(target=_o3d_child, args=(child, points, normals, k))
    proc.start()
    child.close()
    if parent.poll(timeout):
        out = parent.recv()
        proc.join()
        return out
    proc.kill()
    proc.join()
    return None, None


def scores(oriented, truth, labels, mask):
    """(outward fraction, consistent fraction) over `mask`; consistent allows one flip
    per component of `labels`."""
    agree = np.einsum("ij,ij->i", oriented[mask], truth[mask]) > 0
    lab = labels[mask]
    pos = np.bincount(lab, weights=agree, minlength=lab.max() + 1)
    tot = np.bincount(lab, minlength=lab.max() + 1)
    return float(agree.mean()), float(np.maximum(pos, tot - pos).sum() / mask.sum())


def timed(fn, *a, repeat=1, **kw):
    """(fn's result, the best of `repeat` wall times)."""
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn(*a, **kw)
        best = min(best, time.perf_counter() - t0)
    return out, best


def accuracy(args):
    cat = [s for split in args.split.split(",") for s in sampling.shape_catalog(args.meshes, seed=0)[split]]
    variants = list(sampling.VARIANTS) + ["scan"]
    guided = args.input != "pca"
    print(f"accuracy: {len(cat)} test shapes x {len(variants)} variants, {args.points} points, "
          f"input {'sne PCA k=30' if not guided else 'the sne model'}, orientation k={args.k}; out / cons (%)")
    head = f"{'shape':24s} {'variant':20s} {'closed':6s} {'sne mst':>13s} {'sne auto':>13s} {'auto+vp':>13s} " \
           f"{'open3d':>13s} {'t_auto':>7s} {'t_o3d':>7s} {'auto-dipole':>13s}" + (f" {'auto+guide':>13s}" if guided else "")
    print(head)
    rows = []
    for si, (name, source) in enumerate(cat):
        src = shape_source(source)
        if isinstance(src, str):
            closed = src != "sine_sheet"
        else:
            import trimesh

            closed = bool(trimesh.Trimesh(*src, process=True).is_watertight)
        for vi, variant in enumerate(variants):
            p, truth, mask, viewpoint = variant_cloud(src, variant, args.points, np.random.default_rng(args.seedbase + 1000 * si + vi))
            n = classical_normals(p, "pca", k=30).astype(np.float32) if not guided else sne.estimate_normals(p)
            (o_mst, info), _ = timed(sne.orient_normals, p, n, method="mst", k=args.k, return_info=True)
            labels = info["components"]
            # best of 3: a 10k cloud takes ~20-100 ms, where this VM's jitter is ~20 %
            o_auto, t_auto = timed(sne.orient_normals, p, n, method="auto", k=args.k, repeat=3)
            r = {"shape": name, "variant": variant, "closed": closed, "n": len(p), "t_auto": t_auto,
                 "mst": scores(o_mst, truth, labels, mask), "auto": scores(o_auto, truth, labels, mask),
                 "nodip": scores(sne.orient_normals(p, n, method="auto", k=args.k, dipole=False), truth, labels, mask)}
            if viewpoint is not None:
                o_vp = sne.orient_normals(p, n, method="auto", viewpoint=viewpoint)
                r["vp"] = scores(o_vp, truth, labels, mask)
            o3, t3 = open3d_orient(p, n, args.k, args.o3d_timeout)
            r["o3d"] = scores(o3, truth, labels, mask) if o3 is not None else None
            r["t_o3d"] = t3
            if guided:
                r["guide"] = scores(sne.orient_normals(p, n, k=args.k, guide="pca"), truth, labels, mask)
            rows.append(r)

            def fmt(x):
                return f"{100 * x[0]:6.2f}/{100 * x[1]:6.2f}" if x is not None else f"{'-':>13s}"

            t3s = f"{t3:7.2f}" if t3 is not None else f">{args.o3d_timeout:<6.0f}"
            print(f"{name:24s} {variant:20s} {closed!s:6s} {fmt(r['mst'])} {fmt(r['auto'])} "
                  f"{fmt(r.get('vp'))} {fmt(r['o3d'])} {t_auto:7.3f} {t3s} {fmt(r['nodip'])}"
                  + (f" {fmt(r['guide'])}" if guided else ""),
                  flush=True)
    print("\nper variant, mean over shapes (out / cons %); o3d over the clouds it finished:")
    for variant in variants:
        sel = [r for r in rows if r["variant"] == variant]

        def mean(key, i, rows=sel):
            vals = [r[key][i] for r in rows if r.get(key) is not None]
            return f"{100 * np.mean(vals):6.2f}" if vals else "     -"

        done = sum(r["o3d"] is not None for r in sel)
        print(f"  {variant:20s} mst {mean('mst', 0)}/{mean('mst', 1)}  auto {mean('auto', 0)}/{mean('auto', 1)}"
              f"  o3d {mean('o3d', 0)}/{mean('o3d', 1)} ({done}/{len(sel)} finished)"
              + (f"  auto+guide {mean('guide', 0)}/{mean('guide', 1)}" if guided else ""))
    closed_rows = [r for r in rows if r["closed"]]
    for better, word in ((True, "more"), (False, "less")):
        sel = [(r["shape"], r["variant"]) for r in rows
               if (r["auto"][1] > r["nodip"][1] + 1e-9 if better else r["auto"][1] < r["nodip"][1] - 1e-9)]
        print(f"clouds where sne auto is {word} consistent than without the dipole step: {len(sel)} {sel}")
    print(f"mean consistent %: auto {100 * np.mean([r['auto'][1] for r in rows]):.2f}, "
          f"without the dipole step {100 * np.mean([r['nodip'][1] for r in rows]):.2f}")
    for key in ("auto",) + (("guide",) if guided else ()):
        worse = [(r["shape"], r["variant"]) for r in rows if r["o3d"] is not None and r[key][1] < r["o3d"][1] - 1e-9]
        print(f"clouds where sne {key} is less consistent than Open3D: {len(worse)} {worse}")
    if guided:
        for better, name in ((True, "more"), (False, "less")):
            sel = [(r["shape"], r["variant"]) for r in rows
                   if (r["guide"][1] > r["auto"][1] + 1e-9 if better else r["guide"][1] < r["auto"][1] - 1e-9)]
            print(f"clouds where auto+guide is {name} consistent than auto: {len(sel)} {sel}")
    not_out = [(r["shape"], r["variant"], round(100 * r["auto"][0], 2)) for r in closed_rows if r["auto"][0] < 0.5]
    print(f"closed clouds that sne auto left mostly inward: {not_out}")
    tpp = np.array([r["t_auto"] / r["n"] for r in rows])
    print(f"sne auto time per point: median {np.median(tpp) * 1e6:.2f} us, max {tpp.max() * 1e6:.2f} us "
          f"({tpp.max() / np.median(tpp):.2f}x the median)")


def speed(args):
    sizes = [int(s) for s in args.speed.split(",") if s]
    print(f"\nspeed (s; sne best of 2, Open3D one run, killed after {args.o3d_speed_timeout} s), k={args.k}, "
          f"input sne PCA k=30:")
    print(f"{'cloud':22s} {'points':>9s} {'sne auto':>9s} {'sne mst':>9s} {'open3d':>9s} {'o3d/auto':>9s}")
    for size in sizes:
        for label, make in (("sphere", lambda m: sample_analytic("sphere", m, 0)),
                            ("box_with_hole", lambda m: box_with_hole(m, 0))):
            p, truth = make(size)
            n = classical_normals(p, "pca", k=30).astype(np.float32)
            t_auto = min(timed(sne.orient_normals, p, n, k=args.k)[1] for _ in range(2))
            t_mst = min(timed(sne.orient_normals, p, n, method="mst", k=args.k)[1] for _ in range(2))
            out = sne.orient_normals(p, n, k=args.k)
            acc = float(np.mean(np.einsum("ij,ij->i", out, truth) > 0))
            o3, t3 = open3d_orient(p, n, args.k, args.o3d_speed_timeout)
            t3s = f"{t3:9.2f}" if t3 is not None else f">{args.o3d_speed_timeout:<8.0f}"
            ratio = f"{t3 / t_auto:8.1f}x" if t3 is not None else f">{args.o3d_speed_timeout / t_auto:7.0f}x"
            acc3 = f"{100 * np.mean(np.einsum('ij,ij->i', o3, truth) > 0):.2f}" if o3 is not None else "-"
            print(f"{label:22s} {size:9d} {t_auto:9.3f} {t_mst:9.3f} {t3s} {ratio}   "
                  f"(outward %: sne {100 * acc:.2f}, o3d {acc3})", flush=True)


def thin_plate(n, rng, half=(0.5, 0.4, 0.0005)):
    """Area-uniform sample of a closed 1 x 0.8 x 0.001 plate with outward normals: at 1M points
    its faces are ~1 spacing apart, so nearly every point is a wall point (the wall rules and
    the seam check run: orientation's largest memory per point)."""
    rng = np.random.default_rng(rng)
    ext = np.asarray(half)
    faces = [(axis, sign) for axis in range(3) for sign in (-1.0, 1.0)]
    areas = np.array([4 * np.prod(np.delete(ext, axis)) for axis, _ in faces])
    pts, nrm = [], []
    for (axis, sign), m in zip(faces, rng.multinomial(n, areas / areas.sum())):
        q = rng.uniform(-ext, ext, (m, 3))
        q[:, axis] = sign * ext[axis]
        nr = np.zeros((m, 3))
        nr[:, axis] = sign
        pts.append(q)
        nrm.append(nr)
    return np.vstack(pts).astype(np.float32), np.vstack(nrm).astype(np.float32)


_MEMORY_CLOUDS = {"sphere": lambda m: sample_analytic("sphere", m, 0), "box_with_hole": lambda m: box_with_hole(m, 0),
                  "thin_plate": lambda m: thin_plate(m, 0)}


def _peak_per_point(label: str, size: int, queue) -> None:
    """Child process: bytes a point of one sne auto call's peak RSS over what was held before."""
    import resource

    p, truth = _MEMORY_CLOUDS[label](size)
    # exact normals with random signs for the plate (PCA's smear its 1-spacing-thin faces)
    n = (truth * np.where(np.random.default_rng(0).random(size) < 0.5, -1, 1)[:, None]).astype(np.float32) \
        if label == "thin_plate" else classical_normals(p, "pca", k=30).astype(np.float32)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    sne.orient_normals(p, n)
    after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    queue.put((after - before) * 1024 / size)  # ru_maxrss is in KiB on Linux


def memory(args) -> int:
    from sne.orient import BYTES_PER_POINT

    print(f"\nmemory: peak RSS of one sne auto call beyond the process's before it, bytes a point "
          f"(sne.orient.BYTES_PER_POINT = {BYTES_PER_POINT}):")
    over = 0
    ctx = mp.get_context("spawn")
    for size in [int(s) for s in args.memory.split(",") if s]:
        for label in _MEMORY_CLOUDS:
            queue = ctx.Queue()
            child = ctx.Process(target=_peak_per_point, args=(label, size, queue))
            child.start()
            per_point = queue.get()
            child.join()
            over += per_point > BYTES_PER_POINT
            print(f"{label:22s} {size:9d} {per_point:7.0f} B/point"
                  f"{'   over BYTES_PER_POINT' if per_point > BYTES_PER_POINT else ''}", flush=True)
    return 1 if over else 0


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--meshes", default=None, help="folder of meshes (test split used); omit: analytic only")
    ap.add_argument("--points", type=int, default=10000)
    ap.add_argument("--split", default="test", help="comma-separated catalogue splits (test, val, train)")
    ap.add_argument("--seedbase", type=int, default=0, help="added to every cloud's seed")
    ap.add_argument("--k", type=int, default=10)
    ap.add_argument("--o3d-timeout", type=float, default=20.0)
    ap.add_argument("--speed", default="100000,1000000", help="comma-separated cloud sizes ('' to skip)")
    ap.add_argument("--o3d-speed-timeout", type=float, default=300.0)
    ap.add_argument("--skip-accuracy", action="store_true")
    ap.add_argument("--memory", default="", help="comma-separated cloud sizes for the peak-memory check ('' skips)")
    ap.add_argument("--input", choices=("pca", "sne"), default="pca",
                    help="unoriented input normals of the accuracy part: sne PCA k=30 or the sne model")
    args = ap.parse_args()
    print(f"sne {sne.__version__}, build {sne.build_info['threads']}, cpus {sne._validate.available_cpus()}")
    if not args.skip_accuracy:
        accuracy(args)
    if args.speed:
        speed(args)
    if args.memory:
        sys.exit(memory(args))


if __name__ == "__main__":
    main()
