"""sne.io: round trips for every format and errors on bad files."""
from __future__ import annotations

import importlib.util

import numpy as np
import pytest

from sne import io as sio


@pytest.fixture
def cloud():
    rng = np.random.default_rng(0)
    n = 257
    pts = rng.normal(size=(n, 3)) * 10
    nrm = rng.normal(size=(n, 3)).astype(np.float32)
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    props = {"intensity": rng.integers(0, 60000, n).astype(np.uint16), "quality": rng.random(n).astype(np.float32)}
    return pts, nrm, props


def test_pcpnet_text_round_trip(tmp_path, cloud):
    pts, nrm, _ = cloud
    sio.write_xyz(tmp_path / "a.xyz", pts)
    sio.write_normals(tmp_path / "a.normals", nrm)
    sio.write_pidx(tmp_path / "a.pidx", np.arange(0, 257, 7))
    sio.write_curv(tmp_path / "a.curv", pts[:, :2])
    np.testing.assert_allclose(sio.read_xyz(tmp_path / "a.xyz"), pts, atol=1e-5)
    np.testing.assert_allclose(sio.read_normals(tmp_path / "a.normals"), nrm, atol=1e-6)
    np.testing.assert_array_equal(sio.read_pidx(tmp_path / "a.pidx"), np.arange(0, 257, 7))
    np.testing.assert_allclose(sio.read_curv(tmp_path / "a.curv"), pts[:, :2], atol=1e-5)
    # read_cloud never reads the sibling .normals (issue 9: a stale one blocked every read); sne eval
    # reads ground truth on purpose with read_normals.
    c = sio.read_cloud(tmp_path / "a.xyz")
    assert c.normals is None and not c.properties


def test_text_reader_comments_blank_lines_extra_columns(tmp_path):
    (tmp_path / "c.xyz").write_text("# header\n1 2 3 9\n\n4 5 6 9  # trailing\n")
    np.testing.assert_array_equal(sio.read_xyz(tmp_path / "c.xyz"), [[1, 2, 3], [4, 5, 6]])
    c = sio.read_cloud(tmp_path / "c.xyz")
    np.testing.assert_array_equal(c.properties["col3"], [9, 9])


@pytest.mark.parametrize("ext", [".xyz", ".npy", ".ply", ".pcd"])
def test_cloud_round_trip(tmp_path, cloud, ext):
    pts, nrm, props = cloud
    f = tmp_path / f"a{ext}"
    sio.write_cloud(f, pts, nrm, props)
    c = sio.read_cloud(f)
    assert c.points.dtype == np.float64 and c.points.shape == pts.shape
    np.testing.assert_allclose(c.points, pts, rtol=1e-15 if ext != ".xyz" else 1e-14)
    if ext == ".xyz":
        # .xyz columns past x y z are never interpreted: properties, then nx ny nz, all as columns.
        cols = [c.properties[f"col{i}"] for i in range(3, 3 + len(props) + 3)]
        for k, v in zip(props.values(), cols[: len(props)]):
            np.testing.assert_allclose(v, k, rtol=1e-7)
        np.testing.assert_allclose(np.stack(cols[len(props):], axis=1), nrm, atol=1e-6)
        return
    np.testing.assert_allclose(c.normals, nrm, atol=1e-6)
    if ext in (".ply", ".pcd", ".npy"):
        assert list(c.properties) == list(props)
        for k, v in props.items():
            assert c.properties[k].dtype == v.dtype
            np.testing.assert_array_equal(c.properties[k], v)
    # Without normals.
    sio.write_cloud(f, pts, None, props)
    assert sio.read_cloud(f).normals is None


@pytest.mark.parametrize("ext,key,value", [(".ply", "text", True), (".pcd", "data", "ascii")])
def test_ascii_variants_and_like(tmp_path, cloud, ext, key, value):
    pts, nrm, props = cloud
    sio.write_cloud(tmp_path / f"a{ext}", pts.astype(np.float32), nrm, props)
    c = sio.read_cloud(tmp_path / f"a{ext}")
    assert c.meta["point_dtype"] == np.float32
    c.meta[key] = value
    new = -c.normals
    sio.write_cloud(tmp_path / f"b{ext}", c.points, new, like=c)  # keeps properties, overwrites normals
    raw = (tmp_path / f"b{ext}").read_bytes()
    assert b"ascii" in raw[:400]
    d = sio.read_cloud(tmp_path / f"b{ext}")
    assert d.meta["point_dtype"] == np.float32
    np.testing.assert_allclose(d.points, pts.astype(np.float32))
    np.testing.assert_allclose(d.normals, new, atol=1e-7)
    for k, v in props.items():
        np.testing.assert_array_equal(d.properties[k], v)


def test_ply_keeps_faces_and_overwrites_normals(tmp_path):
    from plyfile import PlyData, PlyElement

    v = np.array([(0, 0, 0, 0.0, 1.0, 0.0, 7), (1, 0, 0, 0.0, 1.0, 0.0, 8), (0, 1, 0, 0.0, 1.0, 0.0, 9)],
                 dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("nx", "f4"), ("ny", "f4"), ("nz", "f4"), ("red", "u1")])
    f = np.array([([0, 1, 2],)], dtype=[("vertex_indices", "i4", (3,))])
    PlyData([PlyElement.describe(v, "vertex"), PlyElement.describe(f, "face")]).write(str(tmp_path / "m.ply"))
    c = sio.read_cloud(tmp_path / "m.ply")
    np.testing.assert_array_equal(c.normals, [[0, 1, 0]] * 3)
    sio.write_cloud(tmp_path / "o.ply", c.points, np.tile([0, 0, 1], (3, 1)), like=c)
    ply = PlyData.read(str(tmp_path / "o.ply"))
    names = [p.name for p in ply["vertex"].properties]
    assert names.count("nx") == 1 and "red" in names
    np.testing.assert_array_equal(ply["vertex"]["nz"], [1, 1, 1])
    np.testing.assert_array_equal(ply["vertex"]["red"], [7, 8, 9])
    assert len(ply["face"].data) == 1


def test_pcd_multi_count_field_and_padding(tmp_path):
    header = (
        "VERSION 0.7\nFIELDS x y z _ hist\nSIZE 4 4 4 1 2\nTYPE F F F U U\nCOUNT 1 1 1 2 3\n"
        "WIDTH 2\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 2\nDATA ascii\n"
    )
    (tmp_path / "h.pcd").write_text(header + "1 2 3 0 0 4 5 6\n7 8 9 0 0 1 2 3\n")
    c = sio.read_cloud(tmp_path / "h.pcd")
    np.testing.assert_array_equal(c.points, [[1, 2, 3], [7, 8, 9]])
    assert list(c.properties) == ["hist"]
    np.testing.assert_array_equal(c.properties["hist"], [[4, 5, 6], [1, 2, 3]])
    sio.write_cloud(tmp_path / "h2.pcd", c.points, None, like=c)
    d = sio.read_cloud(tmp_path / "h2.pcd")
    np.testing.assert_array_equal(d.properties["hist"], c.properties["hist"])


@pytest.mark.skipif(importlib.util.find_spec("laspy") is None, reason="laspy not installed")
@pytest.mark.parametrize("ext", [".las", ".laz"])
def test_las_round_trip(tmp_path, cloud, ext):
    import laspy

    if ext == ".laz" and not laspy.LazBackend.detect_available():
        pytest.skip("no LAZ backend (pip install lazrs)")
    pts, nrm, props = cloud
    pts = pts + np.array([500000.0, 4e6, 100.0])
    sio.write_cloud(tmp_path / f"a{ext}", pts, nrm, props)
    c = sio.read_cloud(tmp_path / f"a{ext}")
    np.testing.assert_allclose(c.points, pts, atol=1e-6)
    np.testing.assert_allclose(c.normals, nrm, atol=1e-7)
    np.testing.assert_array_equal(c.properties["intensity"], props["intensity"])
    np.testing.assert_array_equal(c.properties["quality"], props["quality"])
    sio.write_cloud(tmp_path / f"b{ext}", c.points, -c.normals, like=c)
    d = sio.read_cloud(tmp_path / f"b{ext}")
    np.testing.assert_allclose(d.normals, -nrm, atol=1e-7)
    np.testing.assert_array_equal(d.properties["quality"], props["quality"])


def test_normals_output_and_unknown_extension(tmp_path, cloud):
    pts, nrm, _ = cloud
    sio.write_cloud(tmp_path / "o.normals", pts, nrm)
    np.testing.assert_allclose(sio.read_normals(tmp_path / "o.normals"), nrm, atol=1e-6)
    with pytest.raises(ValueError, match="needs normals"):
        sio.write_cloud(tmp_path / "p.normals", pts, None)
    with pytest.raises(ValueError, match=r"'\.obj'.*supported: .xyz"):
        sio.write_cloud(tmp_path / "o.obj", pts, nrm)
    with pytest.raises(ValueError, match=r"'\.txt'"):
        sio.read_cloud(tmp_path / "o.txt")
    with pytest.raises(ValueError, match="normals must have shape"):
        sio.write_cloud(tmp_path / "o.xyz", pts, nrm[:5])
    with pytest.raises(ValueError, match="property 'bad'"):
        sio.write_cloud(tmp_path / "o.ply", pts, nrm, {"bad": np.zeros(3)})


@pytest.mark.parametrize(
    "name,content,match",
    [
        ("t.xyz", "1 2 3\n4 5 6\n7 8\n", r"line 3 has 2 columns, expected 3"),
        ("w.xyz", "1 2\n3 4\n", r"2 columns, expected at least 3"),
        ("n.xyz", "1 2 3\n4 nan 6\n", r"line 2: NaN or inf"),
        ("x.xyz", "1 2 3\n4 x 6\n", r"line 2: not a number 'x'"),
        ("e.xyz", "", "empty"),
        ("e2.xyz", "\n# only a comment\n\n", "empty"),
        ("e.normals", "   \n", "empty"),
        ("n.pcd", "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 2\nHEIGHT 1\nPOINTS 2\nDATA ascii\n1 2 3\n",
         "POINTS 2 with 3 values each, but only 6 bytes"),
        ("b.pcd", "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 2\nHEIGHT 1\nPOINTS 2\nDATA binary\n123",
         "truncated binary PCD"),
        ("c.pcd", "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nPOINTS 1\nDATA binary_compressed\n",
         "not supported"),
        ("h.pcd", "VERSION 0.7\nFIELDS x y z\n", "no DATA line"),
        ("nan.pcd", "FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 2\nDATA ascii\n1 2 3\nnan nan nan\n",
         "point 1 has NaN"),
        ("a.ply", "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2 3\n4 5 6\n",  # noqa: E501
         "3 vertex, which need at least 17 bytes, but only 12"),
        ("z.npy", b"\x93NUMPY garbage", "not a readable .npy"),
    ],
)
def test_bad_files(tmp_path, name, content, match):
    f = tmp_path / name
    f.write_bytes(content if isinstance(content, bytes) else content.encode())
    reader = sio.read_normals if name.endswith(".normals") else sio.read_cloud
    with pytest.raises(sio.CloudFileError, match=match) as ei:
        reader(f)
    assert str(f) in str(ei.value) and "\n" not in str(ei.value)


def test_truncated_binary_ply(tmp_path, cloud):
    pts, nrm, props = cloud
    sio.write_cloud(tmp_path / "a.ply", pts, nrm, props)
    raw = (tmp_path / "a.ply").read_bytes()
    (tmp_path / "t.ply").write_bytes(raw[: len(raw) - 100])
    with pytest.raises(ValueError, match="t.ply"):
        sio.read_cloud(tmp_path / "t.ply")


def test_missing_and_directory(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such file"):
        sio.read_cloud(tmp_path / "none.ply")
    d = tmp_path / "dir.xyz"
    d.mkdir()
    with pytest.raises(IsADirectoryError, match="directory"):
        sio.read_cloud(d)
    with pytest.raises(IsADirectoryError):
        sio.write_cloud(d, np.zeros((2, 3)))


def test_write_is_atomic(tmp_path, cloud, monkeypatch):
    pts, nrm, _ = cloud
    f = tmp_path / "a.xyz"
    sio.write_cloud(f, pts, nrm)
    before = f.read_bytes()

    def failing(columns, fmts):
        yield b"partial line\n"
        raise RuntimeError("disk full")

    monkeypatch.setattr(sio.text, "format_rows", failing)
    with pytest.raises(RuntimeError, match="disk full"):
        sio.write_cloud(f, pts, nrm)
    assert f.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["a.xyz"]
    with pytest.raises(ValueError, match="unsupported dtype"):
        sio.write_cloud(tmp_path / "c.pcd", pts, nrm, {"c": np.zeros(len(pts), dtype=np.complex64)})
    assert not (tmp_path / "c.pcd").exists()


def test_large_text_round_trips_exactly(tmp_path):
    """50k rows through the one text writer and the reader: coordinates come back bit-exact."""
    rng = np.random.default_rng(1)
    pts = rng.random((50000, 3))
    sio.write_cloud(tmp_path / "big.xyz", pts, pts.astype(np.float32))
    c = sio.read_cloud(tmp_path / "big.xyz")
    np.testing.assert_allclose(c.points, pts, rtol=1e-14)


def test_atomic_write_uses_normal_file_permissions(tmp_path):
    import os

    from sne.io import write_xyz

    umask = os.umask(0o022)
    try:
        write_xyz(tmp_path / "p.xyz", np.zeros((2, 3)))
    finally:
        os.umask(umask)
    assert (tmp_path / "p.xyz").stat().st_mode & 0o777 == 0o644


def test_read_cloud_allow_invalid_keeps_nan_rows(tmp_path):
    from sne.io import read_cloud

    pts = np.arange(30, dtype=np.float64).reshape(10, 3)
    pts[4, 1] = np.nan
    np.save(tmp_path / "p.npy", pts)
    with pytest.raises(ValueError, match="point 4 has NaN"):
        read_cloud(tmp_path / "p.npy")
    cloud = read_cloud(tmp_path / "p.npy", allow_invalid=True)
    assert cloud.points.shape == (10, 3) and np.isnan(cloud.points[4, 1])
    with pytest.raises(ValueError):  # the flag does not leak into later reads
        read_cloud(tmp_path / "p.npy")
