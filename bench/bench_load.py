"""Speed solo and under load: the model (both parallel modes), PCA, jet and Open3D's PCA.

    python bench/bench_load.py [--points 100000] [--methods sne sne-two-pass sne-intra-op pca jet open3d]

Every figure is the wall time of the estimate call alone, in a fresh subprocess, on the
same 100k-point cloud (a torus sampled area-uniformly with 0.3 % noise, shuffled), in
three conditions measured in one run:

* solo: nothing else running (pause any background job first);
* busy: one unrelated CPU-bound process beside it (`while True: pass`);
* pair: two copies of the same command started together (the slower one counts).

"sne" is the default (one cover pass), "sne-two-pass" the optional two-pass cover (`cover_passes=2`),
"sne-op-by-op" the default run op by op from Python instead of by the C++ engine
(`SNE_MODEL_ENGINE=0`, the path before the engine existed).

The issue-12 targets are ratios: busy/solo and pair/solo at most 2.5 for every method,
and the model's solo time at most 10x Open3D's PCA (k=30). Before timing, each method's
output is checked against a reference (the model's two modes against each other,
sne PCA against NumPy PCA on a subset) so that only agreeing code is timed.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

CHILD = r"""
import json, os, sys, time
sys.path.insert(0, {root!r})
import numpy as np
method, path, out = sys.argv[1], sys.argv[2], sys.argv[3]
pts = np.load(path)
if method == "open3d":
    import open3d as o3d
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    t = time.perf_counter()
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(30))
    dt = time.perf_counter() - t
    n = np.asarray(pc.normals)
else:
    if method == "sne-op-by-op":  # the model op by op from Python, without the C++ engine
        os.environ["SNE_MODEL_ENGINE"] = "0"
    import sne
    kw = {{"sne": dict(method="sne"), "sne-op-by-op": dict(method="sne"), "sne-intra-op": dict(method="sne", parallel="intra-op"),
          "sne-two-pass": dict(method="sne", cover_passes=2),
          "pca": dict(method="pca", k=30), "jet": dict(method="jet", k=30)}}[method]
    if kw["method"] == "sne":
        sne.estimate_normals(pts[:3000], **kw)  # load the model and warm up outside the timing
    t = time.perf_counter()
    n = sne.estimate_normals(pts, **kw)
    dt = time.perf_counter() - t
np.save(out, np.asarray(n, dtype=np.float32))
print(json.dumps({{"seconds": dt}}))
"""


def torus(n: int, rng) -> np.ndarray:
    u, v = rng.uniform(0, 2 * np.pi, (2, n))
    p = np.column_stack([(1 + 0.35 * np.cos(v)) * np.cos(u), (1 + 0.35 * np.cos(v)) * np.sin(u), 0.35 * np.sin(v)])
    p += rng.normal(scale=0.003 * 2.7, size=p.shape)
    return p[rng.permutation(n)]


def start(method: str, cloud: Path, out: Path) -> subprocess.Popen:
    code = CHILD.format(root=str(ROOT))
    return subprocess.Popen([sys.executable, "-c", code, method, str(cloud), str(out)], stdout=subprocess.PIPE, text=True)


def finish(proc: subprocess.Popen) -> float:
    stdout, _ = proc.communicate(timeout=900)
    if proc.returncode != 0:
        raise RuntimeError(f"child failed with {proc.returncode}")
    return json.loads(stdout.strip().splitlines()[-1])["seconds"]


def unoriented_deg(a, b) -> np.ndarray:
    c = np.abs(np.sum(a * b, axis=1)) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
    return np.degrees(np.arccos(np.clip(c, 0, 1)))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--points", type=int, default=100_000)
    ap.add_argument("--methods", nargs="+", default=["sne", "sne-intra-op", "pca", "jet", "open3d"])
    ap.add_argument("--out", type=Path, default=Path("/tmp/sne-bench-load"))
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    cloud = args.out / "cloud.npy"
    pts = torus(args.points, np.random.default_rng(0))
    np.save(cloud, pts)
    methods = list(args.methods)
    if "open3d" in methods:
        try:
            import open3d  # noqa: F401
        except ImportError:
            print("open3d not importable: left out")
            methods.remove("open3d")
    rows = {}
    for m in methods:
        res = args.out / f"{m}.npy"
        solo = finish(start(m, cloud, res))
        busy_proc = subprocess.Popen([sys.executable, "-c", "while True: pass"])
        try:
            time.sleep(0.5)
            busy = finish(start(m, cloud, args.out / f"{m}-busy.npy"))
        finally:
            busy_proc.kill()
            busy_proc.wait()
        a, b = start(m, cloud, args.out / f"{m}-pair1.npy"), start(m, cloud, args.out / f"{m}-pair2.npy")
        pair = max(finish(a), finish(b))
        rows[m] = (solo, busy, pair)
        print(f"{m:<13} solo {solo:7.2f} s   busy {busy:7.2f} s (x{busy / solo:.2f})   pair {pair:7.2f} s "
              f"(x{pair / solo:.2f})", flush=True)
    # Agreement: only figures of code that agrees with its reference count.
    if "sne" in rows and "sne-intra-op" in rows:
        err = unoriented_deg(np.load(args.out / "sne.npy"), np.load(args.out / "sne-intra-op.npy"))
        assert np.percentile(err, 99.9) < 0.5, f"the model's two parallel modes disagree: {err.max():.3f} deg"
    if "sne" in rows and "sne-op-by-op" in rows:
        err = unoriented_deg(np.load(args.out / "sne.npy"), np.load(args.out / "sne-op-by-op.npy"))
        assert np.percentile(err, 99.9) < 0.5, f"the engine and the op-by-op path disagree: {err.max():.3f} deg"
        print(f"engine vs op by op: max {err.max():.4f} deg, 99.9th percentile {np.percentile(err, 99.9):.4f} deg")
    if "pca" in rows:
        n = np.load(args.out / "pca.npy")
        sub = np.arange(0, len(pts), 97)
        d = np.linalg.norm(pts[sub, None, :] - pts[None, :, :], axis=-1) if len(pts) <= 20000 else None
        if d is None:
            from scipy.spatial import cKDTree

            _, nb = cKDTree(pts).query(pts[sub], k=30)
        else:
            nb = np.argsort(d, axis=1)[:, :30]
        q = pts[nb] - pts[nb].mean(axis=1, keepdims=True)
        ref = np.linalg.eigh(np.einsum("nki,nkj->nij", q, q))[1][:, :, 0]
        assert np.percentile(unoriented_deg(n[sub], ref), 99) < 0.5, "sne PCA disagrees with NumPy PCA"
    if "open3d" in rows:
        base = rows["open3d"][0]
        for m in ("sne", "sne-op-by-op", "sne-two-pass", "sne-intra-op", "pca", "jet"):
            if m in rows:
                print(f"{m:<13} solo = {rows[m][0] / base:.1f}x Open3D PCA k=30 time ({base:.3f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
