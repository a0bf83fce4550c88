"""Whole-cloud prediction: cover, merge, streaming, per-point mode, bad clouds."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from sne import KDTree, estimate_normals
from sne import patches as sp
from sne._validate import as_cloud
from sne.data.shapes import sample_analytic
from sne.dedupe import dedupe as _dedupe
from sne.merge import merge_normals
from sne.nn.model import ModelConfig, SNETransformer
from sne.predict import predict_normals, select_centers


def tiny_model(patch_size=64, k_graph=8, seed=0):
    torch.manual_seed(seed)
    return SNETransformer(ModelConfig(patch_size=patch_size, k_graph=k_graph, dim=16, layers=1, heads=2)).eval()


class PlaneModel(nn.Module):
    """Predicts the local z axis for every point: the patch's PCA normal."""

    def __init__(self, patch_size=32, k_graph=8):
        super().__init__()
        self.config = ModelConfig(patch_size=patch_size, k_graph=k_graph, dim=16, layers=1, heads=2)
        self.dummy = nn.Parameter(torch.zeros(1))

    def forward(self, local, graph):
        assert graph.shape[:2] == local.shape[:2] and graph.dtype == torch.int64
        out = torch.zeros_like(local)
        out[..., 2] = 1.0
        return out


def cloud(n=1500, name="torus", seed=0):
    pts, _ = sample_analytic(name, n, np.random.default_rng(seed))[:2]
    return np.asarray(pts, dtype=np.float32)


def unit_rows(a):
    return np.allclose(np.linalg.norm(a, axis=1), 1.0, atol=1e-4)


# ----------------------------------------------------------------------------- cover


def inplane_covered(pts, tree, centres, P, frac):
    """Brute force from the definition: points with in-plane distance <= sqrt(frac) in a centre's patch."""
    p = sp.extract_at(pts, centres, P, tree=tree)
    covered = np.zeros(len(pts), bool)
    for idx, loc in zip(np.asarray(p.indices), np.asarray(p.local)):
        r = np.hypot(loc[:, 0], loc[:, 1])
        covered[idx[r <= np.sqrt(frac)]] = True
    return covered


@pytest.mark.parametrize("n,P,frac", [(500, 32, 0.3), (2000, 64, 0.3), (3000, 200, 0.5), (300, 300, 0.3)])
def test_cover_reaches_every_point(n, P, frac):
    pts = cloud(n, seed=n)
    tree = KDTree(pts)
    centres = select_centers(pts, P, frac, tree=tree, seed=1)
    assert centres.dtype == np.int64 and len(np.unique(centres)) == len(centres)
    # Every point is in the inner (in-plane) part of some patch that predict_normals extracts.
    assert inplane_covered(pts, tree, centres, min(P, n), frac).all()
    # Far fewer patches than points: a flat patch's inner part holds ~frac * P points.
    if P < n:
        assert len(centres) < 4 * n / (frac * P)


def test_cover_on_noisy_slab_needs_fewer_patches_than_3d_balls():
    # The reason for the in-plane rule: a noisy sheet, whose 3-D kNN balls miss the
    # layer's outer points, still gets a 2-D-like cover.
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-1, 1, (20000, 2)), rng.normal(0, 0.02, 20000)].astype(np.float32)
    tree = KDTree(pts)
    centres = select_centers(pts, 256, 0.3, tree=tree)
    assert inplane_covered(pts, tree, centres, 256, 0.3).all()
    # Measured: 1.86 x N / (0.3 P) here; the 3-D 77-nearest rule needed 2.33 x.
    assert len(centres) < 2.1 * 20000 / (0.3 * 256)


def test_lloyd_relaxation_needs_fewer_patches():
    # Random greedy centres cluster; the Lloyd steps even them out (measured -11 % on a torus).
    pts = cloud(20000, seed=3)
    tree = KDTree(pts)
    plain = select_centers(pts, 256, 0.3, tree=tree, relax_iterations=0)
    relaxed = select_centers(pts, 256, 0.3, tree=tree, relax_iterations=4)
    assert inplane_covered(pts, tree, plain, 256, 0.3).all()
    assert inplane_covered(pts, tree, relaxed, 256, 0.3).all()
    assert len(relaxed) < 0.95 * len(plain)


def test_cover_block_size_does_not_change_result():
    pts = cloud(3000, seed=5)
    for relax in (0, 4):
        a = select_centers(pts, 64, 0.3, seed=2, block_size=7, relax_iterations=relax)
        b = select_centers(pts, 64, 0.3, seed=2, block_size=1000, relax_iterations=relax)
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("relax", [0, 3])
def test_cover_min_radius_matches_its_patches(relax):
    # The outlier guard's r_min: the narrowest final cover patch holding each point.
    from sne.cover import cover as _cover

    pts = cloud(3000, seed=6)
    tree = KDTree(pts)
    centres, r_min = _cover(pts, 64, 0.35, tree=tree, relax_iterations=relax, min_radius=True)
    np.testing.assert_array_equal(centres, select_centers(pts, 64, 0.35, tree=tree, relax_iterations=relax))
    p = sp.extract_at(pts, centres, 64, tree=tree)
    ref = np.full(len(pts), np.inf)
    for idx, r in zip(np.asarray(p.indices), np.asarray(p.radii)):
        ref[idx] = np.minimum(ref[idx], r)
    np.testing.assert_array_equal(r_min, ref)
    assert _cover(pts, 64, 0.35, tree=tree)[1] is None


def test_cover_bad_arguments():
    pts = cloud(500)
    with pytest.raises(ValueError, match="cover_fraction"):
        select_centers(pts, 32, 0.0)
    with pytest.raises(ValueError, match="patch_size"):
        select_centers(pts, 0)
    with pytest.raises(ValueError, match=r"shape \(N, 3\)"):
        select_centers(pts[:, :2], 32)
    with pytest.raises(ValueError, match="tree holds"):
        select_centers(pts, 32, tree=KDTree(pts[:100]))


def test_cover_candidates_subset():
    pts = cloud(2000)
    cand = np.random.default_rng(0).choice(2000, 50, replace=False)
    tree = KDTree(pts)
    centres = select_centers(pts, 64, 0.3, tree=tree, candidates=cand)
    assert inplane_covered(pts, tree, centres, 64, 0.3)[cand].all()
    assert np.isin(centres, cand).all() and len(centres) <= 50


# ----------------------------------------------------------------------------- duplicates


def test_dedupe_matches_numpy_unique():
    rng = np.random.default_rng(0)
    base = rng.normal(size=(200, 3)).astype(np.float32)
    base[0] = [0.0, -0.0, 1.0]
    pts = np.r_[base, base[rng.integers(0, 200, 300)], [[-0.0, 0.0, 1.0]]].astype(np.float32)
    keep, inverse = _dedupe(pts)
    np.testing.assert_array_equal(pts[keep][inverse], pts + np.float32(0))
    assert len(keep) == len(np.unique(pts + np.float32(0), axis=0)) == 200
    assert np.all(np.diff(keep) > 0)
    assert _dedupe(base) is None


def test_duplicates_share_the_distinct_points_prediction():
    model = tiny_model()
    rng = np.random.default_rng(1)
    uniq = cloud(600, seed=4)
    copies = rng.integers(0, 600, 1400)  # a heavy pile of exact copies
    pts = np.r_[uniq, uniq[copies]]
    got, info = predict_normals(pts, model=model, threads=1, return_info=True)
    ref = predict_normals(uniq, model=model, threads=1)
    assert info["n_unique"] == 600 and np.isfinite(got).all()
    np.testing.assert_allclose(got, np.r_[ref, ref[copies]], atol=1e-6)
    q = np.array([0, 650, 1999])
    got_q = predict_normals(pts, model=model, mode="per-point", query_indices=q, threads=1)
    ref_q = predict_normals(uniq, model=model, mode="per-point",
                            query_indices=np.r_[0, copies[[50, 1399]]], threads=1)
    np.testing.assert_allclose(got_q, ref_q, atol=1e-6)


def test_far_outliers_do_not_pollute_the_surface():
    # PlaneModel answers each patch's PCA normal, so a patch centred on a stray point far
    # off a plane predicts a wrong normal for the plane points it reaches.
    rng = np.random.default_rng(2)
    plane = np.c_[rng.uniform(-1, 1, (4000, 2)), np.zeros(4000)].astype(np.float32)
    stray = np.c_[rng.uniform(-1, 1, (40, 2)), rng.uniform(0.3, 0.6, 40)].astype(np.float32)
    pts = np.r_[plane, stray]
    model = PlaneModel(patch_size=32)

    def err(ratio):
        n = predict_normals(pts, model=model, threads=1, outlier_ratio=ratio)[:4000]
        return np.degrees(np.arccos(np.clip(np.abs(n[:, 2]), 0, 1)))

    plain, guarded = err(None), err(1.5)
    assert np.sqrt(np.mean(guarded**2)) < 0.5 * np.sqrt(np.mean(plain**2))
    # An evenly sampled cloud has patches of about one size: the guard changes nothing
    # at a ratio of 3, and next to nothing at 1.5 (small P = 32 patches vary in radius).
    sph = cloud(3000, name="sphere", seed=1)
    ref = predict_normals(sph, model=model, threads=1, outlier_ratio=None)
    np.testing.assert_array_equal(ref, predict_normals(sph, model=model, threads=1, outlier_ratio=3.0))
    near = predict_normals(sph, model=model, threads=1, outlier_ratio=1.5)
    assert np.degrees(np.arccos(np.clip(np.abs(np.sum(ref * near, axis=1)), 0, 1))).max() < 2.0


def test_all_duplicates():
    pts = np.ones((300, 3), np.float32)
    n = predict_normals(pts, model=tiny_model(), threads=1)
    assert np.isfinite(n).all() and unit_rows(n)
    assert np.allclose(n, n[0])


# ----------------------------------------------------------------------------- merge


def reference_merge(n, idx, nrm, w):
    out = np.full((n, 3), np.nan)
    for i in range(n):
        sel = idx == i
        if not sel.any():
            continue
        m = np.einsum("e,ei,ej->ij", w[sel], nrm[sel], nrm[sel])
        v = np.linalg.eigh(m)[1][:, -1]
        best = np.flatnonzero(sel)[np.argmax(w[sel])]
        out[i] = v * np.sign(v @ nrm[best])
    return out


def test_merge_matches_reference_and_ignores_sign_flips():
    rng = np.random.default_rng(3)
    n, e = 40, 400
    idx = rng.integers(0, n - 2, e)  # last two points get nothing
    base = rng.standard_normal((n, 3))
    nrm = base[idx] + 0.3 * rng.standard_normal((e, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    w = rng.random(e) + 0.01
    got = merge_normals(n, idx, nrm, w)
    ref = reference_merge(n, idx, nrm, w)
    np.testing.assert_allclose(got[:-2], ref[:-2], atol=1e-5)
    assert np.isnan(got[-2:]).all()
    flip = np.where(rng.random(e) < 0.5, -1.0, 1.0)
    got_flipped = merge_normals(n, idx, nrm * flip[:, None], w)
    # Unoriented: same line; the sign follows the best contribution.
    np.testing.assert_allclose(np.abs(np.sum(got_flipped[:-2] * got[:-2], axis=1)), 1.0, atol=1e-5)
    # A point seen by a single patch gets exactly that prediction.
    one = merge_normals(3, np.array([0, 1, 2]), nrm[:3], w[:3])
    np.testing.assert_allclose(one, nrm[:3], atol=1e-6)


def test_merge_bad_input_and_skips():
    with pytest.raises(ValueError, match="indices must lie in"):
        merge_normals(3, np.array([0, 3]), np.eye(3)[:2], np.ones(2))
    with pytest.raises(ValueError, match="matching lengths"):
        merge_normals(3, np.array([0, 1]), np.eye(3), np.ones(2))
    # NaN normals and non-positive weights contribute nothing.
    nrm = np.array([[np.nan, 0, 0], [0, 0, 1.0], [1.0, 0, 0]])
    got = merge_normals(2, np.array([0, 0, 1]), nrm, np.array([1.0, 0.5, 0.0]))
    np.testing.assert_allclose(got[0], [0, 0, 1], atol=1e-6)
    assert np.isnan(got[1]).all()


def test_merge_prefers_heavy_contributions():
    a = np.array([[0, 0, 1.0], [1.0, 0, 0]])
    got = merge_normals(1, np.array([0, 0]), a, np.array([0.9, 0.1]))
    np.testing.assert_allclose(np.abs(got[0]), [0, 0, 1], atol=1e-6)


# ----------------------------------------------------------------------------- predictor


def test_plane_recovered_in_world_frame():
    # A tilted noisy plane; a model answering the local PCA z axis must give the plane normal
    # back in world coordinates in both modes (tests undoing each patch's rotation).
    rng = np.random.default_rng(0)
    q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    uv = rng.uniform(-1, 1, (800, 2))
    pts = (np.c_[uv, 0.001 * rng.standard_normal(800)] @ q.T + [3, -2, 5]).astype(np.float32)
    normal = q[:, 2]
    for mode in ("cover", "per-point"):
        out = predict_normals(pts, model=PlaneModel(), mode=mode)
        assert out.shape == (800, 3) and out.dtype == np.float32
        np.testing.assert_allclose(np.abs(out @ normal), 1.0, atol=1e-3)


def test_streaming_chunks_give_same_result():
    pts = cloud(1200)
    m = tiny_model()
    a, info = predict_normals(pts, model=m, return_info=True)
    b = predict_normals(pts, model=m, chunk_size=3, batch_size=2)
    c = predict_normals(pts, model=m, chunk_size=7, batch_size=64)
    np.testing.assert_allclose(a, b, atol=1e-5)
    np.testing.assert_allclose(a, c, atol=1e-5)
    assert unit_rows(a)
    assert 0 < info["n_patches"] < 1200 / 4 and info["patch_size"] == 64 and info["k_graph"] == 8


def test_per_point_matches_manual_reference():
    pts = cloud(600)
    m = tiny_model()
    q = np.array([0, 5, 17, 599, 5])
    got = predict_normals(pts, model=m, mode="per-point", query_indices=q)
    assert got.shape == (5, 3)
    p = sp.extract_at(pts, q, 64)
    local = torch.from_numpy(np.asarray(p.local, dtype=np.float32))
    g = torch.as_tensor(np.asarray(sp.graph(np.asarray(p.local, dtype=np.float32), 8)))
    with torch.no_grad():
        out = m(local, g).numpy()
    ref = np.asarray(sp.to_world(np.ascontiguousarray(out[:, :1]), np.asarray(p.rotations)))[:, 0]
    np.testing.assert_allclose(got, ref, atol=1e-5)
    full = predict_normals(pts, model=m, mode="per-point")
    assert full.shape == (600, 3)
    np.testing.assert_allclose(full[q], got, atol=1e-5)


def test_query_indices_cover_mode():
    pts = cloud(1500)
    m = tiny_model()
    q = np.array([3, 99, 1499])
    got, info = predict_normals(pts, model=m, query_indices=q, return_info=True)
    assert got.shape == (3, 3) and unit_rows(got)
    assert info["n_patches"] <= 3
    assert predict_normals(pts, model=m, query_indices=np.array([], dtype=np.int64)).shape == (0, 3)
    with pytest.raises(ValueError, match="query_indices"):
        predict_normals(pts, model=m, query_indices=np.array([1500]))


@pytest.mark.parametrize("n", [3, 10, 63, 64, 65])
def test_fewer_points_than_patch_size(n):
    pts = cloud(n, name="sphere", seed=n)
    out, info = predict_normals(pts, model=tiny_model(), return_info=True)
    assert out.shape == (n, 3) and unit_rows(out)
    assert info["patch_size"] == min(64, n) and info["k_graph"] == min(8, info["patch_size"])
    out = predict_normals(pts, model=tiny_model(), mode="per-point")
    assert out.shape == (n, 3) and unit_rows(out)


def test_too_few_points():
    with pytest.raises(ValueError, match="at least 3"):
        predict_normals(np.zeros((2, 3)), model=tiny_model())
    with pytest.raises(ValueError, match="empty"):
        predict_normals(np.zeros((0, 3)), model=tiny_model())
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        predict_normals(np.zeros((10, 2)), model=tiny_model())


def test_duplicates_and_outliers_give_finite_normals():
    base = cloud(200)
    dup = np.repeat(base, 3, axis=0)
    out = predict_normals(dup, model=tiny_model())
    assert unit_rows(out)
    same = np.ones((50, 3), np.float32)
    assert unit_rows(predict_normals(same, model=tiny_model()))
    outlier = np.vstack([base, [[1e4, -1e4, 1e4]]]).astype(np.float32)
    assert unit_rows(predict_normals(outlier, model=tiny_model()))


def test_nan_rows_rejected_or_dropped():
    pts = cloud(500).astype(np.float64)
    bad = pts.copy()
    bad[[4, 100, 300]] = [np.nan, 0, 0]
    bad[200, 2] = np.inf
    m = tiny_model()
    with pytest.raises(ValueError, match="4 row"):
        predict_normals(bad, model=m)
    out = predict_normals(bad, model=m, drop_invalid=True)
    keep = np.ones(500, bool)
    keep[[4, 100, 200, 300]] = False
    assert out.shape == (500, 3)
    assert np.isnan(out[~keep]).all()
    # The cover is keyed by input rows (so that tiles of a file agree with the whole run).
    np.testing.assert_allclose(out[keep], predict_normals(pts[keep], model=m, point_ids=np.flatnonzero(keep)),
                               atol=1e-5)
    # query indices refer to the caller's rows
    q = predict_normals(bad, model=m, drop_invalid=True, mode="per-point", query_indices=np.array([4, 5]))
    assert np.isnan(q[0]).all() and unit_rows(q[1:])
    with pytest.raises(ValueError, match="valid point"):
        predict_normals(np.full((10, 3), np.nan), model=m, drop_invalid=True)


def test_options_validated_and_restored():
    pts = cloud(300)
    m = tiny_model()
    m.train()
    before = torch.get_num_threads()
    calls = []
    predict_normals(pts, model=m, threads=1, progress=lambda d, t: calls.append((d, t)))
    assert torch.get_num_threads() == before and m.training
    assert calls and calls[-1][0] == calls[-1][1] and all(a[0] < b[0] for a, b in zip(calls, calls[1:]))
    for kwargs, match in [
        (dict(mode="dense"), "mode"),
        (dict(batch_size=0), "batch_size"),
        (dict(threads=0), "threads"),
        (dict(workers=0), "workers"),
        (dict(workers=-2), "workers"),
        (dict(workers=1, threads=1), "not both"),
        (dict(chunk_size=-1), "chunk_size"),
        (dict(cover_fraction=0), "cover_fraction"),
        (dict(first_pass_fraction=1.5), "cover_fraction"),
        (dict(cover_passes=3), "cover_passes"),
        (dict(cover_passes=True), "cover_passes"),
        (dict(refine_spread=-0.1), "refine_spread"),
        (dict(refine_spread=float("nan")), "refine_spread"),
        (dict(outlier_ratio=0), "outlier_ratio"),
        (dict(outlier_ratio=float("nan")), "outlier_ratio"),
        (dict(device="tpu"), "device"),
        (dict(weights="x.pt"), "not both"),
    ]:
        with pytest.raises(ValueError, match=match):
            predict_normals(pts, model=m, **kwargs)
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="CUDA is not available"):
            predict_normals(pts, model=m, device="cuda")
    with pytest.raises(FileNotFoundError):
        predict_normals(pts, weights="/nonexistent/w.pt")


def test_workers_is_the_classical_spelling_of_threads():
    pts = cloud(400)
    m = tiny_model()
    one = predict_normals(pts, model=m, threads=1)
    np.testing.assert_array_equal(estimate_normals(pts, model=m, workers=1), one)
    np.testing.assert_array_equal(predict_normals(pts, model=m, workers=-1), predict_normals(pts, model=m))
    with pytest.raises(TypeError, match="workers"):
        predict_normals(pts, model=m, workers=1.5)


def test_seed_determinism():
    pts = cloud(800)
    m = tiny_model()
    a = predict_normals(pts, model=m, seed=5)
    b = predict_normals(pts, model=m, seed=5)
    np.testing.assert_array_equal(a, b)


def test_api_single_code_path():
    pts = cloud(400)
    m = tiny_model()
    np.testing.assert_array_equal(estimate_normals(pts, model=m), predict_normals(pts, model=m))
    np.testing.assert_array_equal(
        estimate_normals(torch.from_numpy(pts), model=m, mode="per-point"),
        predict_normals(pts, model=m, mode="per-point"),
    )
    with pytest.raises(ValueError, match="k is not used"):
        estimate_normals(pts, k=10, model=m)
    with pytest.raises(ValueError, match="method"):
        estimate_normals(pts, method="magic")


def test_api_classical_nan_handling():
    pts = cloud(400).astype(np.float64)
    pts[7] = np.nan
    with pytest.raises(ValueError, match="1 row"):
        estimate_normals(pts, method="pca", k=10)
    out = estimate_normals(pts, method="pca", k=10, drop_invalid=True)
    assert out.shape == (400, 3) and np.isnan(out[7]).all()
    assert unit_rows(np.delete(out, 7, axis=0))


def test_boundary_conversion():
    a = np.arange(30, dtype=np.int32).reshape(10, 3)[::1]
    cloud = as_cloud(a)
    assert cloud.points.dtype == np.float32 and cloud.points.flags.c_contiguous and cloud.valid is None
    np.testing.assert_allclose(cloud.frame.to_user(cloud.points), a, atol=1e-5)
    with pytest.raises(TypeError):
        as_cloud(np.array([["a", "b", "c"]] * 3))


def _angles(a, b):
    return np.degrees(np.arccos(np.clip(np.abs(np.sum(np.asarray(a, np.float64) * b, axis=1)), 0.0, 1.0)))


def test_visit_order_is_a_function_of_each_key():
    """A sub-cloud keyed by its rows visits its points in the whole cloud's relative order."""
    from sne.cover import visit_order

    keys = np.arange(5000, dtype=np.int64)
    whole = visit_order(keys, keys, seed=3)
    assert np.array_equal(np.sort(whole), keys) and not np.array_equal(whole, keys)
    rows = np.flatnonzero(np.random.default_rng(0).random(5000) < 0.3)
    sub = visit_order(np.arange(rows.size), rows, seed=3)
    assert np.array_equal(rows[sub], whole[np.isin(whole, rows)])
    assert not np.array_equal(visit_order(keys, keys, seed=4), whole)


def test_cover_scope_cloud_gives_the_whole_cloud_normals():
    pts = cloud(3000)
    m = tiny_model()
    full = predict_normals(pts, model=m, threads=1)
    q = np.flatnonzero(pts[:, 0] < np.quantile(pts[:, 0], 0.2))
    got, info = predict_normals(pts, model=m, query_indices=q, cover_scope="cloud", return_info=True, threads=1)
    _, info_full = predict_normals(pts, model=m, return_info=True, threads=1)
    assert 0 < info["n_patches"] < info_full["n_patches"]  # only the patches holding a query point
    assert _angles(full[q], got).max() < 0.05  # equal up to float rounding (other batches)
    with pytest.raises(ValueError, match="cover_scope"):
        predict_normals(pts, model=m, query_indices=q, cover_scope="tile")


def test_sub_cloud_keyed_by_rows_reproduces_the_whole_cloud_interior():
    """The cover is local: a sub-cloud given its rows in the whole cloud as point_ids gets
    the whole cloud's normals on points far enough from its cut; with its own row numbers
    (the default keys) it does not."""
    rng = np.random.default_rng(1)
    xy = rng.uniform(0.0, 6.0, (6000, 2))
    pts = np.c_[xy, 0.3 * np.sin(xy[:, 0]) * np.cos(xy[:, 1])]
    m = tiny_model()
    full = predict_normals(pts, model=m, threads=1)
    rows = np.flatnonzero(pts[:, 0] < 4.5)
    inner = np.flatnonzero(pts[rows, 0] < 2.0)  # ~4 patch radii from the cut at x = 4.5
    kw = dict(model=m, query_indices=inner, cover_scope="cloud", threads=1)
    keyed = predict_normals(pts[rows], point_ids=rows, **kw)
    assert _angles(full[rows[inner]], keyed).max() < 0.05
    unkeyed = predict_normals(pts[rows], **kw)
    assert _angles(full[rows[inner]], unkeyed).max() > 0.5  # the test above can fail


def test_point_ids_are_checked():
    pts = cloud(500)
    m = tiny_model()
    for bad, what in ((np.arange(499), "shape"), (np.arange(500.0), "dtype"), (np.arange(500)[::-1].copy(), "increasing"),
                      (np.zeros(500, dtype=np.int64), "increasing")):
        with pytest.raises(ValueError, match="point_ids"):
            predict_normals(pts, model=m, point_ids=bad)


# ----------------------------------------------------------------------------- two-pass cover


def test_spread_matches_the_eigen_definition():
    # 1 - lambda_max / trace of the weighted scatter, per point, by numpy's eigh.
    from sne.merge import Merger
    from sne.predict import spread

    rng = np.random.default_rng(3)
    n, e = 40, 400
    idx = rng.integers(0, n, e)
    base = rng.normal(size=(n, 3))
    nrm = base[idx] + rng.normal(scale=0.2, size=(e, 3)) * rng.uniform(0, 1, (e, 1))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    nrm *= rng.choice([-1.0, 1.0], size=(e, 1))  # sign-invariant
    w = rng.uniform(0.1, 1.0, e)
    m = Merger(n + 1)  # the last point gets nothing
    m.add(idx, nrm.astype(np.float32), w)
    got = spread(m.acc, m.result())
    for i in range(n):
        sel = idx == i
        if not sel.any():
            assert got[i] == np.inf
            continue
        S = (w[sel, None, None] * nrm[sel, :, None] * nrm[sel, None, :]).sum(0)
        lam = np.linalg.eigvalsh(S)
        assert got[i] == pytest.approx(np.sqrt(max(0.0, 1.0 - lam[-1] / lam.sum())), abs=2e-4)
    assert got[n] == np.inf


def test_two_pass_refines_only_where_predictions_disagree():
    pts = cloud(3000, "torus", seed=1)
    m = tiny_model()
    kw = dict(model=m, threads=1, return_info=True, cover_passes=2)
    # refine_spread=inf: nothing disagrees that much, the first pass is the whole cover.
    _, none = predict_normals(pts, refine_spread=float("inf"), **kw)
    assert none["n_patches_second_pass"] == 0 and none["n_patches"] == none["n_patches_first_pass"]
    # The first pass is the even cover at first_pass_fraction.
    assert none["n_patches"] == select_centers(pts, 64, 0.9).size
    # refine_spread=0: every point with any disagreement is covered again at cover_fraction
    # (not those a single first-pass patch holds: one prediction has spread 0), which costs
    # about a full cover at that fraction (centres drawn from those points only leave a
    # few more gaps to fill).
    _, every = predict_normals(pts, refine_spread=0.0, **kw)
    assert every["cover_fraction"] == 0.6
    single = select_centers(pts, 64, 0.6).size
    assert 0.8 * single <= every["n_patches_second_pass"] <= 1.5 * single
    assert every["n_patches"] == every["n_patches_first_pass"] + every["n_patches_second_pass"]
    _, default = predict_normals(pts, **kw)
    assert default["n_patches_first_pass"] == none["n_patches"] <= default["n_patches"]
    _, one = predict_normals(pts, model=m, threads=1, return_info=True)
    assert one["cover_passes"] == 1 and one["cover_fraction"] == 0.35 and one["n_patches_first_pass"] is None


def test_two_pass_plane_model_stays_exact_and_single_pass_is_the_old_cover():
    # The plane model predicts each patch's PCA normal: on a plane every prediction is the
    # plane's normal, they agree, and no second pass runs.
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-1, 1, (2000, 2)), np.zeros(2000)].astype(np.float32)
    n, info = predict_normals(pts, model=PlaneModel(), threads=1, return_info=True, cover_passes=2)
    assert info["n_patches_second_pass"] == 0
    assert np.allclose(np.abs(n[:, 2]), 1.0, atol=1e-5)
    one, info1 = predict_normals(pts, model=PlaneModel(), threads=1, cover_passes=1, return_info=True)
    centres = select_centers(pts, 32, 0.35)
    assert info1["n_patches"] == centres.size and info1["n_patches_first_pass"] is None
