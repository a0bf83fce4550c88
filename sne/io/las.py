"""LAS / LAZ point clouds (optional: `pip install laspy lazrs`).

In: a LAS/LAZ file (LAS 1.0-1.4, any point format, COPC included). Out: a
`Cloud` with float64 coordinates (the stored integers times scale plus offset,
exactly as laspy computes them), normals from extra dimensions nx ny nz, every
other dimension as a property (multi-valued extra bytes `(N, C)`, unregistered
extra bytes as ``ExtraBytes``), and in `meta` the LAS header and the raw point
records.

Writing with ``like=`` a LAS cloud keeps the header's version, point format,
scales, offsets, system identifier, global encoding and every VLR and EVLR
(the CRS's GeoKeyDirectory and WKT records included) except the container
records that no longer apply to the new file (COPC info and hierarchy, laszip).
Unchanged coordinates are written back as their original integers, so they
round-trip exactly; normals become float32 extra dimensions nx ny nz.
"""
from __future__ import annotations

import copy
from pathlib import Path

import numpy as np

from .._atomic import atomic_write
from ._common import (
    NORMAL_NAMES,
    Cloud,
    CloudFileError,
    finish,
    open_check,
    reader_errors,
)

# (user_id, record_id or None for all): records describing the old container, not the points.
_DROP_VLRS = (("copc", None), ("laszip encoded", 22204), ("LASF_Spec", 4))  # 4 = ExtraBytes, rebuilt by laspy


def _laspy():
    try:
        import laspy
    except ImportError:
        raise ImportError("reading/writing .las/.laz needs laspy: pip install laspy lazrs") from None
    return laspy


def read_cloud_las(path) -> Cloud:
    laspy = _laspy()
    with open_check(path, Path(path).suffix):  # existence, directory and permission errors
        pass
    with reader_errors(path, Path(path).suffix.lower() or ".las"):
        try:
            las = laspy.read(str(path))
        except laspy.errors.LaspyException as exc:
            raise CloudFileError(f"{path}: cannot read LAS/LAZ: {str(exc)[:200]}") from None
        names = list(las.point_format.dimension_names)
        points = np.stack([np.asarray(las.x, dtype=np.float64), np.asarray(las.y, dtype=np.float64),
                           np.asarray(las.z, dtype=np.float64)], axis=1)
        normals = None
        skip = {"X", "Y", "Z"}
        if all(n in names for n in NORMAL_NAMES):
            normals = np.stack([np.asarray(las[n], dtype=np.float32) for n in NORMAL_NAMES], axis=1)
            skip.update(NORMAL_NAMES)
        props = {n: np.array(las[n]) for n in names if n not in skip}
        meta = {"format": Path(path).suffix.lower(), "las_header": las.header, "las_record": las.points.array,
                "las_points": points.copy(), "point_dtype": np.dtype(np.float64)}
        return finish(path, points, normals, props, meta)


def _keep(vlr) -> bool:
    uid, rid = getattr(vlr, "user_id", ""), getattr(vlr, "record_id", None)
    return not any(uid == u and (r is None or rid == r) for u, r in _DROP_VLRS)


def _header_like(laspy, like, ext: str):
    """A new header carrying `like`'s format, version, scales, offsets, ids, encoding, VLRs and EVLRs."""
    fmt = laspy.PointFormat(like.point_format.id)
    header = laspy.LasHeader(point_format=fmt, version=like.version)
    for attr in ("scales", "offsets", "system_identifier", "generating_software", "file_source_id", "uuid",
                 "creation_date"):
        try:
            setattr(header, attr, copy.deepcopy(getattr(like, attr)))
        except (AttributeError, ValueError, TypeError):
            pass
    header.global_encoding.value = like.global_encoding.value
    header.vlrs.extend(copy.deepcopy(v) for v in like.vlrs if _keep(v))
    if getattr(like, "evlrs", None):
        from laspy.vlrs.vlrlist import VLRList

        header.evlrs = VLRList(copy.deepcopy(v) for v in like.evlrs if _keep(v))
    extra = []
    for d in like.point_format.extra_dimensions:
        extra.append(laspy.ExtraBytesParams(name=d.name, type=d.dtype, description=getattr(d, "description", "") or "",
                                            offsets=d.offsets, scales=d.scales))
    return header, extra


def _fits(points, scales, offsets) -> bool:
    if not len(points):
        return True
    lo, hi = points.min(axis=0), points.max(axis=0)
    return bool(np.all(np.maximum(np.abs(lo - offsets), np.abs(hi - offsets)) / scales <= 2**31 - 2))


def write_cloud_las(path, points, normals, props, meta, ext) -> None:
    laspy = _laspy()
    points = np.asarray(points, dtype=np.float64)
    like = meta.get("las_header")
    if like is not None:
        header, extra = _header_like(laspy, like, ext)
    else:
        header, extra = laspy.LasHeader(point_format=3, version="1.2"), []
    if like is None or not _fits(points, np.asarray(header.scales), np.asarray(header.offsets)):
        lo, hi = points.min(axis=0), points.max(axis=0)
        extent = float(np.max(hi - lo)) if len(points) else 1.0
        scale = 10.0 ** np.ceil(np.log10(max(extent, 1e-9) / 2e9))
        scale = min(max(scale, 1e-9), 1e-3) if extent < 2e6 else scale
        header.scales, header.offsets = np.full(3, scale), np.floor(lo)
    standard = set(header.point_format.dimension_names)
    known = {e.name for e in extra}
    for k, v in props.items():
        if k in ("X", "Y", "Z", "x", "y", "z") or k in standard or k in known:
            continue
        if normals is not None and k in NORMAL_NAMES:
            continue
        if v.dtype == object:
            raise ValueError(f"{path}: property {k!r} has rows of different lengths (a PLY list property); "
                             "LAS cannot hold it")
        dt = np.dtype(np.uint8) if v.dtype == np.bool_ else v.dtype
        extra.append(laspy.ExtraBytesParams(name=k, type=np.dtype((dt, v.shape[1])) if v.ndim == 2 else dt))
        known.add(k)
    if normals is not None:
        extra += [laspy.ExtraBytesParams(name=nn, type=np.float32) for nn in NORMAL_NAMES if nn not in known]
    if extra:
        header.add_extra_dims(extra)
    las = laspy.LasData(header)
    record = meta.get("las_record")
    same_rows = record is not None and len(record) == len(points)
    if same_rows:
        # Start from the original records: packed bit fields, unregistered extra bytes and all.
        arr = np.zeros(len(points), dtype=las.points.array.dtype)
        for name in record.dtype.names:
            if name in arr.dtype.names and arr.dtype[name] == record.dtype[name]:
                arr[name] = record[name]
        las.points = laspy.ScaleAwarePointRecord(arr, header.point_format, header.scales, header.offsets)
    same_xyz = same_rows and np.array_equal(points, meta.get("las_points"), equal_nan=True) \
        and np.array_equal(header.scales, like.scales) and np.array_equal(header.offsets, like.offsets)
    if not same_xyz:
        las.x, las.y, las.z = points[:, 0], points[:, 1], points[:, 2]
    for k, v in props.items():
        if k in ("X", "Y", "Z", "x", "y", "z") or (normals is not None and k in NORMAL_NAMES):
            continue
        if same_rows and k in record.dtype.names and np.array_equal(record[k], v):
            continue  # already in place, bit for bit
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
