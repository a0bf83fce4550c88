"""Tiles streamed from a file (sne.tiles.estimate_normals_file, sne.io.stream): PCA
identical to the in-memory run for every streamed input format, input order and every
property kept, the same bytes as the in-memory writers, the memory budget choosing the
tiling, temporary files gone after a failure or Ctrl-C, --resume doing only missing
tiles, and the model close to its in-memory result."""
from __future__ import annotations

import os

import numpy as np
import pytest

import sne
from sne import io as sio
from sne import tiles
from sne.cli import main
from sne.io import stream
from sne.tiles import TileError, estimate_normals_file

UTM = np.array([512345.0, 4512345.0, 231.0])


def terrain(n=6000, seed=0):
    """A wavy terrain 60 x 40 of uneven density, in an order unrelated to space."""
    rng = np.random.default_rng(seed)
    xy = np.c_[60.0 * rng.random(n) ** 2, 40.0 * rng.random(n)]
    z = np.sin(xy[:, 0] / 5.0) * 2.0 + np.cos(xy[:, 1] / 4.0) + rng.normal(0.0, 0.02, n)
    return np.c_[xy, z] + UTM


def write_input(path, pts):
    """`pts` in `path`'s format with an integer and a float property (.xyz: one column)."""
    n = len(pts)
    ext = path.suffix
    if ext == ".xyz":
        np.savetxt(path, np.c_[pts, np.arange(n) % 7], fmt="%.4f")
    elif ext == ".npy":
        arr = np.empty(n, dtype=[("x", "f8"), ("y", "f8"), ("z", "f8"), ("label", "i4"), ("w", "f4")])
        arr["x"], arr["y"], arr["z"] = pts.T
        arr["label"], arr["w"] = np.arange(n) % 7, np.linspace(0, 1, n)
        np.save(path, arr)
    else:
        props = {"label": (np.arange(n) % 7).astype(np.uint8), "w": np.linspace(0, 1, n).astype(np.float32)}
        sio.write_cloud(path, pts, properties=props)
    return path


@pytest.fixture(scope="module")
def pts():
    return terrain()


@pytest.mark.parametrize("ext", [".npy", ".ply", ".las", ".xyz", ".pcd"])
def test_file_tiles_pca_identical_order_and_properties_kept(tmp_path, pts, ext):
    src = write_input(tmp_path / f"in{ext}", pts)
    cloud = sio.read_cloud(src)
    ref = sne.estimate_normals(cloud.points, method="pca", k=20)
    out = tmp_path / "out.ply"
    info = estimate_normals_file(src, out, "pca", 20, tile_size=12.0)
    assert info["tiled"] and info["n_tiles"] >= 8 and info["halo_points"] > 0
    assert info["streamed"]
    got = sio.read_cloud(out)
    assert np.array_equal(got.normals, ref)
    assert np.array_equal(got.points, cloud.points)  # input order
    assert list(got.properties) == list(cloud.properties)
    for name, v in cloud.properties.items():
        assert np.array_equal(got.properties[name], v), name
    assert sorted(os.listdir(tmp_path)) == sorted([src.name, "out.ply"])  # no temporary files left


@pytest.mark.parametrize("ext", [".ply", ".npy", ".pcd", ".xyz", ".normals"])
def test_streamed_output_is_the_in_memory_writers_bytes(tmp_path, pts, ext, monkeypatch):
    """Written in chunks of 1000 rows: byte for byte what write_cloud writes in one go."""
    monkeypatch.setattr(tiles, "_FILE_CHUNK", 1000)
    src = write_input(tmp_path / "in.ply", pts)
    cloud = sio.read_cloud(src)
    ref = sne.estimate_normals(cloud.points, method="pca", k=16)
    sio.write_cloud(tmp_path / f"whole{ext}", cloud.points, ref, like=cloud)
    estimate_normals_file(src, tmp_path / f"tiled{ext}", "pca", 16, tile_size=15.0)
    assert (tmp_path / f"tiled{ext}").read_bytes() == (tmp_path / f"whole{ext}").read_bytes()


def test_las_to_las_keeps_records_and_header(tmp_path, pts, monkeypatch):
    monkeypatch.setattr(tiles, "_FILE_CHUNK", 1000)
    src = write_input(tmp_path / "in.las", pts)
    cloud = sio.read_cloud(src)
    ref = sne.estimate_normals(cloud.points, method="pca", k=16)
    estimate_normals_file(src, tmp_path / "out.las", "pca", 16, tile_size=15.0)
    got = sio.read_cloud(tmp_path / "out.las")
    assert np.array_equal(got.normals, ref) and np.array_equal(got.points, cloud.points)
    assert np.array_equal(got.meta["las_record"][["X", "Y", "Z", "intensity"]],
                          cloud.meta["las_record"][["X", "Y", "Z", "intensity"]])
    assert np.array_equal(got.meta["las_header"].scales, cloud.meta["las_header"].scales)
    for name in ("label", "w"):
        assert np.array_equal(got.properties[name], cloud.properties[name])


def test_stream_reader_chunks_equal_the_in_memory_reader(tmp_path, pts):
    for ext in (".npy", ".ply", ".las", ".xyz"):
        src = write_input(tmp_path / f"c{ext}", pts)
        cloud = sio.read_cloud(src)
        s = stream.open_source(src)
        parts = list(s.chunks(777))
        s.close()
        assert [c.start for c in parts] == list(range(0, len(pts), 777))
        assert np.array_equal(np.concatenate([c.xyz for c in parts]), cloud.points)
        for name, v in cloud.properties.items():
            assert np.array_equal(np.concatenate([c.props[name] for c in parts]), v), (ext, name)
        assert stream.count_hint(src) == (len(pts) if ext != ".xyz" else stream.count_hint(src))
    assert stream.count_hint(tmp_path / "c.las") == len(pts) and stream.count_hint(tmp_path / "nothing.las") is None
    text = tmp_path / "ascii.ply"
    sio.write_cloud(text, pts, properties={"label": np.arange(len(pts), dtype=np.int32)},
                    like=sio.Cloud(pts, meta={"format": ".ply", "text": True}))
    s = stream.open_source(text)
    assert np.array_equal(np.concatenate([c.xyz for c in s.chunks(500)]), sio.read_cloud(text).points)


def test_memory_limit_chooses_the_tiling(tmp_path, pts, monkeypatch):
    src = write_input(tmp_path / "in.npy", pts)
    ref = sne.estimate_normals(sio.read_cloud(src).points, method="pca", k=20)
    info = estimate_normals_file(src, tmp_path / "a.npy", "pca", 20, memory_limit="4G")
    assert not info["tiled"]
    monkeypatch.setattr(tiles, "_MIN_TILE_POINTS", 500)
    info = estimate_normals_file(src, tmp_path / "b.npy", "pca", 20, memory_limit="1M")
    assert info["tiled"] and info["n_tiles"] >= 4
    for name in ("a.npy", "b.npy"):
        assert np.array_equal(np.load(tmp_path / name)[["nx", "ny", "nz"]].tolist(), ref.tolist())
    pcd = write_input(tmp_path / "in.pcd", sio.read_cloud(src).points)  # read whole, once, then estimated whole
    info = estimate_normals_file(pcd, tmp_path / "p.npy", "pca", 20, memory_limit="4G")
    assert not info["tiled"] and np.array_equal(np.load(tmp_path / "p.npy")[["nx", "ny", "nz"]].tolist(), ref.tolist())
    with pytest.raises(ValueError, match="memory_limit"):
        estimate_normals_file(src, tmp_path / "c.npy", "pca", memory_limit="lots")


def test_invalid_rows_keep_their_place(tmp_path, pts):
    bad = pts.copy()
    bad[[5, 100]] = np.nan
    np.save(tmp_path / "in.npy", bad)
    with pytest.raises(ValueError, match="point 5 has NaN or inf coordinates"):
        estimate_normals_file(tmp_path / "in.npy", tmp_path / "out.npy", "pca", tile_size=12.0)
    assert not (tmp_path / "out.npy").exists()
    info = estimate_normals_file(tmp_path / "in.npy", tmp_path / "out.npy", "pca", tile_size=12.0, drop_invalid=True)
    ref = sne.estimate_normals(bad, method="pca", drop_invalid=True)
    got = np.load(tmp_path / "out.npy")
    assert info["n_invalid"] == 2 and np.array_equal(got[:, 3:], ref, equal_nan=True)
    assert np.array_equal(got[:, :3], bad, equal_nan=True)


@pytest.mark.parametrize("error", [RuntimeError, KeyboardInterrupt])
def test_temporary_files_removed_on_failure_and_ctrl_c(tmp_path, pts, monkeypatch, error):
    src = write_input(tmp_path / "in.npy", pts)
    calls = []
    real = tiles._classical_tile

    def fail_third(*a, **kw):
        calls.append(1)
        if len(calls) == 3:
            raise error("bad tile")
        return real(*a, **kw)

    monkeypatch.setattr(tiles, "_classical_tile", fail_third)
    with pytest.raises(TileError if error is RuntimeError else KeyboardInterrupt) as exc:
        estimate_normals_file(src, tmp_path / "out.ply", "pca", tile_size=12.0)
    if error is RuntimeError:
        assert "tile 3/" in str(exc.value) and "bad tile" in str(exc.value)
    assert os.listdir(tmp_path) == ["in.npy"]


def test_resume_does_only_the_missing_tiles(tmp_path, pts, monkeypatch):
    src = write_input(tmp_path / "in.las", pts)
    ref_out = tmp_path / "ref.ply"
    estimate_normals_file(src, ref_out, "pca", tile_size=12.0)
    resume = tmp_path / "resume"
    calls = []
    real = tiles._classical_tile

    def counting(*a, **kw):
        calls.append(1)
        if fail and len(calls) == 4:
            raise RuntimeError("interrupted")
        return real(*a, **kw)

    monkeypatch.setattr(tiles, "_classical_tile", counting)
    fail = True
    with pytest.raises(TileError):
        estimate_normals_file(src, tmp_path / "out.ply", "pca", tile_size=12.0, resume=resume)
    assert len(os.listdir(resume / "parts")) == 3 and not (tmp_path / "out.ply").exists()
    fail, calls[:] = False, []
    info = estimate_normals_file(src, tmp_path / "out.ply", "pca", tile_size=12.0, resume=resume)
    assert info["tiles_resumed"] == 3 and len(calls) == info["n_tiles"] - 3
    assert (tmp_path / "out.ply").read_bytes() == ref_out.read_bytes()
    assert not resume.exists()  # emptied (and removed) on success
    fail, calls[:] = True, []
    with pytest.raises(TileError):
        estimate_normals_file(src, tmp_path / "o2.ply", "pca", tile_size=12.0, resume=resume)
    with pytest.raises(ValueError, match="another input or other options"):
        estimate_normals_file(src, tmp_path / "o2.ply", "pca", tile_size=10.0, resume=resume)


def test_model_file_tiles_close_to_in_memory(tmp_path):
    rng = np.random.default_rng(2)
    xy = rng.random((4000, 2)) * 8.0
    pts = np.c_[xy, np.sin(xy[:, 0] / 1.5) + 0.5 * np.cos(xy[:, 1] / 2.0)] + UTM
    np.save(tmp_path / "in.npy", pts)
    ref = sne.estimate_normals(pts, threads=2)
    info = estimate_normals_file(tmp_path / "in.npy", tmp_path / "out.npy", tile_size=4.0, threads=2)
    got = np.load(tmp_path / "out.npy")[:, 3:]
    assert info["n_tiles"] == 4 and info["n_patches"] > 0
    ang = np.degrees(np.arccos(np.clip(np.abs(np.sum(ref.astype(np.float64) * got, axis=1)), 0.0, 1.0)))
    assert np.sqrt(np.mean(ang**2)) < 2.0 and np.mean(ang < 3.0) > 0.97


def test_cli_memory_limit_and_errors(tmp_path, pts, capsys, monkeypatch):
    src = write_input(tmp_path / "in.las", pts)
    monkeypatch.setattr(tiles, "_MIN_TILE_POINTS", 1000)
    assert main(["estimate", str(src), "-o", str(tmp_path / "a.las"), "--method", "pca", "--memory-limit", "1M"]) == 0
    err = capsys.readouterr().err
    assert "sne estimate: tile 1/" in err and "ETA" in err and "tiles (halo up to" in err
    assert main(["estimate", str(src), "-o", str(tmp_path / "b.las"), "--method", "pca", "-q"]) == 0
    assert capsys.readouterr().err == ""
    a, b = sio.read_cloud(tmp_path / "a.las"), sio.read_cloud(tmp_path / "b.las")
    assert np.array_equal(a.normals, b.normals) and np.array_equal(a.points, b.points)
    assert main(["estimate", str(src), "-o", str(tmp_path / "c.las"), "--memory-limit", "much"]) == 2
    assert "--memory-limit: expected bytes" in capsys.readouterr().err


def test_cli_dask_without_distributed_says_what_to_install(tmp_path, pts, capsys, monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "distributed" else real(name, *a))
    src = write_input(tmp_path / "in.npy", pts)
    assert main(["estimate", str(src), "-o", str(tmp_path / "o.ply"), "--dask", "local:2"]) == 2
    assert "pip install 'sne[dask]'" in capsys.readouterr().err


@pytest.mark.parametrize("lie", ["exact", "wider", "narrower"])
def test_las_header_bounds_are_checked(tmp_path, pts, lie, monkeypatch):
    """LAS input skips the bounds pass and uses the header's bounds; a header that states
    the wrong bounds is caught by the bucketing pass, and the points are bucketed again:
    the output is the in-memory run's either way."""
    import struct

    src = write_input(tmp_path / "in.las", pts)
    ref = sio.read_cloud(src).points
    if lie != "exact":
        raw = bytearray(src.read_bytes())
        # LAS 1.x header: max x, min x, max y, min y, max z, min z (float64) at byte 179.
        vals = list(struct.unpack_from("<6d", raw, 179))
        d = 5.0 if lie == "wider" else -0.5
        vals = [v + d if i % 2 == 0 else v - d for i, v in enumerate(vals)]
        struct.pack_into("<6d", raw, 179, *vals)
        src.write_bytes(bytes(raw))
    passes = []
    real = tiles._bounds_pass
    monkeypatch.setattr(tiles, "_bounds_pass", lambda *a, **kw: passes.append(1) or real(*a, **kw))
    buckets = []
    real_bucket = tiles._bucket_pass
    monkeypatch.setattr(tiles, "_bucket_pass", lambda *a, **kw: buckets.append(1) or real_bucket(*a, **kw))
    out = tmp_path / "out.npy"
    estimate_normals_file(src, out, "pca", tile_size=12.0)
    whole = sne.estimate_normals(ref, method="pca")
    got = sio.read_cloud(out)
    assert passes == [] and len(buckets) == (1 if lie == "exact" else 2)
    assert np.array_equal(got.points, ref) and np.array_equal(got.normals, whole)


def test_sliver_tile_at_the_edge_loads_only_its_neighbourhood(tmp_path):
    """A tile holding a handful of points (a wall overhanging the terrain's edge) guesses
    its first halo from the typical tile's density, not its own: its own would be wider
    than the cloud, and the first pass would load everything. PCA stays identical."""
    rng = np.random.default_rng(3)
    ground = np.c_[48.0 * rng.random((8000, 2)), 0.05 * rng.standard_normal(8000)]
    wall = np.c_[np.full(12, 48.3), 20.0 + rng.random(12), 3.0 * rng.random(12)]
    pts = np.concatenate([ground, wall]) + UTM
    src = tmp_path / "in.npy"
    np.save(src, pts)
    reports = []
    estimate_normals_file(src, tmp_path / "out.npy", "pca", 16, tile_size=12.0, progress=reports.append)
    sliver = [r for r in reports if r.n_interior == 12]
    assert len(sliver) == 1
    assert sliver[0].n_halo < 1000  # its neighbourhood (a few metres of terrain), not the 8000-point cloud
    assert np.array_equal(np.load(tmp_path / "out.npy")[:, 3:], sne.estimate_normals(pts, method="pca", k=16))


@pytest.mark.parametrize("data", ["binary", "ascii"])
def test_pcd_binary_is_memory_mapped_ascii_read_whole(tmp_path, pts, data):
    """Binary PCD streams (memory-mapped) with padding, a COUNT 3 field and input normals;
    ascii PCD is read whole (still tiled). Both: PCA identical, every property kept."""
    n = len(pts)
    rows = [f"{x:.4f} {y:.4f} {z:.4f} 0 0 1 {i % 5} {i % 3} {i % 7} {i % 11} 0 0.5"
            for i, (x, y, z) in enumerate(pts)]
    head = ("VERSION 0.7\nFIELDS x y z normal_x normal_y normal_z label rgb3 _ w\n"
            "SIZE 8 8 8 4 4 4 4 1 4 4\nTYPE F F F F F F U U F F\nCOUNT 1 1 1 1 1 1 1 3 1 1\n"
            f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n")
    src = tmp_path / "in.pcd"
    if data == "ascii":
        src.write_text(head + "\n".join(rows) + "\n")
    else:
        dt = np.dtype([("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4"),
                       ("label", "<u4"), ("rgb3", "u1", (3,)), ("_", "<f4"), ("w", "<f4")])
        rec = np.zeros(n, dtype=dt)
        rec["x"], rec["y"], rec["z"] = pts.T
        rec["nz"], rec["label"], rec["w"] = 1.0, np.arange(n) % 5, 0.5
        rec["rgb3"] = np.c_[np.arange(n) % 3, np.arange(n) % 7, np.arange(n) % 11]
        src.write_bytes(head.encode() + rec.tobytes())
    cloud = sio.read_cloud(src)
    ref = sne.estimate_normals(cloud.points, method="pca", k=20)
    out = tmp_path / "out.pcd"
    info = estimate_normals_file(src, out, "pca", 20, tile_size=12.0)
    assert info["tiled"] and info["streamed"] == (data == "binary")
    got = sio.read_cloud(out)
    assert np.array_equal(got.normals, ref) and np.array_equal(got.points, cloud.points)
    assert list(got.properties) == list(cloud.properties) == ["label", "rgb3", "w"]
    for name, v in cloud.properties.items():
        assert np.array_equal(got.properties[name], v), name
    whole = tmp_path / "whole.pcd"
    sio.write_cloud(whole, cloud.points, ref, like=cloud)
    assert out.read_bytes() == whole.read_bytes()


def _towards(points, normals, sensor):
    """NumPy reference: each normal turned towards its sensor ((3,) or (N, 3)), float64."""
    dot = np.sum(normals.astype(np.float64) * (sensor - points), axis=1)
    return np.where((dot < 0)[:, None], -normals, normals)


@pytest.mark.parametrize("tile_size", [None, 12.0])
def test_file_tiles_turn_normals_towards_a_viewpoint(tmp_path, pts, tile_size):
    src = write_input(tmp_path / "in.las", pts)
    cloud = sio.read_cloud(src)
    ref = sne.estimate_normals(cloud.points, method="pca", k=20)
    vp = UTM + np.array([30.0, 20.0, 50.0])
    info = estimate_normals_file(src, tmp_path / "o.las", "pca", 20, tile_size=tile_size, orient="viewpoint",
                                 viewpoint=vp)
    assert info["orient"] == "viewpoint" and info["tiled"] == (tile_size is not None)
    got = sio.read_cloud(tmp_path / "o.las")
    assert np.array_equal(got.normals, _towards(cloud.points, ref, vp).astype(np.float32))
    assert (np.sum(got.normals * (vp - got.points), axis=1) >= 0).all()
    assert np.array_equal(got.properties["label"], cloud.properties["label"])


def test_file_tiles_turn_normals_towards_per_point_sensor_fields(tmp_path, pts):
    # Two stations, each point with its own: PLY sensor_x/y/z properties, kept in the output.
    n = len(pts)
    station = np.where((np.arange(n) % 2 == 0)[:, None], UTM + [0.0, 0.0, 30.0], UTM + [60.0, 40.0, -30.0])
    props = {"sensor_x": station[:, 0], "sensor_y": station[:, 1], "sensor_z": station[:, 2]}
    path = tmp_path / "in.ply"
    sio.write_cloud(path, pts, properties=props)
    ref = sne.estimate_normals(pts, method="pca", k=20)
    info = estimate_normals_file(path, tmp_path / "o.ply", "pca", 20, tile_size=12.0, orient="viewpoint")
    got = sio.read_cloud(tmp_path / "o.ply")
    assert info["n_tiles"] >= 8
    assert np.array_equal(got.normals, _towards(pts, ref, station).astype(np.float32))
    assert np.array_equal(got.properties["sensor_z"], station[:, 2])
    # the in-memory orientation agrees wherever the sign is not a grazing-angle call
    mem = sne.orient_normals(pts, ref, method="viewpoint", viewpoint=station)
    cos = np.abs(np.sum(ref * (station - pts), axis=1)) / np.linalg.norm(station - pts, axis=1)
    assert np.array_equal(np.sign(np.sum(mem * got.normals, axis=1))[cos > 1e-4], np.ones(np.sum(cos > 1e-4)))


def test_file_tiles_viewpoint_errors(tmp_path, pts, capsys):
    src = write_input(tmp_path / "in.las", pts)
    with pytest.raises(ValueError, match="has no sensor position fields"):
        estimate_normals_file(src, tmp_path / "a.las", "pca", 20, tile_size=12.0, orient="viewpoint")
    with pytest.raises(ValueError, match="one sensor position"):
        estimate_normals_file(src, tmp_path / "a.las", "pca", 20, orient="viewpoint", viewpoint=np.zeros((2, 3)))
    with pytest.raises(ValueError, match="with orient='viewpoint' or 'auto' only"):
        estimate_normals_file(src, tmp_path / "a.las", "pca", 20, viewpoint=UTM)
    # a sensor field NaN at a point that has a normal: one line, no output
    n = len(pts)
    sz = np.full(n, UTM[2] + 30.0)
    sz[4321] = np.nan
    path = tmp_path / "nan.ply"
    sio.write_cloud(path, pts, properties={"sensor_x": np.full(n, UTM[0]), "sensor_y": np.full(n, UTM[1]),
                                           "sensor_z": sz})
    with pytest.raises(ValueError, match="NaN/inf at 1 point.*first at row 4321"):
        estimate_normals_file(path, tmp_path / "b.ply", "pca", 20, tile_size=12.0, orient="viewpoint")
    assert not (tmp_path / "b.ply").exists()
    assert main(["estimate", str(path), "-o", str(tmp_path / "c.ply"), "--method", "pca", "--tile-size", "12",
                 "--orient", "viewpoint"]) == 2
    err = capsys.readouterr().err
    assert "first at row 4321" in err and "--drop-invalid" not in err and "Traceback" not in err
    assert not (tmp_path / "c.ply").exists()


def test_cli_tiles_orient_towards_the_sensor(tmp_path, pts, capsys):
    src = write_input(tmp_path / "in.las", pts)
    vp = UTM + np.array([30.0, 20.0, 50.0])
    out = tmp_path / "o.las"
    assert main(["estimate", str(src), "-o", str(out), "--method", "pca", "--tile-size", "12", "--orient",
                 "--viewpoint", *map(str, vp)]) == 0
    assert "oriented (viewpoint)" in capsys.readouterr().err
    got = sio.read_cloud(out)
    assert (np.sum(got.normals * (vp - got.points), axis=1) >= 0).all()
    # the graph on tiles (sne.orient_tiles): a terrain is one sheet, all its normals to one side
    assert main(["estimate", str(src), "-o", str(tmp_path / "m.las"), "--method", "pca", "--tile-size", "12",
                 "--orient", "mst"]) == 0
    assert "oriented (mst)" in capsys.readouterr().err
    z = sio.read_cloud(tmp_path / "m.las").normals[:, 2]
    assert (z > 0).all() or (z < 0).all()


def test_pcd_viewpoint_header_orients_in_memory_and_on_tiles(tmp_path, pts, capsys):
    # A PCD's VIEWPOINT (not the default origin) is the sensor when nothing else gives one.
    vp = UTM + np.array([30.0, 20.0, 50.0])
    rows = [f"{x:.4f} {y:.4f} {z:.4f}" for x, y, z in pts]
    head = ("VERSION 0.7\nFIELDS x y z\nSIZE 8 8 8\nTYPE F F F\nCOUNT 1 1 1\n"
            f"WIDTH {len(pts)}\nHEIGHT 1\nVIEWPOINT {vp[0]} {vp[1]} {vp[2]} 1 0 0 0\nPOINTS {len(pts)}\nDATA ascii\n")
    src = tmp_path / "in.pcd"
    src.write_text(head + "\n".join(rows) + "\n")
    info = estimate_normals_file(src, tmp_path / "t.ply", "pca", 20, tile_size=12.0, orient="viewpoint")
    assert info["orient"] == "viewpoint" and info["tiled"]
    for out in (tmp_path / "t.ply", tmp_path / "m.ply"):
        if out.name == "m.ply":
            assert main(["estimate", str(src), "-o", str(out), "--method", "pca", "--orient", "viewpoint", "-q"]) == 0
        got = sio.read_cloud(out)
        assert (np.sum(got.normals * (vp - got.points), axis=1) >= 0).all()
