"""`sne make-benchmark`: a PCPNet-layout benchmark from a mesh folder and/or the analytic shapes.

The generator is `sne.data.benchmark.make_benchmark`; this module parses the arguments.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from ._common import CLIError

SPLITS = ("test", "train", "val", "all")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("out", type=Path, help="output folder (created if missing)")
    p.add_argument("--meshes", type=Path, default=None, help="folder of meshes (.obj .off .stl .ply)")
    p.add_argument("--analytic", action="store_true", help="include the analytic shapes of sne.data.shapes")
    p.add_argument("--points", type=int, default=100000, help="points per cloud (default 100000)")
    p.add_argument("--queries", type=int, default=5000, help="query indices per cloud in .pidx (default 5000)")
    p.add_argument("--seed", type=int, default=0, help="seed for the split and all sampling (default 0)")
    p.add_argument("--split", choices=SPLITS, default="test",
                   help="which shapes of sne.data.sampling.split_shapes to write (default test)")
    p.add_argument("--no-scan", action="store_true",
                   help="leave out the scan category (virtual range scans; see sne.data.scanner)")


def main(args) -> int:
    from ..data.benchmark import make_benchmark

    if args.meshes is None and not args.analytic:
        raise CLIError("give --meshes DIR, --analytic, or both")
    if args.points < 1:
        raise CLIError(f"--points must be >= 1, got {args.points}")
    if not 1 <= args.queries <= args.points:
        raise CLIError(f"--queries must be in [1, --points={args.points}], got {args.queries}")
    if args.meshes is not None and not args.meshes.is_dir():
        raise CLIError(f"--meshes {args.meshes}: not a folder")
    make_benchmark(args.out, meshes=args.meshes, analytic=args.analytic, points=args.points,
                   queries=args.queries, seed=args.seed, split=args.split, scan=not args.no_scan)
    return 0
