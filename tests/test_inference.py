"""The torch-free CPU inference (`sne.inference`): the NumPy checkpoint reader against
torch.load, the engine it builds against the torch module, the fall-back to the torch path
for anything unusual, and that `sne.estimate_normals` then never imports torch."""
import io
import os
import pickle
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

import sne
from sne import _core, inference
from sne.nn.checkpoint import load_model, read_checkpoint, save_checkpoint
from sne.nn.model import ModelConfig, SNETransformer
from sne.predict import predict_normals

SNE_HOME = str(Path(sne.__file__).resolve().parents[1])  # the sne under test: a checkout or an install
needs_engine = pytest.mark.skipif(not _core.ModelEngine.supported(64, 4, 128),
                                  reason="the engine needs an AVX2+FMA CPU")


def _random_checkpoint(path, seed=0, **cfg):
    torch.manual_seed(seed)
    cfg = {"patch_size": 48, "k_graph": 8, "dim": 32, "layers": 2, "heads": 2, **cfg}
    model = SNETransformer(ModelConfig(**cfg)).eval()
    for p in model.parameters():
        if p.ndim == 1:
            torch.nn.init.normal_(p, std=0.3)
    save_checkpoint(path, model, metadata={"note": "test", "epochs": 3})
    return model


def _cloud(n=2000, seed=0):
    rng = np.random.default_rng(seed)
    u, v = rng.uniform(0, 2 * np.pi, (2, n))
    return np.stack([(1 + 0.4 * np.cos(v)) * np.cos(u), (1 + 0.4 * np.cos(v)) * np.sin(u), 0.4 * np.sin(v)], 1)


def test_reader_matches_torch_load_on_the_shipped_weights():
    ours = inference.read_checkpoint_arrays(inference.DEFAULT_WEIGHTS)
    ref = read_checkpoint(None)
    assert ours["format"] == ref["format"] == inference.FORMAT
    assert ours["config"] == ref["config"] and ours["metadata"] == ref["metadata"]
    assert list(ours["state_dict"]) == list(ref["state_dict"])
    for name, t in ref["state_dict"].items():
        a = ours["state_dict"][name]
        assert a.dtype == np.float32 and a.shape == tuple(t.shape), name
        np.testing.assert_array_equal(a, t.numpy(), err_msg=name)


def test_reader_rebuilds_views_and_dtypes(tmp_path):
    base = torch.arange(24, dtype=torch.float64).reshape(4, 6)
    payload = {"t": base.t(), "row": base[2], "i": torch.arange(5), "f": torch.ones(3, dtype=torch.float16)}
    path = tmp_path / "views.pt"
    torch.save(payload, path)
    got = inference.read_checkpoint_arrays(path)
    for k, t in payload.items():
        np.testing.assert_array_equal(got[k], t.numpy())
        assert got[k].dtype == t.numpy().dtype


class _Boom:
    def __reduce__(self):
        return (os.system, ("echo pwned > /dev/null",))


def test_reader_resolves_no_other_class(tmp_path):
    path = tmp_path / "evil.pt"
    torch.save({"format": inference.FORMAT, "x": _Boom()}, path)
    with pytest.raises(inference._Unsupported, match="system"):
        inference.read_checkpoint_arrays(path)
    assert inference.load_engine_model(path) is None


@needs_engine
def test_engine_model_matches_the_torch_module(tmp_path):
    path = tmp_path / "w.pt"
    model = _random_checkpoint(path)
    em = inference.load_engine_model(path)
    assert isinstance(em, inference.EngineModel) and em.config == model.config
    assert em.metadata == {"note": "test", "epochs": 3}
    gen = torch.Generator().manual_seed(1)
    local = torch.randn(3, 48, 3, generator=gen)
    graph = torch.cdist(local, local).topk(8, dim=-1, largest=False).indices
    with torch.inference_mode():
        ref = model(local, graph).numpy()  # the torch module, on its own engine
    out = em(local.numpy(), graph.numpy(), 1)
    np.testing.assert_array_equal(out, ref)  # same weights, same kernels


@needs_engine
def test_predict_from_a_weights_file_is_the_torch_module_s_result(tmp_path):
    path = tmp_path / "w.pt"
    _random_checkpoint(path, seed=3)
    pts = _cloud()
    fast = predict_normals(pts, weights=path)
    model, _ = load_model(path)
    np.testing.assert_array_equal(fast, predict_normals(pts, model=model))
    np.testing.assert_array_equal(predict_normals(pts, weights=path, parallel="intra-op"), fast)
    q = np.arange(0, len(pts), 37)
    for kw in (dict(mode="per-point", query_indices=q), dict(query_indices=q), dict(cover_passes=2)):
        np.testing.assert_array_equal(predict_normals(pts, weights=path, **kw), predict_normals(pts, model=model, **kw))


def _damaged_variants(tmp_path):
    good = tmp_path / "good.pt"
    _random_checkpoint(good)
    ckpt = read_checkpoint(good)
    out = {}
    extra = dict(ckpt, state_dict={**ckpt["state_dict"], "extra.weight": torch.zeros(2)})
    out["extra key"] = extra
    missing = dict(ckpt, state_dict={k: v for k, v in ckpt["state_dict"].items() if k != "head.2.bias"})
    out["missing key"] = missing
    shape = dict(ckpt, state_dict={**ckpt["state_dict"], "blocks.0.qkv.weight": torch.zeros(5, 5)})
    out["wrong shape"] = shape
    out["bad config"] = dict(ckpt, config={**ckpt["config"], "heads": 5})
    out["not sne"] = {k: v for k, v in ckpt.items() if k != "format"}
    paths = {}
    for name, payload in out.items():
        p = tmp_path / f"{name.replace(' ', '_')}.pt"
        torch.save(payload, p)
        paths[name] = p
    trunc = tmp_path / "truncated.pt"
    trunc.write_bytes(good.read_bytes()[:-200])
    paths["truncated"] = trunc
    raw = tmp_path / "raw.pt"
    buf = io.BytesIO()
    pickle.dump({"format": inference.FORMAT}, buf)
    raw.write_bytes(buf.getvalue())
    paths["plain pickle"] = raw
    return paths


def test_anything_unusual_goes_to_the_torch_path_and_its_errors(tmp_path):
    pts = _cloud(500)
    for name, path in _damaged_variants(tmp_path).items():
        assert inference.load_engine_model(path) is None, name
        with pytest.raises(ValueError, match=str(path.name)):
            predict_normals(pts, weights=path)


@needs_engine
def test_an_engine_model_refuses_a_gpu(tmp_path):
    import sne.predict as predict_mod

    path = tmp_path / "w.pt"
    _random_checkpoint(path)
    em = inference.load_engine_model(path)

    class _Cuda:
        type, index = "cuda", 0

        def __str__(self):
            return "cuda:0"

    with pytest.raises(ValueError, match="CPU engine only"):
        predict_mod._resolve_model(em, None, _Cuda())


def test_engine_off_by_environment(monkeypatch):
    monkeypatch.setenv("SNE_MODEL_ENGINE", "0")
    assert inference.load_engine_model(None) is None


def test_zip_without_a_data_pickle_is_not_read(tmp_path):
    path = tmp_path / "other.zip"
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("a/b.txt", "x")
    with pytest.raises(inference._Unsupported):
        inference.read_checkpoint_arrays(path)


@needs_engine
def test_estimate_normals_with_the_model_does_not_import_torch():
    code = ("import sys, numpy as np, sne\n"
            "p = np.random.default_rng(0).normal(size=(3000, 3))\n"
            "n = sne.estimate_normals(p / np.linalg.norm(p, axis=1, keepdims=True))\n"
            "assert np.isfinite(n).all()\n"
            "print('torch' in sys.modules)\n")
    env = {**os.environ, "PYTHONPATH": SNE_HOME}
    env.pop("SNE_MODEL_ENGINE", None)
    out = subprocess.run([sys.executable, "-P", "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"
