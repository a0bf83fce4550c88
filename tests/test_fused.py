"""The one-pass inference ops (sne.nn.fused, C++ `layer_norm_f32`, `bias_gelu_f32`) against
torch's LayerNorm / GELU in float64, and the model's fused CPU path against its torch path."""
import numpy as np
import pytest
import torch

import sne.nn.model as model_mod
from sne import _core
from sne.nn.model import ModelConfig, SNETransformer

KERNELS = [True, False]  # portable, and the AVX2 path where this CPU has it (C % 8 == 0)


def _ln_ref(x, g, b, eps=1e-5):
    x = x.astype(np.float64)
    m = x.mean(-1, keepdims=True)
    v = ((x - m) ** 2).mean(-1, keepdims=True)
    return (x - m) / np.sqrt(v + eps) * g + b


def _gelu_ref(x):
    return torch.nn.functional.gelu(torch.from_numpy(np.asarray(x, np.float64))).numpy()


@pytest.mark.parametrize("portable", KERNELS)
@pytest.mark.parametrize("shape", [(1, 8), (37, 64), (3, 5, 13), (1030, 128)])
def test_layer_norm_matches_the_definition(shape, portable):
    rng = np.random.default_rng(shape[-1])
    x = (rng.normal(size=shape) * 4 + 3).astype(np.float32)
    g, b = rng.normal(size=(2, shape[-1])).astype(np.float32)
    y = _core.layer_norm_f32(x, g, b, 1e-5, None, None, 1, portable)
    assert y.shape == x.shape and y.dtype == np.float32
    np.testing.assert_allclose(y, _ln_ref(x, g, b), atol=3e-5, rtol=1e-5)


@pytest.mark.parametrize("portable", KERNELS)
@pytest.mark.parametrize("C", [16, 11])
def test_layer_norm_bias_and_carry_update_x_in_place(C, portable):
    rng = np.random.default_rng(C)
    x0 = rng.normal(size=(70, C)).astype(np.float32)
    g, b, bias, carry = rng.normal(size=(4, C)).astype(np.float32)
    x = x0.copy()
    y = _core.layer_norm_f32(x, g, b, 1e-5, bias, carry, 2, portable)
    np.testing.assert_allclose(y, _ln_ref(x0 + bias, g, b), atol=3e-5, rtol=1e-5)
    np.testing.assert_allclose(x, x0 + bias + carry, atol=1e-6)
    x = x0.copy()
    _core.layer_norm_f32(x, g, b, 1e-5, None, carry, 1, portable)
    np.testing.assert_allclose(x, x0 + carry, atol=1e-6)


@pytest.mark.parametrize("portable", KERNELS)
@pytest.mark.parametrize("C", [128, 24, 5])
def test_bias_gelu_matches_exact_gelu(C, portable):
    x0 = np.linspace(-12.0, 12.0, 40 * C, dtype=np.float32).reshape(40, C)
    bias = np.linspace(-1.0, 1.0, C, dtype=np.float32)
    x = x0.copy()
    _core.bias_gelu_f32(x, bias, 1, portable)
    # A&S 7.1.26 erf: absolute error < 1.5e-7, times |x|/2.
    np.testing.assert_allclose(x, _gelu_ref(x0.astype(np.float64) + bias), atol=1e-6, rtol=1e-6)
    x = x0.copy()
    _core.bias_gelu_f32(x, None, 2, portable)
    np.testing.assert_allclose(x, _gelu_ref(x0), atol=1e-6, rtol=1e-6)


def test_in_place_ops_reject_arrays_they_could_not_write():
    x = np.zeros((4, 8), np.float32)
    v = np.zeros(8, np.float32)
    for bad in (x.astype(np.float64), np.zeros((8, 4), np.float32).T):
        with pytest.raises(ValueError, match="writeable C-contiguous float32"):
            _core.bias_gelu_f32(bad, None)
        with pytest.raises(ValueError, match="writeable C-contiguous float32"):
            _core.layer_norm_f32(bad, np.ones(bad.shape[-1], np.float32), np.zeros(bad.shape[-1], np.float32),
                                 1e-5, np.zeros(bad.shape[-1], np.float32))
    ro = x.copy()
    ro.flags.writeable = False
    with pytest.raises(ValueError, match="writeable"):
        _core.bias_gelu_f32(ro, v)
    with pytest.raises(ValueError, match=r"bias: expected shape \(8,\)"):
        _core.bias_gelu_f32(x, np.zeros(3, np.float32))
    with pytest.raises(ValueError, match=r"gamma: expected shape \(8,\)"):
        _core.layer_norm_f32(x, np.ones(3, np.float32), v)
    with pytest.raises(ValueError, match="eps"):
        _core.layer_norm_f32(x, v, v, -1.0)


def _patches(B, P, k, seed):
    gen = torch.Generator().manual_seed(seed)
    local = torch.randn(B, P, 3, generator=gen)
    d = torch.cdist(local, local)
    graph = d.topk(k, dim=-1, largest=False).indices  # (B, P, k) int64, self first
    return local, graph


@pytest.mark.parametrize("dim,heads,P", [(64, 4, 256), (32, 2, 50), (24, 3, 17)])
def test_model_fused_path_matches_torch_path(dim, heads, P, monkeypatch):
    monkeypatch.setenv("SNE_MODEL_ENGINE", "0")  # the op-by-op path; tests/test_engine.py covers the engine
    torch.manual_seed(dim)
    model = SNETransformer(ModelConfig(patch_size=P, k_graph=8, dim=dim, layers=3, heads=heads)).eval()
    for p in model.parameters():  # non-trivial biases and norm affines
        torch.nn.init.normal_(p, std=0.3) if p.ndim == 1 else None
    local, graph = _patches(3, P, 8, seed=P)
    calls = []
    real = model_mod.fused_ok
    monkeypatch.setattr(model_mod, "fused_ok", lambda t, m: calls.append(1) or real(t, m))
    with torch.inference_mode():
        fused = model(local, graph)
    assert calls  # the fused path ran
    monkeypatch.setattr(model_mod, "fused_ok", lambda t, m: False)
    with torch.inference_mode():
        plain = model(local, graph)
    np.testing.assert_allclose(fused.numpy(), plain.numpy(), atol=2e-5)
    # The input is never written by the in-place steps.
    local2, _ = _patches(3, P, 8, seed=P)
    assert torch.equal(local, local2)


def test_fused_path_is_off_for_training_and_autograd():
    from sne.nn.fused import fused_ok

    model = SNETransformer(ModelConfig(patch_size=16, k_graph=4, dim=16, layers=1, heads=2))
    x = torch.zeros(1, 16, 3)
    assert not fused_ok(x, model.train())
    with torch.no_grad():
        assert fused_ok(x, model.eval())
        assert not fused_ok(x.double(), model)
    assert not fused_ok(x, model)  # grad mode on
