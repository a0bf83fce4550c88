"""sne.io keeps the user's columns (issue 9 section 3): .xyz extra columns, PLY lists, NaN normals, LAS headers."""
from __future__ import annotations

import warnings

import numpy as np
import pytest

from sne import io as sio


def test_six_column_xyz_is_xyzrgb_not_normals(tmp_path):
    # Old reader: columns 3-5 became normals and were dropped on output.
    f = tmp_path / "rgb.xyz"
    f.write_text("1.5 2 3 255 0 17\n4 5 6.25 1 2 3\n")
    c = sio.read_cloud(f)
    assert c.normals is None and list(c.properties) == ["col3", "col4", "col5"]
    np.testing.assert_array_equal(c.properties["col3"], [255, 1])
    sio.write_cloud(tmp_path / "o.xyz", c.points, np.array([[0, 0, 1], [0, 1, 0]], np.float32), like=c)
    rows = [ln.split() for ln in (tmp_path / "o.xyz").read_text().splitlines()]
    assert [len(r) for r in rows] == [9, 9]
    assert rows[0][3:6] == ["255", "0", "17"] and rows[1][3:6] == ["1", "2", "3"]  # integers stay integers
    assert [float(v) for v in rows[0][6:]] == [0, 0, 1]


def test_xyz_extra_float_columns_round_trip_exactly(tmp_path):
    v = np.array([0.1, 1e-300, -2.5e17, 1 / 3])
    f = tmp_path / "a.xyz"
    sio.write_cloud(f, np.zeros((4, 3)), None, {"col3": v})
    np.testing.assert_array_equal(sio.read_cloud(f).properties["col3"], v)


def test_stale_sibling_normals_do_not_block_read_cloud(tmp_path):
    # Old reader: "2000 normals for 1000 points" on every later read of cloud.xyz.
    sio.write_xyz(tmp_path / "cloud.xyz", np.zeros((10, 3)))
    sio.write_normals(tmp_path / "cloud.normals", np.zeros((20, 3)))
    c = sio.read_cloud(tmp_path / "cloud.xyz")
    assert len(c) == 10 and c.normals is None
    assert sio.read_normals(tmp_path / "cloud.normals").shape == (20, 3)  # what sne eval reads on purpose


def test_ply_vertex_list_properties_are_kept(tmp_path):
    from plyfile import PlyData, PlyElement

    n = 4
    v = np.empty(n, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("uv", "O"), ("tags", "O"), ("red", "u1")])
    v["x"], v["y"], v["z"], v["red"] = np.arange(n), 0, 1, [5, 6, 7, 8]
    v["uv"] = [np.array([i, i + 0.5], "f4") for i in range(n)]  # uniform: (N, 2)
    v["tags"] = [np.arange(i, dtype="i4") for i in range(n)]  # ragged: object array
    el = PlyElement.describe(v, "vertex", len_types={"uv": "u1", "tags": "u2"}, val_types={"uv": "f4", "tags": "i4"})
    for text in (True, False):
        PlyData([el], text=text).write(str(tmp_path / "l.ply"))
        c = sio.read_cloud(tmp_path / "l.ply")  # old reader: uv and tags silently dropped
        assert list(c.properties) == ["uv", "tags", "red"]
        np.testing.assert_array_equal(c.properties["uv"], np.stack(v["uv"]))
        assert [list(t) for t in c.properties["tags"]] == [list(t) for t in v["tags"]]
        sio.write_cloud(tmp_path / "o.ply", c.points, np.tile([0, 0, 1], (n, 1)), like=c)
        with warnings.catch_warnings():  # plyfile's ASCII reader warns on an empty list row
            warnings.simplefilter("ignore", UserWarning)
            back = PlyData.read(str(tmp_path / "o.ply"))["vertex"]
        assert [p.name for p in back.properties] == ["x", "y", "z", "uv", "tags", "red", "nx", "ny", "nz"]
        assert [list(t) for t in back["tags"]] == [list(t) for t in v["tags"]]
        np.testing.assert_array_equal(np.stack(back["uv"]), np.stack(v["uv"]))


def test_ply_faces_with_mixed_polygon_sizes_are_written_back(tmp_path):
    from plyfile import PlyData, PlyElement

    v = np.array([(0, 0, 0), (1, 0, 0), (0, 1, 0), (1, 1, 0)], dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    f = np.empty(2, dtype=[("vertex_indices", "O")])
    f["vertex_indices"] = [np.array([0, 1, 2], "i4"), np.array([0, 1, 3, 2], "i4")]
    PlyData([PlyElement.describe(v, "vertex"), PlyElement.describe(f, "face")], byte_order=">").write(str(tmp_path / "m.ply"))
    c = sio.read_cloud(tmp_path / "m.ply")
    sio.write_cloud(tmp_path / "o.ply", c.points, np.zeros((4, 3)), like=c)
    back = PlyData.read(str(tmp_path / "o.ply"))
    assert back.byte_order == ">"
    assert [list(r) for r in back["face"]["vertex_indices"]] == [[0, 1, 2], [0, 1, 3, 2]]


def test_nan_normals_in_a_ply_are_kept(tmp_path):
    # Old reader: "normal of point 1 is NaN" with advice to pass --drop-invalid.
    nrm = np.array([[0, 0, 1], [np.nan, np.nan, np.nan], [1, 0, 0]], np.float32)
    sio.write_cloud(tmp_path / "n.ply", np.eye(3), nrm)
    c = sio.read_cloud(tmp_path / "n.ply")
    np.testing.assert_array_equal(c.normals, nrm)


def test_float16_npy_to_ply(tmp_path):
    # Old writer: plyfile's message, naming no file.
    pts = (np.arange(12).reshape(4, 3) / 4).astype(np.float16)
    np.save(tmp_path / "h.npy", pts)
    c = sio.read_cloud(tmp_path / "h.npy")
    sio.write_cloud(tmp_path / "h.ply", c.points, np.zeros((4, 3), np.float32), like=c)
    d = sio.read_cloud(tmp_path / "h.ply")
    assert d.meta["point_dtype"] == np.float32
    np.testing.assert_array_equal(d.points, pts.astype(np.float64))


# --------------------------------------------------------------------------- #
# LAS

laspy = pytest.importorskip("laspy")  # an optional dependency (pip install laspy lazrs); the test extras have it


def _las(tmp_path, name, version, fmt, n=50, extra=(), evlr=False, wkt=True, geokeys=True):
    from laspy.vlrs.known import (
        GeoKeyDirectoryVlr,
        GeoKeyEntryStruct,
        WktCoordinateSystemVlr,
    )

    h = laspy.LasHeader(point_format=fmt, version=version)
    h.scales = np.array([0.001, 0.001, 0.001])
    h.offsets = np.array([512345.0, 5412345.0, 100.0])
    h.system_identifier = "SNE-TEST-SCANNER"
    if extra:
        h.add_extra_dims(list(extra))
    if wkt:
        h.vlrs.append(WktCoordinateSystemVlr('PROJCS["ETRS89 / UTM zone 32N",AUTHORITY["EPSG","25832"]]'))
        if version == "1.4":
            h.global_encoding.wkt = True
    if geokeys:
        g = GeoKeyDirectoryVlr()
        g.geo_keys_header.number_of_keys = 1
        e = GeoKeyEntryStruct()
        e.id, e.tiff_tag_location, e.count, e.value_offset = 3072, 0, 1, 25832
        g.geo_keys = [e]
        h.vlrs.append(g)
    if evlr:
        from laspy.vlrs.vlrlist import VLRList

        h.evlrs = VLRList([laspy.VLR(user_id="SNE_TEST", record_id=42, description="evlr", record_data=b"x" * 70000)])
    las = laspy.LasData(h)
    rng = np.random.default_rng(fmt)
    las.X = rng.integers(0, 10**6, n)
    las.Y = rng.integers(0, 10**6, n)
    las.Z = rng.integers(0, 10**5, n)
    las.intensity = rng.integers(0, 65535, n)
    las.classification = rng.integers(0, 20, n)
    for d in extra:
        shape = (n,) + np.dtype(d.type).shape
        las[d.name] = rng.integers(0, 200, shape).astype(np.dtype(d.type).base)
    path = tmp_path / name
    las.write(str(path))
    return path, las


def _vlr_ids(vlrs):
    return sorted((v.user_id, v.record_id) for v in vlrs)


@pytest.mark.parametrize("version,fmt", [("1.2", 1), ("1.2", 3), ("1.4", 6), ("1.4", 7), ("1.4", 8), ("1.4", 10)])
@pytest.mark.parametrize("out_ext", [".las", ".laz"])
def test_las_header_vlrs_and_extra_bytes_are_kept(tmp_path, version, fmt, out_ext):
    extra = [laspy.ExtraBytesParams("Colors", "3u2"), laspy.ExtraBytesParams("height", "f8")]
    src, las = _las(tmp_path, "in.las", version, fmt, extra=extra, evlr=version == "1.4")
    c = sio.read_cloud(src)
    # Coordinates are float64 X * 0.001 + UTM offset, exactly.
    np.testing.assert_array_equal(c.points[:, 0], las.X * 0.001 + 512345.0)
    assert c.properties["Colors"].shape == (50, 3)
    nrm = np.tile(np.array([0, 0, 1], np.float32), (50, 1))
    out = tmp_path / f"out{out_ext}"
    sio.write_cloud(out, c.points, nrm, like=c)  # old writer: Colors (3 values) stopped the run
    back = laspy.read(str(out))
    h0, h1 = las.header, back.header
    assert (h1.version, h1.point_format.id) == (h0.version, h0.point_format.id)
    np.testing.assert_array_equal(h1.scales, h0.scales)
    np.testing.assert_array_equal(h1.offsets, h0.offsets)
    assert h1.system_identifier == h0.system_identifier
    assert h1.global_encoding.value == h0.global_encoding.value
    want = [i for i in _vlr_ids(h0.vlrs) if i != ("LASF_Spec", 4)]
    assert [i for i in _vlr_ids(h1.vlrs) if i not in (("LASF_Spec", 4), ("laszip encoded", 22204))] == want
    # The CRS records survive with their content (old writer: dropped).
    wkt = [v for v in h1.vlrs if v.record_id == 2112]
    geo = [v for v in h1.vlrs if v.record_id == 34735]
    assert wkt and "EPSG\",\"25832" in wkt[0].string and geo and geo[0].geo_keys[0].value_offset == 25832
    if version == "1.4":
        assert _vlr_ids(back.evlrs) == [("SNE_TEST", 42)] and back.evlrs[0].record_data == b"x" * 70000
    for d in ("X", "Y", "Z", "intensity", "classification", "Colors", "height"):
        np.testing.assert_array_equal(np.asarray(back[d]), np.asarray(las[d]))
    np.testing.assert_array_equal(np.asarray(back["nz"]), 1)


def test_las_unregistered_extra_bytes_are_kept(tmp_path):
    import struct

    src, _ = _las(tmp_path, "p.las", "1.2", 3, n=5, wkt=False, geokeys=False)
    raw = bytearray(src.read_bytes())
    off = struct.unpack_from("<I", raw, 96)[0]
    rl = struct.unpack_from("<H", raw, 105)[0]
    body = raw[off:]
    struct.pack_into("<H", raw, 105, rl + 2)
    src.write_bytes(bytes(raw[:off]) + b"".join(bytes(body[i * rl:(i + 1) * rl]) + bytes([i, 0xAB]) for i in range(5)))
    c = sio.read_cloud(src)
    sio.write_cloud(tmp_path / "o.las", c.points, np.ones((5, 3), np.float32), like=c)
    back = laspy.read(str(tmp_path / "o.las"))
    np.testing.assert_array_equal(np.asarray(back["ExtraBytes"]), [[i, 0xAB] for i in range(5)])


def test_copc_input_drops_only_container_records(tmp_path):
    # laspy cannot write COPC, so the COPC records are made by hand: the info VLR (copc, 1) and the
    # hierarchy EVLR (copc, 1000) on a LAZ 1.4 file, which is what a COPC file is.
    if not laspy.LazBackend.detect_available():
        pytest.skip("no LAZ backend (pip install lazrs)")
    from laspy.vlrs.vlrlist import VLRList

    h = laspy.LasHeader(point_format=6, version="1.4")
    h.scales, h.offsets = np.array([0.001] * 3), np.array([512345.0, 5412345.0, 0.0])
    h.vlrs.append(laspy.VLR(user_id="copc", record_id=1, description="copc info", record_data=b"\0" * 160))
    h.vlrs.append(laspy.VLR(user_id="SNE_KEEP", record_id=7, description="kept", record_data=b"k"))
    h.evlrs = VLRList([laspy.VLR(user_id="copc", record_id=1000, description="hierarchy", record_data=b"\0" * 32)])
    las = laspy.LasData(h)
    las.X, las.Y, las.Z = np.arange(10), np.arange(10), np.arange(10)
    las.write(str(tmp_path / "c.copc.laz"))
    c = sio.read_cloud(tmp_path / "c.copc.laz")
    sio.write_cloud(tmp_path / "o.laz", c.points, np.zeros((10, 3), np.float32), like=c)
    back = laspy.read(str(tmp_path / "o.laz"))
    ids = _vlr_ids(list(back.header.vlrs) + list(back.evlrs or []))
    assert ("SNE_KEEP", 7) in ids and not any(u == "copc" for u, _ in ids)
    np.testing.assert_array_equal(back.X, las.X)


def test_las_scale_0001_utm_coordinates_round_trip_exactly(tmp_path):
    src, las = _las(tmp_path, "u.las", "1.4", 6, n=1000, wkt=False, geokeys=False)
    c = sio.read_cloud(src)
    assert c.points.dtype == np.float64
    sio.write_cloud(tmp_path / "o.las", c.points, np.zeros((1000, 3), np.float32), like=c)
    back = laspy.read(str(tmp_path / "o.las"))
    for a in "XYZ":
        np.testing.assert_array_equal(np.asarray(back[a]), np.asarray(las[a]))
    # And through a plain float64 array (no raw integers to reuse): still exact.
    sio.write_cloud(tmp_path / "p.las", c.points.copy() + 0.0, None, like=sio.Cloud(c.points, None, {}, {
        "las_header": c.meta["las_header"]}))
    np.testing.assert_array_equal(np.asarray(laspy.read(str(tmp_path / "p.las")).X), np.asarray(las.X))
