"""sne.patches against NumPy references: kNN patches, PCA frames, sign rule, graph."""
import numpy as np
import pytest

from sne import patches as sp
from sne._core import eig_sym3
from sne.knn import KDTree


def ref_patches(X, C, P):
    """NumPy reference for extract(): float64 everywhere."""
    X = np.asarray(X, np.float32).astype(np.float64)
    C = np.asarray(C, np.float32).astype(np.float64)
    d2 = ((C[:, None, :] - X[None]) ** 2).sum(-1)
    idx = np.argsort(d2, axis=1, kind="stable")[:, :P]
    return X, C, idx, np.sqrt(np.take_along_axis(d2, idx, 1))


def ref_frame(D):
    """Reference frame for one patch, D = p - c (P, 3)."""
    cov = np.cov(D.T, bias=True)
    w, V = np.linalg.eigh(cov)
    order = np.argsort(-w, kind="stable")
    w, V = w[order], V[:, order]
    for j in range(2):
        t = D @ V[:, j]
        m3, a3 = (t**3).sum(), np.abs(t**3).sum()
        if abs(m3) > 1e-6 * a3:
            flip = m3 < 0
        else:
            flip = V[np.argmax(np.abs(V[:, j])), j] < 0
        if flip:
            V[:, j] *= -1
    V[:, 2] = np.cross(V[:, 0], V[:, 1])
    return w, V


def check_patches(X, C, P, out, strict_frame=True):
    Xd, Cd, idx_ref, dist_ref = ref_patches(X, C, P)
    B = len(Cd)
    assert out.indices.shape == (B, P) and out.indices.dtype == np.int64
    assert out.local.shape == (B, P, 3) and out.local.dtype == np.float32
    assert out.rotations.shape == (B, 3, 3) and out.rotations.dtype == np.float32
    assert out.radii.shape == (B,) and out.radii.dtype == np.float32
    # neighbours: compare through distances, nearest first
    dist = np.linalg.norm(Xd[out.indices] - Cd[:, None], axis=2)
    np.testing.assert_allclose(dist, dist_ref, atol=1e-5)
    assert (np.diff(dist, axis=1) >= -1e-6).all()
    R = out.rotations.astype(np.float64)
    # orthonormal proper rotations
    np.testing.assert_allclose(R.transpose(0, 2, 1) @ R, np.tile(np.eye(3), (B, 1, 1)), atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-5)
    D = Xd[out.indices] - Cd[:, None]
    np.testing.assert_allclose(out.radii, np.linalg.norm(D, axis=2).max(1), rtol=1e-5, atol=1e-7)
    r = np.where(out.radii > 0, out.radii, 1.0).astype(np.float64)
    local_ref = np.einsum("bpi,bij->bpj", D, R) / r[:, None, None]
    np.testing.assert_allclose(out.local, local_ref, atol=2e-5)
    norms = np.linalg.norm(out.local.astype(np.float64), axis=2).max(1)
    np.testing.assert_allclose(norms[out.radii > 0], 1.0, atol=1e-5)
    for b in range(B):
        w, V = ref_frame(D[b])
        # variance along the local axes is descending
        var = np.var(out.local[b].astype(np.float64), axis=0)
        assert var[0] >= var[1] - 1e-6 and var[1] >= var[2] - 1e-6
        if strict_frame:
            # well-separated eigenvalues: the frame is the reference frame, signs included
            np.testing.assert_allclose(R[b], V, atol=1e-4)


@pytest.mark.parametrize("n,P", [(50, 1), (50, 3), (200, 20), (2000, 64), (3000, 700)])
def test_extract_matches_reference(n, P):
    rng = np.random.default_rng(n + P)
    # anisotropic cloud: distinct eigenvalues, non-zero third moments
    X = (rng.gamma(2.0, size=(n, 3)) * [3.0, 1.5, 0.4]).astype(np.float32)
    C = X[rng.choice(n, 25, replace=False)]
    out = sp.extract(X, C, P)
    check_patches(X, C, P, out, strict_frame=P >= 20)
    if P >= 3:
        # centres are cloud points: each is the first point of its patch, at local 0
        np.testing.assert_allclose(out.local[:, 0], 0.0)


def test_centres_off_the_cloud_and_float64_noncontiguous():
    rng = np.random.default_rng(5)
    X = (rng.gamma(2.0, size=(800, 6)) * [3.0, 0, 1.5, 0, 0.4, 0])[:, ::2]
    assert not X.flags.c_contiguous and X.dtype == np.float64
    C = np.asfortranarray(rng.random((30, 3)) * 3)
    out = sp.extract(X, C, 100)
    check_patches(X, C, 100, out)
    # local is centred at the query coordinate, not at the nearest point
    assert np.abs(out.local[:, 0]).max() > 0


def test_eigen_solver_matches_numpy():
    rng = np.random.default_rng(6)
    for _ in range(200):
        A = rng.normal(size=(3, 3))
        A = A @ A.T * 10 ** rng.uniform(-6, 6)
        res = eig_sym3(A)
        w, V = res[0], res[1:]
        wr = np.sort(np.linalg.eigvalsh(A))[::-1]
        np.testing.assert_allclose(w, wr, rtol=1e-10, atol=1e-12 * np.abs(wr).max())
        np.testing.assert_allclose(A @ V, V * w, atol=1e-9 * np.abs(wr).max())
        np.testing.assert_allclose(V.T @ V, np.eye(3), atol=1e-12)
    # repeated / zero eigenvalues
    for A in (np.zeros((3, 3)), np.eye(3), np.diag([1.0, 1.0, 0.0]), np.diag([0.0, 2.0, 1.0])):
        res = eig_sym3(A)
        np.testing.assert_allclose(A @ res[1:], res[1:] * res[0], atol=1e-14)
        assert (np.diff(res[0]) <= 0).all()


def test_plane_normal_is_local_z_and_frame_covariance():
    rng = np.random.default_rng(7)
    uv = rng.random((2000, 2)) * [4.0, 2.0]
    X = np.c_[uv, 0.001 * rng.normal(size=2000)]
    # random rotation + translation of the plane
    Q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    Q *= np.sign(np.linalg.det(Q))
    Xw = X @ Q.T + [5.0, -2.0, 1.0]
    C = Xw[:10]
    out = sp.extract(Xw, C, 200)
    normal = Q[:, 2]
    ez = out.rotations[:, :, 2]
    np.testing.assert_allclose(np.abs(ez @ normal), 1.0, atol=1e-3)
    assert np.abs(out.local[..., 2]).max() < 0.02
    # rotating the whole cloud rotates the frames (third-moment signs are covariant)
    Q2, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    Q2 *= np.sign(np.linalg.det(Q2))
    out2 = sp.extract(Xw @ Q2.T, C @ Q2.T, 200)
    np.testing.assert_allclose(out2.local, out.local, atol=1e-4)
    np.testing.assert_allclose(out2.rotations, Q2 @ out.rotations, atol=1e-4)


def test_sign_rule_third_moment():
    rng = np.random.default_rng(8)
    X = rng.gamma(2.0, size=(1500, 3)) * [3.0, 1.5, 0.4]
    out = sp.extract(X, X[:40], 150)
    m3 = (out.local.astype(np.float64) ** 3).sum(1)
    assert (m3[:, 0] > 0).all() and (m3[:, 1] > 0).all()


def test_symmetric_grid_uses_component_fallback_and_is_deterministic():
    g = np.stack(np.meshgrid(np.arange(-4, 5), np.arange(-2, 3), [0.0], indexing="ij"), -1).reshape(-1, 3)
    g = g * [1.0, 1.0, 1.0]
    out = sp.extract(g, [[0.0, 0.0, 0.0]], len(g))
    R = out.rotations[0]
    # symmetric patch: the third moments vanish; largest component positive
    np.testing.assert_allclose(R, np.eye(3), atol=1e-6)
    out2 = sp.extract(g, [[0.0, 0.0, 0.0]], len(g), workers=1)
    np.testing.assert_array_equal(out.local, out2.local)


def test_all_duplicate_patch():
    X = np.vstack([np.ones((10, 3)), np.random.default_rng(9).random((20, 3)) + 5])
    out = sp.extract(X, [[1.0, 1.0, 1.0]], 10)
    assert out.radii[0] == 0
    assert (out.local == 0).all()
    np.testing.assert_array_equal(out.rotations[0], np.eye(3, dtype=np.float32))
    assert sorted(out.indices[0]) == list(range(10))


def test_duplicates_in_cloud():
    rng = np.random.default_rng(10)
    base = rng.gamma(2.0, size=(300, 3)) * [3.0, 1.5, 0.4]
    X = np.repeat(base, 3, axis=0)
    out = sp.extract(X, base[:20], 60)
    check_patches(X, base[:20], 60, out)


def test_deterministic_and_workers_independent():
    rng = np.random.default_rng(11)
    X = rng.normal(size=(5000, 3)) * [2, 1, 0.1]
    C = X[:300]
    a = sp.extract(X, C, 100, workers=1)
    b = sp.extract(X, C, 100, workers=-1)
    c = sp.extract(X, C, 100, workers=3)
    for x, y, z in zip(a, b, c):
        np.testing.assert_array_equal(x, y)
        np.testing.assert_array_equal(x, z)


def test_extract_at_and_tree_reuse():
    rng = np.random.default_rng(12)
    X = rng.normal(size=(1000, 3)) * [2, 1, 0.3]
    ci = np.array([3, 500, 999])
    tree = KDTree(X)
    a = sp.extract_at(X, ci, 50)
    b = sp.extract(None, X[ci], 50, tree=tree)
    c = sp.extract_at(None, ci, 50, tree=tree)
    for x, y, z in zip(a, b, c):
        np.testing.assert_array_equal(x, y)
        np.testing.assert_array_equal(x, z)
    np.testing.assert_array_equal(a.indices[:, 0], ci)


def test_patch_size_rule():
    X = np.random.default_rng(13).random((30, 3))
    with pytest.raises(ValueError, match="patch_size"):
        sp.extract(X, X[:2], 31)
    out = sp.extract(X, X[:2], 700, allow_smaller=True)
    assert out.indices.shape == (2, 30)
    check_patches(X, X[:2], 30, out, strict_frame=False)


def test_extract_bad_input():
    X = np.random.default_rng(14).random((30, 3))
    with pytest.raises(ValueError, match="centers"):
        sp.extract(X, np.zeros((2, 2)), 5)
    with pytest.raises(ValueError, match="centers"):
        sp.extract(X, [[np.nan, 0, 0]], 5)
    with pytest.raises(ValueError, match="points"):
        sp.extract(np.zeros((0, 3)), X[:1], 5)
    with pytest.raises(ValueError, match="points"):
        sp.extract(X[:, :2], X[:1], 5)
    with pytest.raises(ValueError, match="patch_size"):
        sp.extract(X, X[:1], 0)
    with pytest.raises(ValueError, match="workers"):
        sp.extract(X, X[:1], 5, workers=0)
    with pytest.raises(ValueError, match="points"):
        sp.extract(X[:10], X[:1], 5, tree=KDTree(X))
    with pytest.raises(TypeError, match="tree"):
        sp.extract(X, X[:1], 5, tree="not a tree")
    with pytest.raises(ValueError, match="center_indices"):
        sp.extract_at(X, [30], 5)
    with pytest.raises(ValueError, match="center_indices"):
        sp.extract_at(X, [[1]], 5)
    out = sp.extract(X, np.zeros((0, 3)), 5)
    assert out.local.shape == (0, 5, 3)


# ---------------------------------------------------------------- graph

def ref_graph(local, k):
    x = local.astype(np.float64)
    B, P, _ = x.shape
    d2 = ((x[:, :, None] - x[:, None]) ** 2).sum(-1)
    d2[:, np.arange(P), np.arange(P)] = -1.0  # self first
    return d2


@pytest.mark.parametrize("B,P,k", [(1, 1, 1), (3, 5, 5), (4, 64, 16), (2, 700, 16), (5, 100, 1), (2, 50, 33)])
def test_graph_matches_brute_force(B, P, k):
    rng = np.random.default_rng(B * P + k)
    local = rng.normal(size=(B, P, 3)).astype(np.float32)
    g = sp.graph(local, k)
    assert g.shape == (B, P, k) and g.dtype == np.int64
    np.testing.assert_array_equal(g[:, :, 0], np.tile(np.arange(P), (B, 1)))
    assert g.min() >= 0 and g.max() < P
    d2 = ref_graph(local, k)
    got = np.take_along_axis(d2, g, axis=2)
    want = np.sort(d2, axis=2)[:, :, :k]
    np.testing.assert_allclose(got, want, atol=1e-5)
    s = np.sort(g, axis=2)
    assert (np.diff(s, axis=2) > 0).all()


def test_graph_duplicates_ties_and_input_kinds():
    x = np.zeros((2, 8, 3), np.float32)
    x[:, 4:, 0] = 1.0
    g = sp.graph(x, 4)
    # ties broken by index, self first
    np.testing.assert_array_equal(g[0, 0], [0, 1, 2, 3])
    np.testing.assert_array_equal(g[0, 5], [5, 4, 6, 7])
    x64 = np.random.default_rng(0).normal(size=(3, 40, 6))[:, :, ::2]
    g64 = sp.graph(x64, 8)
    np.testing.assert_array_equal(g64, sp.graph(np.ascontiguousarray(x64, np.float32), 8))
    np.testing.assert_array_equal(sp.graph(x64, 8, workers=1), g64)
    torch = pytest.importorskip("torch")
    gt = sp.graph(torch.from_numpy(np.ascontiguousarray(x64, np.float32)), 8)
    assert isinstance(gt, torch.Tensor) and gt.dtype == torch.int64
    np.testing.assert_array_equal(gt.numpy(), g64)


@pytest.mark.parametrize("kind", ["normal", "ties", "duplicates", "huge", "flat", "patch"])
def test_graph_methods_identical(kind):
    # The exact paths of _core.patch_graph give the same rows bit for bit: the scalar
    # loop, the AVX2 threshold select and auto (which picks the select with AVX2), on
    # sizes around the select's block of 8 and its count-ranking limit. The per-patch
    # kd-tree finds the same neighbours but orders exact distance ties its own way.
    from sne import _core

    rng = np.random.default_rng(len(kind))
    for P, k in [(1, 1), (2, 2), (7, 3), (9, 9), (40, 16), (97, 16), (256, 16), (300, 40), (700, 16)]:
        x = rng.normal(size=(3, P, 3))
        if kind == "ties":
            x = np.round(x * 2) / 2
        elif kind == "duplicates":
            x[:, : (P + 1) // 2] = x[:, :1]
        elif kind == "huge":  # near the boundary's 1e18 limit: squares near 1e36
            x = np.clip(x, -3.0, 3.0) * 3e17
        elif kind == "flat":
            x[:, :, 2] *= 1e-4
        elif kind == "patch":  # real patches: nearest-first points of a surface, unit radius; many
            # near-ties at float32 resolution, where an FMA-contracted distance would reorder them
            x = rng.uniform(-1, 1, size=(24, P, 3)) * [1.0, 1.0, 0.01]
            x = np.take_along_axis(x, np.argsort((x**2).sum(-1), axis=1)[:, :, None], axis=1)
        x = np.ascontiguousarray(x, dtype=np.float32)
        brute = _core.patch_graph(x, k, 1, 1)
        for method in (0, 3):
            np.testing.assert_array_equal(_core.patch_graph(x, k, 2, method), brute, err_msg=f"P={P} k={k} m={method}")
        tree = _core.patch_graph(x, k, 2, 2)
        if kind in ("ties", "duplicates"):
            d2 = ref_graph(x, k)
            np.testing.assert_array_equal(np.take_along_axis(d2, tree, axis=2), np.take_along_axis(d2, brute, axis=2))
        else:
            np.testing.assert_array_equal(tree, brute)
    if kind == "normal":  # the float64 reference agrees with the brute force itself
        x = np.ascontiguousarray(rng.normal(size=(2, 256, 3)), dtype=np.float32)
        g = _core.patch_graph(x, 16, 1, 3)
        d2 = ref_graph(x, 16)
        np.testing.assert_allclose(np.take_along_axis(d2, g, axis=2), np.sort(d2, axis=2)[:, :, :16], atol=1e-5)


def test_graph_bad_input():
    x = np.zeros((2, 10, 3), np.float32)
    with pytest.raises(ValueError, match="k"):
        sp.graph(x, 11)
    with pytest.raises(ValueError, match="k"):
        sp.graph(x, 0)
    with pytest.raises(ValueError, match="local"):
        sp.graph(np.zeros((10, 3)), 2)
    with pytest.raises(ValueError, match="local"):
        sp.graph(np.zeros((2, 0, 3)), 1)
    with pytest.raises(ValueError, match="local"):
        sp.graph(np.full((1, 3, 3), np.nan), 1)
    with pytest.raises(ValueError, match="local: coordinate 0 .* beyond 1e18"):  # squares would overflow
        sp.graph(np.full((1, 3, 3), 1e19), 2)
    with pytest.raises(ValueError, match="workers"):
        sp.graph(x, 2, workers=-3)
    assert sp.graph(np.zeros((0, 10, 3)), 3).shape == (0, 10, 3)


# ---------------------------------------------------------------- frames

def test_to_world_to_local_roundtrip():
    rng = np.random.default_rng(15)
    X = rng.normal(size=(800, 3)) * [2, 1, 0.2]
    out = sp.extract(X, X[:12], 40)
    n = rng.normal(size=(12, 40, 3)).astype(np.float32)
    nl = sp.to_local(n, out.rotations)
    np.testing.assert_allclose(sp.to_world(nl, out.rotations), n, atol=1e-5)
    # explicit formulas: n_world = R @ n_local
    R = out.rotations
    np.testing.assert_allclose(sp.to_world(n[:, 0], R), np.einsum("bij,bj->bi", R, n[:, 0]), atol=1e-5)
    np.testing.assert_allclose(nl, np.einsum("bji,bpj->bpi", R, n), atol=1e-5)
    # world points -> local reproduces the patch coordinates
    c = X[:12]
    D = X[out.indices] - c[:, None]
    np.testing.assert_allclose(sp.to_local(D, R) / out.radii[:, None, None], out.local, atol=1e-5)
    torch = pytest.importorskip("torch")
    tw = sp.to_world(torch.from_numpy(nl), torch.from_numpy(R))
    assert isinstance(tw, torch.Tensor)
    np.testing.assert_allclose(tw.numpy(), n, atol=1e-5)
    tl = sp.to_local(torch.from_numpy(n[:, 0]), R)
    np.testing.assert_allclose(tl.numpy(), nl[:, 0], atol=1e-5)


def test_to_world_bad_shapes():
    R = np.tile(np.eye(3), (4, 1, 1))
    with pytest.raises(ValueError, match="vectors"):
        sp.to_world(np.zeros((3, 3)), R)
    with pytest.raises(ValueError, match="rotations"):
        sp.to_world(np.zeros((4, 3)), np.eye(3))


def test_extract_neighbours_equal_tree_query_many_centres():
    # > 256 centres: Morton order + ball bounded by the previous patch; must
    # give the plain k-NN result (compared through distances: which of several
    # points tied at the k-th distance is kept may differ)
    rng = np.random.default_rng(16)
    X = np.round(rng.random((4000, 3)) * 20) / 20  # many exact ties
    tree = KDTree(X)
    C = np.vstack([X[rng.choice(4000, 500, replace=False)], rng.random((100, 3))])
    out = sp.extract(None, C, 120, tree=tree)
    d, idx = tree.query(C, 120)
    Xf = tree.data.astype(np.float64)
    Cf = C.astype(np.float32).astype(np.float64)
    got = np.linalg.norm(Xf[out.indices] - Cf[:, None], axis=2)
    np.testing.assert_allclose(got, d, atol=1e-6)
    assert (np.sort(out.indices, 1)[:, 1:] != np.sort(out.indices, 1)[:, :-1]).all()
    agree = (out.indices == idx).mean()
    assert agree > 0.99
