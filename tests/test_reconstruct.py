"""sne.reconstruct: Poisson meshing with density and distance trims, and the normals it meshes."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from sne.data.shapes import implicit, sample_analytic
from sne.reconstruct import oriented_normals, poisson_mesh

pytest.importorskip("open3d")


def _hemisphere(seed=0):
    """The upper half of a sampled sphere: Poisson closes it with surface far from any sample."""
    p, n = sample_analytic("sphere", 8000, rng=seed)
    keep = p[:, 2] > 0
    return p[keep], n[keep]


def _nearest(points, queries):
    return cKDTree(points).query(queries)[0]


def test_distance_trim_removes_vertices_far_from_every_point():
    p, n = _hemisphere()
    depth = 6
    cell = 1.1 * float(np.max(p.max(axis=0) - p.min(axis=0))) / 2 ** depth
    spacing = float(np.median(cKDTree(p).query(p, 11)[0][:, -1]))
    scale = max(cell, spacing)
    v_all, f_all = poisson_mesh(p, n, depth=depth, trim_quantile=0.0, trim_distance=0.0)
    v, f = poisson_mesh(p, n, depth=depth, trim_quantile=0.0, trim_distance=3.0)
    d_all = _nearest(p.astype(np.float64), v_all)
    assert d_all.max() > 3 * scale  # the closing cap of the untrimmed mesh is far from the samples
    assert len(v) < len(v_all) and len(f) < len(f_all)
    assert _nearest(p.astype(np.float64), v).max() <= 3 * scale * (1 + 1e-5)
    # the kept vertices are exactly those within the distance (no density trim here)
    assert abs(len(v) - int(np.count_nonzero(d_all <= 3 * scale))) <= 2  # float32 ties at the border
    assert f.min() >= 0 and f.max() < len(v)


def test_distance_trim_scales_with_a_sparse_sampling():
    # 1500 points and depth 8: the 10th-neighbour spacing is several octree cells, and the
    # Poisson surface of the noisy samples lies farther than 3 cells from them in places. The
    # trim measures in spacings there, so the closed sphere keeps its whole surface.
    p, n = sample_analytic("sphere", 1500, rng=5)
    p = p + np.random.default_rng(6).normal(0, 0.004, p.shape).astype(np.float32)
    cell = 1.1 * float(np.max(p.max(axis=0) - p.min(axis=0))) / 2 ** 8
    spacing = float(np.median(cKDTree(p).query(p, 11)[0][:, -1]))
    assert spacing > 3 * cell
    v_all, _ = poisson_mesh(p, n, depth=8, trim_quantile=0.0, trim_distance=0.0)
    v, _ = poisson_mesh(p, n, depth=8, trim_quantile=0.0, trim_distance=3.0)
    assert np.count_nonzero(_nearest(p.astype(np.float64), v_all) > 3 * cell) > 0
    assert len(v) == len(v_all)


def test_trims_keep_the_surface():
    p, n = sample_analytic("sphere", 6000, rng=1)
    v, f = poisson_mesh(p, n, depth=6)
    assert len(f) > 500
    assert np.percentile(np.abs(implicit("sphere", v)), 95) < 0.01


@pytest.mark.parametrize("kwargs, match", [
    ({"trim_distance": -1.0}, "trim_distance"),
    ({"trim_distance": float("nan")}, "trim_distance"),
    ({"trim_quantile": 0.5}, "trim_quantile"),
    ({"depth": 3}, "depth"),
])
def test_bad_trim_options(kwargs, match):
    p, n = sample_analytic("sphere", 500, rng=2)
    with pytest.raises(ValueError, match=match):
        poisson_mesh(p, n, **kwargs)


def test_oriented_normals_of_a_creased_shape_point_outward():
    # jet normals are sharp at the box's creases; the orientation runs over the PCA guide
    p, truth = sample_analytic("box", 5000, rng=3)
    for method in ("jet", "pca"):
        out = oriented_normals(p, method)
        assert out.shape == (5000, 3) and out.dtype == np.float32
        assert np.mean(np.einsum("ij,ij->i", out, truth) > 0) >= 0.99, method
    vp = np.array([0.0, 0.0, 3.0])
    out = oriented_normals(p, "pca", viewpoint=vp)
    assert np.all(np.einsum("ij,ij->i", out, vp - p) >= 0)


def test_reconstruct_cli_orients_towards_sensor_fields(tmp_path, capsys, monkeypatch):
    from sne import io as sio
    from sne import reconstruct
    from sne.cli import main

    p, _ = sample_analytic("sphere", 4000, rng=4)
    sensors = np.where(p[:, :1] > 0, np.float32([[2.0, 0.0, 0.0]]), np.float32([[-2.0, 0.0, 0.0]]))
    path = tmp_path / "scan.ply"
    sio.write_cloud(path, p.astype(np.float64), properties={f"scanner_{a}": sensors[:, i] for i, a in enumerate("xyz")})
    seen = {}
    real = reconstruct.oriented_normals

    def spy(*a, **kw):
        seen["viewpoint"] = kw.get("viewpoint")
        return real(*a, **kw)

    monkeypatch.setattr(reconstruct, "oriented_normals", spy)
    out = tmp_path / "m.ply"
    assert main(["reconstruct", str(path), "-o", str(out), "--method", "pca", "--depth", "6", "-q"]) == 0
    np.testing.assert_allclose(seen["viewpoint"], sensors)
    assert out.exists()
    bare = tmp_path / "bare.ply"
    sio.write_cloud(bare, p.astype(np.float64))
    assert main(["reconstruct", str(bare), "-o", str(tmp_path / "n.ply"), "--method", "pca",
                 "--orient", "viewpoint"]) == 2
    assert "needs --viewpoint" in capsys.readouterr().err
    assert main(["reconstruct", str(bare), "-o", str(tmp_path / "n.ply"), "--method", "pca",
                 "--orient", "mst", "--viewpoint", "0", "0", "1"]) == 2
    assert "ignores --viewpoint" in capsys.readouterr().err
