"""sne.data.shapes and sne.data.sampling: exact normals, on-surface points, area-uniform sampling, variants, splits."""
import numpy as np
import pytest

from sne.data import sampling, shapes


def _num_grad(name, p, eps=1e-6):
    g = np.stack([(shapes.implicit(name, p + eps * e) - shapes.implicit(name, p - eps * e)) / (2 * eps)
                  for e in np.eye(3)], axis=1)
    return g / np.linalg.norm(g, axis=1, keepdims=True)


def test_required_shapes_present():
    for s in ("sphere", "ellipsoid", "torus", "cylinder", "sine_sheet", "box", "cone", "l_block",
              "octahedron", "rounded_box"):
        assert s in shapes.ANALYTIC_SHAPES
    assert set(shapes.SMOOTH_SHAPES) | set(shapes.CREASED_SHAPES) == set(shapes.ANALYTIC_SHAPES)


@pytest.mark.parametrize("name", shapes.ANALYTIC_SHAPES)
def test_points_on_surface_and_exact_normals(name):
    p, n = shapes.sample_analytic(name, 4000, np.random.default_rng(1))
    assert p.shape == (4000, 3) and n.shape == (4000, 3)
    assert p.dtype == np.float32 and n.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-6)
    # on the surface (float32 rounding of unit-size coordinates)
    assert np.abs(shapes.implicit(name, p.astype(np.float64))).max() < 1e-6
    # normal = implicit gradient direction, oriented outward; creases are measure zero
    g = _num_grad(name, p.astype(np.float64))
    cos = np.sum(g * n, axis=1)
    assert np.mean(cos > 0.9999) > 0.995
    assert np.all(cos > -1e-3)  # never inward
    # normalised: bbox centred, diagonal 1 (sampled bbox is inside the analytic one)
    lo, hi = shapes.shape_bbox(name)
    np.testing.assert_allclose(np.linalg.norm(hi - lo), 1.0, rtol=1e-12)
    np.testing.assert_allclose(lo + hi, 0.0, atol=1e-12)
    assert np.all(p >= lo - 1e-6) and np.all(p <= hi + 1e-6)
    assert np.linalg.norm(p.max(0) - p.min(0)) > 0.9


@pytest.mark.parametrize("name", ["sphere", "torus", "ellipsoid", "sine_sheet", "cone"])
def test_normals_orthogonal_to_local_tangents(name):
    # independent of implicit(): dense sample, neighbours of a point span the tangent plane
    p, n = shapes.sample_analytic(name, 60000, 3)
    p = p.astype(np.float64)
    bad = 0
    for i in range(0, 60000, 1500):
        d = np.linalg.norm(p - p[i], axis=1)
        nb = p[np.argsort(d)[1:12]] - p[i]
        cos = np.abs(nb @ n[i]) / np.linalg.norm(nb, axis=1)
        bad += np.median(cos) > 0.05
    assert bad <= 2  # a few may sit on a crease (cone rim/apex)


def test_sphere_area_uniform_and_deterministic():
    p1, _ = shapes.sample_analytic("sphere", 20000, 5)
    p2, _ = shapes.sample_analytic("sphere", 20000, np.random.default_rng(5))
    np.testing.assert_array_equal(p1, p2)
    # Archimedes: z is uniform on a sphere
    z = p1[:, 2] / np.abs(p1[:, 2]).max()
    hist = np.histogram(z, bins=10, range=(-1, 1))[0]
    assert hist.min() > 0.9 * 2000 and hist.max() < 1.1 * 2000


def test_torus_area_weighting():
    # outer half (cos phi > 0) of a torus has area share (pi R + 2 r) / (2 pi R)
    p, n = shapes.sample_analytic("torus", 40000, 0)
    R, r = 1.0, 0.35
    outer = np.mean(np.hypot(n[:, 0], n[:, 1]) * np.sign(np.sum(p[:, :2] * n[:, :2], axis=1)) > 0)
    expected = (np.pi * R + 2 * r) / (2 * np.pi * R)
    assert abs(outer - expected) < 0.01


def test_sample_analytic_rejects_bad_input():
    with pytest.raises(ValueError, match="name"):
        shapes.sample_analytic("teapot", 10, 0)
    with pytest.raises(ValueError, match="n: expected an int"):
        shapes.sample_analytic("sphere", 0, 0)


# ------------------------------------------------------------------ meshes
def _two_triangles():
    # triangle A area 1.5 (normal +z), triangle B area 0.5 (normal +x): 3:1
    v = np.array([[0, 0, 0], [3, 0, 0], [0, 1, 0], [5, 0, 0], [5, 1, 0], [5, 0, 1]], dtype=np.float64)
    f = np.array([[0, 1, 2], [3, 4, 5]])
    return v, f


def test_sample_mesh_area_uniform_and_face_normals():
    v, f = _two_triangles()
    p, n = sampling.sample_mesh(v, f, 40000, 0)
    on_a = p[:, 0] < 4
    assert abs(on_a.mean() - 0.75) < 0.01
    np.testing.assert_allclose(n[on_a], np.tile([0, 0, 1], (on_a.sum(), 1)), atol=1e-7)
    np.testing.assert_allclose(n[~on_a], np.tile([1, 0, 0], ((~on_a).sum(), 1)), atol=1e-7)
    # inside triangle A: x >= 0, y >= 0, x/3 + y <= 1; and uniform inside (half the area under y < 1 - 1/sqrt2)
    a = p[on_a]
    assert np.all(a[:, 0] >= -1e-6) and np.all(a[:, 1] >= -1e-6) and np.all(a[:, 0] / 3 + a[:, 1] <= 1 + 1e-6)
    assert abs(np.mean(a[:, 1] < 1 - 1 / np.sqrt(2)) - 0.5) < 0.015
    p2, _ = sampling.sample_mesh(v, f, 40000, 0)
    np.testing.assert_array_equal(p, p2)


def test_sample_mesh_ignores_zero_area_faces():
    v, f = _two_triangles()
    f = np.vstack([f, [[0, 0, 1]], [[0, 1, 3]]])  # repeated index; collinear points
    p, _ = sampling.sample_mesh(v, f, 5000, 1)
    assert np.all((p[:, 0] < 3.0001) | (p[:, 0] > 4.999))  # never on the y=z=0 segment beyond x=3
    assert not np.any((np.abs(p[:, 1]) < 1e-9) & (np.abs(p[:, 2]) < 1e-9) & (p[:, 0] > 3.0001))


def test_sample_mesh_validation():
    v, f = _two_triangles()
    with pytest.raises(ValueError, match="vertices"):
        sampling.sample_mesh(v[:, :2], f, 10, 0)
    with pytest.raises(ValueError, match="out of range"):
        sampling.sample_mesh(v, f + 10, 10, 0)
    with pytest.raises(TypeError, match="integer"):
        sampling.sample_mesh(v, f.astype(float), 10, 0)
    with pytest.raises(ValueError, match="n: expected an int"):
        sampling.sample_mesh(v, f, 0, 0)


def test_load_mesh_formats_and_degenerate_faces(tmp_path):
    trimesh = pytest.importorskip("trimesh")
    box = trimesh.creation.box(extents=(1, 2, 3))
    for ext in ("obj", "off", "stl", "ply"):
        path = tmp_path / f"b.{ext}"
        box.export(path)
        v, f = sampling.load_mesh(path)
        assert v.dtype == np.float64 and f.dtype == np.int64 and f.shape == (12, 3)
        np.testing.assert_allclose(np.ptp(v, axis=0), [1, 2, 3], atol=1e-6)
    # degenerate faces are dropped
    (tmp_path / "d.off").write_text("OFF\n4 3 0\n0 0 0\n1 0 0\n0 1 0\n2 0 0\n3 0 1 2\n3 0 1 3\n3 1 1 2\n")
    v, f = sampling.load_mesh(tmp_path / "d.off")
    assert f.tolist() == [[0, 1, 2]]
    (tmp_path / "bad.obj").write_text("this is not a mesh\n")
    with pytest.raises(ValueError):
        sampling.load_mesh(tmp_path / "bad.obj")
    with pytest.raises(FileNotFoundError):
        sampling.load_mesh(tmp_path / "missing.obj")


def test_load_mesh_scene_is_concatenated(tmp_path):
    trimesh = pytest.importorskip("trimesh")
    a = trimesh.creation.box()
    b = trimesh.creation.box()
    b.apply_translation([3, 0, 0])
    scene = trimesh.Scene([a, b])
    path = tmp_path / "scene.glb"
    scene.export(path)
    v, f = sampling.load_mesh(path)
    assert len(f) == 24
    assert np.ptp(v[:, 0]) == pytest.approx(4.0, abs=1e-5)


def test_list_meshes(tmp_path):
    for nm in ("a.obj", "b.STL", "c.off", "d.ply", "SOURCES.md", "e.txt"):
        (tmp_path / nm).write_text("x")
    (tmp_path / "sub.obj").mkdir()
    assert [p.name for p in sampling.list_meshes(tmp_path)] == ["a.obj", "b.STL", "c.off", "d.ply"]
    with pytest.raises(FileNotFoundError):
        sampling.list_meshes(tmp_path / "nope")


def test_normalize_vertices():
    v = np.array([[1, 1, 1], [3, 5, 1], [1, 1, 9.0]])
    w = sampling.normalize_vertices(v)
    np.testing.assert_allclose(w.max(0) + w.min(0), 0, atol=1e-15)
    assert np.linalg.norm(w.max(0) - w.min(0)) == pytest.approx(1.0)


# ------------------------------------------------------------------ variants
def test_gaussian_noise_sigma():
    p, _ = shapes.sample_analytic("box", 50000, 0)
    diag = np.linalg.norm(p.max(0) - p.min(0))
    q = sampling.add_gaussian_noise(p, 0.012, np.random.default_rng(2))
    d = (q.astype(np.float64) - p)
    assert d.std() == pytest.approx(0.012 * diag, rel=0.02)
    assert abs(d.mean()) < 1e-4
    np.testing.assert_array_equal(sampling.add_gaussian_noise(p, 0.0, 0), p)
    with pytest.raises(ValueError, match="sigma_frac"):
        sampling.add_gaussian_noise(p, -1, 0)


def _along(p, d):
    t = p.astype(np.float64) @ d
    return (t - t.min()) / np.ptp(t)


def test_striped_density_reduces_odd_bands():
    p, n = shapes.sample_analytic("sphere", 60000, 0)
    d = np.array([0.0, 0.0, 1.0])
    t = _along(p, d)
    q, m = sampling.striped_density(p, n, np.random.default_rng(1), bands=8, sparse_keep=0.1, direction=d)
    assert len(q) < len(p)
    # kept rows are rows of the input, with their normals
    idx = {tuple(r) for r in p.tolist()}
    assert all(tuple(r) in idx for r in q[:200].tolist())
    band_in = np.minimum((t * 8).astype(int), 7)
    tq = (q.astype(np.float64) @ d - (p.astype(np.float64) @ d).min()) / np.ptp(p.astype(np.float64) @ d)
    band_out = np.minimum((tq * 8).astype(int), 7)
    for b in range(8):
        ratio = np.sum(band_out == b) / np.sum(band_in == b)
        assert ratio == pytest.approx(1.0 if b % 2 == 0 else 0.1, abs=0.04)


def test_gradient_density_falls_linearly():
    p, n = shapes.sample_analytic("sphere", 80000, 0)
    d = np.array([0.0, 0.0, 1.0])  # z is uniform on a sphere, so t is uniform in [0, 1]
    q, _ = sampling.gradient_density(p, n, np.random.default_rng(1), min_keep=0.05, direction=d)
    z = p[:, 2].astype(np.float64)
    t_in = _along(p, d)
    tq = (q[:, 2] - z.min()) / np.ptp(z)
    assert len(q) / len(p) == pytest.approx(1 - 0.95 / 2, abs=0.01)
    for lo in np.arange(0, 1, 0.2):
        sel = (t_in >= lo) & (t_in < lo + 0.2)
        ratio = np.sum((tq >= lo) & (tq < lo + 0.2)) / sel.sum()
        assert ratio == pytest.approx(np.mean(1 - 0.95 * t_in[sel]), abs=0.02)


@pytest.mark.parametrize("variant", list(sampling.VARIANTS))
def test_make_variant_sources_and_counts(variant):
    v, f = _two_triangles()
    for src in ("torus", (v, f), lambda k, rng: shapes.sample_analytic("cone", k, rng)):
        p, n = sampling.make_variant(src, variant, 3000, np.random.default_rng(4))
        assert p.shape == (3000, 3) and n.shape == (3000, 3)
        assert p.dtype == np.float32 and n.dtype == np.float32
        np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1, atol=1e-6)
        p2, n2 = sampling.make_variant(src, variant, 3000, np.random.default_rng(4))
        np.testing.assert_array_equal(p, p2)
    # noise-free variants lie on the surface; noisy ones do not, by about sigma
    p, n = sampling.make_variant("sphere", variant, 5000, 0)
    off = np.abs(shapes.implicit("sphere", p.astype(np.float64)))
    var = sampling.VARIANTS[variant]
    if var.kind == "noise":
        assert np.sqrt(np.mean(off**2)) == pytest.approx(var.params["sigma_frac"], rel=0.1)  # diag ~ 1
    else:
        assert off.max() < 1e-6


def test_make_variant_validation():
    with pytest.raises(ValueError, match="variant"):
        sampling.make_variant("sphere", "medium", 10, 0)
    with pytest.raises(TypeError, match="source"):
        sampling.make_variant(42, "no_noise", 10, 0)
    assert list(sampling.VARIANTS) == ["no_noise", "low_noise", "med_noise", "high_noise",
                                       "vardensity_striped", "vardensity_gradient"]


# ------------------------------------------------------------------ splits
def test_split_deterministic_disjoint_complete():
    names = [f"shape{i}" for i in range(37)]
    s1 = sampling.split_shapes(names, seed=0)
    s2 = sampling.split_shapes(list(reversed(names)), seed=0)
    assert s1 == s2
    allv = s1["train"] + s1["val"] + s1["test"]
    assert sorted(allv) == sorted(names) and len(set(allv)) == len(names)
    assert (len(s1["train"]), len(s1["val"]), len(s1["test"])) == (26, 4, 7)
    s3 = sampling.split_shapes(names, seed=1)
    assert s3["test"] != s1["test"]
    s4 = sampling.split_shapes(names, seed=0, fractions=(0.5, 0, 0.5))
    assert s4["val"] == [] and len(s4["test"]) in (18, 19)
    tiny = sampling.split_shapes(["a", "b", "c"], seed=0)
    assert all(len(v) == 1 for v in tiny.values())
    with pytest.raises(ValueError, match="fractions"):
        sampling.split_shapes(names, 0, fractions=(1, -1, 1))


def test_shape_catalog(tmp_path):
    trimesh = pytest.importorskip("trimesh")
    for i in range(6):
        trimesh.creation.box().export(tmp_path / f"m{i}.obj")
    cat = sampling.shape_catalog(tmp_path, analytic=True, seed=0)
    names = [nm for split in cat.values() for nm, _ in split]
    assert len(names) == len(set(names)) == 6 + len(shapes.ANALYTIC_SHAPES)
    assert all(isinstance(src, str) for nm, src in cat["test"] if nm.startswith("analytic_"))
    mesh_test = [nm for nm, _ in cat["test"] if not nm.startswith("analytic_")]
    assert mesh_test == sampling.split_shapes([f"m{i}" for i in range(6)], 0)["test"]
    # a planar mesh is dropped from its split without moving any other shape
    names6 = [f"m{i}" for i in range(6)]
    flat = sampling.split_shapes(names6, 0)["train"][0]
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0.0]])
    trimesh.Trimesh(v, [[0, 1, 2], [1, 3, 2]], process=False).export(tmp_path / f"{flat}.obj")
    cat2 = sampling.shape_catalog(tmp_path, analytic=False, seed=0)
    for split, names in sampling.split_shapes(names6, 0).items():
        assert [nm for nm, _ in cat2[split]] == [n for n in names if n != flat]
    kept = sampling.shape_catalog(tmp_path, analytic=False, seed=0, drop_flat=False)
    assert flat in [nm for nm, _ in kept["train"]]


def test_is_flat():
    rng = np.random.default_rng(0)
    plane = np.column_stack([rng.random((50, 2)), np.zeros(50)]) @ np.linalg.qr(rng.standard_normal((3, 3)))[0]
    assert sampling.is_flat(plane)
    assert not sampling.is_flat(plane + np.array([0, 0, 1e-3]) * rng.random((50, 1)))
    assert not sampling.is_flat(rng.random((50, 3)))
