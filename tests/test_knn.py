"""sne.KDTree against a brute-force NumPy reference (indices compared through distances)."""
import numpy as np
import pytest

import sne
from sne.knn import KDTree


def brute_knn(X, Q, k):
    X = np.asarray(X, np.float64)
    Q = np.asarray(Q, np.float64)
    d2 = ((Q[:, None, :] - X[None, :, :]) ** 2).sum(-1)
    order = np.argsort(d2, axis=1, kind="stable")[:, :k]
    return np.sqrt(np.take_along_axis(d2, order, 1)), order


def check_against_brute(X, Q, k, d, i):
    X32 = np.asarray(X, np.float32).astype(np.float64)
    Q32 = np.asarray(Q, np.float32).astype(np.float64)
    dref, _ = brute_knn(X32, Q32, k)
    assert d.shape == (len(Q32), k) and i.shape == (len(Q32), k)
    assert d.dtype == np.float32 and i.dtype == np.int64
    # distances recomputed from the returned indices match the reported ones and the reference
    drec = np.linalg.norm(X32[i] - Q32[:, None, :], axis=2)
    scale = 1e-5 * max(1.0, np.abs(X32).max())
    np.testing.assert_allclose(d, drec, atol=scale, rtol=1e-5)
    np.testing.assert_allclose(d, dref, atol=scale, rtol=1e-5)
    assert (np.diff(d, axis=1) >= 0).all()
    # no index repeated in a row
    s = np.sort(i, axis=1)
    assert (np.diff(s, axis=1) > 0).all()


@pytest.mark.parametrize("n,k", [(n, k) for n in (1, 2, 17, 300, 2500) for k in (1, 2, 16, 40) if k <= n])
def test_query_matches_brute_force(n, k):
    rng = np.random.default_rng(n * 100 + k)
    X = rng.normal(size=(n, 3)).astype(np.float32)
    Q = rng.normal(size=(123, 3)).astype(np.float32)
    tree = KDTree(X)
    d, i = tree.query(Q, k)
    check_against_brute(X, Q, k, d, i)
    # self query: every point is its own nearest neighbour at distance 0
    d, i = tree.query(X, k)
    assert (d[:, 0] == 0).all()


@pytest.mark.parametrize("leaf_size", [1, 4, 16, 64])
def test_leaf_sizes(leaf_size):
    rng = np.random.default_rng(leaf_size)
    X = rng.random((1000, 3))
    Q = rng.random((200, 3))
    d, i = KDTree(X, leaf_size=leaf_size).query(Q, 8)
    check_against_brute(X, Q, 8, d, i)


def test_large_query_uses_zorder_and_keeps_caller_order():
    # > 2048 queries take the Morton-sorted path; results must be in caller order
    rng = np.random.default_rng(1)
    X = rng.random((4000, 3)).astype(np.float32)
    Q = rng.random((5000, 3)).astype(np.float32)
    tree = KDTree(X)
    d, i = tree.query(Q, 5)
    d1, i1 = tree.query(Q[:1000], 5)
    np.testing.assert_array_equal(d[:1000], d1)
    np.testing.assert_array_equal(i[:1000], i1)
    sub = rng.choice(5000, 300, replace=False)
    check_against_brute(X, Q[sub], 5, d[sub], i[sub])


def test_duplicates_and_ties():
    rng = np.random.default_rng(2)
    base = rng.random((50, 3)).astype(np.float32)
    X = np.repeat(base, 4, axis=0)  # every point 4 times
    tree = KDTree(X)
    d, i = tree.query(base, 6)
    check_against_brute(X, base, 6, d, i)
    assert (d[:, :4] == 0).all()
    # equal distances are ordered by index
    for row_d, row_i in zip(d, i):
        for a in range(5):
            if row_d[a] == row_d[a + 1]:
                assert row_i[a] < row_i[a + 1]
    # all points identical
    Y = np.ones((30, 3))
    d, i = KDTree(Y).query(Y[:3], 30)
    assert (d == 0).all()
    np.testing.assert_array_equal(i, np.tile(np.arange(30), (3, 1)))


def test_grid_ties():
    g = np.stack(np.meshgrid(*[np.arange(6)] * 3, indexing="ij"), -1).reshape(-1, 3).astype(np.float32)
    d, i = KDTree(g).query(g, 7)
    check_against_brute(g, g, 7, d, i)
    inner = np.all((g > 0) & (g < 5), axis=1)
    np.testing.assert_allclose(d[inner, 1:], 1.0)


def test_dtype_and_layout_conversion():
    rng = np.random.default_rng(3)
    X64 = rng.random((500, 6))[:, ::2]  # float64, non-contiguous
    assert not X64.flags.c_contiguous
    Q = np.asfortranarray(rng.random((40, 3)))
    tree = KDTree(X64)
    # data: the caller's coordinates (float64), at float32 resolution of the extent
    assert tree.data.dtype == np.float64 and tree.data.shape == (500, 3)
    np.testing.assert_allclose(tree.data, X64, atol=1e-7)
    d, i = tree.query(Q, 10)
    check_against_brute(X64, Q, 10, d, i)
    # integer and list input
    d2, i2 = KDTree([[0, 0, 0], [1, 0, 0], [3, 0, 0]]).query([[0.9, 0, 0]], 2)
    np.testing.assert_array_equal(i2, [[1, 0]])
    np.testing.assert_allclose(d2, [[0.1, 0.9]], rtol=1e-6)


def test_tree_owns_a_copy_and_data_is_read_only():
    X = np.zeros((10, 3), np.float32)
    X[:, 0] = np.arange(10)
    tree = KDTree(X)
    X[:] = 100
    d, i = tree.query([[0.2, 0, 0]], 1)
    assert i[0, 0] == 0
    assert not tree.data.flags.writeable
    with pytest.raises(ValueError):
        tree.data[0, 0] = 1
    assert tree.n == 10 and len(tree) == 10
    assert sne.KDTree is KDTree


def test_workers_give_identical_results():
    rng = np.random.default_rng(4)
    X = rng.random((3000, 3))
    Q = rng.random((3000, 3))
    tree = KDTree(X)
    d1, i1 = tree.query(Q, 12, workers=1)
    d2, i2 = tree.query(Q, 12, workers=-1)
    d3, i3 = tree.query(Q, 12, workers=3)
    np.testing.assert_array_equal(i1, i2)
    np.testing.assert_array_equal(i1, i3)
    np.testing.assert_array_equal(d1, d2)


def test_empty_queries():
    tree = KDTree(np.random.default_rng(0).random((10, 3)))
    d, i = tree.query(np.zeros((0, 3)), 3)
    assert d.shape == (0, 3) and i.shape == (0, 3)


@pytest.mark.parametrize("n,k", [(500, 1), (500, 40), (2000, 100)])
def test_query_radius_matches_brute(n, k):
    rng = np.random.default_rng(n + k)
    X = rng.random((n, 3))
    Q = rng.random((60, 3))
    r = 0.15
    d, i, c = KDTree(X).query_radius(Q, r, k)
    assert d.shape == (60, k) and i.shape == (60, k) and c.shape == (60,)
    X32 = X.astype(np.float32).astype(np.float64)
    Q32 = Q.astype(np.float32).astype(np.float64)
    dref, _ = brute_knn(X32, Q32, n)
    within = (dref <= np.float32(r)).sum(1)
    np.testing.assert_array_equal(c, np.minimum(within, k))
    for row in range(60):
        m = c[row]
        np.testing.assert_allclose(d[row, :m], dref[row, :m], atol=1e-6)
        np.testing.assert_allclose(d[row, :m], np.linalg.norm(X32[i[row, :m]] - Q32[row], axis=1), atol=1e-6)
        assert (i[row, m:] == -1).all() and np.isinf(d[row, m:]).all()


def test_query_radius_zero_radius_finds_duplicates():
    X = np.array([[0, 0, 0], [0, 0, 0], [1, 0, 0]], np.float32)
    d, i, c = KDTree(X).query_radius([[0, 0, 0]], 0.0, 5)
    assert c[0] == 2
    np.testing.assert_array_equal(i[0, :2], [0, 1])


@pytest.mark.parametrize(
    "pts,exc",
    [
        (np.zeros((0, 3)), ValueError),
        (np.zeros((5, 2)), ValueError),
        (np.zeros((5,)), ValueError),
        (np.zeros((2, 5, 3)), ValueError),
        (np.array([[0, 0, np.nan]]), ValueError),
        (np.array([[0, 0, np.inf]]), ValueError),
        (np.array([["a", "b", "c"]]), TypeError),
        (np.zeros((4, 3), complex), TypeError),
    ],
)
def test_bad_points(pts, exc):
    with pytest.raises(exc, match="points"):
        KDTree(pts)


def test_bad_query_arguments():
    tree = KDTree(np.random.default_rng(0).random((10, 3)))
    q = np.zeros((2, 3))
    with pytest.raises(ValueError, match="k"):
        tree.query(q, 11)
    with pytest.raises(ValueError, match="k"):
        tree.query(q, 0)
    with pytest.raises(TypeError, match="k"):
        tree.query(q, 2.5)
    for w in (0, -2):
        with pytest.raises(ValueError, match="workers"):
            tree.query(q, 2, workers=w)
    with pytest.raises(TypeError, match="workers"):
        tree.query(q, 2, workers=True)
    with pytest.raises(ValueError, match="queries"):
        tree.query(np.zeros((2, 4)), 2)
    with pytest.raises(ValueError, match="queries"):
        tree.query(np.array([[np.nan, 0, 0]]), 2)
    with pytest.raises(ValueError, match="leaf_size"):
        KDTree(np.zeros((3, 3)), leaf_size=0)
    with pytest.raises(ValueError, match="r"):
        tree.query_radius(q, -1.0, 3)
    with pytest.raises(ValueError, match="r"):
        tree.query_radius(q, np.inf, 3)
    with pytest.raises(ValueError, match="max_nn"):
        tree.query_radius(q, 1.0, 0)
