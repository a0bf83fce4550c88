"""Noisy thin walls (issue 13): the bimodality probes of `_core.orient_wall_bimodality` against a
NumPy reference, and the second wall test that `sne.orient_normals` runs where they find a wall
the ordinary test misses."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree
from synthetic import noisy_slab, thin_slab

import sne
import sne.orient as orient_mod
from sne import _core
from sne.classical import classical_normals
from sne.data.shapes import sample_analytic


def _outward_fraction(oriented, truth):
    return float(np.mean(np.einsum("ij,ij->i", oriented, truth) > 0))


def _bimodality_reference(p, nr, rows, k, min_separation):
    """For each row: itself and its k nearest others (scipy), their offsets along its normal,
    the least-squares quadric in its tangent frame (u = n x e, e = x or y, v = n x u, over the
    k-th distance), the 2-means split of the residuals (least within-group sum of squares,
    groups >= 3) scored in pooled deviations; 0 if the means are closer than min_separation x
    the k-th distance or fewer than half of the far group's normals have |cos| >= 0.8."""
    p64, n64 = p.astype(np.float64), nr.astype(np.float64)
    _, near = cKDTree(p).query(p[rows], k=k + 1)
    out = np.zeros(len(rows))
    for m, i in enumerate(rows):
        nb = np.array([i] + [j for j in near[m] if j != i][:k])
        q = p64[nb] - p64[i]
        n = n64[i]
        u = np.cross(n, [1.0, 0, 0] if abs(n[0]) < 0.9 else [0, 1.0, 0])
        u /= np.linalg.norm(u)
        v = np.cross(n, u)
        r = np.linalg.norm(q[-1])
        a, b, off = q @ u / r, q @ v / r, q @ n
        design = np.stack([np.ones_like(a), a, b, a * a, a * b, b * b], axis=1)
        coef = np.linalg.solve(design.T @ design + 1e-9 * np.eye(6), design.T @ off)
        res = off - design @ coef
        order = np.argsort(res, kind="stable")
        s = res[order]
        K = len(s)
        best = None
        for c in range(3, K - 2):
            lo, hi = s[:c], s[c:]
            ss = ((lo - lo.mean()) ** 2).sum() + ((hi - hi.mean()) ** 2).sum()
            if best is None or ss < best[0]:
                best = (ss, c, hi.mean() - lo.mean())
        ss, cut, sep = best
        own_low = int(np.flatnonzero(order == 0)[0]) < cut
        far = order[cut:] if own_low else order[:cut]
        parallel = np.abs(n64[nb[far]] @ n) >= 0.8
        if sep >= min_separation * r and 2 * parallel.sum() >= len(far):
            out[m] = sep / np.sqrt(ss / (K - 2))
    return out


def test_wall_bimodality_matches_numpy():
    ps, ts = noisy_slab(3000, noise=0.002, seed=3)
    pb, tb = sample_analytic("sphere", 1500, rng=4)
    pb = pb * 0.3 + np.float32([2.0, 0, 0]) + np.random.default_rng(5).normal(0, 0.01, pb.shape).astype(np.float32)
    p = np.vstack([ps, pb]).astype(np.float32)
    nr = classical_normals(p, "pca", k=30).astype(np.float32)
    rows, score = _core.orient_wall_bimodality(p, nr, 60, 48, 0.15, 2)
    assert rows.dtype == np.int64 and len(rows) > 400 and len(np.unique(rows)) == len(rows)
    ref = _bimodality_reference(p, nr, rows, 48, 0.15)
    np.testing.assert_allclose(score, ref, rtol=1e-9, atol=1e-9)
    on_slab = rows < len(ps)
    assert np.median(score[on_slab]) > 3.3 and np.median(score[~on_slab]) < 3.0
    assert (score == 0).any() and (score > 0).any()
    with pytest.raises(ValueError, match="k must be"):
        _core.orient_wall_bimodality(p, nr, 60, 5, 0.15, 2)


@pytest.mark.parametrize("seed", [7, 8])
def test_noisy_thin_walls_orient_outward(seed, monkeypatch):
    p, truth = noisy_slab(seed=seed)
    nr = classical_normals(p, "pca", k=30)
    # the ordinary wall test finds too few wall points for the wall rules here
    assert np.isfinite(_core.orient_walls(p, nr.astype(np.float32), 2)).mean() < orient_mod._NOISY_MIN_PROBES / 1000
    out, info = sne.orient_normals(p, nr, return_info=True)
    assert info["noisy_wall_components"].tolist() == [0]
    assert info["wall_bimodality"][0] >= orient_mod._NOISY_GATE
    assert _outward_fraction(out, truth) >= 0.93
    monkeypatch.setattr(orient_mod, "_NOISY_GATE", np.inf)
    before = sne.orient_normals(p, nr)
    assert _outward_fraction(before, truth) < 0.75  # the plain tree: a coin toss per region


@pytest.mark.parametrize("shape", ["sphere", "torus", "sheet"])
def test_noisy_walls_leave_noisy_shapes_unchanged(shape, monkeypatch):
    rng = np.random.default_rng(11)
    if shape == "sheet":
        p = np.c_[rng.uniform(-0.5, 0.5, (10000, 2)), np.zeros(10000)]
    else:
        p, _ = sample_analytic(shape, 10000, rng=12)
    p = (p + rng.normal(0, 0.004, p.shape)).astype(np.float32)
    nr = classical_normals(p, "pca", k=30)
    out, info = sne.orient_normals(p, nr, return_info=True)
    assert len(info["noisy_wall_components"]) == 0
    assert np.nanmax(info["wall_bimodality"]) < 3.0
    monkeypatch.setattr(orient_mod, "_NOISY_GATE", np.inf)
    np.testing.assert_array_equal(sne.orient_normals(p, nr), out)


def test_wall_z_loosens_the_wall_test_and_is_checked():
    p, _ = noisy_slab(5000, seed=9)
    nr = classical_normals(p, "pca", k=30).astype(np.float32)
    strict = np.isfinite(_core.orient_walls(p, nr, 2))
    loose = np.isfinite(_core.orient_walls(p, nr, 2, 3.5))
    assert loose.sum() > 2 * strict.sum() and loose.mean() > 0.3
    np.testing.assert_array_equal(np.isfinite(_core.orient_walls(p, nr, 2, 6.0)), strict)
    for bad in (0.0, -1.0, np.nan, np.inf):
        with pytest.raises(ValueError, match="wall_z"):
            _core.orient_walls(p, nr, 2, bad)
        with pytest.raises(ValueError, match="wall_z"):
            _core.orient_mst(p, nr, 10, [0.0], 2, True, None, bad)


def test_noisy_thin_walls_of_a_large_cloud_are_found_on_the_sample(monkeypatch):
    # 30k points: the wall test runs on a 10k sample too (orient_mod.WALL_SAMPLE), whose own
    # probes see the blurred walls; the cloud's own test stays at its default threshold.
    p, truth = noisy_slab(30000, seed=7)
    assert len(p) > 2 * orient_mod.WALL_SAMPLE
    nr = classical_normals(p, "pca", k=30)
    out, info = sne.orient_normals(p, nr, return_info=True)
    assert info["noisy_wall_components"].tolist() == [0]
    assert _outward_fraction(out, truth) >= 0.9
    monkeypatch.setattr(orient_mod, "_NOISY_GATE", np.inf)
    assert _outward_fraction(sne.orient_normals(p, nr), truth) < 0.75


@pytest.mark.parametrize("second_rate", [0.01, 0.03])
def test_a_component_taken_for_a_double_surface_needs_the_ordinary_seam_limit(second_rate, monkeypatch):
    # A clean thin plate (walled at the default test, a bimodal one) that the first seam check is
    # made to reject: the second test walls it again, and keeps it only under _SEAM_MAX (2 %),
    # not the noisy walls' _SEAM_MAX_NOISY (5 %): two gap-2 double balls pass at 5 %.
    p, truth = thin_slab(10000, rng=30)
    nr = classical_normals(p, "pca", k=30)
    real = orient_mod._double_surfaces
    calls = []

    def judged(*args, **kwargs):
        rate, double = real(*args, **kwargs)
        calls.append(rate)
        if len(calls) == 1:
            return rate, np.ones_like(double)
        return np.full_like(rate, second_rate), np.full_like(double, second_rate > orient_mod._SEAM_MAX_NOISY)

    monkeypatch.setattr(orient_mod, "_double_surfaces", judged)
    out, info = sne.orient_normals(p, nr, return_info=True)
    assert len(calls) == 2 and np.nanmax(info["wall_bimodality"]) >= orient_mod._NOISY_GATE
    if second_rate <= orient_mod._SEAM_MAX:
        assert info["noisy_wall_components"].tolist() == [0] and len(info["double_surface_components"]) == 0
        assert _outward_fraction(out, truth) >= 0.97
    else:
        assert len(info["noisy_wall_components"]) == 0 and info["double_surface_components"].tolist() == [0]
        np.testing.assert_array_equal(out, sne.orient_normals(p, nr, thin_walls=False))


def test_wall_sample_is_checked():
    p, _ = noisy_slab(3000, seed=9)
    nr = classical_normals(p, "pca", k=30)
    for bad, err in ((0, ValueError), (-5, ValueError), (2.5, TypeError), (True, TypeError)):
        with pytest.raises(err, match="wall_sample"):
            sne.orient_normals(p, nr, wall_sample=bad)
    # a sample at least half the cloud's size means no sample at all: the cloud's own test
    np.testing.assert_array_equal(sne.orient_normals(p, nr, wall_sample=1500), sne.orient_normals(p, nr))
