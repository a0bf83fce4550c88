"""The leaf-batched all-points k-NN (csrc/leaftree.h, `_core.knn_self`) and the fused
kNN + fit path of the classical normals, against brute-force references.

The contract is exact: each row holds the k smallest (squared float32 distance, input
row) pairs in lexicographic order, the distance computed as ((dx*dx + dy*dy) + dz*dz)
in float32 with dx = q - p. So the reference below must agree bit for bit, ties for the
k-th place included, whatever the worker count.
"""
from __future__ import annotations

import numpy as np
import pytest

from sne import _core
from sne.classical import classical_normals


def brute_self_knn(pts, k):
    p = np.asarray(pts, np.float32)
    n = len(p)
    d = np.empty((n, n), np.float32)
    for s in range(0, n, 512):  # blocks keep the (n, n) temporaries small
        q = p[s:s + 512, None, :]
        dx, dy, dz = (q[..., 0] - p[None, :, 0]), (q[..., 1] - p[None, :, 1]), (q[..., 2] - p[None, :, 2])
        dd = dx * dx
        dd = dd + dy * dy
        dd = dd + dz * dz
        d[s:s + 512] = dd
    rows = np.broadcast_to(np.arange(n), (n, n))
    order = np.lexsort((rows, d), axis=1)[:, :k]
    return np.take_along_axis(d, order, 1), order


def check(pts, k, workers=(1, 2, 3)):
    pts = np.ascontiguousarray(pts, np.float32)
    dref, iref = brute_self_knn(pts, k)
    for w in workers:
        d, i = _core.knn_self(pts, k, w)
        assert d.dtype == np.float32 and i.dtype == np.int64 and d.shape == i.shape == (len(pts), k)
        np.testing.assert_array_equal(i, iref)
        np.testing.assert_array_equal(d, dref)


@pytest.mark.parametrize("n", [1, 2, 3, 15, 16, 17, 31, 32, 33, 100, 257, 600])
def test_tiny_and_leaf_boundary_sizes(n):
    rng = np.random.default_rng(n)
    pts = rng.normal(size=(n, 3))
    for k in sorted({1, min(n, 2), min(n, 16), min(n, 17), n}):
        check(pts, k)


@pytest.mark.parametrize("k", [1, 8, 16, 30, 32, 33, 64, 200])
def test_random_surface_matches_brute_force(k):
    # Small k take the sorted-array result, k > 32 the heap.
    rng = np.random.default_rng(k)
    u, v = rng.uniform(0, 2 * np.pi, (2, 1500))
    pts = np.column_stack([(1 + 0.3 * np.cos(v)) * np.cos(u), (1 + 0.3 * np.cos(v)) * np.sin(u), 0.3 * np.sin(v)])
    check(pts, k)


@pytest.mark.parametrize("k", [6, 7, 16, 27, 33, 50])
def test_lattice_ties_for_the_kth_place_go_to_the_lower_row(k):
    # An integer lattice: many exactly equal distances, also at the k-th place.
    g = np.stack(np.meshgrid(*[np.arange(11)] * 3, indexing="ij"), -1).reshape(-1, 3).astype(np.float32) * 0.125
    rng = np.random.default_rng(k)
    check(g[rng.permutation(len(g))], k)


def test_duplicates_and_identical_points():
    rng = np.random.default_rng(3)
    base = rng.random((500, 3)).astype(np.float32)
    pts = np.concatenate([base, base[:200], base[:50], np.repeat(base[:1], 40, 0)])
    pts = pts[rng.permutation(len(pts))]
    for k in (1, 5, 16, 45, 60):
        check(pts, k)
    same = np.ones((70, 3), np.float32)
    for k in (1, 16, 33, 70):
        check(same, k)


def test_degenerate_shapes():
    t = np.linspace(-1, 1, 300, dtype=np.float32)
    line = np.column_stack([t, 2 * t, -t])
    plane = np.column_stack([np.repeat(t[::10], 10), np.tile(t[::30], 30), np.zeros(300, np.float32)])
    clustered = np.concatenate([np.random.default_rng(4).normal(scale=1e-6, size=(200, 3)),
                                np.random.default_rng(5).normal(loc=5.0, size=(200, 3))])
    for pts in (line, plane, clustered):
        for k in (1, 12, 40):
            check(pts, k)


def test_workers_identical_on_a_larger_cloud():
    rng = np.random.default_rng(6)
    pts = rng.random((60_000, 3)).astype(np.float32)
    a = _core.knn_self(pts, 16, 1)
    for w in (2, 4):
        b = _core.knn_self(pts, 16, w)
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_array_equal(a[1], b[1])
    # Spot rows against brute force.
    sub = rng.choice(len(pts), 50, replace=False)
    d = ((pts[sub, None, :].astype(np.float64) - pts[None]) ** 2).sum(-1)
    ref = np.sort(d, axis=1)[:, :16]
    np.testing.assert_allclose(a[0][sub], ref, rtol=1e-5, atol=1e-12)


def test_bad_arguments():
    pts = np.zeros((10, 3), np.float32)
    with pytest.raises(ValueError, match="k must be"):
        _core.knn_self(pts, 11, 1)
    with pytest.raises(ValueError, match="k must be"):
        _core.knn_self(pts, 0, 1)
    with pytest.raises(ValueError, match="k must be"):
        _core.knn_self(np.zeros((0, 3), np.float32), 1, 1)
    with pytest.raises(ValueError, match="dimension 1"):
        _core.knn_self(np.zeros((10, 2), np.float32), 1, 1)
    with pytest.raises(ValueError, match="NaN"):
        _core.knn_self(np.full((10, 3), np.nan, np.float32), 1, 1)
    with pytest.raises(ValueError, match="workers"):
        _core.knn_self(pts, 1, 0)


def _pca_of_rows(pts64, idx):
    nb = pts64[idx]
    c = nb - nb.mean(1, keepdims=True)
    w, v = np.linalg.eigh(np.einsum("nki,nkj->nij", c, c))
    n = v[:, :, 0]
    m = np.argmax(np.abs(n), axis=1)
    return n * np.sign(n[np.arange(len(n)), m])[:, None]


@pytest.mark.parametrize("k", [16, 30, 40])
def test_fused_pca_uses_the_exact_neighbourhoods(k):
    # The fused kNN + fit path of classical_normals sees exactly knn_self's rows:
    # on a jittered lattice (ties at the k-th place) the normals follow those rows.
    rng = np.random.default_rng(k)
    g = np.stack(np.meshgrid(np.arange(40), np.arange(40), indexing="ij"), -1).reshape(-1, 2) * 0.05
    pts = np.column_stack([g, 0.02 * np.sin(3 * g[:, 0]) * np.cos(2 * g[:, 1])])
    pts = pts[rng.permutation(len(pts))]
    # Internal frame of the boundary (centred box, scaled by a power of two): float32 exact.
    lo, hi = pts.min(0), pts.max(0)
    inside = ((pts - 0.5 * (lo + hi)) / 2.0).astype(np.float32)
    got, info = classical_normals(inside, "pca", k=k, return_info=True)
    _, idx = _core.knn_self(inside, k, 2)
    ref = _pca_of_rows(inside.astype(np.float64), idx)
    np.testing.assert_allclose(got, ref, atol=1e-4)
    assert (info["neighbours"] == k).all()
    for w in (1, 3):
        np.testing.assert_array_equal(classical_normals(inside, "pca", k=k, workers=w), got)


def test_fused_hybrid_counts_match_brute_force():
    # k = 20 capped by a radius: the count is the number of the 20 nearest within r.
    rng = np.random.default_rng(9)
    pts = rng.random((2000, 3))
    r = 0.08
    _, info = classical_normals(pts, "pca", k=20, radius=r, return_info=True)
    d = np.sort(((pts[:, None, :] - pts[None]) ** 2).sum(-1), axis=1)[:, :20]
    want = (d <= r * r).sum(1)
    assert np.abs(info["neighbours"] - want).max() <= 1  # float32 boundary cases
    assert (info["neighbours"] == want).mean() > 0.99
