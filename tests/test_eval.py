"""`sne make-benchmark` + `sne eval` end to end on a tiny analytic benchmark (no /work/shared)."""
import json

import numpy as np
import pytest

from sne import cli, evaluate, io, metrics
from sne.data import sampling

N, Q = 3000, 200


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    assert cli.main(["make-benchmark", str(out), "--analytic", "--points", str(N), "--queries", str(Q),
                     "--seed", "3"]) == 0
    return out


def test_layout_is_pcpnet(bench):
    test_shapes = [nm for nm, _ in sampling.shape_catalog(None, True, 3)["test"]]
    lists = {p.name for p in bench.glob("testset_*.txt")}
    assert lists == {f"testset_{v}.txt" for v in sampling.VARIANTS} | {"testset_all.txt", "testset_scan.txt"}
    assert (bench / "testset_no_noise.txt").read_text().split() == test_shapes
    assert (bench / "testset_high_noise.txt").read_text().split() == [s + "_noise_white_1.20e-02" for s in test_shapes]
    assert (bench / "testset_vardensity_striped.txt").read_text().split() == [s + "_ddist_minmax_layers" for s in test_shapes]
    assert (bench / "testset_vardensity_gradient.txt").read_text().split() == [s + "_ddist_minmax" for s in test_shapes]
    allnames = (bench / "testset_all.txt").read_text().split()
    assert len(allnames) == 7 * len(test_shapes)  # six PCPNet variants + scan
    for stem in allnames:
        p = io.read_xyz(bench / f"{stem}.xyz")
        n = io.read_normals(bench / f"{stem}.normals")
        idx = io.read_pidx(bench / f"{stem}.pidx")
        assert p.shape == (N, 3) and n.shape == (N, 3) and idx.shape == (Q,)
        assert len(np.unique(idx)) == Q and idx.max() < N
        np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1, atol=1e-5)
        # plain "x y z" lines
        assert len((bench / f"{stem}.xyz").read_text().splitlines()[0].split()) == 3
    # noise variants share the clean cloud's normals and pidx, points moved by ~sigma
    s = test_shapes[0]
    clean = io.read_xyz(bench / f"{s}.xyz")
    noisy = io.read_xyz(bench / f"{s}_noise_white_1.20e-02.xyz")
    np.testing.assert_array_equal(io.read_pidx(bench / f"{s}.pidx"), io.read_pidx(bench / f"{s}_noise_white_1.20e-02.pidx"))
    diag = np.linalg.norm(clean.max(0) - clean.min(0))
    assert np.std(noisy - clean) == pytest.approx(0.012 * diag, rel=0.1)


def test_generation_deterministic_and_split_independent(bench, tmp_path):
    out = tmp_path / "again"
    assert cli.main(["make-benchmark", str(out), "--analytic", "--points", str(N), "--queries", str(Q),
                     "--seed", "3", "--split", "all"]) == 0
    for stem in (bench / "testset_all.txt").read_text().split():
        for ext in (".xyz", ".normals", ".pidx"):
            assert (out / f"{stem}{ext}").read_bytes() == (bench / f"{stem}{ext}").read_bytes()
    assert len((out / "testset_no_noise.txt").read_text().split()) == len(sampling.shape_catalog(None, True, 3)["train"]) \
        + len(sampling.shape_catalog(None, True, 3)["val"]) + len(sampling.shape_catalog(None, True, 3)["test"])


def test_bad_mesh_is_skipped_with_warning(tmp_path, capsys):
    trimesh = pytest.importorskip("trimesh")
    meshes = tmp_path / "meshes"
    meshes.mkdir()
    names = [f"m{i}" for i in range(5)]
    for nm in names:
        trimesh.creation.icosphere(subdivisions=1).export(meshes / f"{nm}.obj")
    bad = sampling.split_shapes(names, 0)["train"][0]
    (meshes / f"{bad}.obj").write_text("garbage\n")
    (meshes / "SOURCES.md").write_text("ignored\n")
    out = tmp_path / "out"
    assert cli.main(["make-benchmark", str(out), "--meshes", str(meshes), "--points", "500", "--queries", "50",
                     "--split", "train"]) == 0
    err = capsys.readouterr().err
    assert "warning" in err and bad in err
    listed = (out / "testset_no_noise.txt").read_text().split()
    assert bad not in listed and listed == [n for n in sampling.split_shapes(names, 0)["train"] if n != bad]


def test_make_benchmark_errors(tmp_path, capsys):
    assert cli.main(["make-benchmark", str(tmp_path / "x")]) == 2
    assert "--meshes" in capsys.readouterr().err
    assert cli.main(["make-benchmark", str(tmp_path / "x"), "--analytic", "--points", "10", "--queries", "20"]) == 2


def _eval_json(capsys, *args):
    assert cli.main(["eval", *args, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_eval_method_json_and_protocol(bench, capsys):
    res = _eval_json(capsys, "--data", str(bench), "--method", "pca", "--k", "16")
    assert res["method"] == "pca k=16"
    assert list(res["categories"]) == list(metrics.CATEGORIES) + ["testset_scan"]
    # recompute the protocol by hand for one category
    names = (bench / "testset_med_noise.txt").read_text().split()
    import sne
    rm = []
    for nm in names:
        p = io.read_xyz(bench / f"{nm}.xyz")
        gt = io.read_normals(bench / f"{nm}.normals")
        idx = io.read_pidx(bench / f"{nm}.pidx")
        pred = sne.estimate_normals(p, method="pca", k=16)
        rm.append(metrics.rmse_deg(pred[idx], gt[idx]))
    assert res["categories"]["testset_med_noise"]["rmse"] == pytest.approx(np.mean(rm), rel=1e-6)
    assert res["categories"]["testset_med_noise"]["shapes"] == len(names)
    assert res["average"] == pytest.approx(np.mean([res["categories"][c]["rmse"] for c in metrics.CATEGORIES]))
    # noise hurts PCA
    assert res["categories"]["testset_high_noise"]["rmse"] > res["categories"]["testset_no_noise"]["rmse"]


def test_pred_dir_equals_method(bench, tmp_path, capsys):
    import sne
    pred = tmp_path / "pred"
    pred.mkdir()
    for i, stem in enumerate((bench / "testset_all.txt").read_text().split()):
        n = sne.estimate_normals(io.read_xyz(bench / f"{stem}.xyz"), method="jet", k=24)
        if i % 2:  # PCPNet-style: rows only for the .pidx points
            n = n[io.read_pidx(bench / f"{stem}.pidx")]
        io.write_normals(pred / f"{stem}.normals", -n)  # sign must not matter
    a = _eval_json(capsys, "--data", str(bench), "--pred", str(pred))
    b = _eval_json(capsys, "--data", str(bench), "--method", "jet", "--k", "24")
    for c in metrics.CATEGORIES:
        assert a["categories"][c]["rmse"] == pytest.approx(b["categories"][c]["rmse"], abs=1e-3)
    assert a["average"] == pytest.approx(b["average"], abs=1e-3)


def test_pred_ground_truth_is_zero_and_missing_file_named(bench, tmp_path, capsys):
    pred = tmp_path / "gt"
    pred.mkdir()
    names = (bench / "testset_low_noise.txt").read_text().split()
    for stem in names:
        (pred / f"{stem}.normals").write_bytes((bench / f"{stem}.normals").read_bytes())
    res = evaluate.evaluate(bench, ["testset_low_noise"], pred_dir=pred)
    assert res["categories"]["testset_low_noise"]["rmse"] == pytest.approx(0.0, abs=0.05)
    (pred / f"{names[-1]}.normals").unlink()
    assert cli.main(["eval", "--data", str(bench), "--list", "testset_low_noise", "--pred", str(pred)]) == 2
    err = capsys.readouterr().err
    assert f"{names[-1]}.normals" in err and "missing" in err
    with pytest.raises(FileNotFoundError, match=names[-1]):
        evaluate.evaluate(bench, ["testset_low_noise.txt"], pred_dir=pred)


def test_list_options_and_markdown(bench, tmp_path, capsys):
    custom = tmp_path / "mine.txt"
    names = (bench / "testset_no_noise.txt").read_text().split()[:1]
    custom.write_text(names[0] + "\n\n")
    assert cli.main(["eval", "--data", str(bench), "--list", str(custom), "--list", "testset_no_noise.txt",
                     "--method", "pca", "--k", "16"]) == 0
    out = capsys.readouterr().out
    assert "| mine |" in out and "| No noise |" in out and "Average" in out
    assert cli.main(["eval", "--data", str(bench), "--list", "nope", "--method", "pca"]) == 2
    assert "nope" in capsys.readouterr().err


def test_evaluate_normals_fn_and_cache(bench):
    calls = []

    def fn(points, pidx):
        calls.append(len(points))
        out = np.zeros((len(pidx), 3), dtype=np.float32)
        out[:, 2] = 1
        return out

    lists = ["testset_no_noise", str(bench / "testset_no_noise.txt")]
    res = evaluate.evaluate_normals_fn(bench, lists, fn)
    assert len(calls) == len((bench / "testset_no_noise.txt").read_text().split())  # each shape once
    nm = (bench / "testset_no_noise.txt").read_text().split()[0]
    gt = io.read_normals(bench / f"{nm}.normals")[io.read_pidx(bench / f"{nm}.pidx")]
    expected = np.sqrt(np.mean(np.degrees(np.arccos(np.clip(np.abs(gt[:, 2]), 0, 1))) ** 2))
    assert res["per_shape"][nm] == pytest.approx(expected, rel=1e-5)
    assert res["average"] == pytest.approx(res["categories"]["testset_no_noise"]["rmse"])
    with pytest.raises(ValueError, match="rows"):
        evaluate.evaluate_normals_fn(bench, ["testset_no_noise"], lambda p, i: np.ones((7, 3)))


def test_plot_written(bench, tmp_path, capsys):
    png = tmp_path / "pgp.png"
    assert cli.main(["eval", "--data", str(bench), "--method", "pca", "--k", "16", "--plot", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5000


def test_eval_argument_errors(bench, tmp_path, capsys):
    assert cli.main(["eval", "--data", str(bench), "--method", "pca", "--k", "0"]) == 2
    assert cli.main(["eval", "--data", str(tmp_path / "none"), "--method", "pca"]) == 2
    assert cli.main(["eval", "--data", str(tmp_path), "--method", "pca"]) == 2  # no lists
    assert "testset" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["eval", "--data", str(bench)])  # neither --method nor --pred


def test_eval_sne_with_weights(bench, tmp_path, capsys):
    torch = pytest.importorskip("torch")
    import sne
    from sne.nn.checkpoint import save_checkpoint
    from sne.nn.model import ModelConfig, SNETransformer

    torch.manual_seed(0)
    model = SNETransformer(ModelConfig(patch_size=32, k_graph=8, dim=8, layers=1, heads=2))
    ckpt = tmp_path / "tiny.pt"
    save_checkpoint(ckpt, model)
    res = _eval_json(capsys, "--data", str(bench), "--list", "testset_no_noise", "--method", "sne",
                     "--weights", str(ckpt), "--workers", "1")
    assert res["method"] == "sne"
    nm = (bench / "testset_no_noise.txt").read_text().split()[0]
    p = io.read_xyz(bench / f"{nm}.xyz")
    idx = io.read_pidx(bench / f"{nm}.pidx")
    gt = io.read_normals(bench / f"{nm}.normals")[idx]
    # Default: the whole-cloud cover (what `sne estimate` writes), scored at the .pidx points.
    whole = sne.estimate_normals(p, method="sne", weights=ckpt, threads=1)[idx]
    assert res["per_shape"][nm] == pytest.approx(metrics.rmse_deg(whole, gt), rel=1e-5)
    # --queries-only covers the .pidx points only.
    res_q = _eval_json(capsys, "--data", str(bench), "--list", "testset_no_noise", "--method", "sne",
                       "--weights", str(ckpt), "--workers", "1", "--queries-only")
    pred = sne.estimate_normals(p, method="sne", weights=ckpt, query_indices=idx, threads=1)
    assert res_q["per_shape"][nm] == pytest.approx(metrics.rmse_deg(pred, gt), rel=1e-5)
    assert cli.main(["eval", "--data", str(bench), "--method", "pca", "--queries-only"]) == 2
    assert cli.main(["eval", "--data", str(bench), "--method", "sne", "--mode", "per-point", "--queries-only"]) == 2
    assert cli.main(["eval", "--data", str(bench), "--method", "sne", "--k", "8"]) == 2
    assert cli.main(["eval", "--data", str(bench), "--method", "pca", "--mode", "per-point"]) == 2
