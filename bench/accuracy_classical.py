"""Accuracy of the classical baselines (PCA, n-jet) on the generated PCPNet-layout test benchmark.

    python bench/accuracy_classical.py [--data data/bench-test] [--meshes /work/shared/data/meshes]
        [--ks 16 32 64 128] [--methods pca jet] [--regen]

1. Unless DATA/benchmark.json exists (or --regen), generates the benchmark:
   `sne make-benchmark DATA --meshes MESHES --analytic --points 100000 --queries 5000 --seed 0 --split test`
   i.e. the test split (`sne.data.sampling.shape_catalog(..., seed=0)["test"]`) of the meshes
   and of the analytic shapes (split separately), six PCPNet variants each.
2. Runs `sne.evaluate.evaluate(DATA, method=m, k=k)` for every method and k (full cloud,
   scored on the .pidx points), prints a Markdown table (rows: categories + average,
   columns: method/k) and saves DATA/results_classical.json.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sne import cli, metrics  # noqa: E402
from sne.evaluate import evaluate  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=ROOT / "data" / "bench-test")
    ap.add_argument("--meshes", type=Path, default=Path("/work/shared/data/meshes"))
    ap.add_argument("--ks", type=int, nargs="+", default=[16, 32, 64, 128])
    ap.add_argument("--methods", nargs="+", default=["pca", "jet"])
    ap.add_argument("--points", type=int, default=100000)
    ap.add_argument("--queries", type=int, default=5000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--regen", action="store_true")
    ap.add_argument("--out", default="results_classical.json",
                    help="JSON file name in DATA (several runs may share DATA with different names)")
    ap.add_argument("--report-only", action="store_true",
                    help="only print the table merged from every DATA/results_classical*.json")
    args = ap.parse_args()

    if args.regen or not (args.data / "benchmark.json").exists():
        t = time.perf_counter()
        rc = cli.main(["make-benchmark", str(args.data), "--meshes", str(args.meshes), "--analytic",
                       "--points", str(args.points), "--queries", str(args.queries),
                       "--seed", str(args.seed), "--split", "test"])
        if rc:
            return rc
        print(f"generated in {time.perf_counter() - t:.0f} s", file=sys.stderr)
    manifest = json.loads((args.data / "benchmark.json").read_text())
    print("test shapes:", ", ".join(manifest["shapes"]))

    results = {}
    out_json = args.data / args.out
    for m in ([] if args.report_only else args.methods):
        for k in args.ks:
            t = time.perf_counter()
            res = evaluate(args.data, method=m, k=k)
            res["seconds"] = time.perf_counter() - t
            results[f"{m} k={k}"] = res
            print(f"{m} k={k}: average {res['average']:.2f} deg ({res['seconds']:.0f} s)", file=sys.stderr)
            out_json.write_text(json.dumps(results, indent=2))

    for f in sorted(args.data.glob("results_classical*.json")):
        for key, res in json.loads(f.read_text()).items():
            results.setdefault(key, res)
    order = {m: i for i, m in enumerate(["pca", "jet"])}
    cols = sorted(results, key=lambda c: (order.get(c.split()[0], 9), int(c.split("k=")[1])))
    print("| Category | " + " | ".join(cols) + " |")
    print("|---|" + "---:|" * len(cols))
    for c, disp in metrics.CATEGORIES.items():
        print(f"| {disp} | " + " | ".join(f"{results[x]['categories'][c]['rmse']:.2f}" for x in cols) + " |")
    print("| **Average** | " + " | ".join(f"**{results[x]['average']:.2f}**" for x in cols) + " |")
    # per-shape figures for the no-noise list, for reference
    print()
    print("| Shape (no noise) | " + " | ".join(cols) + " |")
    print("|---|" + "---:|" * len(cols))
    for nm in manifest["shapes"]:
        print(f"| {nm} | " + " | ".join(f"{results[x]['per_shape'][nm]:.2f}" for x in cols) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
