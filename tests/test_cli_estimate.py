"""End-to-end `sne estimate` runs on generated files in every format."""
from __future__ import annotations

import numpy as np
import plyfile
import pytest
import torch

from sne import io as sio
from sne.cli import main
from sne.data.shapes import sample_analytic
from sne.nn.checkpoint import save_checkpoint
from sne.nn.model import ModelConfig, SNETransformer
from sne.predict import predict_normals

N = 300


@pytest.fixture(scope="module")
def pts():
    p, _ = sample_analytic("torus", N, np.random.default_rng(0))
    return np.asarray(p, dtype=np.float64)


@pytest.fixture(scope="module")
def pca_ref(pts):
    from sne.api import estimate_normals

    return estimate_normals(pts, method="pca", k=10)


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory):
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("w") / "tiny.pt"
    save_checkpoint(path, SNETransformer(ModelConfig(patch_size=48, k_graph=8, dim=16, layers=1, heads=2)))
    return path


def run(*argv):
    return main(["estimate"] + [str(a) for a in argv])


def same_lines(a, b):
    """Unoriented comparison of normals."""
    return np.abs(np.sum(np.asarray(a, np.float64) * np.asarray(b, np.float64), axis=1))


def write_ply(path, pts, text, with_normals=False):
    fields = [("x", "f4"), ("y", "f4"), ("z", "f4"), ("intensity", "f4"), ("label", "u1")]
    if with_normals:
        fields += [("nx", "f4"), ("ny", "f4"), ("nz", "f4")]
    v = np.zeros(len(pts), dtype=fields)
    v["x"], v["y"], v["z"] = pts.T
    v["intensity"] = np.arange(len(pts)) * 0.5
    v["label"] = np.arange(len(pts)) % 7
    if with_normals:
        v["nx"] = 1.0
    plyfile.PlyData([plyfile.PlyElement.describe(v, "vertex")], text=text).write(str(path))


def no_temp_files(folder):
    return not [p for p in folder.iterdir() if p.name.endswith(".tmp")]


# ----------------------------------------------------------------------------- formats


@pytest.mark.parametrize("src", ["xyz", "npy", "pcd", "ply-ascii", "ply-binary"])
def test_every_input_format_pca(tmp_path, pts, pca_ref, src, capsys):
    if src.startswith("ply"):
        inp = tmp_path / "in.ply"
        write_ply(inp, pts, text=src == "ply-ascii")
    else:
        inp = tmp_path / f"in.{src}"
        sio.write_cloud(inp, pts)
    out = tmp_path / "out.xyz"
    assert run(inp, "-o", out, "--method", "pca", "--k", 10) == 0
    err = capsys.readouterr().err
    assert f"{N} points" in err and "points/s" in err
    table = np.loadtxt(out)
    # x y z first and nx ny nz last; a PLY's own properties (intensity, label) in between.
    assert table.shape == (N, 8 if src.startswith("ply") else 6)
    np.testing.assert_allclose(table[:, :3], pts, atol=1e-5)
    assert np.all(same_lines(table[:, -3:], pca_ref) > 1 - 1e-4)


def test_ply_keeps_properties_and_overwrites_normals(tmp_path, pts, pca_ref):
    for text in (True, False):
        inp = tmp_path / f"in{text}.ply"
        write_ply(inp, pts, text=text, with_normals=True)
        out = tmp_path / f"out{text}.ply"
        assert run(inp, "-o", out, "--method", "pca", "--k", 10, "-q") == 0
        v = plyfile.PlyData.read(str(out))["vertex"].data
        names = v.dtype.names
        assert {"x", "y", "z", "intensity", "label", "nx", "ny", "nz"} <= set(names)
        assert names.count("nx") == 1
        np.testing.assert_array_equal(v["label"], np.arange(N) % 7)
        np.testing.assert_allclose(v["intensity"], np.arange(N) * 0.5)
        n = np.stack([v["nx"], v["ny"], v["nz"]], axis=1)
        assert np.all(same_lines(n, pca_ref) > 1 - 1e-4)


@pytest.mark.parametrize("ext", ["normals", "npy", "pcd", "ply"])
def test_output_formats(tmp_path, pts, pca_ref, ext):
    inp = tmp_path / "in.xyz"
    sio.write_cloud(inp, pts)
    out = tmp_path / f"out.{ext}"
    assert run(inp, "-o", out, "--method", "pca", "--k", 10, "--quiet") == 0
    if ext == "normals":
        n = np.loadtxt(out)
        assert n.shape == (N, 3)
    elif ext == "npy":
        a = np.load(out)
        assert a.shape == (N, 6)
        n = a[:, 3:]
    else:
        c = sio.read_cloud(out)
        np.testing.assert_allclose(c.points, pts, atol=1e-5)
        n = c.normals
    assert np.all(same_lines(n, pca_ref) > 1 - 1e-4)


@pytest.mark.parametrize("mode", ["cover", "per-point"])
def test_sne_with_checkpoint(tmp_path, pts, tiny_ckpt, mode, capsys):
    pts = pts[:120] if mode == "per-point" else pts  # one patch per point: keep it small
    inp = tmp_path / "in.ply"
    write_ply(inp, pts, text=False)
    out = tmp_path / "out.ply"
    assert run(inp, "-o", out, "--weights", tiny_ckpt, "--mode", mode, "--threads", 1, "--batch-size", 7) == 0
    err = capsys.readouterr().err
    assert f"{mode} mode" in err
    c = sio.read_cloud(out)
    ref = predict_normals(pts, weights=tiny_ckpt, mode=mode, threads=1, batch_size=64)
    np.testing.assert_allclose(c.normals, ref, atol=1e-5)
    assert "intensity" in c.properties


def test_quiet_is_silent(tmp_path, pts, tiny_ckpt, capsys):
    inp = tmp_path / "in.npy"
    np.save(inp, pts)
    assert run(inp, "-o", tmp_path / "o.xyz", "--weights", tiny_ckpt, "-q") == 0
    cap = capsys.readouterr()
    assert cap.err == "" and cap.out == ""


# ----------------------------------------------------------------------------- paths


def test_input_never_overwritten_without_force(tmp_path, pts, capsys):
    inp = tmp_path / "in.xyz"
    sio.write_cloud(inp, pts)
    before = inp.read_bytes()
    for target in (inp, tmp_path / "." / "in.xyz"):
        assert run(inp, "-o", target, "--method", "pca", "--k", 10) == 2
        assert "--force" in capsys.readouterr().err
        assert inp.read_bytes() == before
    assert run(inp, "-o", inp, "--method", "pca", "--k", 10, "--force", "-q") == 0
    assert np.loadtxt(inp).shape == (N, 6)
    assert no_temp_files(tmp_path)


def test_symlink_to_input_counts_as_input(tmp_path, pts):
    inp = tmp_path / "in.xyz"
    sio.write_cloud(inp, pts)
    link = tmp_path / "link.xyz"
    link.symlink_to(inp)
    assert run(inp, "-o", link, "--method", "pca", "--k", 10) == 2


@pytest.mark.parametrize(
    "case,needle",
    [
        ("missing", "no such file"),
        ("empty", "empty"),
        ("nan", "NaN"),
        ("dir-out", "directory"),
        ("no-folder", "does not exist"),
        ("bad-in-ext", "extension"),
        ("bad-out-ext", "extension"),
        ("input-dir", "directory"),
        ("garbage", "line"),
    ],
)
def test_bad_inputs_clear_error_no_output(tmp_path, pts, case, needle, capsys):
    inp = tmp_path / "in.xyz"
    sio.write_cloud(inp, pts)
    out = tmp_path / "out.xyz"
    if case == "missing":
        inp = tmp_path / "nope.xyz"
    elif case == "empty":
        inp.write_bytes(b"")
    elif case == "nan":
        lines = inp.read_text().splitlines()
        lines[5] = "nan 0 0"
        inp.write_text("\n".join(lines) + "\n")
    elif case == "dir-out":
        out = tmp_path / "sub"
        out.mkdir()
    elif case == "no-folder":
        out = tmp_path / "missing" / "out.xyz"
    elif case == "bad-in-ext":
        inp = inp.rename(tmp_path / "in.txt")
    elif case == "bad-out-ext":
        out = tmp_path / "out.obj"
    elif case == "input-dir":
        inp = tmp_path / "adir"
        inp.mkdir()
    elif case == "garbage":
        inp.write_text("1 2 3\n4 five 6\n")
    rc = run(inp, "-o", out, "--method", "pca", "--k", 10)
    err = capsys.readouterr().err
    assert rc == 2
    assert err.startswith("sne estimate: error:") and needle in err
    assert not (out.exists() and out.is_file())
    assert no_temp_files(tmp_path)


@pytest.mark.parametrize(
    "extra,needle",
    [
        (["--k", "10"], "--k applies"),
        (["--method", "pca", "--weights", "x.pt"], "--weights applies"),
        (["--method", "pca", "--k", "0"], "--k"),
        (["--batch-size", "0"], "--batch-size"),
        (["--threads", "0"], "--threads"),
        (["--cover-fraction", "0"], "argument --cover-fraction: must be in [0.05, 1]"),
        (["--cover-fraction", "0.0001"], "argument --cover-fraction: must be in [0.05, 1]"),
        (["--cover-fraction", "1.5"], "argument --cover-fraction: must be in [0.05, 1]"),
        (["--cover-fraction", "abc"], "argument --cover-fraction: expected a number"),
        (["--method", "pca", "--cover-fraction", "0.5"], "--cover-fraction applies"),
        (["--mode", "per-point", "--cover-fraction", "0.5"], "--cover-fraction applies"),
        (["--method", "jet", "--cover-passes", "1"], "--cover-passes applies"),
        (["--mode", "per-point", "--cover-passes", "2"], "--cover-passes applies"),
        (["--cover-passes", "3"], "argument --cover-passes: invalid choice"),
        (["--weights", "/nonexistent/w.pt"], "no such"),
    ],
)
def test_bad_options(tmp_path, pts, extra, needle, capsys):
    inp = tmp_path / "in.xyz"
    sio.write_cloud(inp, pts)
    out = tmp_path / "out.xyz"
    try:
        rc = run(inp, "-o", out, *extra)
    except SystemExit as exc:  # rejected by argparse itself, with its usage line
        rc = exc.code
    assert rc == 2
    assert needle in capsys.readouterr().err
    assert not out.exists()


def test_cover_fraction_floor_is_the_librarys():
    from sne.commands.estimate import _cover_fraction
    from sne.predict import MIN_COVER_FRACTION

    assert _cover_fraction(str(MIN_COVER_FRACTION)) == MIN_COVER_FRACTION
    with pytest.raises(Exception, match="must be in"):
        _cover_fraction(str(MIN_COVER_FRACTION * 0.99))


@pytest.mark.skipif(torch.cuda.is_available(), reason="CUDA present")
def test_cuda_unavailable(tmp_path, pts, tiny_ckpt, capsys):
    inp = tmp_path / "in.xyz"
    sio.write_cloud(inp, pts)
    assert run(inp, "-o", tmp_path / "o.xyz", "--weights", tiny_ckpt, "--device", "cuda") == 2
    assert "CUDA is not available" in capsys.readouterr().err


def _write_with_invalid(path, bad):
    ext = path.suffix
    if ext == ".xyz":
        np.savetxt(path, bad)
    elif ext == ".npy":
        np.save(path, bad)
    else:  # binary PLY through plyfile, which does not validate values
        from plyfile import PlyData, PlyElement

        v = np.empty(len(bad), dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
        v["x"], v["y"], v["z"] = bad[:, 0], bad[:, 1], bad[:, 2]
        PlyData([PlyElement.describe(v, "vertex")]).write(str(path))


@pytest.mark.parametrize("ext", ["xyz", "npy", "ply"])
@pytest.mark.parametrize("out_ext", ["xyz", "normals", "npy", "ply", "pcd"])
def test_drop_invalid_keeps_rows_one_to_one(tmp_path, pts, ext, out_ext, capsys):
    inp = tmp_path / f"in.{ext}"
    bad = pts.copy()
    bad[[3, 30]] = np.nan
    bad[40, 1] = np.inf
    _write_with_invalid(inp, bad)
    out = tmp_path / f"out.{out_ext}"
    assert run(inp, "-o", out, "--method", "pca", "--k", 10) == 2
    assert "--drop-invalid" in capsys.readouterr().err and not out.exists()
    assert run(inp, "-o", out, "--method", "pca", "--k", 10, "--drop-invalid") == 0
    assert "3 invalid point(s) left out" in capsys.readouterr().err
    keep = np.isfinite(bad).all(axis=1)
    if out_ext == "normals":
        normals = np.loadtxt(out)
    elif out_ext == "xyz":
        table = np.loadtxt(out)
        assert table.shape == (N, 6)
        xyz, normals = table[:, :3], table[:, 3:]
    elif out_ext == "npy":
        table = np.load(out)
        assert table.shape == (N, 6)
        xyz, normals = table[:, :3], table[:, 3:]
    else:
        back = sio.read_cloud(out, allow_invalid=True)
        xyz = back.points
        normals = back.normals if back.normals is not None else np.stack(
            [back.properties[f] for f in ("nx", "ny", "nz")], axis=1)
    # One output row per input row, in order: the dropped ones with NaN normals.
    assert normals.shape == (N, 3)
    assert np.isnan(normals[~keep]).all()
    if out_ext != "normals":
        np.testing.assert_allclose(xyz[keep], pts[keep], atol=1e-5)
        assert not np.isfinite(xyz[~keep]).all(axis=1).any()
    from sne.api import estimate_normals

    ref = estimate_normals(pts[keep], method="pca", k=10)
    assert np.all(same_lines(normals[keep], ref) > 1 - 1e-4)


def test_drop_invalid_to_las_refused_before_work(tmp_path, pts, capsys):
    pytest.importorskip("laspy")
    inp = tmp_path / "in.npy"
    bad = pts.copy()
    bad[7] = np.nan
    np.save(inp, bad)
    out = tmp_path / "out.las"
    assert run(inp, "-o", out, "--method", "pca", "--k", 10, "--drop-invalid") == 2
    err = capsys.readouterr().err
    assert "LAS cannot store" in err and str(out) in err
    assert not out.exists() and no_temp_files(tmp_path)


# ----------------------------------------------------------------------------- help


def test_help_texts(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    top = capsys.readouterr().out
    assert "estimate" in top
    with pytest.raises(SystemExit) as e:
        main(["estimate", "--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    for flag in ("--method", "--k", "--batch-size", "--threads", "--device", "--weights", "--mode", "--cover-fraction",
                 "--cover-passes", "--drop-invalid", "--quiet", "--force", ".normals", "examples"):
        assert flag in text
    flat = " ".join(text.split())
    # The rules a user needs: .xyz columns, one output row per input row, NaN for dropped points.
    assert "columns 0-2 are x y z" in flat and "kept verbatim" in flat and "nx ny nz are appended" in flat
    assert "NaN normals" in flat and "one to one" in flat
    from sne.predict import MIN_COVER_FRACTION

    assert f"[{MIN_COVER_FRACTION}, 1]" in flat


# ----------------------------------------------------------------------------- input normals and columns


def test_stale_sibling_normals_are_ignored(tmp_path, pts, pca_ref):
    """`cloud.normals` left over from another cloud must not block (or feed) `sne estimate cloud.xyz`."""
    inp = tmp_path / "cloud.xyz"
    sio.write_cloud(inp, pts)
    np.savetxt(tmp_path / "cloud.normals", np.tile([0.0, 0.0, 1.0], (2 * N, 1)))
    out = tmp_path / "out.normals"
    assert run(inp, "-o", out, "--method", "pca", "--k", 10) == 0
    normals = np.loadtxt(out)
    assert normals.shape == (N, 3)
    assert np.all(same_lines(normals, pca_ref) > 1 - 1e-4)


def test_nan_normal_properties_in_the_input_are_not_checked(tmp_path, pts, pca_ref):
    """Only coordinates must be finite: NaN in a PLY's nx ny nz is replaced, not an error."""
    inp = tmp_path / "in.ply"
    v = np.zeros(N, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("nx", "f4"), ("ny", "f4"), ("nz", "f4")])
    v["x"], v["y"], v["z"] = pts.T
    v["nx"][::3] = np.nan
    plyfile.PlyData([plyfile.PlyElement.describe(v, "vertex")]).write(str(inp))
    out = tmp_path / "out.ply"
    assert run(inp, "-o", out, "--method", "pca", "--k", 10) == 0
    back = plyfile.PlyData.read(str(out))["vertex"]
    normals = np.stack([back["nx"], back["ny"], back["nz"]], axis=1)
    assert np.isfinite(normals).all()
    assert np.all(same_lines(normals, pca_ref) > 1 - 1e-4)


def test_xyz_extra_columns_kept_verbatim_normals_appended(tmp_path, pts, pca_ref):
    """A 6-column .xyz is x y z r g b, not x y z nx ny nz: the colours stay and normals follow."""
    inp = tmp_path / "rgb.xyz"
    rgb = (np.arange(N * 3).reshape(N, 3) * 37) % 256
    lines = [f"{x:.6f} {y:.6f} {z:.6f} {r} {g} {b}" for (x, y, z), (r, g, b) in zip(pts, rgb)]
    inp.write_text("\n".join(lines) + "\n")
    out = tmp_path / "out.xyz"
    assert run(inp, "-o", out, "--method", "pca", "--k", 10) == 0
    rows = [ln.split() for ln in out.read_text().splitlines()]
    assert len(rows) == N and all(len(r) == 9 for r in rows)
    assert [r[3:6] for r in rows] == [ln.split()[3:6] for ln in lines]     # the user's columns, as written
    table = np.array(rows, dtype=np.float64)
    np.testing.assert_allclose(table[:, :3], pts, atol=1e-5)
    assert np.all(same_lines(table[:, 6:], pca_ref) > 1 - 1e-4)


def test_cover_passes_reach_the_predictor(tmp_path, pts, tiny_ckpt):
    from sne.api import estimate_normals

    inp = tmp_path / "in.xyz"
    sio.write_cloud(inp, pts)
    for passes in (1, 2):
        out = tmp_path / f"out{passes}.npy"
        assert run(inp, "-o", out, "--weights", tiny_ckpt, "--cover-passes", passes, "--quiet", "--threads", 1) == 0
        want = estimate_normals(pts, method="sne", weights=str(tiny_ckpt), cover_passes=passes, threads=1)
        got = np.load(out)[:, 3:6]
        assert np.all(same_lines(got, want) > 1 - 1e-5)
