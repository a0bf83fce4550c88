"""Point cloud file I/O: one module per format behind `read_cloud` / `write_cloud`.

PCPNet text files (`.xyz`, `.normals`, `.pidx`, `.curv`: `text`), `.npy`
(`npy`), PLY (ASCII and binary: `ply`), PCD (ASCII and binary;
``binary_compressed`` is not supported: `pcd`) and LAS/LAZ (optional,
``pip install laspy`` -- plus ``lazrs`` for LAZ: `las`). Every writer is atomic
(`sne._atomic.atomic_write`): a failure never leaves a partial file.

High level, used by the CLI:

* ``read_cloud(path) -> Cloud``: ``points`` `(N, 3)` float64, ``normals``
  `(N, 3)` float32 or None, ``properties`` (every other per-point field, by
  name, in file order, with its stored dtype) and ``meta`` (format details
  that ``write_cloud(..., like=cloud)`` reuses: PLY/PCD encoding, the stored
  coordinate dtype, other PLY elements, the LAS header).
* ``write_cloud(path, points, normals=None, properties=None, like=None)``
  picks the format from the extension (see ``WRITE_FORMATS``).

Clouds larger than memory: `sne.io.stream` reads the same formats in chunks (memory
maps, laspy's chunk iterator, text blocks) and writes them chunk by chunk, for
`sne.tiles.estimate_normals_file`.

Every reader failure is a `CloudFileError` (a ValueError) whose one-line
message names the file and the problem (the line or field where it helps);
missing files, directories and permission problems stay FileNotFoundError,
IsADirectoryError and PermissionError, also naming the file. Header counts are
checked against the file size before anything is allocated.
"""
from __future__ import annotations

from .._atomic import atomic_write
from ._common import ALLOW_INVALID, NORMAL_NAMES, Cloud, CloudFileError, check_write_inputs, ext_of, reader_errors
from .las import read_cloud_las, write_cloud_las
from .npy import read_cloud_npy, write_cloud_npy
from .pcd import read_cloud_pcd, write_cloud_pcd
from .ply import read_cloud_ply, write_cloud_ply
from .text import (
    read_cloud_xyz,
    read_curv,
    read_normals,
    read_pidx,
    read_xyz,
    write_cloud_normals,
    write_cloud_xyz,
    write_curv,
    write_normals,
    write_pidx,
    write_xyz,
)

READ_FORMATS = (".xyz", ".npy", ".ply", ".pcd", ".las", ".laz")
WRITE_FORMATS = (".xyz", ".normals", ".npy", ".ply", ".pcd", ".las", ".laz")

__all__ = [
    "NORMAL_NAMES", "READ_FORMATS", "WRITE_FORMATS", "Cloud", "CloudFileError", "atomic_write", "read_cloud", "read_curv",
    "read_normals", "read_pidx", "read_xyz", "write_cloud", "write_curv", "write_normals", "write_pidx", "write_xyz",
]

_READERS = {".xyz": read_cloud_xyz, ".npy": read_cloud_npy, ".ply": read_cloud_ply, ".pcd": read_cloud_pcd,
            ".las": read_cloud_las, ".laz": read_cloud_las}
_WRITERS = {".xyz": write_cloud_xyz, ".normals": write_cloud_normals, ".npy": write_cloud_npy,
            ".ply": write_cloud_ply, ".pcd": write_cloud_pcd, ".las": write_cloud_las, ".laz": write_cloud_las}


def read_cloud(path, allow_invalid: bool = False) -> Cloud:
    """Read a point cloud; the format comes from the extension (`READ_FORMATS`).

    Points with NaN/inf coordinates raise CloudFileError (naming the first and
    the count) unless `allow_invalid=True`, which keeps them so the caller can
    drop them. Only coordinates must be finite: NaN normals are kept.

    `.xyz`: columns 0-2 are x y z; every further column is kept, never
    interpreted, as property ``col3``, ``col4``, ... (a sibling `.normals` is
    not read: use `read_normals`). `.npy`: `(N, 3)` or `(N, 6)` (x y z nx ny nz),
    or a structured array with x, y, z (and nx, ny, nz) fields. PLY / PCD / LAS:
    the vertex fields, PLY list properties included; normals from nx ny nz (PCD
    also normal_x normal_y normal_z).
    """
    token = ALLOW_INVALID.set(bool(allow_invalid))
    try:
        ext = ext_of(path)
        reader = _READERS.get(ext)
        if reader is None:
            if ext == ".normals":
                raise ValueError(
                    f"{path}: a .normals file holds normals only; read the matching .xyz (or use read_normals)"
                )
            raise ValueError(
                f"{path}: unsupported point cloud extension {ext or '(none)'!r}; supported: {', '.join(READ_FORMATS)}"
            )
        with reader_errors(path, ext):
            return reader(path)
    finally:
        ALLOW_INVALID.reset(token)


def write_cloud(path, points, normals=None, properties=None, like: Cloud | None = None) -> None:
    """Write a point cloud; the format comes from the extension (`WRITE_FORMATS`).

    points `(N, 3)`, normals `(N, 3)` or None, properties {name: `(N,)` or
    `(N, C)`, or `(N,)` object arrays of 1-D arrays for ragged PLY lists}. With
    `like` (a `Cloud` from `read_cloud`), its properties are kept when
    `properties` is None, and its format details (PLY/PCD text or binary,
    coordinate dtype, other PLY elements when N is unchanged, LAS header) are
    reused. `.xyz`: x y z, every property's columns in order, then nx ny nz;
    `.normals`: PCPNet's 3-column normals (normals required); `.npy`: `(N, 3)`
    or `(N, 6)`, or a structured array when there are properties; `.ply`: every
    property (`(N, C)` as list properties) plus nx ny nz (added or overwritten;
    float16 becomes float, PLY has no half type); `.pcd`: fields x y z
    [normal_x normal_y normal_z] + properties; `.las/.laz`: normals as extra
    dimensions nx ny nz, header and VLRs kept from `like` (see `sne.io.las`).
    """
    ext = ext_of(path)
    writer = _WRITERS.get(ext)
    if writer is None:
        raise ValueError(
            f"{path}: unsupported output extension {ext or '(none)'!r}; supported: {', '.join(WRITE_FORMATS)}"
        )
    if properties is None and like is not None:
        properties = like.properties
    points, normals, props = check_write_inputs(path, points, normals, properties)
    meta = dict(like.meta) if like is not None else {}
    if ext in (".las", ".laz"):
        writer(path, points, normals, props, meta, ext)
    else:
        writer(path, points, normals, props, meta)
