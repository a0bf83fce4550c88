"""PLY point clouds (ASCII, binary little- and big-endian), read and written here.

In: a PLY file with a `vertex` element holding x, y, z (and nx, ny, nz).
Out: a `Cloud` whose properties are the other vertex properties in file order
(scalars `(N,)`, list properties `(N, L)` when every row has L items, else an
`(N,)` object array of 1-D arrays); the other elements (faces, ...) ride along
in `meta["other_elements"]` and are written back by `write_cloud(...,
like=cloud)` when the point count is unchanged.

The header is checked against the file before anything is allocated: every
count times the element's smallest possible row must fit in the bytes after
the header, and the body must end exactly where the declared elements end
(extra rows are an error, in ASCII and binary alike).
"""
from __future__ import annotations

import dataclasses
import re
import warnings

import numpy as np

from .._atomic import atomic_write
from ._common import NORMAL_NAMES, CloudFileError, finish, float_fmt, point_dtype, read_bytes
from .text import check_line, format_rows

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_PLY_NAME = {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort", "i4": "int", "u4": "uint",
             "f4": "float", "f8": "double"}
_FORMATS = {"ascii": None, "binary_little_endian": "<", "binary_big_endian": ">"}
_COUNT = re.compile(r"[0-9]+")


@dataclasses.dataclass
class Ragged:
    """A list property whose rows differ in length: `counts` `(R,)` int64, `values` flat."""

    counts: np.ndarray
    values: np.ndarray

    def __len__(self) -> int:
        return len(self.counts)

    @staticmethod
    def make(counts: np.ndarray, values: np.ndarray):
        """`(R, L)` when every row has L items (what a uniform list reads as), else a Ragged."""
        if len(counts) and np.all(counts == counts[0]):
            return values.reshape(len(counts), int(counts[0]))
        return Ragged(counts, values)

    def to_objects(self) -> np.ndarray:
        out = np.empty(len(self.counts), dtype=object)
        out[:] = np.split(self.values, np.cumsum(self.counts)[:-1]) if len(self.counts) else []
        return out


@dataclasses.dataclass
class PlyProperty:
    name: str
    code: str  # numpy code of the values, e.g. "f4"
    len_code: str | None = None  # numpy code of a list's length, None for a scalar


@dataclasses.dataclass
class PlyElement:
    """One element: `data[name]` is `(count,)` (scalar), `(count, L)` (uniform list) or `Ragged`."""

    name: str
    count: int
    properties: list
    data: dict = dataclasses.field(default_factory=dict)


def _err(path, msg: str) -> CloudFileError:
    return CloudFileError(f"{path}: {msg}")


def _parse_header(path, raw: bytes):
    if not raw.startswith(b"ply"):
        raise _err(path, "not a PLY file (it does not start with 'ply')")
    end = raw.find(b"end_header")
    if end < 0:
        raise _err(path, "PLY header has no end_header line (truncated or not a PLY file)")
    nl = raw.find(b"\n", end)
    if nl < 0 or raw[end + 10 : nl].strip():
        raise _err(path, "PLY header: end_header must end its line")
    try:
        head = raw[:end].decode("ascii")
    except UnicodeDecodeError:
        raise _err(path, "PLY header is not ASCII text") from None
    lines = [ln.rstrip("\r") for ln in head.split("\n")]
    if lines[0].strip() != "ply":
        raise _err(path, "PLY: the first line must be 'ply'")
    fmt, elements, comments, obj_info = None, [], [], []
    for lineno, ln in enumerate(lines[1:], start=2):
        tok = ln.split()
        if not tok:
            continue
        key = tok[0]
        if key == "comment":
            comments.append(ln.split(None, 1)[1] if len(tok) > 1 else "")
        elif key == "obj_info":
            obj_info.append(ln.split(None, 1)[1] if len(tok) > 1 else "")
        elif key == "format":
            if fmt is not None or len(tok) != 3 or tok[1] not in _FORMATS:
                raise _err(path, f"PLY header line {lineno}: bad or repeated format line {ln.strip()[:60]!r}")
            fmt = tok[1]
        elif key == "element":
            if len(tok) != 3 or not _COUNT.fullmatch(tok[2]):
                raise _err(path, f"PLY header line {lineno}: expected 'element <name> <count>' with a "
                                 f"non-negative count, got {ln.strip()[:60]!r}")
            if any(e.name == tok[1] for e in elements):
                raise _err(path, f"PLY header line {lineno}: element {tok[1]!r} declared twice")
            elements.append(PlyElement(tok[1], int(tok[2]), []))
        elif key == "property":
            if not elements:
                raise _err(path, f"PLY header line {lineno}: property before any element")
            if len(tok) == 3 and tok[1] in _PLY_TYPES:
                prop = PlyProperty(tok[2], _PLY_TYPES[tok[1]])
            elif len(tok) == 5 and tok[1] == "list" and tok[2] in _PLY_TYPES and tok[3] in _PLY_TYPES \
                    and _PLY_TYPES[tok[2]][0] in "iu":
                prop = PlyProperty(tok[4], _PLY_TYPES[tok[3]], _PLY_TYPES[tok[2]])
            else:
                raise _err(path, f"PLY header line {lineno}: bad property line {ln.strip()[:60]!r}")
            if any(p.name == prop.name for p in elements[-1].properties):
                raise _err(path, f"PLY header line {lineno}: property {prop.name!r} declared twice")
            elements[-1].properties.append(prop)
        else:
            raise _err(path, f"PLY header line {lineno}: unknown keyword {key[:30]!r}")
    if fmt is None:
        raise _err(path, "PLY header has no format line")
    for e in elements:
        if e.count and not e.properties:
            raise _err(path, f"PLY element {e.name!r} has {e.count} rows but no properties")
    return fmt, elements, comments, obj_info, nl + 1


def _check_sizes(path, fmt, elements, remaining: int) -> None:
    """Every count times its smallest possible row must fit in the bytes left."""
    need = 0
    for e in elements:
        if fmt == "ascii":  # at least one character and one separator per value
            row = 2 * len(e.properties)
        else:
            row = sum(np.dtype(p.len_code or p.code).itemsize for p in e.properties)
        need += e.count * row
    if fmt == "ascii":
        need -= 1  # the last row may lack its newline
    if need > remaining:
        raise _err(path, f"PLY header declares {', '.join(f'{e.count} {e.name}' for e in elements)}, which need at "
                         f"least {need} bytes, but only {remaining} follow the header (truncated or wrong count?)")


# --------------------------------------------------------------------------- #
# Binary


def _row_lengths_first(raw, pos, e, bo):
    """Walk the first row of `e` at `pos` and return its list lengths, or None if it runs off the end."""
    lengths = {}
    for p in e.properties:
        if p.len_code is None:
            pos += np.dtype(p.code).itemsize
            continue
        ls = np.dtype(p.len_code).itemsize
        if pos + ls > len(raw):
            return None
        n = int.from_bytes(raw[pos : pos + ls], "little" if bo == "<" else "big", signed=p.len_code[0] == "i")
        if n < 0:
            return None
        lengths[p.name] = n
        pos += ls + n * np.dtype(p.code).itemsize
    return lengths


def _read_binary_element(path, raw, pos, e, bo):
    """Returns (data dict, new position)."""
    has_list = any(p.len_code for p in e.properties)
    lengths = _row_lengths_first(raw, pos, e, bo) if has_list and e.count else {}
    if lengths is not None:
        fields = []
        for p in e.properties:
            if p.len_code is None:
                fields.append((p.name, bo + p.code))
            else:
                fields.append(("\0len\0" + p.name, bo + p.len_code))
                fields.append((p.name, bo + p.code, (lengths.get(p.name, 0),)))
        dt = np.dtype(fields)
        if pos + e.count * dt.itemsize <= len(raw):
            arr = np.frombuffer(raw, dtype=dt, count=e.count, offset=pos)
            if all(np.all(arr["\0len\0" + p.name] == lengths.get(p.name, 0)) for p in e.properties if p.len_code):
                data = {p.name: arr[p.name] for p in e.properties}
                return data, pos + e.count * dt.itemsize
        elif not has_list:
            raise _err(path, f"truncated binary PLY: element {e.name!r} needs {e.count * dt.itemsize} bytes, "
                             f"{len(raw) - pos} left")
    return _read_binary_ragged(path, raw, pos, e, bo)


def _read_binary_ragged(path, raw, pos, e, bo):
    """Row-by-row walk for list properties whose rows differ in length (rare; slow but exact)."""
    order = "little" if bo == "<" else "big"
    mv = memoryview(raw)
    sizes = [(p, np.dtype(p.code).itemsize, np.dtype(p.len_code).itemsize if p.len_code else 0) for p in e.properties]
    vals = {p.name: bytearray() for p in e.properties}
    lens = {p.name: bytearray() for p in e.properties if p.len_code}
    end = len(raw)
    for _ in range(e.count):
        for p, s, ls in sizes:
            if not ls:
                if pos + s > end:
                    raise _err(path, f"truncated binary PLY: element {e.name!r} runs past the end of the file")
                vals[p.name] += mv[pos : pos + s]
                pos += s
                continue
            if pos + ls > end:
                raise _err(path, f"truncated binary PLY: element {e.name!r} runs past the end of the file")
            n = int.from_bytes(mv[pos : pos + ls], order, signed=p.len_code[0] == "i")
            if n < 0:
                raise _err(path, f"binary PLY: negative list length {n} in element {e.name!r} property {p.name!r}")
            lens[p.name] += mv[pos : pos + ls]
            pos += ls
            if pos + n * s > end:
                raise _err(path, f"truncated binary PLY: element {e.name!r} runs past the end of the file")
            vals[p.name] += mv[pos : pos + n * s]
            pos += n * s
    data = {}
    for p in e.properties:
        v = np.frombuffer(bytes(vals[p.name]), dtype=bo + p.code)
        if p.len_code:
            data[p.name] = Ragged.make(np.frombuffer(bytes(lens[p.name]), dtype=bo + p.len_code).astype(np.int64), v)
        else:
            data[p.name] = v
    return data, pos


# --------------------------------------------------------------------------- #
# ASCII


def _quiet_loadtxt(lines, dtype):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # "input contained no data": counted by the caller
        return np.loadtxt(lines, dtype=dtype, comments=None, ndmin=1)


def _read_ascii_element(path, lines, e):
    """Parse `e.count` rows from the cursor `lines`; returns the element's data dict."""
    has_list = any(p.len_code for p in e.properties)
    start = lines.mark()
    first_line = lines.first_line + start[1]
    if not has_list:
        dt = np.dtype([(p.name, p.code) for p in e.properties])
        try:
            arr = _quiet_loadtxt(lines.take(e.count), dt)
        except ValueError as exc:
            raise _err(path, f"ASCII PLY element {e.name!r} (from line {first_line}): {_short(exc)}") from None
        if len(arr) != e.count:
            raise _err(path, f"PLY header says {e.count} {e.name} rows, found {len(arr)} (truncated?)")
        return {p.name: arr[p.name] for p in e.properties}
    first = lines.peek()
    lengths = _ascii_lengths(first, e) if first is not None else None
    if lengths is not None:
        fields = []
        for p in e.properties:
            if p.len_code is None:
                fields.append((p.name, p.code))
            else:
                fields.append(("\0len\0" + p.name, p.len_code))
                fields.append((p.name, p.code, (lengths[p.name],)))
        try:
            arr = _quiet_loadtxt(lines.take(e.count), np.dtype(fields))
            ok = all(np.all(arr["\0len\0" + p.name] == lengths[p.name]) for p in e.properties if p.len_code)
        except ValueError:
            ok = False
        if ok:
            if len(arr) != e.count:
                raise _err(path, f"PLY header says {e.count} {e.name} rows, found {len(arr)} (truncated?)")
            return {p.name: arr[p.name] for p in e.properties}
        lines.seek(start)
    return _read_ascii_ragged(path, lines, e)


def _ascii_lengths(line: str, e):
    tok = line.split()
    lengths, i = {}, 0
    for p in e.properties:
        if p.len_code is None:
            i += 1
            continue
        if i >= len(tok) or not _COUNT.fullmatch(tok[i]):
            return None
        lengths[p.name] = int(tok[i])
        i += 1 + lengths[p.name]
    return lengths if i == len(tok) else None


_ARRAY_CODE = {"i1": "b", "u1": "B", "i2": "h", "u2": "H", "i4": "i", "u4": "I", "f4": "f", "f8": "d"}


def _read_ascii_ragged(path, lines, e):
    import array

    vals = {p.name: array.array(_ARRAY_CODE[p.code]) for p in e.properties}
    lens = {p.name: array.array("q") for p in e.properties if p.len_code}
    conv = {p.name: (float if p.code[0] == "f" else int) for p in e.properties}
    for r in range(e.count):
        line = lines.next()
        if line is None:
            raise _err(path, f"PLY header says {e.count} {e.name} rows, found {r} (truncated?)")
        tok = line.split()
        i = 0
        try:
            for p in e.properties:
                c = conv[p.name]
                if p.len_code is None:
                    vals[p.name].append(c(tok[i]))
                    i += 1
                    continue
                n = int(tok[i])
                if n < 0:
                    raise ValueError(f"negative list length {n}")
                lens[p.name].append(n)
                vals[p.name].extend(c(t) for t in tok[i + 1 : i + 1 + n])
                if i + 1 + n > len(tok):
                    raise IndexError
                i += 1 + n
            if i != len(tok):
                raise ValueError(f"{len(tok) - i} values too many")
        except IndexError:
            raise _err(path, f"line {lines.lineno()}: too few values for a {e.name} row") from None
        except (ValueError, OverflowError) as exc:
            raise _err(path, f"line {lines.lineno()}: bad {e.name} row: {_short(exc)}") from None
    data = {}
    for p in e.properties:
        v = np.frombuffer(vals[p.name], dtype=p.code).copy() if len(vals[p.name]) else np.empty(0, p.code)
        data[p.name] = Ragged.make(np.array(lens[p.name], dtype=np.int64), v) if p.len_code else v
    return data


def _short(exc) -> str:
    return str(exc).split("\n")[0][:200]


class _Lines:
    """Cursor over the non-blank lines of an ASCII body (rows end at b"\\n" only), which can seek back."""

    def __init__(self, path, body: bytes, first_line: int):
        self.path, self.body, self.first_line = path, body, first_line
        self.off, self.line, self.cur = 0, 0, 0

    def next(self):
        body, n = self.body, len(self.body)
        while self.off < n:
            nl = body.find(b"\n", self.off)
            nl = n if nl < 0 else nl
            raw = body[self.off : nl]
            self.off, self.line = nl + 1, self.line + 1
            if raw.strip():
                self.cur = self.line
                return check_line(self.path, raw, self.first_line + self.line - 1)
        return None

    def mark(self):
        return self.off, self.line

    def seek(self, m) -> None:
        self.off, self.line = m

    def peek(self):
        m = self.mark()
        ln = self.next()
        self.seek(m)
        return ln

    def take(self, n: int):
        for _ in range(n):
            ln = self.next()
            if ln is None:
                return
            yield ln

    def lineno(self) -> int:
        return self.first_line + self.cur - 1


# --------------------------------------------------------------------------- #
# Reading


def read_elements(path, raw: bytes):
    """Parse a whole PLY: (format, [PlyElement with data], comments, obj_info)."""
    fmt, elements, comments, obj_info, body_start = _parse_header(path, raw)
    _check_sizes(path, fmt, elements, len(raw) - body_start)
    if fmt == "ascii":
        first_line = raw.count(b"\n", 0, body_start) + 1
        lines = _Lines(path, raw[body_start:], first_line)
        for e in elements:
            e.data = _read_ascii_element(path, lines, e)
        if lines.next() is not None:
            raise _err(path, f"line {lines.lineno()}: data after the last element the PLY header declares "
                             f"({', '.join(f'{e.count} {e.name}' for e in elements)}): more rows than the header says?")
    else:
        bo = _FORMATS[fmt]
        pos = body_start
        for e in elements:
            e.data, pos = _read_binary_element(path, raw, pos, e, bo)
        if pos != len(raw):
            raise _err(path, f"binary PLY has {len(raw) - pos} bytes after the last element the header declares "
                             f"({', '.join(f'{e.count} {e.name}' for e in elements)}): more rows than the header says?")
    return fmt, elements, comments, obj_info


def read_cloud_ply(path):
    raw = read_bytes(path, ".ply")
    if not raw.strip():
        raise _err(path, "empty .ply file")
    fmt, elements, comments, obj_info = read_elements(path, raw)
    vertex = next((e for e in elements if e.name == "vertex"), None)
    if vertex is None:
        raise _err(path, f"PLY has no 'vertex' element (elements: {[e.name for e in elements]})")
    if vertex.count == 0:
        raise _err(path, "empty point cloud (PLY vertex count is 0)")
    props = {p.name: p for p in vertex.properties}
    for f in ("x", "y", "z"):
        if f not in props:
            raise _err(path, f"no {f!r} property in the PLY vertex element (properties: {list(props)})")
        if props[f].len_code:
            raise _err(path, f"PLY vertex property {f!r} is a list, expected a number")
    data = vertex.data
    points = np.stack([np.asarray(data[f], dtype=np.float64) for f in ("x", "y", "z")], axis=1)
    pdt = np.result_type(*(np.dtype(props[f].code) for f in ("x", "y", "z")))
    normals, used = None, {"x", "y", "z"}
    if all(f in props and not props[f].len_code for f in NORMAL_NAMES):
        normals = np.stack([np.asarray(data[f], dtype=np.float32) for f in NORMAL_NAMES], axis=1)
        used.update(NORMAL_NAMES)
    properties, len_codes = {}, {}
    for p in vertex.properties:
        if p.name in used:
            continue
        v = data[p.name]
        if isinstance(v, Ragged):
            v = v.to_objects()
        else:
            v = np.ascontiguousarray(v, dtype=np.dtype(p.code))  # native byte order, own memory
        properties[p.name] = v
        if p.len_code:
            len_codes[p.name] = p.len_code
    meta = {
        "format": ".ply", "text": fmt == "ascii", "byte_order": _FORMATS[fmt] or "=", "comments": comments,
        "obj_info": obj_info, "other_elements": [e for e in elements if e.name != "vertex"],
        "n_input": vertex.count, "list_len_types": len_codes, "point_dtype": pdt,
    }
    return finish(path, points, normals, properties, meta)


# --------------------------------------------------------------------------- #
# Writing


def _ply_code(path, name, dt: np.dtype, values=None) -> str:
    """The PLY type for a property of dtype `dt` (converted losslessly where PLY lacks the type)."""
    dt = np.dtype(dt)
    if dt == np.bool_:
        return "u1"
    if dt.kind == "f":
        return "f4" if dt.itemsize <= 4 else "f8"  # PLY has no half floats: float16 -> float
    if dt.kind in "iu" and dt.itemsize <= 4:
        return dt.kind + str(dt.itemsize)
    if dt.kind in "iu":
        # 64-bit integers: PLY has none; keep them when they fit in 32 bits.
        if values is not None and values.size:
            lo, hi = int(values.min()), int(values.max())
            if 0 <= lo and hi < 2**32:
                return "u4"
            if -(2**31) <= lo and hi < 2**31:
                return "i4"
        elif values is not None:
            return "i4"
        raise ValueError(f"{path}: PLY property {name!r}: 64-bit integer values beyond 32 bits are not a PLY type")
    raise ValueError(f"{path}: PLY property {name!r}: unsupported dtype {dt}")


def _vertex_element(path, points, normals, props, meta) -> PlyElement:
    pdt = point_dtype(points, meta)
    pcode = _ply_code(path, "x", pdt)
    e = PlyElement("vertex", points.shape[0], [])
    for i, f in enumerate(("x", "y", "z")):
        e.properties.append(PlyProperty(f, pcode))
        e.data[f] = points[:, i]
    skip = {"x", "y", "z", *NORMAL_NAMES} if normals is not None else {"x", "y", "z"}
    len_codes = meta.get("list_len_types", {})
    for k, v in props.items():
        if k in skip:
            continue
        if v.dtype == object:
            items = [np.asarray(r) for r in v]
            for r in items:
                if r.ndim != 1 or not (np.issubdtype(r.dtype, np.number) or r.dtype == np.bool_):
                    raise ValueError(f"{path}: PLY list property {k!r}: every row must be a 1-D numeric array")
            counts = np.array([len(r) for r in items], dtype=np.int64)
            flat = np.concatenate(items) if items and counts.sum() else np.empty(0)
            code = _ply_code(path, k, flat.dtype, flat)
            e.properties.append(PlyProperty(k, code, len_codes.get(k) or _len_code(counts.max(initial=0))))
            e.data[k] = Ragged(counts, flat.astype(code))
        elif v.ndim == 2:
            code = _ply_code(path, k, v.dtype, v)
            e.properties.append(PlyProperty(k, code, len_codes.get(k) or _len_code(v.shape[1])))
            e.data[k] = v.astype(code, copy=False)
        else:
            code = _ply_code(path, k, v.dtype, v)
            e.properties.append(PlyProperty(k, code))
            e.data[k] = v.astype(code, copy=False)
    if normals is not None:
        for i, f in enumerate(NORMAL_NAMES):
            e.properties.append(PlyProperty(f, "f4"))
            e.data[f] = normals[:, i]
    return e


def _len_code(n: int) -> str:
    return "u1" if n < 256 else "u2" if n < 65536 else "u4"


def _header(fmt: str, elements, comments, obj_info) -> bytes:
    out = ["ply", f"format {fmt} 1.0"]
    out += [f"comment {c}".rstrip() for c in comments]
    out += [f"obj_info {c}".rstrip() for c in obj_info]
    for e in elements:
        out.append(f"element {e.name} {e.count}")
        for p in e.properties:
            if p.len_code:
                out.append(f"property list {_PLY_NAME[p.len_code]} {_PLY_NAME[p.code]} {p.name}")
            else:
                out.append(f"property {_PLY_NAME[p.code]} {p.name}")
    out.append("end_header")
    return ("\n".join(out) + "\n").encode("ascii")


def _write_binary(fh, e: PlyElement, bo: str) -> None:
    if not any(isinstance(e.data[p.name], Ragged) for p in e.properties):
        fields = []
        for p in e.properties:
            if p.len_code:
                fields.append(("\0len\0" + p.name, bo + p.len_code))
                fields.append((p.name, bo + p.code, (e.data[p.name].shape[1],)))
            else:
                fields.append((p.name, bo + p.code))
        step = 1 << 16
        for lo in range(0, e.count, step):
            hi = min(lo + step, e.count)
            arr = np.empty(hi - lo, dtype=fields)
            for p in e.properties:
                v = e.data[p.name]
                if p.len_code:
                    arr["\0len\0" + p.name] = v.shape[1]
                arr[p.name] = v[lo:hi]
            fh.write(arr.tobytes())
        return
    # Ragged lists: row by row.
    cols = []
    for p in e.properties:
        v = e.data[p.name]
        if isinstance(v, Ragged):
            starts = np.concatenate([[0], np.cumsum(v.counts)])
            cols.append((p, np.asarray(v.values, dtype=bo + p.code), starts))
        elif p.len_code:
            cols.append((p, np.asarray(v, dtype=bo + p.code), None))
        else:
            cols.append((p, np.asarray(v, dtype=bo + p.code), None))
    buf = bytearray()
    for r in range(e.count):
        for p, v, starts in cols:
            if p.len_code is None:
                buf += v[r : r + 1].tobytes()
                continue
            row = v[starts[r] : starts[r + 1]] if starts is not None else v[r]
            buf += np.asarray(len(row), dtype=bo + p.len_code).tobytes() + row.tobytes()
        if len(buf) > 1 << 20:
            fh.write(buf)
            buf.clear()
    fh.write(buf)


def _fmt_of(code: str) -> str:
    return float_fmt(code) if code[0] == "f" else "%d"


def _write_ascii(fh, e: PlyElement) -> None:
    if not any(isinstance(e.data[p.name], Ragged) for p in e.properties):
        cols, fmts = [], []
        for p in e.properties:
            v = e.data[p.name]
            if p.len_code:
                cols.append(np.full(e.count, v.shape[1], dtype=np.int64))
                fmts.append("%d")
                cols += [v[:, j] for j in range(v.shape[1])]
                fmts += [_fmt_of(p.code)] * v.shape[1]
            else:
                cols.append(v)
                fmts.append(_fmt_of(p.code))
        for chunk in format_rows(cols, fmts):
            fh.write(chunk)
        return
    parts = []
    for p in e.properties:
        v = e.data[p.name]
        if isinstance(v, Ragged):
            starts = np.concatenate([[0], np.cumsum(v.counts)])
            parts.append((p, v.values.tolist(), starts.tolist()))
        else:
            parts.append((p, np.asarray(v).tolist(), None))
    out = []
    for r in range(e.count):
        toks = []
        for p, v, starts in parts:
            f = _fmt_of(p.code)
            if p.len_code is None:
                toks.append(f % v[r])
                continue
            row = v[starts[r] : starts[r + 1]] if starts is not None else v[r]
            toks.append(str(len(row)))
            toks += [f % x for x in row]
        out.append(" ".join(toks) + "\n")
        if len(out) >= 4096:
            fh.write("".join(out).encode())
            out.clear()
    fh.write("".join(out).encode())


def write_cloud_ply(path, points, normals, props, meta) -> None:
    vertex = _vertex_element(path, points, normals, props, meta)
    elements = [vertex]
    if meta.get("n_input") == points.shape[0]:
        elements += list(meta.get("other_elements", []))
    text = bool(meta.get("text", False))
    bo = ">" if meta.get("byte_order") == ">" else "<"
    fmt = "ascii" if text else ("binary_little_endian" if bo == "<" else "binary_big_endian")
    header = _header(fmt, elements, meta.get("comments", []), meta.get("obj_info", []))
    with atomic_write(path, "wb") as fh:
        fh.write(header)
        for e in elements:
            if text:
                _write_ascii(fh, e)
            else:
                _write_binary(fh, e, bo)


