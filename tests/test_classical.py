"""sne.classical: PCA and n-jet normals against NumPy references and analytic shapes."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from sne.classical import classical_normals


def _canon(n):
    n = n / np.linalg.norm(n, axis=-1, keepdims=True)
    m = np.argmax(np.abs(n), axis=-1)
    s = np.sign(np.take_along_axis(n, m[..., None], -1))
    return n * s


def _ref_pca(nb):
    c = nb - nb.mean(0)
    w, v = np.linalg.eigh(c.T @ c / len(nb))
    return v[:, 0], v


def _ref_jet(q, nb, order):
    """NumPy n-jet: PCA frame, centred at q, scaled by the max distance, lstsq."""
    nrm, v = _ref_pca(nb)
    e1, e2 = v[:, 2], v[:, 1]
    d = nb - q
    h = np.linalg.norm(d, axis=1).max()
    x, y, z = d @ e1 / h, d @ e2 / h, d @ nrm / h
    cols = [x ** (deg - j) * y ** j for deg in range(order + 1) for j in range(deg + 1)]
    coef = np.linalg.lstsq(np.stack(cols, 1), z, rcond=None)[0]
    return -coef[1] * e1 - coef[2] * e2 + nrm


def _reference(points, method, k, order=2):
    pts = np.asarray(points, dtype=np.float64)
    # Neighbours by distance on the float32 coordinates the kernel sees.
    _, idx = cKDTree(pts).query(pts, k=k)
    out = np.empty_like(pts)
    for i in range(len(pts)):
        nb = pts[idx[i]]
        out[i] = _ref_pca(nb)[0] if method == "pca" else _ref_jet(pts[i], nb, order)
    return _canon(out)


def _angle_deg(a, b):
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    a, b = np.broadcast_arrays(a, b)
    # atan2 of |a x b| and |a . b|: accurate near 0 degrees, unlike arccos.
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.abs((a * b).sum(-1))))


def _patch_cloud(rng, n):
    """Random bumpy height field plus noise (generic: no ties in kNN)."""
    xy = rng.uniform(-1, 1, size=(n, 2))
    z = 0.3 * np.sin(2 * xy[:, 0]) * np.cos(3 * xy[:, 1]) + 0.01 * rng.normal(size=n)
    return np.column_stack([xy, z])


@pytest.mark.parametrize("method,order", [("pca", 2), ("jet", 1), ("jet", 2), ("jet", 3), ("jet", 4)])
@pytest.mark.parametrize("n,k", [(200, 16), (500, 30)])
def test_against_numpy_reference(method, order, n, k):
    rng = np.random.default_rng(n + k + order)
    pts = _patch_cloud(rng, n).astype(np.float32)
    got, info = classical_normals(pts, method=method, k=k, order=order, return_info=True)
    ref = _reference(pts, method, k, order)
    assert got.dtype == np.float32 and got.shape == (n, 3)
    np.testing.assert_allclose(np.linalg.norm(got, axis=1), 1, atol=1e-5)
    ok = info["status"] == 0
    assert ok.mean() > 0.95
    # Same sign convention, so compare the vectors themselves.
    np.testing.assert_allclose(got[ok], ref[ok], atol=2e-3)
    assert info["degenerate"] == 0


def test_sign_convention_largest_component_positive():
    rng = np.random.default_rng(1)
    n = classical_normals(_patch_cloud(rng, 300), k=20)
    big = np.take_along_axis(n, np.argmax(np.abs(n), 1)[:, None], 1)
    assert (big > 0).all()


def test_float64_noncontiguous_and_offset_match_float32():
    rng = np.random.default_rng(2)
    pts = _patch_cloud(rng, 400)
    base = classical_normals(pts.astype(np.float32), "jet", k=20)
    # Non-contiguous float64 view, far from the origin: centred in float64 first.
    wide = np.zeros((400, 6))
    wide[:, ::2] = pts + 1e4
    got = classical_normals(wide[:, ::2], "jet", k=20)
    assert _angle_deg(got, base).max() < 0.5
    got = classical_normals(pts.tolist(), "pca", k=20)
    assert got.shape == (400, 3)


def test_plane_exact():
    rng = np.random.default_rng(3)
    uv = rng.uniform(-1, 1, size=(2000, 2))
    a, b = np.array([1.0, 2.0, 0.5]), np.array([-0.3, 0.4, 1.0])
    pts = uv[:, :1] * a + uv[:, 1:] * b + np.array([5.0, -2.0, 3.0])
    truth = np.cross(a, b)
    for method in ("pca", "jet"):
        n = classical_normals(pts, method, k=30)
        assert _angle_deg(n, truth[None]).max() < 1e-3


def _sphere(rng, n):
    p = rng.normal(size=(n, 3))
    return p / np.linalg.norm(p, axis=1, keepdims=True)


def test_sphere_and_cylinder_near_zero_and_jet_beats_pca():
    rng = np.random.default_rng(4)
    s = _sphere(rng, 20000)
    pca = _angle_deg(classical_normals(s, "pca", k=64), s)
    jet = _angle_deg(classical_normals(s, "jet", k=64), s)
    assert jet.mean() < 0.05 and jet.max() < 0.5
    assert pca.mean() < 1.0
    assert jet.mean() < 0.2 * pca.mean()  # PCA is biased by curvature, the jet is not

    t = rng.uniform(0, 2 * np.pi, 20000)
    h = rng.uniform(-3, 3, 20000)
    cyl = np.column_stack([np.cos(t), np.sin(t), h])
    truth = np.column_stack([np.cos(t), np.sin(t), np.zeros_like(t)])
    inner = np.abs(h) < 2.5  # away from the open ends
    pca = _angle_deg(classical_normals(cyl, "pca", k=64), truth)[inner]
    jet = _angle_deg(classical_normals(cyl, "jet", k=64), truth)[inner]
    assert jet.mean() < 0.05 and pca.mean() < 1.0
    assert jet.mean() < 0.5 * pca.mean()


def test_radius_and_hybrid_neighbourhoods():
    rng = np.random.default_rng(5)
    pts = _patch_cloud(rng, 1000)
    r = 0.15
    n, info = classical_normals(pts, "pca", radius=r, return_info=True)
    tree = cKDTree(pts.astype(np.float32).astype(np.float64))
    counts = np.array([len(x) for x in tree.query_ball_point(pts, r)])
    assert np.abs(info["neighbours"] - counts).max() <= 1  # float32 boundary cases
    for i in range(0, 1000, 97):
        nb = pts[tree.query_ball_point(pts[i], r)]
        if len(nb) >= 3:
            assert _angle_deg(n[i], _ref_pca(nb)[0]) < 0.1
    n2, info2 = classical_normals(pts, "jet", k=12, radius=r, return_info=True)
    assert info2["neighbours"].max() <= 12
    assert (info2["neighbours"] <= np.minimum(counts + 1, 12)).all()


def test_radius_too_small_for_jet_falls_back_and_counts():
    rng = np.random.default_rng(6)
    pts = _patch_cloud(rng, 500)
    n, info = classical_normals(pts, "jet", radius=0.12, order=4, return_info=True)
    few = info["neighbours"] < 15
    assert few.any()
    st = info["status"]
    assert (st[few & (info["neighbours"] >= 3)] != 0).all()
    assert info["jet_fallback"] == int((st == 1).sum()) > 0
    assert np.isfinite(n).all()
    pca = classical_normals(pts, "pca", radius=0.12)
    fb = st == 1
    np.testing.assert_allclose(n[fb], pca[fb], atol=1e-6)


def test_degenerate_identical_and_collinear():
    same = np.ones((40, 3))
    for method in ("pca", "jet"):
        n, info = classical_normals(same, method, k=10, return_info=True)
        assert np.isfinite(n).all()
        np.testing.assert_array_equal(n, np.tile([0, 0, 1], (40, 1)).astype(np.float32))
        assert info["identical"] == 40 and info["degenerate"] == 40

    d = np.array([1.0, 2.0, 3.0])
    line = np.linspace(-1, 1, 60)[:, None] * d + 100.0
    for method in ("pca", "jet"):
        n, info = classical_normals(line, method, k=10, return_info=True)
        assert np.isfinite(n).all()
        assert info["collinear"] == 60
        np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1, atol=1e-6)
        assert np.abs(n @ (d / np.linalg.norm(d))).max() < 1e-5

    # Mixed: duplicates of a few points inside a normal cloud.
    rng = np.random.default_rng(7)
    pts = _patch_cloud(rng, 300)
    pts[:50] = pts[0]
    n, info = classical_normals(pts, "jet", k=20, return_info=True)
    assert np.isfinite(n).all()
    assert info["degenerate"] + info["jet_fallback"] >= 1


def test_workers_give_identical_results():
    rng = np.random.default_rng(8)
    pts = _patch_cloud(rng, 5000)
    a = classical_normals(pts, "jet", k=20, workers=1)
    b = classical_normals(pts, "jet", k=20, workers=2)
    np.testing.assert_array_equal(a, b)


def test_api_dispatch():
    import sne

    rng = np.random.default_rng(9)
    pts = _patch_cloud(rng, 200)
    # The api may convert to float32 before the call (rounding differs by ~1e-7).
    got = sne.estimate_normals(pts, method="jet", k=16, order=3)
    np.testing.assert_allclose(got, classical_normals(pts, "jet", k=16, order=3), atol=1e-4)


@pytest.mark.parametrize(
    "kwargs,exc,match",
    [
        (dict(points=np.zeros((10, 2))), ValueError, "shape"),
        (dict(points=np.zeros((0, 3))), ValueError, "empty"),
        (dict(points=np.array([[0, 0, np.nan]] * 40)), ValueError, "NaN"),
        (dict(points=np.array([[0, 0, np.inf]] * 40)), ValueError, "NaN or inf"),
        (dict(k=50), ValueError, "exceeds"),
        (dict(k=0), ValueError, "k: expected an int >= 3"),
        (dict(k=2), ValueError, "k: expected an int >= 3"),
        (dict(k=3.5), TypeError, "k: expected an int"),
        (dict(k=True), TypeError, "k: expected an int"),
        (dict(method="svd"), ValueError, "method"),
        (dict(method="jet", order=5), ValueError, "order"),
        (dict(method="jet", order=0), ValueError, "order"),
        (dict(method="jet", k=5, order=2), ValueError, "too small"),
        (dict(radius=-1.0), ValueError, "radius"),
        (dict(radius=float("nan")), ValueError, "radius"),
        (dict(workers=0), ValueError, "workers"),
        (dict(workers=-2), ValueError, "workers"),
        (dict(points=np.zeros((20, 3))), ValueError, "default k"),
        (dict(points=np.array([["a", "b", "c"]] * 40)), TypeError, "numeric"),
    ],
)
def test_validation(kwargs, exc, match):
    args = dict(points=np.random.default_rng(0).normal(size=(40, 3)), k=10)
    if "points" in kwargs and "k" not in kwargs and match == "default k":
        args.pop("k")
    args.update(kwargs)
    with pytest.raises(exc, match=match):
        classical_normals(**args)


def test_reach_is_the_neighbourhood_ball():
    """info["reach"]: the k-th neighbour distance (scipy reference), capped by the radius;
    georeferenced input, so the frame's scale is exercised."""
    rng = np.random.default_rng(5)
    pts = rng.random((3000, 3)) * [40.0, 30.0, 1.0] + [512000.0, 4500000.0, 200.0]
    kth = cKDTree(pts).query(pts, 20)[0][:, -1]
    _, info = classical_normals(pts, "pca", k=20, return_info=True)
    np.testing.assert_allclose(info["reach"], kth, rtol=1e-5, atol=1e-5)
    _, info = classical_normals(pts, "pca", k=20, radius=1.5, return_info=True)
    np.testing.assert_allclose(info["reach"], np.minimum(kth, 1.5), rtol=1e-5, atol=1e-5)
    _, info = classical_normals(pts, "jet", radius=2.0, return_info=True)
    np.testing.assert_allclose(info["reach"], 2.0, rtol=1e-6)
