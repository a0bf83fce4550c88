"""sne.io on files that lie (issue 9 section 2): header counts, extra rows, bad headers, one error type."""
from __future__ import annotations

import struct
import tracemalloc

import numpy as np
import pytest

from sne import io as sio


def _peak(fn):
    tracemalloc.start()
    try:
        fn()
    finally:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    return peak


def _raises_clean(path, match):
    with pytest.raises(sio.CloudFileError, match=match) as ei:
        sio.read_cloud(path)
    msg = str(ei.value)
    assert str(path) in msg and "\n" not in msg
    return msg


PLY_HEAD = "ply\nformat {fmt} 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"


@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian"])
def test_ply_huge_face_count_is_refused_before_allocating(tmp_path, fmt):
    # Old reader: plyfile allocated ~17 GB over minutes for this 1 KB file.
    body = b"0 0 0\n1 0 0\n0 1 0\n" if fmt == "ascii" else np.zeros(9, "<f4").tobytes()
    head = PLY_HEAD.format(fmt=fmt) + "element face 2147483647\nproperty list uchar int vertex_indices\nend_header\n"
    f = tmp_path / "lie.ply"
    f.write_bytes(head.encode() + body + b"\0" * 900)
    peak = _peak(lambda: _raises_clean(f, "2147483647 face.*need at least"))
    assert peak < 1 << 20


def test_binary_ply_with_more_rows_than_declared_is_an_error(tmp_path):
    # Old reader: 1500 declared, 2000 stored -> 1500 points, no warning (ASCII was an error).
    pts = np.arange(6000, dtype="<f4")
    f = tmp_path / "more.ply"
    f.write_bytes(PLY_HEAD.format(fmt="binary_little_endian").replace("vertex 3", "vertex 1500").encode()
                  + b"end_header\n" + pts.tobytes())
    _raises_clean(f, r"6000 bytes after the last element.*1500 vertex")


@pytest.mark.parametrize(
    "lines,match",
    [
        ("WIDTH 2\nHEIGHT 1\nPOINTS -1\n", r"POINTS must be an integer >= 0"),  # old: read everything
        ("WIDTH 3\nHEIGHT 1\nPOINTS 2\n", r"POINTS 2 is not WIDTH 3 x HEIGHT 1"),
        ("WIDTH -2\nHEIGHT -1\n", r"WIDTH must be an integer >= 0"),
        ("WIDTH 100000000000\nHEIGHT 1\nPOINTS 100000000000\n", r"need 1200000000000 bytes of data, found 24"),
    ],
)
def test_pcd_counts(tmp_path, lines, match):
    f = tmp_path / "c.pcd"
    head = "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n" + lines + "DATA binary\n"
    f.write_bytes(head.encode() + np.zeros(6, "<f4").tobytes())
    peak = _peak(lambda: _raises_clean(f, match))
    assert peak < 1 << 20


def test_pcd_count_zero_is_a_clean_error(tmp_path):
    # Old reader: DTypePromotionError traceback.
    f = tmp_path / "z.pcd"
    f.write_text("FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 0 1\nWIDTH 1\nPOINTS 1\nDATA ascii\n1 2\n")
    _raises_clean(f, "COUNT must be an integer >= 1")


def test_pcd_binary_with_extra_data_is_an_error(tmp_path):
    f = tmp_path / "x.pcd"
    head = "FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 2\nPOINTS 2\nDATA binary\n"
    f.write_bytes(head.encode() + np.zeros(9, "<f4").tobytes())
    _raises_clean(f, "data beyond its POINTS")


def _npy(header: str, body: bytes = b"") -> bytes:
    h = header.encode("latin1")
    pad = 64 - (10 + len(h) + 1) % 64
    h = h + b" " * pad + b"\n"
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(h)) + h + body


@pytest.mark.parametrize(
    "header,match",
    [
        # old reader: MemoryError "Unable to allocate ..."
        ("{'descr': '<f8', 'fortran_order': False, 'shape': (100000000000000, 3), }", "truncated"),
        # old reader: OverflowError / ValueError from the shape
        ("{'descr': '<f8', 'fortran_order': False, 'shape': (99999999999999999999999999999, 3), }", "truncated"),
        # old reader: SyntaxError / TokenError from the header literal
        ("{'descr': '<f8', 'fortran_order': False, 'shape': (3, 3", "bad header"),
        ("{'descr': '<f8', 'fortran_order': False, 'shape': (3, 3), '''", "bad header"),
        ("{'descr': '<f8', 'fortran_order': False, 'shape': (-2, -3), }", "negative dimension"),
        ("{'descr': '|O', 'fortran_order': False, 'shape': (2, 3), }", "Python objects"),
        ("{'descr': '<c16', 'fortran_order': False, 'shape': (1, 3), }", "real array"),
    ],
)
def test_corrupt_npy_headers(tmp_path, header, match):
    f = tmp_path / "h.npy"
    f.write_bytes(_npy(header, np.zeros(6).tobytes() if "c16" not in header else np.zeros(3, "c16").tobytes()))
    peak = _peak(lambda: _raises_clean(f, match))
    assert peak < 1 << 20


def test_npy_with_trailing_bytes_is_an_error(tmp_path):
    f = tmp_path / "t.npy"
    np.save(f, np.zeros((4, 3)))
    f.write_bytes(f.read_bytes() + b"\0" * 24)
    _raises_clean(f, "24 bytes after the array")


def test_vertical_tab_does_not_split_xyz_rows(tmp_path):
    # Old reader (str.splitlines): "1 2 3\x0b4 5 6" became two rows.
    f = tmp_path / "vt.xyz"
    f.write_bytes(b"1 2 3\x0b4 5 6\n7 8 9 1 1 1\r\n")
    c = sio.read_cloud(f)
    assert len(c) == 2
    np.testing.assert_array_equal(c.points, [[1, 2, 3], [7, 8, 9]])
    f.write_bytes(b"1 2 3\x0c\n4 5 6\x1c\n")
    assert len(sio.read_cloud(f)) == 2
    f.write_bytes(b"1 2 3\r4 5 6\n")
    _raises_clean(f, "carriage return inside a line")


def test_every_reader_failure_is_one_error_type(tmp_path):
    bad = {
        "a.xyz": b"1 2 3\n\xff\xfe 2 3\n",
        "b.ply": b"ply\nformat ascii 1.0\nelement vertex 1\nproperty floatt x\nend_header\n1\n",
        "c.ply": b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty list uchar float x\nend_header\n\x05",
        "d.pcd": b"FIELDS x y z\nSIZE 4 4 3\nTYPE F F F\nPOINTS 1\nDATA binary\n123456789012",
        "e.npy": b"\x93NUMPY\x01\x00\xff\xff{",
        "f.ply": b"ply\nformat ascii 1.0\nelement vertex 1\nproperty uchar x\nproperty uchar y\nproperty uchar z\n"
                 b"end_header\n300 1 2\n",
        "g.las": b"LASF" + b"\0" * 300,
        "h.pcd": b"FIELDS x y z\nSIZE 4 4 4\nTYPE U U U\nPOINTS 1\nDATA ascii\n1.5 2 3\n",
    }
    for name, data in bad.items():
        f = tmp_path / name
        f.write_bytes(data)
        with pytest.raises(sio.CloudFileError) as ei:
            sio.read_cloud(f)
        assert str(f) in str(ei.value) and "\n" not in str(ei.value), (name, str(ei.value))
    with pytest.raises(FileNotFoundError, match="missing.ply"):
        sio.read_cloud(tmp_path / "missing.ply")


def test_reader_net_turns_a_stray_exception_into_cloudfileerror(tmp_path, monkeypatch):
    from sne.io import ply

    def boom(path, raw):
        raise OverflowError("int too large")

    monkeypatch.setattr(ply, "read_elements", boom)
    (tmp_path / "a.ply").write_bytes(b"ply\n")
    with pytest.raises(sio.CloudFileError, match=r"a\.ply: cannot read the \.ply file \(OverflowError"):
        sio.read_cloud(tmp_path / "a.ply")


@pytest.mark.parametrize("field", ["chunk_size", "item_size"])
def test_corrupt_laszip_vlr_is_refused_before_lazrs(tmp_path, field):
    """lazrs sizes its buffers from the laszip VLR without checking it: a corrupt chunk size
    (found by bench/fuzz_io.py) made it abort the whole process on a 206 GB allocation."""
    pytest.importorskip("lazrs")
    good = tmp_path / "good.laz"
    sio.write_cloud(good, np.random.default_rng(0).random((300, 3)))
    raw = bytearray(good.read_bytes())
    pos = raw.find(b"laszip encoded") - 2  # the VLR header starts 2 bytes before its user id
    assert pos > 0
    body = pos + 54
    if field == "chunk_size":
        struct.pack_into("<I", raw, body + 12, 4127245136)
        match = "chunk size"
    else:
        size, = struct.unpack_from("<H", raw, body + 34 + 2)
        struct.pack_into("<H", raw, body + 34 + 2, size + 7)
        match = "items"
    bad = tmp_path / "bad.laz"
    bad.write_bytes(bytes(raw))
    _raises_clean(bad, match)
