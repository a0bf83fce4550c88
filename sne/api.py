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


def estimate_normals(
    points,
    method: str = "sne",
    k: int | None = None,
    *,
    drop_invalid: bool = False,
    **options,
) -> np.ndarray:
    """Estimate unoriented unit normals for a point cloud.

    points: `(N, 3)` array-like (NumPy of any real dtype, torch tensor) or an
        `open3d.geometry.PointCloud`, whose `normals` are filled in as well.
    method: "sne" (the shipped SNEtransformer model, default), "pca" or "jet".
    k: neighbourhood size for "pca"/"jet" (None: that method's default). "sne" takes
        its patch size and graph k from the model, so `k` must be None there.
    drop_invalid: rows with NaN/inf coordinates raise ValueError (with their count)
        by default; with True they are left out and their output rows are NaN.
    options: passed on to `sne.predict.predict_normals` ("sne": model, weights, mode,
        query_indices, batch_size, threads, device, seed, progress, chunk_size, ...)
        or `sne.classical.classical_normals` ("pca"/"jet").
    Returns `(N, 3)` float32 (for "sne" with `query_indices`, `(M, 3)`). With
    `return_info=True` returns `(normals, info)` (info from the method, plus
    n_points / n_valid / n_invalid).
    """
    from .predict import check_points

    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    points, cloud = _as_points(points)
    if method == "sne":
        if k is not None:
            raise ValueError("k is not used by method 'sne' (the model fixes its patch size and graph k)")
        from .predict import predict_normals

        result = predict_normals(points, drop_invalid=drop_invalid, **options)
        normals = result[0] if isinstance(result, tuple) else result
    else:
        from .classical import classical_normals

        valid_pts, mask = check_points(points, drop_invalid=drop_invalid)
        if k is not None:
            options["k"] = k
        threads = options.pop("threads", None)
        if threads is not None:
            options["workers"] = threads
        want_info = bool(options.pop("return_info", False))
        est, cinfo = classical_normals(valid_pts, method=method, return_info=True, **options)
        est = np.asarray(est, dtype=np.float32)
        if mask is not None:
            normals = np.full((mask.shape[0], 3), np.nan, dtype=np.float32)
            normals[mask] = est
        else:
            normals = est
        result = normals
        if want_info:
            cinfo = dict(cinfo)
            n_all = mask.shape[0] if mask is not None else est.shape[0]
            cinfo.update(n_points=n_all, n_valid=est.shape[0], n_invalid=n_all - est.shape[0])
            result = (normals, cinfo)
    if cloud is not None:
        import open3d as o3d

        cloud.normals = o3d.utility.Vector3dVector(np.asarray(normals, dtype=np.float64))
    return result
