"""The input boundary (sne._validate): georeferenced and extreme-scale clouds give the
same normals as the centred cloud, the compiled core refuses what it cannot search,
and the shared argument checks."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

import sne
from sne import _core
from sne._validate import MAX_POINTS, Frame, as_cloud, available_cpus, check_int, resolve_workers

UTM = np.array([512345.678, 4512345.678, 123.456])


def sphere(n=3000, radius=5.0, seed=0):
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return radius * v, v


def angles_deg(a, b):
    c = np.abs(np.sum(a * b, axis=1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1)))
    return np.degrees(np.arccos(np.clip(c, 0.0, 1.0)))


def assert_same_normals(a, b, tol_deg=0.05):
    """Same unoriented normals up to float32 rounding of the coordinates."""
    err = angles_deg(a, b)
    assert np.percentile(err, 99) < tol_deg and err.max() < 2.0, (np.percentile(err, 99), err.max())


# ----------------------------------------------------------------------------- frame


def test_frame_is_centred_power_of_two():
    pts, _ = sphere()
    cloud = as_cloud(pts + UTM)
    assert cloud.points.dtype == np.float32 and cloud.points.flags.c_contiguous
    assert np.abs(cloud.points).max() <= 1.0
    m, e = np.frexp(cloud.frame.scale)
    assert m == 0.5  # a power of two: scaling is exact
    np.testing.assert_allclose(cloud.frame.to_user(cloud.points), pts + UTM, rtol=0, atol=5 * 2**-24 * 8)


def test_frame_of_a_single_location():
    cloud = as_cloud(np.tile(UTM, (5, 1)))
    assert cloud.frame.scale == 1.0 and (cloud.points == 0).all()


@pytest.mark.parametrize("exponent", [100, -100, 900, -900])
def test_extreme_scales_map_into_the_unit_box(exponent):
    pts, _ = sphere(200)
    cloud = as_cloud(pts * 2.0**exponent)
    ref = as_cloud(pts)
    np.testing.assert_array_equal(cloud.points, ref.points)  # power-of-two scales cancel exactly
    assert cloud.frame.scale == ref.frame.scale * 2.0**exponent


def test_float32_input_far_from_origin_warns():
    pts, _ = sphere(500)
    with pytest.warns(UserWarning, match="float64"):
        as_cloud((pts + UTM).astype(np.float32))


# ----------------------------------------------------------------------------- normals


@pytest.mark.parametrize("method", ["pca", "jet"])
@pytest.mark.parametrize("transform", ["utm", "huge", "tiny", "int_mm_utm"])
def test_classical_normals_do_not_depend_on_offset_or_scale(method, transform):
    pts, _ = sphere()
    ref = sne.estimate_normals(pts, method=method, k=24)
    if transform == "utm":
        moved = pts + UTM
    elif transform == "huge":
        moved = pts * 1e30 + 3e30
    elif transform == "tiny":
        moved = pts * 1e-30
    else:  # LAS-style scaled int32 with a UTM offset, read as float64
        ints = np.round(pts / 0.001).astype(np.int32)
        pts = ints * 0.001
        ref = sne.estimate_normals(pts, method=method, k=24)
        moved = ints * 0.001 + UTM
    assert_same_normals(sne.estimate_normals(moved, method=method, k=24), ref)


def test_old_float32_cast_would_fail_here():
    """The reason for the boundary: a float32 cast at UTM offsets (0.25-0.5 m resolution)
    ruins a 5 m sphere; the boundary keeps it exact."""
    pts, gt = sphere(radius=1.0)
    naive = (pts + UTM).astype(np.float32).astype(np.float64)  # what casting first did
    bad = sne.classical.classical_normals(naive - naive.mean(0), k=24)
    good = sne.estimate_normals(pts + UTM, method="pca", k=24)
    assert np.sqrt(np.mean(angles_deg(bad, gt) ** 2)) > 20
    assert np.sqrt(np.mean(angles_deg(good, gt) ** 2)) < 2


def test_model_normals_do_not_depend_on_offset_or_scale():
    pts, _ = sphere(1500)
    ref = sne.estimate_normals(pts)
    assert_same_normals(sne.estimate_normals(pts + UTM), ref, tol_deg=0.2)
    assert_same_normals(sne.estimate_normals(pts * 1e-30), ref, tol_deg=0.2)


def test_radius_is_in_the_callers_units():
    pts, _ = sphere()
    ref, info = sne.estimate_normals(pts, method="pca", k=None, radius=1.0, return_info=True)
    out, info2 = sne.estimate_normals(pts * 1000.0 + UTM, method="pca", k=None, radius=1000.0, return_info=True)
    np.testing.assert_array_equal(info["neighbours"], info2["neighbours"])
    assert_same_normals(out, ref)


def test_files_with_offsets_give_the_same_normals(tmp_path):
    from sne import io

    pts, _ = sphere(2000)
    ref = sne.estimate_normals(pts, method="pca", k=20)
    for ext in (".ply", ".xyz", ".npy"):
        path = tmp_path / f"utm{ext}"
        io.write_cloud(path, pts + UTM)
        cloud = io.read_cloud(path)
        assert cloud.points.dtype == np.float64
        np.testing.assert_allclose(cloud.points, pts + UTM, rtol=0, atol=1e-6)
        assert_same_normals(sne.estimate_normals(cloud.points, method="pca", k=20), ref)


def test_las_with_mm_scale_and_utm_offset(tmp_path):
    laspy = pytest.importorskip("laspy")
    pts, _ = sphere(2000)
    ints = np.round(pts / 0.001)
    pts = ints * 0.001
    header = laspy.LasHeader(point_format=3, version="1.2")
    header.scales = np.array([0.001, 0.001, 0.001])
    header.offsets = UTM.round()
    las = laspy.LasData(header)
    las.x, las.y, las.z = (pts + UTM.round()).T
    path = tmp_path / "tile.las"
    las.write(str(path))
    from sne import io

    cloud = io.read_cloud(path)
    np.testing.assert_allclose(cloud.points - UTM.round(), pts, rtol=0, atol=1e-9)
    ref = sne.estimate_normals(pts, method="pca", k=20)
    assert_same_normals(sne.estimate_normals(cloud.points, method="pca", k=20), ref)


# ----------------------------------------------------------------------------- kd-tree


def test_kdtree_with_offsets_matches_centred():
    pts, _ = sphere(2000)
    q = pts[::7] + 0.01
    d0, i0 = sne.KDTree(pts).query(q, k=8)
    d1, i1 = sne.KDTree(pts + UTM).query(q + UTM, k=8)
    np.testing.assert_array_equal(i0, i1)
    np.testing.assert_allclose(d0, d1, rtol=1e-5, atol=1e-6)
    d2, _ = sne.KDTree(pts * 1e30).query(q * 1e30, k=8)  # distances in the caller's units
    np.testing.assert_allclose(d2, d0 * 1e30, rtol=0, atol=5e-6 * 5 * 1e30)


def test_kdtree_accepts_torch_tensors():
    torch = pytest.importorskip("torch")
    pts, _ = sphere(300)
    t = torch.tensor(pts, dtype=torch.float32, requires_grad=True)
    d, i = sne.KDTree(t).query(t[:5], k=3)
    d_ref, i_ref = sne.KDTree(pts).query(pts[:5], k=3)
    np.testing.assert_array_equal(i, i_ref)
    tb = torch.tensor(pts, dtype=torch.bfloat16)
    d, i = sne.KDTree(tb).query(tb[:5], k=1)
    np.testing.assert_array_equal(i[:, 0], np.arange(5))


def test_core_refuses_coordinates_whose_distances_overflow():
    """Before: 1e30 float32 coordinates overflowed the squared distances and the search
    returned uninitialised index slots (IndexError downstream, valgrind errors)."""
    pts = np.random.default_rng(0).normal(size=(100, 3)).astype(np.float32) * np.float32(1e30)
    with pytest.raises(ValueError, match="beyond 1e18"):
        _core.KDTree(pts, 16)
    tree = _core.KDTree(np.random.default_rng(0).normal(size=(100, 3)).astype(np.float32), 16)
    with pytest.raises(ValueError, match="queries"):
        tree.query(np.full((2, 3), 1e30, np.float32), 5, 1)
    with pytest.raises(ValueError, match="queries"):
        tree.query(np.full((2, 3), np.nan, np.float32), 5, 1)
    with pytest.raises(ValueError, match="centers"):
        _core.extract_patches(tree, np.full((2, 3), np.inf, np.float32), 10, 1)
    with pytest.raises(ValueError):
        _core.classical_normals(pts, 0, 10, 0.0, 2, 1)


@pytest.mark.parametrize("k", [1, 5, 32, 33, 100])
def test_every_result_slot_is_a_valid_index(k):
    pts = np.random.default_rng(1).normal(size=(100, 3)).astype(np.float32)
    # a duplicate-heavy cloud: many equal distances
    pts[50:] = pts[0]
    tree = _core.KDTree(pts, 4)
    d, i = tree.query(pts, k, 2)
    assert (i >= 0).all() and (i < 100).all() and np.isfinite(d).all()


def test_too_many_points_is_a_clear_error():
    big = np.broadcast_to(np.zeros(3), (MAX_POINTS + 1, 3))  # no memory: zero strides
    with pytest.raises(ValueError, match="32-bit"):
        as_cloud(big)


def test_merge_add_refuses_arrays_it_would_copy():
    acc = np.zeros((4, 6), np.float64)
    bw = np.full(4, -1.0)
    bn = np.zeros((4, 3))
    idx = np.array([1], np.int64)
    nrm = np.array([[0, 0, 1]], np.float32)
    w = np.array([1.0])
    for bad in (acc.astype(np.float32), np.asfortranarray(np.zeros((4, 6)))[:, :],
                np.zeros((6, 4)).T):
        with pytest.raises(TypeError):
            _core.merge_add(bad, bw, bn, idx, nrm, w)
    with pytest.raises(TypeError):
        _core.merge_add(acc, bw.astype(np.float32), bn, idx, nrm, w)
    _core.merge_add(acc, bw, bn, idx, nrm, w)
    assert acc[1, 5] == 1.0 and bw[1] == 1.0


# ----------------------------------------------------------------------------- checks and threads


def test_check_int():
    assert check_int(np.int64(3), "k") == 3
    assert check_int(None, "k", allow_none=True) is None
    for bad, exc in ((True, TypeError), (2.0, TypeError), (0, ValueError), ("3", TypeError)):
        with pytest.raises(exc, match="k"):
            check_int(bad, "k")
    with pytest.raises(ValueError, match="<= 4"):
        check_int(5, "order", hi=4)


def test_workers_follow_affinity_and_torch():
    n = available_cpus()
    assert 1 <= n <= len(os.sched_getaffinity(0))
    assert resolve_workers(3) == 3
    torch = pytest.importorskip("torch")
    old = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        assert resolve_workers(-1) == 1
    finally:
        torch.set_num_threads(old)
    with pytest.raises(ValueError, match="workers"):
        resolve_workers(0)


def test_available_cpus_honours_the_affinity_mask():
    code = "import os; os.sched_setaffinity(0, {0}); from sne._validate import available_cpus; print(available_cpus())"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=_repo_root(), check=True)
    assert out.stdout.strip() == "1"


def _repo_root() -> str:
    return str(Path(sne.__file__).resolve().parent.parent)


def test_ctrl_c_stops_a_long_cpp_loop_quickly():
    """SIGINT during a long C++ PCA: the loop polls for signals between blocks, so the
    process stops within a few seconds instead of running to the end."""
    script = textwrap.dedent("""
        import signal, sys, time, numpy as np, sne
        # A background job (CI) starts children with SIGINT ignored: restore Python's handler.
        signal.signal(signal.SIGINT, signal.default_int_handler)
        pts = np.random.default_rng(0).random((1_500_000, 3))
        t = time.perf_counter()
        print("start", flush=True)
        try:
            for _ in range(20):
                sne.estimate_normals(pts, method="jet", k=64, order=3, threads=1)
        except KeyboardInterrupt:
            print("interrupted %.2f" % (time.perf_counter() - t), flush=True)
            sys.exit(7)
        print("finished", flush=True)
    """)
    with subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True,
                          cwd=_repo_root()) as proc:
        try:
            assert proc.stdout.readline().strip() == "start"
            time.sleep(1.5)
            t0 = time.perf_counter()
            proc.send_signal(signal.SIGINT)
            rc = proc.wait(timeout=30)
            waited = time.perf_counter() - t0
        finally:
            proc.kill()
        out = proc.stdout.read()
    assert rc == 7 and "interrupted" in out, out
    assert waited < 5.0, waited


def test_frame_round_trip():
    f = Frame(np.array([1.0, 2.0, 3.0]), 0.5)
    x = np.array([[0.25, -0.5, 1.0]], np.float32)
    np.testing.assert_array_equal(f.to_internal(f.to_user(x)), x)


def test_eval_on_a_georeferenced_pcpnet_folder(tmp_path):
    """`sne eval` reads .xyz as float64 and goes through the same boundary: a PCPNet
    folder shifted to UTM scores the same as the centred one (it scored ~60 deg before)."""
    from sne import io
    from sne.evaluate import evaluate

    pts, gt = sphere(3000)
    for folder, offset in (("centred", np.zeros(3)), ("utm", UTM)):
        d = tmp_path / folder
        d.mkdir()
        io.write_xyz(d / "ball.xyz", pts + offset)
        io.write_normals(d / "ball.normals", gt)
        io.write_pidx(d / "ball.pidx", np.arange(0, 3000, 3))
        (d / "testset_no_noise.txt").write_text("ball\n")
    ref = evaluate(tmp_path / "centred", method="pca", k=24)
    out = evaluate(tmp_path / "utm", method="pca", k=24)
    r0 = ref["categories"]["testset_no_noise"]["rmse"]
    r1 = out["categories"]["testset_no_noise"]["rmse"]
    assert r0 < 2.0 and abs(r1 - r0) < 0.02, (r0, r1)


def test_column_bounds_equal_numpy_axis0():
    from sne._validate import column_bounds

    rng = np.random.default_rng(0)
    for a in (rng.normal(size=(1001, 3)).astype(np.float32), rng.normal(size=(7, 3)) * 1e300,
              rng.normal(size=(50, 5))[:, 1:3], np.array([[np.nan, 1.0, 2.0], [0.0, -1.0, 5.0]])):
        lo, hi = column_bounds(a)
        assert lo.dtype == hi.dtype == a.dtype
        np.testing.assert_array_equal(lo, a.min(axis=0))
        np.testing.assert_array_equal(hi, a.max(axis=0))
