"""sne.orient_normals: MST propagation, viewpoint, the outward check; C++ graph/MST vs scipy."""
from __future__ import annotations

import time

import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, minimum_spanning_tree
from scipy.spatial import cKDTree
from synthetic import thin_slab

import sne
from sne import _core
from sne.classical import classical_normals
from sne.data.shapes import sample_analytic
from sne.orient import _outward_flips


def _random_signs(normals, seed=0):
    rng = np.random.default_rng(seed)
    return (normals * rng.choice([-1.0, 1.0], size=(len(normals), 1))).astype(np.float32)


def _outward_fraction(oriented, truth):
    return float(np.mean(np.einsum("ij,ij->i", oriented, truth) > 0))


def _box_with_hole(n, rng):
    """Area-uniform sample of a 2 x 2 x 0.6 slab with a 0.8 x 0.8 square through-hole:
    ten large flat faces (outer sides, holed top/bottom, inner walls) with outward normals."""
    rng = np.random.default_rng(rng)
    a, h, t = 1.0, 0.4, 0.3  # half-size, hole half-size, half-thickness
    faces = []  # (area, sampler) with sampler(m) -> (points, normals)

    def side(axis, sign, half, inward):
        def f(m):
            u = rng.uniform(-half, half, m)
            z = rng.uniform(-t, t, m)
            p = np.zeros((m, 3))
            p[:, axis] = sign * half
            p[:, 1 - axis] = u
            p[:, 2] = z
            nr = np.zeros((m, 3))
            nr[:, axis] = -sign if inward else sign
            return p, nr
        return (2 * half) * (2 * t), f

    for axis in (0, 1):
        for sign in (-1, 1):
            faces.append(side(axis, sign, a, inward=False))
            faces.append(side(axis, sign, h, inward=True))  # hole wall: the solid's outside faces the axis

    def cap(sign):
        def f(m):
            out = np.empty((0, 2))
            while len(out) < m:
                xy = rng.uniform(-a, a, (2 * m, 2))
                out = np.vstack([out, xy[np.abs(xy).max(axis=1) > h]])
            p = np.column_stack([out[:m], np.full(m, sign * t)])
            return p, np.tile([0.0, 0.0, float(sign)], (m, 1))
        return (2 * a) ** 2 - (2 * h) ** 2, f

    faces += [cap(-1), cap(1)]
    areas = np.array([f[0] for f in faces])
    counts = rng.multinomial(n, areas / areas.sum())
    parts = [f[1](c) for f, c in zip(faces, counts) if c]
    return (np.vstack([p for p, _ in parts]).astype(np.float32),
            np.vstack([q for _, q in parts]).astype(np.float32))


# --------------------------------------------------------------------------- accuracy
@pytest.mark.parametrize("shape", ["sphere", "torus"])
@pytest.mark.parametrize("method", ["auto", "mst"])
def test_closed_analytic_shapes_come_out_outward(shape, method):
    p, truth = sample_analytic(shape, 8000, rng=1)
    n = _random_signs(truth, seed=2)
    out = sne.orient_normals(p, n, method=method)
    assert out.shape == (8000, 3) and out.dtype == np.float32
    assert _outward_fraction(out, truth) >= 0.99
    # Only signs change.
    np.testing.assert_array_equal(np.abs(out), np.abs(n))


@pytest.mark.parametrize("shape", ["steps", "cylinder", "l_block"])
def test_estimated_normals_on_creased_shapes_are_outward(shape):
    p, truth = sample_analytic(shape, 10000, rng=3)
    n = classical_normals(p, "pca", k=30)
    out = sne.orient_normals(p, n)
    assert _outward_fraction(out, truth) >= 0.99


@pytest.mark.parametrize("shape", ["box", "l_block", "octahedron"])
def test_sharp_normals_orient_over_a_pca_guide(shape):
    # Exact face normals turn by 60-90 deg at every crease, where 1 - |n_i . n_j| ~ 1 and the
    # tree edge's sign is a coin toss: plain mst leaves whole faces flipped (0.40-0.87 outward
    # on these shapes, seeds 0-2). PCA normals turn gradually across a crease; propagating over
    # them and transferring the signs orients the sharp normals.
    p, truth = sample_analytic(shape, 4000, rng=0)
    n = _random_signs(truth, seed=1)
    pca = classical_normals(p, "pca", k=30)
    for guide in ("pca", pca):
        out, info = sne.orient_normals(p, n, guide=guide, return_info=True)
        assert info["guided"] and info["n_guide_unsure"] > 0  # the crease points are voted on
        assert _outward_fraction(out, truth) >= 0.995
        np.testing.assert_array_equal(np.abs(out), np.abs(n))  # only signs change


def test_guide_transfer_votes_only_over_in_plane_neighbours():
    # Where the normals and the oriented guide differ by more than ~37 deg, neighbours vote on
    # the sign. On a plate ~1 spacing thick half of them lie on the other face, whose normals
    # are opposite: counted, they flip 327 of these 1783 points; only the neighbours near the
    # tangent plane (sne.dipole.CHORD here, the cloud's median chord being ~0) may vote.
    from sne import _core
    from sne.orient import _transfer_signs

    p, truth = thin_slab(20000, rng=30)
    unit = truth.astype(np.float64)
    guide = unit.copy()
    patch = (np.abs(p[:, 2]) > 0.004) & (np.linalg.norm(p[:, :2], axis=1) < 0.15)
    c, s = 0.5, np.sqrt(0.75)  # the guide turned by 60 deg about x there: |n . g| = 0.5
    guide[patch] = np.column_stack([guide[patch, 0], c * guide[patch, 1] - s * guide[patch, 2],
                                    s * guide[patch, 1] + c * guide[patch, 2]])
    sign, _, n_unsure = _transfer_signs(_core, p, unit, guide, np.ones(len(p)), 10, 1)
    assert n_unsure == patch.sum() > 1000
    assert (sign > 0).all()


def test_guide_is_not_used_with_a_viewpoint():
    p, truth = sample_analytic("sphere", 2000, rng=2)
    n = _random_signs(truth, seed=3)
    a = sne.orient_normals(p, n, viewpoint=[0.0, 0.0, 5.0])
    b = sne.orient_normals(p, n, viewpoint=[0.0, 0.0, 5.0], guide="pca")
    np.testing.assert_array_equal(a, b)


def test_two_separate_components_each_oriented():
    ps, ns = sample_analytic("sphere", 4000, rng=4)
    pt, nt = sample_analytic("torus", 4000, rng=5)
    p = np.vstack([ps, pt + np.float32([3.0, 0.0, 0.0])])
    truth = np.vstack([ns, nt])
    n = _random_signs(truth, seed=6)
    for method in ("mst", "auto"):
        out, conf, info = sne.orient_normals(p, n, method=method, return_confidence=True, return_info=True)
        assert info["n_components"] == 2
        comp = info["components"]
        assert set(np.unique(comp[:4000])) != set(np.unique(comp[4000:]))
        for part in (slice(0, 4000), slice(4000, None)):
            assert _outward_fraction(out[part], truth[part]) >= 0.99
        assert conf.shape == (8000,) and conf.dtype == np.float32
        assert np.all((conf >= 0) & (conf <= 1))
        # Smooth shapes sampled densely: the tree edges join nearly parallel normals.
        assert np.median(conf) > 0.95


def test_outward_check_flips_inward_closed_shapes_and_abstains_on_open_ones():
    for shape, closed in (("sphere", True), ("torus", True), ("steps", True), ("sine_sheet", False)):
        p, truth = sample_analytic(shape, 6000, rng=7)
        cloud = sne._validate.as_cloud(p)
        labels = np.zeros(len(p), dtype=np.int64)
        radius = float(np.median(cKDTree(cloud.points).query(cloud.points, k=11)[0][:, -1]))
        for sign in (1.0, -1.0):
            nr = np.ascontiguousarray(sign * truth, dtype=np.float32)
            flip, votes, point_votes, _ = _outward_flips(_core, cloud.points, nr, labels, 1, radius, 1)
            # each point's vote adds up to its component's counts; a flipped normal votes the other way
            assert [np.count_nonzero(point_votes > 0), np.count_nonzero(point_votes < 0)] == votes[0].tolist()
            if votes.sum():
                _, votes_flipped, pv_flipped, _ = _outward_flips(_core, cloud.points, -nr, labels, 1, radius, 1)
                np.testing.assert_array_equal(pv_flipped, -point_votes)
            if closed:
                assert flip[0] == sign, shape
                # Thin parts (a step one voxel-shell thick) abstain; nothing votes wrongly.
                right, wrong = votes[0, 0 if sign > 0 else 1], votes[0, 1 if sign > 0 else 0]
                assert right > 0.4 * len(p) and wrong < 0.01 * len(p), (shape, votes)
            else:
                assert flip[0] == 1.0 and votes.sum() == 0, shape


def test_auto_keeps_a_scan_with_outliers_outward():
    # A multi-view scan (open, with outliers and mixed pixels): on a coarse grid the
    # outliers closed off pockets, and a 19 % turnout voted 4:1 for flipping a correctly
    # oriented torus. A minority turnout must abstain.
    from sne.data import scanner

    s = scanner.scan("torus", 10000, np.random.default_rng(7006))
    n = classical_normals(s.points, "pca", k=30)
    surface = s.flags == scanner.SURFACE
    for kwargs in ({}, {"viewpoint": s.origins[s.view]}):
        out = sne.orient_normals(s.points, n, **kwargs)
        assert _outward_fraction(out[surface], s.normals[surface]) >= 0.99



def test_stray_points_far_away_do_not_coarsen_the_outward_grid():
    """Outliers far off a closed shape (stray scanner returns) used to stretch the outward
    check's grid over their bounding box: the grid was capped at 160 cells an axis, so the
    sphere spanned ~3 cells, its inside was not enclosed, and the check abstained (and it
    took 8x the median time per point on one scan). The grid now spans the points that
    are not isolated, plus a margin; the strays take no part."""
    rng = np.random.default_rng(11)
    p, truth = sample_analytic("sphere", 6000, rng=rng)
    strays = rng.uniform(-40.0, 40.0, (12, 3))
    pts = np.concatenate([p, strays])
    n = np.concatenate([truth, rng.normal(size=(12, 3))])
    out, info = sne.orient_normals(pts, _random_signs(n), return_info=True)
    assert _outward_fraction(out[:6000], truth) == 1.0
    lo, hi = np.asarray(info["inlier_box"])
    assert np.all(hi - lo < 0.1)  # internal units: the sphere's box, not the strays' (~2 across)
    # The check itself, on inward normals: it must flip them (without the box it abstained).
    cloud = sne._validate.as_cloud(pts)
    inward = np.ascontiguousarray(-n, dtype=np.float32)
    labels = np.zeros(len(pts), dtype=np.int64)
    flip, votes, point_votes, _ = _outward_flips(_core, cloud.points, inward, labels, 1,
                                              float(info["median_knn_radius"]), 1, info["inlier_box"])
    assert flip[0] == -1.0 and votes[0, 1] > 0.4 * 6000
    assert not point_votes[6000:].any()  # the strays took no part
    assert np.count_nonzero(point_votes < 0) == votes[0, 1]


# --------------------------------------------------------------------------- viewpoint
def test_viewpoint_flips_towards_the_sensor():
    rng = np.random.default_rng(8)
    xy = rng.uniform(-1, 1, (2000, 2))
    p = np.column_stack([xy, 0.05 * rng.standard_normal(2000)])
    n = _random_signs(np.tile([0.0, 0.0, 1.0], (2000, 1)), seed=9)
    for method in ("viewpoint", "auto"):
        out, conf, info = sne.orient_normals(p, n, method=method, viewpoint=[0.0, 0.0, 10.0],
                                             return_confidence=True, return_info=True)
        assert info["method"] == "viewpoint"
        assert np.all(out[:, 2] == 1.0)
        # |cos| to the sensor: 1 straight below it, less towards the edges.
        d = np.array([0.0, 0.0, 10.0]) - p
        np.testing.assert_allclose(conf, np.abs(d[:, 2]) / np.linalg.norm(d, axis=1), rtol=1e-5)
    # One sensor position per point (merged scans): half seen from below.
    sensors = np.where(np.arange(2000)[:, None] < 1000, [0.0, 0.0, 10.0], [0.0, 0.0, -10.0])
    out = sne.orient_normals(p, n, method="viewpoint", viewpoint=sensors)
    assert np.all(out[:1000, 2] == 1.0) and np.all(out[1000:, 2] == -1.0)


def test_viewpoint_on_georeferenced_coordinates():
    # UTM-sized offsets: float32 would have ~0.5 m resolution; the sensor is 0.2 m above.
    rng = np.random.default_rng(10)
    off = np.array([4.5e6, 5.3e6, 120.0])
    p = np.column_stack([rng.uniform(0, 1, (500, 2)), np.zeros(500)]) + off
    n = _random_signs(np.tile([0.0, 0.0, 1.0], (500, 1)), seed=11)
    out = sne.orient_normals(p, n, method="viewpoint", viewpoint=off + [0.5, 0.5, 0.2])
    assert np.all(out[:, 2] == 1.0)


# --------------------------------------------------------------------------- no pathological case
def test_flat_faced_cad_shape_orients_outward_without_extra_work():
    n_pts = 100_000
    p_box, truth_box = _box_with_hole(n_pts, rng=12)
    p_sph, truth_sph = sample_analytic("sphere", n_pts, rng=13)
    n_box = classical_normals(p_box, "pca", k=20)
    n_sph = classical_normals(p_sph, "pca", k=20)

    def run(p, n):
        best, info, out = np.inf, None, None
        for _ in range(2):
            t = time.perf_counter()
            out, info = sne.orient_normals(p, n, return_info=True)
            best = min(best, time.perf_counter() - t)
        return out, info, best

    out_box, info_box, t_box = run(p_box, n_box)
    out_sph, info_sph, t_sph = run(p_sph, n_sph)
    assert _outward_fraction(out_box, truth_box) >= 0.99
    assert _outward_fraction(out_sph, truth_sph) >= 0.99

    # Work that could degrade on ties (all costs ~0 on a flat face): union-find hops and
    # traversal, per graph edge. The counts are exact, so the bound can be tight.
    def work(info):
        return info["n_edges"] + info["find_steps"] + info["bfs_visits"]

    assert work(info_box) < 1.5 * work(info_sph)
    assert info_box["n_edges"] < 1.2 * info_sph["n_edges"]
    # Wall time on a shared machine: generous.
    assert t_box < 5 * t_sph, (t_box, t_sph)


def _thin_shell(n, rng, radius=1.0, thickness=0.02):
    """A hollow ball: spheres of radius 1 and 0.98, outward normals (the inner one's point
    into the cavity, away from the material)."""
    rng = np.random.default_rng(rng)
    n_out = int(round(n * radius**2 / (radius**2 + (radius - thickness) ** 2)))
    d = rng.standard_normal((n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    p = d.copy()
    p[:n_out] *= radius
    p[n_out:] *= radius - thickness
    nr = d.copy()
    nr[n_out:] *= -1.0
    return p.astype(np.float32), nr.astype(np.float32)


@pytest.mark.parametrize("shape", ["slab", "thicker_slab", "shell"])
def test_thin_walls_orient_outward(shape):
    # thicker_slab: 2.2 sample spacings thick, its other side beyond the 16 nearest (the
    # second, 24-neighbour test finds it) and out of the k = 10 graph, but the two 90-deg
    # turns of its rim are too tight for the plain tree as well.
    if shape == "shell":
        p, truth = _thin_shell(20000, rng=31)
    else:
        p, truth = thin_slab(20000, rng=30, half=(0.5, 0.4, 0.005 if shape == "slab" else 0.0099))
    for n in (_random_signs(truth, seed=32), classical_normals(p, "pca", k=30)):
        out, info = sne.orient_normals(p, n, return_info=True)
        assert info["n_wall_points"] > 0.1 * len(p) and len(info["wall_components"]) == 1
        assert _outward_fraction(out, truth) >= (0.98 if shape != "thicker_slab" else 0.95)
        np.testing.assert_array_equal(np.abs(out), np.abs(n))
        # What the wall rules fix: the plain tree joins the two sides with parallel normals
        # as if they were one surface, a coin toss per region (0.50-0.51 on these clouds).
        plain = sne.orient_normals(p, n, thin_walls=False)
        assert _outward_fraction(plain, truth) < 0.75


def _seam_rates_reference(p, nr, oriented, labels, walled, k=10):
    """Per walled component: opposite oriented normals over the symmetrised k-NN edges whose
    normals are parallel (|cos| >= 0.9) and whose chord is within 0.2 (|cos| to either normal)
    of both tangent planes; with scipy's tree."""
    _, idx = cKDTree(p).query(p, k=k + 1)
    pairs = {(min(i, j), max(i, j)) for i in range(len(p)) for j in idx[i, 1:] if i != j}
    a, b = np.array(sorted(pairs)).T
    u = nr / np.linalg.norm(nr, axis=1, keepdims=True)
    d = (p[b] - p[a]).astype(np.float64)
    ratio = np.maximum(np.abs(np.sum(u[a] * d, 1)), np.abs(np.sum(u[b] * d, 1))) / np.linalg.norm(d, axis=1)
    coplanar = (np.abs(np.sum(u[a] * u[b], 1)) >= 0.9) & (ratio <= 0.2)
    seam = coplanar & (np.sum(oriented[a] * oriented[b], 1) < 0)
    return np.array([seam[labels[a] == c].sum() / coplanar[labels[a] == c].sum() for c in walled])


@pytest.mark.parametrize("shift", ["translation", "rotation"])
def test_double_surfaces_are_not_taken_for_thin_walls(shift, monkeypatch):
    # Two scans of one sphere registered ~1.5 sample spacings apart (both outward): the wall
    # test sees two parallel sheets, as on a thin wall, and turning one of them inward left
    # ~50 % outward. Where the sheets cross, one sheet changes sides, so coplanar neighbours
    # come out opposite: the component's seam rate gives the double surface away.
    import sne.orient as orient_mod

    rng = np.random.default_rng(60)
    p1, t1 = sample_analytic("sphere", 6000, rng)
    p2, t2 = sample_analytic("sphere", 6000, rng)
    spacing = np.sqrt(4 * np.pi / 12000)
    if shift == "translation":
        p2 = p2 + 1.5 * spacing * np.array([0.36, 0.48, 0.8])
    else:  # about an axis off the centre: the gap grows from 0 on one side to ~2.5 spacings
        angle = 2.5 * spacing / 2.0
        c, s = np.cos(angle), np.sin(angle)
        rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        pivot = np.array([1.0, 0.0, 0.0])
        p2, t2 = (p2 - pivot) @ rot.T + pivot, t2 @ rot.T
    p = np.vstack([p1, p2]).astype(np.float32)
    truth = np.vstack([t1, t2]).astype(np.float32)
    n = classical_normals(p, "pca", k=30)
    out, info = sne.orient_normals(p, n, return_info=True)
    assert info["n_wall_points"] > 0.1 * len(p) and len(info["double_surface_components"]) == 1
    assert len(info["wall_components"]) == 0 and _outward_fraction(out, truth) >= 0.99
    np.testing.assert_array_equal(out, sne.orient_normals(p, n, thin_walls=False))
    # The rate against NumPy, on the orientation the wall rules gave with the plain cost (the
    # one the limit was measured on), whatever distance weights the trees may keep.
    monkeypatch.setattr(orient_mod, "_SEAM_MAX", np.inf)
    walled_out, walled_info = sne.orient_normals(p, n, method="mst", distance_weight=0.0, return_info=True)
    assert len(walled_info["wall_components"]) == 1 and _outward_fraction(walled_out, truth) < 0.8
    ref = _seam_rates_reference(p, n, walled_out, walled_info["components"], walled_info["wall_components"])
    np.testing.assert_allclose(walled_info["wall_seam_rate"], ref, rtol=0, atol=1e-9)
    assert ref[0] > 0.02
    _, default_info = sne.orient_normals(p, n, method="mst", return_info=True)
    np.testing.assert_array_equal(default_info["wall_seam_rate"], walled_info["wall_seam_rate"])


def test_double_surfaces_of_a_large_cloud_are_judged_on_the_wall_sample(monkeypatch):
    # 60k points, the two scans 4 of the cloud's spacings apart: the walls come from the 10k
    # sample (~1.6 of its spacings), which judges the seams too (3.2 % there).
    import sne.orient as orient_mod

    rng = np.random.default_rng(61)
    p1, t1 = sample_analytic("sphere", 30000, rng)
    p2, t2 = sample_analytic("sphere", 30000, rng)
    p2 = p2 + 4.0 * np.sqrt(4 * np.pi / 60000) * np.array([0.36, 0.48, 0.8])
    p = np.vstack([p1, p2]).astype(np.float32)
    truth = np.vstack([t1, t2]).astype(np.float32)
    n = classical_normals(p, "pca", k=30)
    out, info = sne.orient_normals(p, n, return_info=True)
    assert len(info["double_surface_components"]) == 1 and _outward_fraction(out, truth) >= 0.99
    monkeypatch.setattr(orient_mod, "_SEAM_MAX", np.inf)
    out, info = sne.orient_normals(p, n, return_info=True)
    assert len(info["wall_components"]) == 1 and _outward_fraction(out, truth) < 0.8
    assert info["wall_seam_rate"][0] > 0.025


def test_a_thin_air_gap_between_two_objects_comes_out_outward():
    # Two boxes stacked one spacing apart: the box top and the box bottom facing it pass the
    # wall test (two parallel sheets), and the rules point them away from each other, into
    # the boxes, and the whole component inward with them (11 % outward before the outward
    # check ran on walled components). The grid sees two closed boxes and turns it round.
    rng = np.random.default_rng(70)
    p1, t1 = sample_analytic("box", 5000, rng)
    p2, t2 = sample_analytic("box", 5000, rng)
    spacing = np.median(cKDTree(p1).query(p1[:1000], k=7)[0][:, 6]) / np.sqrt(6 / np.pi)
    p2 = p2 + np.array([0.0, 0.0, np.ptp(p1[:, 2]) + spacing])
    p = np.vstack([p1, p2]).astype(np.float32)
    p += rng.normal(0, 0.05 * spacing, p.shape).astype(np.float32)
    truth = np.vstack([t1, t2]).astype(np.float32)
    n = classical_normals(p, "pca", k=30)
    out, info = sne.orient_normals(p, n, return_info=True)
    assert info["n_components"] == 1 and len(info["wall_components"]) == 1
    assert _outward_fraction(out, truth) >= 0.85 and list(info["flipped_components"]) == [0]
    mst = sne.orient_normals(p, n, method="mst")  # the tree alone, no grid
    assert _outward_fraction(mst, truth) < 0.2


def test_two_touching_balls_are_each_outward(monkeypatch):
    # Two spheres one spacing apart make one graph component; the tree crosses between them
    # with Hoppe's rule and turns the second inward, so the component's outward vote splits
    # ~50/50 and decides nothing. The tree's pieces whose own points vote inward are turned.
    import sne.orient as orient_mod

    rng = np.random.default_rng(80)
    p1, t1 = sample_analytic("sphere", 5000, rng)
    p2, t2 = sample_analytic("sphere", 5000, rng)
    radius = 0.5 * np.ptp(p1[:, 2])
    p2 = p2 + np.array([0.0, 0.0, 2 * radius + np.sqrt(4 * np.pi * radius**2 / 5000)])  # a spacing apart
    p = np.vstack([p1, p2]).astype(np.float32)
    truth = np.vstack([t1, t2]).astype(np.float32)
    n = classical_normals(p, "pca", k=30)
    out, info = sne.orient_normals(p, n, return_info=True)
    assert info["n_components"] == 1 and info["n_split_flips"] > 0.3 * len(p)
    assert _outward_fraction(out[:5000], truth[:5000]) >= 0.95
    assert _outward_fraction(out[5000:], truth[5000:]) >= 0.95
    monkeypatch.setattr(orient_mod, "_SPLIT_SHARE", np.inf)  # without the rule: one ball inward
    out, info = sne.orient_normals(p, n, return_info=True)
    assert info["n_split_flips"] == 0 and abs(_outward_fraction(out, truth) - 0.5) < 0.05


def test_thin_walls_have_few_seams():
    # The other side of the same test: a real thin plate and a hollow ball keep their walls.
    for p, _ in (thin_slab(20000, rng=30), _thin_shell(20000, rng=31)):
        n = classical_normals(p, "pca", k=30)
        _, info = sne.orient_normals(p, n, method="mst", return_info=True)
        assert len(info["wall_components"]) == 1 and len(info["double_surface_components"]) == 0
        assert info["wall_seam_rate"][0] < 0.01


def _centroid_sides_reference(p, nr, k=10):
    """(N,) (p - c) . n / d: c the mean of each point and its k nearest (brute force), d the
    distance to the k-th of them."""
    pd = p.astype(np.float64)
    d2 = ((pd[:, None, :] - pd[None, :, :]) ** 2).sum(-1)
    np.fill_diagonal(d2, -1.0)  # the point itself first
    nb = np.argsort(d2, axis=1, kind="stable")[:, : k + 1]
    c = pd[nb].mean(axis=1)
    radius = np.sqrt(d2[np.arange(len(p)), nb[:, -1]])
    return np.einsum("ij,ij->i", pd - c, nr.astype(np.float64)) / radius


def test_points_beside_thin_walls_point_away_from_their_centroid():
    # A plate ~1 sample spacing thick: every 10-neighbourhood spans both faces, so its
    # centroid lies inside the material. The walled component's points that are not wall
    # points (rims, poor PCA normals) and whose centroid is off their tangent plane by more
    # than 0.15 of the neighbourhood radius must point away from it.
    from sne import _core

    p, truth = thin_slab(3000, rng=50, half=(0.5, 0.4, 0.015))
    n = classical_normals(p, "pca", k=30).astype(np.float32)
    out, _, labels, _, info = _core.orient_mst(p, n, 10, [0.0], 1, True)
    assert len(info["wall_components"]) == 1 and info["n_centroid_components"] == 1
    walls = np.isfinite(_core.orient_walls(p, n, 1))
    side = _centroid_sides_reference(p, n)
    ruled = ~walls & (np.abs(side) > 0.155)  # off the threshold by a margin for float32 rounding
    assert ruled.sum() > 0.2 * len(p) and info["n_centroid_flips"] > 10
    away = np.sign(np.einsum("ij,ij->i", out, n)) == np.sign(side)
    assert away[ruled].all()
    # ... which is right on a thin part (here 98.6 %), and the plate as a whole stays outward
    assert _outward_fraction(out[ruled], truth[ruled]) >= 0.9
    assert _outward_fraction(out, truth) >= 0.95
    # Non-walled components are left alone (test_thin_walls_leave_other_shapes_unchanged).


def test_thin_walls_of_a_large_cloud_are_found_on_a_sample(monkeypatch):
    # 60k points: the plate is ~3.5 of the cloud's spacings thick, with noise; the cloud's own
    # test sees its other side nowhere (58 wall points), the 10k sample (1.1 spacings) does.
    import sne.orient as orient_mod

    p, truth = thin_slab(60000, rng=40, half=(0.5, 0.4, 0.008))
    p = p + np.random.default_rng(41).normal(0, 0.0008, p.shape).astype(np.float32)
    n = classical_normals(p, "pca", k=30)
    out, info = sne.orient_normals(p, n, return_info=True)
    assert info["n_wall_points"] > 0.3 * len(p) and len(info["wall_components"]) == 1
    assert _outward_fraction(out, truth) >= 0.97
    monkeypatch.setattr(orient_mod, "WALL_SAMPLE", 10**9)  # no sample: what it fixes
    out, info = sne.orient_normals(p, n, return_info=True)
    assert info["n_wall_points"] < 0.01 * len(p) and _outward_fraction(out, truth) < 0.75


@pytest.mark.parametrize("shape", ["sphere", "l_block", "box"])
def test_the_wall_sample_leaves_other_large_clouds_unchanged(shape, monkeypatch):
    import sne.orient as orient_mod

    p, truth = sample_analytic(shape, 25000, rng=43)
    p = p + np.random.default_rng(44).normal(0, 0.003, p.shape).astype(np.float32)
    n = classical_normals(p, "pca", k=30)
    a, info = sne.orient_normals(p, n, return_info=True)
    assert len(info["wall_components"]) == 0
    monkeypatch.setattr(orient_mod, "WALL_SAMPLE", 10**9)
    np.testing.assert_array_equal(a, sne.orient_normals(p, n))


@pytest.mark.parametrize("shape", ["sphere", "torus", "l_block", "steps", "box", "octahedron"])
def test_thin_walls_leave_other_shapes_unchanged(shape):
    # Noise and curvature give a few stray wall points; too few to take a component over.
    p, truth = sample_analytic(shape, 10000, rng=33)
    p = p + np.random.default_rng(34).normal(0, 0.004, p.shape).astype(np.float32)
    n = classical_normals(p, "pca", k=30)
    a, info = sne.orient_normals(p, n, return_info=True)
    b = sne.orient_normals(p, n, thin_walls=False)
    assert len(info["wall_components"]) == 0
    np.testing.assert_array_equal(a, b)
    # Sharp (exact) normals: beside a crease the other face's offsets form a second group,
    # but its normals are not parallel, so it is no wall.
    p, truth = sample_analytic(shape, 10000, rng=35)
    _, info = sne.orient_normals(p, _random_signs(truth, seed=36), return_info=True)
    assert len(info["wall_components"]) == 0


# --------------------------------------------------------------------------- C++ against references
def _brute_force_graph(p, nr, k):
    _, idx = cKDTree(p).query(p, k=k + 1)
    edges = {(min(i, j), max(i, j)) for i in range(len(p)) for j in idx[i, 1:]}
    cost = {e: 1.0 - abs(float(np.dot(nr[e[0]], nr[e[1]]))) for e in edges}
    return cost


def test_graph_and_spanning_forest_match_scipy():
    rng = np.random.default_rng(14)
    # Two clusters far apart: the k-NN graph has two components.
    p = np.vstack([rng.random((150, 3)), rng.random((100, 3)) + 10.0]).astype(np.float32)
    nr = rng.standard_normal((250, 3))
    nr = (nr / np.linalg.norm(nr, axis=1, keepdims=True)).astype(np.float32)
    k = 6
    edges, cost = _core.orient_graph(p, nr, k, 0.0, 1)
    ref = _brute_force_graph(p.astype(np.float64), nr.astype(np.float64), k)
    got = {(min(a, b), max(a, b)): c for (a, b), c in zip(edges.tolist(), cost.tolist())}
    assert len(got) == len(edges), "an undirected edge was emitted twice"
    assert set(got) == set(ref)
    for e, c in ref.items():
        assert got[e] == pytest.approx(c, abs=1e-6)

    out, conf, labels, parent, info = _core.orient_mst(p, nr, k, [0.0], 2)
    g = coo_matrix((cost.astype(np.float64), (edges[:, 0], edges[:, 1])), shape=(250, 250)).tocsr()
    mst = minimum_spanning_tree(g)
    assert info["tree_cost"] == pytest.approx(mst.sum(), rel=1e-6)
    n_comp, ref_labels = connected_components(g, directed=False)
    assert info["n_components"] == n_comp == 2
    assert info["n_tree_edges"] == 250 - n_comp
    # Same partition (labels may be numbered differently).
    assert len({(a, b) for a, b in zip(labels.tolist(), ref_labels.tolist())}) == n_comp
    # The parent pointers are the spanning forest: graph edges, one seed per component,
    # total cost = the MST's, and every child agrees in sign with its parent.
    seeds = np.flatnonzero(parent < 0)
    assert len(seeds) == n_comp and len(set(labels[seeds])) == n_comp
    child = np.flatnonzero(parent >= 0)
    tree_cost = sum(got[(min(c, q), max(c, q))] for c, q in zip(child.tolist(), parent[child].tolist()))
    assert tree_cost == pytest.approx(mst.sum(), rel=1e-5)
    assert np.all(np.einsum("ij,ij->i", out[child], out[parent[child]]) >= 0)
    np.testing.assert_allclose(conf[child], np.abs(np.einsum("ij,ij->i", nr[child], nr[parent[child]])),
                               atol=1e-6)
    np.testing.assert_array_equal(np.abs(out), np.abs(nr))


def _kruskal_reference(n, edges, cost):
    """Kruskal in NumPy/Python: edges by (cost, index), union by size; the tree edges' indices."""
    parent = np.arange(n)
    size = np.ones(n, dtype=np.int64)

    def find(x):
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    kept = []
    for e in np.lexsort((np.arange(len(cost)), cost)).tolist():
        a, b = find(edges[e, 0]), find(edges[e, 1])
        if a != b:
            if size[a] < size[b]:
                a, b = b, a
            parent[b] = a
            size[a] += size[b]
            kept.append(e)
    return np.array(kept)


def test_spanning_forest_of_a_large_graph_matches_kruskal_and_scipy():
    # Over 2^16 edges: the block-parallel radix sort and the scan's filter pass both run.
    rng = np.random.default_rng(21)
    p = rng.random((24000, 3)).astype(np.float32)
    nr = rng.standard_normal((24000, 3))
    nr = (nr / np.linalg.norm(nr, axis=1, keepdims=True)).astype(np.float32)
    k = 6
    edges, cost = _core.orient_graph(p, nr, k, 0.0, 1)
    assert len(edges) > 1 << 16
    out, conf, labels, parent, info = _core.orient_mst(p, nr, k, [0.0], 2)
    child = np.flatnonzero(parent >= 0)
    got = {(min(a, b), max(a, b)) for a, b in zip(child.tolist(), parent[child].tolist())}
    ref = {(min(a, b), max(a, b)) for a, b in edges[_kruskal_reference(len(p), edges, cost)].tolist()}
    assert got == ref
    g = coo_matrix((cost.astype(np.float64), (edges[:, 0], edges[:, 1])), shape=(len(p), len(p))).tocsr()
    assert info["tree_cost"] == pytest.approx(minimum_spanning_tree(g).sum(), rel=1e-6)
    # one thread or two, one weight or two: the same forest for weight 0
    for workers, weights in ((1, [0.0]), (1, [0.0, 0.1]), (2, [0.0, 0.1])):
        o2, c2, l2, p2, _ = _core.orient_mst(p, nr, k, weights, workers)
        w0 = _core.orient_mst(p, nr, k, [0.0], workers)
        np.testing.assert_array_equal(w0[3], parent)
        np.testing.assert_array_equal(w0[0], out)
        np.testing.assert_array_equal(l2, labels)


def _wall_thresholds_reference(p, nr, k_near=16, k_far=24):
    """NumPy version of the wall test in csrc/orient.cpp (see its constants): the 2-means
    split of the offsets along the normal of a point and its k_near nearest, or where that
    fails its k_far nearest, at least half of the far group parallel (|cos| >= 0.8); kept
    where >= 20 % of the k_near nearest are wall points."""
    p64, n64 = p.astype(np.float64), nr.astype(np.float64)
    dist, idx = cKDTree(p64).query(p64, k=k_far + 1)
    nb = idx[:, 1:]

    def split(i, kk):
        off = (p64[nb[i, :kk]] - p64[i]) @ n64[i]
        o = np.sort(np.concatenate([[0.0], off]))
        scale = max(abs(o[0]), abs(o[-1]))
        if scale <= 0:
            return np.nan
        big_k = kk + 1
        best, best_s, best_sep = -1.0, 0, 0.0
        for sl in range(3, big_k - 3 + 1):
            left, right = o[:sl], o[sl:]
            ssw = ((left - left.mean()) ** 2).sum() + ((right - right.mean()) ** 2).sum()
            z = (right.mean() - left.mean()) / np.sqrt(max(ssw / (big_k - 2), 0.0) + (1e-6 * scale) ** 2)
            if z > best:
                best, best_s, best_sep = z, sl, right.mean() - left.mean()
        if not (best > 6.0 and best_sep > 0.2 * dist[i, kk]):
            return np.nan
        t = 0.5 * (o[best_s - 1] + o[best_s])
        far = off > t if t > 0 else off < t
        parallel = np.abs(n64[nb[i, :kk]][far] @ n64[i]) >= 0.8
        return t if 2 * parallel.sum() >= far.sum() else np.nan

    thr = np.array([split(i, k_near) for i in range(len(p))])
    retry = np.flatnonzero(np.isnan(thr))
    thr[retry] = [split(i, k_far) for i in retry]
    wall = ~np.isnan(thr)
    keep = wall & (wall[nb[:, :k_near]].sum(axis=1) >= np.ceil(0.2 * k_near - 1e-9))
    return np.where(keep, thr, np.nan)


def test_wall_thresholds_match_numpy():
    # A thin slab (walls everywhere but the rim) beside a noisy sphere (no walls).
    ps, ts = thin_slab(1500, rng=40, half=(0.5, 0.4, 0.01))
    pb, tb = sample_analytic("sphere", 1500, rng=41)
    pb = pb * 0.3 + np.float32([2.0, 0.0, 0.0]) + np.random.default_rng(42).normal(0, 0.003, pb.shape).astype(np.float32)
    p = np.vstack([ps, pb]).astype(np.float32)
    nr = np.vstack([ts, tb]).astype(np.float32)
    got = _core.orient_walls(p, nr, 2)
    ref = _wall_thresholds_reference(p, nr)
    wall = ~np.isnan(ref)
    assert wall[:1500].mean() > 0.5 and wall[1500:].mean() < 0.02
    np.testing.assert_array_equal(np.isnan(got), ~wall)
    np.testing.assert_allclose(got[wall], ref[wall], rtol=1e-5, atol=1e-7)


def test_distance_weight_blends_edge_length():
    rng = np.random.default_rng(15)
    p = rng.random((300, 3)).astype(np.float32)
    nr = np.tile(np.float32([0, 0, 1]), (300, 1))
    edges, cost0 = _core.orient_graph(p, nr, 5, 0.0, 1)
    _, cost1 = _core.orient_graph(p, nr, 5, 0.5, 1)
    length = np.linalg.norm(p[edges[:, 0]] - p[edges[:, 1]], axis=1)
    np.testing.assert_allclose(cost0, 0.0, atol=1e-7)
    np.testing.assert_allclose(cost1, 0.5 * length / length.mean(), rtol=1e-5)


def _disagreement_reference(edges, oriented, labels, n_comp):
    """Per component, the sum of |o_a . o_b| over its graph edges with o_a . o_b < 0."""
    d = np.einsum("ij,ij->i", oriented[edges[:, 0]].astype(np.float64), oriented[edges[:, 1]])
    return np.bincount(labels[edges[:, 0]], weights=np.where(d < 0, -d, 0.0), minlength=n_comp)


def test_several_distance_weights_keep_the_least_contradicted_tree_per_component():
    rng = np.random.default_rng(0)
    # Four noisy spheres far apart, with unoriented PCA normals: four components whose
    # trees differ between the weights (on this seed, weights 0 and 0.5 each win some).
    parts = []
    for centre in (0.0, 5.0, 10.0, 15.0):
        q, _ = sample_analytic("sphere", 1500, rng=rng)
        parts.append(q + rng.normal(0, 0.1, q.shape) + np.float32(centre))
    p = np.vstack(parts).astype(np.float32)
    nr = classical_normals(p, "pca", k=12).astype(np.float32)
    k, weights = 8, [0.0, 0.5, 2.0]
    edges, _ = _core.orient_graph(p, nr, k, 0.0, 1)
    singles = [_core.orient_mst(p, nr, k, [w], 2) for w in weights]
    out, conf, labels, parent, info = _core.orient_mst(p, nr, k, weights, 2)
    assert info["n_components"] == 4
    ref = np.stack([_disagreement_reference(edges, s[0], labels, 4) for s in singles])
    np.testing.assert_allclose(info["disagreement"], ref, rtol=1e-4)
    for s in singles:  # the same components whatever the weight
        np.testing.assert_array_equal(s[2], labels)
    choice = info["distance_weight_choice"]
    np.testing.assert_array_equal(choice, np.argmin(ref, axis=0))  # first of equals, as argmin
    assert len(set(choice.tolist())) > 1, "the weights should win different components here"
    for c in range(4):
        s, at = singles[choice[c]], labels == c
        np.testing.assert_array_equal(out[at], s[0][at])
        np.testing.assert_array_equal(conf[at], s[1][at])
        np.testing.assert_array_equal(parent[at], s[3][at])
    # The tree cost is the kept trees', each at its own weight.
    expected = 0.0
    for c in range(4):
        e_w, cost_w = _core.orient_graph(p, nr, k, weights[choice[c]], 1)
        lookup = {(min(a, b), max(a, b)): x for (a, b), x in zip(e_w.tolist(), cost_w.tolist())}
        child = np.flatnonzero((labels == c) & (parent >= 0))
        expected += sum(lookup[(min(i, j), max(i, j))] for i, j in zip(child.tolist(), parent[child].tolist()))
    assert info["tree_cost"] == pytest.approx(expected, rel=1e-5)
    # The public function reports the weight each component kept.
    _, pinfo = sne.orient_normals(p, nr, method="mst", k=k, distance_weight=weights, thin_walls=False,
                                  return_info=True)
    assert set(pinfo["distance_weight"].tolist()) <= set(weights) and len(pinfo["distance_weight"]) == 4


def test_disagreement_leaves_out_the_edges_across_a_thin_wall():
    # A plate thinner than the k-neighbourhood: outward normals on its two sides point apart
    # across the crossing edges by design, and those must not count against a tree.
    p, truth = thin_slab(20000, rng=30)
    n = _random_signs(truth, seed=33)
    k = 10
    out, _, labels, _, info = _core.orient_mst(p, n, k, [0.0, 0.1], 2, True)
    assert len(info["wall_components"]) == 1 and info["n_wall_crossings"] > 1000
    wall = _core.orient_walls(p, n, 2)
    edges, _ = _core.orient_graph(p, n, k, 0.0, 2)
    a, b = edges[:, 0], edges[:, 1]
    chord = (p[b] - p[a]).astype(np.float64)
    wa, wb = ~np.isnan(wall[a]), ~np.isnan(wall[b])

    def beyond(offset, threshold):
        return np.where(threshold > 0, offset > threshold, offset < threshold)

    far_a = wa & beyond(np.einsum("ij,ij->i", n[a], chord), np.nan_to_num(wall[a]))
    far_b = wb & beyond(-np.einsum("ij,ij->i", n[b], chord), np.nan_to_num(wall[b]))
    crossing = (wa | wb) & ~(wa & wb & (far_a != far_b)) & (far_a | far_b)
    assert crossing.sum() == info["n_wall_crossings"]
    kept = info["distance_weight_choice"][0]
    ref = _disagreement_reference(edges[~crossing], out, labels, 1)
    np.testing.assert_allclose(info["disagreement"][kept], ref, rtol=1e-4)
    assert _disagreement_reference(edges, out, labels, 1)[0] > 2 * ref[0]  # what the crossings would add


# --------------------------------------------------------------------------- inputs
def test_torch_and_unnormalised_inputs_are_not_modified():
    torch = pytest.importorskip("torch")
    p, truth = sample_analytic("sphere", 3000, rng=16)
    n = _random_signs(truth, seed=17) * np.float32(3.0)
    n_before = n.copy()
    out = sne.orient_normals(torch.from_numpy(p), torch.from_numpy(n))
    np.testing.assert_array_equal(n, n_before)
    assert _outward_fraction(out, truth) >= 0.99
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), 3.0, rtol=1e-6)


def test_open3d_cloud_in_and_out():
    o3d = pytest.importorskip("open3d", exc_type=ImportError)
    p, truth = sample_analytic("torus", 3000, rng=18)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p.astype(np.float64)))
    cloud.normals = o3d.utility.Vector3dVector(_random_signs(truth, seed=19).astype(np.float64))
    out = sne.orient_normals(cloud)
    assert _outward_fraction(out, truth) >= 0.99
    np.testing.assert_allclose(np.asarray(cloud.normals), out, atol=1e-6)
    with pytest.raises(ValueError, match="has no normals"):
        sne.orient_normals(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p.astype(np.float64))))


def test_drop_invalid_leaves_nan_rows():
    p, truth = sample_analytic("sphere", 2000, rng=20)
    p = p.astype(np.float64)
    n = _random_signs(truth, seed=21).astype(np.float64)
    p[5] = np.nan
    n[7] = 0.0
    n[9, 1] = np.inf
    out, conf = sne.orient_normals(p, n, drop_invalid=True, return_confidence=True)
    bad = np.zeros(2000, dtype=bool)
    bad[[5, 7, 9]] = True
    assert np.isnan(out[bad]).all() and np.all(conf[bad] == 0)
    assert _outward_fraction(out[~bad], truth[~bad]) >= 0.99


def test_tiny_clouds():
    out = sne.orient_normals([[0.0, 0.0, 0.0]], [[0.0, 0.0, -1.0]], method="mst")
    assert out.shape == (1, 3) and np.isfinite(out).all()
    out = sne.orient_normals([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], [[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]])
    assert out[0] @ out[1] > 0


@pytest.mark.parametrize(
    "normals, kwargs, error, match",
    [
        (np.ones((9, 3)), {}, ValueError, r"normals: expected shape \(10, 3\)"),
        (np.ones((10, 2)), {}, ValueError, r"normals: expected shape \(10, 3\)"),
        (np.ones((10, 3, 1)), {}, ValueError, r"normals: expected shape \(10, 3\)"),
        ("nan", {}, ValueError, r"normals has 1 row\(s\) with NaN or inf \(first at row 3\)"),
        ("zero", {}, ValueError, r"normals has 1 row\(s\) of zero length \(first at row 4\)"),
        (np.array([["a", "b", "c"]] * 10), {}, TypeError, "normals: expected numeric"),
        (None, {}, ValueError, "normals: expected"),
        (np.ones((10, 3)), {"method": "hoppe"}, ValueError, "method must be one of auto, mst, viewpoint"),
        (np.ones((10, 3)), {"method": "viewpoint"}, ValueError, "needs viewpoint="),
        (np.ones((10, 3)), {"method": "mst", "viewpoint": [0, 0, 1]}, ValueError, "not used by method 'mst'"),
        (np.ones((10, 3)), {"viewpoint": [0, 1]}, ValueError, r"viewpoint: expected shape \(3,\) or \(10, 3\)"),
        (np.ones((10, 3)), {"viewpoint": [0, np.nan, 1]}, ValueError, "viewpoint: contains NaN"),
        (np.ones((10, 3)), {"k": 0}, ValueError, "k: expected an int >= 1"),
        (np.ones((10, 3)), {"k": 2.5}, TypeError, "k: expected an int"),
        (np.ones((10, 3)), {"distance_weight": -1}, ValueError, "distance_weight"),
        (np.ones((10, 3)), {"distance_weight": []}, ValueError, "distance_weight: expected a finite number"),
        (np.ones((10, 3)), {"distance_weight": (0.0, np.nan)}, ValueError, "distance_weight"),
        (np.ones((10, 3)), {"distance_weight": "0.1"}, ValueError, "distance_weight"),
        (np.ones((10, 3)), {"distance_weight": [0.1] * 9}, ValueError, "sequence of 1 to 8"),
        (np.ones((10, 3)), {"workers": 0}, ValueError, "workers"),
        (np.ones((10, 3)), {"guide": "jet"}, ValueError, "guide: expected"),
        (np.ones((10, 3)), {"thin_walls": "yes"}, TypeError, "thin_walls: expected True or False"),
        (np.ones((10, 3)), {"guide": np.ones((9, 3))}, ValueError, r"guide: expected shape \(10, 3\)"),
        (np.ones((10, 3)), {"guide": np.zeros((10, 3))}, ValueError, "guide has 10 row"),
    ],
)
def test_bad_input_errors(normals, kwargs, error, match):
    p = np.random.default_rng(22).random((10, 3))
    if isinstance(normals, str):
        arr = np.ones((10, 3))
        if normals == "nan":
            arr[3, 1] = np.nan
        else:
            arr[4] = 0.0
        normals = arr
    with pytest.raises(error, match=match):
        sne.orient_normals(p, normals, **kwargs)


def test_bad_points_errors():
    with pytest.raises(ValueError, match=r"points: expected shape \(N, 3\)"):
        sne.orient_normals(np.ones((10, 2)), np.ones((10, 3)))
    with pytest.raises(ValueError, match="points has 1 row"):
        p = np.ones((10, 3))
        p[2, 0] = np.nan
        sne.orient_normals(p, np.ones((10, 3)))
    with pytest.raises(ValueError, match="points is empty"):
        sne.orient_normals(np.zeros((0, 3)), np.zeros((0, 3)))


# --------------------------------------------------------------------------- sensor positions in files
def test_sensor_positions_found_by_common_names():
    from sne.io import Cloud
    from sne.io.sensor import sensor_positions

    pts = np.zeros((4, 3))
    col = np.arange(4.0)
    for names in (("sensor_x", "sensor_y", "sensor_z"), ("ScannerX", "ScannerY", "ScannerZ"),
                  ("vp_x", "vp_y", "vp_z"), ("origin.x", "origin.y", "origin.z")):
        props = {"intensity": col, **{n: col + i for i, n in enumerate(names)}}
        pos, found = sensor_positions(Cloud(pts, properties=props))
        assert found == names
        np.testing.assert_array_equal(pos, np.column_stack([col, col + 1, col + 2]))
    assert sensor_positions(Cloud(pts, properties={"intensity": col, "sensor_x": col})) is None
    props = {"col3": col, "col4": col, "col5": col}
    assert sensor_positions(Cloud(pts, properties=props)) is None
    assert sensor_positions(Cloud(pts, properties=props), ("col3", "col4", "col5"))[1] == ("col3", "col4", "col5")
    with pytest.raises(ValueError, match="no property 'col6'"):
        sensor_positions(Cloud(pts, properties=props), ("col3", "col4", "col6"))
    with pytest.raises(ValueError, match="one number per point"):
        sensor_positions(Cloud(pts, properties={"sensor_x": col, "sensor_y": col, "sensor_z": np.ones((4, 2))}))


def _torus_seen_from_its_hole():
    # Sensors at the torus's centre, in its hole: towards them is inward on the outer half,
    # so orienting towards the sensor and orienting outward disagree there.
    p, truth = sample_analytic("torus", 6000, rng=30)
    sensors = np.zeros((len(p), 3))
    sensors[p[:, 0] > 0, 2] = 0.05  # two sensor positions, one per half
    sensors[p[:, 0] <= 0, 2] = -0.05
    return p.astype(np.float64), truth, sensors


@pytest.mark.parametrize("fmt", ["ply", "npy", "xyz"])
def test_estimate_orient_uses_sensor_positions_from_the_file(tmp_path, fmt):
    from sne import io as sio
    from sne.cli import main

    p, truth, sensors = _torus_seen_from_its_hole()
    path = tmp_path / f"scan.{fmt}"
    names = ("col3", "col4", "col5") if fmt == "xyz" else ("vp_x", "vp_y", "vp_z") if fmt == "ply" \
        else ("sensor_x", "sensor_y", "sensor_z")
    sio.write_cloud(path, p, properties={n: sensors[:, i] for i, n in enumerate(names)})  # .xyz: 3 columns
    out = tmp_path / "o.ply"
    extra = ["--sensor-fields", *names] if fmt == "xyz" else []
    assert main(["estimate", str(path), "-o", str(out), "--method", "pca", "--orient", "-q", *extra]) == 0
    n = sio.read_cloud(out).normals
    assert np.all(np.einsum("ij,ij->i", n, sensors - p) >= 0)  # every normal faces its own sensor
    assert _outward_fraction(n, truth) < 0.9  # which is not outward: the fields were used
    # --orient mst ignores them (and says so when asked for them)
    assert main(["estimate", str(path), "-o", str(out), "--method", "pca", "--orient", "mst", "--force",
                 "-q"]) == 0
    assert _outward_fraction(sio.read_cloud(out).normals, truth) > 0.99


def test_estimate_sensor_fields_errors(tmp_path, capsys):
    from sne import io as sio
    from sne.cli import main

    p, _, sensors = _torus_seen_from_its_hole()
    path = tmp_path / "scan.ply"
    sensors[7, 1] = np.nan
    sio.write_cloud(path, p, properties={f"sensor_{a}": sensors[:, i] for i, a in enumerate("xyz")})
    out = tmp_path / "o.ply"
    for extra, match in ((["--orient"], "NaN/inf at 1 point(s) (first at row 7)"),
                         (["--orient", "--sensor-fields", "a", "b", "c"], "no property 'a'"),
                         (["--sensor-fields", "a", "b", "c"], "apply with --orient only"),
                         (["--orient", "--viewpoint", "0", "0", "1", "--sensor-fields", "a", "b", "c"],
                          "not both")):
        assert main(["estimate", str(path), "-o", str(out), "--method", "pca", *extra]) == 2
        assert match in capsys.readouterr().err
        assert not out.exists()


def test_wall_hint_is_checked_and_only_fills_gaps():
    from sne import _core

    p, truth = thin_slab(20000, rng=30)
    n = classical_normals(p, "pca", k=30).astype(np.float32)
    with pytest.raises(ValueError, match="wall_hint"):
        _core.orient_mst(p, n, 10, [0.0], 1, True, np.zeros(3, np.float32))
    plain = _core.orient_mst(p, n, 10, [0.0], 1, True)
    # An all-NaN hint changes nothing; a hint everywhere makes every point a wall point, the
    # cloud's own ones keeping their thresholds (the orientation stays outward).
    again = _core.orient_mst(p, n, 10, [0.0], 1, True, np.full(len(p), np.nan, np.float32))
    np.testing.assert_array_equal(again[0], plain[0])
    assert 0.1 * len(p) < plain[4]["n_wall_points"] < len(p)
    walls = _core.orient_walls(p, n, 1)
    hint = np.where(np.isfinite(walls), -walls, 1e-3).astype(np.float32)  # wrong where the test has its own
    again = _core.orient_mst(p, n, 10, [0.0], 1, True, hint)
    assert again[4]["n_wall_points"] == len(p)
    np.testing.assert_array_equal(again[0][np.isfinite(walls)], plain[0][np.isfinite(walls)])
