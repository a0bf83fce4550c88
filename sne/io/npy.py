"""`.npy` point clouds.

In: an `(N, 3)` or `(N, 6)` real array (x y z [nx ny nz]) or a structured
array with x, y, z [nx, ny, nz] fields (every other field a property). Out: a
`Cloud`. The header is parsed on its own (never `np.load` on an untrusted
file) and checked before anything is allocated: shape times itemsize must equal
the bytes after the header. Writing: `(N, 3)` / `(N, 6)` floating point, or a
structured array when there are properties.
"""
from __future__ import annotations

import math

import numpy as np

from .._atomic import atomic_write
from ._common import NORMAL_NAMES, CloudFileError, finish, from_structured, open_check, reader_errors, structured


def _header(path, fh):
    fmt = np.lib.format
    try:
        version = fmt.read_magic(fh)
        if version == (1, 0):
            shape, fortran, dtype = fmt.read_array_header_1_0(fh)
        elif version == (2, 0):
            shape, fortran, dtype = fmt.read_array_header_2_0(fh)
        else:
            raise CloudFileError(f"{path}: not a readable .npy file (format version {version}; 1.0 and 2.0 are supported)")
    except CloudFileError:
        raise
    except Exception as exc:  # noqa: BLE001 -- numpy raises ValueError, SyntaxError, TokenError, ... on a bad header
        msg = str(exc).split("\n")[0][:160]
        raise CloudFileError(f"{path}: not a readable .npy file (bad header: {msg})") from None
    return shape, fortran, dtype


def read_cloud_npy(path):
    with open_check(path, ".npy") as fh, reader_errors(path, ".npy"):
        shape, fortran, dtype = _header(path, fh)
        if dtype.hasobject:
            raise CloudFileError(f"{path}: .npy holds Python objects (pickled data is never loaded)")
        if dtype.itemsize == 0:
            raise CloudFileError(f"{path}: .npy dtype {dtype} has no bytes per item")
        if any(d < 0 for d in shape):
            raise CloudFileError(f"{path}: .npy header has a negative dimension in shape {shape}")
        count = math.prod(shape)
        need = count * dtype.itemsize
        start = fh.tell()
        fh.seek(0, 2)
        have = fh.tell() - start
        if need != have:
            what = "truncated" if need > have else f"{have - need} bytes after the array"
            raise CloudFileError(f"{path}: .npy header says shape {shape} of {dtype} ({need} bytes), "
                                 f"the file holds {have} ({what})")
        fh.seek(start)
        arr = np.frombuffer(fh.read(need), dtype=dtype, count=count).reshape(shape, order="F" if fortran else "C")
        if arr.dtype.names:
            if arr.ndim != 1:
                raise CloudFileError(f"{path}: expected a 1-D structured array, got shape {arr.shape}")
            return from_structured(path, arr, {"format": ".npy"}, NORMAL_NAMES)
        if arr.ndim != 2 or arr.shape[1] not in (3, 6) or arr.dtype.kind not in "biuf":
            raise CloudFileError(f"{path}: expected an (N, 3) or (N, 6) real array, got shape {arr.shape} "
                                 f"dtype {arr.dtype}")
        normals = arr[:, 3:6] if arr.shape[1] == 6 else None
        return finish(path, arr[:, :3], normals, {}, {"format": ".npy", "point_dtype": arr.dtype})


def write_cloud_npy(path, points, normals, props, meta) -> None:
    """`(N, 3)` / `(N, 6)` without properties; with them, a structured array x y z, properties, nx ny nz."""
    if props:
        pdt = points.dtype if points.dtype.kind == "f" else np.dtype(np.float64)
        arr = structured(path, points, normals, props, pdt, NORMAL_NAMES)
    else:
        arr = points if normals is None else np.concatenate([points, normals.astype(points.dtype)], axis=1)
        if not np.issubdtype(arr.dtype, np.floating):
            arr = arr.astype(np.float64)
    with atomic_write(path, "wb") as fh:
        np.save(fh, np.ascontiguousarray(arr), allow_pickle=False)
