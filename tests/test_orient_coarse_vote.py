"""The coarse vote of `sne.orient_normals` (auto): on clouds whose normals are noisy at their own
scale, a sample oriented whole turns the points it all but unanimously votes against."""
from __future__ import annotations

import numpy as np
import pytest
from synthetic import noisy_slab

import sne
import sne.orient as orient_mod
from sne import _core
from sne.classical import classical_normals
from sne.dipole import chord_ratio


def _noisy_sphere(n, noise, seed):
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    p = (d + rng.normal(0.0, noise, d.shape)).astype(np.float32)
    return p, classical_normals(p, "pca", k=30).astype(np.float32), d


def _outward(out, truth):
    return float(np.mean(np.einsum("ij,ij->i", out, truth) > 0))


def test_median_chord_matches_numpy():
    p, n, _ = _noisy_sphere(30000, 0.05, 0)
    _, _, _, _, info = _core.orient_mst(p, n, 10, [0.0], 2, False, None)
    edges, _ = _core.orient_graph(p, n, 10, 0.0, 2)
    sample = edges[:: max(1, len(edges) // 20000)]
    ratio = np.sort(chord_ratio(p, n, sample[:, 0], sample[:, 1]))
    assert info["median_chord"] == pytest.approx(ratio[len(ratio) // 2], rel=1e-5)
    clean = np.random.default_rng(1).normal(size=(30000, 3))
    clean = (clean / np.linalg.norm(clean, axis=1, keepdims=True)).astype(np.float32)
    assert _core.orient_mst(clean, clean, 10, [0.0], 2, False, None)[4]["median_chord"] < 0.05


@pytest.mark.parametrize("seed", [0, 1])
def test_noisy_sphere_gains_from_the_coarse_vote(seed, monkeypatch):
    p, n, truth = _noisy_sphere(40000, 0.05, seed)  # noise 5 % of the radius
    out, info = sne.orient_normals(p, n, return_info=True)
    assert info["median_chord"] >= orient_mod._COARSE_NOISY and info["coarse_vote_flips"] > 300
    monkeypatch.setattr(orient_mod, "_COARSE_NOISY", 9.0)
    before, info0 = sne.orient_normals(p, n, return_info=True)
    assert info0["coarse_vote_flips"] == 0
    assert _outward(out, truth) > _outward(before, truth) + 0.005
    turned = np.einsum("ij,ij->i", out, before) < 0
    assert turned.sum() == info["coarse_vote_flips"]
    assert np.mean(np.einsum("ij,ij->i", out[turned], truth[turned]) > 0) > 0.6  # mostly right (~0.7 measured)


def test_clean_and_small_and_clipped_clouds_take_no_vote(monkeypatch):
    d = np.random.default_rng(2).normal(size=(40000, 3))
    d = (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)
    _, info = sne.orient_normals(d, d, return_info=True)
    assert info["median_chord"] < orient_mod._COARSE_NOISY and info["coarse_vote_flips"] == 0

    def no_vote(*args, **kwargs):
        raise AssertionError("the coarse vote ran")

    monkeypatch.setattr(orient_mod, "_coarse_vote", no_vote)
    p, n, _ = _noisy_sphere(2 * orient_mod.COARSE_SAMPLE, 0.05, 3)  # not more than twice the sample
    assert sne.orient_normals(p, n, return_info=True)[1]["coarse_vote_flips"] == 0
    p, n, _ = _noisy_sphere(40000, 0.05, 4)
    assert sne.orient_normals(p, n, clipped_xy=True, return_info=True)[1]["coarse_vote_flips"] == 0
    assert sne.orient_normals(p, n, method="mst", return_info=True)[1].get("coarse_vote_flips") is None


def test_walled_components_keep_their_signs(monkeypatch):
    p, truth = noisy_slab(n=40000, half=0.006, noise=0.002, seed=3)
    n = classical_normals(p, "pca", k=30).astype(np.float32)
    out, info = sne.orient_normals(p, n, return_info=True)
    assert list(info["wall_components"]) == [0]
    monkeypatch.setattr(orient_mod, "_COARSE_NOISY", 0.0)  # the vote runs, but may not turn wall points
    out2, info2 = sne.orient_normals(p, n, return_info=True)
    assert info2["coarse_vote_flips"] == 0
    np.testing.assert_array_equal(out, out2)
