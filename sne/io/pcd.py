"""PCD point clouds (`DATA ascii` and `binary`; `binary_compressed` is refused).

In: a PCD v0.7 file with fields x, y, z (and normal_x normal_y normal_z or
nx ny nz). Out: a `Cloud` whose properties are the other fields (COUNT > 1 ->
`(N, C)`), padding fields `_` dropped. Writing: x y z, properties, normals.
"""
from __future__ import annotations

import numpy as np
import numpy.lib.recfunctions as rfn

from .._atomic import atomic_write
from ._common import (
    PCD_NORMAL_NAMES,
    Cloud,
    CloudFileError,
    float_fmt,
    from_structured,
    point_dtype,
    read_bytes,
    reader_errors,
    structured,
)
from .text import format_rows, parse_table

_PCD_TYPES = {
    ("F", 4): "f4", ("F", 8): "f8",
    ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8",
    ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8",
}


def _int(path, key, v: str, lo: int = 0) -> int:
    if not v.lstrip("-").isdigit() or int(v) < lo:
        raise CloudFileError(f"{path}: PCD header: {key} must be an integer >= {lo}, got {v[:30]!r}")
    return int(v)


def _parse_header(path, raw: bytes):
    header: dict[str, list[str]] = {}
    pos, lineno = 0, 0
    while pos < len(raw):
        end = raw.find(b"\n", pos)
        end = len(raw) if end < 0 else end
        line = raw[pos:end].decode("ascii", errors="replace").strip()
        pos = end + 1
        lineno += 1
        if not line or line.startswith("#"):
            continue
        key, *vals = line.split()
        key = key.upper()
        if key in header:
            raise CloudFileError(f"{path}: PCD header line {lineno}: {key} appears twice")
        header[key] = vals
        if key == "DATA":
            return header, pos, lineno
    raise CloudFileError(f"{path}: PCD header has no DATA line (truncated or not a PCD file)")


def read_cloud_pcd(path) -> Cloud:
    raw = read_bytes(path, ".pcd")
    with reader_errors(path, ".pcd"):
        return _read_pcd(path, raw)


def _layout(path, header: dict):
    """From the parsed header: (DATA kind, the fields as (name, code[, shape]) with padding
    names made unique, their COUNTs, the point count, the record dtype)."""
    data_kind = header["DATA"][0].lower() if header["DATA"] else ""
    for key in ("FIELDS", "SIZE", "TYPE"):
        if key not in header:
            raise CloudFileError(f"{path}: PCD header has no {key} line")
    fields = header["FIELDS"]
    nf = len(fields)
    count = header.get("COUNT", ["1"] * nf)
    if not nf or not (len(header["SIZE"]) == len(header["TYPE"]) == len(count) == nf):
        raise CloudFileError(f"{path}: PCD header: FIELDS, SIZE, TYPE and COUNT have different lengths")
    sizes = [_int(path, "SIZE", v, 1) for v in header["SIZE"]]
    counts = [_int(path, "COUNT", v, 1) for v in count]
    width = _int(path, "WIDTH", header["WIDTH"][0]) if header.get("WIDTH") else None
    height = _int(path, "HEIGHT", header["HEIGHT"][0]) if header.get("HEIGHT") else 1
    points = _int(path, "POINTS", header["POINTS"][0]) if header.get("POINTS") else None
    if points is None and width is None:
        raise CloudFileError(f"{path}: PCD header has neither POINTS nor WIDTH")
    if points is not None and width is not None and points != width * height:
        raise CloudFileError(f"{path}: PCD header: POINTS {points} is not WIDTH {width} x HEIGHT {height}")
    npts = points if points is not None else width * height
    dts = []
    for f, t, sz, c in zip(fields, header["TYPE"], sizes, counts):
        code = _PCD_TYPES.get((t.upper(), sz))
        if code is None:
            raise CloudFileError(f"{path}: PCD field {f!r}: unsupported TYPE {t[:10]} SIZE {sz}")
        dts.append((f, "<" + code, (c,)) if c != 1 else (f, "<" + code))
    # Padding fields are all called "_": make names unique for NumPy.
    seen: dict[str, int] = {}
    uniq = []
    for d in dts:
        name = d[0]
        if name in seen:
            seen[name] += 1
            name = f"{name}__{seen[name]}"
        else:
            seen[name] = 0
        uniq.append((name,) + d[1:])
    dtype = np.dtype(uniq)
    return data_kind, uniq, counts, npts, dtype


def _read_pcd(path, raw: bytes) -> Cloud:
    if not raw.strip():
        raise CloudFileError(f"{path}: empty .pcd file")
    header, pos, lineno = _parse_header(path, raw)
    data_kind, uniq, counts, npts, dtype = _layout(path, header)
    have = len(raw) - pos
    meta = {"format": ".pcd", "data": data_kind, "viewpoint": header.get("VIEWPOINT")}
    if data_kind == "ascii":
        ncols = sum(counts)
        if npts * ncols * 2 - 1 > have:  # a value takes at least one character and a separator
            raise CloudFileError(f"{path}: PCD header says POINTS {npts} with {ncols} values each, but only "
                                 f"{have} bytes follow the header (truncated or wrong count?)")
        if npts == 0:
            raise CloudFileError(f"{path}: empty point cloud (PCD POINTS is 0)")
        table = parse_table(path, raw[pos:], ".pcd", first_line=lineno + 1, ncols=ncols)
        if table.shape[0] != npts:
            raise CloudFileError(f"{path}: PCD header says POINTS {npts}, found {table.shape[0]} data rows")
        data = np.empty(npts, dtype=dtype)
        col = 0
        for (name, code, *_), c in zip(uniq, counts):
            v = table[:, col] if c == 1 else table[:, col : col + c]
            if code[1] in "iu":
                info = np.iinfo(code)
                if not (np.all(v == np.round(v)) and np.all(v >= info.min) and np.all(v <= info.max)):
                    raise CloudFileError(f"{path}: PCD field {name!r} ({code[1:]}): a value is not an integer "
                                         "in its type's range")
            data[name] = v
            col += c
    elif data_kind == "binary":
        need = npts * dtype.itemsize
        if have != need:
            what = "truncated binary PCD" if have < need else "binary PCD with data beyond its POINTS"
            raise CloudFileError(f"{path}: {what}: {npts} points need {need} bytes of data, found {have}")
        data = np.frombuffer(raw, dtype=dtype, count=npts, offset=pos)
    elif data_kind == "binary_compressed":
        raise CloudFileError(f"{path}: PCD 'DATA binary_compressed' is not supported; re-save as binary or ascii")
    else:
        raise CloudFileError(f"{path}: PCD DATA {data_kind[:20]!r} is not one of ascii, binary, binary_compressed")
    keep = [n for n in data.dtype.names if not n.startswith("_")]
    data = rfn.repack_fields(data[keep]) if len(keep) != len(data.dtype.names) else data
    return from_structured(path, data, meta, PCD_NORMAL_NAMES)


def header_fields(path, dtype: np.dtype) -> tuple[list[str], list[str], list[str], list[str]]:
    """The FIELDS, SIZE, TYPE and COUNT entries of a structured point dtype (shared by the
    whole-file and the chunked writer); ValueError naming `path` for a field PCD cannot hold."""
    names, sizes, types, counts = [], [], [], []
    for name in dtype.names:
        dt, shape = dtype[name].base, dtype[name].shape
        if dt.kind not in "iuf":
            raise ValueError(f"{path}: PCD field {name!r}: unsupported dtype {dt}")
        if " " in name or not name:
            raise ValueError(f"{path}: PCD field name {name!r} must be non-empty without spaces")
        names.append(name)
        sizes.append(str(dt.itemsize))
        types.append({"f": "F", "i": "I", "u": "U"}[dt.kind])
        counts.append(str(shape[0] if shape else 1))
    return names, sizes, types, counts


def write_cloud_pcd(path, points, normals, props, meta) -> None:
    data = structured(path, points, normals, props, point_dtype(points, meta), PCD_NORMAL_NAMES)
    names, sizes, types, counts = header_fields(path, data.dtype)
    n = points.shape[0]
    ascii_ = meta.get("data") == "ascii"
    vp = meta.get("viewpoint") or ["0", "0", "0", "1", "0", "0", "0"]
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
        f"FIELDS {' '.join(names)}\nSIZE {' '.join(sizes)}\nTYPE {' '.join(types)}\nCOUNT {' '.join(counts)}\n"
        f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT {' '.join(vp)}\nPOINTS {n}\nDATA {'ascii' if ascii_ else 'binary'}\n"
    )
    with atomic_write(path, "wb") as fh:
        fh.write(header.encode())
        if not ascii_:
            fh.write(data.tobytes())
            return
        cols, fmts = [], []
        for name in names:
            v = data[name]
            dt = data.dtype[name].base
            fmt = float_fmt(dt) if dt.kind == "f" else "%d"
            for c in range(v.shape[1] if v.ndim == 2 else 1):
                cols.append(v[:, c] if v.ndim == 2 else v)
                fmts.append(fmt)
        for chunk in format_rows(cols, fmts):
            fh.write(chunk)
