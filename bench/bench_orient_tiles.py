"""Graph orientation on tiles (`sne.orient_tiles`) against the whole cloud's.

    python bench/bench_orient_tiles.py --meshes ../shared/data/meshes [--points 300000]
        [--sample 30000] [--tiles 2.5] [--split test] [--variants no_noise,...,scan] [--shapes box,round]
    python bench/bench_orient_tiles.py --skip-accuracy --memory 2000000 --memory-limit 700M

Accuracy: each cloud of the split (`sampling.shape_catalog(meshes, seed=0)`, the six PCPNet
variants and the virtual scan's surface points) is written to a PLY file and run through
`sne.estimate_normals_file(..., "pca", orient="auto")` twice: whole (the in-memory
orientation), and on tiles of (x extent / --tiles) with the sample capped at --sample points
(`ORIENT_SAMPLE`; the default, 1M, is the whole of these clouds). Reported: the fraction of
points whose normal has the ground truth's sign, as is ("out"), and up to one flip per
connected component of sne's k-NN graph ("cons"); the tiles' agreement with the whole run;
the wall times. Both runs read and write the files.

Memory (--memory N): a 2 x 2 x 0.6 box with a square through-hole of N points (PCA normals,
`orient="auto"`) under --memory-limit, in a fresh child process: its peak RSS
(`ru_maxrss`), whether it tiled, and the time. Exits 1 if the peak exceeds the limit.
"""
from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the checkout, not an installed sne
sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
from bench_orient import box_with_hole, scores, shape_source, variant_cloud  # noqa: E402

import sne  # noqa: E402
import sne.orient_tiles as orient_tiles  # noqa: E402
from sne import io as sio  # noqa: E402
from sne.data import sampling  # noqa: E402

VARIANTS = list(sampling.VARIANTS) + ["scan"]


def run_file(src, out, **kw):
    t0 = time.perf_counter()
    info = sne.estimate_normals_file(src, out, "pca", orient="auto", **kw)
    return sio.read_cloud(out).normals, info, time.perf_counter() - t0


def accuracy(args) -> None:
    cat = sampling.shape_catalog(args.meshes, seed=0)[args.split]
    shapes = set(args.shapes.split(",")) if args.shapes else None
    variants = args.variants.split(",")
    orient_tiles.ORIENT_SAMPLE = args.sample
    print(f"{args.points} points, sample {args.sample}, tile size = x extent / {args.tiles}; out / cons (%)")
    print(f"{'shape':16s} {'variant':20s} {'tiles':>5s} {'whole':>13s} {'tiles':>13s} {'agree':>6s} "
          f"{'t_whole':>7s} {'t_tiles':>7s}")
    rows = []
    work = tempfile.mkdtemp(prefix="bench_orient_tiles-")
    try:
        for si, (name, source) in enumerate(cat):
            if shapes is not None and name not in shapes:
                continue
            src = shape_source(source)
            for vi, variant in enumerate(VARIANTS):
                if variant not in variants:
                    continue
                p, truth, mask, _ = variant_cloud(src, variant, args.points, np.random.default_rng(1000 * si + vi))
                path = f"{work}/in.ply"
                sio.write_cloud(path, p)
                nw, _, tw = run_file(path, f"{work}/whole.ply")
                size = float(p[:, 0].max() - p[:, 0].min()) / args.tiles
                nt, info, tt = run_file(path, f"{work}/tiles.ply", tile_size=size)
                labels = sne.orient_normals(p, nw, method="mst", return_info=True)[1]["components"]
                w, t = scores(nw, truth, labels, mask), scores(nt, truth, labels, mask)
                agree = float(np.mean(np.einsum("ij,ij->i", nw[mask], nt[mask]) > 0))
                rows.append((w, t, tw, tt))
                print(f"{name:16s} {variant:20s} {info['n_tiles']:5d} {100 * w[0]:6.2f} {100 * w[1]:6.2f} "
                      f"{100 * t[0]:6.2f} {100 * t[1]:6.2f} {100 * agree:6.2f} {tw:7.2f} {tt:7.2f}", flush=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    w = np.array([[r[0][0], r[0][1]] for r in rows])
    t = np.array([[r[1][0], r[1][1]] for r in rows])
    print(f"mean over {len(rows)} clouds: whole {100 * w[:, 0].mean():.2f} / {100 * w[:, 1].mean():.2f}, "
          f"tiles {100 * t[:, 0].mean():.2f} / {100 * t[:, 1].mean():.2f}; tiles below whole by > 1 point "
          f"(out): {int(np.sum(t[:, 0] < w[:, 0] - 0.01))}, above by > 1 point: {int(np.sum(t[:, 0] > w[:, 0] + 0.01))}; "
          f"time tiles / whole: median {np.median([r[3] / r[2] for r in rows]):.2f}x")


def _memory_child(n: int, limit: str, queue) -> None:
    import resource

    work = tempfile.mkdtemp(prefix="bench_orient_tiles-mem-")
    try:
        p, truth = box_with_hole(n, 0)
        np.save(f"{work}/in.npy", p.astype(np.float64))
        del p
        before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
        t0 = time.perf_counter()
        info = sne.estimate_normals_file(f"{work}/in.npy", f"{work}/out.npy", "pca", orient="auto",
                                         memory_limit=limit)
        seconds = time.perf_counter() - t0
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
        got = sio.read_cloud(f"{work}/out.npy").normals
        out = float(np.mean(np.einsum("ij,ij->i", got, truth) > 0))
        queue.put((before, peak, info, seconds, out))
    finally:
        shutil.rmtree(work, ignore_errors=True)


def memory(args) -> int:
    limit = sne.tiles.parse_memory(args.memory_limit)
    bad = 0
    for n in (int(s) for s in args.memory.split(",")):
        queue = mp.get_context("spawn").Queue()
        proc = mp.get_context("spawn").Process(target=_memory_child, args=(n, args.memory_limit, queue))
        proc.start()
        before, peak, info, seconds, out = queue.get()
        proc.join()
        over = peak > limit
        bad += over
        print(f"box with hole {n:,} points, --memory-limit {args.memory_limit}: peak RSS {peak / 2**20:.0f} MiB "
              f"(before the call {before / 2**20:.0f} MiB), tiled {info['tiled']} ({info['n_tiles']} tiles), sample "
              f"{info.get('orient_sample', 0):,}, {seconds:.1f} s, outward {100 * out:.2f} %"
              f"{'  OVER THE LIMIT' if over else ''}", flush=True)
    return 1 if bad else 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--meshes", default=os.environ.get("SNE_MESHES", "../shared/data/meshes"))
    ap.add_argument("--points", type=int, default=300_000)
    ap.add_argument("--sample", type=int, default=30_000)
    ap.add_argument("--tiles", type=float, default=2.5, help="tile size = the cloud's x extent / this")
    ap.add_argument("--split", default="test")
    ap.add_argument("--shapes", default="", help="comma-separated shape names (default: all of the split)")
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--skip-accuracy", action="store_true")
    ap.add_argument("--memory", default="", help="comma-separated point counts")
    ap.add_argument("--memory-limit", default="700M")
    args = ap.parse_args()
    if not args.skip_accuracy:
        accuracy(args)
    return memory(args) if args.memory else 0


if __name__ == "__main__":
    sys.exit(main())
