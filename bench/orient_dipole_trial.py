"""Trial (the NumPy prototype of `sne.dipole`): flip tree segments by a dipole-field energy after sne auto.

    python bench/orient_dipole_trial.py --meshes ../shared/data/meshes --tau 0.95 --spectral
        [--split test | train,val --seedbase 5000] [--only horse_quad,round]
        [--near R] [--hscale H] [--mmin M] [--smax S] [--graphseg] [--exactnum]

Issue 13 ("a dipole/winding-number-style global step"). After `sne.orient_normals(method="auto",
dipole=False)`
on PCA k=30 normals (10k points, bench_orient.py's clouds and seeds; --seedbase 5000 with
train,val gives orient_walls_trial.py's), the mst tree is cut at the edges whose confidence
|n_i . n_parent| is below --tau; each remaining subtree is a segment of one sign. Every point
is a dipole of moment a_i n_i (a_i = its squared 10th-neighbour distance, an area), and
    M[S, T] = sum_{i in S, j in T} a_i a_j n_i . grad w_j(x_i)
(the gradient of j's winding-number kernel, smoothed by h = --hscale x the median 10th-neighbour
distance; pairs closer than --near x h dropped) measures how much segment S's normals point
along the field of T: an outward-consistent surface has its normals against the gradient of
the winding number, so the signs s minimising s^T M s (S != T) are the consistent ones. Each
component's largest segment and every walled component keep their signs. Minimised by
single flips (largest gain first) from the tree's signs and, with --spectral, also from the
signs of the three lowest eigenvectors of D^-1/2 M D^-1/2 (D = row sums of |M|), each polished
by single flips: the lowest energy wins. Brute force in NumPy (O(N^2) pairs, O(S^3) eigh), so
a measurement tool for 10k-point clouds, not an implementation (the shipped one is
`sne.dipole`). --exactnum smooths only the kernel's denominator (what sne.dipole does: smoothing
|d|^2 in the numerator too makes the sides of a plate thinner than h prefer parallel normals);
--graphseg segments by the components of the k-NN graph's agreeing edges instead of the tree
(the same segments, by the spanning tree's minimax path property). "oracle": each segment given
its majority sign from the ground truth (the best any segment flip can do). Prints per cloud
the consistent % of auto and after the flips (bench_orient.py's scoring) and a summary.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the checkout, not an installed sne
sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
from bench_orient import scores, shape_source, variant_cloud  # noqa: E402

import sne  # noqa: E402
from sne import _core  # noqa: E402
from sne._validate import as_cloud  # noqa: E402
from sne.classical import classical_normals  # noqa: E402
from sne.data import sampling  # noqa: E402


def tree_and_auto(p, n, k=10):
    """sne auto's normals, plus the mst tree's parents and confidences (input order)."""
    o_auto, _, info = sne.orient_normals(p, n, method="auto", k=k, dipole=False, return_confidence=True,
                                         return_info=True)
    cloud = as_cloud(p, "points")
    pts = np.ascontiguousarray(cloud.points)
    unit = n / np.linalg.norm(n, axis=1, keepdims=True)
    order = _core.morton_order(pts)
    inv = np.empty_like(order)
    inv[order] = np.arange(len(order))
    _, cm, _, par, minfo = _core.orient_mst(np.take(pts, order, axis=0), np.take(unit.astype(np.float32), order, axis=0),
                                            k, [0.0], 1, True)
    parent = np.where(par >= 0, order[np.maximum(par, 0)], -1)[inv]
    return pts, o_auto, parent, np.take(cm, inv), info, minfo


def segments(parent, conf, tau, m_min=1, s_max=10**9):
    """(count, segment per point): the subtrees left when tree edges of confidence < tau
    are cut; segments under m_min points fold into their parent's (m_min doubled until at
    most s_max segments remain)."""
    n = len(parent)
    keep = (parent >= 0) & (conf >= tau)
    up = np.where(keep, parent, np.arange(n))
    for _ in range(64):  # every point jumps up to its segment's root
        nxt = up[up]
        if np.array_equal(nxt, up):
            break
        up = nxt
    _, seg = np.unique(up, return_inverse=True)
    nseg = int(seg.max()) + 1
    roots = np.flatnonzero(~keep)
    pseg = np.arange(nseg)
    has = parent[roots] >= 0
    pseg[seg[roots[has]]] = seg[parent[roots[has]]]
    sizes = np.bincount(seg, minlength=nseg)
    m = m_min
    while True:
        target = np.where(sizes < m, pseg, np.arange(nseg))
        for _ in range(64):
            t2 = target[target]
            if np.array_equal(t2, target):
                break
            target = t2
        _, new = np.unique(target, return_inverse=True)
        if new.max() + 1 <= s_max or m > n:
            break
        m *= 2
    seg2 = new[seg]
    return int(seg2.max()) + 1, seg2


def graph_segments(pts, o, tau, k=10):
    """(count, segment per point): connected components of the k-NN graph's edges whose
    oriented normals agree, n_i . n_j >= tau."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    edges, _ = _core.orient_graph(np.ascontiguousarray(pts), np.ascontiguousarray(o, dtype=np.float32), k, 0.0, 1)
    a, b = edges[:, 0], edges[:, 1]
    ok = np.einsum("ij,ij->i", o[a], o[b]) >= tau
    g = coo_matrix((np.ones(int(ok.sum())), (a[ok], b[ok])), shape=(len(pts), len(pts)))
    nseg, seg = connected_components(g, directed=False)
    return int(nseg), seg.astype(np.int64)


def interaction(pts, nrm, area, seg, nseg, h, near=0.0, chunk=400):
    """M `(S, S)`: sum over i in S, j in T of a_i a_j n_i . grad_x w_j(x_i), symmetrised,
    zero diagonal; the kernel smoothed by h (r^2 -> r^2 + h^2)."""
    P = pts.astype(np.float64)
    N = nrm.astype(np.float64)
    M = np.zeros(nseg * nseg)
    h2 = h * h
    for s in range(0, len(P), chunk):
        x = P[s:s + chunk]
        d = P[None, :, :] - x[:, None, :]  # p_j - x_i
        r2 = np.einsum("cnk,cnk->cn", d, d) + h2
        nd = np.einsum("nk,cnk->cn", N, d)
        ni = N[s:s + chunk]
        # n_i . grad_x [n_j . (p_j - x) / r^3] = (-(n_i . n_j) r^2 + 3 (n_j . d)(n_i . d)) / r^5
        val = (-(ni @ N.T) * (r2 - h2 if interaction.exact_numerator else r2) + 3.0 * nd * np.einsum("ck,cnk->cn", ni, d)) * r2 ** -2.5
        val *= area[s:s + chunk, None] * area[None, :]
        if near > 0:
            val[r2 - h2 < (near * h) ** 2] = 0.0
        idx = seg[s:s + chunk, None] * nseg + seg[None, :]
        M += np.bincount(idx.ravel(), weights=val.ravel(), minlength=nseg * nseg)
    M = M.reshape(nseg, nseg)
    M = M + M.T
    np.fill_diagonal(M, 0.0)
    return M


def refine(pts, o, nseg, seg, labels, walled, args, kk=10):
    """(normals after the segment flips, segment count, flipped segments); `seg` `(N,)`
    from `segments`."""
    wall_pts = np.isin(labels, walled) if walled is not None and len(walled) else np.zeros(len(o), bool)
    if wall_pts.any():  # each walled component is one segment that keeps its signs
        seg = seg.copy()
        seg[wall_pts] = nseg + labels[wall_pts]
        _, seg = np.unique(seg, return_inverse=True)
        nseg = int(seg.max()) + 1
    dist, _ = sne.KDTree(pts).query(pts, k=kk + 1)
    r = dist[:, -1].astype(np.float64)
    M = interaction(pts, o, r * r, seg, nseg, args.hscale * float(np.median(r)), near=args.near)
    sizes = np.bincount(seg, minlength=nseg)
    frozen = np.zeros(nseg, bool)
    wall_seg = np.zeros(nseg, bool)
    wall_seg[np.unique(seg[wall_pts])] = True
    frozen |= wall_seg
    comp_of_seg = np.zeros(nseg, np.int64)
    comp_of_seg[seg] = labels
    for c in np.unique(labels):  # each component's largest segment keeps the outward check's sign
        ss = np.flatnonzero(comp_of_seg == c)
        frozen[ss[np.argmax(sizes[ss])]] = True

    def polish(s):
        s = s.copy()
        field = M @ s
        for _ in range(20 * nseg):
            score = np.where(frozen, -np.inf, s * field)
            j = int(np.argmax(score))
            if not score[j] > 0:
                break
            s[j] = -s[j]
            field += 2.0 * s[j] * M[:, j]
        return s

    best = polish(np.ones(nseg))
    if args.spectral and nseg > 2:
        d = np.abs(M).sum(1) + 1e-30
        _, V = np.linalg.eigh(M / np.sqrt(d)[:, None] / np.sqrt(d)[None, :])
        for col in range(3):
            v = np.sign(V[:, col] / np.sqrt(d))
            v[v == 0] = 1
            v[wall_seg] = 1
            for c in np.unique(comp_of_seg):  # each component signed like its first frozen segment
                ss = comp_of_seg == c
                fz = np.flatnonzero(ss & frozen)
                if len(fz) and v[fz[0]] < 0:
                    v[ss] = -v[ss]
            v = polish(v)
            if v @ M @ v < best @ M @ best:
                best = v
    one = np.ones(nseg)
    refine.energy = (float(one @ M @ one), float(best @ M @ best), max(float(np.abs(M).sum()), 1e-300))
    return o * best[seg][:, None], nseg, int(np.count_nonzero(best < 0))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--meshes", required=True)
    ap.add_argument("--split", default="test")
    ap.add_argument("--seedbase", type=int, default=0)
    ap.add_argument("--only", default="", help="comma-separated shape names")
    ap.add_argument("--tau", type=float, default=0.95)
    ap.add_argument("--spectral", action="store_true")
    ap.add_argument("--graphseg", action="store_true")
    ap.add_argument("--exactnum", action="store_true", help="smooth only the kernel's denominator")
    ap.add_argument("--near", type=float, default=0.0)
    ap.add_argument("--hscale", type=float, default=1.0)
    ap.add_argument("--mmin", type=int, default=1)
    ap.add_argument("--smax", type=int, default=10**9)
    args = ap.parse_args()
    interaction.exact_numerator = args.exactnum
    cat = sampling.shape_catalog(args.meshes, seed=0)
    shapes = [s for split in args.split.split(",") for s in cat[split]]
    variants = list(sampling.VARIANTS) + ["scan"]
    rows = better = worse = 0
    sum_auto = sum_dip = 0.0
    for si, (name, source) in enumerate(shapes):
        if args.only and name not in args.only.split(","):
            continue
        src = shape_source(source)
        for vi, variant in enumerate(variants):
            p, truth, mask, _ = variant_cloud(src, variant, 10000, np.random.default_rng(args.seedbase + 1000 * si + vi))
            n = classical_normals(p, "pca", k=30).astype(np.float32)
            t0 = time.perf_counter()
            pts, o, parent, conf, info, minfo = tree_and_auto(p, n)
            labels = info["components"]
            if args.graphseg:
                nseg_o, seg_o = graph_segments(pts, o, args.tau)
            else:
                nseg_o, seg_o = segments(parent, conf, args.tau, args.mmin, args.smax)
            o2, nseg, flips = refine(pts, o, nseg_o, seg_o, labels, minfo.get("wall_components"), args)
            dt = time.perf_counter() - t0
            a, b = scores(o, truth, labels, mask), scores(o2, truth, labels, mask)
            agree = np.where(np.einsum("ij,ij->i", o, truth) > 0, 1.0, -1.0) * mask
            maj = np.bincount(seg_o, weights=agree, minlength=nseg_o)
            oracle = scores(o * np.where(maj < 0, -1.0, 1.0)[seg_o][:, None], truth, labels, mask)
            rows += 1
            sum_auto += a[1]
            sum_dip += b[1]
            tag = ""
            if b[1] > a[1] + 1e-9:
                better += 1
                tag = "better"
            elif b[1] < a[1] - 1e-9:
                worse += 1
                tag = "WORSE"
            print(f"{name:22s} {variant:20s} segs {nseg:5d} flips {flips:4d}  auto {100 * a[1]:6.2f}  dipole {100 * b[1]:6.2f} "
                  f"out {100 * b[0]:6.2f} oracle {100 * oracle[1]:6.2f} E {refine.energy[0] / refine.energy[2]:+.4f} "
                  f"-> {refine.energy[1] / refine.energy[2]:+.4f} {tag} {dt:.1f}s", flush=True)
    print(f"{rows} clouds: better {better} worse {worse}; mean cons {100 * sum_auto / rows:.2f} -> {100 * sum_dip / rows:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
