"""PLY point clouds (ASCII and binary).

In: a PLY file with a `vertex` element holding x, y, z (and nx, ny, nz).
Out: a `Cloud` whose properties are the other vertex properties; the other
elements (faces, ...) ride along in `meta` and are written back by
`write_cloud(..., like=cloud)` when the point count is unchanged.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import numpy.lib.recfunctions as rfn

from .._atomic import atomic_write
from ._common import (
    NORMAL_NAMES,
    Cloud,
    from_structured,
    open_check,
    point_dtype,
    read_bytes,
    structured,
)
from .text import parse_table

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


def _ply_ascii_vertices(path, raw: bytes):
    """Fast path for ASCII PLY files whose only element is a scalar `vertex`
    (plyfile parses ASCII row by row). Returns (structured array, meta) or None."""
    end = raw.find(b"end_header")
    if end < 0:
        return None
    head = raw[:end].decode("ascii", errors="replace").splitlines()
    if not head or head[0].strip() != "ply" or not any(ln.split()[:2] == ["format", "ascii"] for ln in head if ln.strip()):
        return None
    elements, comments, obj_info = [], [], []
    for ln in head[1:]:
        tok = ln.split()
        if not tok:
            continue
        if tok[0] == "element" and len(tok) == 3:
            elements.append((tok[1], tok[2], []))
        elif tok[0] == "property" and elements:
            if len(tok) != 3 or tok[1] not in _PLY_TYPES:
                return None  # list properties and the like: leave to plyfile
            elements[-1][2].append((tok[2], _PLY_TYPES[tok[1]]))
        elif tok[0] == "comment":
            comments.append(ln.split(None, 1)[1] if len(tok) > 1 else "")
        elif tok[0] == "obj_info":
            obj_info.append(ln.split(None, 1)[1] if len(tok) > 1 else "")
    if len(elements) != 1 or elements[0][0] != "vertex":
        return None
    try:
        count = int(elements[0][1])
    except ValueError:
        return None
    props = elements[0][2]
    nl = raw.find(b"\n", end)
    body = raw[nl + 1 :] if nl >= 0 else b""
    first_line = len(head) + 2
    if count == 0:
        raise ValueError(f"{path}: empty point cloud (PLY vertex count is 0)")
    table = parse_table(path, body, ".ply", first_line=first_line, ncols=len(props))
    if table.shape[0] != count:
        raise ValueError(f"{path}: PLY header says {count} vertices, found {table.shape[0]} rows (truncated?)")
    data = np.empty(count, dtype=[(n, "<" + t) for n, t in props])
    for i, (n, _) in enumerate(props):
        data[n] = table[:, i]
    meta = {"format": ".ply", "text": True, "byte_order": "=", "comments": comments, "obj_info": obj_info,
            "other_elements": [], "n_input": count}
    return data, meta


def read_cloud_ply(path) -> Cloud:
    from plyfile import PlyData

    path = Path(path)
    with open_check(path, ".ply") as fh:
        start = fh.read(1 << 16)
    if not start.strip():
        raise ValueError(f"{path}: empty .ply file")
    if b"format ascii" in start:
        fast = _ply_ascii_vertices(path, read_bytes(path, ".ply"))
        if fast is not None:
            return from_structured(path, fast[0], fast[1], NORMAL_NAMES)
    try:
        ply = PlyData.read(str(path))  # memory-mapped binary read: fast
    except Exception as exc:  # plyfile raises several exception types
        raise ValueError(f"{path}: cannot parse PLY (truncated or malformed?): {exc}") from None
    try:
        vertex = ply["vertex"]
    except KeyError:
        raise ValueError(f"{path}: PLY has no 'vertex' element (elements: {[e.name for e in ply.elements]})") from None
    data = vertex.data
    scalar = [p.name for p in vertex.properties if not hasattr(p, "len_dtype")]
    if len(scalar) != len(vertex.properties):
        data = rfn.repack_fields(data[scalar]) if scalar else data
    meta = {
        "format": ".ply",
        "text": bool(ply.text),
        "byte_order": ply.byte_order,
        "comments": list(ply.comments),
        "obj_info": list(ply.obj_info),
        "other_elements": [e for e in ply.elements if e.name != "vertex"],
        "n_input": len(data),
    }
    return from_structured(path, data, meta, NORMAL_NAMES)



def write_cloud_ply(path, points, normals, props, meta) -> None:
    from plyfile import PlyData, PlyElement

    for k, v in props.items():
        if v.ndim != 1:
            raise ValueError(f"{path}: PLY property {k!r} must be one value per point, got shape {v.shape}")
        if v.dtype.kind not in "biuf" or v.dtype.itemsize > 8 or v.dtype == np.int64 or v.dtype == np.uint64:
            if v.dtype in (np.int64, np.uint64):
                raise ValueError(f"{path}: PLY property {k!r}: 64-bit integers are not a PLY type")
            raise ValueError(f"{path}: PLY property {k!r}: unsupported dtype {v.dtype}")
    little = meta.get("byte_order", "<") != ">"
    data = structured(points, normals, props, point_dtype(points, meta), NORMAL_NAMES, little)
    elements = [PlyElement.describe(data, "vertex")]
    if meta.get("n_input") == points.shape[0]:
        elements += list(meta.get("other_elements", []))
    ply = PlyData(
        elements,
        text=bool(meta.get("text", False)),
        byte_order="<" if little else ">",
        comments=meta.get("comments", []),
        obj_info=meta.get("obj_info", []),
    )
    with atomic_write(path, "wb") as fh:
        ply.write(fh)
