"""Whitespace-separated text: PCPNet `.xyz`, `.normals`, `.pidx`, `.curv`, and
the one text writer every text output uses (also PCD's ASCII body).

In: a text file of numbers, one row per line (rows end at b"\\n" only; a
trailing \\r is dropped; `#` comments and blank lines skipped). Out: `(N, C)` tables (`read_xyz` `(N, 3)` float32, `read_normals`
`(N, 3)` float32, `read_curv` `(N, 2)` float32, `read_pidx` `(M,)` int64), or a
`Cloud` for `.xyz`: columns 0-2 are x y z, and every further column is kept,
never interpreted, as a float64 property ``col3``, ``col4``, ... Writing:
columns -> text rows via `format_rows`; `.xyz` writes x y z, then every
property in order, then nx ny nz.
"""
from __future__ import annotations

import io
import warnings
from collections.abc import Iterator

import numpy as np

from .._atomic import atomic_write
from .._validate import finite_rows
from ._common import ALLOW_INVALID, NORMAL_NAMES, CloudFileError, finish, float_fmt, read_bytes, reader_errors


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
            raise CloudFileError(
                f"{path}: line {lineno} has {len(toks)} columns, expected {ncols} "
                f"(truncated or malformed {what} file?): {shown!r}"
            )
        for t in toks:
            try:
                float(t)
            except ValueError:
                raise CloudFileError(f"{path}: line {lineno}: not a number {t.decode(errors='replace')!r} in {shown!r}") from None


def check_line(path, raw: bytes, lineno: int) -> str:
    """One line (without its b"\\n") -> str; a trailing \\r is dropped, one inside is an error."""
    if raw.endswith(b"\r"):
        raw = raw[:-1]
    if b"\r" in raw:
        raise CloudFileError(f"{path}: line {lineno}: carriage return inside a line (old Mac line endings?); "
                             "rows must end with a newline")
    return raw.decode("utf-8", errors="replace")


def iter_lines(path, text: bytes, first_line: int = 1) -> Iterator[str]:
    """Decoded lines of `text`, split at b"\\n" only: \\x0b, \\x0c, \\x1c... never end a row
    (str.splitlines would split there). Lazy, so a big file is not copied into a list."""
    for i, raw in enumerate(io.BytesIO(text)):
        yield check_line(path, raw[:-1] if raw.endswith(b"\n") else raw, first_line + i)


def parse_table(path, text: bytes, what: str, first_line: int = 1, ncols: int | None = None) -> np.ndarray:
    """Whitespace-separated numbers -> `(rows, cols)` float64. Blank lines and
    `#` comments are skipped. Uses NumPy's C parser (numpy >= 1.23), then a
    line-by-line diagnosis for the error message if it fails."""
    if not text.strip():
        raise CloudFileError(f"{path}: empty {what} file (no data rows)")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "input contained no data": checked below
            table = np.loadtxt(iter_lines(path, text, first_line), dtype=np.float64, comments="#", ndmin=2)
    except CloudFileError:
        raise
    except ValueError:
        _diagnose_table(path, text, what, first_line, ncols)
        raise CloudFileError(f"{path}: cannot parse the {what} data") from None
    if table.size == 0:
        raise CloudFileError(f"{path}: empty {what} file (no data rows)")
    if ncols is not None and table.shape[1] != ncols:
        _diagnose_table(path, text, what, first_line, ncols)
        raise CloudFileError(f"{path}: {table.shape[1]} columns, expected {ncols}")
    return table


def _check_finite(path, table: np.ndarray, what: str, first_line: int | None = None, text: bytes | None = None) -> None:
    bad = ~finite_rows(table)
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
        raise CloudFileError(f"{path}: {where}: NaN or inf in the {what} data ({int(bad.sum())} row(s) affected)")


def _read_table(path, columns: int | None, dtype, what: str, finite: bool = True) -> np.ndarray:
    """Read a whitespace-separated numeric table with at least `columns`
    columns (extra columns are dropped); every row must have the same count."""
    text = read_bytes(path, what)
    with reader_errors(path, what):
        return _table_from(path, text, columns, dtype, what, finite)


def _table_from(path, text: bytes, columns, dtype, what, finite) -> np.ndarray:
    table = parse_table(path, text, what)
    if columns is not None and table.shape[1] < columns:
        raise CloudFileError(f"{path}: {table.shape[1]} columns, expected {columns}")
    if finite:
        _check_finite(path, table, what, 1, text)
    if columns is not None:
        table = table[:, :columns]
    return table.astype(dtype)


def read_xyz(path) -> np.ndarray:
    """Read a PCPNet `.xyz` file: `(N, 3)` float64 (extra columns are ignored). float64 so
    that georeferenced coordinates keep their precision until the boundary centres them."""
    return _read_table(path, 3, np.float64, ".xyz")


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
        raise CloudFileError(f"{path}: .pidx must hold non-negative integers")
    return t.astype(np.int64)


def read_cloud_xyz(path):
    """`.xyz` -> Cloud: x y z, then every further column kept as property ``col<i>`` (never read as normals).

    A sibling `<stem>.normals` is not read: `sne eval` reads ground truth on purpose with `read_normals`.
    """
    text = read_bytes(path, ".xyz")
    with reader_errors(path, ".xyz"):
        table = parse_table(path, text, ".xyz")
        if table.shape[1] < 3:
            raise CloudFileError(f"{path}: {table.shape[1]} columns, expected at least 3 (x y z)")
        if not ALLOW_INVALID.get():
            _check_finite(path, table[:, :3], ".xyz", 1, text)
        props = {f"col{c}": np.ascontiguousarray(table[:, c]) for c in range(3, table.shape[1])}
        return finish(path, table[:, :3], None, props, {"format": ".xyz"})


# --------------------------------------------------------------------------- #
# Writing: the one text writer


def format_rows(columns: list[np.ndarray], fmts: list[str]) -> Iterator[bytes]:
    """Yield text chunks, one row per line; much faster than np.savetxt."""
    n = len(columns[0]) if columns else 0
    line = " ".join(fmts) + "\n"
    step = 1 << 15
    for lo in range(0, n, step):
        cols = [np.asarray(c[lo : lo + step]).tolist() for c in columns]
        m = len(cols[0])
        flat = [v for row in zip(*cols) for v in row]
        yield ((line * m) % tuple(flat)).encode()


def write_rows(path, columns: list[np.ndarray], fmts: list[str]) -> None:
    """Write columns as text rows, atomically."""
    with atomic_write(path, "wb") as fh:
        for chunk in format_rows(columns, fmts):
            fh.write(chunk)


def _write_table(path, array: np.ndarray, fmt: str) -> None:
    array = np.asarray(array)
    cols = [array] if array.ndim == 1 else [array[:, i] for i in range(array.shape[1])]
    write_rows(path, cols, [fmt] * len(cols))


def write_xyz(path, points: np.ndarray) -> None:
    """Write `(N, 3)` points as PCPNet `.xyz` ("%.6f")."""
    _write_table(path, np.asarray(points, dtype=np.float64).reshape(-1, 3), "%.6f")


def write_normals(path, normals: np.ndarray) -> None:
    """Write `(N, 3)` normals as PCPNet `.normals` ("%.6f")."""
    _write_table(path, np.asarray(normals, dtype=np.float64).reshape(-1, 3), "%.6f")


def write_curv(path, curvatures: np.ndarray) -> None:
    """Write `(N, 2)` curvatures as PCPNet `.curv` ("%.6f")."""
    _write_table(path, np.asarray(curvatures, dtype=np.float64).reshape(-1, 2), "%.6f")


def write_pidx(path, indices: np.ndarray) -> None:
    """Write `(M,)` indices as PCPNet `.pidx`, one per line."""
    _write_table(path, np.asarray(indices, dtype=np.int64).reshape(-1), "%d")


def property_columns(path, props, skip=(), what=".xyz"):
    """Properties -> (columns, formats) for a text writer: `(N, C)` gives C columns; integer-valued
    float columns are written as integers (255 stays 255), other floats with the shortest text that
    reads back to the same value."""
    cols, fmts = [], []
    for k, v in props.items():
        if k in skip:
            continue
        if v.dtype == object:
            raise ValueError(f"{path}: property {k!r} has rows of different lengths (a PLY list property); "
                             f"{what} cannot hold it: write .ply")
        for c in [v] if v.ndim == 1 else [v[:, j] for j in range(v.shape[1])]:
            if c.dtype.kind in "biu":
                cols.append(c)
                fmts.append("%d")
            elif c.dtype.itemsize <= 4:
                cols.append(c)
                fmts.append(float_fmt(c.dtype))
            elif np.all(np.isfinite(c)) and np.all(c == np.round(c)) and np.all(np.abs(c) < 2**53):
                cols.append(c.astype(np.int64))
                fmts.append("%d")
            else:
                cols.append(c)
                fmts.append("%r")
    return cols, fmts


def write_cloud_xyz(path, points, normals, props, meta) -> None:
    """x y z, every property in order (extra columns read from an .xyz come back as they were), nx ny nz."""
    cols = [points[:, 0], points[:, 1], points[:, 2]]
    fmts = [float_fmt(points.dtype)] * 3
    pcols, pfmts = property_columns(path, props, skip={"x", "y", "z", *(NORMAL_NAMES if normals is not None else ())})
    cols += pcols
    fmts += pfmts
    if normals is not None:
        cols += [normals[:, 0], normals[:, 1], normals[:, 2]]
        fmts += ["%.6f"] * 3
    write_rows(path, cols, fmts)


def write_cloud_normals(path, points, normals, props, meta) -> None:
    if normals is None:
        raise ValueError(f"{path}: writing a .normals file needs normals")
    write_rows(path, [normals[:, 0], normals[:, 1], normals[:, 2]], ["%.6f"] * 3)
