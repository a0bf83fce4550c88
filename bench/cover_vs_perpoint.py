"""Cover mode (whole cloud) against per-point mode on a PCPNet-layout benchmark.

    python bench/cover_vs_perpoint.py [--data data/bench-test] [--queries 1000]
                                      [--weights PATH] [--threads 2] [--out DIR]

For every shape in the benchmark's list files: the whole cloud in cover mode (the
main job, `sne estimate`'s path), and per-point mode (one patch per query point) on
the first `--queries` indices of its `.pidx`. Reports the unoriented RMSE per
PCPNet category on those common query points for both modes, the cover's RMSE on
all `.pidx` points, patches run and seconds. With `--out`, the cover normals are
written as `<shape>.normals` there, so `sne eval --pred DIR` scores them with the
full protocol.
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

from sne import io  # noqa: E402
from sne.metrics import rmse_deg  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=ROOT / "data" / "bench-test")
    ap.add_argument("--queries", type=int, default=1000)
    ap.add_argument("--weights", default=None)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()

    import torch

    from sne.nn.checkpoint import load_model
    from sne.predict import predict_normals

    torch.set_num_threads(args.threads)
    model, _ = load_model(args.weights)
    lists = sorted(p for p in args.data.glob("testset_*.txt") if p.stem != "testset_all")
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
    rows = {}
    totals = dict(cover_s=0.0, cover_patches=0, pp_s=0.0, pp_patches=0, points=0)
    for lst in lists:
        cat = lst.stem.replace("testset_", "")
        acc = {"cover_sub": [], "perpoint_sub": [], "cover_all": []}
        for name in lst.read_text().split():
            pts = io.read_xyz(args.data / f"{name}.xyz")
            gt = io.read_normals(args.data / f"{name}.normals")
            pidx = io.read_pidx(args.data / f"{name}.pidx")
            sub = pidx[: args.queries]
            t = time.perf_counter()
            cov, info = predict_normals(pts, model=model, threads=args.threads, return_info=True)
            totals["cover_s"] += time.perf_counter() - t
            totals["cover_patches"] += info["n_patches"]
            totals["points"] += len(pts)
            t = time.perf_counter()
            pp = predict_normals(pts, model=model, mode="per-point", query_indices=sub, threads=args.threads)
            totals["pp_s"] += time.perf_counter() - t
            totals["pp_patches"] += len(sub)
            acc["cover_sub"].append(rmse_deg(cov[sub], gt[sub]))
            acc["perpoint_sub"].append(rmse_deg(pp, gt[sub]))
            acc["cover_all"].append(rmse_deg(cov[pidx], gt[pidx]))
            if args.out:
                io.write_normals(args.out / f"{name}.normals", cov)
        rows[cat] = {k: float(np.mean(v)) for k, v in acc.items()}
        print(cat, {k: round(v, 2) for k, v in rows[cat].items()}, flush=True)
    avg = {k: float(np.mean([r[k] for r in rows.values()])) for k in ("cover_sub", "perpoint_sub", "cover_all")}
    print(json.dumps({"categories": rows, "average": avg, "totals": totals, "queries": args.queries}, indent=1))
    print("\n| category | cover (whole cloud) | per-point | cover - per-point | cover, all .pidx |")
    print("|---|---:|---:|---:|---:|")
    for cat, r in list(rows.items()) + [("**average**", avg)]:
        print(f"| {cat} | {r['cover_sub']:.2f} | {r['perpoint_sub']:.2f} | {r['cover_sub'] - r['perpoint_sub']:+.2f} "
              f"| {r['cover_all']:.2f} |")
    print(f"\ncover: {totals['cover_patches']} patches, {totals['cover_s']:.0f} s for {totals['points']} points "
          f"({totals['cover_s'] / totals['points'] * 1e5:.1f} s per 100k); per-point: {totals['pp_patches']} patches, "
          f"{totals['pp_s']:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
