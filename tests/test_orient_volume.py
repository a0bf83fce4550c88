"""The signed-volume check of `sne.orient_normals` (auto): closed components the outward grid
leaves undecided take the sign that makes their enclosed volume positive."""
from __future__ import annotations

import numpy as np
import pytest
from synthetic import noisy_slab

import sne
from sne.orient import _VOLUME_MAX_OPEN, _VOLUME_MIN_POINTS, _VOLUME_MIN_SHARE, _volume_flips


def _sphere(n, rng, centre=(0.0, 0.0, 0.0), radius=1.0):
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.asarray(centre) + radius * d, d


def _flips(pts, nrm, area, labels, eligible):
    """`_volume_flips` with unit signs and the areas in row order."""
    return _volume_flips(pts, nrm, np.ones(len(pts)), area, np.arange(len(pts)), labels, eligible)


def _reference(pts, nrm, area, labels, eligible):
    """Per component, with loops: the vector area, the centroid and the flux about it."""
    flip = np.ones(len(eligible))
    share = np.full(len(eligible), np.nan)
    for c in range(len(eligible)):
        rows = labels == c
        a = area[rows].astype(np.float64)
        p, n = pts[rows].astype(np.float64), nrm[rows].astype(np.float64)
        if not eligible[c] or rows.sum() < _VOLUME_MIN_POINTS or a.sum() <= 0:
            continue
        if np.linalg.norm((a[:, None] * n).sum(axis=0)) > _VOLUME_MAX_OPEN * a.sum():
            continue
        centre = (a[:, None] * p).sum(axis=0) / a.sum()
        flux = np.array([a[i] * n[i] @ (p[i] - centre) for i in range(len(a))])
        share[c] = flux.sum() / np.abs(flux).sum()
        if share[c] <= -_VOLUME_MIN_SHARE:
            flip[c] = -1.0
    return flip, share


def test_volume_flips_matches_loops():
    rng = np.random.default_rng(3)
    parts = [_sphere(400, rng, (0, 0, 0)), _sphere(300, rng, (5, 0, 0), 2.0), _sphere(200, rng, (0, 6, 0), 0.5)]
    pts = np.vstack([p for p, _ in parts])
    nrm = np.vstack([n for _, n in parts])
    labels = np.repeat(np.arange(3), [len(p) for p, _ in parts])
    nrm[labels == 1] *= -1.0  # the second sphere points inward
    upper = labels == 2  # the third sphere: its upper half inward (an open-looking, split field)
    upper &= pts[:, 2] > 0
    nrm[upper] *= -1.0
    area = rng.uniform(0.5, 1.5, len(pts))
    eligible = np.array([True, True, True])
    # the signs apart and the areas through a permutation, as orient_normals passes them
    sign = np.where(rng.random(len(pts)) < 0.5, -1.0, 1.0)
    perm = rng.permutation(len(pts))
    spread = np.empty_like(area)
    spread[perm] = area
    flip, share = _volume_flips(pts.astype(np.float32), (nrm * sign[:, None]).astype(np.float32), sign, spread, perm,
                                labels, eligible)
    ref_flip, ref_share = _reference(pts, nrm, area, labels, eligible)
    np.testing.assert_array_equal(flip, ref_flip)
    np.testing.assert_allclose(share, ref_share, rtol=1e-5, atol=1e-6, equal_nan=True)
    assert flip.tolist()[:2] == [1.0, -1.0] and share[0] > 0.95 and share[1] < -0.95


def test_volume_flips_skips_open_small_and_ineligible_components():
    rng = np.random.default_rng(4)
    p, n = _sphere(2000, rng)
    cap = p[:, 2] > 0  # an open hemisphere: its vector area is half its area, not ~0
    hemi_p, hemi_n = p[cap], -n[cap]
    small_p, small_n = _sphere(_VOLUME_MIN_POINTS - 1, rng, (4, 0, 0))
    pts = np.vstack([hemi_p, -small_p, p])
    nrm = np.vstack([hemi_n, small_n, -n])
    labels = np.repeat(np.arange(3), [len(hemi_p), len(small_p), len(p)])
    area = np.ones(len(pts))
    flip, share = _flips(pts, nrm, area, labels, np.array([True, True, False]))
    assert flip.tolist() == [1.0, 1.0, 1.0] and np.isnan(share).all()
    flip, share = _flips(pts, nrm, area, labels, np.array([True, True, True]))
    assert flip.tolist() == [1.0, 1.0, -1.0] and share[2] < -0.95


def test_volume_flips_keeps_a_coin_toss():
    rng = np.random.default_rng(5)
    p, n = _sphere(5000, rng)
    n *= np.where(rng.random(len(n)) < 0.5, -1.0, 1.0)[:, None]  # no sign to speak of
    flip, share = _flips(p, n, np.ones(len(p)), np.zeros(len(p), dtype=np.int64), np.array([True]))
    assert abs(share[0]) < _VOLUME_MIN_SHARE and flip[0] == 1.0


@pytest.mark.parametrize("seed", [0, 1])
def test_noisy_plate_the_grid_cannot_judge_is_judged_by_its_volume(seed):
    # 3 noise deviations thick over 10k points: no wall test fires and the outward grid leaks
    p, truth = noisy_slab(half=0.03, noise=0.01, seed=seed)
    start = truth * np.where(np.random.default_rng(seed).random(len(truth)) < 0.5, -1.0, 1.0)[:, None]
    out, info = sne.orient_normals(p, start.astype(np.float32), return_info=True)
    assert info["outward_votes"].sum() == 0 and len(info["wall_components"]) == 0
    assert info["volume_share"][0] > 0.9
    assert np.mean(np.einsum("ij,ij->i", out, truth) > 0) > 0.99
