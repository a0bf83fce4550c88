"""`sne.estimate_normals`: one entry point for every method, shared with the CLI."""
from __future__ import annotations

import numpy as np

METHODS = ("sne", "pca", "jet")


def _as_points(points):
    """Accept a NumPy array, a torch tensor or an open3d PointCloud; return (array, o3d_cloud|None)."""
    cloud = None
    if type(points).__module__.startswith("open3d"):
        cloud = points
        points = np.asarray(cloud.points)
    elif type(points).__module__.startswith("torch"):
        points = points.detach().cpu().numpy()
    return points, cloud


def estimate_normals(points, method: str = "sne", k: int | None = None, **options) -> np.ndarray:
    """Estimate unoriented unit normals for a point cloud.

    points: `(N, 3)` array-like (NumPy, torch tensor) or an `open3d.geometry.PointCloud`,
        whose `normals` are filled in as well.
    method: "sne" (the shipped SNEtransformer model, default), "pca" or "jet".
    Returns `(N, 3)` float32.
    """
    points, cloud = _as_points(points)
    if method == "sne":
        from .predict import predict_normals

        normals = predict_normals(points, **options)
    elif method in ("pca", "jet"):
        from .classical import classical_normals

        normals = classical_normals(points, method=method, k=k, **options)
    else:
        raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    if cloud is not None:
        import open3d as o3d

        cloud.normals = o3d.utility.Vector3dVector(normals.astype(np.float64))
    return normals
