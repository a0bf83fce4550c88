"""Surface reconstruction from oriented normals: the downstream proof of orientation.

Stage: after normals (`sne.estimate_normals`) and orientation (`sne.orient_normals`).
In: points `(N, 3)` and oriented unit normals `(N, 3)`. Out: a triangle mesh, vertices
`(V, 3)` float64 and faces `(F, 3)` int64, by screened Poisson reconstruction (Kazhdan
and Hoppe 2013) through Open3D, an optional dependency. A wrong flip shows up as a blob
or a hole, which is the point of having it next to the orientation.

Poisson closes every surface, also where there are no samples. Two trims remove the
spurious part, each vertex with its faces:
* density: the vertices whose Poisson density (how many samples support them) is in the
  lowest `trim_quantile` (Open3D's documented recipe);
* distance: the vertices farther than `trim_distance` sampling scales from every input
  point; the scale is the larger of the octree cell (at `depth`) and the median distance
  from a point to its 10th nearest neighbour (a sparse or noisy cloud's surface lies
  farther from its samples than one cell). The quantile alone misses large spurious
  sheets: they have few vertices (big triangles), so a fixed share of the vertices does
  not reach them. A scan's mixed pixels and outliers grew such a bubble, 70 % of one
  mesh's area (bench/RESULTS.md, Orientation, reconstruction).
"""
from __future__ import annotations

import numpy as np

from ._validate import as_cloud, check_int

__all__ = ["oriented_normals", "poisson_mesh"]

_SCALE_NEIGHBOUR = 10  # the distance trim's sampling scale: the median distance to this neighbour


def _open3d():
    try:
        import open3d as o3d
    except ImportError:
        raise ImportError("surface reconstruction needs Open3D: pip install open3d") from None
    return o3d


def poisson_mesh(points, normals, *, depth: int = 9, trim_quantile: float = 0.02, trim_distance: float = 3.0,
                 workers: int = -1):
    """Screened Poisson mesh of an oriented cloud.

    points: `(N, 3)` any real dtype (centred in float64 first, like every entry point).
    normals: `(N, 3)` oriented normals (finite, non-zero). depth: octree depth (6..12;
    9 is about 500^3 cells). trim_quantile: share of lowest-density vertices removed, in [0, 0.5).
    trim_distance: vertices farther than this many sampling scales from every input point
    are removed (0 keeps them); the scale is max(octree cell = the cloud's largest extent
    x 1.1 / 2^depth as in Open3D's octree, median 10th-neighbour distance).
    Returns `(vertices (V, 3) float64, faces (F, 3) int64)` in the points' coordinates.
    """
    cloud = as_cloud(points, "points", min_points=3)
    nrm = np.asarray(normals, dtype=np.float64)
    if nrm.shape != (cloud.n_input, 3):
        raise ValueError(f"normals: expected shape ({cloud.n_input}, 3) like points, got {nrm.shape}")
    length = np.linalg.norm(nrm, axis=1)
    if not np.isfinite(nrm).all() or not (length > 0).all():
        raise ValueError("normals: expected finite, non-zero vectors (orient the estimate first)")
    depth = check_int(depth, "depth", lo=4, hi=12)
    if not 0.0 <= float(trim_quantile) < 0.5:
        raise ValueError(f"trim_quantile must be in [0, 0.5), got {trim_quantile!r}")
    if not (np.isfinite(trim_distance) and trim_distance >= 0):
        raise ValueError(f"trim_distance must be a finite number >= 0, got {trim_distance!r}")
    o3d = _open3d()
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud.points.astype(np.float64)))
    pc.normals = o3d.utility.Vector3dVector(nrm / length[:, None])
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        mesh, density = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
            pc, depth=depth, n_threads=workers if workers and workers > 0 else -1)
    density = np.asarray(density)
    remove = np.zeros(density.shape, dtype=bool)
    if trim_quantile > 0 and density.size:
        remove |= density < np.quantile(density, trim_quantile)
    if trim_distance > 0 and density.size:
        from .knn import KDTree

        pts = cloud.points  # the internal frame, like the mesh's vertices here
        nw = workers if workers and workers > 0 else -1
        tree = KDTree(pts)
        cell = 1.1 * float(np.max(pts.max(axis=0) - pts.min(axis=0))) / 2 ** depth
        kth = min(_SCALE_NEIGHBOUR + 1, len(pts))  # the point itself comes first
        spacing = float(np.median(tree.query(pts, kth, workers=nw)[0][:, -1]))
        dist = tree.query(np.asarray(mesh.vertices), 1, workers=nw)[0][:, 0]
        remove |= dist > trim_distance * max(cell, spacing)
    if remove.any():
        mesh.remove_vertices_by_mask(remove)
    vertices = cloud.frame.to_user(np.asarray(mesh.vertices))
    faces = np.asarray(mesh.triangles, dtype=np.int64)
    return vertices, faces


def oriented_normals(points, method: str = "sne", k: int | None = None, *, orient: str = "auto", viewpoint=None,
                     threads: int | None = None, **options) -> np.ndarray:
    """Normals for `poisson_mesh`: `sne.estimate_normals(points, method, k, **options)`, then
    `sne.orient_normals(..., method=orient, viewpoint=viewpoint)`. Without a viewpoint, the
    sharp normals of "sne"/"jet" are oriented with `guide="pca"`: they propagate signs badly
    across creases and thin noisy parts (sne/orient.py, Guide).
    Returns `(N, 3)` float32 oriented normals (what `sne reconstruct` meshes)."""
    from .api import estimate_normals
    from .orient import orient_normals

    if threads:
        options["threads"] = threads
    normals = estimate_normals(points, method=method, k=k, **options)
    guide = "pca" if viewpoint is None and orient != "viewpoint" and method != "pca" else None
    return orient_normals(points, normals, method=orient, viewpoint=viewpoint, guide=guide, workers=threads or -1)
