"""Surface reconstruction from oriented normals: the downstream proof of orientation.

Stage: after normals (`sne.estimate_normals`) and orientation (`sne.orient_normals`).
In: points `(N, 3)` and oriented unit normals `(N, 3)`. Out: a triangle mesh, vertices
`(V, 3)` float64 and faces `(F, 3)` int64, by screened Poisson reconstruction (Kazhdan
and Hoppe 2013) through Open3D, an optional dependency. A wrong flip shows up as a blob
or a hole, which is the point of having it next to the orientation.

Poisson closes every surface, also where there are no samples; the vertices whose
Poisson density (how many samples support them) is in the lowest `trim_quantile` are
removed, with their faces (Open3D's documented recipe for trimming spurious surface).
"""
from __future__ import annotations

import numpy as np

from ._validate import as_cloud, check_int

__all__ = ["poisson_mesh"]


def _open3d():
    try:
        import open3d as o3d
    except ImportError:
        raise ImportError("surface reconstruction needs Open3D: pip install open3d") from None
    return o3d


def poisson_mesh(points, normals, *, depth: int = 9, trim_quantile: float = 0.02, workers: int = -1):
    """Screened Poisson mesh of an oriented cloud.

    points: `(N, 3)` any real dtype (centred in float64 first, like every entry point).
    normals: `(N, 3)` oriented normals (finite, non-zero). depth: octree depth (6..12;
    9 is about 500^3 cells). trim_quantile: share of lowest-density vertices removed, in [0, 0.5).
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
    o3d = _open3d()
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud.points.astype(np.float64)))
    pc.normals = o3d.utility.Vector3dVector(nrm / length[:, None])
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        mesh, density = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
            pc, depth=depth, n_threads=workers if workers and workers > 0 else -1)
    density = np.asarray(density)
    if trim_quantile > 0 and density.size:
        mesh.remove_vertices_by_mask(density < np.quantile(density, trim_quantile))
    vertices = cloud.frame.to_user(np.asarray(mesh.vertices))
    faces = np.asarray(mesh.triangles, dtype=np.int64)
    return vertices, faces
