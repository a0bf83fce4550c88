"""`sne eval`: score a method, or predicted `.normals` files, with the PCPNet protocol.

In: a PCPNet-layout folder (`.xyz`, `.normals`, `.pidx`, `testset_*.txt`). Out: the
per-category RMSE table (Markdown, or JSON with `--json`) and optional PGP curves.
The scoring is `sne.evaluate`; this module checks the arguments and reports.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ._common import CLIError, cap_threads, check_output_file, check_package


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", type=Path, required=True, help="benchmark folder (PCPNet layout)")
    p.add_argument("--list", dest="lists", action="append", default=None, metavar="FILE",
                   help="list file (path, or name in --data, with or without .txt); repeatable. "
                        "Default: every testset_*.txt in --data except testset_all.txt")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--method", choices=("pca", "jet", "sne"), help="estimate normals with this method")
    g.add_argument("--pred", type=Path, metavar="DIR", help="score existing <shape>.normals files in DIR")
    p.add_argument("--k", type=int, default=None, help="neighbourhood size for --method")
    p.add_argument("--weights", type=Path, default=None, help="model weights for --method sne")
    p.add_argument("--workers", type=int, default=None, help="threads for --method (-1: all cores)")
    p.add_argument("--mode", choices=("cover", "per-point"), default=None,
                   help="--method sne only: patch cover (default) or one patch per query point")
    p.add_argument("--queries-only", action="store_true",
                   help="--method sne cover only: cover just the .pidx points (faster) instead of the "
                        "whole cloud as `sne estimate` does (the default, and the number to report)")
    p.add_argument("--device", default=None, help="--method sne only: torch device, e.g. cuda")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--plot", type=Path, default=None, metavar="PNG", help="write PGP curves to this PNG")


def main(args) -> int:
    from ..evaluate import _public, evaluate, markdown_table, plot_pgp

    if args.plot is not None:
        # Before the evaluation, not after it: a missing package or folder must not cost the run.
        check_package("matplotlib", "--plot", "matplotlib")
        check_output_file(args.plot, what="--plot")
    if args.workers is not None and args.workers != -1 and args.workers < 1:
        raise CLIError(f"--workers must be -1 (all available CPUs) or a positive integer, got {args.workers}")
    args.workers = cap_threads(args.workers, "--workers", "eval")
    if args.k is not None and args.k < 1:
        raise CLIError(f"--k must be >= 1, got {args.k}")
    if args.pred is not None and (args.k is not None or args.weights is not None):
        raise CLIError("--k and --weights apply to --method, not --pred")
    opts = {}
    if args.weights is not None:
        if args.method != "sne":
            raise CLIError("--weights applies to --method sne only")
        opts["weights"] = args.weights
    if args.workers is not None:
        opts["workers"] = args.workers
    for opt in ("mode", "device"):
        if getattr(args, opt) is not None:
            if args.method != "sne":
                raise CLIError(f"--{opt} applies to --method sne only")
            opts[opt] = getattr(args, opt)
    if args.queries_only:
        if args.method != "sne" or args.mode == "per-point":
            raise CLIError("--queries-only applies to --method sne in cover mode only")
        opts["queries_only"] = True
    if args.method == "sne" and args.k is not None:
        raise CLIError("--k does not apply to --method sne (the model fixes its patch size)")
    res = evaluate(args.data, args.lists, method=args.method, k=args.k, pred_dir=args.pred,
                   _private=True, **opts)
    if args.plot is not None:
        plot_pgp(res, args.plot)
    pub = _public(res)
    if args.json:
        json.dump(pub, sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        print(markdown_table(pub))
    return 0
