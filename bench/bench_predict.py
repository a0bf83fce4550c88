"""Whole-cloud prediction benchmark: speed, peak memory, cover vs per-point accuracy.

    python bench/bench_predict.py [--weights PATH] [--threads 2] [--sizes 100000 1000000]
                                  [--budget 240] [--accuracy-n 20000] [--queries 500]

* Speed: seconds per 100k points in cover mode for each cloud size (a torus sampled
  with `sne.data.shapes`), each size in a fresh subprocess so its peak RSS is its own
  (`ru_maxrss`, which includes torch's CPU allocations). A run that would exceed
  `--budget` seconds is stopped there and its time extrapolated from the patches
  done (stated as "extrapolated" in the output); peak memory is then that of the
  partial run, whose accumulators and buffers are all allocated at the start.
* Per-point mode on `--per-point-subset` query points, extrapolated to the full cloud
  -> the cover's speed-up factor.
* Floors: Open3D PCA (KNN 30) if open3d imports, and sne PCA (k=30), same threads.
* Accuracy: RMS unoriented angle error (degrees) of cover and per-point mode on
  `--queries` points of a few analytic shapes (`--accuracy-n` points each, 0.5% noise).

Without --weights and without the shipped sne/weights/default.pt the model is a
RANDOMLY INITIALISED default-config SNETransformer: speed and memory are
representative, accuracy is not (the output says which model ran).
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SHAPES = ("sphere", "torus", "box", "cylinder", "sine_sheet")


class _Stop(Exception):
    pass


def _model(weights):
    import torch

    from sne.nn.checkpoint import DEFAULT_WEIGHTS, load_model
    from sne.nn.model import ModelConfig, SNETransformer

    if weights is None and DEFAULT_WEIGHTS.exists():
        weights = DEFAULT_WEIGHTS
    if weights is not None:
        model, meta = load_model(weights)
        return model, f"checkpoint {weights}"
    torch.manual_seed(0)
    return SNETransformer(ModelConfig()).eval(), "random-init default ModelConfig() (NOT trained)"


def _cloud(n, seed=0, noise=0.0):
    from sne.data.shapes import sample_analytic

    rng = np.random.default_rng(seed)
    pts, nrm = sample_analytic("torus", n, rng)
    if noise:
        pts = pts + rng.standard_normal(pts.shape).astype(np.float32) * noise
    return np.ascontiguousarray(pts, dtype=np.float32), nrm


def child(args) -> dict:
    """One measurement in this process; prints a JSON line."""
    import torch

    from sne.predict import predict_normals

    torch.set_num_threads(args.threads)
    model, which = _model(args.weights)
    pts, _ = _cloud(args.n)
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    res = {"n": args.n, "model": which, "threads": args.threads, "task": args.child}
    if args.child == "cover":
        t0 = time.perf_counter()
        state = {"done": 0, "total": 0}

        def progress(done, total):
            state.update(done=done, total=total)
            if time.perf_counter() - t0 > args.budget:
                raise _Stop

        try:
            _, info = predict_normals(pts, model=model, threads=args.threads, batch_size=args.batch_size,
                                      progress=progress, return_info=True)
            sec = info["seconds"]
            res.update(n_patches=info["n_patches"], seconds=sec, extrapolated=False)
        except _Stop:
            sec = (time.perf_counter() - t0) * state["total"] / max(state["done"], 1)
            res.update(n_patches=state["total"], patches_done=state["done"], seconds=sec, extrapolated=True)
    elif args.child == "per-point":
        q = np.random.default_rng(1).choice(args.n, args.subset, replace=False)
        t0 = time.perf_counter()
        predict_normals(pts, model=model, mode="per-point", query_indices=q, threads=args.threads,
                        batch_size=args.batch_size)
        sec = (time.perf_counter() - t0) * args.n / args.subset
        res.update(seconds=sec, extrapolated=True, subset=args.subset)
    elif args.child in ("open3d", "sne-pca"):
        if args.child == "open3d":
            import open3d as o3d

            pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts.astype(np.float64)))
            t0 = time.perf_counter()
            pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(30))
            sec = time.perf_counter() - t0
        else:
            from sne.classical import classical_normals

            t0 = time.perf_counter()
            classical_normals(pts, method="pca", k=30, workers=args.threads)
            sec = time.perf_counter() - t0
        res.update(seconds=sec, extrapolated=False)
    res["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    res["rss_before_mb"] = rss0
    res["s_per_100k"] = res["seconds"] * 1e5 / args.n
    print(json.dumps(res))
    return res


def run_child(task, n, args, extra=()):
    env = dict(os.environ, OMP_NUM_THREADS=str(args.threads), PYTHONPATH=str(ROOT))
    cmd = [sys.executable, __file__, "--child", task, "--n", str(n), "--threads", str(args.threads),
           "--budget", str(args.budget), "--batch-size", str(args.batch_size), "--subset", str(args.subset)]
    if args.weights:
        cmd += ["--weights", str(args.weights)]
    out = subprocess.run(cmd + list(extra), env=env, capture_output=True, text=True)
    if out.returncode != 0:
        print(out.stderr[-2000:], file=sys.stderr)
        return None
    return json.loads(out.stdout.strip().splitlines()[-1])


def accuracy(args):
    import torch

    from sne.data.shapes import sample_analytic
    from sne.predict import predict_normals

    torch.set_num_threads(args.threads)
    model, which = _model(args.weights)
    rows = []
    for i, name in enumerate(args.shapes):
        rng = np.random.default_rng(100 + i)
        pts, nrm = sample_analytic(name, args.accuracy_n, rng)
        pts = (pts + 0.005 * rng.standard_normal(pts.shape)).astype(np.float32)  # bbox diagonal is 1
        q = rng.choice(len(pts), args.queries, replace=False)
        res = {}
        for label, kw in (("cover", {}), ("cover-query", {"query_indices": q}),
                          ("per-point", {"mode": "per-point", "query_indices": q})):
            t0 = time.perf_counter()
            out = predict_normals(pts, model=model, threads=args.threads, batch_size=args.batch_size, **kw)
            sec = time.perf_counter() - t0
            if out.shape[0] != len(q):
                out = out[q]
            cos = np.clip(np.abs(np.sum(out * nrm[q], axis=1)), 0, 1)
            res[label] = (float(np.sqrt(np.mean(np.degrees(np.arccos(cos)) ** 2))), sec)
        rows.append((name, res))
    return rows, which


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--weights", default=None)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--sizes", type=int, nargs="*", default=[100_000, 1_000_000])
    ap.add_argument("--budget", type=float, default=240.0, help="seconds per cover run before extrapolating")
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--subset", type=int, default=200, help="query points for the per-point speed run")
    ap.add_argument("--accuracy-n", type=int, default=20000)
    ap.add_argument("--queries", type=int, default=500)
    ap.add_argument("--shapes", nargs="*", default=list(SHAPES))
    ap.add_argument("--skip-accuracy", action="store_true")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--n", type=int, default=0, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args)
        return

    print(f"# bench_predict: threads={args.threads} batch_size={args.batch_size}")
    for n in args.sizes:
        cov = run_child("cover", n, args)
        if cov is None:
            continue
        print(f"model: {cov['model']}")
        pp = run_child("per-point", n, args)
        o3 = run_child("open3d", n, args)
        pca = run_child("sne-pca", n, args)
        ex = f" (extrapolated from {cov['patches_done']}/{cov['n_patches']} patches)" if cov["extrapolated"] else ""
        print(f"N={n:,}: cover {cov['s_per_100k']:.2f} s/100k{ex}, {cov['n_patches']} patches, "
              f"peak RSS {cov['peak_rss_mb']:.0f} MB (before predict {cov['rss_before_mb']:.0f} MB)")
        if pp:
            print(f"  per-point {pp['s_per_100k']:.1f} s/100k (extrapolated from {pp['subset']} points) "
                  f"-> cover speed-up x{pp['seconds'] / cov['seconds']:.0f}")
        for lab, r in (("open3d PCA k=30", o3), ("sne PCA k=30", pca)):
            if r:
                print(f"  {lab}: {r['s_per_100k']:.3f} s/100k, peak RSS {r['peak_rss_mb']:.0f} MB")
    if not args.skip_accuracy:
        rows, which = accuracy(args)
        print(f"accuracy ({which}; {args.accuracy_n} pts/shape, 0.5% noise, {args.queries} queries): "
              "RMS angle error deg [seconds]")
        print("| shape | cover (whole cloud) | cover (query points only) | per-point | cover - per-point |")
        print("|---|---|---|---|---|")
        for name, r in rows:
            print(f"| {name} | {r['cover'][0]:.2f} [{r['cover'][1]:.1f}s] | {r['cover-query'][0]:.2f} "
                  f"[{r['cover-query'][1]:.1f}s] | {r['per-point'][0]:.2f} [{r['per-point'][1]:.1f}s] | "
                  f"{r['cover'][0] - r['per-point'][0]:+.2f} |")
        mean = {k: float(np.mean([r[k][0] for _, r in rows])) for k in ("cover", "cover-query", "per-point")}
        print(f"| mean | {mean['cover']:.2f} | {mean['cover-query']:.2f} | {mean['per-point']:.2f} | "
              f"{mean['cover'] - mean['per-point']:+.2f} |")


if __name__ == "__main__":
    main()
