"""Poisson reconstruction quality: `sne reconstruct`'s pipeline against an Open3D-only one.

    python bench/bench_reconstruct.py --meshes ../shared/data/meshes [--points 30000]
        [--depth 8] [--trim 0.02] [--variants low_noise,med_noise,high_noise]
        [--shapes ballA,decimated-max,horse_quad,analytic_box,analytic_ellipsoid,analytic_torus]
        [--o3d-timeout 60] [--samples 100000] [--trim-distance 3] [--pipelines sne,sne_pca,o3d,truth]
        [--json out.json]

Clouds: closed shapes of the held-out test split (`sampling.shape_catalog(meshes, seed=0)["test"]`:
meshes normalised to a unit bounding-box diagonal, and analytic shapes, also diagonal 1) in
the PCPNet noise variants (`sampling.make_variant`; "scan" is the virtual scanner, whose
sensor positions sne uses, as `sne reconstruct --viewpoint` would). The thin-walled test meshes
(box, round) are left out by default: no method orients them at these sizes (RESULTS.md,
Orientation), so their meshes say nothing about the pipelines.

Pipelines, all meshed by the same `sne.reconstruct.poisson_mesh` (screened Poisson through
Open3D, same depth, same density and distance trims), so only normals and orientation differ:
    sne      `sne.reconstruct.oriented_normals` (the default model, oriented auto over a PCA
             guide), i.e. `sne reconstruct IN -o OUT --depth D --trim Q --trim-distance C`
    sne_pca  the same with `--method pca` (sne PCA, k=30, oriented auto)
    o3d      Open3D `estimate_normals(KNN 30)` + `orient_normals_consistent_tangent_plane(10)`
             (in a child process, killed after --o3d-timeout s)
    truth    the exact oriented normals (a floor: what Poisson does with perfect normals)
    sne_noguide  (diagnostic, not by default) the model's normals oriented auto on their own

Metric: symmetric Chamfer distance between the reconstructed mesh and the true surface, both
sampled area-uniformly (--samples points each): CD = (mean d(rec -> true) + mean d(true -> rec)) / 2,
in units of the true bounding-box diagonal (x 1e-3 in the table). Also per pipeline: the
one-sided terms (acc: rec -> true, spurious surface; comp: true -> rec, holes), the % of
oriented input normals that point outward, and the unoriented mean angle error (deg).
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the checkout, not an installed sne

import numpy as np  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402

import sne  # noqa: E402
from sne.data import sampling, scanner  # noqa: E402
from sne.data.shapes import sample_analytic, sample_triangles  # noqa: E402
from sne.reconstruct import oriented_normals, poisson_mesh  # noqa: E402

DEFAULT_SHAPES = "ballA,decimated-max,horse_quad,analytic_box,analytic_ellipsoid,analytic_torus"
PIPELINES = ("sne", "sne_pca", "o3d", "truth")
ALL_PIPELINES = PIPELINES + ("sne_noguide",)


def _o3d_child(conn, points, knn, orient_k):
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn))
    pc.orient_normals_consistent_tangent_plane(orient_k)
    conn.send(np.asarray(pc.normals, dtype=np.float32))
    conn.close()


def open3d_normals(points, timeout, knn=30, orient_k=10):
    """Open3D's estimate + orient in a child (spawned: torch's and Open3D's OpenMP do not
    survive a fork), killed after `timeout` s; None then."""
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_o3d_child, args=(child, points, knn, orient_k))
    proc.start()
    child.close()
    out = parent.recv() if parent.poll(timeout) else None
    if out is None:
        proc.kill()
    proc.join()
    return out


def sample_mesh_surface(vertices, faces, n, rng):
    if len(faces) == 0:
        return np.zeros((0, 3))
    return sample_triangles(vertices, faces, n, rng)[0].astype(np.float64)


def chamfer(rec_pts, true_pts, true_tree, diag):
    """(CD, acc, comp) in units of `diag`; inf when the mesh is empty."""
    if len(rec_pts) == 0:
        return float("inf"), float("inf"), float("inf")
    acc = float(true_tree.query(rec_pts, workers=-1)[0].mean()) / diag
    comp = float(cKDTree(rec_pts).query(true_pts, workers=-1)[0].mean()) / diag
    return 0.5 * (acc + comp), acc, comp


def load_sources(meshes, names):
    cat = dict(sampling.shape_catalog(meshes, seed=0)["test"]) if meshes else {}
    out = []
    for name in names:
        if name.startswith("analytic_"):
            out.append((name, name[len("analytic_"):]))
            continue
        if name not in cat:
            raise SystemExit(f"{name}: not a test-split mesh under {meshes} (have: {', '.join(cat)})")
        v, f = sampling.load_mesh(cat[name])
        out.append((name, (sampling.normalize_vertices(v), f)))
    return out


def truth_sampler(src):
    if isinstance(src, str):
        return lambda n, rng: sample_analytic(src, n, rng)[0].astype(np.float64)
    v, f = src
    return lambda n, rng: sample_mesh_surface(v, f, n, rng)


def run_cloud(name, src, variant, args, seed):
    rng = np.random.default_rng(seed)
    viewpoint = None
    if variant == "scan":
        s = scanner.scan(src, args.points, rng)
        p, truth = s.points, s.normals
        viewpoint = s.origins[s.view]
        on_surface = (s.flags == scanner.SURFACE) & (np.linalg.norm(truth, axis=1) > 0.5)
    else:
        p, truth = sampling.make_variant(src, variant, args.points, rng)
        on_surface = np.ones(len(p), dtype=bool)
    true_pts = truth_sampler(src)(args.samples, np.random.default_rng(seed + 1))
    diag = float(np.linalg.norm(true_pts.max(axis=0) - true_pts.min(axis=0)))
    tree = cKDTree(true_pts)
    rows = {}
    for pipe in args.pipelines:
        t0 = time.perf_counter()
        if pipe == "truth":
            oriented = truth
        elif pipe == "o3d":
            oriented = open3d_normals(p, args.o3d_timeout)
            if oriented is None:
                rows[pipe] = None
                continue
        elif pipe == "sne_noguide":
            oriented = sne.orient_normals(p, sne.estimate_normals(p), viewpoint=viewpoint)
        else:
            oriented = oriented_normals(p, "sne" if pipe == "sne" else "pca", viewpoint=viewpoint)
        t_normals = time.perf_counter() - t0
        v, f = poisson_mesh(p, oriented, depth=args.depth, trim_quantile=args.trim, trim_distance=args.trim_distance)
        rec = sample_mesh_surface(v, f, args.samples, np.random.default_rng(seed + 2))
        cd, acc, comp = chamfer(rec, true_pts, tree, diag)
        m = on_surface
        dot = np.einsum("ij,ij->i", oriented[m].astype(np.float64), truth[m].astype(np.float64))
        dot /= np.linalg.norm(oriented[m], axis=1) * np.linalg.norm(truth[m], axis=1)
        rows[pipe] = {"cd": cd, "acc": acc, "comp": comp, "outward": float(np.mean(dot > 0)),
                      "angle": float(np.degrees(np.arccos(np.clip(np.abs(dot), 0, 1))).mean()),
                      "t_normals": t_normals, "faces": int(len(f))}
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--meshes", default=None, help="folder of meshes (test split); omit: analytic shapes only")
    ap.add_argument("--shapes", default=None, help=f"comma-separated (default {DEFAULT_SHAPES})")
    ap.add_argument("--variants", default="low_noise,med_noise,high_noise")
    ap.add_argument("--points", type=int, default=30000)
    ap.add_argument("--depth", type=int, default=8)
    ap.add_argument("--trim", type=float, default=0.02)
    ap.add_argument("--trim-distance", type=float, default=3.0, help="poisson_mesh trim_distance (0: off)")
    ap.add_argument("--pipelines", default=",".join(PIPELINES), help=f"comma-separated of {', '.join(ALL_PIPELINES)}")
    ap.add_argument("--samples", type=int, default=100000, help="surface samples per side for the Chamfer distance")
    ap.add_argument("--o3d-timeout", type=float, default=60.0)
    ap.add_argument("--json", default=None, help="also write the rows here")
    args = ap.parse_args()
    names = (args.shapes or DEFAULT_SHAPES).split(",")
    if not args.meshes:
        names = [s for s in names if s.startswith("analytic_")]
    variants = [v for v in args.variants.split(",") if v]
    args.pipelines = [p for p in args.pipelines.split(",") if p]
    if "o3d" not in args.pipelines or any(p not in ALL_PIPELINES for p in args.pipelines):
        raise SystemExit(f"--pipelines: a comma-separated subset of {', '.join(ALL_PIPELINES)} with o3d")
    print(f"sne {sne.__version__} ({sne.__file__}), {args.points} points, Poisson depth {args.depth}, "
          f"trim {args.trim}, trim distance {args.trim_distance}, {args.samples} samples a side; CD x1e-3 of the bbox diagonal "
          f"[acc/comp], outward %, angle deg")
    print(f"{'shape':20s} {'variant':11s} " + " ".join(f"{p:>27s}" for p in args.pipelines))
    results = []
    for si, (name, src) in enumerate(load_sources(args.meshes, names)):
        for vi, variant in enumerate(variants):
            rows = run_cloud(name, src, variant, args, seed=1000 * si + vi)
            results.append({"shape": name, "variant": variant, **rows})

            def fmt(r):
                if r is None:
                    return f"{'timeout':>27s}"
                return f"{1e3 * r['cd']:6.2f} [{1e3 * r['acc']:5.2f}/{1e3 * r['comp']:5.2f}] " \
                       f"{100 * r['outward']:5.1f} {r['angle']:4.1f}"

            print(f"{name:20s} {variant:11s} " + " ".join(fmt(rows[p]) for p in args.pipelines), flush=True)
    ours = [p for p in args.pipelines if p.startswith("sne")]
    print("\nper variant, mean CD x1e-3 (clouds where o3d finished); below o3d = clouds with a lower CD than o3d:")
    for variant in variants:
        sel = [r for r in results if r["variant"] == variant and r["o3d"] is not None]
        means = "  ".join(f"{p} {1e3 * np.mean([r[p]['cd'] for r in sel]):6.2f}" for p in args.pipelines) \
            if sel else "-"
        wins = "  ".join(f"{p} {sum(r[p]['cd'] < r['o3d']['cd'] for r in sel)}/{len(sel)}" for p in ours)
        print(f"  {variant:11s} {means}   below o3d: {wins}")
    losses = [(r["shape"], r["variant"], p) for r in results for p in ours
              if r["o3d"] is not None and r[p]["cd"] >= r["o3d"]["cd"]]
    print(f"clouds where an sne pipeline is not below o3d: {len(losses)} {losses}")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
