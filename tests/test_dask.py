"""Tiles on Dask (sne.distributed; optional extra sne[dask], skipped without it): the
result is identical to the one-process tiled run, a tile that fails stops the job naming
the tile and leaves no output, and a worker killed mid-run has its tiles re-run with the
output unchanged."""
from __future__ import annotations

import os
import signal
import threading

import numpy as np
import pytest

distributed = pytest.importorskip("distributed")

from sne import tiles  # noqa: E402
from sne.tiles import TileError, estimate_normals_file  # noqa: E402

UTM = np.array([512345.0, 4512345.0, 231.0])


@pytest.fixture(scope="module")
def client():
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0",
                                  silence_logs=50) as cluster, distributed.Client(cluster) as c:
        yield c


@pytest.fixture(scope="module")
def src(tmp_path_factory):
    rng = np.random.default_rng(4)
    xy = rng.random((4000, 2)) * 8.0
    pts = np.c_[xy, np.sin(xy[:, 0] / 1.5) + 0.5 * np.cos(xy[:, 1] / 2.0) + rng.normal(0, 0.01, 4000)] + UTM
    path = tmp_path_factory.mktemp("dask") / "in.npy"
    np.save(path, pts)
    return path


def _slow_tiles(seconds):
    """Run on every worker: each tile takes `seconds` longer (room to kill a worker mid-run)."""
    import time

    from sne import tiles

    real = getattr(tiles, "_real_classical_tile", tiles._classical_tile)
    tiles._real_classical_tile = real

    def slow(*a, **kw):
        time.sleep(seconds)
        return real(*a, **kw)

    tiles._classical_tile = slow if seconds else real


def _fail_tile(cell):
    from sne import tiles

    real = getattr(tiles, "_real_classical_tile", tiles._classical_tile)
    tiles._real_classical_tile = real

    def fail(grid, t, interior, k, radius, start, frame, *a, **kw):
        if cell is not None and len(interior) and _cell_of(grid.points[interior[0]], frame) == cell:
            raise ValueError("bad data in this tile")
        return real(grid, t, interior, k, radius, start, frame, *a, **kw)

    tiles._classical_tile = fail if cell is not None else real


def _cell_of(p, frame):
    return tuple(np.floor((p[:2].astype(np.float64) * frame.scale + frame.center[:2] - UTM[:2]) / 2.0).astype(int))


@pytest.mark.parametrize("method", ["pca", "sne"])
def test_dask_equals_one_process(tmp_path, src, client, method):
    opts = {"threads": 1} if method == "sne" else {"k": 20}
    size = 4.0 if method == "sne" else 2.0
    one = estimate_normals_file(src, tmp_path / "one.npy", method, tile_size=size, **opts)
    on_dask = estimate_normals_file(src, tmp_path / "dask.npy", method, tile_size=size, client=client, **opts)
    assert one["n_tiles"] == on_dask["n_tiles"] == (4 if method == "sne" else 16)
    assert one["row_ranges"] == 0 and on_dask["row_ranges"] == 4  # the workers read the input, 2 ranges each
    assert (tmp_path / "one.npy").read_bytes() == (tmp_path / "dask.npy").read_bytes()


def test_dask_orients_tiles_as_one_process(tmp_path, src, client, monkeypatch):
    # The graph orientation on tiles (sne.orient_tiles): the sample on the driver, a task
    # per tile on the workers; the same bytes as the one-process run.
    import sne.orient_tiles as ot

    monkeypatch.setattr(ot, "ORIENT_SAMPLE", 1000)
    one = estimate_normals_file(src, tmp_path / "one.npy", "pca", 20, tile_size=2.0, orient="mst", threads=1)
    on_dask = estimate_normals_file(src, tmp_path / "dask.npy", "pca", 20, tile_size=2.0, orient="mst", threads=1,
                                    client=client)
    assert not one["orient_whole"] and one["orient_components"] == on_dask["orient_components"] >= 16
    assert (tmp_path / "one.npy").read_bytes() == (tmp_path / "dask.npy").read_bytes()
    from sne import io as sio

    z = sio.read_cloud(tmp_path / "dask.npy").normals[:, 2]
    assert (z > 0).all() or (z < 0).all()  # one sheet, one side


@pytest.mark.parametrize("ext", [".las", ".laz", ".ply", ".xyz"])
def test_dask_reads_row_ranges_of_the_input(tmp_path, client, ext, monkeypatch):
    """Files that can be read from any row (memory-mapped binary PLY/.npy, LAS/LAZ by
    seeking) are read by the workers, a row range each (bounds, then buckets); text is
    read by the driver. Either way the output equals the one-process run, with the
    input's order and properties; rows with NaN coordinates are kept in place."""
    if ext == ".laz":
        pytest.importorskip("lazrs")
    from sne import io as sio

    monkeypatch.setattr(tiles, "_RANGE_ROWS", 1500)  # 4000 rows: 3 ranges (2 workers: at least 4)
    rng = np.random.default_rng(5)
    xy = rng.random((4000, 2)) * 8.0
    pts = np.c_[xy, np.sin(xy[:, 0] / 1.5) + rng.normal(0, 0.01, 4000)] + UTM
    if ext in (".ply", ".xyz"):
        pts[[7, 2500]] = np.nan  # invalid rows (LAS cannot hold them)
    path = tmp_path / f"in{ext}"
    props = {"label": (np.arange(4000) % 7).astype(np.uint8)}
    if ext == ".xyz":
        np.savetxt(path, pts, fmt="%.4f")
    else:
        sio.write_cloud(path, pts, properties=props)
    out_ext = ".ply" if ext in (".ply", ".xyz") else ext
    kw = {"k": 16, "tile_size": 2.0, "drop_invalid": True}
    one = estimate_normals_file(path, tmp_path / f"one{out_ext}", "pca", **kw)
    on_dask = estimate_normals_file(path, tmp_path / f"dask{out_ext}", "pca", client=client, **kw)
    assert on_dask["row_ranges"] == (0 if ext == ".xyz" else 4) and one["row_ranges"] == 0
    a = sio.read_cloud(tmp_path / f"one{out_ext}", allow_invalid=True)
    b = sio.read_cloud(tmp_path / f"dask{out_ext}", allow_invalid=True)
    assert np.array_equal(a.normals, b.normals, equal_nan=True)
    assert np.array_equal(a.points, b.points, equal_nan=True)
    assert list(a.properties) == list(b.properties)
    assert sorted(os.listdir(tmp_path)) == sorted([path.name, f"one{out_ext}", f"dask{out_ext}"])
    if ext == ".ply":  # without drop_invalid: the first bad row over all ranges is named, nothing written
        with pytest.raises(sio.CloudFileError, match="point 7 has NaN or inf coordinates .2 such points"):
            estimate_normals_file(path, tmp_path / "bad.ply", "pca", k=16, tile_size=2.0, client=client)
        assert not (tmp_path / "bad.ply").exists() and len(os.listdir(tmp_path)) == 3


def test_failing_tile_stops_the_job_naming_it(tmp_path, src, client):
    client.run(_fail_tile, (1, 2))
    try:
        with pytest.raises(TileError, match=r"\(column 1, row 2\): bad data in this tile"):
            estimate_normals_file(src, tmp_path / "out.ply", "pca", tile_size=2.0, client=client)
    finally:
        client.run(_fail_tile, None)
    assert os.listdir(tmp_path) == []  # no output, no work folder


def test_relative_input_path(tmp_path, src, client, monkeypatch):
    """The workers read the input themselves, from their own working folder: a relative
    path is made absolute first."""
    import shutil

    shutil.copy(src, tmp_path / "rel.npy")
    monkeypatch.chdir(tmp_path)
    info = estimate_normals_file("rel.npy", "out.npy", "pca", k=16, tile_size=2.0, client=client)
    estimate_normals_file("rel.npy", "one.npy", "pca", k=16, tile_size=2.0)
    assert info["row_ranges"] == 4 and (tmp_path / "out.npy").read_bytes() == (tmp_path / "one.npy").read_bytes()


def test_a_dask_run_resumes_in_one_process(tmp_path, src, client):
    """The workers' row-range buckets are part of the --resume folder: a Dask run stopped
    by a failing tile finishes in one process, from the same buckets, with the same bytes."""
    ref = tmp_path / "ref.npy"
    estimate_normals_file(src, ref, "pca", tile_size=2.0)
    resume = tmp_path / "resume"
    client.run(_fail_tile, (1, 2))
    try:
        with pytest.raises(TileError):
            estimate_normals_file(src, tmp_path / "out.npy", "pca", tile_size=2.0, client=client, resume=resume)
    finally:
        client.run(_fail_tile, None)
    assert sorted(os.listdir(resume / "cells")) == [f"range{r}.bin" for r in range(4)]
    estimate_normals_file(src, tmp_path / "out.npy", "pca", tile_size=2.0, resume=resume)
    assert (tmp_path / "out.npy").read_bytes() == ref.read_bytes()
    assert not resume.exists()


def test_killed_worker_tiles_are_rerun(tmp_path, src, client):
    ref = tmp_path / "ref.ply"
    estimate_normals_file(src, ref, "pca", tile_size=2.0)
    pids = client.run(os.getpid)
    client.run(_slow_tiles, 0.3)
    killed = []

    def kill_one(report):
        if not killed:  # a tile is done: the other worker is busy with one, kill both's chance
            victim = list(pids.values())[0]
            killed.append(victim)
            threading.Thread(target=os.kill, args=(victim, signal.SIGKILL)).start()

    try:
        info = estimate_normals_file(src, tmp_path / "out.ply", "pca", tile_size=2.0, client=client,
                                     progress=kill_one)
    finally:
        client.wait_for_workers(2, timeout=60)
        client.run(_slow_tiles, 0)
    assert killed and info["n_tiles"] == 16
    assert killed[0] not in client.run(os.getpid).values()  # the nanny started a new worker
    assert (tmp_path / "out.ply").read_bytes() == ref.read_bytes()


def test_connect_local_and_bad_specs():
    from sne.distributed import connect

    with pytest.raises(ValueError, match="positive number of workers"):
        connect("local:zero")
    with pytest.raises(ValueError, match="cannot reach the Dask scheduler"):
        connect("tcp://127.0.0.1:1", timeout="2s")


def test_cli_dask_local(tmp_path, src, capsys):
    from sne.cli import main

    out = tmp_path / "o.npy"
    assert main(["estimate", str(src), "-o", str(out), "--method", "pca", "--tile-size", "4", "--dask", "local:2"]) == 0
    assert "on Dask" in capsys.readouterr().err
    one = tmp_path / "one.npy"
    estimate_normals_file(src, one, "pca", tile_size=4.0)
    assert out.read_bytes() == one.read_bytes()


def test_model_object_refused_with_client(tmp_path, src, client):
    with pytest.raises(ValueError, match="pass weights="):
        estimate_normals_file(src, tmp_path / "o.npy", "sne", tile_size=2.0, client=client, model=object())
    assert tiles.TilePlan._fields[0] == "work"
