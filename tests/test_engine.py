"""The C++ inference engine (`_core.ModelEngine`, `sne.nn.engine`) against the model's plain
torch path: random models with non-trivial biases, every tile and block tail, the
shipped weights, the cache, and its errors."""
import numpy as np
import pytest
import torch

import sne.nn.model as model_mod
from sne import _core
from sne.nn import engine as engine_mod
from sne.nn.checkpoint import load_model
from sne.nn.model import ModelConfig, SNETransformer

needs_engine = pytest.mark.skipif(not _core.ModelEngine.supported(64, 4, 128),
                                  reason="the engine needs an AVX2+FMA CPU")


def _model(dim, heads, layers, ffn_ratio=2.0, seed=0):
    torch.manual_seed(seed)
    model = SNETransformer(ModelConfig(patch_size=32, k_graph=8, dim=dim, layers=layers, heads=heads,
                                       ffn_ratio=ffn_ratio)).eval()
    for p in model.parameters():  # non-trivial biases and norm affines
        if p.ndim == 1:
            torch.nn.init.normal_(p, std=0.3)
    return model


def _patches(B, P, k, seed):
    gen = torch.Generator().manual_seed(seed)
    local = torch.randn(B, P, 3, generator=gen)
    local = local / local.norm(dim=-1, keepdim=True).amax(dim=1, keepdim=True)
    graph = torch.cdist(local, local).topk(min(k, P), dim=-1, largest=False).indices
    return local, graph


def _plain(model, local, graph, monkeypatch):
    """The torch-module path (no fused ops, no engine)."""
    with monkeypatch.context() as m:
        m.setattr(model_mod, "fused_ok", lambda t, mod: False)
        with torch.inference_mode():
            return model(local, graph)


def _angles_deg(a, b):
    c = (a * b).sum(-1).abs().clamp(max=1.0)
    return torch.rad2deg(torch.acos(c))


@needs_engine
@pytest.mark.parametrize("dim,heads,layers,ffn_ratio,B,P,k", [
    (64, 4, 4, 2.0, 3, 256, 16),   # the shipped shape
    (64, 4, 2, 2.0, 2, 97, 16),    # P: neither 6- nor 16-row blocks divide it
    (32, 2, 2, 1.5, 2, 50, 8),     # hidden 48: a part-panel in the FFN
    (24, 3, 2, 2.0, 3, 17, 5),     # head dim 8
    (48, 2, 1, 2.0, 1, 7, 7),      # head dim 24, fewer rows than one tile
    (64, 2, 1, 2.0, 2, 1, 1),      # one point per patch
    (32, 2, 1, 2.0, 1, 700, 16),   # the paper's patch size
])
def test_engine_matches_the_torch_path(dim, heads, layers, ffn_ratio, B, P, k, monkeypatch):
    model = _model(dim, heads, layers, ffn_ratio, seed=dim + P)
    local, graph = _patches(B, P, k, seed=P)
    assert engine_mod.engine_for(model) is not None
    ref = _plain(model, local, graph, monkeypatch)
    with torch.inference_mode():
        out = model(local, graph)
    assert out.shape == (B, P, 3) and out.dtype == torch.float32
    np.testing.assert_allclose(out.norm(dim=-1).numpy(), 1.0, atol=1e-5)
    np.testing.assert_allclose(out.numpy(), ref.numpy(), atol=5e-5)
    local2, _ = _patches(B, P, k, seed=P)
    assert torch.equal(local, local2)  # the input is not written


@needs_engine
def test_engine_runs_the_shipped_model_like_the_torch_path(monkeypatch):
    model, _ = load_model(None)
    local, graph = _patches(4, model.config.patch_size, model.config.k_graph, seed=1)
    ref = _plain(model, local, graph, monkeypatch)
    with torch.inference_mode():
        out = model(local, graph)
    assert float(_angles_deg(out, ref).max()) < 0.05


@needs_engine
def test_engine_threads_give_the_same_result():
    model = _model(32, 2, 2)
    local, graph = _patches(9, 40, 8, seed=3)
    eng = engine_mod.engine_for(model)
    one = eng.forward(local.numpy(), graph.numpy(), 1)
    two = eng.forward(local.numpy(), graph.numpy(), 2)
    np.testing.assert_array_equal(one, two)  # one patch per thread: no cross-thread sums


@needs_engine
def test_engine_is_rebuilt_when_the_parameters_change(monkeypatch):
    model = _model(32, 2, 1)
    local, graph = _patches(2, 20, 8, seed=4)
    first = engine_mod.engine_for(model)
    assert engine_mod.engine_for(model) is first  # cached
    with torch.no_grad():
        model.head[2].bias.add_(0.5)  # in place: the version counter moves
    assert engine_mod.engine_for(model) is not first
    with torch.inference_mode():
        out = model(local, graph)
    np.testing.assert_allclose(out.numpy(), _plain(model, local, graph, monkeypatch).numpy(), atol=5e-5)
    other = _model(32, 2, 1, seed=9)
    model.load_state_dict(other.state_dict())
    with torch.inference_mode():
        out = model(local, graph)
    np.testing.assert_allclose(out.numpy(), _plain(other, local, graph, monkeypatch).numpy(), atol=5e-5)


def test_engine_is_skipped_when_turned_off_training_or_autograd(monkeypatch):
    model = _model(32, 2, 1)
    monkeypatch.setenv("SNE_MODEL_ENGINE", "0")
    assert engine_mod.engine_for(model) is None
    monkeypatch.delenv("SNE_MODEL_ENGINE")
    calls = []
    real = engine_mod.engine_for
    monkeypatch.setattr(model_mod, "engine_for", lambda m: calls.append(1) or real(m))
    local, graph = _patches(1, 10, 4, seed=5)
    model.train()
    model(local, graph).sum().backward()  # training: gradients flow through torch
    model.eval()
    model(local, graph)  # autograd enabled: torch path
    assert not calls
    with torch.no_grad():
        model(local, graph)
    assert calls


def test_engine_declines_sizes_its_kernels_do_not_serve():
    assert not _core.ModelEngine.supported(36, 3, 72)  # head dim 12
    assert not _core.ModelEngine.supported(20, 2, 40)  # dim not a multiple of 8
    model = SNETransformer(ModelConfig(patch_size=16, k_graph=4, dim=36, heads=3, layers=1)).eval()
    assert engine_mod.engine_for(model) is None


@needs_engine
def test_engine_rejects_bad_input():
    model = _model(32, 2, 1)
    eng = engine_mod.engine_for(model)
    local, graph = _patches(2, 12, 4, seed=6)
    x, g = local.numpy(), graph.numpy()
    with pytest.raises(ValueError, match=r"graph indices must lie in \[0, P\)"):
        bad = g.copy()
        bad[1, 3, 2] = 12
        eng.forward(x, bad, 1)
    with pytest.raises(ValueError, match="graph indices"):
        bad = g.copy()
        bad[0, 0, 0] = -1
        eng.forward(x, bad, 1)
    with pytest.raises(ValueError, match="local"):
        eng.forward(x[..., :2], g, 1)
    with pytest.raises(ValueError, match="graph"):
        eng.forward(x, g[:1], 1)
    with pytest.raises(ValueError, match="NaN or inf"):
        bad = x.copy()
        bad[0, 0, 0] = np.nan
        eng.forward(bad, g, 1)
    with pytest.raises(ValueError, match="workers"):
        eng.forward(x, g, 0)
    assert eng.forward(np.zeros((0, 12, 3), np.float32), np.zeros((0, 12, 4), np.int64), 1).shape == (0, 12, 3)
    layer = dict(zip(["a"], [0]))
    with pytest.raises(KeyError):
        _core.ModelEngine(32, 2, 64, [layer], {})


@needs_engine
def test_engine_takes_a_leaf_that_requires_grad_under_no_grad(monkeypatch):
    model = _model(32, 2, 1)
    local, graph = _patches(2, 20, 8, seed=7)
    with torch.no_grad():
        out = model(local.clone().requires_grad_(True), graph)
    np.testing.assert_allclose(out.numpy(), _plain(model, local, graph, monkeypatch).numpy(), atol=5e-5)
