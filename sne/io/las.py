"""LAS / LAZ point clouds (optional: `pip install laspy lazrs`).

In: a LAS/LAZ file. Out: a `Cloud` with float64 coordinates (scale and offset
applied), normals from extra dimensions nx ny nz, every other dimension as a
property, and the LAS header in `meta`. Writing: normals as extra dimensions.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .._atomic import atomic_write
from ._common import NORMAL_NAMES, Cloud, finish, open_check


def _laspy():
    try:
        import laspy
    except ImportError:
        raise ImportError("reading/writing .las/.laz needs laspy: pip install 'sne[las]' (or pip install laspy)") from None
    return laspy


def read_cloud_las(path) -> Cloud:
    laspy = _laspy()
    with open_check(path, Path(path).suffix):  # existence, directory and permission errors
        pass
    try:
        las = laspy.read(str(path))
    except laspy.errors.LaspyException as exc:
        raise ValueError(f"{path}: cannot read LAS/LAZ: {exc}") from None
    except (ValueError, OSError, EOFError) as exc:
        raise ValueError(f"{path}: cannot read LAS/LAZ (truncated or corrupt?): {exc}") from None
    names = list(las.point_format.dimension_names)
    points = np.stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)], axis=1)
    normals = None
    skip = {"X", "Y", "Z"}
    if all(n in names for n in NORMAL_NAMES):
        normals = np.stack([np.asarray(las[n], dtype=np.float32) for n in NORMAL_NAMES], axis=1)
        skip.update(NORMAL_NAMES)
    props = {n: np.array(las[n]) for n in names if n not in skip}
    meta = {"format": Path(path).suffix.lower(), "las_header": las.header, "point_dtype": np.dtype(np.float64)}
    return finish(path, points, normals, props, meta)


def write_cloud_las(path, points, normals, props, meta, ext) -> None:
    laspy = _laspy()
    points = np.asarray(points, dtype=np.float64)
    like_header = meta.get("las_header")
    fmt_id, version = (like_header.point_format.id, like_header.version) if like_header is not None else (3, "1.2")
    header = laspy.LasHeader(point_format=fmt_id, version=version)
    standard = set(header.point_format.dimension_names)
    lo, hi = points.min(axis=0), points.max(axis=0)
    if like_header is not None:
        scales, offsets = np.asarray(like_header.scales), np.asarray(like_header.offsets)
    else:
        scales, offsets = None, None
    if scales is None or np.any(np.abs((np.maximum(np.abs(lo - offsets), np.abs(hi - offsets))) / scales) > 2**31 - 2):
        extent = float(np.max(hi - lo)) if len(points) else 1.0
        scale = 10.0 ** np.ceil(np.log10(max(extent, 1e-9) / 2e9))
        scale = min(max(scale, 1e-9), 1e-3) if extent < 2e6 else scale
        scales, offsets = np.full(3, scale), np.floor(lo)
    header.scales, header.offsets = scales, offsets
    extra = []
    for k, v in props.items():
        if k in ("X", "Y", "Z", "x", "y", "z") or (normals is not None and k in NORMAL_NAMES):
            continue
        if k not in standard:
            if v.ndim != 1:
                raise ValueError(f"{path}: LAS extra dimension {k!r} must be one value per point, got shape {v.shape}")
            extra.append(laspy.ExtraBytesParams(name=k, type=np.dtype(v.dtype)))
    if normals is not None:
        extra += [laspy.ExtraBytesParams(name=nn, type=np.float32) for nn in NORMAL_NAMES]
    if extra:
        header.add_extra_dims(extra)
    las = laspy.LasData(header)
    las.x, las.y, las.z = points[:, 0], points[:, 1], points[:, 2]
    for k, v in props.items():
        if k in ("X", "Y", "Z", "x", "y", "z") or (normals is not None and k in NORMAL_NAMES):
            continue
        try:
            las[k] = v
        except (ValueError, TypeError, OverflowError) as exc:
            raise ValueError(f"{path}: LAS dimension {k!r}: {exc}") from None
    if normals is not None:
        for i, nn in enumerate(NORMAL_NAMES):
            las[nn] = np.asarray(normals[:, i], dtype=np.float32)
    with atomic_write(path, "wb") as fh:
        try:
            las.write(fh, do_compress=(ext == ".laz"))
        except laspy.errors.LaspyException as exc:
            raise ValueError(f"{path}: cannot write {ext}: {exc}") from None
