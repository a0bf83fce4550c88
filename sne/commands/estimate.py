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
input: x y z are read from the file; normals already in it (nx ny nz properties,
a sibling .normals file) are neither read nor checked, and are replaced.
  .xyz      columns 0-2 are x y z; any further columns are kept verbatim (never
            taken as normals) and nx ny nz are appended

output formats (by extension), one row per input point, in input order:
  .ply      input properties kept, nx ny nz added or overwritten
  .xyz      the input's columns, then nx ny nz
  .normals  PCPNet: 3 columns nx ny nz
  .pcd      fields x y z normal_x normal_y normal_z (+ input properties)
  .npy      an (N, 6) array: x y z nx ny nz
  .las .laz normals as extra dimensions nx ny nz (needs laspy; lazrs for .laz)

--drop-invalid: points with NaN/inf coordinates are left out of the estimate
and reported; they stay in the output, in place, with NaN normals (so output
rows still match input rows one to one). LAS cannot store NaN coordinates, so
.las/.laz output refuses such a cloud. Without the flag such points are an error.

The output folder is checked (exists, writable, room for the file) before any
work; the file is written atomically, so a failure, Ctrl-C or SIGTERM leaves
no partial file. The summary line (stderr) gives the point count, seconds and
points per second. Exit codes: 0 done, 2 bad input, 130 Ctrl-C, 143 SIGTERM.

examples:
  sne estimate scan.ply -o scan_normals.ply
  sne estimate scan.xyz -o scan.normals --method pca --k 20
  sne estimate big.las -o big_normals.las --threads 2 --batch-size 32
  sne estimate big.las -o big_normals.las --method pca --tile-size 50   (50 x 50 tiles, one at a time)
  sne estimate city.laz -o city_normals.laz --memory-limit 4G    (tiles sized to stay under 4 GiB)
  sne estimate city.laz -o city_normals.laz --dask local:8       (8 worker processes, one tile each at a time)
  sne estimate city.laz -o city_normals.laz --dask tcp://scheduler:8786 --resume runs/city
  sne estimate cloud.ply -o cloud.ply --force      (overwrite the input in place)
  sne estimate part.ply -o part_oriented.ply --orient          (consistent, outward normals)
  sne estimate scan.las -o scan.ply --orient --viewpoint 0 0 1.8   (towards the scanner)
"""


def _cover_fraction(text: str) -> float:
    """argparse type for --cover-fraction: a number in [MIN_COVER_FRACTION, 1]."""
    from ..predict import MIN_COVER_FRACTION

    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not MIN_COVER_FRACTION <= value <= 1.0:
        raise argparse.ArgumentTypeError(
            f"must be in [{MIN_COVER_FRACTION}, 1], got {text} (smaller values put a patch at "
            "almost every point and run far slower)")
    return value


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
    parser.add_argument("--cover-fraction", type=_cover_fraction, default=None, metavar="F",
                        help="sne cover: inner share of a patch that counts as covered, in [0.05, 1], "
                             "where points need it; larger = fewer patches, faster, slightly less accurate "
                             "(default 0.35 with one cover pass, 0.6 with two)")
    parser.add_argument("--cover-passes", type=int, choices=(1, 2), default=None, metavar="{1,2}",
                        help="sne cover: 1 (default) is one even cover; 2 covers sparsely, then again "
                             "where the predictions disagree: 1.5x faster on clean and low-noise clouds, "
                             "slower at high noise, +0.09 deg on the held-out test average")
    parser.add_argument("--batch-size", type=int, default=16, metavar="B",
                        help="sne: patches per model call (default 16)")
    parser.add_argument("--threads", type=int, default=None, metavar="T",
                        help="CPU threads (default: all available CPUs; more than that is capped, "
                             "with a warning)")
    parser.add_argument("--device", default="cpu", help="sne: cpu (default) or cuda[:i]")
    parser.add_argument("--drop-invalid", action="store_true",
                        help="leave points with NaN/inf coordinates out of the estimate (reported) "
                             "instead of failing; they keep their output row, with NaN normals")
    parser.add_argument("--orient", nargs="?", const="auto", choices=("auto", "mst", "viewpoint"), default=None,
                        help="orient the normals consistently (sne.orient_normals): auto (default when the flag "
                             "is given: towards --viewpoint when one is known, else a minimum spanning tree "
                             "with an outward check for closed shapes), mst, or viewpoint. Without the flag "
                             "the normals are unoriented")
    parser.add_argument("--viewpoint", type=float, nargs=3, default=None, metavar=("X", "Y", "Z"),
                        help="sensor position for --orient auto/viewpoint, in the cloud's coordinates "
                             "(when not given: per-point sensor fields of the file, see --sensor-fields, "
                             "else a .pcd's VIEWPOINT)")
    parser.add_argument("--sensor-fields", nargs=3, default=None, metavar=("FX", "FY", "FZ"),
                        help="--orient auto/viewpoint: the per-point properties holding each point's sensor "
                             "position (default: found by name, e.g. sensor_x, scanner_x, vp_x (PCL), "
                             "origin_x; sne.io.sensor); for .xyz give the columns, e.g. col6 col7 col8")
    parser.add_argument("--orient-k", type=int, default=None, metavar="K",
                        help="--orient mst/auto: neighbours per point in the spanning-tree graph (default 10)")
    parser.add_argument("--no-thin-walls", action="store_true",
                        help="--orient mst/auto: the plain spanning tree, without the thin-wall rules (which "
                             "orient both sides of a thin plate away from each other: wrong for two bodies "
                             "separated by a thin gap)")
    parser.add_argument("--tile-size", type=float, default=None, metavar="S",
                        help="estimate one x-y tile of S x S (cloud units) at a time, each with a halo "
                             "derived from the data (sne.tiles): pca/jet results are identical to the "
                             "whole-cloud run; a progress line per tile unless --quiet")
    parser.add_argument("--memory-limit", default=None, metavar="BYTES",
                        help="memory budget, e.g. 800M or 4G (default: half the available memory); a cloud "
                             "whose in-memory estimate would exceed it is streamed from the file in x-y tiles "
                             "sized to fit (sne.tiles.estimate_normals_file): same normals for pca/jet. "
                             "--orient mst/auto orients the whole cloud's graph in memory (up to ~520 bytes a "
                             "point) when it fits the budget, else a sample of up to 1M points whole and each "
                             "tile by the sample's vote (sne.orient_tiles)")
    parser.add_argument("--dask", default=None, metavar="ADDRESS",
                        help="estimate the tiles on a Dask cluster: tcp://host:8786 (a running scheduler; the "
                             "input and output folders must be on storage every worker sees) or local:N "
                             "(N worker processes here). Needs pip install 'sne[dask]'")
    parser.add_argument("--resume", default=None, metavar="DIR",
                        help="keep the bucketed input and every finished tile in DIR, so that rerunning the "
                             "same command after an interruption does only the missing tiles (DIR is emptied "
                             "on success)")
    parser.add_argument("--force", action="store_true",
                        help="allow OUTPUT to be the INPUT file (overwritten in place)")
    parser.add_argument("-q", "--quiet", action="store_true",
                        help="no progress bar and no summary line")


def _error(msg: str):
    from ._common import CLIError

    return CLIError(msg)


def _check_paths(inp: Path, out: Path, force: bool) -> None:
    """Input exists, extensions known, output writable: all before any work."""
    from .. import io as sio
    from ._common import check_output_file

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
    same = out.exists() and os.path.samefile(inp, out)
    if (same or inp.resolve() == out.resolve()) and not force:
        raise _error(f"{out}: is the input file; pass --force to overwrite it in place")
    check_output_file(out)


def _check_packages(inp: Path, out: Path) -> None:
    """Optional packages the formats need, checked before reading anything."""
    from ._common import check_package

    for p in (inp, out):
        ext = p.suffix.lower()
        if ext in (".las", ".laz"):
            check_package("laspy", f"{p}: {ext} files", "laspy")
        if ext == ".laz":
            check_package(("lazrs", "laszip"), f"{p}: .laz (compressed LAS)", "lazrs")


# Smallest bytes a format spends per point beyond its properties: a lower bound, so the
# free-space check only refuses outputs that surely do not fit.
_TEXT_ROW = {".xyz": 6 * 9, ".normals": 3 * 9}   # "%.6f" is at least 8 characters + separator
_BINARY_ROW = 3 * 4 + 3 * 4                     # float32 coordinates and normals at least


def _expected_output_bytes(out: Path, n: int, properties: dict) -> int:
    ext = out.suffix.lower()
    if ext in _TEXT_ROW:
        ncols = sum(1 if np.ndim(v) == 1 else int(np.shape(v)[1]) for v in properties.values())
        return n * (_TEXT_ROW[ext] + (2 * ncols if ext == ".xyz" else 0))
    if ext == ".npy":
        return n * 6 * 4
    prop_bytes = sum(np.asarray(v).itemsize * (1 if np.ndim(v) == 1 else int(np.shape(v)[1]))
                     for v in properties.values())
    return n * (_BINARY_ROW + prop_bytes) // (4 if ext == ".laz" else 1)


def _read(path: Path, drop_invalid: bool):
    """sne.io.read_cloud; with --drop-invalid NaN/inf rows are kept here and dropped downstream."""
    from .. import io as sio

    try:
        return sio.read_cloud(path, allow_invalid=drop_invalid)
    except ValueError as exc:
        if "NaN" in str(exc) and not drop_invalid:
            raise _error(f"{exc} (or pass --drop-invalid)") from None
        raise


def _check_options(args: argparse.Namespace) -> None:
    if args.method != "sne":
        for flag, val, default in (("--weights", args.weights, None), ("--mode", args.mode, "cover"),
                                   ("--device", args.device, "cpu"), ("--cover-fraction", args.cover_fraction, None),
                                   ("--cover-passes", args.cover_passes, None)):
            if val != default:
                raise _error(f"{flag} applies to --method sne only")
    elif args.k is not None:
        raise _error("--k applies to --method pca/jet only (sne's patch size and graph k come from the model)")
    if args.k is not None and args.k < 1:
        raise _error(f"--k must be a positive integer, got {args.k}")
    if args.cover_fraction is not None and args.mode != "cover":
        raise _error("--cover-fraction applies to --mode cover only")
    if args.cover_passes is not None and args.mode != "cover":
        raise _error("--cover-passes applies to --mode cover only")
    if args.batch_size < 1:
        raise _error(f"--batch-size must be a positive integer, got {args.batch_size}")
    if args.threads is not None and args.threads < 1:
        raise _error(f"--threads must be a positive integer, got {args.threads}")
    if args.orient is None and (args.viewpoint is not None or args.orient_k is not None
                                or args.sensor_fields is not None or args.no_thin_walls):
        raise _error("--viewpoint, --sensor-fields, --orient-k and --no-thin-walls apply with --orient only")
    if args.orient == "mst" and (args.viewpoint is not None or args.sensor_fields is not None):
        raise _error("--orient mst ignores --viewpoint and --sensor-fields; use --orient viewpoint or auto")
    if args.viewpoint is not None and args.sensor_fields is not None:
        raise _error("give either --viewpoint or --sensor-fields, not both")
    if args.orient_k is not None and args.orient_k < 1:
        raise _error(f"--orient-k must be a positive integer, got {args.orient_k}")
    if args.viewpoint is not None and not np.isfinite(args.viewpoint).all():
        raise _error(f"--viewpoint must be finite, got {args.viewpoint}")
    if args.tile_size is not None and not (np.isfinite(args.tile_size) and args.tile_size > 0):
        raise _error(f"--tile-size must be a finite number > 0 (the cloud's units), got {args.tile_size:g}")
    if args.memory_limit is not None:
        from ..tiles import parse_memory

        try:
            parse_memory(args.memory_limit)
        except ValueError:
            raise _error(f"--memory-limit: expected bytes or a size such as 800M or 4G, got {args.memory_limit!r}") \
                from None
    if args.dask is not None:
        from ._common import check_package

        check_package("distributed", "--dask", "'sne[dask]' (or pip install 'dask[distributed]')")


def _viewpoint(args: argparse.Namespace, cloud, valid=None):
    """The sensor position(s): --viewpoint `(3,)`; else the file's per-point sensor fields
    `(N, 3)` (sne.io.sensor: --sensor-fields or common names); else a .pcd's VIEWPOINT when it
    is not the default origin; else None."""
    if args.viewpoint is not None:
        return np.asarray(args.viewpoint, dtype=np.float64)
    from .._validate import finite_rows
    from ..io.sensor import pcd_viewpoint, sensor_positions

    try:
        found = sensor_positions(cloud, args.sensor_fields)
    except ValueError as exc:
        raise _error(f"{args.input}: {exc}") from None
    if found is not None:
        pos, names = found
        ok = finite_rows(pos)
        need = ok if valid is None else ok | ~valid  # points left out need no sensor
        if not need.all():
            raise _error(f"{args.input}: sensor position fields {' '.join(map(str, names))} are NaN/inf at "
                         f"{int(np.count_nonzero(~need))} point(s) (first at row {int(np.argmin(need))})")
        pos[~ok] = 0.0
        return pos
    return pcd_viewpoint(cloud.meta)


def main(args: argparse.Namespace) -> int:
    from .. import io as sio
    from ..api import estimate_normals
    from ._common import cap_threads, check_free_space, user_path

    inp, out = Path(args.input), Path(args.output)
    _check_options(args)
    _check_paths(inp, out, args.force)
    _check_packages(inp, out)
    threads = cap_threads(args.threads, "--threads", "estimate")
    model = None
    if args.method == "sne" and args.weights is not None:
        from ..predict import _check_device, _resolve_model

        # the C++ engine without torch where it serves, else the torch module on --device;
        # a bad weights file fails here, before the cloud is read
        model = _resolve_model(None, args.weights, _check_device(args.device))

    if _tiled_from_file(args, inp):
        return _main_tiled(args, inp, out, threads, model)

    cloud = _read(inp, args.drop_invalid)
    points = np.asarray(cloud.points)
    n_in = points.shape[0] if points.ndim == 2 else 0
    if n_in == 0:
        raise _error(f"{inp}: the cloud has no points")
    from .._validate import finite_rows

    valid = finite_rows(points)
    n_dropped = int(n_in - np.count_nonzero(valid))
    if n_dropped and out.suffix.lower() in (".las", ".laz"):
        raise _error(f"{out}: LAS cannot store the {n_dropped} point(s) with NaN/inf coordinates that "
                     "--drop-invalid keeps in place; write .ply, .pcd, .xyz, .npy or .normals instead")
    check_free_space(out, _expected_output_bytes(out, n_in, cloud.properties))

    state: dict = {}
    t0 = time.perf_counter()
    options: dict = {}
    if threads is not None:
        options["threads"] = threads
    if args.method == "sne":
        options.update(mode=args.mode, batch_size=args.batch_size, device=args.device, return_info=True)
        if model is not None:
            options["model"] = model
        if args.cover_fraction is not None:
            options["cover_fraction"] = args.cover_fraction
        if args.cover_passes is not None:
            options["cover_passes"] = args.cover_passes
        if not args.quiet and args.tile_size is None:
            from tqdm import tqdm

            def progress(done, total):
                bar = state.get("bar")
                if bar is None:
                    bar = state["bar"] = tqdm(total=total, unit="patch", file=sys.stderr, desc="sne estimate",
                                              dynamic_ncols=True, leave=False)
                if bar.total != total:  # the second cover pass adds patches
                    bar.total = total
                    bar.refresh()
                bar.update(done - bar.n)

            options["progress"] = progress
    if args.tile_size is not None:
        options.update(tile_size=args.tile_size, return_info=True)
        if not args.quiet:
            def tile_progress(r):
                print(f"sne estimate: tile {r.number}/{r.n_tiles} {r.cell}: {r.n_interior:,} points + "
                      f"{r.n_halo:,} halo ({r.halo:.4g} wide), {r.seconds:.2f} s; "
                      f"{r.points_done:,}/{r.n_points:,} points done", file=sys.stderr, flush=True)

            options["progress"] = tile_progress
    try:
        result = estimate_normals(points, method=args.method, k=args.k, drop_invalid=args.drop_invalid, **options)
    finally:
        if state.get("bar") is not None:
            state["bar"].close()
    normals, info = result if isinstance(result, tuple) else (result, {})
    oriented = ""
    if args.orient is not None:
        from ..orient import orient_normals

        viewpoint = _viewpoint(args, cloud, valid) if args.orient != "mst" else None
        if args.orient == "viewpoint" and viewpoint is None:
            raise _error("--orient viewpoint needs --viewpoint X Y Z (or sensor position fields in the file, "
                         "or a .pcd input with a VIEWPOINT)")
        # The model's and jet's sharp normals orient over PCA normals (sne/orient.py, Guide).
        guide = "pca" if viewpoint is None and args.method != "pca" else None
        normals, oinfo = orient_normals(points, normals, method=args.orient, k=args.orient_k, viewpoint=viewpoint,
                                        guide=guide, thin_walls=not args.no_thin_walls,
                                        drop_invalid=bool(n_dropped), workers=threads if threads else -1,
                                        return_info=True)
        walled = len(oinfo.get("wall_components", ()))
        walls = f"; thin walls in {walled} component{'s' if walled != 1 else ''}" if walled else ""
        oriented = f", oriented ({oinfo.get('method', args.orient)}{walls})"
    seconds = time.perf_counter() - t0

    # Every input row is written, in order; dropped points keep their coordinates and get NaN normals.
    normals = np.asarray(normals, dtype=np.float32)
    if n_dropped:
        normals = normals.copy()
        normals[~valid] = np.nan
    try:
        sio.write_cloud(out, points, normals, properties=cloud.properties, like=cloud)
    except OSError as exc:
        reason = user_path(exc.strerror or str(exc))
        raise _error(f"{out}: cannot write the output ({reason[:1].lower()}{reason[1:]})") from None

    if not args.quiet:
        n = n_in - n_dropped
        extra = ""
        if info.get("n_patches") is not None:
            extra = f", {info['mode']} mode, {info['n_patches']} patches"
        if info.get("n_tiles") is not None:
            extra += f", {info['n_tiles']} tiles (halo up to {info['halo_max']:.4g})"
        dropped = f", {n_dropped} invalid point(s) left out (NaN normals)" if n_dropped else ""
        print(
            f"sne estimate: {n} points in {seconds:.2f} s ({n / max(seconds, 1e-9):,.0f} points/s), "
            f"method {args.method}{extra}{oriented}{dropped} -> {out}",
            file=sys.stderr,
        )
    return 0


def _tiled_from_file(args: argparse.Namespace, inp: Path) -> bool:
    """Tiles streamed from the file: asked for (--tile-size, --dask, --resume), or the
    in-memory estimate would not fit --memory-limit (judged from the header or size).
    With --orient mst/auto (no sensor), also when the whole cloud's graph orientation would
    not fit: the tiles are then oriented by a sample (`sne.orient_tiles`)."""
    from ..tiles import default_memory_limit, file_points_hint, parse_memory, whole_cloud_bytes

    if args.tile_size is not None or args.dask is not None or args.resume is not None:
        return True
    limit = parse_memory(args.memory_limit) if args.memory_limit is not None else default_memory_limit()
    size = inp.stat().st_size
    if whole_cloud_bytes(0, args.method, size) > limit:
        return True
    n = file_points_hint(inp, size)
    # mst and auto without a given sensor position build the k-NN graph and trees (auto
    # with the file's own sensor positions turns the normals towards them: no graph)
    graph = args.orient == "mst" or (args.orient == "auto" and args.viewpoint is None)
    if graph and whole_cloud_bytes(n, args.method, size, orient_graph=True) > limit:
        if args.orient == "mst" or _file_sensor(args, inp) is None:
            return True
    return whole_cloud_bytes(n, args.method, size) > limit


def _file_sensor(args: argparse.Namespace, inp: Path):
    """The file's per-point sensor position fields (names) or .pcd VIEWPOINT, or None."""
    from ..io import stream
    from ..tiles import _file_sensor as find

    src = stream.open_source(inp)
    try:
        return find(src, inp, args.sensor_fields)
    except ValueError as exc:
        raise _error(str(exc)) from None
    finally:
        src.close()


def _main_tiled(args: argparse.Namespace, inp: Path, out: Path, threads, model) -> int:
    """`sne estimate` through `sne.tiles.estimate_normals_file` (see --memory-limit)."""
    from ..tiles import TileError, estimate_normals_file

    options: dict = {}
    if args.orient is not None:
        # Towards the sensor is point by point; mst, and auto without a sensor, orient a
        # sample of the cloud whole and each tile by its vote (sne.orient_tiles).
        options.update(orient=args.orient, viewpoint=args.viewpoint, sensor_fields=args.sensor_fields)
        if args.orient != "viewpoint":
            options.update(orient_k=args.orient_k, thin_walls=not args.no_thin_walls)
    if threads is not None:
        options["threads"] = threads
    if args.method == "sne":
        options.update(mode=args.mode, batch_size=args.batch_size, device=args.device)
        if args.weights is not None:
            options["weights"] = str(Path(args.weights).resolve()) if args.dask else args.weights
            if not args.dask:
                options["model"] = model
        if args.cover_fraction is not None:
            options["cover_fraction"] = args.cover_fraction
        if args.cover_passes is not None:
            options["cover_passes"] = args.cover_passes
    t0 = time.perf_counter()

    def log(text):
        if not args.quiet:
            print(f"sne estimate: {text}", file=sys.stderr, flush=True)

    def tile_progress(r):
        if args.quiet:
            return
        elapsed = time.perf_counter() - t0
        eta = elapsed / max(r.points_done, 1) * (r.n_points - r.points_done) if r.number < r.n_tiles else 0.0
        print(f"sne estimate: tile {r.number}/{r.n_tiles} {r.cell}: {r.n_interior:,} points + {r.n_halo:,} halo "
              f"({r.halo:.4g} wide), {r.seconds:.2f} s; {r.points_done:,}/{r.n_points:,} points done, "
              f"{elapsed:.0f} s elapsed, ETA {eta:.0f} s", file=sys.stderr, flush=True)

    from ._common import check_free_space

    # The output, plus the work folder beside it (20 B a point bucketed, 20 B a point of parts,
    # and 20 more of oriented parts for the graph orientation).
    per_point = 60 if options.get("orient") in ("mst", "auto") else 40
    check_free_space(out, inp.stat().st_size + per_point * (inp.stat().st_size // 24))
    client, close = None, None
    if args.dask is not None:
        from ..distributed import connect

        log(f"connecting to Dask ({args.dask})")
        client, close = connect(args.dask)
    try:
        info = estimate_normals_file(inp, out, args.method, args.k, tile_size=args.tile_size,
                                     memory_limit=args.memory_limit, drop_invalid=args.drop_invalid, client=client,
                                     resume=args.resume, progress=tile_progress, log=log, **options)
    except TileError as exc:
        kept = f" (finished tiles kept in {args.resume})" if args.resume else ""
        raise _error(f"{inp}: {exc}{kept}") from None
    except ValueError as exc:
        if "sensor position" in str(exc):  # --drop-invalid would not help there
            raise _error(str(exc)) from None
        if "NaN" in str(exc) and not args.drop_invalid:
            raise _error(f"{exc} (or pass --drop-invalid)") from None
        raise
    finally:
        if close is not None:
            close()
    if not args.quiet:
        n, seconds = info["n_valid"], time.perf_counter() - t0
        extra = f", {info['mode']} mode, {info['n_patches']} patches" if args.method == "sne" else ""
        if info.get("tiled"):
            extra += (f", {info['n_tiles']} tiles (halo up to {info['halo_max']:.4g}, tile size {info['tile_size']:.4g})"
                      f"{' on Dask' if client is not None else ''}")
        dropped = f", {info['n_invalid']} invalid point(s) left out (NaN normals)" if info.get("n_invalid") else ""
        oriented = ""
        if info.get("orient"):
            how = "" if info.get("orient_whole", True) else f", by a {info['orient_sample']:,}-point sample"
            oriented = f", oriented ({info['orient']}{how})"
        print(f"sne estimate: {n} points in {seconds:.2f} s ({n / max(seconds, 1e-9):,.0f} points/s), "
              f"method {args.method}{extra}{oriented}{dropped} -> {out}", file=sys.stderr)
    return 0
