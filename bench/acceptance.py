"""Issue-10 acceptance: models against PCA and jet at the best k of EACH category, scan included.

    python bench/acceptance.py [--data data/bench-test] [--meshes /work/shared/data/meshes]
        [--ks 16 32 64 128 256 500] [--model shipped=sne/weights/default.pt --model best=training/best.pt]
        [--classical-only | --models-only] [--report-only]

1. Unless DATA/benchmark.json exists, generates the held-out test benchmark
   (`sne make-benchmark DATA --meshes MESHES --analytic --points 100000 --queries 5000 --seed 0
   --split test`): the six PCPNet categories plus `scan` (virtual range scans).
2. Evaluates PCA and jet at every k (full clouds, scored at the .pidx points) and each model
   (whole-cloud cover, as `sne estimate` runs); every result is cached in DATA/acceptance.json,
   so runs can be split (classical first, models later).
3. Prints, per category: each model, and PCA / jet at the k that is best *for that category*
   (the k a user who knows the noise level would pick), with that k; the PCPNet average over
   the six categories (scan is reported beside it, never in it); the model's ratio to the
   per-category-best PCA and jet averages; and the single best k over the six.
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


def _cats(res: dict) -> list[str]:
    six = [c for c in metrics.CATEGORIES if c in res["categories"]]
    extra = [c for c in res["categories"] if c not in metrics.CATEGORIES]
    return six + extra


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=ROOT / "data" / "bench-test")
    ap.add_argument("--meshes", type=Path, default=Path("/work/shared/data/meshes"))
    ap.add_argument("--ks", type=int, nargs="+", default=[16, 32, 64, 128, 256, 500])
    ap.add_argument("--model", action="append", default=[], metavar="NAME=PATH",
                    help="a model to evaluate (repeatable); PATH 'default' is the shipped model")
    ap.add_argument("--classical-only", action="store_true")
    ap.add_argument("--models-only", action="store_true",
                    help="evaluate only the --model entries (the classical sweep can run later)")
    ap.add_argument("--report-only", action="store_true")
    args = ap.parse_args()

    if not (args.data / "benchmark.json").exists():
        t = time.perf_counter()
        rc = cli.main(["make-benchmark", str(args.data), "--meshes", str(args.meshes), "--analytic",
                       "--points", "100000", "--queries", "5000", "--seed", "0", "--split", "test"])
        if rc:
            return rc
        print(f"generated in {time.perf_counter() - t:.0f} s", file=sys.stderr, flush=True)
    cache_path = args.data / "acceptance.json"
    cache = json.loads(cache_path.read_text()) if cache_path.exists() else {}

    def run(key, **kw):
        if key in cache or args.report_only:
            return
        t = time.perf_counter()
        res = evaluate(args.data, **kw)
        res["seconds"] = time.perf_counter() - t
        cache[key] = res
        cache_path.write_text(json.dumps(cache, indent=1))
        print(f"{key}: PCPNet average {res['average']:.2f} ({res['seconds']:.0f} s)", file=sys.stderr, flush=True)

    for m in () if args.models_only else ("pca", "jet"):
        for k in args.ks:
            run(f"{m} k={k}", method=m, k=k)
    models = []
    for spec in args.model:
        name, _, path = spec.partition("=")
        models.append(name)
        if not args.classical_only:
            run(f"model {name}", method="sne", **({} if path in ("", "default") else {"weights": path}))

    ref = next(iter(cache.values()))
    cats = _cats(ref)
    best = {}
    for m in ("pca", "jet"):
        keys = [k for k in cache if k.startswith(m + " k=")]
        if not keys:
            continue
        best[m] = {c: min(keys, key=lambda k: cache[k]["categories"][c]["rmse"]) for c in cats}
        best[m]["single"] = min(keys, key=lambda k: cache[k]["average"])
    models = [n for n in models if f"model {n}" in cache] or [k[6:] for k in cache if k.startswith("model ")]
    head = [f"model {n}" for n in models] + [f"{m} (best k per category)" for m in best]
    print("| Category | " + " | ".join(head) + " |")
    print("|---|" + "---:|" * len(head))
    avgs: dict[str, list[float]] = {h: [] for h in head}
    for c in cats:
        row = []
        for n in models:
            v = cache[f"model {n}"]["categories"][c]["rmse"]
            row.append(f"{v:.2f}")
            if c in metrics.CATEGORIES:
                avgs[f"model {n}"].append(v)
        for m in best:
            k = best[m][c]
            v = cache[k]["categories"][c]["rmse"]
            row.append(f"{v:.2f} (k={k.split('k=')[1]})")
            if c in metrics.CATEGORIES:
                avgs[f"{m} (best k per category)"].append(v)
        print(f"| {metrics.display_name(c) if hasattr(metrics, 'display_name') else c} | " + " | ".join(row) + " |")
    mean = {h: sum(v) / len(v) for h, v in avgs.items() if v}
    print("| **PCPNet average (six)** | " + " | ".join(f"**{mean[h]:.2f}**" for h in head) + " |")
    for n in models:
        for m in best:
            r = mean[f"model {n}"] / mean[f"{m} (best k per category)"]
            single = cache[best[m]["single"]]["average"]
            print(f"model {n}: {r:.3f}x {m} at its per-category best k; "
                  f"{mean[f'model {n}'] / single:.3f}x {m} at its single best k ({best[m]['single']}, {single:.2f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
