"""Issue 10: where the model's error at sharp edges comes from, and whether the merge causes it.

    python bench/merge_modes.py [--meshes /work/shared/data/meshes] [--points 100000]
        [--variants no_noise low_noise med_noise] [--shapes chair_model idler_riser box round ...]
        [--weights sne/weights/default.pt] [--queries 5000]

For held-out (validation and test split) meshes, sampled as the benchmark samples them, the
shipped model is run in cover mode (as `sne estimate` runs it) and every per-patch prediction
of every point is kept. The per-point error (unoriented angle to the face normal) is then
compared between merge rules built from the *same* predictions:

- `merge`: the shipped rule, principal eigenvector of `sum w n n^T` over all patches holding
  the point (sne.merge);
- `nearest`: only the prediction of the patch with the largest merge weight (the patch whose
  centre is nearest, after the outlier guard);
- `mode`: the dominant mode: the prediction with the most weight within `--mode-angle` degrees
  of it (sign-invariant), then the weighted merge of only the predictions in that mode;

and against `per-point` (one patch centred on each query point, the paper's protocol; run
for `--queries` random points only, as it costs one patch per point).

Errors are split by the distance to the nearest sharp mesh edge (dihedral angle above
`--sharp` degrees), in units of the median cover-patch radius r (P = 256 points): an edge
closer than r lies inside the patches that reach a point, so both faces are in them.
RMSE per bin, and the share of points off by more than 30 degrees.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import sne.predict as predict_mod  # noqa: E402
from sne import KDTree  # noqa: E402
from sne.classical import classical_normals  # noqa: E402
from sne.data.sampling import load_mesh, make_variant, normalize_vertices, shape_catalog  # noqa: E402

BINS = (0.0, 0.05, 0.1, 0.25, 0.5, 1.0, np.inf)


class _Capture(predict_mod.Merger):
    """The shipped Merger that also keeps every contribution."""

    last: _Capture | None = None

    def __init__(self, n, workers=-1):
        super().__init__(n, workers)
        self.parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        _Capture.last = self

    def add(self, indices, normals, weights):
        super().add(indices, normals, weights)
        ok = np.isfinite(np.asarray(normals).reshape(-1, 3)).all(axis=1)
        self.parts.append((np.asarray(indices).reshape(-1)[ok].astype(np.int64),
                           np.asarray(normals, dtype=np.float64).reshape(-1, 3)[ok],
                           np.asarray(weights, dtype=np.float64).reshape(-1)[ok]))


def sharp_edge_distance(v: np.ndarray, f: np.ndarray, pts: np.ndarray, sharp_deg: float, step: float) -> np.ndarray:
    """Distance `(N,)` from each point to the nearest sharp edge (inf without one). Edges are
    sampled every `step` (a fraction of the point spacing), so this is exact to ~step/2."""
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-300)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    face = np.tile(np.arange(len(f)), 3)
    # Weld vertices by position, so meshes stored as triangle soups (STL) still have adjacency.
    _, weld = np.unique(np.round(v, 9), axis=0, return_inverse=True)
    weld = weld.reshape(-1)
    key = np.sort(weld[e], axis=1)
    order = np.lexsort((key[:, 1], key[:, 0]))
    key, face, e = key[order], face[order], e[order]
    same = np.all(key[1:] == key[:-1], axis=1)
    a, b = np.nonzero(same)[0], np.nonzero(same)[0] + 1
    cosang = np.abs(np.einsum("ij,ij->i", fn[face[a]], fn[face[b]]))  # unoriented: folded soups too
    sharp = e[a[cosang < np.cos(np.radians(sharp_deg))]]
    if len(sharp) == 0:
        return np.full(len(pts), np.inf)
    p0, p1 = v[sharp[:, 0]], v[sharp[:, 1]]
    n_s = np.maximum(1, np.ceil(np.linalg.norm(p1 - p0, axis=1) / step)).astype(np.int64)
    t = np.concatenate([np.linspace(0, 1, m + 1) for m in n_s])
    seg = np.repeat(np.arange(len(sharp)), n_s + 1)
    samples = p0[seg] + t[:, None] * (p1 - p0)[seg]
    d, _ = KDTree(samples).query(pts, k=1)
    return np.asarray(d).reshape(-1)


def _angle(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    c = np.abs(np.einsum("ij,ij->i", pred, gt)) / np.maximum(
        np.linalg.norm(pred, axis=1) * np.linalg.norm(gt, axis=1), 1e-30)
    return np.degrees(np.arccos(np.clip(c, 0.0, 1.0)))


def alternative_merges(n: int, idx: np.ndarray, nrm: np.ndarray, w: np.ndarray, mode_deg: float):
    """`nearest` and `mode` merges `(n, 3)` from the contributions idx `(E,)`, nrm `(E, 3)`, w `(E,)`."""
    order = np.argsort(idx, kind="stable")
    idx, nrm, w = idx[order], nrm[order], w[order]
    counts = np.bincount(idx, minlength=n)
    G = int(counts.max())
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    slot = np.arange(len(idx)) - start[idx]
    N3 = np.zeros((n, G, 3))
    W = np.zeros((n, G))
    N3[idx, slot] = nrm
    W[idx, slot] = w
    nearest = N3[np.arange(n), W.argmax(axis=1)]
    close = np.abs(np.einsum("pgc,phc->pgh", N3, N3)) > np.cos(np.radians(mode_deg))   # (n, G, G)
    support = np.einsum("pgh,ph->pg", close, W)
    support[W <= 0] = -1.0
    anchor = support.argmax(axis=1)
    member = close[np.arange(n), anchor] & (W > 0)                                     # (n, G)
    Wm = W * member
    S = np.einsum("pg,pgi,pgj->pij", Wm, N3, N3)
    _, vecs = np.linalg.eigh(S)
    mode = vecs[:, :, -1]
    none = counts == 0
    nearest[none] = np.nan
    mode[none] = np.nan
    return nearest, mode


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--meshes", type=Path, default=Path("/work/shared/data/meshes"))
    ap.add_argument("--points", type=int, default=100_000)
    ap.add_argument("--variants", nargs="+", default=["no_noise", "low_noise"])
    ap.add_argument("--shapes", nargs="+",
                    default=["chair_model", "idler_riser", "box", "round", "decimated-knight", "elephant", "horse_quad"])
    ap.add_argument("--weights", default=None)
    ap.add_argument("--queries", type=int, default=5000)
    ap.add_argument("--sharp", type=float, default=30.0)
    ap.add_argument("--mode-angle", type=float, default=15.0)
    ap.add_argument("--threads", type=int, default=None)
    args = ap.parse_args()

    cat = shape_catalog(args.meshes, analytic=False)
    held_out = dict(cat["val"] + cat["test"])
    predict_mod.Merger = _Capture
    rules = ("merge", "nearest", "mode", "per-point", "pca k=16", "jet k=16")
    tot = {r: {b: [0.0, 0, 0] for b in range(len(BINS) - 1)} for r in rules}
    print(f"{'shape':18s} {'variant':10s} {'sharp%':>6s} " + " ".join(f"{r:>9s}" for r in rules[:4])
          + "   (RMSE deg over all points; per-point over the query subset, beside it merge on the same subset)")
    for name in args.shapes:
        if name not in held_out:
            print(f"{name}: not a validation/test mesh, skipped", file=sys.stderr)
            continue
        v, f = load_mesh(held_out[name])
        v = normalize_vertices(v)
        for var in args.variants:
            t0 = time.perf_counter()
            rng = np.random.default_rng([7, len(name), len(var)])
            pts, gt = make_variant((v, f), var, args.points, rng)
            pts = np.asarray(pts, dtype=np.float64)
            gt = np.asarray(gt, dtype=np.float64)
            merged, info = predict_mod.predict_normals(pts, weights=args.weights, threads=args.threads,
                                                       return_info=True)
            cap = _Capture.last
            idx = np.concatenate([p[0] for p in cap.parts])
            nrm = np.concatenate([p[1] for p in cap.parts])
            w = np.concatenate([p[2] for p in cap.parts])
            nearest, mode = alternative_merges(len(pts), idx, nrm, w, args.mode_angle)
            q = rng.choice(len(pts), size=min(args.queries, len(pts)), replace=False)
            pp = predict_mod.predict_normals(pts, weights=args.weights, mode="per-point", query_indices=q,
                                             threads=args.threads)
            # Median cover-patch radius: the P-th neighbour distance at the query points.
            P = int(info.get("patch_size", 256))
            dP, _ = KDTree(pts).query(pts[q], k=P)
            r = float(np.median(np.asarray(dP)[:, -1]))
            spacing = float(np.median(KDTree(pts).query(pts[q], k=2)[0][:, 1]))
            dist = sharp_edge_distance(v, f, pts, args.sharp, spacing / 4) / r
            errs = {"merge": _angle(merged, gt), "nearest": _angle(nearest, gt), "mode": _angle(mode, gt)}
            # Classical references on the same cloud: is the model worse than a plane fit at edges?
            ref = {f"{m} k=16": _angle(classical_normals(pts, method=m, k=16), gt) for m in ("pca", "jet")}
            e_pp = _angle(pp, gt[q])
            b_all = np.digitize(dist, BINS) - 1
            for rname, e in {**errs, **ref}.items():
                for b in range(len(BINS) - 1):
                    m = b_all == b
                    tot[rname][b][0] += float(np.sum(e[m] ** 2))
                    tot[rname][b][1] += int(m.sum())
                    tot[rname][b][2] += int(np.sum(e[m] > 30))
            for b in range(len(BINS) - 1):
                m = b_all[q] == b
                tot["per-point"][b][0] += float(np.sum(e_pp[m] ** 2))
                tot["per-point"][b][1] += int(m.sum())
                tot["per-point"][b][2] += int(np.sum(e_pp[m] > 30))
            near = float(np.mean(dist < 1.0)) * 100
            rm = {k: float(np.sqrt(np.mean(e ** 2))) for k, e in errs.items()}
            print(f"{name:18s} {var:10s} {near:6.1f} " + " ".join(f"{rm[k]:9.2f}" for k in errs)
                  + f" {np.sqrt(np.mean(e_pp ** 2)):9.2f} (merge on q {np.sqrt(np.mean(errs['merge'][q] ** 2)):.2f})"
                  + "".join(f" {k} {np.sqrt(np.mean(e ** 2)):.2f}" for k, e in ref.items())
                  + f"  r={r:.4f} {time.perf_counter() - t0:.0f}s", flush=True)
    print("\nby distance to the nearest sharp edge / median patch radius r: RMSE deg (% of points > 30 deg), share of points")
    print(f"{'d/r':>12s} " + " ".join(f"{r:>16s}" for r in rules) + "   points")
    for b in range(len(BINS) - 1):
        lab = f"[{BINS[b]:g}, {BINS[b + 1]:g})"
        cells = []
        for rname in rules:
            s, c, big = tot[rname][b]
            cells.append(f"{np.sqrt(s / c):7.2f} ({100 * big / c:4.1f}%)" if c else f"{'-':>16s}")
        print(f"{lab:>12s} " + " ".join(f"{x:>16s}" for x in cells) + f"   {tot['merge'][b][1]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
