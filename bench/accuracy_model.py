"""Acceptance table: the shipped SNEtransformer model against best-k PCA and best-k jet.

    python bench/accuracy_model.py [--data data/bench-test] [--weights sne/weights/default.pt]
        [--mode cover] [--plot bench/pgp_model.png]

Needs the classical results that `bench/accuracy_classical.py` saved in DATA
(results_classical*.json, k = 16, 32, 64, 128). "Best k" is the single k with the
lowest PCPNet average, chosen per method. The model is evaluated with
`sne.evaluate.evaluate(DATA, method="sne", mode=...)`; its JSON goes to
DATA/results_model_<mode>.json.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sne import metrics  # noqa: E402
from sne.evaluate import _public, evaluate, plot_pgp  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=ROOT / "data" / "bench-test")
    ap.add_argument("--weights", default=None, help="checkpoint (default: the shipped model)")
    ap.add_argument("--mode", default="cover", choices=["cover", "per-point"])
    ap.add_argument("--plot", type=Path, default=None, help="PGP curves of the model (PNG)")
    ap.add_argument("--report-only", action="store_true")
    args = ap.parse_args()

    out = args.data / f"results_model_{args.mode}.json"
    if args.report_only:
        res = json.loads(out.read_text())
    else:
        t = time.perf_counter()
        full = evaluate(args.data, method="sne", weights=args.weights, mode=args.mode, _private=True)
        if args.plot:
            plot_pgp(full, args.plot)
        res = _public(full)
        res["seconds"] = time.perf_counter() - t
        out.write_text(json.dumps(res, indent=2))
        print(f"sne ({args.mode}): average {res['average']:.2f} deg in {res['seconds']:.0f} s", file=sys.stderr)

    classical = {}
    for f in sorted(args.data.glob("results_classical*.json")):
        classical.update(json.loads(f.read_text()))
    best = {}
    for key, r in classical.items():
        m = key.split()[0]
        if m not in best or r["average"] < classical[best[m]]["average"]:
            best[m] = key
    cols = [(f"SNEtransformer ({args.mode})", res)] + [(best[m], classical[best[m]]) for m in ("pca", "jet") if m in best]
    print("| Category | " + " | ".join(c for c, _ in cols) + " |")
    print("|---|" + "---:|" * len(cols))
    for cat, disp in metrics.CATEGORIES.items():
        print(f"| {disp} | " + " | ".join(f"{r['categories'][cat]['rmse']:.2f}" for _, r in cols) + " |")
    print("| **Average** | " + " | ".join(f"**{r['average']:.2f}**" for _, r in cols) + " |")
    for m in ("pca", "jet"):
        if m in best:
            ratio = res["average"] / classical[best[m]]["average"]
            wins = all(res["categories"][c]["rmse"] < classical[best[m]]["categories"][c]["rmse"]
                       for c in metrics.CATEGORIES if c in res["categories"])
            print(f"\nmodel / {best[m]} average = {ratio:.3f}; beats it on every category: {wins}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
