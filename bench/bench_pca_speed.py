"""PCA normals: sne against Open3D, interleaved in one run, as a ratio table (issue 12).

    python bench/bench_pca_speed.py [--sizes 100000 1000000] [--ks 16 30] [--repeat 5]
                                    [--workers -1] [--pause /work/notes/training.pid]

Points: a uniformly sampled torus, shuffled (float32, as in bench_classical.py). Per
(N, k) both libraries run once to warm up, then `--repeat` times each, alternating
which goes first; the table shows median wall seconds, the throughput ratio
(Open3D time / sne time) and the median CPU seconds (user + sys of this process, all
threads) per call, which is less sensitive to other processes than wall time. Open3D's
time includes building its PointCloud from the float64 array; sne's includes the
boundary (`as_cloud`). The load average before and after each row is printed: on a
shared machine the ratio is the figure that means something.

Before the figures count: sne's normals must match a NumPy reference (brute-force
float64 kNN, `numpy.linalg.eigh`) on a random subset, and Open3D's normals.

`--pause FILE` sends SIGSTOP to the PID in FILE for the duration (SIGCONT on exit,
always): for the background training run on the dev machine.
"""
from __future__ import annotations

import argparse
import os
import resource
import signal
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sne.classical import classical_normals  # noqa: E402


def torus(n, rng, R=1.0, r=0.35):
    u, v = rng.uniform(0, 2 * np.pi, (2, n))
    p = np.column_stack([(R + r * np.cos(v)) * np.cos(u), (R + r * np.cos(v)) * np.sin(u), r * np.sin(v)])
    return p.astype(np.float32)


def cpu_s():
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def timed(fn):
    c0, t0 = cpu_s(), time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, cpu_s() - c0, out


def numpy_reference(p, k, rows):
    """PCA normals of `rows` by brute-force float64 kNN over all of `p` and eigh."""
    p64 = p.astype(np.float64)
    out = np.empty((len(rows), 3))
    for s in range(0, len(rows), 64):
        q = p64[rows[s:s + 64]]
        d2 = ((q[:, None, :] - p64[None]) ** 2).sum(-1)
        idx = np.argpartition(d2, k - 1, axis=1)[:, :k]
        nb = p64[idx]
        c = nb - nb.mean(1, keepdims=True)
        out[s:s + 64] = np.linalg.eigh(np.einsum("nki,nkj->nij", c, c))[1][:, :, 0]
    return out


def angles_deg(a, b):
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    b = b / np.linalg.norm(b, axis=1, keepdims=True)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), np.abs((a * b).sum(1))))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[100_000, 1_000_000])
    ap.add_argument("--ks", type=int, nargs="+", default=[16, 30])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--workers", type=int, default=-1)
    ap.add_argument("--pause", metavar="PIDFILE", help="SIGSTOP this PID while measuring (SIGCONT after)")
    args = ap.parse_args(argv)
    import open3d as o3d

    pid = int(Path(args.pause).read_text().split()[0]) if args.pause else None
    if pid:
        os.kill(pid, signal.SIGSTOP)
    try:
        return run(args, o3d)
    finally:
        if pid:
            os.kill(pid, signal.SIGCONT)


def run(args, o3d) -> int:
    rng = np.random.default_rng(0)
    print(f"open3d {o3d.__version__}; cores available {len(os.sched_getaffinity(0))}; repeat {args.repeat}; "
          f"workers {args.workers}")
    print(f"{'N':>9} {'k':>3} | {'Open3D s':>9} {'sne s':>7} {'ratio':>6} | {'Open3D cpu s':>12} {'sne cpu s':>9} "
          f"| {'load before/after':>17} | agreement p99 deg (NumPy, Open3D)")
    for n in args.sizes:
        p = torus(n, rng)
        p64 = p.astype(np.float64)
        rows = rng.choice(n, size=min(n, 256), replace=False)
        for k in args.ks:
            def run_o3d():
                pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p64))
                pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(k))
                return np.asarray(pc.normals)

            def run_sne():
                return classical_normals(p, "pca", k=k, workers=args.workers)

            load0 = os.getloadavg()[0]
            nb = run_o3d()
            ns = run_sne()
            # Only figures of agreeing outputs count.
            a_ref = np.percentile(angles_deg(ns[rows], numpy_reference(p, k, rows)), 99)
            a_o3d = np.percentile(angles_deg(ns, nb), 99)
            assert a_ref < 0.05, f"sne PCA disagrees with the NumPy reference: p99 {a_ref:.3f} deg"
            assert a_o3d < 0.5, f"sne PCA disagrees with Open3D: p99 {a_o3d:.3f} deg"
            t = {"o3d": [], "sne": []}
            c = {"o3d": [], "sne": []}
            for r in range(args.repeat):
                for name in (("sne", "o3d") if r % 2 == 0 else ("o3d", "sne")):
                    w, cpu, _ = timed(run_sne if name == "sne" else run_o3d)
                    t[name].append(w)
                    c[name].append(cpu)
            to, ts = float(np.median(t["o3d"])), float(np.median(t["sne"]))
            co, cs = float(np.median(c["o3d"])), float(np.median(c["sne"]))
            load1 = os.getloadavg()[0]
            print(f"{n:>9} {k:>3} | {to:9.3f} {ts:7.3f} {to / ts:6.2f} | {co:12.3f} {cs:9.3f} "
                  f"| {load0:8.2f}/{load1:<8.2f} | {a_ref:.4f}, {a_o3d:.4f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
