"""Point cloud file I/O.

PCPNet text files (`.xyz`, `.normals`, `.pidx`, `.curv`), `.npy`, PLY (ASCII
and binary, via plyfile), PCD (ASCII and binary; ``binary_compressed`` is not
supported) and LAS/LAZ (optional, ``pip install laspy`` -- plus ``lazrs`` for
LAZ). Every writer is atomic: it writes a temporary file in the target folder
and renames it into place, so a failure never leaves a partial file.

High level, used by the CLI:

* ``read_cloud(path) -> Cloud``: ``points`` `(N, 3)` float64, ``normals``
  `(N, 3)` float32 or None, ``properties`` (every other per-point field, by
  name, in file order, with its stored dtype) and ``meta`` (format details
  that ``write_cloud(..., like=cloud)`` reuses: PLY/PCD encoding, the stored
  coordinate dtype, other PLY elements, the LAS header).
* ``write_cloud(path, points, normals=None, properties=None, like=None)``
  picks the format from the extension (see ``WRITE_FORMATS``).

Errors name the file, the line or field, and the problem.
"""
from __future__ import annotations

import contextlib
import contextvars
import dataclasses
import os
import tempfile
import warnings
from pathlib import Path
from typing import Iterator

import numpy as np
import numpy.lib.recfunctions as rfn

READ_FORMATS = (".xyz", ".npy", ".ply", ".pcd", ".las", ".laz")
WRITE_FORMATS = (".xyz", ".normals", ".npy", ".ply", ".pcd", ".las", ".laz")
NORMAL_NAMES = ("nx", "ny", "nz")
_PCD_NORMAL_NAMES = ("normal_x", "normal_y", "normal_z")


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "wb") -> Iterator:
    """Open a temporary file next to `path`; rename it onto `path` on success.

    On any exception the temporary file is removed and `path` is untouched.
    """
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"{path}: output path is a directory")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise FileNotFoundError(f"{path}: output folder {parent} does not exist")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=parent)
    try:
        # mkstemp creates the file 0600; give it the permissions a plain open() would.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        with os.fdopen(fd, mode) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


# --------------------------------------------------------------------------- #
# Reading helpers


def _read_bytes(path, what: str) -> bytes:
    with _open_check(path, what) as fh:
        try:
            return fh.read()
        except OSError as exc:
            raise OSError(f"{path}: cannot read the {what} file: {exc.strerror or exc}") from exc


@contextlib.contextmanager
def _open_check(path, what: str):
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    if path.is_dir():
        raise IsADirectoryError(f"{path}: is a directory, expected a {what} file")
    try:
        fh = open(path, "rb")
    except PermissionError as exc:
        raise PermissionError(f"{path}: cannot read the {what} file: permission denied") from exc
    except OSError as exc:
        raise OSError(f"{path}: cannot read the {what} file: {exc.strerror or exc}") from exc
    with fh:
        yield fh


def _diagnose_table(path, text: bytes, what: str, first_line: int, ncols: int | None) -> None:
    """Slow pass, only after the fast parser failed: raise naming the line."""
    for i, raw in enumerate(text.split(b"\n")):
        ln = raw.split(b"#", 1)[0].strip()
        if not ln:
            continue
        toks = ln.split()
        lineno = first_line + i
        shown = raw.strip()[:80].decode(errors="replace")
        if ncols is None:
            ncols = len(toks)
        if len(toks) != ncols:
            raise ValueError(
                f"{path}: line {lineno} has {len(toks)} columns, expected {ncols} "
                f"(truncated or malformed {what} file?): {shown!r}"
            )
        for t in toks:
            try:
                float(t)
            except ValueError:
                raise ValueError(f"{path}: line {lineno}: not a number {t.decode(errors='replace')!r} in {shown!r}") from None


def _parse_table(path, text: bytes, what: str, first_line: int = 1, ncols: int | None = None) -> np.ndarray:
    """Whitespace-separated numbers -> `(rows, cols)` float64. Blank lines and
    `#` comments are skipped. Uses NumPy's C parser (numpy >= 1.23), then a
    line-by-line diagnosis for the error message if it fails."""
    if not text.strip():
        raise ValueError(f"{path}: empty {what} file (no data rows)")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "input contained no data": checked below
            table = np.loadtxt(_BytesLines(text), dtype=np.float64, comments="#", ndmin=2)
    except ValueError:
        _diagnose_table(path, text, what, first_line, ncols)
        raise ValueError(f"{path}: cannot parse the {what} data") from None
    if table.size == 0:
        raise ValueError(f"{path}: empty {what} file (no data rows)")
    if ncols is not None and table.shape[1] != ncols:
        _diagnose_table(path, text, what, first_line, ncols)
        raise ValueError(f"{path}: {table.shape[1]} columns, expected {ncols}")
    return table


class _BytesLines:
    """Iterable of decoded lines for np.loadtxt, without copying into StringIO."""

    def __init__(self, text: bytes):
        self.text = text

    def __iter__(self):
        return iter(self.text.decode("utf-8", errors="replace").splitlines())


def _check_finite(path, table: np.ndarray, what: str, first_line: int | None = None, text: bytes | None = None) -> None:
    bad = ~np.isfinite(table).all(axis=1)
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        where = f"data row {row + 1}"
        if text is not None and first_line is not None:
            # Map the data row back to its line in the file.
            seen = -1
            for i, raw in enumerate(text.split(b"\n")):
                if raw.split(b"#", 1)[0].strip():
                    seen += 1
                    if seen == row:
                        where = f"line {first_line + i}"
                        break
        raise ValueError(f"{path}: {where}: NaN or inf in the {what} data ({int(bad.sum())} row(s) affected)")


def _read_table(path: str | os.PathLike, columns: int | None, dtype, what: str, finite: bool = True) -> np.ndarray:
    """Read a whitespace-separated numeric table with at least `columns`
    columns (extra columns are dropped); every row must have the same count."""
    text = _read_bytes(path, what)
    table = _parse_table(path, text, what)
    if columns is not None and table.shape[1] < columns:
        raise ValueError(f"{path}: line 1 has {table.shape[1]} columns, expected {columns}")
    if finite:
        _check_finite(path, table, what, 1, text)
    if columns is not None:
        table = table[:, :columns]
    return table.astype(dtype)


def read_xyz(path) -> np.ndarray:
    """Read a PCPNet `.xyz` file: `(N, 3)` float32 (extra columns are ignored)."""
    return _read_table(path, 3, np.float32, ".xyz")


def read_normals(path) -> np.ndarray:
    """Read a PCPNet `.normals` file: `(N, 3)` float32."""
    return _read_table(path, 3, np.float32, ".normals")


def read_curv(path) -> np.ndarray:
    """Read a PCPNet `.curv` file: `(N, 2)` float32 (max, min principal curvature)."""
    return _read_table(path, 2, np.float32, ".curv")


def read_pidx(path) -> np.ndarray:
    """Read a PCPNet `.pidx` file: `(M,)` int64 point indices."""
    t = _read_table(path, 1, np.float64, ".pidx")[:, 0]
    if np.any(t < 0) or np.any(t != np.round(t)):
        raise ValueError(f"{path}: .pidx must hold non-negative integers")
    return t.astype(np.int64)


# --------------------------------------------------------------------------- #
# Text writing


def _format_rows(columns: list[np.ndarray], fmts: list[str]) -> Iterator[bytes]:
    """Yield text chunks, one row per line; much faster than np.savetxt."""
    n = len(columns[0]) if columns else 0
    line = " ".join(fmts) + "\n"
    step = 1 << 15
    for lo in range(0, n, step):
        cols = [np.asarray(c[lo : lo + step]).tolist() for c in columns]
        m = len(cols[0])
        flat = [v for row in zip(*cols) for v in row]
        yield ((line * m) % tuple(flat)).encode()


def _write_text(path, array: np.ndarray, fmt: str) -> None:
    array = np.asarray(array)
    with atomic_write(path, "wb") as fh:
        np.savetxt(fh, array, fmt=fmt)


def write_xyz(path, points: np.ndarray) -> None:
    _write_text(path, np.asarray(points, dtype=np.float64).reshape(-1, 3), "%.6f")


def write_normals(path, normals: np.ndarray) -> None:
    _write_text(path, np.asarray(normals, dtype=np.float64).reshape(-1, 3), "%.6f")


def write_curv(path, curvatures: np.ndarray) -> None:
    _write_text(path, np.asarray(curvatures, dtype=np.float64).reshape(-1, 2), "%.6f")


def write_pidx(path, indices: np.ndarray) -> None:
    _write_text(path, np.asarray(indices, dtype=np.int64).reshape(-1), "%d")


def _float_fmt(dtype) -> str:
    # Enough digits to round-trip the stored precision.
    return "%.9g" if np.dtype(dtype).itemsize <= 4 else "%.17g"


# --------------------------------------------------------------------------- #
# Clouds


@dataclasses.dataclass
class Cloud:
    """A point cloud as read from a file.

    points: `(N, 3)` float64 coordinates (losslessly promoted from the stored
        dtype, which is ``meta["point_dtype"]``).
    normals: `(N, 3)` float32, or None when the file has none.
    properties: every other per-point field by name, `(N,)` or `(N, C)`, in
        file order and stored dtype (PLY, PCD, LAS; extra `.xyz` columns as
        ``"col3"``, ``"col4"``, ...).
    meta: format details for ``write_cloud(..., like=cloud)``.
    """

    points: np.ndarray
    normals: np.ndarray | None = None
    properties: dict = dataclasses.field(default_factory=dict)
    meta: dict = dataclasses.field(default_factory=dict)
    path: Path | None = None

    def __len__(self) -> int:
        return int(self.points.shape[0])


def _ext(path) -> str:
    name = Path(path).name.lower()
    return Path(name).suffix


# Set by read_cloud(allow_invalid=True) for the duration of one read (per thread/context).
_ALLOW_INVALID = contextvars.ContextVar("sne_io_allow_invalid", default=False)


def _finish(path, points, normals, properties, meta) -> Cloud:
    points = np.asarray(points)
    if points.shape[0] == 0:
        raise ValueError(f"{path}: empty point cloud (0 points)")
    bad = ~np.isfinite(points).all(axis=1)
    if bad.any() and not _ALLOW_INVALID.get():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(
            f"{path}: point {i} has NaN or inf coordinates ({int(bad.sum())} such points); "
            "remove invalid points first"
        )
    meta.setdefault("point_dtype", points.dtype)
    if normals is not None:
        normals = np.ascontiguousarray(normals, dtype=np.float32)
        badn = ~np.isfinite(normals).all(axis=1)
        if badn.any():
            i = int(np.flatnonzero(badn)[0])
            raise ValueError(f"{path}: normal of point {i} is NaN or inf ({int(badn.sum())} such points)")
    return Cloud(np.ascontiguousarray(points, dtype=np.float64), normals, properties, meta, Path(path))


def read_cloud(path, allow_invalid: bool = False) -> Cloud:
    """Read a point cloud; the format comes from the extension (`READ_FORMATS`).

    Points with NaN/inf coordinates raise ValueError (naming the first and the
    count) unless `allow_invalid=True`, which keeps them so the caller can drop
    them (as `sne estimate --drop-invalid` does).

    `.xyz`: 3 columns, or 6 (x y z nx ny nz); other extra columns become
    properties. A PCPNet sibling `<stem>.normals` is loaded when the `.xyz` has
    no normals columns. `.npy`: `(N, 3)` or `(N, 6)`, or a structured array with
    x, y, z (and nx, ny, nz) fields. PLY / PCD / LAS: the vertex fields; normals
    from nx ny nz (PCD also normal_x normal_y normal_z).
    """
    token = _ALLOW_INVALID.set(bool(allow_invalid))
    try:
        return _read_cloud_dispatch(path)
    finally:
        _ALLOW_INVALID.reset(token)


def _read_cloud_dispatch(path) -> Cloud:
    ext = _ext(path)
    if ext == ".xyz":
        return _read_cloud_xyz(path)
    if ext == ".npy":
        return _read_cloud_npy(path)
    if ext == ".ply":
        return _read_cloud_ply(path)
    if ext == ".pcd":
        return _read_cloud_pcd(path)
    if ext in (".las", ".laz"):
        return _read_cloud_las(path)
    if ext == ".normals":
        raise ValueError(f"{path}: a .normals file holds normals only; read the matching .xyz (or use read_normals)")
    raise ValueError(f"{path}: unsupported point cloud extension {ext or '(none)'!r}; supported: {', '.join(READ_FORMATS)}")


def _read_cloud_xyz(path) -> Cloud:
    text = _read_bytes(path, ".xyz")
    table = _parse_table(path, text, ".xyz")
    if table.shape[1] < 3:
        raise ValueError(f"{path}: line 1 has {table.shape[1]} columns, expected at least 3 (x y z)")
    if not _ALLOW_INVALID.get():
        _check_finite(path, table[:, :3], ".xyz", 1, text)
    normals, props = None, {}
    if table.shape[1] == 6:
        normals = table[:, 3:6]
    else:
        for c in range(3, table.shape[1]):
            props[f"col{c}"] = table[:, c].copy()
        sibling = Path(path).with_suffix(".normals")
        if sibling.is_file():
            normals = read_normals(sibling)
            if normals.shape[0] != table.shape[0]:
                raise ValueError(f"{sibling}: {normals.shape[0]} normals for {table.shape[0]} points in {path}")
    return _finish(path, table[:, :3], normals, props, {"format": ".xyz"})


def _read_cloud_npy(path) -> Cloud:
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
        return _from_structured(path, arr, {"format": ".npy"}, NORMAL_NAMES)
    if arr.ndim != 2 or arr.shape[1] not in (3, 6) or not np.issubdtype(arr.dtype, np.number):
        raise ValueError(f"{path}: expected an (N, 3) or (N, 6) numeric array, got shape {arr.shape} dtype {arr.dtype}")
    normals = arr[:, 3:6] if arr.shape[1] == 6 else None
    return _finish(path, arr[:, :3], normals, {}, {"format": ".npy", "point_dtype": arr.dtype})


def _from_structured(path, data: np.ndarray, meta: dict, normal_names) -> Cloud:
    names = list(data.dtype.names)
    for f in ("x", "y", "z"):
        if f not in names:
            raise ValueError(f"{path}: no {f!r} field among the per-point fields {names}")
    normals = None
    found = [nn for nn in (normal_names, NORMAL_NAMES) if all(f in names for f in nn)]
    used = {"x", "y", "z"}
    if found:
        nn = found[0]
        normals = np.stack([np.asarray(data[f], dtype=np.float32) for f in nn], axis=1)
        used.update(nn)
    pdt = np.result_type(*(data.dtype[f] for f in ("x", "y", "z")))
    points = np.stack([np.asarray(data[f], dtype=np.float64) for f in ("x", "y", "z")], axis=1)
    props = {f: np.ascontiguousarray(data[f]) for f in names if f not in used and f != "_"}
    meta.setdefault("point_dtype", pdt)
    return _finish(path, points, normals, props, meta)


# PLY ----------------------------------------------------------------------- #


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
    table = _parse_table(path, body, ".ply", first_line=first_line, ncols=len(props))
    if table.shape[0] != count:
        raise ValueError(f"{path}: PLY header says {count} vertices, found {table.shape[0]} rows (truncated?)")
    data = np.empty(count, dtype=[(n, "<" + t) for n, t in props])
    for i, (n, _) in enumerate(props):
        data[n] = table[:, i]
    meta = {"format": ".ply", "text": True, "byte_order": "=", "comments": comments, "obj_info": obj_info,
            "other_elements": [], "n_input": count}
    return data, meta


def _read_cloud_ply(path) -> Cloud:
    from plyfile import PlyData

    path = Path(path)
    with _open_check(path, ".ply") as fh:
        start = fh.read(1 << 16)
    if not start.strip():
        raise ValueError(f"{path}: empty .ply file")
    if b"format ascii" in start:
        fast = _ply_ascii_vertices(path, _read_bytes(path, ".ply"))
        if fast is not None:
            return _from_structured(path, fast[0], fast[1], NORMAL_NAMES)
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
        "n_input": int(len(data)),
    }
    return _from_structured(path, data, meta, NORMAL_NAMES)


# PCD ----------------------------------------------------------------------- #

_PCD_TYPES = {
    ("F", 4): "f4", ("F", 8): "f8",
    ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8",
    ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8",
}


def _read_cloud_pcd(path) -> Cloud:
    raw = _read_bytes(path, ".pcd")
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
        table = _parse_table(path, body, ".pcd", first_line=lineno + 1, ncols=ncols)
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
    return _from_structured(path, data, meta, _PCD_NORMAL_NAMES)


# LAS ----------------------------------------------------------------------- #


def _laspy():
    try:
        import laspy
    except ImportError:
        raise ImportError("reading/writing .las/.laz needs laspy: pip install 'sne[las]' (or pip install laspy)") from None
    return laspy


def _read_cloud_las(path) -> Cloud:
    laspy = _laspy()
    with _open_check(path, Path(path).suffix):  # existence, directory and permission errors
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
    return _finish(path, points, normals, props, meta)


# --------------------------------------------------------------------------- #
# Writing clouds


def _check_write_inputs(path, points, normals, properties):
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{path}: points must have shape (N, 3), got {points.shape}")
    if not np.issubdtype(points.dtype, np.number):
        raise TypeError(f"{path}: points must be numeric, got dtype {points.dtype}")
    n = points.shape[0]
    if normals is not None:
        normals = np.asarray(normals)
        if normals.shape != (n, 3):
            raise ValueError(f"{path}: normals must have shape ({n}, 3) like points, got {normals.shape}")
    props = {}
    for name, v in (properties or {}).items():
        v = np.asarray(v)
        if v.ndim not in (1, 2) or v.shape[0] != n:
            raise ValueError(f"{path}: property {name!r} must have {n} rows (shape ({n},) or ({n}, C)), got {v.shape}")
        if not (np.issubdtype(v.dtype, np.number) or v.dtype == np.bool_):
            raise TypeError(f"{path}: property {name!r} must be numeric, got dtype {v.dtype}")
        props[str(name)] = v
    return points, normals, props


def write_cloud(path, points, normals=None, properties=None, like: Cloud | None = None) -> None:
    """Write a point cloud; the format comes from the extension (`WRITE_FORMATS`).

    points `(N, 3)`, normals `(N, 3)` or None, properties {name: `(N,)` or
    `(N, C)`} (PLY, PCD, LAS; ignored by the text and `.npy` formats). With
    `like` (a `Cloud` from `read_cloud`), its properties are kept when
    `properties` is None, and its format details (PLY/PCD text or binary,
    coordinate dtype, other PLY elements when N is unchanged, LAS header) are
    reused. `.xyz`: `x y z` or `x y z nx ny nz`; `.normals`: PCPNet's 3-column
    normals (normals required); `.npy`: `(N, 3)` or `(N, 6)`; `.ply`: every
    property plus nx ny nz (added or overwritten); `.pcd`: fields x y z
    [normal_x normal_y normal_z] + properties; `.las/.laz`: normals as extra
    dimensions nx ny nz.
    """
    ext = _ext(path)
    if ext not in WRITE_FORMATS:
        raise ValueError(
            f"{path}: unsupported output extension {ext or '(none)'!r}; supported: {', '.join(WRITE_FORMATS)}"
        )
    if properties is None and like is not None:
        properties = like.properties
    points, normals, props = _check_write_inputs(path, points, normals, properties)
    meta = dict(like.meta) if like is not None else {}
    if ext == ".xyz":
        cols = [points[:, 0], points[:, 1], points[:, 2]]
        fmts = [_float_fmt(points.dtype)] * 3
        if normals is not None:
            cols += [normals[:, 0], normals[:, 1], normals[:, 2]]
            fmts += ["%.6f"] * 3
        with atomic_write(path, "wb") as fh:
            for chunk in _format_rows(cols, fmts):
                fh.write(chunk)
    elif ext == ".normals":
        if normals is None:
            raise ValueError(f"{path}: writing a .normals file needs normals")
        with atomic_write(path, "wb") as fh:
            for chunk in _format_rows([normals[:, 0], normals[:, 1], normals[:, 2]], ["%.6f"] * 3):
                fh.write(chunk)
    elif ext == ".npy":
        arr = points if normals is None else np.concatenate([points, normals.astype(points.dtype)], axis=1)
        if not np.issubdtype(arr.dtype, np.floating):
            arr = arr.astype(np.float64)
        with atomic_write(path, "wb") as fh:
            np.save(fh, np.ascontiguousarray(arr), allow_pickle=False)
    elif ext == ".ply":
        _write_ply(path, points, normals, props, meta)
    elif ext == ".pcd":
        _write_pcd(path, points, normals, props, meta)
    else:
        _write_las(path, points, normals, props, meta, ext)


def _point_dtype(points, meta) -> np.dtype:
    dt = meta.get("point_dtype")
    if dt is not None and np.issubdtype(np.dtype(dt), np.floating):
        return np.dtype(dt)
    return np.dtype(np.float32) if points.dtype == np.float32 else np.dtype(np.float64)


def _structured(points, normals, props, pdt, normal_names, little=True) -> np.ndarray:
    bo = "<" if little else ">"
    fields = [(f, bo + pdt.str[1:]) for f in ("x", "y", "z")]
    skip = {"x", "y", "z", *NORMAL_NAMES, *_PCD_NORMAL_NAMES} if normals is not None else {"x", "y", "z"}
    extra = [(k, v) for k, v in props.items() if k not in skip]
    for k, v in extra:
        dt = np.dtype(np.uint8) if v.dtype == np.bool_ else v.dtype
        fields.append((k, bo + dt.str[1:], v.shape[1:]) if v.ndim == 2 else (k, bo + dt.str[1:]))
    if normals is not None:
        fields += [(f, bo + "f4") for f in normal_names]
    out = np.empty(points.shape[0], dtype=fields)
    for i, f in enumerate(("x", "y", "z")):
        out[f] = points[:, i]
    for k, v in extra:
        out[k] = v
    if normals is not None:
        for i, f in enumerate(normal_names):
            out[f] = normals[:, i]
    return out


def _write_ply(path, points, normals, props, meta) -> None:
    from plyfile import PlyData, PlyElement

    for k, v in props.items():
        if v.ndim != 1:
            raise ValueError(f"{path}: PLY property {k!r} must be one value per point, got shape {v.shape}")
        if v.dtype.kind not in "biuf" or v.dtype.itemsize > 8 or v.dtype == np.int64 or v.dtype == np.uint64:
            if v.dtype in (np.int64, np.uint64):
                raise ValueError(f"{path}: PLY property {k!r}: 64-bit integers are not a PLY type")
            raise ValueError(f"{path}: PLY property {k!r}: unsupported dtype {v.dtype}")
    little = meta.get("byte_order", "<") != ">"
    data = _structured(points, normals, props, _point_dtype(points, meta), NORMAL_NAMES, little)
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


def _write_pcd(path, points, normals, props, meta) -> None:
    data = _structured(points, normals, props, _point_dtype(points, meta), _PCD_NORMAL_NAMES)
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
            fmt = _float_fmt(dt) if dt.kind == "f" else "%d"
            for c in range(v.shape[1] if v.ndim == 2 else 1):
                cols.append(v[:, c] if v.ndim == 2 else v)
                fmts.append(fmt)
        for chunk in _format_rows(cols, fmts):
            fh.write(chunk)


def _write_las(path, points, normals, props, meta, ext) -> None:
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
