"""Virtual range scanner: the BVH against a brute-force reference, the sensor model's
properties, and the `scan` benchmark category end to end (no /work/shared)."""
import json

import numpy as np
import pytest

from sne import cli, evaluate, io, metrics
from sne.data import sampling, scanner, shapes


# --------------------------------------------------------------------------- reference
def brute_force(v, f, origins, dirs, tol=1e-9):
    """Closest hit per ray by plane intersection + edge-side tests (not Moller-Trumbore).

    Returns t (R,) with inf for misses; a ray hits a triangle when its plane point lies
    inside or within `tol` (relative) of the triangle's edges."""
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    n = np.cross(b - a, c - a)  # (F, 3)
    out = np.full(len(origins), np.inf)
    for i, (o, d) in enumerate(zip(origins, dirs)):
        den = n @ d
        nn = np.einsum("fk,fk->f", n, n)
        inside = np.ones(len(f), bool)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            t = np.einsum("fk,fk->f", n, a - o) / den
            p = o + t[:, None] * d
            for p0, p1 in ((a, b), (b, c), (c, a)):
                side = np.einsum("fk,fk->f", np.cross(p1 - p0, p - p0), n) / nn
                inside &= side >= -tol
        ok = (den != 0) & inside & (t > 0) & np.isfinite(t)
        if ok.any():
            out[i] = t[ok].min()
    return out


def random_soup(rng, n_tri=150):
    centres = rng.uniform(-1, 1, (n_tri, 1, 3))
    tri = centres + rng.normal(scale=0.25, size=(n_tri, 3, 3))
    return tri.reshape(-1, 3), np.arange(3 * n_tri).reshape(-1, 3)


def check_hits(mesh, v, f, origins, dirs, hits, t_ref):
    np.testing.assert_array_equal(np.isfinite(hits.t), np.isfinite(t_ref))
    np.testing.assert_array_equal(hits.triangle >= 0, np.isfinite(t_ref))
    hit = np.isfinite(t_ref)
    np.testing.assert_allclose(hits.t[hit], t_ref[hit], rtol=1e-9, atol=1e-12)
    # the reported triangle and barycentrics reconstruct the hit point
    tri = f[hits.triangle[hit]]
    u, w = hits.bary[hit, 0], hits.bary[hit, 1]
    p = (1 - u - w)[:, None] * v[tri[:, 0]] + u[:, None] * v[tri[:, 1]] + w[:, None] * v[tri[:, 2]]
    np.testing.assert_allclose(p, origins[hit] + hits.t[hit, None] * dirs[hit], atol=1e-9)
    assert np.all(u >= -1e-9) and np.all(w >= -1e-9) and np.all(u + w <= 1 + 1e-9)
    assert np.all(hits.t[~hit] == np.inf) and np.all(hits.triangle[~hit] == -1)


# --------------------------------------------------------------------------- BVH
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_bvh_matches_brute_force_on_random_soups(seed):
    rng = np.random.default_rng(seed)
    v, f = random_soup(rng)
    mesh = scanner.RayMesh(v, f, leaf_size=[1, 4, 16][seed])
    # rays from outside aimed near the soup, from inside it, and away from it (misses)
    o = rng.normal(size=(300, 3))
    o = 4 * o / np.linalg.norm(o, axis=1, keepdims=True)
    d = rng.uniform(-1, 1, (300, 3)) - o
    o2 = rng.uniform(-0.5, 0.5, (150, 3))
    d2 = rng.normal(size=(150, 3))
    o3 = np.tile([5.0, 0, 0], (50, 1))
    d3 = np.tile([1.0, 0, 0], (50, 1)) + rng.normal(scale=0.2, size=(50, 3))
    origins, dirs = np.concatenate([o, o2, o3]), np.concatenate([d, d2, d3])
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    hits = mesh.intersect(origins, dirs)
    t_ref = brute_force(v, f, origins, dirs)
    assert 0.2 < np.isfinite(t_ref).mean() < 0.95  # both hits and misses are exercised
    check_hits(mesh, v, f, origins, dirs, hits, t_ref)
    one = mesh.intersect(origins, dirs, workers=1)
    np.testing.assert_array_equal(one.t, hits.t)
    np.testing.assert_array_equal(one.triangle, hits.triangle)


def test_bvh_hits_shared_edges_and_vertices():
    trimesh = pytest.importorskip("trimesh")
    ico = trimesh.creation.icosphere(subdivisions=2)
    v, f = np.asarray(ico.vertices, float), np.asarray(ico.faces, np.int64)
    mesh = scanner.RayMesh(v, f)
    edges = np.asarray(ico.edges_unique)
    targets = np.concatenate([(v[edges[:, 0]] + v[edges[:, 1]]) / 2, v])  # edge midpoints and vertices
    origins = 3 * targets / np.linalg.norm(targets, axis=1, keepdims=True)
    dirs = targets - origins
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    hits = mesh.intersect(origins, dirs)
    t_ref = brute_force(v, f, origins, dirs)
    assert np.isfinite(t_ref).all()  # every such ray hits: nothing leaks through an edge
    check_hits(mesh, v, f, origins, dirs, hits, t_ref)
    # a ray through an edge midpoint reports one of the edge's two triangles
    shared = hits.t[: len(edges)]
    np.testing.assert_allclose(shared, np.linalg.norm(origins[: len(edges)] - targets[: len(edges)], axis=1),
                               rtol=1e-12)
    tris_of_edge = [np.flatnonzero((f == e[0]).any(1) & (f == e[1]).any(1)) for e in edges]
    assert all(hits.triangle[i] in t for i, t in enumerate(tris_of_edge))


def test_bvh_axis_parallel_rays_t_range_and_errors():
    v, f = scanner.analytic_mesh("box")[:2]
    mesh = scanner.RayMesh(v, f)
    lo, hi = v.min(0), v.max(0)
    origins = np.array([[0, 0, -2.0], [0, 0, 2.0], [2.0, 0, 0], [hi[0], hi[1], -2.0]])
    dirs = np.array([[0, 0, 1.0], [0, 0, -1.0], [-1.0, 0, 0], [0, 0, 1.0]])  # last: along a box edge
    hits = mesh.intersect(origins, dirs)
    np.testing.assert_allclose(hits.t[:3], [2 + lo[2], 2 - hi[2], 2 - hi[0]])
    assert np.isfinite(hits.t[3])  # grazing the edge counts as a hit, like the reference
    capped = mesh.intersect(origins, dirs, t_max=1.0)
    assert np.all(capped.triangle == -1)
    far = mesh.intersect(origins[:1], dirs[:1], t_min=2 + lo[2] + 1e-6)  # skips the near face
    np.testing.assert_allclose(far.t, [2 + hi[2]])
    shared = mesh.intersect(origins[0], dirs[:2])  # one origin for all rays
    np.testing.assert_allclose(shared.t[0], hits.t[0])
    with pytest.raises(ValueError, match="directions"):
        mesh.intersect(origins, dirs[:, :2])
    with pytest.raises(ValueError, match="origins"):
        mesh.intersect(origins[:2], dirs)
    with pytest.raises(ValueError, match="finite"):
        mesh.intersect(origins, dirs * np.nan)
    with pytest.raises(ValueError, match="faces"):
        scanner.RayMesh(v, f + 100)
    with pytest.raises(TypeError, match="faces"):
        scanner.RayMesh(v, f.astype(float))
    with pytest.raises(ValueError, match="zero area"):
        scanner.RayMesh(v, np.array([[0, 0, 1]]))
    with pytest.raises(ValueError, match="vertices"):
        scanner.RayMesh(v[:, :2], f)


# --------------------------------------------------------------------------- triangulations
@pytest.mark.parametrize("name", shapes.ANALYTIC_SHAPES)
def test_analytic_meshes_lie_on_the_shapes(name):
    v, f, exact = scanner.analytic_mesh(name)
    assert np.abs(shapes.implicit(name, v)).max() < 1e-9
    lo, hi = shapes.shape_bbox(name)
    assert np.all(v.min(0) >= lo - 1e-9) and np.all(v.max(0) <= hi + 1e-9)
    np.testing.assert_allclose(np.ptp(v, axis=0), hi - lo, atol=2e-3)  # covers the whole shape
    assert exact == (name in ("box", "octahedron", "tetrahedron", "l_block", "steps"))
    if exact:  # the mesh is the shape: outward face normals = implicit gradients
        mesh = scanner.RayMesh(v, f)
        c = v[f].mean(axis=1)
        _, g = scanner._implicit_grad(name, c)
        cos = np.sum(mesh.face_normals * g, 1) / np.linalg.norm(g, axis=1)
        np.testing.assert_allclose(cos, 1, atol=1e-6)


# --------------------------------------------------------------------------- scanner
CLEAN = {"noise": 0.0, "outliers": 0.0, "mixed": 0.0}


def test_scan_of_sphere_lies_on_sphere_with_exact_normals():
    s = scanner.scan("sphere", 4000, 0, **CLEAN)
    assert s.points.shape == (4000, 3) and s.normals.shape == (4000, 3) and s.points.dtype == np.float32
    assert np.all(s.flags == scanner.SURFACE)
    r = np.linalg.norm(s.points.astype(np.float64), axis=1)
    radius = shapes.shape_bbox("sphere")[1][0]
    np.testing.assert_allclose(r, radius, atol=1e-6)  # on the sphere, not on its facets
    np.testing.assert_allclose(s.normals, s.points / r[:, None], atol=1e-5)
    # occlusion: each point faces the scanner that saw it
    to_origin = s.origins[s.view] - s.points
    assert np.all(np.sum(to_origin * s.normals, axis=1) > 0)
    assert len(np.unique(s.view)) == s.params["views"] >= 3


def test_scan_of_mesh_face_normals_and_noise_model():
    v, f, _ = scanner.analytic_mesh("l_block")
    mesh = scanner.RayMesh(v, f)
    noise = 2e-3
    s = scanner.scan((v, f), 6000, 1, noise=noise, outliers=0.0, mixed=0.0)
    np.testing.assert_array_equal(s.normals, mesh.face_normals[s.triangle].astype(np.float32))
    np.testing.assert_allclose(np.linalg.norm(s.normals, axis=1), 1, atol=1e-6)
    # depth error along the ray, in units of the model's sigma = noise x range / max(cos, 0.25)
    p = s.points.astype(np.float64)
    o = s.origins[s.view]
    ray = (p - o) / np.linalg.norm(p - o, axis=1, keepdims=True)
    n = mesh.face_normals[s.triangle]
    a = v[f[s.triangle, 0]]
    cos = np.abs(np.sum(n * ray, 1))
    dr = np.sum(n * (p - a), 1) / np.sum(n * ray, 1)
    t = np.linalg.norm(p - o, axis=1) - dr
    z = dr / (noise * t / np.maximum(cos, 0.25))
    assert np.std(z) == pytest.approx(1.0, abs=0.06)
    assert abs(np.mean(z)) < 0.06
    # noise grows with incidence: oblique returns scatter more in depth than frontal ones
    assert np.std(dr[cos < 0.5]) > 1.5 * np.std(dr[cos > 0.9])


def test_scan_line_anisotropy():
    # one scanner in front of a large square: along a line the rays are line_ratio x closer
    sq = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], float) * 0.5
    f = np.array([[0, 1, 2], [0, 2, 3]])
    s = scanner.scan((sq, f), 3000, 2, directions=[[0, 0, 1]], distance=3.0, line_ratio=3.0, **CLEAN)
    key = {(int(a), int(b)): i for i, (a, b) in enumerate(s.pixel)}
    along = [np.linalg.norm(s.points[i] - s.points[key[(a, b + 1)]]) for (a, b), i in key.items() if (a, b + 1) in key]
    across = [np.linalg.norm(s.points[i] - s.points[key[(a + 1, b)]]) for (a, b), i in key.items() if (a + 1, b) in key]
    assert len(along) > 500 and len(across) > 100
    assert np.median(across) / np.median(along) == pytest.approx(3.0, rel=0.05)
    # the same from geometry alone: nearest neighbours lie along the scan lines
    from sne import KDTree

    d, _ = KDTree(s.points).query(s.points, k=2)
    assert np.median(d[:, 1]) == pytest.approx(np.median(along), rel=0.05)


def test_grazing_dropout():
    def incidence(s):
        o = s.origins[s.view]
        ray = (s.points - o) / np.linalg.norm(s.points - o, axis=1, keepdims=True)
        return np.degrees(np.arccos(np.clip(np.abs(np.sum(ray * s.normals, 1)), 0, 1)))

    kept = incidence(scanner.scan("sphere", 6000, 3, grazing=(55.0, 70.0), **CLEAN))
    full = incidence(scanner.scan("sphere", 6000, 3, grazing=None, **CLEAN))
    assert kept.max() <= 70.0 + 0.5 and full.max() > 80.0
    def ramp(a):
        return np.mean((a > 55) & (a <= 70)) / np.mean(a <= 55)

    assert ramp(kept) < 0.6 * ramp(full)  # the ramp thins returns before the cut-off


def test_outliers_and_mixed_pixels():
    n, frac = 8000, 0.02
    s = scanner.scan("torus", n, 4, outliers=frac, noise=1e-4)
    out = s.flags == scanner.OUTLIER
    assert abs(out.sum() - n * frac) < 4 * np.sqrt(n * frac)
    dist = np.abs(shapes.implicit("torus", s.points))
    surf = s.flags == scanner.SURFACE
    assert np.median(dist[out]) > 20 * np.quantile(dist[surf], 0.99)
    assert s.params["outliers"] == out.sum()
    np.testing.assert_allclose(np.linalg.norm(s.normals, axis=1), 1, atol=1e-5)  # outliers carry a normal too
    # mixed pixels between a near plate and a far one: range strictly between the two
    near = np.array([[-0.2, -0.2, 0.5], [0.2, -0.2, 0.5], [0.2, 0.2, 0.5], [-0.2, 0.2, 0.5]])
    far = np.array([[-1, -1, -0.5], [1, -1, -0.5], [1, 1, -0.5], [-1, 1, -0.5]], float)
    v = np.concatenate([near, far])
    f = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    s = scanner.scan((v, f), 5000, 5, directions=[[0, 0, 1]], distance=2.0, line_ratio=1.0, mixed=1.0, noise=0.0,
                     outliers=0.0)
    z = s.points[:, 2]
    surf = s.flags == scanner.SURFACE
    np.testing.assert_allclose(np.abs(z[surf]), 0.5, atol=1e-9)
    on_near = (s.flags == scanner.MIXED) & (s.triangle < 2)
    on_far = (s.flags == scanner.MIXED) & (s.triangle >= 2)
    assert on_near.sum() > 10 and on_far.sum() > 10
    assert (on_near.sum() + on_far.sum()) < 0.2 * len(s.points)
    # near plate against the far one: a range between the two surfaces
    assert np.all((z[on_near] < 0.5 - 1e-6) & (z[on_near] > -0.5))
    # far plate against nothing: trailing behind it by at most 0.05 x the diagonal (3)
    assert np.all((z[on_far] < -0.5 - 1e-6) & (z[on_far] > -0.5 - 0.05 * 3 - 1e-9))
    # both sit on their plate's border in the scan (grid spacing ~0.03 here)
    assert np.all(np.abs(s.points[on_near, :2]).max(axis=1) > 0.16)
    o = s.origins[0]
    q = o + (s.points[on_far] - o) * ((-0.5 - o[2]) / (z[on_far] - o[2]))[:, None]  # back on the plate
    assert np.all(np.abs(q[:, :2]).max(axis=1) > 0.94)


def test_scan_deterministic_exact_count_and_variant():
    a = scanner.scan("cone", 1500, 7)
    b = scanner.scan("cone", 1500, np.random.default_rng(7))
    c = scanner.scan("cone", 1500, 8)
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.flags, b.flags)
    assert len(c.points) == 1500 and not np.array_equal(a.points, c.points)
    for n in (1, 10):  # tiny scans still reach their count
        assert len(scanner.scan("box", n, 0).points) == n
    p, n = sampling.make_variant("cone", "scan", 1500, 7)
    np.testing.assert_array_equal(p, a.points)
    np.testing.assert_array_equal(n, a.normals)
    v, f, _ = scanner.analytic_mesh("steps")
    p, n = sampling.make_variant((v * 1000.0, f), "scan", 700, 1)  # a mesh in its own units
    assert p.shape == (700, 3) and np.ptp(p, axis=0).max() > 100
    with pytest.raises(TypeError, match="scan variant"):
        sampling.make_variant(lambda m, r: shapes.sample_analytic("sphere", m, r), "scan", 100, 0)


@pytest.mark.parametrize("params, match", [
    ({"view": 3}, "unknown parameter"),
    ({"views": 0}, "views"),
    ({"noise": -1.0}, "noise"),
    ({"grazing": (80.0, 70.0)}, "grazing"),
    ({"distance": 0.1}, "distance"),
    ({"directions": [[0, 0, 0]]}, "directions"),
])
def test_scan_bad_parameters(params, match):
    with pytest.raises((ValueError, TypeError), match=match):
        scanner.scan("sphere", 100, 0, **params)


def test_scan_bad_sources():
    with pytest.raises(ValueError, match="name must be one of"):
        scanner.scan("blob", 100, 0)
    with pytest.raises(TypeError, match="source"):
        scanner.scan(42, 100, 0)
    with pytest.raises(TypeError, match="n_points"):
        scanner.scan("sphere", 10.5, 0)


# --------------------------------------------------------------------------- benchmark + eval
N, Q = 2000, 150


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    out = tmp_path_factory.mktemp("scanbench")
    assert cli.main(["make-benchmark", str(out), "--analytic", "--points", str(N), "--queries", str(Q),
                     "--seed", "5"]) == 0
    return out


def test_make_benchmark_writes_scan_category(bench, tmp_path):
    shapes_ = [nm for nm, _ in sampling.shape_catalog(None, True, 5)["test"]]
    stems = (bench / "testset_scan.txt").read_text().split()
    assert stems == [s + "_scan" for s in shapes_]
    assert set(stems) <= set((bench / "testset_all.txt").read_text().split())
    manifest = json.loads((bench / "benchmark.json").read_text())
    for nm, stem in zip(shapes_, stems):
        p, nr, idx = (io.read_xyz(bench / f"{stem}.xyz"), io.read_normals(bench / f"{stem}.normals"),
                      io.read_pidx(bench / f"{stem}.pidx"))
        assert p.shape == (N, 3) and nr.shape == (N, 3) and len(np.unique(idx)) == Q
        # the files are the seeded scan, and .pidx holds surface points only
        from sne.data.benchmark import _rng

        s = scanner.scan(nm[len(sampling.ANALYTIC_PREFIX):], N, _rng(5, nm, "scan"))
        np.testing.assert_allclose(p, s.points, atol=1e-6)
        assert np.all(s.flags[idx] == scanner.SURFACE)
        assert manifest["variants"]["scan"]["per_shape"][nm]["outliers"] == int(np.sum(s.flags == scanner.OUTLIER))
    out = tmp_path / "noscan"
    assert cli.main(["make-benchmark", str(out), "--analytic", "--points", "300", "--queries", "20",
                     "--no-scan"]) == 0
    assert not (out / "testset_scan.txt").exists()


def test_eval_reports_scan_separately(bench, capsys):
    res = evaluate.evaluate(bench, method="pca", k=12)
    cats = res["categories"]
    assert list(cats) == list(metrics.CATEGORIES) + ["testset_scan"]
    assert cats["testset_scan"]["display"] == "Scan" and cats["testset_scan"]["in_average"] is False
    assert all(cats[c]["in_average"] for c in metrics.CATEGORIES)
    six = np.mean([cats[c]["rmse"] for c in metrics.CATEGORIES])
    assert res["average"] == pytest.approx(six)
    assert res["average"] != pytest.approx(np.mean([d["rmse"] for d in cats.values()]))
    # the scan's figure is the mean over its shapes of the .pidx RMSE
    import sne

    rm = []
    for stem in (bench / "testset_scan.txt").read_text().split():
        p, gt, idx = (io.read_xyz(bench / f"{stem}.xyz"), io.read_normals(bench / f"{stem}.normals"),
                      io.read_pidx(bench / f"{stem}.pidx"))
        rm.append(metrics.rmse_deg(sne.estimate_normals(p, method="pca", k=12)[idx], gt[idx]))
    assert cats["testset_scan"]["rmse"] == pytest.approx(np.mean(rm), rel=1e-6)
    assert metrics.average_over_categories({"testset_scan": 1.0}) is None
    table = evaluate.markdown_table(res).splitlines()
    avg = next(i for i, ln in enumerate(table) if "Average" in ln)
    assert any("| Scan |" in ln for ln in table[avg + 1:])
    assert not any("| Scan |" in ln for ln in table[:avg])


def test_scan_redraws_views_when_the_mesh_is_barely_visible(monkeypatch):
    """A training run died when one random set of views could barely see a mesh: the scan
    now draws new views (same stream) a few times, and only then gives up, with a clear error."""
    from sne.data import scanner as sc

    real = sc._scan_once
    calls = []

    def flaky(*args):
        calls.append(1)
        if len(calls) < 3:
            raise sc._TooLittleVisible("source: too little of the mesh is visible to the scanner")
        return real(*args)

    monkeypatch.setattr(sc, "_scan_once", flaky)
    out = sc.scan("sphere", 500, 0)
    assert len(calls) == 3 and len(out.points) == 500

    def never(*args):
        raise sc._TooLittleVisible("source: too little of the mesh is visible to the scanner")

    monkeypatch.setattr(sc, "_scan_once", never)
    with pytest.raises(ValueError, match="too little of the mesh"):
        sc.scan("sphere", 500, 0)
