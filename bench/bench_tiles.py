"""Tiled (sne.tiles) against whole-cloud estimation: how close the model gets, and what
tiling costs PCA in time and peak memory.

    python bench/bench_tiles.py model [--n 50000] [--tiles 3]   # model: tiled vs whole, vs truth
    python bench/bench_tiles.py speed [--n 1000000] [--tile-size 25]  # PCA k=30, one subprocess each

`model`: analytic shapes (bounding-box diagonal 1) cut into a tiles x tiles grid; reports
the angle between tiled and whole-cloud normals (RMSE, max, share within 0.5 deg), the
same between two whole-cloud runs whose covers differ only by seed (the cover's own
variation), and each run's unoriented RMSE against the true normals. `speed`: a wavy 100 x 100 terrain
(cloud units) with UTM offsets, its normals by PCA k=30 in memory and tiled; each run in
its own process reading the cloud from a .npy, with seconds and peak RSS
(resource.getrusage ru_maxrss; "base" is a process that only loads the cloud) and the RSS
the estimate added above the loaded input (VmHWM after resetting it, Linux); the tiled
normals are compared bit for bit with the whole-cloud ones.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

import numpy as np

UTM = np.array([512345.0, 4512345.0, 231.0])


def angles(a, b):
    cos = np.abs(np.sum(np.asarray(a, np.float64) * np.asarray(b, np.float64), axis=1))
    return np.degrees(np.arccos(np.clip(cos, 0.0, 1.0)))


def terrain(n, seed=0):
    rng = np.random.default_rng(seed)
    xy = rng.random((n, 2)) * 100.0
    z = np.sin(xy[:, 0] / 6.0) * 2.0 + np.cos(xy[:, 1] / 4.0) + rng.normal(0.0, 0.02, n)
    return np.c_[xy, z] + UTM


def _status_mb(field):
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def _reset_peak():
    """Linux: reset VmHWM to the current RSS, so the peak measured is the estimate's."""
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
        return True
    except OSError:
        return False


def child(kind, src, tile_size, out):
    import resource

    import sne

    pts = np.load(src)  # (N, 3) float64: the input, without its generation's temporaries
    before = _status_mb("VmRSS")
    reset = _reset_peak()
    t0 = time.perf_counter()
    if kind == "base":  # the input alone
        print(json.dumps({"kind": kind, "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0}))
        return
    if kind == "whole":
        normals = sne.estimate_normals(pts, method="pca", k=30)
        info = {}
    else:
        normals, info = sne.estimate_normals(pts, method="pca", k=30, tile_size=tile_size, return_info=True)
    seconds = time.perf_counter() - t0
    np.save(out, normals)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    added = _status_mb("VmHWM") - before if reset else None
    print(json.dumps({"kind": kind, "seconds": seconds, "peak_rss_mb": rss, "rss_added_mb": added,
                      "n_tiles": info.get("n_tiles"),
                      "halo_points": info.get("halo_points"), "halo_max": info.get("halo_max"),
                      "seconds_halo": info.get("seconds_halo")}))


def speed(args):
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "cloud.npy"
        np.save(src, terrain(args.n))
        for kind in ("base", "whole", "tiled"):
            out = Path(tmp) / f"{kind}.npy"
            cmd = [sys.executable, __file__, "_child", kind, str(src), str(args.tile_size), str(out)]
            print(json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout), flush=True)
        print(f"identical: {np.array_equal(np.load(Path(tmp) / 'whole.npy'), np.load(Path(tmp) / 'tiled.npy'))}")


def model(args):
    import sne
    from sne.data.shapes import sample_analytic

    print("| shape | tiles | halo points | tiled vs whole: RMSE | max | <= 0.5 deg "
          "| whole seed 1 vs seed 0: RMSE | max | <= 0.5 deg | RMSE vs truth: whole | tiled |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for name in args.shapes:
        pts, truth = sample_analytic(name, args.n, np.random.default_rng(0))[:2]
        pts = np.asarray(pts, np.float64)
        whole = sne.estimate_normals(pts)
        span = np.ptp(pts[:, :2], axis=0).max()
        tiled, info = sne.estimate_normals(pts, tile_size=span / args.tiles * 1.0001, return_info=True)
        d = angles(whole, tiled)
        ds = angles(whole, sne.estimate_normals(pts, seed=1))  # the cover's own variation
        rw = np.sqrt(np.mean(angles(whole, truth) ** 2))
        rt = np.sqrt(np.mean(angles(tiled, truth) ** 2))
        print(f"| {name} | {info['n_tiles']} | {info['halo_points']} | {np.sqrt(np.mean(d**2)):.3f} | {d.max():.2f} "
              f"| {100 * np.mean(d <= 0.5):.2f} % | {np.sqrt(np.mean(ds**2)):.3f} | {ds.max():.2f} "
              f"| {100 * np.mean(ds <= 0.5):.2f} % | {rw:.3f} | {rt:.3f} |", flush=True)


def main():
    if len(sys.argv) > 1 and sys.argv[1] == "_child":
        kind, src, tile_size, out = sys.argv[2:6]
        return child(kind, src, float(tile_size), out)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("what", choices=("model", "speed"))
    ap.add_argument("--n", type=int, default=None)
    ap.add_argument("--tiles", type=int, default=3, help="model: tiles per side")
    ap.add_argument("--tile-size", type=float, default=25.0, help="speed: tile edge (the terrain is 100 x 100)")
    ap.add_argument("--shapes", nargs="+", default=["sine_sheet", "steps", "torus"])
    args = ap.parse_args()
    if args.what == "model":
        args.n = args.n or 50_000
        model(args)
    else:
        args.n = args.n or 1_000_000
        speed(args)


if __name__ == "__main__":
    main()
