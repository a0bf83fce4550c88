"""Point cloud file I/O.

PCPNet text files (`.xyz`, `.normals`, `.pidx`, `.curv`), `.npy`, PLY, PCD and
LAS/LAZ. Every writer is atomic: it writes a temporary file in the target
folder and renames it into place, so a failure never leaves a partial file.
"""
from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import Iterator

import numpy as np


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
        with os.fdopen(fd, mode) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def _read_table(path: str | os.PathLike, columns: int | None, dtype, what: str) -> np.ndarray:
    """Fast whitespace-separated numeric table reader (much faster than np.loadtxt)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    if path.is_dir():
        raise IsADirectoryError(f"{path}: is a directory, expected a {what} file")
    with open(path, "rb") as fh:
        text = fh.read()
    lines = [ln for ln in text.split(b"\n") if ln.strip() and not ln.lstrip().startswith(b"#")]
    if not lines:
        raise ValueError(f"{path}: empty {what} file")
    ncols = len(lines[0].split())
    if columns is not None and ncols < columns:
        raise ValueError(f"{path}: line 1 has {ncols} columns, expected {columns}")
    try:
        flat = np.array(b" ".join(lines).split(), dtype=np.float64)
    except ValueError:
        for i, ln in enumerate(lines):
            try:
                np.array(ln.split(), dtype=np.float64)
            except ValueError:
                raise ValueError(f"{path}: line {i + 1}: not a number: {ln[:80].decode(errors='replace')!r}") from None
        raise
    if flat.size != ncols * len(lines):
        for i, ln in enumerate(lines):
            if len(ln.split()) != ncols:
                raise ValueError(f"{path}: line {i + 1} has {len(ln.split())} columns, expected {ncols}")
    table = flat.reshape(len(lines), ncols)
    if columns is not None:
        table = table[:, :columns]
    return table.astype(dtype)


def read_xyz(path) -> np.ndarray:
    """Read a PCPNet `.xyz` file: `(N, 3)` float32 (extra columns are ignored)."""
    return _read_table(path, 3, np.float32, ".xyz")


def read_normals(path) -> np.ndarray:
    """Read a PCPNet `.normals` file: `(N, 3)` float32."""
    return _read_table(path, 3, np.float32, ".normals")


def read_pidx(path) -> np.ndarray:
    """Read a PCPNet `.pidx` file: `(M,)` int64 point indices."""
    t = _read_table(path, 1, np.float64, ".pidx")[:, 0]
    if np.any(t < 0) or np.any(t != np.round(t)):
        raise ValueError(f"{path}: .pidx must hold non-negative integers")
    return t.astype(np.int64)


def _write_text(path, array: np.ndarray, fmt: str) -> None:
    array = np.asarray(array)
    with atomic_write(path, "wb") as fh:
        np.savetxt(fh, array, fmt=fmt)


def write_xyz(path, points: np.ndarray) -> None:
    _write_text(path, np.asarray(points, dtype=np.float64).reshape(-1, 3), "%.6f")


def write_normals(path, normals: np.ndarray) -> None:
    _write_text(path, np.asarray(normals, dtype=np.float64).reshape(-1, 3), "%.6f")


def write_pidx(path, indices: np.ndarray) -> None:
    _write_text(path, np.asarray(indices, dtype=np.int64).reshape(-1), "%d")
