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
    float_fmt,
    from_structured,
    point_dtype,
    read_bytes,
    structured,
)
from .text import format_rows, parse_table

_PCD_TYPES = {
    ("F", 4): "f4", ("F", 8): "f8",
    ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8",
    ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8",
}


def read_cloud_pcd(path) -> Cloud:
    raw = read_bytes(path, ".pcd")
    if not raw.strip():
        raise ValueError(f"{path}: empty .pcd file")
    header: dict[str, list[str]] = {}
    pos, lineno = 0, 0
    data_kind = None
    while pos < len(raw):
        end = raw.find(b"\n", pos)
        end = len(raw) if end < 0 else end
        line = raw[pos:end].decode("ascii", errors="replace").strip()
        pos = end + 1
        lineno += 1
        if not line or line.startswith("#"):
            continue
        key, *vals = line.split()
        header[key.upper()] = vals
        if key.upper() == "DATA":
            data_kind = vals[0].lower() if vals else ""
            break
    if data_kind is None:
        raise ValueError(f"{path}: PCD header has no DATA line (truncated or not a PCD file)")
    for key in ("FIELDS", "SIZE", "TYPE"):
        if key not in header:
            raise ValueError(f"{path}: PCD header has no {key} line")
    fields = header["FIELDS"]
    nf = len(fields)
    count = header.get("COUNT", ["1"] * nf)
    if not (len(header["SIZE"]) == len(header["TYPE"]) == len(count) == nf):
        raise ValueError(f"{path}: PCD header: FIELDS, SIZE, TYPE and COUNT have different lengths")
    try:
        if "POINTS" in header:
            npts = int(header["POINTS"][0])
        else:
            npts = int(header["WIDTH"][0]) * int(header.get("HEIGHT", ["1"])[0])
        sizes = [int(s) for s in header["SIZE"]]
        counts = [int(c) for c in count]
    except (ValueError, IndexError, KeyError):
        raise ValueError(f"{path}: PCD header: bad POINTS/WIDTH/SIZE/COUNT values") from None
    dts = []
    for f, t, s, c in zip(fields, header["TYPE"], sizes, counts):
        code = _PCD_TYPES.get((t.upper(), s))
        if code is None:
            raise ValueError(f"{path}: PCD field {f!r}: unsupported TYPE {t} SIZE {s}")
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
    meta = {"format": ".pcd", "data": data_kind, "viewpoint": header.get("VIEWPOINT")}
    if data_kind == "ascii":
        body = raw[pos:]
        ncols = sum(counts)
        table = parse_table(path, body, ".pcd", first_line=lineno + 1, ncols=ncols)
        if table.shape[0] != npts:
            raise ValueError(f"{path}: PCD header says POINTS {npts}, found {table.shape[0]} data rows (truncated?)")
        data = np.empty(npts, dtype=dtype)
        col = 0
        for (name, *_), c in zip(uniq, counts):
            data[name] = table[:, col] if c == 1 else table[:, col : col + c]
            col += c
    elif data_kind == "binary":
        need = npts * dtype.itemsize
        have = len(raw) - pos
        if have < need:
            raise ValueError(
                f"{path}: truncated binary PCD: {npts} points need {need} bytes of data, found {have}"
            )
        data = np.frombuffer(raw, dtype=dtype, count=npts, offset=pos)
    elif data_kind == "binary_compressed":
        raise ValueError(f"{path}: PCD 'DATA binary_compressed' is not supported; re-save as binary or ascii")
    else:
        raise ValueError(f"{path}: PCD DATA {data_kind!r} is not one of ascii, binary, binary_compressed")
    keep = [n for n in data.dtype.names if not n.startswith("_")]
    data = rfn.repack_fields(data[keep]) if len(keep) != len(data.dtype.names) else data
    return from_structured(path, data, meta, PCD_NORMAL_NAMES)



def write_cloud_pcd(path, points, normals, props, meta) -> None:
    data = structured(points, normals, props, point_dtype(points, meta), PCD_NORMAL_NAMES)
    names, sizes, types, counts = [], [], [], []
    for name in data.dtype.names:
        dt, shape = data.dtype[name].base, data.dtype[name].shape
        if dt.kind not in "iuf":
            raise ValueError(f"{path}: PCD field {name!r}: unsupported dtype {dt}")
        if " " in name or not name:
            raise ValueError(f"{path}: PCD field name {name!r} must be non-empty without spaces")
        names.append(name)
        sizes.append(str(dt.itemsize))
        types.append({"f": "F", "i": "I", "u": "U"}[dt.kind])
        counts.append(str(shape[0] if shape else 1))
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
