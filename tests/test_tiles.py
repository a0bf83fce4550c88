"""Spatial tiling with halos (sne.tiles): PCA/jet interiors identical to the whole-cloud
run, every point in exactly one tile, the model close to its untiled result, and clear
errors for bad tile sizes (library and CLI)."""
from __future__ import annotations

import numpy as np
import pytest

import sne
from sne import tiles
from sne.cli import main
from sne.tiles import estimate_normals_tiled, tile_rows

UTM = np.array([512345.0, 4512345.0, 231.0])


def uneven_cloud(seed=0, n=12000):
    """A wavy terrain 100 x 60 whose density falls ~1000-fold from x = 0 to x = 100, with a
    dense knot, and a few stray points on their own (tiles with fewer than k points)."""
    rng = np.random.default_rng(seed)
    x = 100.0 * rng.random(n) ** 3
    y = 60.0 * rng.random(n)
    knot = rng.normal([30.0, 30.0], 0.3, size=(n // 6, 2))
    stray = np.c_[rng.uniform(80, 100, 12), rng.uniform(40, 60, 12)]
    xy = np.concatenate([np.c_[x, y], knot, stray])
    z = np.sin(xy[:, 0] / 6.0) * 2.0 + np.cos(xy[:, 1] / 4.0) + rng.normal(0.0, 0.02, len(xy))
    pts = np.c_[xy, z]
    return pts[rng.permutation(len(pts))]  # input order unrelated to space


@pytest.fixture(scope="module")
def cloud():
    return uneven_cloud()


@pytest.mark.parametrize("method,k", [("pca", 30), ("jet", 20), ("pca", None)])
def test_identical_to_whole_cloud_uneven_density(cloud, method, k):
    ref = sne.estimate_normals(cloud, method=method, k=k)
    got, info = estimate_normals_tiled(cloud, 10.0, method, k, return_info=True)
    assert info["n_tiles"] > 20 and info["halo_points"] > 0
    assert got.dtype == np.float32 and got.shape == ref.shape
    assert np.array_equal(got, ref)


def test_duplicates_and_lattice_ties_identical():
    """Exact duplicates are harmless (a tie between copies picks the same coordinates), and on
    an exact lattice equal distances competing for the k-th place go to the lower input row
    (csrc/leaftree.h), which a tile keeps in input order: identical there too."""
    rng = np.random.default_rng(4)
    xy = rng.random((5000, 2)) * 20.0
    p = np.c_[xy, np.sin(xy[:, 0])]
    dup = np.concatenate([p, p[:2000]])[rng.permutation(7000)]
    assert np.array_equal(estimate_normals_tiled(dup, 4.0, "pca", 30), sne.estimate_normals(dup, method="pca", k=30))
    g = np.stack(np.meshgrid(np.arange(60.0), np.arange(60.0)), -1).reshape(-1, 2)
    lattice = np.c_[g, 0.1 * np.sin(g[:, 0] / 5.0)]
    for method, k in (("pca", 16), ("pca", 30), ("jet", 30)):
        a = estimate_normals_tiled(lattice, 10.0, method, k)
        assert np.array_equal(a, sne.estimate_normals(lattice, method=method, k=k)), (method, k)


def test_identical_georeferenced_float64(cloud):
    pts = cloud + UTM  # UTM-sized coordinates: float32 would keep ~0.5 m of them
    ref = sne.estimate_normals(pts, method="pca", k=16)
    got = estimate_normals_tiled(pts, 7.5, "pca", 16)
    assert np.array_equal(got, ref)
    # The same normals as for the unshifted cloud, up to float rounding of the offset.
    assert np.min(np.abs(np.sum(got * sne.estimate_normals(cloud, method="pca", k=16), axis=1))) > 0.999


def test_identical_with_radius_neighbourhoods(cloud):
    for k, radius in ((None, 1.5), (24, 2.0)):
        ref = sne.estimate_normals(cloud, method="pca", k=k, radius=radius)
        assert np.array_equal(estimate_normals_tiled(cloud, 12.0, "pca", k, radius=radius), ref)


def test_api_keyword_is_the_tiled_path(cloud):
    ref = sne.estimate_normals(cloud, method="jet", k=15)
    assert np.array_equal(sne.estimate_normals(cloud, method="jet", k=15, tile_size=20), ref)


def test_halo_is_needed(cloud):
    """Without the halo a tile's border points lose neighbours: the identity above is not
    automatic (so the tests above can fail)."""
    ref = sne.estimate_normals(cloud, method="pca", k=30)
    rows = max(tile_rows(cloud, 10.0), key=len)
    alone = sne.estimate_normals(cloud[rows], method="pca", k=30)
    ang = np.degrees(np.arccos(np.clip(np.abs(np.sum(alone.astype(np.float64) * ref[rows], axis=1)), 0.0, 1.0)))
    assert np.mean(ang > 0.5) > 0.03


def test_core_fit_does_not_recentre(cloud):
    """The C++ fit uses the internal coordinates as given: points far away that widen the
    bounding box (but are nobody's neighbours) change no bit of the others' normals. (It
    used to re-centre on its input's box, and tiles had to carry the cloud's extremes.)"""
    from sne import _core
    from sne._validate import as_cloud

    pts = as_cloud(cloud).points
    ref = _core.classical_normals(pts, 0, 30, 0.0, 2, 1)[0]
    far = np.concatenate([pts, np.array([[0.9, 0.9, 0.9], [-0.95, 0.8, -0.9]] * 20, dtype=np.float32)])
    got = _core.classical_normals(far, 0, 30, 0.0, 2, 1)[0]
    assert np.array_equal(got[:len(pts)], ref)


def test_every_point_in_exactly_one_tile(cloud):
    parts = tile_rows(cloud, 10.0)
    assert all(np.all(np.diff(p) > 0) for p in parts)
    allrows = np.concatenate(parts)
    assert np.array_equal(np.sort(allrows), np.arange(len(cloud)))
    # Each tile is one square of the grid that starts at the cloud's minimum x, y.
    for p in parts:
        cell = np.floor((cloud[p, :2] - cloud[:, :2].min(axis=0)) / 10.0)
        assert (cell == cell[0]).all()
    # One tile bigger than the cloud: everything, in order.
    [whole] = tile_rows(cloud, 1000.0)
    assert np.array_equal(whole, np.arange(len(cloud)))


def test_drop_invalid_rows_stay_in_place(cloud):
    pts = cloud.copy()
    pts[[3, 500, 7000]] = [np.nan, 0, 0], [np.inf, 1, 1], [0, 0, -np.inf]
    parts = tile_rows(pts, 10.0, drop_invalid=True)
    assert np.array_equal(np.sort(np.concatenate(parts)), np.setdiff1d(np.arange(len(pts)), [3, 500, 7000]))
    ref = sne.estimate_normals(pts, method="pca", k=30, drop_invalid=True)
    got = estimate_normals_tiled(pts, 10.0, "pca", 30, drop_invalid=True)
    assert np.isnan(got[[3, 500, 7000]]).all()
    assert np.array_equal(got, ref, equal_nan=True)
    with pytest.raises(ValueError, match="NaN or inf"):
        estimate_normals_tiled(pts, 10.0, "pca", 30)


def test_progress_reports_every_tile(cloud):
    seen = []
    estimate_normals_tiled(cloud, 25.0, "pca", 10, progress=seen.append)
    assert [r.number for r in seen] == list(range(1, len(seen) + 1))
    assert seen[-1].points_done == seen[-1].n_points == len(cloud)
    assert sum(r.n_interior for r in seen) == len(cloud)


@pytest.mark.parametrize("bad", [0, 0.0, -3.0, float("nan"), float("inf")])
def test_bad_tile_sizes(cloud, bad):
    with pytest.raises(ValueError, match="tile_size: expected a finite number > 0"):
        estimate_normals_tiled(cloud, bad, "pca")
    with pytest.raises(ValueError, match="tile_size"):
        sne.estimate_normals(cloud, method="pca", tile_size=bad)


def test_bad_tile_size_types_and_too_many_tiles(cloud):
    for bad in ("5", True, None, [1.0]):
        with pytest.raises(TypeError, match="tile_size: expected a positive number"):
            estimate_normals_tiled(cloud, bad, "pca")
    with pytest.raises(ValueError, match="too many; use a larger tile_size"):
        estimate_normals_tiled(cloud, 1e-300, "pca")


def test_small_clouds_and_method_errors():
    pts = np.random.default_rng(1).random((20, 3))
    with pytest.raises(ValueError, match="fewer than the default k=30"):
        estimate_normals_tiled(pts, 0.1, "pca")
    assert np.array_equal(estimate_normals_tiled(pts, 0.1, "pca", 5), sne.estimate_normals(pts, method="pca", k=5))
    with pytest.raises(ValueError, match="k is not used by method 'sne'"):
        estimate_normals_tiled(pts, 0.1, "sne", 5)
    with pytest.raises(ValueError, match="query_indices is not supported"):
        estimate_normals_tiled(pts, 0.1, "sne", query_indices=np.arange(3))
    with pytest.raises(ValueError, match="method must be one of"):
        estimate_normals_tiled(pts, 0.1, "nope")


@pytest.mark.parametrize("passes", [1, 2])  # 2: the second cover pass needs the wider halo
def test_model_tiled_matches_whole_cloud(passes):
    """A model on 18 tiles of a wavy terrain (a small random one: it tells covers apart
    better than a trained one): the cover is keyed by input rows and local, so the tiles
    reproduce the whole-cloud run up to float rounding."""
    import torch

    from sne.nn.model import ModelConfig, SNETransformer

    torch.manual_seed(0)
    model = SNETransformer(ModelConfig(patch_size=64, k_graph=8, dim=16, layers=1, heads=2)).eval()
    rng = np.random.default_rng(2)
    xy = rng.random((18000, 2)) * [24.0, 12.0]
    pts = np.c_[xy, np.sin(xy[:, 0] / 1.5) + 0.5 * np.cos(xy[:, 1] / 2.0)] + UTM
    pts = np.concatenate([pts, np.full((3, 3), np.nan)])[rng.permutation(18003)]  # input rows != valid rows
    ref = sne.estimate_normals(pts, model=model, threads=2, drop_invalid=True, cover_passes=passes)
    got, info = estimate_normals_tiled(pts, 4.0, "sne", model=model, threads=2, return_info=True, drop_invalid=True,
                                       cover_passes=passes)
    assert info["n_tiles"] == 18 and 0 < info["halo_points"] < 18 * 9000  # tiles with halo are not the cloud
    ok = ~np.isnan(ref[:, 0])
    assert np.array_equal(ok, ~np.isnan(got[:, 0])) and ok.sum() == 18000
    ang = np.degrees(np.arccos(np.clip(np.abs(np.sum(ref[ok].astype(np.float64) * got[ok], axis=1)), 0.0, 1.0)))
    assert np.mean(ang <= 0.5) >= 0.999 and ang.max() < 5.0


def test_cli_tile_size(tmp_path, capsys):
    pts = uneven_cloud(seed=3, n=3000) + UTM
    src = tmp_path / "in.xyz"
    np.savetxt(src, np.c_[pts, np.arange(len(pts))], fmt="%.4f")
    whole, tiled = tmp_path / "whole.xyz", tmp_path / "tiled.xyz"
    assert main(["estimate", str(src), "-o", str(whole), "--method", "pca", "-q"]) == 0
    assert main(["estimate", str(src), "-o", str(tiled), "--method", "pca", "--tile-size", "15"]) == 0
    err = capsys.readouterr().err
    assert "sne estimate: tile 1/" in err and "tiles (halo up to" in err
    assert tiled.read_bytes() == whole.read_bytes()
    for bad in ("0", "-2", "nan"):
        out = tmp_path / f"bad{bad}.xyz"
        assert main(["estimate", str(src), "-o", str(out), "--method", "pca", "--tile-size", bad]) == 2
        assert "--tile-size must be a finite number > 0" in capsys.readouterr().err
        assert not out.exists()


@pytest.mark.parametrize("k", [8, 96])
def test_halo_holds_every_interior_neighbourhood(cloud, k):
    """The halo is derived, not guessed: each tile plus halo holds the whole cloud's k
    nearest neighbours of every interior point (checked with one whole-cloud kd-tree),
    and it is not the whole cloud."""
    c = sne._validate.as_cloud(cloud)
    grid = tiles.TileGrid(c.points, 10.0 / c.frame.scale)
    _, nbrs = sne.KDTree(cloud).query(cloud, k=k)
    start = 0.0
    for t in range(len(grid)):
        interior = grid.interior(t)
        rows, h = tiles._halo(grid, t, interior, k, 3, start, 1)
        start = 1.25 * h
        assert np.isin(nbrs[interior], rows).all()
        assert np.isin(interior, rows).all() and rows.size < len(cloud)
