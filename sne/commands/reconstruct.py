"""`sne reconstruct INPUT -o MESH`: normals, orientation and a screened Poisson mesh.

Estimates normals (`sne.estimate_normals`), orients them (`sne.orient_normals`, auto:
towards `--viewpoint` or the file's per-point sensor fields (`sne.io.sensor`) when known,
else a spanning tree with an outward check; for --method sne/jet the tree runs over PCA
normals as the guide, see sne/orient.py) and meshes the cloud (`sne.reconstruct.poisson_mesh`, Open3D, density and distance trims).
The mesh is written atomically (a temporary file renamed into place) as .ply, .obj,
.off or .stl.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from ._common import CLIError, cap_threads, check_output_file, check_package

MESH_FORMATS = (".ply", ".obj", ".off", ".stl")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("input", metavar="INPUT", help="point cloud: .xyz .ply .pcd .npy .las/.laz")
    p.add_argument("-o", "--output", required=True, metavar="MESH", help="mesh file: .ply .obj .off .stl")
    p.add_argument("--method", choices=("sne", "pca", "jet"), default="sne", help="normal estimator (default sne)")
    p.add_argument("--k", type=int, default=None, help="neighbourhood size for --method pca/jet")
    p.add_argument("--weights", default=None, metavar="PATH", help="SNEtransformer checkpoint (default: shipped)")
    p.add_argument("--orient", choices=("auto", "mst", "viewpoint"), default="auto",
                   help="orientation method (default auto)")
    p.add_argument("--viewpoint", type=float, nargs=3, default=None, metavar=("X", "Y", "Z"),
                   help="sensor position for --orient auto/viewpoint (default: per-point sensor fields of "
                        "the file, e.g. sensor_x/y/z or vp_x/y/z, when it has them)")
    p.add_argument("--depth", type=int, default=9, help="Poisson octree depth, 4..12 (default 9)")
    p.add_argument("--trim", type=float, default=0.02, metavar="Q",
                   help="remove the vertices of the lowest Q density quantile (default 0.02; 0 keeps all)")
    p.add_argument("--trim-distance", type=float, default=3.0, metavar="C",
                   help="remove the vertices farther than C sampling scales (the larger of the octree cell "
                        "and the median 10th-neighbour distance) from every input point (default 3; 0 keeps them)")
    p.add_argument("--threads", type=int, default=None, help="CPU threads (default: all available)")
    p.add_argument("--force", action="store_true", help="overwrite MESH if it exists")
    p.add_argument("-q", "--quiet", action="store_true", help="no summary line")


def main(args) -> int:
    inp, out = Path(args.input), Path(args.output)
    if out.suffix.lower() not in MESH_FORMATS:
        raise CLIError(f"{out}: unknown mesh extension {out.suffix or '(none)'!r}; expected one of "
                       f"{' '.join(MESH_FORMATS)}")
    if not inp.is_file():
        raise CLIError(f"{inp}: no such file")
    if out.exists() and not args.force:
        raise CLIError(f"{out}: exists; pass --force to overwrite it")
    if args.orient == "mst" and args.viewpoint is not None:
        raise CLIError("--orient mst ignores --viewpoint; use --orient viewpoint or auto")
    if args.method == "sne" and args.k is not None:
        raise CLIError("--k applies to --method pca/jet only")
    if not 4 <= args.depth <= 12:
        raise CLIError(f"--depth must be in 4..12, got {args.depth}")
    if not 0.0 <= args.trim < 0.5:
        raise CLIError(f"--trim must be in [0, 0.5), got {args.trim}")
    if not (np.isfinite(args.trim_distance) and args.trim_distance >= 0):
        raise CLIError(f"--trim-distance must be a finite number >= 0, got {args.trim_distance}")
    check_package("open3d", "sne reconstruct (screened Poisson)", "open3d")   # before any work
    check_output_file(out, what="mesh")
    _check_memory(inp, args)
    threads = cap_threads(args.threads, "--threads", "reconstruct")

    from .. import io as sio
    from ..reconstruct import oriented_normals, poisson_mesh

    t0 = time.perf_counter()
    cloud = sio.read_cloud(inp)
    opts = {"threads": threads}
    if args.weights is not None:
        opts["weights"] = args.weights
    viewpoint = None if args.viewpoint is None else np.asarray(args.viewpoint, dtype=np.float64)
    if viewpoint is None and args.orient != "mst":
        from ..io.sensor import sensor_positions

        found = sensor_positions(cloud)  # per-point sensor fields of the file (sne.io.sensor), if any
        if found is not None:
            viewpoint = found[0]
            if not np.isfinite(viewpoint).all():
                raise CLIError(f"{inp}: sensor position fields {' '.join(found[1])} hold NaN/inf")
    if args.orient == "viewpoint" and viewpoint is None:
        raise CLIError("--orient viewpoint needs --viewpoint X Y Z (or sensor position fields in the file)")
    normals = oriented_normals(cloud.points, args.method, args.k, orient=args.orient, viewpoint=viewpoint, **opts)
    vertices, faces = poisson_mesh(cloud.points, normals, depth=args.depth, trim_quantile=args.trim,
                                   trim_distance=args.trim_distance, workers=threads or -1)
    _write_mesh(out, vertices, faces)
    if not args.quiet:
        print(f"sne reconstruct: {len(cloud)} points -> {len(vertices)} vertices, {len(faces)} faces in "
              f"{time.perf_counter() - t0:.1f} s -> {out}", file=sys.stderr)
    return 0


def _check_memory(inp: Path, args) -> None:
    """Refuse, before reading it, a cloud whose estimate or orientation (the k-NN graph and
    its trees, unless towards --viewpoint) would need more memory than this process has."""
    from ..tiles import available_memory, file_points_hint, whole_cloud_bytes
    from ._common import gib

    size = inp.stat().st_size
    n = file_points_hint(inp, size)
    graph = args.orient == "mst" or (args.orient == "auto" and args.viewpoint is None)
    need = whole_cloud_bytes(n, args.method, size, orient_graph=graph)
    have = available_memory()
    if need > have:
        raise CLIError(f"{inp}: about {n:,} points, whose normals and orientation need about {gib(need)} "
                       f"in memory, more than the {gib(have)} available; reconstruct a subsample, or "
                       "orient towards the sensor (--viewpoint X Y Z), which needs no graph")


def _write_mesh(path: Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    """Through Open3D into a temporary file next to `path`, renamed into place (atomic)."""
    import open3d as o3d

    from .._atomic import atomic_path

    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(faces))
    with atomic_path(path, suffix=path.suffix) as tmp:
        if not o3d.io.write_triangle_mesh(tmp, mesh):
            raise CLIError(f"{path}: Open3D could not write the mesh")
