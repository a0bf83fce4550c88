"""Streaming point cloud I/O: files read and written in chunks of rows, never whole.

Stage: the file side of `sne.tiles.estimate_normals_file` (clouds larger than memory).
In: a point cloud path. Out: a `Source` whose `chunks()` yields `Chunk`s in input order
(`xyz` `(m, 3)` float64, `props` every other per-point field exactly as
`sne.io.read_cloud` names and types them, `raw` the LAS records), as often as asked;
and `ChunkWriter`s that write such chunks plus `(m, 3)` normals, in order, into an open
file (the caller's `sne._atomic.atomic_write`), in the format of the output's extension.

How each format is read without loading it:

* `.npy`, binary PLY (vertex as the only element, scalar properties) and binary PCD:
  memory-mapped (`np.memmap`) after the same header checks as the in-memory readers; a
  chunk is a slice copied out of the map.
* `.las` / `.laz`: laspy's reader after the in-memory reader's header and LAZ
  chunk-table checks (done on a memory map, not a copy); `seek` starts at any row.
* `.xyz` and ASCII PLY (vertex only, scalar properties): read in blocks of bytes cut at
  a newline and parsed with NumPy's C parser; errors name the line.
* anything else (ASCII or compressed PCD, PLY with faces or list properties): read whole
  with `sne.io.read_cloud` and served in chunks (works, but not out of core).

Memory: one chunk (`CHUNK_ROWS` rows) at a time, plus the map's resident pages, which
the kernel may drop at will. Output formats: everything `sne.io.write_cloud` writes, with
the same layout; text columns of integer-valued float properties are decided per chunk
(the values are the same, `255` may read `255.0` in another chunk).
"""
from __future__ import annotations

import contextlib
import dataclasses
import math
import mmap
import os
import struct
import warnings
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ._common import NORMAL_NAMES, PCD_NORMAL_NAMES, CloudFileError, ext_of, normal_fields, open_check, reader_errors

__all__ = ["CHUNK_ROWS", "Chunk", "Source", "count_hint", "open_source", "open_writer", "STREAM_READ", "STREAM_WRITE"]

CHUNK_ROWS = 1 << 20
_TEXT_BLOCK = 32 << 20  # bytes of text parsed at a time
STREAM_READ = (".npy", ".ply", ".las", ".laz", ".xyz", ".pcd")  # out of core (PCD: binary); the rest read whole
STREAM_WRITE = (".xyz", ".normals", ".npy", ".ply", ".pcd", ".las", ".laz")


@dataclasses.dataclass
class Chunk:
    """Rows `start .. start + m` of a cloud."""

    start: int
    xyz: np.ndarray  #: (m, 3) float64
    props: dict  #: name -> (m,) or (m, C), stored dtype
    raw: np.ndarray | None = None  #: (m,) LAS point records (LAS input), for exact pass-through

    def __len__(self) -> int:
        return int(self.xyz.shape[0])


class Source:
    """A point cloud file read in chunks. `n`: rows (None for text until one pass has
    counted them); `meta`: what `write_cloud(..., like=)` would reuse; `streamed`: False
    when the file had to be read whole; `ranged`: `chunks` can start at any row without
    reading the rows before it (fixed-size records: memory-mapped arrays, LAS/LAZ), so
    separate processes can each read a row range of the file (sne.distributed)."""

    streamed = True
    ranged = False

    def __init__(self, path, meta: dict, n: int | None):
        self.path, self.meta, self.n = Path(path), meta, n

    def chunks(self, rows: int = CHUNK_ROWS, properties: bool = True, start: int = 0,
               stop: int | None = None) -> Iterator[Chunk]:
        """Chunks of at most `rows` rows from row `start` to `stop` (default the end);
        a `start` other than 0 only where `ranged`."""
        raise NotImplementedError

    def size_hint(self) -> int:
        """Rows, or an estimate from the file size (text before its first pass)."""
        return int(self.n)

    def header_bounds(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The coordinates' bounds `(3,)` lo, hi (float64) as the file's header states
        them, when it does (LAS), else None. A claim, to be checked against the data."""
        return None

    def close(self) -> None:
        pass


def open_source(path) -> Source:
    """The `Source` for `path` (format from the extension); header problems raise the
    same one-line `CloudFileError`s as `sne.io.read_cloud`."""
    ext = ext_of(path)
    with reader_errors(path, ext):
        if ext == ".npy":
            return _npy_source(path)
        if ext == ".ply":
            return _ply_source(path)
        if ext in (".las", ".laz"):
            return _LasSource(path)
        if ext == ".xyz":
            return _TextSource(path)
        if ext == ".pcd":
            return _pcd_source(path)
    return _WholeSource(path)


def count_hint(path) -> int | None:
    """The point count from the header alone (text: estimated from the first MB; None for a
    format whose count needs more, or a file that does not parse): never reads the points."""
    ext = ext_of(path)
    try:
        with reader_errors(path, ext):
            if ext == ".npy":
                from .npy import _header

                with open_check(path, ".npy") as fh:
                    shape = _header(path, fh)[0]
                return int(shape[0]) if shape else None
            if ext == ".ply":
                from . import ply

                elements = ply._parse_header(path, _read_head(path, ".ply"))[1]
                vertex = next((e for e in elements if e.name == "vertex"), None)
                return None if vertex is None else int(vertex.count)
            if ext in (".las", ".laz"):
                from . import las

                with las._laspy().open(str(path)) as reader:
                    return int(reader.header.point_count)
            if ext == ".xyz":
                return _TextSource(path).size_hint()
    except (ValueError, OSError):
        return None
    return None


# --------------------------------------------------------------------------- sources


class _MapSource(Source):
    """A structured (or plain 2-D) array memory-mapped from the file."""

    ranged = True

    def __init__(self, path, meta, arr: np.ndarray, xyz_fields, prop_fields):
        super().__init__(path, meta, int(arr.shape[0]))
        self.arr, self.xyz_fields, self.prop_fields = arr, xyz_fields, prop_fields

    def chunks(self, rows=CHUNK_ROWS, properties=True, start=0, stop=None):
        stop = self.n if stop is None else min(int(stop), self.n)
        for s in range(int(start), stop, rows):
            part = self.arr[s:min(s + rows, stop)]
            if self.xyz_fields is None:  # plain (N, 3) / (N, 6)
                xyz = np.array(part[:, :3], dtype=np.float64)
            else:
                xyz = np.stack([np.asarray(part[f], dtype=np.float64) for f in self.xyz_fields], axis=1)
            props = {}
            if properties:
                for f in self.prop_fields:
                    v = part[f]
                    props[f] = np.array(v, dtype=v.dtype.newbyteorder("=") if v.dtype.byteorder not in "=|" else v.dtype)
            yield Chunk(s, xyz, props)

    def close(self) -> None:
        mm = getattr(self.arr, "_mmap", None)
        self.arr = None
        if mm is not None:
            with contextlib.suppress(BufferError, ValueError):
                mm.close()


def _npy_source(path) -> Source:
    from .npy import _header

    with open_check(path, ".npy") as fh:
        shape, fortran, dtype = _header(path, fh)
        start = fh.tell()
        size = fh.seek(0, 2)
    if dtype.hasobject:
        raise CloudFileError(f"{path}: .npy holds Python objects (pickled data is never loaded)")
    if dtype.itemsize == 0 or any(d < 0 for d in shape):
        raise CloudFileError(f"{path}: .npy header has shape {shape} of dtype {dtype}: not a point array")
    need = math.prod(shape) * dtype.itemsize
    if need != size - start:
        what = "truncated" if need > size - start else f"{size - start - need} bytes after the array"
        raise CloudFileError(f"{path}: .npy header says shape {shape} of {dtype} ({need} bytes), "
                             f"the file holds {size - start} ({what})")
    if math.prod(shape) == 0:
        raise CloudFileError(f"{path}: empty point cloud (0 points)")
    arr = np.memmap(path, dtype=dtype, mode="r", offset=start, shape=shape, order="F" if fortran else "C")
    meta = {"format": ".npy"}
    if dtype.names:
        if arr.ndim != 1:
            raise CloudFileError(f"{path}: expected a 1-D structured array, got shape {arr.shape}")
        names = list(dtype.names)
        for f in ("x", "y", "z"):
            if f not in names:
                raise CloudFileError(f"{path}: no {f!r} field among the per-point fields {names}")
        for f in names:
            base = dtype[f].base
            if base.kind not in "biuf" or base.names or (f in ("x", "y", "z") and dtype[f].shape):
                raise CloudFileError(f"{path}: field {f!r} has dtype {dtype[f]}; expected real numbers "
                                     "(x, y, z one per point)")
        used = {"x", "y", "z", *(normal_fields(dtype, NORMAL_NAMES) or ())}
        meta["point_dtype"] = np.result_type(*(dtype[f] for f in ("x", "y", "z")))
        return _MapSource(path, meta, arr, ("x", "y", "z"), [f for f in names if f not in used and f != "_"])
    if arr.ndim != 2 or arr.shape[1] not in (3, 6) or dtype.kind not in "biuf":
        raise CloudFileError(f"{path}: expected an (N, 3) or (N, 6) real array, got shape {arr.shape} dtype {dtype}")
    meta["point_dtype"] = dtype
    return _MapSource(path, meta, arr, None, [])


def _read_head(path, what: str, limit: int = 1 << 24) -> bytes:
    """The file's first bytes, up to and including the line after b"end_header" (PLY)."""
    with open_check(path, what) as fh:
        raw = b""
        while len(raw) < limit:
            block = fh.read(1 << 16)
            if not block:
                break
            raw += block
            end = raw.find(b"end_header")
            if end >= 0 and raw.find(b"\n", end) >= 0:
                break
        return raw


def _ply_source(path) -> Source:
    from . import ply

    head = _read_head(path, ".ply")
    if not head.strip():
        raise CloudFileError(f"{path}: empty .ply file")
    size = os.path.getsize(path)
    fmt, elements, comments, obj_info, body = ply._parse_header(path, head)
    ply._check_sizes(path, fmt, elements, size - body)
    vertex = elements[0] if elements else None
    if (vertex is None or vertex.name != "vertex" or len(elements) != 1
            or any(p.len_code for p in vertex.properties) or vertex.count == 0):
        return _WholeSource(path)  # faces, lists, no vertex first: the in-memory reader says what is wrong
    props = {p.name: p for p in vertex.properties}
    for f in ("x", "y", "z"):
        if f not in props:
            raise CloudFileError(f"{path}: no {f!r} property in the PLY vertex element (properties: {list(props)})")
    used = {"x", "y", "z"} | (set(NORMAL_NAMES) if all(f in props for f in NORMAL_NAMES) else set())
    meta = {"format": ".ply", "text": fmt == "ascii", "byte_order": ply._FORMATS[fmt] or "=", "comments": comments,
            "obj_info": obj_info, "other_elements": [], "n_input": vertex.count, "list_len_types": {},
            "point_dtype": np.result_type(*(np.dtype(props[f].code) for f in ("x", "y", "z")))}
    prop_fields = [p.name for p in vertex.properties if p.name not in used]
    if fmt == "ascii":
        dt = np.dtype([(p.name, p.code) for p in vertex.properties])
        first_line = head.count(b"\n", 0, body) + 1
        return _TextSource(path, meta=meta, n=vertex.count, body=body, first_line=first_line, dtype=dt,
                           prop_fields=prop_fields)
    bo = ply._FORMATS[fmt]
    dt = np.dtype([(p.name, bo + p.code) for p in vertex.properties])
    end = body + vertex.count * dt.itemsize
    if end != size:
        if end > size:
            raise CloudFileError(f"{path}: truncated binary PLY: element 'vertex' needs {vertex.count * dt.itemsize} "
                                 f"bytes, {size - body} left")
        raise CloudFileError(f"{path}: binary PLY has {size - end} bytes after the last element the header declares "
                             f"({vertex.count} vertex): more rows than the header says?")
    arr = np.memmap(path, dtype=dt, mode="r", offset=body, shape=(vertex.count,))
    return _MapSource(path, meta, arr, ("x", "y", "z"), prop_fields)


def _pcd_source(path) -> Source:
    """Binary PCD memory-mapped; ascii and binary_compressed PCD, or anything odd, go to
    the in-memory reader (which also says what is wrong)."""
    from . import pcd

    with open_check(path, ".pcd") as fh:
        head = fh.read(1 << 20)
        size = fh.seek(0, 2)
    try:
        header, pos, _ = pcd._parse_header(path, head)
        data_kind, _, _, npts, dtype = pcd._layout(path, header)
    except CloudFileError:
        return _WholeSource(path)
    names = list(dtype.names)
    if (data_kind != "binary" or npts == 0 or size - pos != npts * dtype.itemsize
            or any(f not in names or dtype[f].shape for f in ("x", "y", "z"))):
        return _WholeSource(path)
    arr = np.memmap(path, dtype=dtype, mode="r", offset=pos, shape=(npts,))
    used = {"x", "y", "z", *(normal_fields(dtype, PCD_NORMAL_NAMES) or ())}  # as the in-memory reader picks them
    meta = {"format": ".pcd", "data": "binary", "viewpoint": header.get("VIEWPOINT"),
            "point_dtype": np.result_type(*(dtype[f] for f in ("x", "y", "z")))}
    return _MapSource(path, meta, arr, ("x", "y", "z"), [f for f in names if f not in used and not f.startswith("_")])


class _TextSource(Source):
    """Whitespace-separated rows (.xyz, or an ASCII PLY's vertex rows with `dtype`)."""

    def __init__(self, path, meta=None, n=None, body=0, first_line=1, dtype=None, prop_fields=()):
        super().__init__(path, meta or {"format": ".xyz"}, n)
        self.body, self.first_line, self.dtype, self.prop_fields = body, first_line, dtype, list(prop_fields)
        self.ncols: int | None = None
        with open_check(path, self.meta["format"]):
            pass

    def size_hint(self) -> int:
        if self.n is not None:
            return int(self.n)
        size = os.path.getsize(self.path)
        with open(self.path, "rb") as fh:
            sample = fh.read(1 << 20)
        rows = max(sample.count(b"\n"), 1)
        return int(size / (len(sample) / rows)) if sample else 0

    def _blocks(self) -> Iterator[tuple[int, bytes]]:
        """(first line number, bytes of whole lines)."""
        line = self.first_line
        with open(self.path, "rb") as fh:
            fh.seek(self.body)
            rest = b""
            while True:
                block = fh.read(_TEXT_BLOCK)
                if not block:
                    if rest:
                        yield line, rest
                    return
                block = rest + block
                cut = block.rfind(b"\n")
                if cut < 0:
                    rest = block
                    continue
                text, rest = block[:cut + 1], block[cut + 1:]
                yield line, text
                line += text.count(b"\n")

    def _parse(self, line: int, text: bytes) -> np.ndarray | None:
        from . import text as tx

        if self.dtype is not None:  # ASCII PLY: a structured row per line
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", UserWarning)
                    arr = np.loadtxt(tx.iter_lines(self.path, text, line), dtype=self.dtype, comments=None, ndmin=1)
            except ValueError as exc:
                raise CloudFileError(f"{self.path}: ASCII PLY element 'vertex' (from line {line}): "
                                     f"{str(exc).splitlines()[0][:200]}") from None
            return arr if arr.size else None
        if not text.strip():
            return None
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)
                table = np.loadtxt(tx.iter_lines(self.path, text, line), dtype=np.float64, comments="#", ndmin=2)
        except ValueError:
            tx._diagnose_table(self.path, text, ".xyz", line, self.ncols)
            raise CloudFileError(f"{self.path}: cannot parse the .xyz data") from None
        if table.size == 0:
            return None
        if self.ncols is None:
            if table.shape[1] < 3:
                raise CloudFileError(f"{self.path}: {table.shape[1]} columns, expected at least 3 (x y z)")
            self.ncols = table.shape[1]
        elif table.shape[1] != self.ncols:
            tx._diagnose_table(self.path, text, ".xyz", line, self.ncols)
            raise CloudFileError(f"{self.path}: {table.shape[1]} columns, expected {self.ncols}")
        return table

    def chunks(self, rows=CHUNK_ROWS, properties=True, start=0, stop=None):
        assert start == 0 and stop is None, "not a ranged source"
        start, pending, have = 0, [], 0
        for line, text in self._blocks():
            t = self._parse(line, text)
            if t is None:
                continue
            pending.append(t)
            have += t.shape[0]
            while have >= rows:
                table = np.concatenate(pending) if len(pending) > 1 else pending[0]
                yield self._chunk(start, table[:rows], properties)
                start += rows
                pending, have = [table[rows:]], table.shape[0] - rows
        if have:
            yield self._chunk(start, np.concatenate(pending) if len(pending) > 1 else pending[0], properties)
            start += have
        if self.dtype is not None and start != self.n:
            raise CloudFileError(f"{self.path}: PLY header says {self.n} vertex rows, found {start} "
                                 "(truncated, or more rows than the header says?)")
        if start == 0:
            raise CloudFileError(f"{self.path}: empty .xyz file (no data rows)")
        self.n = start

    def _chunk(self, start, table, properties) -> Chunk:
        if self.dtype is not None:
            xyz = np.stack([np.asarray(table[f], dtype=np.float64) for f in ("x", "y", "z")], axis=1)
            props = {f: np.ascontiguousarray(table[f]) for f in self.prop_fields} if properties else {}
            return Chunk(start, xyz, props)
        xyz = np.ascontiguousarray(table[:, :3])
        props = {f"col{c}": np.ascontiguousarray(table[:, c]) for c in range(3, table.shape[1])} if properties else {}
        return Chunk(start, xyz, props)


class _LasSource(Source):
    """laspy's chunked reader, after `sne.io.las`'s header checks."""

    ranged = True  # LasReader.seek: a record offset in LAS, the chunk table in LAZ

    def __init__(self, path):
        from . import las

        self._laspy = laspy = las._laspy()
        with open_check(path, Path(path).suffix) as fh:
            head = fh.read(375)
            size = fh.seek(0, 2)
            raw = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) if size else b""
        try:
            count = las._check_header(path, head, size, raw)
        finally:
            if isinstance(raw, mmap.mmap):
                raw.close()
        with laspy.open(str(path)) as reader:
            header = reader.header
            if header.point_count != count:
                raise CloudFileError(f"{path}: LAS header point count {header.point_count} != {count}")
            rec_len = struct.unpack_from("<H", head, 105)[0]
            if header.point_format.size != rec_len:
                raise CloudFileError(f"{path}: LAS point records are {rec_len} bytes, but the point format and "
                                     f"extra-bytes VLR describe {header.point_format.size}")
            if header.version.minor >= 4 and header.number_of_evlrs and reader.evlrs is None:
                reader.read_evlrs()
            if reader.evlrs is not None:
                header.evlrs = reader.evlrs
        if count == 0:
            raise CloudFileError(f"{path}: empty point cloud (0 points)")
        names = list(header.point_format.dimension_names)
        self.skip = {"X", "Y", "Z"} | (set(NORMAL_NAMES) if all(f in names for f in NORMAL_NAMES) else set())
        self.names = [f for f in names if f not in self.skip]
        super().__init__(path, {"format": Path(path).suffix.lower(), "las_header": header,
                                "point_dtype": np.dtype(np.float64)}, int(count))

    def header_bounds(self):
        header = self.meta["las_header"]
        return np.asarray(header.mins, dtype=np.float64).copy(), np.asarray(header.maxs, dtype=np.float64).copy()

    def chunks(self, rows=CHUNK_ROWS, properties=True, start=0, stop=None):
        stop = self.n if stop is None else min(int(stop), self.n)
        start = int(start)
        try:
            with self._laspy.open(str(self.path)) as reader:
                if start:
                    reader.seek(start)
                while start < stop:
                    c = reader.read_points(min(rows, stop - start))
                    m = len(c)
                    if m == 0:
                        break
                    xyz = np.stack([np.asarray(c.x, dtype=np.float64), np.asarray(c.y, dtype=np.float64),
                                    np.asarray(c.z, dtype=np.float64)], axis=1)
                    props = {f: np.array(c[f]) for f in self.names} if properties else {}
                    yield Chunk(start, xyz, props, np.array(c.array) if properties else None)
                    start += m
        except self._laspy.errors.LaspyException as exc:
            raise CloudFileError(f"{self.path}: cannot read LAS/LAZ: {str(exc)[:200]}") from None
        if start != stop:
            raise CloudFileError(f"{self.path}: LAS header says {self.n} points, the file holds {start} or more "
                                 "(truncated or wrong count?)")


class _WholeSource(Source):
    """The in-memory reader's cloud, served in chunks (formats with no streaming reader)."""

    streamed = False

    def __init__(self, path):
        from . import read_cloud

        self.cloud = read_cloud(path, allow_invalid=True)
        meta = {k: v for k, v in self.cloud.meta.items() if k not in ("las_record", "las_points")}
        meta["other_elements"] = []
        super().__init__(path, meta, len(self.cloud))

    def chunks(self, rows=CHUNK_ROWS, properties=True, start=0, stop=None):
        assert start == 0 and stop is None, "not a ranged source"
        c = self.cloud
        for s in range(0, self.n, rows):
            props = {k: v[s:s + rows] for k, v in c.properties.items()} if properties else {}
            yield Chunk(s, c.points[s:s + rows], props)

    def close(self) -> None:
        self.cloud = None


# --------------------------------------------------------------------------- writers


class ChunkWriter:
    """Writes chunks plus normals, in order, into the open binary file `fh`; `close()`
    finishes the file (the caller's atomic_write then renames it into place)."""

    def __init__(self, path, fh, source: Source, n: int, lo: np.ndarray, hi: np.ndarray):
        self.path, self.fh, self.meta, self.n = Path(path), fh, dict(source.meta), int(n)
        self.lo, self.hi = lo, hi
        self.written = 0

    def write(self, chunk: Chunk, normals: np.ndarray) -> None:
        self._write(chunk, np.asarray(normals, dtype=np.float32))
        self.written += len(chunk)

    def close(self) -> None:
        if self.written != self.n:
            raise RuntimeError(f"{self.path}: wrote {self.written} of {self.n} rows")  # pragma: no cover
        self._close()

    def _write(self, chunk, normals):
        raise NotImplementedError

    def _close(self) -> None:
        pass


def open_writer(path, fh, source: Source, n: int, lo, hi) -> ChunkWriter:
    """The writer for `path`'s extension. `n`: rows in all; `lo`, `hi`: `(3,)` float64
    bounds of the finite coordinates (LAS scales and offsets)."""
    ext = ext_of(path)
    cls = {".xyz": _XyzWriter, ".normals": _NormalsWriter, ".npy": _NpyWriter, ".ply": _PlyWriter,
           ".pcd": _PcdWriter, ".las": _LasWriter, ".laz": _LasWriter}.get(ext)
    if cls is None:
        raise ValueError(f"{path}: unsupported output extension {ext or '(none)'!r}; supported: {', '.join(STREAM_WRITE)}")
    return cls(path, fh, source, n, np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64))


class _XyzWriter(ChunkWriter):
    def _write(self, chunk, normals):
        from ._common import float_fmt
        from .text import format_rows, property_columns

        xyz = chunk.xyz
        cols = [xyz[:, 0], xyz[:, 1], xyz[:, 2]]
        fmts = [float_fmt(xyz.dtype)] * 3
        pcols, pfmts = property_columns(self.path, chunk.props, skip={"x", "y", "z", *NORMAL_NAMES})
        cols += pcols + [normals[:, 0], normals[:, 1], normals[:, 2]]
        fmts += pfmts + ["%.6f"] * 3
        for text in format_rows(cols, fmts):
            self.fh.write(text)


class _NormalsWriter(ChunkWriter):
    def _write(self, chunk, normals):
        from .text import format_rows

        for text in format_rows([normals[:, 0], normals[:, 1], normals[:, 2]], ["%.6f"] * 3):
            self.fh.write(text)


class _NpyWriter(ChunkWriter):
    """`(N, 6)` float64 without properties, else the structured array `write_cloud` writes."""

    dtype = None

    def _write(self, chunk, normals):
        from ._common import structured

        if chunk.props:
            arr = structured(self.path, chunk.xyz, normals, chunk.props, np.dtype(np.float64), NORMAL_NAMES)
        else:
            arr = np.concatenate([chunk.xyz, normals.astype(np.float64)], axis=1)
        if self.dtype is None:
            self.dtype = arr.dtype
            shape = (self.n,) if arr.dtype.names else (self.n, 6)
            header = {"descr": np.lib.format.dtype_to_descr(arr.dtype), "fortran_order": False, "shape": shape}
            try:
                np.lib.format.write_array_header_1_0(self.fh, header)
            except ValueError:  # a header over 64 KiB (many fields)
                np.lib.format.write_array_header_2_0(self.fh, header)
        elif arr.dtype != self.dtype:
            raise ValueError(f"{self.path}: the properties' types changed between chunks ({arr.dtype} != {self.dtype})")
        self.fh.write(np.ascontiguousarray(arr).tobytes())


class _PlyWriter(ChunkWriter):
    codes = None

    def _write(self, chunk, normals):
        from . import ply

        meta = dict(self.meta)
        if meta.get("format") != ".ply":
            meta = {"point_dtype": np.dtype(np.float64)}
        e = ply._vertex_element(self.path, chunk.xyz, normals, chunk.props, meta)
        codes = [(p.name, p.code, p.len_code) for p in e.properties]
        text = bool(meta.get("text", False))
        bo = ">" if meta.get("byte_order") == ">" else "<"
        if self.codes is None:
            self.codes = codes
            fmt = "ascii" if text else ("binary_little_endian" if bo == "<" else "binary_big_endian")
            whole = ply.PlyElement("vertex", self.n, e.properties)
            self.fh.write(ply._header(fmt, [whole], meta.get("comments", []), meta.get("obj_info", [])))
        elif codes != self.codes:
            raise ValueError(f"{self.path}: the PLY property types changed between chunks (64-bit integers "
                             "beyond 32 bits?)")
        if text:
            ply._write_ascii(self.fh, e)
        else:
            ply._write_binary(self.fh, e, bo)


class _PcdWriter(ChunkWriter):
    dtype = None

    def _write(self, chunk, normals):
        from ._common import float_fmt, point_dtype, structured
        from .pcd import header_fields
        from .text import format_rows

        meta = self.meta if self.meta.get("format") == ".pcd" else {}
        data = structured(self.path, chunk.xyz, normals, chunk.props, point_dtype(chunk.xyz, meta), PCD_NORMAL_NAMES)
        ascii_ = meta.get("data") == "ascii"
        if self.dtype is None:
            self.dtype = data.dtype
            names, sizes, types, counts = header_fields(self.path, data.dtype)
            vp = meta.get("viewpoint") or ["0", "0", "0", "1", "0", "0", "0"]
            self.fh.write((
                "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
                f"FIELDS {' '.join(names)}\nSIZE {' '.join(sizes)}\nTYPE {' '.join(types)}\nCOUNT {' '.join(counts)}\n"
                f"WIDTH {self.n}\nHEIGHT 1\nVIEWPOINT {' '.join(vp)}\nPOINTS {self.n}\n"
                f"DATA {'ascii' if ascii_ else 'binary'}\n").encode())
        elif data.dtype != self.dtype:
            raise ValueError(f"{self.path}: the properties' types changed between chunks")
        if not ascii_:
            self.fh.write(data.tobytes())
            return
        cols, fmts = [], []
        for name in data.dtype.names:
            v, dt = data[name], data.dtype[name].base
            fmt = float_fmt(dt) if dt.kind == "f" else "%d"
            for c in range(v.shape[1] if v.ndim == 2 else 1):
                cols.append(v[:, c] if v.ndim == 2 else v)
                fmts.append(fmt)
        for text in format_rows(cols, fmts):
            self.fh.write(text)


class _LasWriter(ChunkWriter):
    """laspy's chunked writer; LAS input records pass through bit for bit (coordinates as
    their original integers when the scales and offsets still fit)."""

    writer = None

    def _open(self, chunk):
        from . import las

        laspy = self._laspy = las._laspy()
        ext = self.path.suffix.lower()
        like = self.meta.get("las_header")
        if like is not None:
            header, extra = las._header_like(laspy, like, ext)
        else:
            header, extra = laspy.LasHeader(point_format=3, version="1.2"), []
        box = np.stack([self.lo, self.hi])
        if like is None or not las._fits(box, np.asarray(header.scales), np.asarray(header.offsets)):
            las.set_scales(header, self.lo, self.hi)
        self.same_xyz = like is not None and np.array_equal(header.scales, like.scales) \
            and np.array_equal(header.offsets, like.offsets)
        las.add_extra_dims(laspy, header, extra, self.path, chunk.props, with_normals=True)
        self.header = header
        self.writer = laspy.open(self.fh, mode="w", header=header, do_compress=(ext == ".laz"), closefd=False)

    def _write(self, chunk, normals):
        if self.writer is None:
            self._open(chunk)
        laspy, header = self._laspy, self.header
        m = len(chunk)
        arr = np.zeros(m, dtype=header.point_format.dtype())
        raw = chunk.raw
        if raw is not None:
            for name in raw.dtype.names:
                if name in arr.dtype.names and arr.dtype[name] == raw.dtype[name]:
                    arr[name] = raw[name]
        record = laspy.ScaleAwarePointRecord(arr, header.point_format, header.scales, header.offsets)
        if raw is None or not self.same_xyz:
            record.x, record.y, record.z = chunk.xyz[:, 0], chunk.xyz[:, 1], chunk.xyz[:, 2]
        for k, v in chunk.props.items():
            if k in ("X", "Y", "Z", "x", "y", "z") or k in NORMAL_NAMES:
                continue
            if raw is not None and k in raw.dtype.names:
                continue  # passed through above, bit for bit
            try:
                record[k] = v
            except (ValueError, TypeError, OverflowError) as exc:
                raise ValueError(f"{self.path}: LAS dimension {k!r}: {exc}") from None
        for i, nn in enumerate(NORMAL_NAMES):
            record[nn] = normals[:, i]
        try:
            self.writer.write_points(record)
        except laspy.errors.LaspyException as exc:
            raise ValueError(f"{self.path}: cannot write {self.path.suffix}: {exc}") from None

    def _close(self) -> None:
        if self.writer is not None:
            self.writer.close()
