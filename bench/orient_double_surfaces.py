"""Double surfaces against thin walls: the seam check of `sne.orient_normals` (issue 13).

    python bench/orient_double_surfaces.py --meshes ../shared/data/meshes [--points 10000]
        [--gaps 1,2] [--seeds 0,300000] [--split test,val,train] [--o3d-timeout 15]

Two kinds of clouds per catalogue shape (`sampling.shape_catalog(meshes, seed=0)`), per seed:
- ordinary: the PCPNet variants no_noise, low_noise, striped, gradient and the virtual scan, where
  the thin-wall rules may apply (box.STL, round.stl, 1002_tray_bottom.STL have real thin walls);
- double: the shape sampled twice (half the points each), the second copy moved by a rigid
  misregistration (a shift of `gap` sample spacings in a random direction and a 0.2 deg random
  rotation about its centre) with 0.05 % noise: two scans of one surface, both outward;
- pair (with --pairs): two copies of the shape stacked along z with an air gap of `gap` sample
  spacings between them (objects side by side in a scene), 0.05 % noise, both outward.

Every cloud gets sne PCA normals (k=30) and is oriented four ways: sne auto (the default,
with the seam check), sne auto with the check off (`_SEAM_MAX` = inf: the wall rules as before),
sne auto without the wall rules, and, for the double and pair clouds, Open3D's
`orient_normals_consistent_tangent_plane(10)` (bench_orient.open3d_orient). Scored as consistent %
(one flip allowed per cloud; pairs as outward %, where a flip per object is what goes wrong).
Only clouds where the wall rules found a walled component are listed (pairs: all); the others
are identical by construction. Shapes whose face winding is inconsistent
(truck.obj, multibody.stl; bench_orient.winding_consistent) are listed but not counted.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the checkout, not an installed sne
sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
from bench_orient import open3d_orient, shape_source, variant_cloud, winding_consistent  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

import sne  # noqa: E402
import sne.orient as orient_mod  # noqa: E402
from sne.classical import classical_normals  # noqa: E402
from sne.data import sampling  # noqa: E402

ORDINARY = ("no_noise", "low_noise", "vardensity_striped", "vardensity_gradient", "scan")


def double_surface(src, n, gap, rng, noise=0.0005, degrees=0.2):
    """`(points (n, 3), truth (n, 3))`: two samples of `src`, the second moved by a shift of
    `gap` sample spacings (random direction) and a random rotation of about `degrees`."""
    f = sampling._source_fn(src)
    p1, t1 = (np.asarray(a, dtype=np.float64) for a in f(n // 2, rng))
    p2, t2 = (np.asarray(a, dtype=np.float64) for a in f(n - n // 2, rng))
    both = np.vstack([p1, p2])
    dist, _ = cKDTree(both).query(both[:2000], k=7)
    spacing = np.median(dist[:, 6]) / np.sqrt(6 / np.pi)  # 6 neighbours on a disc of this radius
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    rot = Rotation.from_rotvec(np.radians(degrees) * rng.normal(size=3) / np.sqrt(3))
    centre = p2.mean(axis=0)
    p2 = rot.apply(p2 - centre) + centre + gap * spacing * direction
    pts = np.vstack([p1, p2])
    pts += rng.normal(size=pts.shape) * noise * np.linalg.norm(p1.max(0) - p1.min(0))
    return pts.astype(np.float32), np.vstack([t1, rot.apply(t2)]).astype(np.float32)


def stacked_pair(src, n, gap, rng, noise=0.0005):
    """`(points (n, 3), truth (n, 3))`: two samples of `src`, the second above the first
    with `gap` sample spacings of air between their extents along z."""
    f = sampling._source_fn(src)
    p1, t1 = (np.asarray(a, dtype=np.float64) for a in f(n // 2, rng))
    p2, t2 = (np.asarray(a, dtype=np.float64) for a in f(n - n // 2, rng))
    dist, _ = cKDTree(p1).query(p1[:2000], k=7)
    spacing = np.median(dist[:, 6]) / np.sqrt(6 / np.pi)
    p2[:, 2] += p1[:, 2].max() - p2[:, 2].min() + gap * spacing
    pts = np.vstack([p1, p2])
    pts += rng.normal(size=pts.shape) * noise * np.linalg.norm(p1.max(0) - p1.min(0))
    return pts.astype(np.float32), np.vstack([t1, t2]).astype(np.float32)


def outward(oriented, truth, mask):
    return float(np.mean(np.einsum("ij,ij->i", oriented[mask], truth[mask]) > 0))


def consistent(oriented, truth, mask):
    agree = np.einsum("ij,ij->i", oriented[mask], truth[mask]) > 0
    return float(max(agree.mean(), 1.0 - agree.mean()))


def orient_ways(p, n):
    auto, info = sne.orient_normals(p, n, return_info=True)
    keep = orient_mod._SEAM_MAX
    orient_mod._SEAM_MAX = np.inf
    try:
        unchecked = sne.orient_normals(p, n)
    finally:
        orient_mod._SEAM_MAX = keep
    return auto, unchecked, sne.orient_normals(p, n, thin_walls=False), info


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--meshes", required=True)
    ap.add_argument("--points", type=int, default=10000)
    ap.add_argument("--gaps", default="1,2")
    ap.add_argument("--seeds", default="0,300000")
    ap.add_argument("--split", default="test,val,train")
    ap.add_argument("--o3d-timeout", type=float, default=15.0)
    ap.add_argument("--pairs", action="store_true", help="also the stacked pairs")
    args = ap.parse_args()
    cat = sampling.shape_catalog(args.meshes, seed=0)
    gaps = [float(g) for g in args.gaps.split(",")]
    seeds = [int(s) for s in args.seeds.split(",")]
    print(f"{'split':5s} {'shape':20s} {'cloud':19s} {'seed':>6s} {'judge':5s} {'seam %':>7s} "
          f"{'auto':>6s} {'unchecked':>9s} {'no walls':>8s} {'open3d':>6s}")
    rows = []
    for split in args.split.split(","):
        for si, (name, source) in enumerate(cat[split]):
            src = shape_source(source)
            judge = winding_consistent(src)
            for seed in seeds:
                clouds = []
                for vi, variant in enumerate(ORDINARY):
                    p, t, mask, _ = variant_cloud(src, variant, args.points, np.random.default_rng(seed + 1000 * si + vi))
                    clouds.append((variant, p, t, mask))
                for gap in gaps:
                    p, t = double_surface(src, args.points, gap, np.random.default_rng(seed + 77 + 1000 * si + int(gap)))
                    clouds.append((f"double{gap:g}", p, t, np.ones(len(p), dtype=bool)))
                    if args.pairs:
                        p, t = stacked_pair(src, args.points, gap, np.random.default_rng(seed + 88 + 1000 * si + int(gap)))
                        clouds.append((f"pair{gap:g}", p, t, np.ones(len(p), dtype=bool)))
                for cloud, p, t, mask in clouds:
                    n = classical_normals(p, "pca", k=30).astype(np.float32)
                    auto, unchecked, plain, info = orient_ways(p, n)
                    kind = "pair" if cloud.startswith("pair") else "double" if cloud.startswith("double") else "ordinary"
                    if not len(info["wall_seam_rate"]) and not len(info.get("noisy_wall_components", [])) \
                            and kind != "pair":
                        continue  # no walled component: all three are the plain tree
                    o3 = open3d_orient(p, n, 10, args.o3d_timeout)[0] if kind != "ordinary" else None
                    score = outward if kind == "pair" else consistent
                    r = dict(split=split, shape=name, cloud=cloud, kind=kind, judge=judge,
                             seam=100 * float(np.max(info["wall_seam_rate"], initial=0.0)),
                             auto=score(auto, t, mask), unchecked=score(unchecked, t, mask),
                             plain=score(plain, t, mask), o3d=None if o3 is None else score(o3, t, mask))
                    rows.append(r)
                    o3s = f"{100 * r['o3d']:6.2f}" if r["o3d"] is not None else f"{'-':>6s}"
                    print(f"{split:5s} {name:20s} {cloud:19s} {seed:6d} {judge!s:5s} {r['seam']:7.2f} "
                          f"{100 * r['auto']:6.2f} {100 * r['unchecked']:9.2f} {100 * r['plain']:8.2f} {o3s}", flush=True)
    print()
    for kind, label in (("ordinary", "ordinary clouds with walls"), ("double", "double surfaces"),
                        ("pair", "stacked pairs (outward %)")):
        sel = [r for r in rows if r["kind"] == kind and r["judge"]]
        if not sel:
            continue
        a = np.array([r["auto"] for r in sel])
        u = np.array([r["unchecked"] for r in sel])
        print(f"{label}: {len(sel)} clouds; auto against unchecked: better {(a > u + 1e-9).sum()}, "
              f"worse {(a < u - 1e-9).sum()}; mean {100 * u.mean():.2f} -> {100 * a.mean():.2f} %; "
              f"below 90 %: {(u < 0.9).sum()} -> {(a < 0.9).sum()}; without the wall rules "
              f"{100 * np.mean([r['plain'] for r in sel]):.2f} %")
        worse = [(r["shape"], r["cloud"], round(100 * r["unchecked"], 2), round(100 * r["auto"], 2))
                 for r in sel if r["auto"] < r["unchecked"] - 1e-9]
        print(f"  worse: {worse}")
        with_o3d = [r for r in sel if r["o3d"] is not None]
        if with_o3d:
            below = [(r["shape"], r["cloud"], round(100 * r["auto"], 2), round(100 * r["o3d"], 2))
                     for r in with_o3d if r["auto"] < r["o3d"] - 1e-9]
            print(f"  Open3D mean {100 * np.mean([r['o3d'] for r in with_o3d]):.2f} %; sne auto below Open3D on "
                  f"{len(below)} of {len(with_o3d)}: {below}")


if __name__ == "__main__":
    main()
