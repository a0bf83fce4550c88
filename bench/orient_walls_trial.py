"""Thin-wall rules on and off (`sne.orient_normals(thin_walls=...)`) over many clouds.

    python bench/orient_walls_trial.py --meshes ../shared/data/meshes [--split train,val] [--points 10000]

Clouds: every shape of the given splits (`sampling.shape_catalog(meshes, seed=0)`; the test split is
bench_orient.py's) in the six PCPNet variants and the virtual scan, PCA k=30 input normals, the
same seeds as the run recorded in bench/RESULTS.md ("Thin walls"). Prints the clouds whose
orientation changed (outward / consistent %, as bench_orient.py scores them) and a summary: how
many got better, worse, or stayed identical. Used to check that the rules do not harm shapes
without thin walls. Meshes whose face winding is inconsistent (truck.obj, multibody.stl) are
listed but not counted: their face normals' signs are no ground truth for an orientation.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the checkout, not an installed sne
sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
from bench_orient import scores, shape_source, variant_cloud, winding_consistent  # noqa: E402

import sne  # noqa: E402
from sne.classical import classical_normals  # noqa: E402
from sne.data import sampling  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--meshes", required=True)
    ap.add_argument("--split", default="train,val")
    ap.add_argument("--points", type=int, default=10000)
    args = ap.parse_args()
    cat = sampling.shape_catalog(args.meshes, seed=0)
    shapes = [s for split in args.split.split(",") for s in cat[split]]
    variants = list(sampling.VARIANTS) + ["scan"]
    better, worse, total = [], [], 0
    sum_off = sum_on = 0.0
    unreliable = []
    for si, (name, source) in enumerate(shapes):
        src = shape_source(source)
        reliable = winding_consistent(src)
        if not reliable:
            unreliable.append(name)
        for vi, variant in enumerate(variants):
            p, truth, mask, _ = variant_cloud(src, variant, args.points, np.random.default_rng(5000 + 1000 * si + vi))
            n = classical_normals(p, "pca", k=30).astype(np.float32)
            off, info_off = sne.orient_normals(p, n, thin_walls=False, return_info=True)
            on, info_on = sne.orient_normals(p, n, return_info=True)
            labels = info_off["components"]
            a, b = scores(off, truth, labels, mask), scores(on, truth, labels, mask)
            if a != b and not reliable:  # the face normals cannot judge it (winding_consistent)
                print(f"{name:24s} {variant:20s} off {100 * a[1]:6.2f}  on {100 * b[1]:6.2f}  "
                      "(not counted: inconsistent winding)", flush=True)
            if not reliable:
                continue
            total += 1
            sum_off += a[1]
            sum_on += b[1]
            if a != b:
                tag = "better" if b[1] > a[1] else "WORSE"
                (better if b[1] > a[1] else worse).append((name, variant))
                print(f"{name:24s} {variant:20s} wall points {info_on['n_wall_points']:6d}  "
                      f"off {100 * a[0]:6.2f}/{100 * a[1]:6.2f}  on {100 * b[0]:6.2f}/{100 * b[1]:6.2f}  {tag}",
                      flush=True)
    if unreliable:
        print(f"not counted (face winding inconsistent, so the truth's signs are too): {', '.join(unreliable)}")
    print(f"{total} clouds: {len(better)} better, {len(worse)} worse, {total - len(better) - len(worse)} identical; "
          f"mean consistent {100 * sum_off / total:.2f} -> {100 * sum_on / total:.2f} %")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
