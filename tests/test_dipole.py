"""sne.dipole: the segment interaction matrix and components against NumPy/scipy, the
eigen-solver, and sign refinement on analytic shapes with deliberately flipped regions."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

import sne
from sne import _core, dipole
from sne.data.shapes import sample_analytic


def _brute_matrix(p, m, seg, nseg, h):
    """M[S, T] = sum_{i in S, j in T, S != T} K_ij in float64, pairs summed one by one."""
    P, Mo = p.astype(np.float64), m.astype(np.float64)
    d = P[None, :, :] - P[:, None, :]  # d[i, j] = x_j - x_i
    d2 = np.einsum("ijk,ijk->ij", d, d)
    num = 3.0 * np.einsum("ik,ijk->ij", Mo, d) * np.einsum("jk,ijk->ij", Mo, d) - (Mo @ Mo.T) * d2
    K = num * (d2 + h * h) ** -2.5
    out = np.zeros((nseg, nseg))
    np.add.at(out, (np.repeat(seg[:, None], len(p), 1), np.repeat(seg[None, :], len(p), 0)), K)
    np.fill_diagonal(out, 0.0)
    return out


@pytest.mark.parametrize("n,nseg,first", [(7, 3, 0), (300, 17, 0), (300, 17, 9), (1000, 1, 0), (1500, 3, 1)])
def test_segment_matrix_matches_brute_force(n, nseg, first):
    # (1500, 3): segments of ~500 rows, summed through the double buffer
    rng = np.random.default_rng(n + first)
    p = rng.normal(size=(n, 3)).astype(np.float32)
    m = rng.normal(size=(n, 3)).astype(np.float32)
    seg = np.sort(rng.integers(0, nseg, n))
    seg[: min(n, 2)] = 0
    starts = np.searchsorted(seg, np.arange(nseg + 2)).astype(np.int64)  # the last segment is empty
    ref = _brute_matrix(p, m, seg, nseg + 1, 0.05)[:, first:]
    for workers, portable in ((1, False), (2, False), (2, True)):  # AVX2 (where the CPU has it) and scalar
        got = _core.dipole_segment_matrix(p, m, starts, first, 0.05, workers, portable)
        assert got.shape == (nseg + 1, nseg + 1 - first)
        # the block between two segments before `first` is not computed
        np.testing.assert_allclose(got[first:], ref[first:], rtol=2e-5, atol=2e-5 * np.abs(ref).max() + 1e-30)
        np.testing.assert_allclose(got[:first], ref[:first], rtol=2e-5, atol=2e-5 * np.abs(ref).max() + 1e-30)
        assert not got[-1].any() and not got[:, -1].any()


def test_segment_matrix_rejects_bad_input():
    p = np.zeros((4, 3), np.float32)
    with pytest.raises(ValueError, match="starts must begin at 0"):
        _core.dipole_segment_matrix(p, p, np.array([0, 3], np.int64), 0, 1.0)
    with pytest.raises(ValueError, match="non-decreasing"):
        _core.dipole_segment_matrix(p, p, np.array([0, 3, 2, 4], np.int64), 0, 1.0)
    with pytest.raises(ValueError, match="h must be"):
        _core.dipole_segment_matrix(p, p, np.array([0, 4], np.int64), 0, 0.0)
    with pytest.raises(ValueError, match="moments"):
        _core.dipole_segment_matrix(p, np.full((4, 3), np.nan, np.float32), np.array([0, 4], np.int64), 0, 1.0)
    with pytest.raises(ValueError, match="first_coupled"):
        _core.dipole_segment_matrix(p, p, np.array([0, 4], np.int64), 2, 1.0)


def test_polish_reaches_a_single_flip_minimum():
    rng = np.random.default_rng(9)
    S = 60
    X = rng.normal(size=(S, S))
    M = X + X.T
    np.fill_diagonal(M, 0.0)
    frozen = np.zeros(S, dtype=bool)
    frozen[:5] = True
    s0 = rng.choice([-1.0, 1.0], S)
    s0[frozen] = 1.0
    s, e = _core.dipole_polish(M, s0, M @ s0, frozen)
    assert np.isclose(e, s @ M @ s) and e < s0 @ M @ s0
    assert np.all(s[frozen] == 1.0)
    for j in np.flatnonzero(~frozen):  # no single flip lowers the energy any more
        t = s.copy()
        t[j] = -t[j]
        assert t @ M @ t >= e - 1e-9


def test_segment_labels_match_scipy():
    rng = np.random.default_rng(3)
    n = 500
    edges = rng.integers(0, n, size=(400, 2)).astype(np.int64)
    got = _core.segment_labels(n, edges)
    count, ref = connected_components(coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n)),
                                      directed=False)
    assert got.max() + 1 == count
    # the same partition, numbered by each component's smallest vertex
    first = np.full(count, n)
    np.minimum.at(first, ref, np.arange(n))
    np.testing.assert_array_equal(got, np.argsort(np.argsort(first))[ref])
    assert _core.segment_labels(3, np.zeros((0, 2), np.int64)).tolist() == [0, 1, 2]
    with pytest.raises(ValueError, match="out of range"):
        _core.segment_labels(3, np.array([[0, 3]], np.int64))


def test_tree_segments_cut_at_low_confidence_and_steep_chords():
    parent = np.array([-1, 0, 1, 2, 3, -1, 5], np.int64)
    conf = np.array([1.0, 0.99, 0.5, 0.99, 0.97, 1.0, 0.2], np.float32)
    pts = np.stack([np.arange(7.0), np.zeros(7), np.zeros(7)], axis=1).astype(np.float32)  # a line in z = 0
    normals = np.tile(np.array([0.0, 0.0, 1.0], np.float32), (7, 1))
    assert dipole.tree_segments(_core, parent, conf, pts, normals).tolist() == [0, 0, 1, 1, 1, 2, 3]
    # point 4 one unit above the plane: its chord to 3 is 45 deg off both tangent planes,
    # as across a thin wall, though the normals are parallel
    pts[4, 2] = 1.0
    assert dipole.tree_segments(_core, parent, conf, pts, normals).tolist() == [0, 0, 1, 1, 2, 3, 4]
    pts[4, 2] = 0.5  # 26.6 deg: kept (|cos| 0.447 < 0.5)
    assert dipole.tree_segments(_core, parent, conf, pts, normals).tolist() == [0, 0, 1, 1, 1, 2, 3]


def test_lanczos_finds_the_lowest_eigenvectors():
    rng = np.random.default_rng(0)
    S = 700  # above the dense-eigh limit
    Q, _ = np.linalg.qr(rng.normal(size=(S, S)))
    lam = np.concatenate([[-3.0, -2.5, -2.0], rng.uniform(-1.0, 1.0, S - 3)])
    A = (Q * lam) @ Q.T
    V = dipole._lowest_eigenvectors(A, 3)
    for c in range(3):
        assert abs(V[:, c] @ Q[:, c]) / np.linalg.norm(V[:, c]) > 0.99


def _refine(points, normals, parent=None, conf=None, labels=None, settled=None):
    pts = np.ascontiguousarray(points, dtype=np.float32)
    n = len(pts)
    parent = np.full(n, -1, np.int64) if parent is None else parent  # every point its own segment
    conf = np.ones(n, np.float32) if conf is None else conf
    labels = np.zeros(n, np.int64) if labels is None else labels
    return dipole.refine_signs(_core, pts, np.ascontiguousarray(normals, dtype=np.float32), parent, conf, labels,
                               settled, 2)


@pytest.mark.parametrize("shape", ["sphere", "torus", "ellipsoid"])
def test_refinement_undoes_random_sign_flips(shape, monkeypatch):
    # Every point its own segment, all of them coupled, and 30 % flipped (never the one
    # that keeps its sign): the energy alone must restore a consistent, outward orientation.
    monkeypatch.setattr(dipole, "_SMALL", 0)
    p, n = sample_analytic(shape, 600, np.random.default_rng(1))
    flipped = np.random.default_rng(2).random(len(p)) < 0.3
    flipped[0] = False  # point 0 is the largest (first) segment: it keeps its sign
    given = np.where(flipped[:, None], -n, n)
    sign, info = _refine(p, given)
    assert info["dipole_segments"] == len(p) and info["dipole_small_segments"] == 0
    np.testing.assert_array_equal(sign < 0, flipped)


def _tree_cut_at(p, given, region):
    """The mst tree over `given` (parent, confidence), cut where it crosses the rim of the
    flipped `region`, as a tree built on noisy normals would: a weak edge there."""
    _, conf, _, parent, _ = _core.orient_mst(np.ascontiguousarray(p, dtype=np.float32), given.astype(np.float32),
                                             10, [0.0], 2)
    conf = np.where(region != region[np.maximum(parent, 0)], 0.0, conf).astype(np.float32)
    return parent, conf


def test_refinement_flips_a_wrong_cap_per_component_and_keeps_settled_ones():
    p1, n1 = sample_analytic("sphere", 1500, np.random.default_rng(4))
    p = np.concatenate([p1, p1 + [5.0, 0, 0], p1 + [10.0, 0, 0]])
    n = np.concatenate([n1, n1, n1])
    labels = np.repeat(np.arange(3), len(p1))
    cap = np.tile(p1[:, 2] > 0.6 * p1[:, 2].max(), 3)  # a cap on each sphere, flipped
    given = np.where(cap[:, None], -n, n)
    parent, conf = _tree_cut_at(p, given, cap)
    sign, info = _refine(p, given, parent, conf, labels, settled=[2])
    assert info["dipole_flipped_segments"] >= 2
    np.testing.assert_array_equal(sign < 0, cap & (labels < 2))  # the third sphere is settled


@pytest.mark.parametrize("shape", ["sphere", "torus"])
def test_small_segments_follow_the_field_of_the_others(shape):
    # 5 % of the points flipped one by one: each is a segment of its own (the tree is cut
    # around it), and it takes the sign the field of the large segments asks for.
    p, n = sample_analytic(shape, 3000, np.random.default_rng(3))
    flipped = np.random.default_rng(4).random(len(p)) < 0.05
    given = np.where(flipped[:, None], -n, n)
    parent, conf = _tree_cut_at(p, given, flipped)
    sign, info = _refine(p, given, parent, conf)
    assert info["dipole_small_segments"] >= flipped.sum() // 2
    agree = np.mean((sign < 0) == flipped)
    assert max(agree, 1.0 - agree) == 1.0


def test_refinement_through_a_subsample(monkeypatch):
    monkeypatch.setattr(dipole, "MAX_DIPOLES", 800)
    p, n = sample_analytic("torus", 3000, np.random.default_rng(5))
    region = p[:, 0] > 0.5 * p[:, 0].max()  # a part of the ring, flipped
    given = np.where(region[:, None], -n, n)
    parent, conf = _tree_cut_at(p, given, region)
    sign, info = _refine(p, given, parent, conf)
    assert 2 <= info["dipole_segments"] <= 400
    # Consistent up to one global flip: the subsample's largest segment, which keeps its
    # sign, may lie in the flipped part (orient_normals' outward check then turns the
    # whole component).
    agree = np.mean((sign < 0) == region)
    assert max(agree, 1.0 - agree) > 0.99  # a few points at the rim follow a dipole across it


def test_auto_with_and_without_the_dipole_step():
    p, n = sample_analytic("torus", 4000, np.random.default_rng(6))
    for dip in (True, False):
        o, info = sne.orient_normals(p, n * np.sign(np.random.default_rng(7).normal(size=(len(p), 1))),
                                     dipole=dip, return_info=True)
        assert np.all(np.einsum("ij,ij->i", o, n) > 0)
        assert ("dipole_segments" in info) == dip
    with pytest.raises(TypeError, match="dipole: expected True or False"):
        sne.orient_normals(p, n, dipole="yes")
