"""Issue 12 trial: fewer patches for the same accuracy by covering twice (validation split only).

    python bench/adaptive_cover_trial.py [--data data/bench-val] [--configs 0.35 0.6:0.35:0.03 ...]

A config "F" is the one-pass cover at cover_fraction F (`cover_passes=1`, the default). A config "F1:F2:TAU" runs a
sparse cover at F1 first, measures per point how much its predictions disagree (the RMS
angle spread sqrt(1 - n^T S n / tr S) of the weighted scatter S = sum w n n^T, in
radians, with n the merged normal), then covers only the points whose spread exceeds
TAU at F2, and merges the predictions of both passes: `predict_normals(cover_passes=2,
first_pass_fraction=F1, cover_fraction=F2, refine_spread=TAU)`. (The RESULTS rows before
that option existed came from a copy of it in this script that weighted the first pass's
patches with both passes' narrowest radii; on 0.9:0.6:0.08 the two gave 12.021 and 12.020.) "even:F1:F2:TAU:RAMP:AGG" takes the
second pass from the even cover at F2 instead, keeping the patches whose inner points'
spread (AGG = max or mean) exceeds TAU, weighted min(1, (need - TAU) / (RAMP TAU)). Every configuration predicts each
whole cloud and is scored on its .pidx points (RMS unoriented angle, degrees); the table
gives the average over the six PCPNet categories and the patches summed over the clouds.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from sne import metrics  # noqa: E402
from sne._validate import as_cloud  # noqa: E402
from sne.cover import IDENTITY, cover  # noqa: E402
from sne.knn import KDTree  # noqa: E402
from sne.merge import Merger, patch_weights  # noqa: E402
from sne.nn.checkpoint import load_model  # noqa: E402
from sne.patches import to_world  # noqa: E402
from sne.predict import _patch_predictions, predict_normals, spread  # noqa: E402


def two_pass_even(points, model, f1: float, f2: float, tau: float, ramp: float, agg: str, workers: int = 2):
    """Second pass from the even cover at f2 (as one pass would place it), keeping the patches
    whose inner points' spread (max or mean) exceeds tau, weighted min(1, (need - tau) / (ramp tau)):
    continuous in the spreads, so rounding cannot switch a patch on at full weight."""
    from sne import patches as _patches

    cloud = as_cloud(points, "points")
    pts = cloud.points
    n = pts.shape[0]
    P, k = int(model.config.patch_size), int(model.config.k_graph)
    tree = KDTree._from_internal(pts, IDENTITY)
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    timing = {"model": 0.0}
    dev = torch.device("cpu")
    try:
        c1, r1 = cover(pts, P, f1, tree=tree, workers=workers, min_radius=True)
        m = Merger(n, workers)
        for b in _patch_predictions(model, tree, c1, P, k, batch_size=16, chunk_size=1024, dev=dev,
                                    workers=workers, parallel="batches", timing=timing):
            m.add(b.indices, np.asarray(to_world(b.predicted, b.rotations)),
                  patch_weights(b.local, b.indices, b.radii, 1.0, r1, 1.5))
        s = np.minimum(spread(m.acc, m.result()), 1.0)
        c2, r2 = cover(pts, P, f2, tree=tree, workers=workers, min_radius=True)
        inner = max(1, int(np.ceil(f2 * P)))
        idx = np.asarray(_patches.extract_at(None, c2, P, tree=tree, workers=workers, allow_smaller=True).indices)
        vals = s[idx[:, :inner]]
        need = vals.max(axis=1) if agg == "max" else vals.mean(axis=1)
        keep = need > tau
        c2 = c2[keep]
        scale = np.minimum(1.0, (need[keep] - tau) / (ramp * tau))
        r = np.minimum(r1, r2)
        for b in _patch_predictions(model, tree, c2, P, k, batch_size=16, chunk_size=1024, dev=dev,
                                    workers=workers, parallel="batches", timing=timing):
            w = patch_weights(b.local, b.indices, b.radii, 1.0, r, 1.5)
            w = w * scale[b.start : b.start + b.indices.shape[0], None]
            m.add(b.indices, np.asarray(to_world(b.predicted, b.rotations)), w)
        return m.result(), c1.size, c2.size
    finally:
        torch.set_num_threads(old)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=ROOT / "data" / "bench-val")
    ap.add_argument("--configs", nargs="+", default=["0.35", "0.6:0.35:0.03", "0.6:0.35:0.05"])
    ap.add_argument("--out", type=Path, default=None, help="JSON of per-cloud results")
    args = ap.parse_args()
    bench = json.loads((args.data / "benchmark.json").read_text())
    model, _ = load_model(None)
    model.eval()
    six = [c.removeprefix("testset_") for c in metrics.CATEGORIES]
    rows = {}
    for cfg in args.configs:
        per_cat: dict[str, list[float]] = {}
        patches = [0, 0]
        t0 = time.perf_counter()
        for shape in bench["shapes"]:
            for cat, v in bench["variants"].items():
                if cat not in six:
                    continue
                stem = args.data / f"{shape}{v['suffix']}"
                pts = np.loadtxt(f"{stem}.xyz", dtype=np.float64)
                gt = np.loadtxt(f"{stem}.normals", dtype=np.float64)
                q = np.loadtxt(f"{stem}.pidx", dtype=np.int64)
                with torch.inference_mode():
                    if cfg.startswith("even:"):
                        _, f1, f2, tau, ramp, agg = cfg.split(":")
                        pred, p1, p2 = two_pass_even(pts, model, float(f1), float(f2), float(tau), float(ramp), agg)
                    elif ":" in cfg:
                        f1, f2, tau = (float(x) for x in cfg.split(":"))
                        pred, info = predict_normals(pts, model=model, cover_passes=2, first_pass_fraction=f1,
                                                     cover_fraction=f2, refine_spread=tau, return_info=True)
                        p1, p2 = info["n_patches_first_pass"], info["n_patches_second_pass"]
                    else:
                        pred, info = predict_normals(pts, model=model, cover_fraction=float(cfg), cover_passes=1,
                                                     return_info=True)
                        p1, p2 = info["n_patches"], 0
                patches[0] += p1
                patches[1] += p2
                c = np.abs(np.sum(pred[q] * gt[q], axis=1) / np.linalg.norm(gt[q], axis=1))
                err = np.degrees(np.arccos(np.clip(c, 0.0, 1.0)))
                per_cat.setdefault(cat, []).append(float(np.sqrt(np.mean(err**2))))
        cats = {c: float(np.mean(v)) for c, v in per_cat.items()}
        avg = float(np.mean([cats[c] for c in six if c in cats]))
        rows[cfg] = {"categories": cats, "average": avg, "patches": patches, "seconds": time.perf_counter() - t0}
        print(f"{cfg:>16}  avg {avg:6.3f}  patches {patches[0] + patches[1]:6d} ({patches[0]} + {patches[1]})  "
              + "  ".join(f"{c} {cats[c]:.2f}" for c in six if c in cats)
              + f"  [{time.perf_counter() - t0:.0f} s]", flush=True)
    if args.out:
        args.out.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
