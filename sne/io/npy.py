"""`.npy` point clouds.

In: an `(N, 3)` or `(N, 6)` numeric array (x y z [nx ny nz]) or a structured
array with x, y, z [nx, ny, nz] fields. Out: a `Cloud`. Writing: `(N, 3)` or
`(N, 6)` floating point.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .._atomic import atomic_write
from ._common import NORMAL_NAMES, Cloud, finish, from_structured


def read_cloud_npy(path) -> Cloud:
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"{path}: is a directory, expected a .npy file")
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        arr = np.load(path, allow_pickle=False)
    except PermissionError as exc:
        raise PermissionError(f"{path}: cannot read the .npy file: permission denied") from exc
    except (ValueError, OSError, EOFError) as exc:
        raise ValueError(f"{path}: not a readable .npy file (truncated or corrupt?): {exc}") from None
    if not isinstance(arr, np.ndarray):
        raise ValueError(f"{path}: expected a single array, got {type(arr).__name__}")
    if arr.dtype.names:
        return from_structured(path, arr, {"format": ".npy"}, NORMAL_NAMES)
    if arr.ndim != 2 or arr.shape[1] not in (3, 6) or not np.issubdtype(arr.dtype, np.number):
        raise ValueError(f"{path}: expected an (N, 3) or (N, 6) numeric array, got shape {arr.shape} dtype {arr.dtype}")
    normals = arr[:, 3:6] if arr.shape[1] == 6 else None
    return finish(path, arr[:, :3], normals, {}, {"format": ".npy", "point_dtype": arr.dtype})



def write_cloud_npy(path, points, normals, props, meta) -> None:
    arr = points if normals is None else np.concatenate([points, normals.astype(points.dtype)], axis=1)
    if not np.issubdtype(arr.dtype, np.floating):
        arr = arr.astype(np.float64)
    with atomic_write(path, "wb") as fh:
        np.save(fh, np.ascontiguousarray(arr), allow_pickle=False)
