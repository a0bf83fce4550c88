"""Shared pieces of the format modules: the `Cloud` record, file opening, the
NaN policy and the structured-array <-> cloud conversion.

In: paths, raw structured arrays from a format reader. Out: a `Cloud`
(`points` `(N, 3)` float64, `normals` `(N, 3)` float32 or None, `properties`,
`meta`), or the structured array a format writer serialises.
"""
from __future__ import annotations

import contextlib
import contextvars
import dataclasses
from pathlib import Path

import numpy as np

from .._validate import finite_rows

NORMAL_NAMES = ("nx", "ny", "nz")


class CloudFileError(ValueError):
    """A point cloud or PCPNet file that cannot be read: one line naming the file and the problem."""

PCD_NORMAL_NAMES = ("normal_x", "normal_y", "normal_z")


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


def ext_of(path) -> str:
    name = Path(path).name.lower()
    return Path(name).suffix


def read_bytes(path, what: str) -> bytes:
    with open_check(path, what) as fh:
        try:
            return fh.read()
        except OSError as exc:
            raise OSError(f"{path}: cannot read the {what} file: {exc.strerror or exc}") from exc


@contextlib.contextmanager
def open_check(path, what: str):
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    if path.is_dir():
        raise IsADirectoryError(f"{path}: is a directory, expected a {what} file")
    try:
        fh = open(path, "rb")  # noqa: SIM115 -- closed by the with below
    except PermissionError as exc:
        raise PermissionError(f"{path}: cannot read the {what} file: permission denied") from exc
    except OSError as exc:
        raise OSError(f"{path}: cannot read the {what} file: {exc.strerror or exc}") from exc
    with fh:
        yield fh


_PASS = (OSError, ImportError, KeyboardInterrupt, CloudFileError)


@contextlib.contextmanager
def reader_errors(path, what: str):
    """Any other failure inside a reader becomes one CloudFileError naming the file.

    The readers check what they know how to describe; this is the net under them,
    so that no TokenError, OverflowError, MemoryError or third-party exception
    reaches the user as a traceback. File access errors (missing, directory,
    permission) and a missing optional package pass through unchanged.
    """
    try:
        yield
    except _PASS:
        raise
    except MemoryError:
        raise CloudFileError(f"{path}: not enough memory to read this {what} file") from None
    except (SystemExit, GeneratorExit):
        raise
    except BaseException as exc:  # noqa: BLE001 -- the net; BaseException: pyo3's PanicException (lazrs) is one
        msg = str(exc).split("\n")[0][:200]
        raise CloudFileError(f"{path}: cannot read the {what} file ({type(exc).__name__}: {msg})") from None


# Set by read_cloud(allow_invalid=True) for the duration of one read (per thread/context).
ALLOW_INVALID = contextvars.ContextVar("sne_io_allow_invalid", default=False)


def finish(path, points, normals, properties, meta) -> Cloud:
    points = np.asarray(points)
    if points.shape[0] == 0:
        raise CloudFileError(f"{path}: empty point cloud (0 points)")
    bad = ~finite_rows(points)
    if bad.any() and not ALLOW_INVALID.get():
        i = int(np.flatnonzero(bad)[0])
        raise CloudFileError(
            f"{path}: point {i} has NaN or inf coordinates ({int(bad.sum())} such points); "
            "remove invalid points first"
        )
    meta.setdefault("point_dtype", points.dtype)
    if normals is not None:
        # Only coordinates must be finite: a file's NaN normals are kept as they are.
        normals = np.ascontiguousarray(normals, dtype=np.float32)
    return Cloud(np.ascontiguousarray(points, dtype=np.float64), normals, properties, meta, Path(path))


def normal_fields(dtype: np.dtype, normal_names) -> tuple[str, str, str] | None:
    """The three scalar fields of a structured `dtype` that hold input normals: the
    format's `normal_names` if all are there, else nx ny nz, else None."""
    names = dtype.names or ()
    for nn in (tuple(normal_names), NORMAL_NAMES):
        if all(f in names and not dtype[f].shape for f in nn):
            return nn
    return None


def from_structured(path, data: np.ndarray, meta: dict, normal_names) -> Cloud:
    names = list(data.dtype.names)
    for f in ("x", "y", "z"):
        if f not in names:
            raise CloudFileError(f"{path}: no {f!r} field among the per-point fields {names}")
    for f in names:
        base = data.dtype[f].base
        if base.kind not in "biuf" or base.names or (f in ("x", "y", "z") and data.dtype[f].shape):
            raise CloudFileError(f"{path}: field {f!r} has dtype {data.dtype[f]}; expected real numbers "
                                 "(x, y, z one per point)")
    normals = None
    nn = normal_fields(data.dtype, normal_names)
    used = {"x", "y", "z"}
    if nn is not None:
        normals = np.stack([np.asarray(data[f], dtype=np.float32) for f in nn], axis=1)
        used.update(nn)
    pdt = np.result_type(*(data.dtype[f] for f in ("x", "y", "z")))
    points = np.stack([np.asarray(data[f], dtype=np.float64) for f in ("x", "y", "z")], axis=1)
    props = {f: np.ascontiguousarray(data[f]) for f in names if f not in used and f != "_"}
    meta.setdefault("point_dtype", pdt)
    return finish(path, points, normals, props, meta)


# --------------------------------------------------------------------------- #
# Writing


def float_fmt(dtype) -> str:
    # Enough digits to round-trip the stored precision.
    return "%.9g" if np.dtype(dtype).itemsize <= 4 else "%.17g"


def check_write_inputs(path, points, normals, properties):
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
        if v.dtype == object and v.ndim == 1 and v.shape[0] == n:
            props[str(name)] = v  # a PLY list property with rows of different lengths
            continue
        if v.ndim not in (1, 2) or v.shape[0] != n:
            raise ValueError(f"{path}: property {name!r} must have {n} rows (shape ({n},) or ({n}, C)), got {v.shape}")
        if not (np.issubdtype(v.dtype, np.number) or v.dtype == np.bool_):
            raise TypeError(f"{path}: property {name!r} must be numeric, got dtype {v.dtype}")
        props[str(name)] = v
    return points, normals, props


def point_dtype(points, meta) -> np.dtype:
    dt = meta.get("point_dtype")
    if dt is not None and np.issubdtype(np.dtype(dt), np.floating):
        return np.dtype(dt)
    return np.dtype(np.float32) if points.dtype == np.float32 else np.dtype(np.float64)


def structured(path, points, normals, props, pdt, normal_names, little=True) -> np.ndarray:
    """x y z, properties, normals as one structured array (PCD and .npy output)."""
    bo = "<" if little else ">"
    fields = [(f, bo + pdt.str[1:]) for f in ("x", "y", "z")]
    skip = {"x", "y", "z", *NORMAL_NAMES, *PCD_NORMAL_NAMES} if normals is not None else {"x", "y", "z"}
    extra = [(k, v) for k, v in props.items() if k not in skip]
    for k, v in extra:
        if v.dtype == object:
            raise ValueError(f"{path}: property {k!r} has rows of different lengths (a PLY list property); "
                             "only .ply can hold it")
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
