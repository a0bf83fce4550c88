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
import struct
from pathlib import Path

import numpy as np

from .._atomic import atomic_write
from .._validate import column_bounds
from ._common import NORMAL_NAMES, Cloud, CloudFileError, finish, open_check, reader_errors

# (user_id, record_id or None for all): records describing the old container, not the points.
_DROP_VLRS = (("copc", None), ("laszip encoded", 22204), ("LASF_Spec", 4))  # 4 = ExtraBytes, rebuilt by laspy


def _laspy():
    try:
        import laspy
    except ImportError:
        raise ImportError("reading/writing .las/.laz needs laspy: pip install laspy lazrs") from None
    return laspy


def _check_header(path, head: bytes, size: int, raw: bytes) -> int:
    """The point count, checked against the file size before laspy allocates for it."""
    if len(head) < 227 or head[:4] != b"LASF":
        raise CloudFileError(f"{path}: not a LAS/LAZ file (no LASF signature or a short header)")
    minor = head[25]
    offset, = struct.unpack_from("<I", head, 96)
    fmt, rec_len, legacy = struct.unpack_from("<BHI", head, 104)
    count, evlr_start = legacy, 0
    if minor >= 4:
        if len(head) < 375:
            raise CloudFileError(f"{path}: LAS 1.{minor} header is truncated")
        evlr_start, n_evlr, count64 = struct.unpack_from("<QIQ", head, 235)
        if legacy and count64 and legacy != count64:
            raise CloudFileError(f"{path}: LAS header point counts disagree ({legacy} vs {count64})")
        count = count64 or legacy
        if not n_evlr:
            evlr_start = 0
    if offset > size:
        raise CloudFileError(f"{path}: LAS header puts the points at byte {offset}, past the end ({size} bytes)")
    header_size, = struct.unpack_from("<H", head, 94)
    n_vlr, = struct.unpack_from("<I", head, 100)
    if header_size > offset or n_vlr * 54 > offset - header_size:  # VLRs lie between header and points
        raise CloudFileError(f"{path}: LAS header declares {n_vlr} VLRs, which do not fit between the header "
                             f"({header_size} bytes) and the points (byte {offset})")
    if minor >= 4 and evlr_start and (evlr_start > size or n_evlr * 60 > size - evlr_start):
        raise CloudFileError(f"{path}: LAS header declares {n_evlr} EVLRs at byte {evlr_start}, "
                             f"which do not fit in the file ({size} bytes)")
    if not fmt & 0xC0:  # uncompressed: count x record length must fit
        end = evlr_start if evlr_start else size
        if offset + count * rec_len > end:
            raise CloudFileError(f"{path}: LAS header says {count} points of {rec_len} bytes, but only "
                                 f"{max(end - offset, 0)} bytes hold points (truncated or wrong count?)")
    if fmt & 0xC0:
        _check_laz_chunks(path, raw, head, size, offset, count)
    return count


# LASzip writes 50 000 points per chunk by default; no writer uses chunks anywhere near this.
_MAX_LAZ_CHUNK = 1 << 24


def _laszip_item_bytes(raw: bytes, start: int, length: int) -> int | None:
    """Bytes per point that the laszip VLR's item list describes (None if the list is cut)."""
    if length < 34:
        return None
    n_items, = struct.unpack_from("<H", raw, start + 32)
    if 34 + 6 * n_items > length or start + 34 + 6 * n_items > len(raw):
        return None
    return sum(struct.unpack_from("<H", raw, start + 34 + 6 * i + 2)[0] for i in range(n_items))


def _check_laz_chunks(path, raw: bytes, head: bytes, size: int, offset: int, count: int) -> None:
    """lazrs aborts the process (an allocation failure in Rust) on a corrupt chunk table, so the
    table's chunk count is checked against the laszip VLR's chunk size before lazrs sees the file."""
    header_size, = struct.unpack_from("<H", head, 94)
    n_vlr, = struct.unpack_from("<I", head, 100)
    pos, chunk_size, items = header_size, None, None
    for _ in range(min(n_vlr, 1 << 16)):
        if pos + 54 > len(raw):
            raise CloudFileError(f"{path}: LAS VLRs run past the end of the file")
        uid = raw[pos + 2 : pos + 18].split(b"\0", 1)[0]
        rid, length = struct.unpack_from("<HH", raw, pos + 18)
        if uid == b"laszip encoded" and rid == 22204 and length >= 16:
            chunk_size, = struct.unpack_from("<I", raw, pos + 54 + 12)
            items = _laszip_item_bytes(raw, pos + 54, length)
        pos += 54 + length
    if chunk_size is None:
        raise CloudFileError(f"{path}: compressed LAS points without a laszip VLR")
    # lazrs sizes its buffers from the chunk size and the item list without checking
    # them (a corrupt chunk size made it abort on a 206 GB allocation).
    if chunk_size != 0xFFFFFFFF and chunk_size > _MAX_LAZ_CHUNK:
        raise CloudFileError(f"{path}: laszip VLR chunk size {chunk_size} is implausible (corrupt VLR?)")
    record_length, = struct.unpack_from("<H", head, 105)
    if items is not None and items != record_length:
        raise CloudFileError(f"{path}: laszip VLR items describe {items}-byte points but the header says "
                             f"{record_length} (corrupt VLR?)")
    if offset + 8 > size:
        raise CloudFileError(f"{path}: LAZ point data is truncated")
    table, = struct.unpack_from("<q", raw, offset)
    if table == -1:
        return  # no chunk table (written by a streaming writer): lazrs reads chunk by chunk
    if not offset + 8 <= table <= size - 8:
        raise CloudFileError(f"{path}: LAZ chunk table offset {table} is outside the file")
    _, n_chunks = struct.unpack_from("<II", raw, table)
    expected = -(-count // chunk_size) if chunk_size not in (0, 0xFFFFFFFF) else None
    if (expected is not None and n_chunks != expected) or n_chunks > size:
        raise CloudFileError(f"{path}: LAZ chunk table lists {n_chunks} chunks for {count} points "
                             f"(chunk size {chunk_size}): corrupt or wrong count")


def _read_laz_points(reader, count: int):
    """Chunked, so memory follows the points actually decoded, not the header's count."""
    parts, have = [], 0
    for chunk in reader.chunk_iterator(4096):
        parts.append(chunk)
        have += len(chunk)
        if have > count:
            break
    return parts, have


def read_cloud_las(path) -> Cloud:
    laspy = _laspy()
    with open_check(path, Path(path).suffix) as fh:  # existence, directory and permission errors
        head = fh.read(375)
        size = fh.seek(0, 2)
        fh.seek(0)
        raw = fh.read() if head[104:105] and head[104] & 0xC0 else head  # LAZ: compressed, small
    with reader_errors(path, Path(path).suffix.lower() or ".las"):
        count = _check_header(path, head, size, raw)
        try:
            with laspy.open(str(path)) as reader:
                if reader.header.point_count != count:
                    raise CloudFileError(f"{path}: LAS header point count {reader.header.point_count} != {count}")
                rec_len = struct.unpack_from("<H", head, 105)[0]
                if reader.header.point_format.size != rec_len:  # e.g. a corrupt extra-bytes descriptor
                    raise CloudFileError(f"{path}: LAS point records are {rec_len} bytes, but the point format and "
                                         f"extra-bytes VLR describe {reader.header.point_format.size}")
                parts, have = _read_laz_points(reader, count)
                if have != count:
                    raise CloudFileError(f"{path}: LAS header says {count} points, the file holds {have} "
                                         "(truncated or wrong count?)")
                record = laspy.ScaleAwarePointRecord(
                    np.concatenate([np.asarray(c.array) for c in parts]) if parts else
                    np.zeros(0, reader.header.point_format.dtype()),
                    reader.header.point_format, reader.header.scales, reader.header.offsets)
                las = laspy.LasData(header=reader.header, points=record)
                if reader.header.version.minor >= 4 and reader.header.number_of_evlrs and reader.evlrs is None:
                    reader.read_evlrs()
                if reader.evlrs is not None:
                    las.evlrs = reader.evlrs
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
    lo, hi = column_bounds(points)
    return bool(np.all(np.maximum(np.abs(lo - offsets), np.abs(hi - offsets)) / scales <= 2**31 - 2))



def set_scales(header, lo: np.ndarray, hi: np.ndarray) -> None:
    """Scales and offsets for a new file whose points span [lo, hi]: a power-of-ten scale that
    keeps the int32 coordinates in range (at most 1 mm for objects under 2000 km)."""
    extent = float(np.max(hi - lo))
    scale = 10.0 ** np.ceil(np.log10(max(extent, 1e-9) / 2e9))
    scale = min(max(scale, 1e-9), 1e-3) if extent < 2e6 else scale
    header.scales, header.offsets = np.full(3, scale), np.floor(lo)


def add_extra_dims(laspy, header, extra: list, path, props: dict, with_normals: bool) -> None:
    """Add to `header` the extra-bytes dimensions `extra` (kept from the input) plus one per
    user property LAS has no standard field for, and nx, ny, nz when `with_normals` (shared
    by the whole-file and the chunked writer). ValueError naming `path` for a list property."""
    standard = set(header.point_format.dimension_names)
    known = {e.name for e in extra}
    for k, v in props.items():
        if k in ("X", "Y", "Z", "x", "y", "z") or k in standard or k in known:
            continue
        if with_normals and k in NORMAL_NAMES:
            continue
        if v.dtype == object:
            raise ValueError(f"{path}: property {k!r} has rows of different lengths (a PLY list property); "
                             "LAS cannot hold it")
        dt = np.dtype(np.uint8) if v.dtype == np.bool_ else v.dtype
        extra.append(laspy.ExtraBytesParams(name=k, type=np.dtype((dt, v.shape[1])) if v.ndim == 2 else dt))
        known.add(k)
    if with_normals:
        extra += [laspy.ExtraBytesParams(name=nn, type=np.float32) for nn in NORMAL_NAMES if nn not in known]
    if extra:
        header.add_extra_dims(extra)

def write_cloud_las(path, points, normals, props, meta, ext) -> None:
    laspy = _laspy()
    points = np.asarray(points, dtype=np.float64)
    like = meta.get("las_header")
    if like is not None:
        header, extra = _header_like(laspy, like, ext)
    else:
        header, extra = laspy.LasHeader(point_format=3, version="1.2"), []
    if like is None or not _fits(points, np.asarray(header.scales), np.asarray(header.offsets)):
        set_scales(header, *column_bounds(points))
    add_extra_dims(laspy, header, extra, path, props, normals is not None)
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
