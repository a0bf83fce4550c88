"""Refactoring guard: are the outputs bit-identical to a saved reference?

    python bench/check_identical.py --save ref.npz    # before a refactor
    python bench/check_identical.py --check ref.npz   # after it: exits 1 on any difference

Runs every method on a fixed set of clouds (analytic shapes, clean and noisy, plus a
cloud with duplicates and NaN rows): PCA and jet (kNN, radius, hybrid), the model's
cover (default, query-only, outlier guard off) and per-point modes. The model is the
shipped default; outputs are compared with `np.array_equal` (NaN == NaN).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

# The checkout's sne, not an installed copy (a stale install would compare itself with itself).
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def clouds() -> dict[str, np.ndarray]:
    from sne.data.shapes import sample_analytic

    rng = np.random.default_rng(0)
    out = {}
    for name, n in (("torus", 6000), ("box", 5000), ("sine_sheet", 4000), ("steps", 5000)):
        pts, _ = sample_analytic(name, n, rng)
        out[name] = pts.astype(np.float64)
        out[name + "_noisy"] = out[name] + rng.normal(scale=0.006, size=out[name].shape)
    dup = out["torus"][:3000].copy()
    dup = np.concatenate([dup, dup[:500], np.full((3, 3), np.nan)])
    out["torus_dup_nan"] = dup
    return out


def outputs() -> dict[str, np.ndarray]:
    import sne

    res = {}
    for name, pts in clouds().items():
        drop = bool(np.isnan(pts).any())
        for method, kw in (("pca", {"k": 16}), ("pca", {"k": 64}), ("jet", {"k": 32}),
                           ("pca", {"k": None, "radius": 0.05}), ("pca", {"k": 40, "radius": 0.05})):
            key = f"{name}/{method}/" + ",".join(f"{a}={b}" for a, b in kw.items())
            res[key] = sne.estimate_normals(pts, method=method, drop_invalid=drop, **kw)
        res[f"{name}/sne/cover"] = sne.estimate_normals(pts, drop_invalid=drop)
        q = np.arange(0, len(pts), 97, dtype=np.int64)
        res[f"{name}/sne/cover-queries"] = sne.estimate_normals(pts, drop_invalid=drop, query_indices=q)
        res[f"{name}/sne/no-guard"] = sne.estimate_normals(pts, drop_invalid=drop, outlier_ratio=None)
        res[f"{name}/sne/per-point"] = sne.estimate_normals(pts, drop_invalid=drop, mode="per-point",
                                                            query_indices=q[:40])
    return res


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--save", metavar="NPZ")
    g.add_argument("--check", metavar="NPZ")
    args = p.parse_args(argv)
    res = outputs()
    if args.save:
        np.savez_compressed(args.save, **res)
        print(f"saved {len(res)} outputs to {args.save}")
        return 0
    ref = np.load(args.check)
    bad = [k for k in ref.files if k not in res or not np.array_equal(ref[k], res[k], equal_nan=True)]
    missing = [k for k in res if k not in ref.files]
    for k in bad:
        if k in res:
            d = np.nanmax(np.abs(ref[k].astype(np.float64) - res[k]))
            print(f"DIFFERENT {k}: max |delta| {d:.3g}")
        else:
            print(f"MISSING {k}")
    print(f"{len(ref.files) - len(bad)} of {len(ref.files)} outputs identical"
          + (f"; {len(missing)} new outputs not in the reference" if missing else ""))
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
