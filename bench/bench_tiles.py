"""Tiled (sne.tiles) against whole-cloud estimation: how close the model gets, and what
tiling costs PCA in time and peak memory.

    python bench/bench_tiles.py model [--n 50000] [--tiles 3]   # model: tiled vs whole, vs truth
    python bench/bench_tiles.py speed [--n 1000000] [--tile-size 25]  # PCA k=30, one subprocess each
    python bench/bench_tiles.py scene --n 20000000 --out data/scene20m.las   # a generated LAS scene
    python bench/bench_tiles.py stream --src data/scene20m.las --memory-limit 1G  # out of core, PCA k=30
    python bench/bench_tiles.py cut --src data/scene20m.las --n 2000000 [--tile-size S]  # fits: whole vs tiled
    python bench/bench_tiles.py model-stream --n 3000000 --tiles 3   # the model from a file, >= 8 tiles
    python bench/bench_tiles.py dask --src data/cut.las --tile-size S   # 2 workers x 1 thread vs 1 x 2
    python bench/bench_tiles.py passes --src data/cut.las   # CPU of the bounds, bucketing and output passes

`model`: analytic shapes (bounding-box diagonal 1) cut into a tiles x tiles grid; reports
the angle between tiled and whole-cloud normals (RMSE, max, share within 0.5 deg), the
same between two whole-cloud runs whose covers differ only by seed (the cover's own
variation), and each run's unoriented RMSE against the true normals. `speed`: a wavy 100 x 100 terrain
(cloud units) with UTM offsets, its normals by PCA k=30 in memory and tiled; each run in
its own process reading the cloud from a .npy, with seconds and peak RSS
(resource.getrusage ru_maxrss; "base" is a process that only loads the cloud) and the RSS
the estimate added above the loaded input (VmHWM after resetting it, Linux); the tiled
normals are compared bit for bit with the whole-cloud ones.

`scene`: terrain (a wavy 400 m x 400 m ground, UTM offsets) with 60 box buildings (walls
and roofs), generated and written in chunks (never whole), as LAS with intensity and
classification. `stream`, `cut`, `model-stream`, `dask`: each estimate is `sne estimate` in
its own process, measured with os.wait4 (wall seconds, CPU seconds, peak RSS); `cut` writes
an x-y window of the scene holding about `--n` points, runs it whole and with tiles, and
compares the normals bit for bit; `model-stream` runs the shipped model whole and with
tiles from a .npy (a terrain whose true normals are known) and reports the angles between
them and against the truth; `dask` runs a file tiled in one process with 2 threads and on
`--dask local:2` (2 processes x 1 thread), and times empty Dask tasks for the per-task cost.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

# The checkout's sne, not an installed copy (the children run `python -m sne` from the checkout root).
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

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


def scene_chunk(rng, m, buildings, extent=400.0):
    """m points of the scene (extent x extent m): 75 % ground, 25 % on building walls and
    roofs, 1 cm noise, in random order; and their true normals."""
    n_ground = int(m * 0.75)
    xy = rng.random((n_ground, 2)) * extent
    gz = 3.0 * np.sin(xy[:, 0] / 40.0) + 2.0 * np.cos(xy[:, 1] / 25.0)
    gn = np.c_[-3.0 / 40.0 * np.cos(xy[:, 0] / 40.0), 2.0 / 25.0 * np.sin(xy[:, 1] / 25.0), np.ones(n_ground)]
    nb = m - n_ground
    x0, y0, w, d, h, base = buildings[rng.integers(0, len(buildings), nb)].T
    face = rng.integers(0, 5, nb)  # 0, 1: walls x = const; 2, 3: walls y = const; 4: roof
    u, v = rng.random(nb), rng.random(nb)
    x = np.select([face == 0, face == 1], [x0, x0 + w], x0 + u * w)
    y = np.select([face == 2, face == 3, face < 2], [y0, y0 + d, y0 + u * d], y0 + v * d)
    z = np.where(face == 4, base + h, base + v * h)
    bn = np.zeros((nb, 3))
    bn[face < 2, 0] = 1.0
    bn[(face == 2) | (face == 3), 1] = 1.0
    bn[face == 4, 2] = 1.0
    p = np.concatenate([np.c_[xy, gz], np.c_[x, y, z]])
    n = np.concatenate([gn / np.linalg.norm(gn, axis=1, keepdims=True), bn])
    p += rng.normal(0.0, 0.01, p.shape)
    order = rng.permutation(m)
    return p[order] + UTM, n[order]


def _buildings(rng, count=60, extent=400.0):
    w, d = rng.uniform(8, 30, count), rng.uniform(8, 30, count)
    x0, y0 = rng.uniform(0.02, 0.9, count) * extent, rng.uniform(0.02, 0.9, count) * extent
    h = rng.uniform(6, 25, count)
    base = 3.0 * np.sin(x0 / 40.0) + 2.0 * np.cos(y0 / 25.0) - 2.0
    return np.c_[x0, y0, w, d, h, base]


def scene(args):
    import laspy

    rng = np.random.default_rng(0)
    buildings = _buildings(rng)
    header = laspy.LasHeader(point_format=1, version="1.2")
    header.scales = np.array([0.001, 0.001, 0.001])
    header.offsets = np.floor(UTM)
    step = 1_000_000
    with laspy.open(args.out, mode="w", header=header) as w:
        for s in range(0, args.n, step):
            m = min(step, args.n - s)
            p, _ = scene_chunk(rng, m, buildings)
            rec = laspy.ScaleAwarePointRecord.zeros(m, header=header)
            rec.x, rec.y, rec.z = p[:, 0], p[:, 1], p[:, 2]
            rec.intensity = rng.integers(0, 65535, m, dtype=np.uint16)
            rec.classification = np.where(p[:, 2] - UTM[2] > 6.0, 6, 2).astype(np.uint8)
            w.write_points(rec)
    print(f"wrote {args.n:,} points to {args.out}")


def _peak_child(args_list):
    """`sne estimate ARGS` in a fresh child process: its wall and CPU seconds, peak RSS (MB),
    summary line, and the seconds at which each stage line (reading, bucketing, first
    tile, writing) appeared on its stderr."""
    code = ("import json, resource, subprocess, sys, time\n"
            "t0 = time.perf_counter()\n"
            "p = subprocess.Popen([sys.executable, '-m', 'sne', 'estimate', *sys.argv[1:]], stderr=subprocess.PIPE,\n"
            "                     stdout=subprocess.DEVNULL, text=True)\n"
            "lines, stages = [], {}\n"
            "for ln in p.stderr:\n"
            "    lines.append(ln.rstrip())\n"
            "    for key in ('reading', 'bucketing', 'tile 1/', 'writing'):\n"
            "        if ln.startswith('sne estimate: ' + key):\n"
            "            stages.setdefault(key.strip(' 1/'), round(time.perf_counter() - t0, 2))\n"
            "rc = p.wait()\n"
            "u = resource.getrusage(resource.RUSAGE_CHILDREN)\n"
            "print(json.dumps({'rc': rc, 'wall_s': round(time.perf_counter() - t0, 2),\n"
            "  'cpu_s': round(u.ru_utime + u.ru_stime, 2), 'peak_rss_mb': round(u.ru_maxrss / 1024.0, 1),\n"
            "  'stages_s': stages, 'summary': [ln for ln in lines if ' points in ' in ln][-1:],\n"
            "  'err': '\\n'.join(lines[-20:])}))\n")
    res = subprocess.run([sys.executable, "-c", code, *args_list], capture_output=True, text=True, check=True)
    out = json.loads(res.stdout)
    if out["rc"]:
        raise SystemExit(f"sne estimate {' '.join(args_list)} failed:\n{out['err']}")
    out.pop("err")
    return out


def stream(args):
    import os

    out = os.path.splitext(args.src)[0] + "_normals.las"
    r = _peak_child([args.src, "-o", out, "--method", "pca", "--k", "30", "--memory-limit", args.memory_limit])
    print(json.dumps(r), flush=True)
    if args.keep is False:
        os.unlink(out)


def _cut(src, n, out):
    """An x-y window of `src` (LAS) with about n points, in the scene's order."""
    import laspy

    with laspy.open(src) as r:
        total, hdr = r.header.point_count, r.header
        lo, hi = np.asarray(hdr.mins), np.asarray(hdr.maxs)
        side = np.sqrt(n / total) * (hi[:2] - lo[:2])
        x0 = lo[:2] + 0.5 * (hi[:2] - lo[:2]) - side / 2
        with laspy.open(out, mode="w", header=laspy.LasHeader(point_format=hdr.point_format, version=hdr.version)) as w:
            w.header.scales, w.header.offsets = hdr.scales, hdr.offsets
            for c in r.chunk_iterator(1_000_000):
                keep = (c.x >= x0[0]) & (c.x < x0[0] + side[0]) & (c.y >= x0[1]) & (c.y < x0[1] + side[1])
                w.write_points(c[np.asarray(keep)])


def cut(args):
    import os

    import sne.io as sio

    src = os.path.join(os.path.dirname(args.src) or ".", f"cut{args.n // 1000000}m.las")
    if not os.path.exists(src):
        _cut(args.src, args.n, src)
    whole, tiled = src[:-4] + "_whole.las", src[:-4] + "_tiled.las"
    common = ["--method", "pca", "--k", "30"]
    rows = []
    for rep in range(args.repeats):
        rows.append(("whole", _peak_child([src, "-o", whole, *common, "--memory-limit", "8G"])))
        rows.append(("tiled", _peak_child([src, "-o", tiled, *common, "--tile-size", str(args.tile_size)])))
    for kind, r in rows:
        print(kind, json.dumps(r), flush=True)
    a, b = sio.read_cloud(whole), sio.read_cloud(tiled)
    print(f"points {len(a):,}; identical normals: {np.array_equal(a.normals, b.normals)}; "
          f"identical points: {np.array_equal(a.points, b.points)}")
    for kind in ("whole", "tiled"):
        w = [r["wall_s"] for k, r in rows if k == kind]
        c = [r["cpu_s"] for k, r in rows if k == kind]
        print(f"{kind}: median wall {np.median(w):.2f} s, median cpu {np.median(c):.2f} s")


def model_stream(args):
    import os
    import tempfile

    with tempfile.TemporaryDirectory(dir=args.tmp) as tmp:
        rng = np.random.default_rng(1)
        side = np.sqrt(args.n / 20e6) * 400.0  # the 20M scene's density
        pts, truth = scene_chunk(rng, args.n, _buildings(rng, max(int(60 * (side / 400.0) ** 2), 4), side), side)
        src = os.path.join(tmp, "model.npy")
        np.save(src, pts)
        tile = side / args.tiles * 1.0001
        outs = {}
        for kind, extra in (("whole", ["--memory-limit", "16G"]), ("tiled", ["--tile-size", f"{tile:.6f}"])):
            out = os.path.join(tmp, f"{kind}.npy")
            r = _peak_child([src, "-o", out, "--threads", "2", *extra])
            print(kind, json.dumps(r), flush=True)
            outs[kind] = np.load(out)[:, 3:]
        d = angles(outs["whole"], outs["tiled"])
        print(f"points {len(pts):,}; tiled vs whole: RMSE {np.sqrt(np.mean(d**2)):.3f} deg, "
              f"<= 0.5 deg {100 * np.mean(d <= 0.5):.2f} %, max {d.max():.2f}")
        for kind in ("whole", "tiled"):
            e = angles(outs[kind], truth)
            print(f"{kind} vs truth: RMSE {np.sqrt(np.mean(e**2)):.3f} deg")


def passes(args):
    """Each serial pass of a streamed run alone, in this process (CPU and wall seconds)."""
    import os
    import tempfile

    from sne import tiles
    from sne._atomic import atomic_write
    from sne._validate import Frame
    from sne.io import stream as st

    src = st.open_source(args.src)
    c0, w0 = time.process_time(), time.perf_counter()
    n, _, lo, hi = tiles._bounds_pass(src, False)
    c1, w1 = time.process_time(), time.perf_counter()
    frame = Frame.fit(np.stack([lo, hi]))
    size = args.tile_size / frame.scale
    layout = tiles.grid_layout(frame.to_internal(lo[None])[0, :2], frame.to_internal(hi[None])[0, :2], size)
    out = os.path.join(args.tmp, "passes_out" + os.path.splitext(args.src)[1])
    with tempfile.TemporaryDirectory(dir=args.tmp) as work:
        tiles._bucket_pass(src, frame, layout, size, 4, work)
        c2, w2 = time.process_time(), time.perf_counter()
        with atomic_write(out) as fh:
            w = st.open_writer(out, fh, src, n, lo, hi)
            for ch in src.chunks(tiles._FILE_CHUNK):
                w.write(ch, np.zeros((len(ch), 3), np.float32))
            w.close()
        c3, w3 = time.process_time(), time.perf_counter()
    os.unlink(out)
    for name, c, w in (("bounds", c1 - c0, w1 - w0), ("bucketing", c2 - c1, w2 - w1), ("output", c3 - c2, w3 - w2)):
        print(f"{name}: cpu {c:.2f} s ({1e6 * c / n:.2f} us/point), wall {w:.2f} s, {n:,} points")


def _noop(x):
    return x


def dask_bench(args):
    import os

    import distributed

    out1, out2 = args.src[:-4] + "_t2.las", args.src[:-4] + "_dask.las"
    common = [args.src, "--method", args.method, "--tile-size", str(args.tile_size)]
    if args.method != "sne":
        common += ["--k", "30"]
    rows = []
    for rep in range(args.repeats):
        rows.append(("1 process x 2 threads", _peak_child([*common, "-o", out1, "--threads", "2"])))
        rows.append(("dask local:2 (2 x 1 thread)", _peak_child([*common, "-o", out2, "--dask", "local:2"])))
    for kind, r in rows:
        print(kind, json.dumps(r), flush=True)
    import filecmp

    print("identical outputs:", filecmp.cmp(out1, out2, shallow=False))
    os.unlink(out1)
    os.unlink(out2)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0",
                                  silence_logs=50) as cluster, distributed.Client(cluster) as client:
        for m in (200, 1000):
            t0 = time.perf_counter()
            fs = client.map(_noop, range(m), pure=False)
            client.gather(fs)
            dt = time.perf_counter() - t0
            print(f"{m} empty tasks on 2 workers: {dt:.2f} s, {1000 * dt / m:.2f} ms a task")


def main():
    if len(sys.argv) > 1 and sys.argv[1] == "_child":
        kind, src, tile_size, out = sys.argv[2:6]
        return child(kind, src, float(tile_size), out)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("what", choices=("model", "speed", "scene", "stream", "cut", "model-stream", "dask", "passes"))
    ap.add_argument("--out", default="data/scene20m.las")
    ap.add_argument("--src", default="data/scene20m.las")
    ap.add_argument("--memory-limit", default="1G")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--method", default="pca")
    ap.add_argument("--tmp", default="data")
    ap.add_argument("--keep", action="store_true")
    ap.add_argument("--n", type=int, default=None)
    ap.add_argument("--tiles", type=int, default=3, help="model: tiles per side")
    ap.add_argument("--tile-size", type=float, default=25.0, help="speed: tile edge (the terrain is 100 x 100)")
    ap.add_argument("--shapes", nargs="+", default=["sine_sheet", "steps", "torus"])
    args = ap.parse_args()
    if args.what == "scene":
        args.n = args.n or 20_000_000
        return scene(args)
    if args.what == "stream":
        return stream(args)
    if args.what == "cut":
        args.n = args.n or 2_000_000
        return cut(args)
    if args.what == "model-stream":
        args.n = args.n or 3_000_000
        return model_stream(args)
    if args.what == "dask":
        return dask_bench(args)
    if args.what == "passes":
        return passes(args)
    if args.what == "model":
        args.n = args.n or 50_000
        model(args)
    else:
        args.n = args.n or 1_000_000
        speed(args)


if __name__ == "__main__":
    main()
