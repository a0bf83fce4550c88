"""`sne estimate --orient` and `sne reconstruct`: oriented output through the CLI."""
from __future__ import annotations

import importlib.util

import numpy as np
import pytest

from sne import io as sio
from sne.cli import main
from sne.data.shapes import implicit, sample_analytic

UTM = np.array([512345.0, 4512345.0, 120.0])


@pytest.fixture()
def torus_file(tmp_path):
    pts, nrm = sample_analytic("torus", 8000, 0)
    path = tmp_path / "torus.ply"
    sio.write_cloud(path, pts.astype(np.float64) + UTM)
    return path, nrm


def test_estimate_orient_gives_outward_normals(torus_file, tmp_path):
    path, gt = torus_file
    out = tmp_path / "o.ply"
    assert main(["estimate", str(path), "-o", str(out), "--method", "pca", "--orient", "-q"]) == 0
    n = sio.read_cloud(out).normals
    assert np.mean(np.sum(n * gt, axis=1) > 0) > 0.99
    # without --orient the signs follow PCA's convention, not the surface
    plain = tmp_path / "p.ply"
    assert main(["estimate", str(path), "-o", str(plain), "--method", "pca", "-q"]) == 0
    assert np.mean(np.sum(sio.read_cloud(plain).normals * gt, axis=1) > 0) < 0.9


def test_estimate_orient_viewpoint(torus_file, tmp_path):
    path, _ = torus_file
    out = tmp_path / "o.ply"
    vp = UTM + np.array([0.0, 0.0, 5.0])
    assert main(["estimate", str(path), "-o", str(out), "--method", "pca", "--orient", "viewpoint",
                 "--viewpoint", *map(str, vp), "-q"]) == 0
    c = sio.read_cloud(out)
    assert (np.sum(c.normals * (vp - c.points), axis=1) >= 0).all()


@pytest.mark.parametrize("extra, match", [
    (["--orient", "viewpoint"], "needs --viewpoint"),
    (["--viewpoint", "0", "0", "1"], "with --orient only"),
    (["--orient", "mst", "--viewpoint", "0", "0", "1"], "ignores --viewpoint"),
    (["--orient", "--orient-k", "0"], "--orient-k"),
    (["--no-thin-walls"], "with --orient only"),
])
def test_estimate_orient_bad_options(torus_file, tmp_path, capsys, extra, match):
    path, _ = torus_file
    out = tmp_path / "o.ply"
    assert main(["estimate", str(path), "-o", str(out), "--method", "pca", *extra]) == 2
    assert match in capsys.readouterr().err
    assert not out.exists()


def test_estimate_orient_tiles_a_cloud_whose_graph_would_not_fit(torus_file, tmp_path, capsys, monkeypatch):
    # The orientation's memory per point, made huge: the estimate alone fits in 4G, its trees
    # do not. The cloud goes to tiles and is oriented there (sne.orient_tiles), still outward.
    import sne.orient

    monkeypatch.setattr(sne.orient, "BYTES_PER_POINT", 10**6)
    path, gt = torus_file
    out = tmp_path / "o.ply"
    for orient in (["--orient"], ["--orient", "mst"]):
        assert main(["estimate", str(path), "-o", str(out), "--method", "pca", "--memory-limit", "4G", *orient]) == 0
        err = capsys.readouterr().err
        assert "tiles (halo up to" in err and f"oriented ({orient[-1].lstrip('-').replace('orient', 'auto')}" in err
        assert np.mean(np.sum(sio.read_cloud(out).normals * gt, axis=1) > 0) > 0.99
    # the sensor direction needs no graph, and the estimate alone fits
    vp = UTM + np.array([0.0, 0.0, 5.0])
    assert main(["estimate", str(path), "-o", str(out), "--method", "pca", "--memory-limit", "4G", "--orient",
                 "--viewpoint", *map(str, vp), "-q"]) == 0
    assert main(["estimate", str(path), "-o", str(tmp_path / "p.ply"), "--method", "pca", "--memory-limit", "4G",
                 "-q"]) == 0
    # auto with the file's own sensor positions turns the normals towards them: no graph either
    pts = sio.read_cloud(path).points
    station = np.where((pts[:, 0] < np.median(pts[:, 0]))[:, None], vp, vp + np.array([0.0, 0.0, -10.0]))
    with_sensor = tmp_path / "s.ply"
    sio.write_cloud(with_sensor, pts, properties={"scanner_x": station[:, 0], "scanner_y": station[:, 1],
                                                  "scanner_z": station[:, 2]})
    assert main(["estimate", str(with_sensor), "-o", str(out), "--method", "pca", "--memory-limit", "4G",
                 "--orient", "-q"]) == 0
    c = sio.read_cloud(out)
    assert (np.sum(c.normals * (station - c.points), axis=1) >= 0).all()
    # over the limit even to estimate: tiles, each turned towards the sensor
    assert main(["estimate", str(path), "-o", str(tmp_path / "t.ply"), "--method", "pca", "--memory-limit", "100M",
                 "--orient", "viewpoint", "--viewpoint", *map(str, vp)]) == 0
    assert "tiles" in capsys.readouterr().err
    c = sio.read_cloud(tmp_path / "t.ply")
    assert (np.sum(c.normals * (vp - c.points), axis=1) >= 0).all()


def test_estimate_orient_thin_walls(tmp_path, capsys):
    # A closed 1 x 0.8 x 0.01 plate: its two faces share neighbourhoods (sne/orient.py, Thin walls).
    rng = np.random.default_rng(5)
    n_face = 10000
    xy = rng.uniform([-0.5, -0.4], [0.5, 0.4], (2 * n_face, 2))
    z = np.repeat([0.005, -0.005], n_face)
    pts = np.column_stack([xy, z]) + UTM
    gt = np.zeros_like(pts)
    gt[:, 2] = np.sign(z)
    path = tmp_path / "plate.ply"
    sio.write_cloud(path, pts)
    out, plain = tmp_path / "o.ply", tmp_path / "p.ply"
    assert main(["estimate", str(path), "-o", str(out), "--method", "pca", "--orient"]) == 0
    assert "oriented (auto; thin walls in 1 component)" in capsys.readouterr().err
    assert np.mean(np.sum(sio.read_cloud(out).normals * gt, axis=1) > 0) > 0.98
    assert main(["estimate", str(path), "-o", str(plain), "--method", "pca", "--orient", "--no-thin-walls",
                 "-q"]) == 0
    assert np.mean(np.sum(sio.read_cloud(plain).normals * gt, axis=1) > 0) < 0.75


def test_reconstruct_sphere(tmp_path):
    pytest.importorskip("open3d")
    pts, _ = sample_analytic("sphere", 6000, 1)
    path = tmp_path / "ball.xyz"
    sio.write_cloud(path, pts.astype(np.float64) + UTM)
    out = tmp_path / "ball_mesh.ply"
    assert main(["reconstruct", str(path), "-o", str(out), "--method", "pca", "--depth", "6", "-q"]) == 0
    import open3d as o3d

    mesh = o3d.io.read_triangle_mesh(str(out))
    v = np.asarray(mesh.vertices) - UTM
    assert len(mesh.triangles) > 500
    # on the surface (the sphere has diameter ~0.577 after normalisation), not a blob
    assert np.percentile(np.abs(implicit("sphere", v)), 95) < 0.01
    assert not list(tmp_path.glob(".*.ply"))  # no temporary file left


def test_reconstruct_names_the_missing_package(tmp_path, capsys, monkeypatch):
    pts, _ = sample_analytic("sphere", 500, 1)
    path = tmp_path / "ball.xyz"
    sio.write_cloud(path, pts)
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "open3d" else real(name, *a))
    assert main(["reconstruct", str(path), "-o", str(tmp_path / "m.ply"), "--method", "pca"]) == 2
    assert "pip install open3d" in capsys.readouterr().err


def test_reconstruct_refuses_a_cloud_that_would_not_fit(tmp_path, capsys, monkeypatch):
    # 1 TB a point for the orientation: refused before the cloud is read, open3d or not.
    import importlib.machinery

    import sne.orient

    monkeypatch.setattr(sne.orient, "BYTES_PER_POINT", 10**12)
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: importlib.machinery.ModuleSpec(name, None)
                        if name == "open3d" else real(name, *a))
    pts, _ = sample_analytic("sphere", 500, 1)
    path = tmp_path / "ball.xyz"
    sio.write_cloud(path, pts)
    out = tmp_path / "m.ply"
    assert main(["reconstruct", str(path), "-o", str(out), "--method", "pca"]) == 2
    err = capsys.readouterr().err
    assert "about 500 points, whose normals and orientation need about" in err and "GiB available" in err
    assert "Traceback" not in err and not out.exists()
