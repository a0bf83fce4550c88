"""The wall rules' consistency check of `sne.orient_normals`: a walled component whose extreme
points face out along one axis direction and in along another is oriented without the rules,
where that orientation is consistent there."""
from __future__ import annotations

import numpy as np
import pytest
from synthetic import thin_slab

import sne
import sne.orient as orient_mod
from sne.orient import _EXTREME_SHARE, _extreme_votes, _inconsistent_walls


def _sphere(n, seed):
    d = np.random.default_rng(seed).normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return d.astype(np.float32), d.astype(np.float32)


def _reference_votes(pts, nrm, rows, axes):
    m = max(1, int(_EXTREME_SHARE * len(rows)))
    out = []
    for d in axes:
        for s in (-1.0, 1.0):
            ranked = sorted(rows, key=lambda r: -s * float(pts[r, d]))[:m]
            v = np.array([s * float(nrm[r, d]) for r in ranked])
            out.append((v * np.abs(v)).sum() / (v * v).sum())
    return np.array(out)


def test_extreme_votes_match_a_sort():
    pts, nrm = _sphere(3000, 0)
    rows = np.flatnonzero(np.random.default_rng(1).random(len(pts)) < 0.7)
    signs = np.where(np.random.default_rng(2).random(len(pts)) < 0.3, -1.0, 1.0).astype(np.float32)
    nrm = nrm * signs[:, None]
    for axes in [(0, 1, 2), (2,)]:
        np.testing.assert_allclose(_extreme_votes(pts, nrm, rows, axes), _reference_votes(pts, nrm, rows, axes),
                                   rtol=1e-6)


def test_extreme_votes_of_a_sphere():
    pts, nrm = _sphere(5000, 3)
    rows = np.arange(len(pts))
    assert np.all(_extreme_votes(pts, nrm, rows, (0, 1, 2)) > 0.99)
    assert np.all(_extreme_votes(pts, -nrm, rows, (0, 1, 2)) < -0.99)
    upper_in = np.where((pts[:, 2] > 0.5)[:, None], -nrm, nrm)  # the cap around +z turned inward
    votes = _extreme_votes(pts, upper_in, rows, (0, 1, 2))
    assert votes[5] < -0.99 and votes[4] > 0.99


def test_inconsistent_walls_takes_only_mixed_components_the_plain_run_fixes():
    a, na = _sphere(2000, 4)
    b, nb = _sphere(2000, 5)
    c, nc = _sphere(2000, 6)
    pts = np.vstack([a, b + 5, c + 10])
    labels = np.repeat(np.arange(3), 2000)
    good = np.vstack([na, nb, nc])
    capped = np.where((pts[:, 2] > 0.5)[:, None], -good, good)  # every sphere's +z cap inward
    walled_oriented = np.where((labels < 2)[:, None], capped, good)  # components 0, 1 mixed
    plain = np.where((labels == 1)[:, None], capped, -good)  # plain: 0 consistent (all in), 1 mixed
    calls = []

    def plain_run():
        calls.append(1)
        return plain, None, None, None, None

    bad, run = _inconsistent_walls(pts, walled_oriented, labels, np.array([0, 1, 2]), plain_run, (0, 1, 2))
    assert bad.tolist() == [0] and run[0] is plain and calls == [1]
    # nothing mixed: the plain orientation is never computed
    bad, run = _inconsistent_walls(pts, good, labels, np.array([0, 1, 2]), lambda: 1 / 0, (0, 1, 2))
    assert bad.tolist() == [] and run is None
    # along z only (a tile), the +z cap still shows
    bad, _ = _inconsistent_walls(pts, walled_oriented, labels, np.array([0]), plain_run, (2,))
    assert bad.tolist() == [0]


def test_a_mixed_walled_component_is_oriented_without_the_wall_rules(monkeypatch):
    p, truth = thin_slab(20000, 1)
    start = (truth * np.where(np.random.default_rng(0).random(len(truth)) < 0.5, -1.0, 1.0)[:, None]).astype(np.float32)
    walled, info = sne.orient_normals(p, start, method="mst", return_info=True)
    assert list(info["wall_components"]) == [0] and len(info["inconsistent_wall_components"]) == 0
    assert np.mean(np.einsum("ij,ij->i", walled, truth) > 0) > 0.99
    plain = sne.orient_normals(p, start, method="mst", thin_walls=False)
    seen = []

    def votes(pts, oriented, rows, axes):  # the walled orientation reads as mixed, the plain one not
        seen.append(axes)
        return np.array([1.0, -1.0]) if len(seen) == 1 else np.array([1.0, 1.0])

    monkeypatch.setattr(orient_mod, "_extreme_votes", votes)
    out, info = sne.orient_normals(p, start, method="mst", return_info=True)
    assert list(info["inconsistent_wall_components"]) == [0] and len(info["wall_components"]) == 0
    np.testing.assert_array_equal(out, plain)
    assert seen == [(0, 1, 2), (0, 1, 2)]


@pytest.mark.parametrize("clipped", [False, True])
def test_clipped_xy_looks_along_z_only(clipped, monkeypatch):
    p, truth = thin_slab(20000, 2)
    seen = []
    real = orient_mod._extreme_votes

    def votes(pts, oriented, rows, axes):
        seen.append(axes)
        return real(pts, oriented, rows, axes)

    monkeypatch.setattr(orient_mod, "_extreme_votes", votes)
    sne.orient_normals(p, truth, clipped_xy=clipped)
    assert seen == [(2,) if clipped else (0, 1, 2)]
