"""Graph orientation on tiles (sne.orient_tiles, through sne.estimate_normals_file): a
cloud within the sample size gets the whole cloud's orientation, a larger one is oriented
by a sample's vote and still comes out outward on closed shapes, far from the origin; the
vote equals a brute-force NumPy reference; the sample depends only on the rows; a resumed
run redoes only the missing tiles and a changed orientation redoes them all; bad
arguments are one-line errors."""
from __future__ import annotations

import numpy as np
import pytest
from synthetic import noisy_slab, thin_slab

import sne
import sne.orient as orient_module
import sne.orient_tiles as ot
import sne.orient_vote as ov
from sne import io as sio
from sne.cli import main
from sne.tiles import estimate_normals_file

UTM = np.array([512345.0, 4512345.0, 231.0])


def sphere(n, centre, radius, rng):
    v = rng.standard_normal((n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return centre + radius * v, v


def torus(n, centre, big, small, rng):
    u, w = rng.uniform(0, 2 * np.pi, (2, n))
    ring = np.c_[np.cos(u), np.sin(u), np.zeros(n)]
    nrm = np.cos(w)[:, None] * ring + np.sin(w)[:, None] * np.array([0.0, 0.0, 1.0])
    return centre + big * ring + small * nrm, nrm


def three_objects(n, seed=0):
    """Two spheres and a torus side by side along x (closed, outward truth), at UTM."""
    rng = np.random.default_rng(seed)
    a = sphere(n // 3, np.array([0.0, 0.0, 0.0]), 1.0, rng)
    b = sphere(n // 3, np.array([3.0, 0.5, 0.0]), 0.8, rng)
    c = torus(n - 2 * (n // 3), np.array([6.5, 0.0, 0.0]), 1.2, 0.4, rng)
    pts = np.vstack([a[0], b[0], c[0]])
    truth = np.vstack([a[1], b[1], c[1]])
    order = rng.permutation(n)  # input order unrelated to space
    return pts[order] + UTM, truth[order]


def outward(normals, truth) -> float:
    return float(np.mean(np.einsum("ij,ij->i", normals, truth) > 0))


def alter_orientation(monkeypatch, on_tiles=None, on_sample=None):
    """`sne.orient_normals` with its output changed by `on_tiles(normals)` in the tiles'
    calls (they ask for info) and by `on_sample(normals)` in the sample's."""
    real = orient_module.orient_normals

    def altered(points, normals, method="auto", **kw):
        out = real(points, normals, method=method, **kw)
        if kw.get("return_info"):
            return out if on_tiles is None else (on_tiles(out[0]), *out[1:])
        return out if on_sample is None else on_sample(out)

    monkeypatch.setattr(orient_module, "orient_normals", altered)


@pytest.fixture(scope="module")
def objects(tmp_path_factory):
    pts, truth = three_objects(18000)
    path = tmp_path_factory.mktemp("orient_tiles") / "in.ply"
    sio.write_cloud(path, pts, properties={"label": np.arange(len(pts)) % 5})
    return path, pts, truth


def test_within_the_sample_tiles_get_the_whole_clouds_orientation(objects, tmp_path):
    path, pts, truth = objects
    info = estimate_normals_file(path, tmp_path / "t.ply", "pca", 20, tile_size=1.5, orient="auto")
    assert info["tiled"] and info["n_tiles"] >= 8 and info["orient"] == "auto" and info["orient_whole"]
    whole = estimate_normals_file(path, tmp_path / "w.ply", "pca", 20, orient="auto")
    assert not whole["tiled"] and whole["orient"] == "auto"
    t, w = sio.read_cloud(tmp_path / "t.ply"), sio.read_cloud(tmp_path / "w.ply")
    assert np.array_equal(t.points, pts) and np.array_equal(t.properties["label"], np.arange(len(pts)) % 5)
    # the same unoriented normals (pca tiles are exact), the same signs but where float32
    # coordinates of the tiles break a tie differently
    assert np.allclose(np.abs(t.normals), np.abs(w.normals), atol=1e-6)
    assert np.mean(np.einsum("ij,ij->i", t.normals, w.normals) > 0) > 0.999
    assert outward(t.normals, truth) > 0.999 and outward(w.normals, truth) > 0.999


@pytest.mark.parametrize("method", ["auto", "mst"])
def test_a_sample_orients_tiles_outward(objects, tmp_path, monkeypatch, method):
    path, pts, truth = objects
    monkeypatch.setattr(ot, "ORIENT_SAMPLE", 3000)
    info = estimate_normals_file(path, tmp_path / "t.ply", "pca", 20, tile_size=1.5, orient=method)
    assert not info["orient_whole"] and 2700 < info["orient_sample"] < 3300
    assert info["orient_components"] >= info["n_tiles"]
    got = sio.read_cloud(tmp_path / "t.ply")
    assert outward(got.normals, truth) > 0.995
    # the tiles' unoriented normals are those of the whole cloud: only the signs changed
    ref = sne.estimate_normals(pts, method="pca", k=20)
    assert np.allclose(np.abs(np.einsum("ij,ij->i", got.normals, ref)), 1.0, atol=1e-5)


def test_tiles_whose_own_trees_point_inward_are_turned(objects, tmp_path, monkeypatch):
    # Every tile's forest made to point inward (all signs turned before the vote): the
    # sample's vote turns every component back.
    path, pts, truth = objects
    monkeypatch.setattr(ot, "ORIENT_SAMPLE", 3000)
    alter_orientation(monkeypatch, on_tiles=lambda n: -n)
    info = estimate_normals_file(path, tmp_path / "t.ply", "pca", 20, tile_size=1.5, orient="auto")
    assert info["orient_flipped_components"] >= info["n_tiles"]
    assert outward(sio.read_cloud(tmp_path / "t.ply").normals, truth) > 0.995


def test_single_points_a_tile_got_wrong_are_turned_by_the_sample(objects, tmp_path, monkeypatch):
    # Every 50th point of each tile turned by its forest: pieces of one point, too small to
    # be segments (SEGMENT_MIN); their sample neighbours disagree unanimously.
    path, pts, truth = objects
    monkeypatch.setattr(ot, "ORIENT_SAMPLE", 3000)
    def speckled(n):
        wrong = n.copy()
        wrong[::50] *= -1.0
        return wrong

    alter_orientation(monkeypatch, on_tiles=speckled)
    info = estimate_normals_file(path, tmp_path / "t.ply", "pca", 20, tile_size=1.5, orient="auto")
    assert info["orient_flipped_points"] >= 0.9 * len(pts) / 50
    assert outward(sio.read_cloud(tmp_path / "t.ply").normals, truth) > 0.997


@pytest.mark.parametrize("tile_size", [10.0, 0.4])
def test_a_sample_too_sparse_for_a_thin_wall_does_not_turn_it(tmp_path, monkeypatch, tile_size):
    # The tiles find the plate's walls at full density and orient both faces outward; a 2k
    # sample (3 spacings) cannot, and half its normals are wrong. Walled components that
    # disagree with the sample at its own points keep their signs (WALL_TRUST).
    p, truth = thin_slab(20000, rng=3, dtype=np.float64)
    path = tmp_path / "plate.npy"
    np.save(path, p + UTM)
    whole = estimate_normals_file(path, tmp_path / "w.npy", "pca", orient="auto")
    assert not whole["tiled"] and outward(sio.read_cloud(tmp_path / "w.npy").normals, truth) > 0.98
    monkeypatch.setattr(ot, "ORIENT_SAMPLE", 2000)
    info = estimate_normals_file(path, tmp_path / "t.npy", "pca", orient="auto", tile_size=tile_size)
    assert info["orient_doubted_components"] >= 1
    assert outward(sio.read_cloud(tmp_path / "t.npy").normals, truth) > 0.98
    # trusting the sample (and, for the one tile, not keeping a component wholly inside it):
    # half the plate turned
    monkeypatch.setattr(ot, "WALL_TRUST", 0.0)
    monkeypatch.setattr(ot, "_complete", lambda plan, t, xyz, comp, keep, n_comp, margin: np.zeros(n_comp, bool))
    estimate_normals_file(path, tmp_path / "u.npy", "pca", orient="auto", tile_size=tile_size)
    assert outward(sio.read_cloud(tmp_path / "u.npy").normals, truth) < 0.7


def test_a_component_wholly_inside_its_tile_keeps_its_signs(objects, tmp_path, monkeypatch):
    # Tiles 4.5 wide from x = -1: the first sphere (x in [-1, 1]) lies inside the first tile,
    # the second sphere ([2.2, 3.8]) and the torus ([4.9, 8.1]) straddle borders. A sample
    # made to point inward everywhere turns the cut ones and leaves the whole one outward.
    path, pts, truth = objects
    monkeypatch.setattr(ot, "ORIENT_SAMPLE", 3000)
    alter_orientation(monkeypatch, on_sample=lambda n: -n)
    info = estimate_normals_file(path, tmp_path / "t.ply", "pca", 20, tile_size=4.5, orient="auto")
    assert info["n_tiles"] == 3 and info["orient_doubted_components"] >= 1
    got = sio.read_cloud(tmp_path / "t.ply").normals
    x = pts[:, 0] - UTM[0]
    first, second = x < 1.5, (x > 1.5) & (x < 4.5)
    assert outward(got[first], truth[first]) > 0.99
    assert outward(got[second], truth[second]) < 0.01


def brute_votes(xyz, oriented, s_xyz, s_nrm):
    d = np.linalg.norm(xyz[:, None, :] - s_xyz[None], axis=2)
    j = np.argsort(d, axis=1)[:, :ov.VOTE_K]
    out, total = np.zeros(len(xyz)), np.zeros(len(xyz))
    for i in range(len(xyz)):
        for jj in j[i]:
            chord = xyz[i] - s_xyz[jj]
            sine = abs(chord @ s_nrm[jj]) / np.linalg.norm(chord)
            w = max(0.0, 1.0 - sine / ov.SIDE_LIMIT)
            out[i] += w * (oriented[i] @ s_nrm[jj])
            total[i] += w * abs(oriented[i] @ s_nrm[jj])
    return out, total


def test_votes_equal_brute_force():
    rng = np.random.default_rng(3)
    s_xyz = rng.uniform(-1, 1, (300, 3)).astype(np.float32)
    s_nrm = rng.standard_normal((300, 3)).astype(np.float32)
    s_nrm /= np.linalg.norm(s_nrm, axis=1, keepdims=True)
    xyz = rng.uniform(-1, 1, (200, 3)).astype(np.float32)
    oriented = rng.standard_normal((200, 3)).astype(np.float32)
    got, got_w = ov.sample_votes(xyz, oriented, s_xyz, s_nrm, 2)
    ref, ref_w = brute_votes(xyz.astype(np.float64), oriented.astype(np.float64), s_xyz.astype(np.float64),
                             s_nrm.astype(np.float64))
    assert np.allclose(got, ref, atol=1e-6) and np.allclose(got_w, ref_w, atol=1e-6) and (ref != 0).mean() > 0.5


def test_votes_of_a_thin_plates_other_face_count_less():
    # Two faces 0.02 apart, sample spacing ~0.03: a point's nearest sample points include
    # the other face's, whose (outward) normals are opposite; their chords leave the
    # tangent planes, so they weigh less than the point's own face (nothing within ~0.035),
    # and nearly every point votes for its own face's sign.
    rng = np.random.default_rng(5)
    n = 4000
    top = np.c_[rng.uniform(0, 1, (n, 2)), np.full(n, 0.01)]
    bottom = np.c_[rng.uniform(0, 1, (n, 2)), np.full(n, -0.01)]
    s_xyz = np.vstack([top[::4], bottom[::4]]).astype(np.float32)
    up, down = np.tile([0, 0, 1.0], (n // 4, 1)), np.tile([0, 0, -1.0], (n // 4, 1))
    s_nrm = np.vstack([up, down]).astype(np.float32)
    q = np.vstack([top[1::4], bottom[1::4]]).astype(np.float32)
    assert (ov.sample_votes(q, np.vstack([up, down]).astype(np.float32), s_xyz, s_nrm, 1)[0] > 0).mean() > 0.98
    # without the side weight the other face's points cancel or turn many votes (0.41 here)
    d = np.linalg.norm(q[:, None] - s_xyz[None], axis=2)
    nearest = np.argsort(d, axis=1)[:, :ov.VOTE_K]
    plain = np.einsum("id,ikd->i", np.vstack([up, down]), s_nrm[nearest])
    assert (plain <= 0).mean() > 0.3


def test_the_sample_is_a_hash_of_the_row():
    rows = np.arange(200_000, dtype=np.int64)
    pick = ot._sampled(rows, len(rows), 20_000)
    assert abs(pick.sum() - 20_000) < 600
    part = np.sort(np.random.default_rng(0).choice(rows, 5000, replace=False))
    assert np.array_equal(ot._sampled(part, len(rows), 20_000), pick[part])
    assert ot._sampled(part, 5000, 5000).all()


def test_a_resumed_orientation_redoes_only_missing_tiles(objects, tmp_path, monkeypatch):
    path, pts, truth = objects
    monkeypatch.setattr(ot, "ORIENT_SAMPLE", 3000)
    work = tmp_path / "work"
    real, calls = ot.orient_tile, []

    def failing(plan, t, spec, threads=None):
        if len(calls) == 3:
            raise MemoryError("stop here")
        calls.append(t)
        return real(plan, t, spec, threads)

    monkeypatch.setattr(ot, "orient_tile", failing)
    with pytest.raises(MemoryError):
        estimate_normals_file(path, tmp_path / "t.ply", "pca", 20, tile_size=1.5, orient="auto", resume=work)
    assert not (tmp_path / "t.ply").exists() and len(calls) == 3
    sampled = []
    real_sample = ot._orient_sample
    monkeypatch.setattr(ot, "_orient_sample", lambda *a: sampled.append(1) or real_sample(*a))
    seen = []
    monkeypatch.setattr(ot, "orient_tile", lambda plan, t, spec, threads=None: seen.append(t) or real(plan, t, spec,
                                                                                                          threads))
    info = estimate_normals_file(path, tmp_path / "t.ply", "pca", 20, tile_size=1.5, orient="auto", resume=work)
    assert info["tiles_resumed"] == info["n_tiles"] and not sampled
    assert sorted(seen + calls) == list(range(info["n_tiles"]))
    assert outward(sio.read_cloud(tmp_path / "t.ply").normals, truth) > 0.995


def test_a_changed_orientation_redoes_every_tile(objects, tmp_path, monkeypatch):
    path, pts, truth = objects
    monkeypatch.setattr(ot, "ORIENT_SAMPLE", 3000)
    work = tmp_path / "work"
    real = ot.orient_tile
    monkeypatch.setattr(ot, "orient_tile", lambda *a: (_ for _ in ()).throw(MemoryError("stop")))
    with pytest.raises(MemoryError):
        estimate_normals_file(path, tmp_path / "t.ply", "pca", 20, tile_size=1.5, orient="auto", resume=work)
    assert (work / "oriented" / "sample.json").exists()
    seen = []
    monkeypatch.setattr(ot, "orient_tile", lambda plan, t, spec, threads=None: seen.append(t) or real(plan, t, spec,
                                                                                                          threads))
    info = estimate_normals_file(path, tmp_path / "t.ply", "pca", 20, tile_size=1.5, orient="mst", resume=work)
    assert info["orient"] == "mst" and len(seen) == info["n_tiles"]


def test_cli_orients_tiles(objects, tmp_path, capsys, monkeypatch):
    path, pts, truth = objects
    monkeypatch.setattr(ot, "ORIENT_SAMPLE", 3000)
    out = tmp_path / "o.ply"
    assert main(["estimate", str(path), "-o", str(out), "--method", "pca", "--tile-size", "1.5", "--orient"]) == 0
    err = capsys.readouterr().err
    assert "oriented (auto, by a " in err and "-point sample)" in err and "Traceback" not in err
    assert "orienting a sample of " in err and "oriented tile 1/" in err
    assert outward(sio.read_cloud(out).normals, truth) > 0.995


@pytest.mark.parametrize("kwargs, match", [
    ({"orient": "sideways"}, "orient: expected None, 'auto', 'mst' or 'viewpoint'"),
    ({"orient": "mst", "viewpoint": UTM}, "not used by orient='mst'"),
    ({"orient_k": 5}, "apply with orient='mst' or 'auto' only"),
    ({"orient": "viewpoint", "thin_walls": False}, "apply with orient='mst' or 'auto' only"),
    ({"orient": "auto", "orient_k": 0}, "orient_k"),
    ({"orient": "auto", "thin_walls": 1}, "thin_walls: expected True or False"),
])
def test_bad_orientation_arguments(objects, tmp_path, kwargs, match):
    path, _, _ = objects
    with pytest.raises((ValueError, TypeError), match=match):
        estimate_normals_file(path, tmp_path / "t.ply", "pca", 20, tile_size=1.5, **kwargs)
    assert not (tmp_path / "t.ply").exists()


@pytest.mark.parametrize("drop", [False, True])
def test_the_reported_spanning_forest_is_one_tree_per_component(drop):
    # what the tiles cut into segments (info tree_parent)
    pts, truth = three_objects(3000, seed=2)
    normals = truth.copy()
    if drop:
        normals[::97] = np.nan
    _, info = sne.orient_normals(pts, normals, method="auto", return_info=True, drop_invalid=drop)
    parent, comp = info["tree_parent"], info["components"]
    kept = comp >= 0
    assert len(parent) == len(pts) and (parent[~kept] == -1).all()
    roots = np.flatnonzero(kept & (parent < 0))
    assert len(roots) == info["n_components"] and np.array_equal(np.sort(comp[roots]), np.arange(len(roots)))
    child = np.flatnonzero(parent >= 0)
    assert (comp[parent[child]] == comp[child]).all() and kept[parent[child]].all()
    # no cycles: every point reaches its root within n steps
    at = np.arange(len(pts))
    for _ in range(len(pts)):
        nxt = np.where(parent[at] >= 0, parent[at], at)
        if np.array_equal(nxt, at):
            break
        at = nxt
    assert (parent[at[kept]] == -1).all() and (comp[at[kept]] == comp[kept]).all()


def test_the_models_normals_orient_on_tiles_over_pca(tmp_path, monkeypatch):
    # method "sne": the tiles orient over PCA normals (guide), as the in-memory run does
    pts, truth = three_objects(6000, seed=4)
    path = tmp_path / "in.npy"
    np.save(path, pts)
    monkeypatch.setattr(ot, "ORIENT_SAMPLE", 2000)
    info = estimate_normals_file(path, tmp_path / "t.npy", "sne", tile_size=3.0, orient="auto", threads=2)
    assert info["tiled"] and not info["orient_whole"] and info["n_tiles"] >= 3
    assert outward(sio.read_cloud(tmp_path / "t.npy").normals, truth) > 0.99


def test_tile_wall_sample_is_the_tiles_share_of_the_whole_clouds():
    assert ot.tile_wall_sample(30_000, 300_000) == orient_module.WALL_SAMPLE // 10
    assert ot.tile_wall_sample(100_000, 300_000) == round(orient_module.WALL_SAMPLE / 3)
    assert ot.tile_wall_sample(1_000, 10**7) == ot.TILE_WALL_SAMPLE_MIN


def test_tiles_look_for_noisy_walls_at_the_whole_clouds_density(tmp_path, monkeypatch):
    # A 60k-point plate whose faces noise blurs: the whole run finds its walls on a 10k
    # sample (the second wall test); a tile looking on 10k points of its own sees them
    # several spacings apart and orients like the plain tree, and a 6k sample cannot tell
    # its faces apart either.
    p, truth = noisy_slab(60000, seed=7)
    path = tmp_path / "slab.npy"
    np.save(path, p.astype(np.float64) + UTM)
    whole = estimate_normals_file(path, tmp_path / "w.npy", "pca", orient="auto")
    assert not whole["tiled"] and outward(sio.read_cloud(tmp_path / "w.npy").normals, truth) > 0.9
    monkeypatch.setattr(ot, "ORIENT_SAMPLE", 6000)
    info = estimate_normals_file(path, tmp_path / "t.npy", "pca", orient="auto", tile_size=0.5)
    assert info["tiled"] and info["n_tiles"] > 1
    assert outward(sio.read_cloud(tmp_path / "t.npy").normals, truth) > 0.9
    monkeypatch.setattr(ot, "tile_wall_sample", lambda tile_points, total_points: orient_module.WALL_SAMPLE)
    estimate_normals_file(path, tmp_path / "u.npy", "pca", orient="auto", tile_size=0.5)
    assert outward(sio.read_cloud(tmp_path / "u.npy").normals, truth) < 0.7
