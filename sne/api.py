"""`sne.estimate_normals`: one entry point for every method, shared with the CLI.

Stage: the library's front door. In: a cloud (NumPy, torch, open3d; any real dtype).
It crosses the boundary once (`sne._validate.as_cloud`), then goes to the model
(`sne.predict`) or the classical fits (`sne.classical`). Out: `(N, 3)` float32 unit
normals, row for row with the input (NaN rows for dropped invalid points).
"""
from __future__ import annotations

import numpy as np

from ._validate import as_cloud

METHODS = ("sne", "pca", "jet")


def estimate_normals(
    points,
    method: str = "sne",
    k: int | None = None,
    *,
    drop_invalid: bool = False,
    tile_size: float | None = None,
    **options,
) -> np.ndarray:
    """Estimate unoriented unit normals for a point cloud.

    points: `(N, 3)` array-like (NumPy of any real dtype, torch tensor) or an
        `open3d.geometry.PointCloud`, whose `normals` are filled in as well.
        Georeferenced coordinates (UTM, 1e6 m; float64 or scaled integers) are fine:
        the cloud is centred in float64 before anything goes to float32.
    method: "sne" (the shipped SNEtransformer model, default), "pca" or "jet".
    k: neighbourhood size for "pca"/"jet" (None: that method's default). "sne" takes
        its patch size and graph k from the model, so `k` must be None there.
    drop_invalid: rows with NaN/inf coordinates raise ValueError (with their count)
        by default; with True they are left out and their output rows are NaN.
    tile_size: None (default) estimates the whole cloud at once; a size in the cloud's
        units estimates it one x-y tile (plus a halo) at a time with
        `sne.tiles.estimate_normals_tiled` (PCA/jet results identical; options["progress"]
        then receives a `sne.tiles.TileReport` per tile).
    options: passed on to `sne.predict.predict_normals` ("sne": model, weights, mode,
        query_indices, batch_size, threads or workers, device, seed, progress, chunk_size, ...)
        or `sne.classical.classical_normals` ("pca"/"jet").
    Returns `(N, 3)` float32 (for "sne" with `query_indices`, `(M, 3)`). With
    `return_info=True` returns `(normals, info)` (info from the method, plus
    n_points / n_valid / n_invalid).
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    o3d_cloud = points if type(points).__module__.startswith("open3d") else None
    if tile_size is not None:
        from .tiles import estimate_normals_tiled

        result = estimate_normals_tiled(points, tile_size, method, k, drop_invalid=drop_invalid, **options)
        normals = result[0] if isinstance(result, tuple) else result
    elif method == "sne":
        if k is not None:
            raise ValueError("k is not used by method 'sne' (the model fixes its patch size and graph k)")
        from .predict import MIN_POINTS, predict_normals

        cloud = as_cloud(points, "points", allow_invalid=drop_invalid, min_points=MIN_POINTS)
        result = predict_normals(cloud, drop_invalid=drop_invalid, **options)
        normals = result[0] if isinstance(result, tuple) else result
    else:
        from .classical import classical_normals

        cloud = as_cloud(points, "points", allow_invalid=drop_invalid, min_points=1)
        if k is not None:
            options["k"] = k
        threads = options.pop("threads", None)
        if threads is not None:
            options["workers"] = threads
        want_info = bool(options.pop("return_info", False))
        est, cinfo = classical_normals(cloud, method=method, return_info=True, **options)
        est = np.asarray(est, dtype=np.float32)
        if cloud.valid is not None:
            normals = np.full((cloud.n_input, 3), np.nan, dtype=np.float32)
            normals[cloud.valid] = est
        else:
            normals = est
        result = normals
        if want_info:
            cinfo = dict(cinfo)
            cinfo.update(n_points=cloud.n_input, n_valid=est.shape[0], n_invalid=cloud.n_input - est.shape[0])
            result = (normals, cinfo)
    if o3d_cloud is not None:
        import open3d as o3d

        o3d_cloud.normals = o3d.utility.Vector3dVector(np.asarray(normals, dtype=np.float64))
    return result


def estimate_normals_file(
    input_path,
    output_path,
    method: str = "sne",
    k: int | None = None,
    *,
    tile_size: float | None = None,
    memory_limit=None,
    drop_invalid: bool = False,
    client=None,
    resume=None,
    progress=None,
    log=None,
    orient: str | None = None,
    viewpoint=None,
    sensor_fields=None,
    orient_k: int | None = None,
    thin_walls: bool = True,
    **options,
) -> dict:
    """Estimate normals for a point cloud file and write them, with memory bounded by a
    budget: what `sne estimate` runs.

    input_path: any format `sne.io.read_cloud` reads (.npy, binary PLY and LAS/LAZ are
        read in chunks, .xyz and ASCII PLY parsed in blocks; PCD is read whole).
    output_path: any format `sne.io.write_cloud` writes; one row per input row, in input
        order, every input property kept; written atomically (a failure leaves nothing).
    method, k, drop_invalid, options: as for `estimate_normals` ("sne": weights, mode,
        batch_size, threads, device, cover_fraction, cover_passes, seed, ...; "pca"/"jet": radius, order,
        threads). `model=` is accepted without `client`.
    tile_size: None: the cloud is estimated whole when the estimate fits `memory_limit`,
        else in x-y tiles sized to fit it; a size (cloud units) forces those tiles.
    memory_limit: the budget, bytes or "800M" / "2G" (default: half the available memory).
    client: a `distributed.Client` (optional extra `sne[dask]`): one task per tile on its
        workers, which read the tiles from a work folder next to `output_path` (storage
        every worker must see). Results are identical to the one-process tiled run.
    resume: a folder that keeps the bucketed input and the finished tiles; rerunning with
        the same folder, input and options does only the missing tiles. Emptied on success.
    progress: called with a `sne.tiles.TileReport` after each tile; log: called with a
        line of text at each stage.
    orient: None (unoriented normals), "viewpoint", "mst" or "auto" (`sne.orient_normals`).
        "viewpoint" turns each normal towards its sensor, point by point, on tiles and Dask
        too. The sensor: `viewpoint` `(3,)` (a static scan), else per-point position
        properties of the file, `sensor_fields` (three names) or found by the common names
        of `sne.io.sensor` (sensor_x/y/z, scanner_x, vp_x, ...), else a .pcd's VIEWPOINT;
        none of them: ValueError. "auto" does that when the sensor is known, else what
        "mst" does: the spanning-tree orientation (auto: with the outward check and
        dipole step) of the whole cloud when its graph fits `memory_limit` and no tiles
        were asked for; on tiles, of a sample of the cloud (up to 1M points,
        `sne.orient_tiles`), whose vote then orients each tile's own spanning forest.
        The model's and jet's normals are oriented over PCA normals (`guide="pca"`).
    orient_k, thin_walls: "mst"/"auto": as `k` and `thin_walls` of `sne.orient_normals`.
    Tiled "pca"/"jet" normals are identical to the whole-cloud run (`sne.tiles`); the
    model's equal it up to float rounding in practice (its cover is keyed by input row
    and local; not proven). Temporary files (a hidden
    folder next to `output_path`) are removed on success, failure and Ctrl-C.
    Returns a dict: n_points, n_valid, n_invalid, tiled, streamed, n_tiles, tile_size,
    halo_max, halo_points, seconds (and n_patches for "sne"; orient: the method, when
    oriented, and on tiles by the graph orient_sample, orient_whole (whether the sample
    was the whole cloud), orient_components, orient_flipped_components).
    """
    from .tiles import estimate_normals_file as run

    return run(input_path, output_path, method, k, tile_size=tile_size, memory_limit=memory_limit,
               drop_invalid=drop_invalid, client=client, resume=resume, progress=progress, log=log, orient=orient,
               viewpoint=viewpoint, sensor_fields=sensor_fields, orient_k=orient_k,
               thin_walls=thin_walls, **options)
