"""Issue 10 ablation: several checkpoints on ONE validation set, so their rows compare.

    python bench/validate_checkpoints.py --config configs/campaign.toml [--meshes DIR]
        [--queries 300] NAME=PATH [NAME=PATH ...]

The validation clouds are built exactly as `sne train` builds them for `--config` (its
validation split, `val_variants`, `val_points`, the same seed), but with `--queries` query
points per cloud (training logs use the config's `val_queries`, 100, which is noisy: its
epoch-to-epoch wobble is about 0.2 deg). The query draw is the same for every checkpoint.
Prints per category and the average over the six PCPNet categories (scan beside it), the
number `best.pt` is chosen by. Validation only: the held-out test is `bench/acceptance.py`.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sne.nn.checkpoint import load_model  # noqa: E402
from sne.train import build_clouds, discover_shapes, load_config, validate, validation_queries  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", type=Path, default=ROOT / "configs" / "campaign.toml")
    ap.add_argument("--meshes", type=Path, default=Path("/work/shared/data/meshes"))
    ap.add_argument("--queries", type=int, default=300)
    ap.add_argument("models", nargs="+", metavar="NAME=PATH")
    args = ap.parse_args()

    _, tcfg = load_config(args.config)
    splits = discover_shapes(str(args.meshes), tcfg.analytic, tcfg.split_seed)
    variants = list(tcfg.val_variants or tcfg.variants)
    t = time.perf_counter()
    clouds = build_clouds(splits["val"], variants, tcfg.val_points, 12345, 0)  # as sne train does
    queries = validation_queries(clouds, args.queries, seed=1)
    print(f"{len(clouds)} validation clouds ({', '.join(s.name for s in splits['val'])}), "
          f"{args.queries} queries each, built in {time.perf_counter() - t:.0f} s", file=sys.stderr)
    rows = []
    for spec in args.models:
        name, _, path = spec.partition("=")
        t = time.perf_counter()
        model, _ = load_model(path)
        res = validate(model, clouds, queries, "cpu")
        rows.append((name, res))
        print(f"{name}: {res['average']:.2f} ({time.perf_counter() - t:.0f} s)", file=sys.stderr, flush=True)
    cats = list(rows[0][1]["categories"])
    print("| checkpoint | " + " | ".join(cats) + " | **average (six)** |")
    print("|---|" + "---:|" * (len(cats) + 1))
    for name, res in rows:
        print(f"| {name} | " + " | ".join(f"{res['categories'][c]:.2f}" for c in cats)
              + f" | **{res['average']:.2f}** |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
