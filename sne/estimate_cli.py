"""`sne estimate INPUT -o OUTPUT`: normals for a point cloud file.

Reads any format `sne.io.read_cloud` knows (.xyz, .ply, .pcd, .npy, .las/.laz),
estimates normals with `sne.api.estimate_normals` (the same code path as the
Python API) and writes them in the format of the output's extension through
`sne.io.write_cloud` (atomically: a failure leaves no partial file).
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

EPILOG = """\
output formats (by extension):
  .ply      input properties kept, nx ny nz added or overwritten
  .xyz      6 columns: x y z nx ny nz
  .normals  PCPNet: 3 columns nx ny nz (one row per input point)
  .pcd      fields x y z normal_x normal_y normal_z (+ input properties)
  .npy      an (N, 6) array: x y z nx ny nz
  .las .laz normals as extra dimensions nx ny nz (needs laspy)

--drop-invalid leaves points with NaN/inf coordinates out of the output file
and reports how many; without it such points are an error. The summary line
(stderr) gives the point count, seconds and points per second.

examples:
  sne estimate scan.ply -o scan_normals.ply
  sne estimate scan.xyz -o scan.normals --method pca --k 20
  sne estimate big.las -o big.ply --threads 2 --batch-size 32
  sne estimate cloud.ply -o cloud.ply --force      (overwrite the input in place)
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        "Estimate unoriented unit normals for a point cloud file with the shipped\n"
        "SNEtransformer model (default) or a classical PCA / n-jet fit, and write\n"
        "the cloud with normals in the format given by OUTPUT's extension."
    )
    parser.epilog = EPILOG
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("input", metavar="INPUT", help="point cloud: .xyz .ply .pcd .npy .las/.laz")
    parser.add_argument("-o", "--output", required=True, metavar="OUTPUT",
                        help="where to write the result: .ply .xyz .normals .pcd .npy .las/.laz")
    parser.add_argument("--method", choices=("sne", "pca", "jet"), default="sne",
                        help="sne: learned SNEtransformer (default); pca / jet: classical fits")
    parser.add_argument("--k", type=int, default=None, metavar="K",
                        help="neighbourhood size for --method pca/jet (default: the method's own)")
    parser.add_argument("--weights", default=None, metavar="PATH",
                        help="SNEtransformer checkpoint (default: the shipped model)")
    parser.add_argument("--mode", choices=("cover", "per-point"), default="cover",
                        help="sne: cover the cloud with patches and merge (default, fast) or "
                             "one patch per point (slow reference)")
    parser.add_argument("--cover-fraction", type=float, default=None, metavar="F",
                        help="sne cover: inner share of a patch that counts as covered, in (0, 1]; "
                             "larger = fewer patches, faster, slightly less accurate "
                             "(default 0.35; 0.3 is ~0.06 deg better for ~15 %% more time)")
    parser.add_argument("--batch-size", type=int, default=16, metavar="B",
                        help="sne: patches per model call (default 16)")
    parser.add_argument("--threads", type=int, default=None, metavar="T",
                        help="CPU threads (default: all cores)")
    parser.add_argument("--device", default="cpu", help="sne: cpu (default) or cuda[:i]")
    parser.add_argument("--drop-invalid", action="store_true",
                        help="drop points with NaN/inf coordinates (reported) instead of failing")
    parser.add_argument("--force", action="store_true",
                        help="allow OUTPUT to be the INPUT file (overwritten in place)")
    parser.add_argument("-q", "--quiet", action="store_true",
                        help="no progress bar and no summary line")


def _error(msg: str):
    from .cli import CLIError

    return CLIError(msg)


def _check_paths(inp: Path, out: Path, force: bool) -> None:
    from . import io as sio

    if not inp.exists():
        raise _error(f"{inp}: no such file")
    if inp.is_dir():
        raise _error(f"{inp}: is a directory, expected a point cloud file")
    if out.is_dir():
        raise _error(f"{out}: output path is a directory")
    for p, what in ((inp, "input"), (out, "output")):
        ext = "".join(p.suffixes[-1:]).lower()
        known = sio.READ_FORMATS if what == "input" else sio.WRITE_FORMATS
        if ext not in known:
            raise _error(f"{p}: unknown {what} extension {ext or '(none)'!r}; expected one of {' '.join(sorted(known))}")
    if out.is_dir():
        raise _error(f"{out}: output path is a directory")
    parent = out.parent if str(out.parent) else Path(".")
    if not parent.is_dir():
        raise _error(f"{out}: output folder {parent} does not exist")
    same = out.exists() and os.path.samefile(inp, out)
    if same or inp.resolve() == out.resolve():
        if not force:
            raise _error(f"{out}: is the input file; pass --force to overwrite it in place")


def _read(path: Path, drop_invalid: bool):
    """sne.io.read_cloud; with --drop-invalid NaN/inf rows are kept here and dropped downstream."""
    from . import io as sio

    try:
        return sio.read_cloud(path, allow_invalid=drop_invalid)
    except ValueError as exc:
        if "NaN" in str(exc) and not drop_invalid:
            raise _error(f"{exc} (or pass --drop-invalid)") from None
        raise


def main(args: argparse.Namespace) -> int:
    from . import io as sio
    from .api import estimate_normals

    inp, out = Path(args.input), Path(args.output)
    _check_paths(inp, out, args.force)
    if args.method != "sne":
        for flag, val, default in (("--weights", args.weights, None), ("--mode", args.mode, "cover"),
                                   ("--device", args.device, "cpu"), ("--cover-fraction", args.cover_fraction, None)):
            if val != default:
                raise _error(f"{flag} applies to --method sne only")
    elif args.k is not None:
        raise _error("--k applies to --method pca/jet only (sne's patch size and graph k come from the model)")
    if args.k is not None and args.k < 1:
        raise _error(f"--k must be a positive integer, got {args.k}")
    if args.cover_fraction is not None:
        if not 0.0 < args.cover_fraction <= 1.0:
            raise _error(f"--cover-fraction must be in (0, 1], got {args.cover_fraction}")
        if args.mode != "cover":
            raise _error("--cover-fraction applies to --mode cover only")
    if args.batch_size < 1:
        raise _error(f"--batch-size must be a positive integer, got {args.batch_size}")
    if args.threads is not None and args.threads < 1:
        raise _error(f"--threads must be a positive integer, got {args.threads}")

    cloud = _read(inp, args.drop_invalid)
    points = np.asarray(cloud.points)
    n_in = points.shape[0] if points.ndim == 2 else 0
    if n_in == 0:
        raise _error(f"{inp}: the cloud has no points")

    state: dict = {}
    t0 = time.perf_counter()
    options: dict = {}
    if args.threads is not None:
        options["threads"] = args.threads
    if args.method == "sne":
        options.update(weights=args.weights, mode=args.mode, batch_size=args.batch_size,
                       device=args.device, return_info=True)
        if args.cover_fraction is not None:
            options["cover_fraction"] = args.cover_fraction
        if not args.quiet:
            from tqdm import tqdm

            state: dict = {}

            def progress(done, total):
                bar = state.get("bar")
                if bar is None:
                    bar = state["bar"] = tqdm(total=total, unit="patch", file=sys.stderr, desc="sne estimate",
                                              dynamic_ncols=True, leave=False)
                bar.update(done - bar.n)

            options["progress"] = progress
    try:
        result = estimate_normals(points, method=args.method, k=args.k, drop_invalid=args.drop_invalid, **options)
    finally:
        if state.get("bar") is not None:
            state["bar"].close()
    normals, info = result if isinstance(result, tuple) else (result, {})
    seconds = time.perf_counter() - t0

    valid = np.isfinite(points).all(axis=1)
    n_dropped = int(n_in - np.count_nonzero(valid))
    properties = cloud.properties
    if n_dropped:
        points, normals = points[valid], normals[valid]
        properties = {name: np.asarray(v)[valid] for name, v in cloud.properties.items()}
    sio.write_cloud(out, points, np.asarray(normals, dtype=np.float32), properties=properties, like=cloud)

    if not args.quiet:
        n = n_in - n_dropped
        extra = ""
        if info.get("n_patches") is not None:
            extra = f", {info['mode']} mode, {info['n_patches']} patches"
        dropped = f", dropped {n_dropped} invalid point(s)" if n_dropped else ""
        print(
            f"sne estimate: {n} points in {seconds:.2f} s ({n / max(seconds, 1e-9):,.0f} points/s), "
            f"method {args.method}{extra}{dropped} -> {out}",
            file=sys.stderr,
        )
    return 0
