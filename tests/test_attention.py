"""The C++ patch attention kernel against a NumPy softmax reference and torch's SDPA."""
import numpy as np
import pytest
import torch

from sne import _core
from sne.nn.attention import attention, attention_sdpa, kernel_name
from sne.nn.model import ModelConfig, SNETransformer


def reference(qkv: np.ndarray, heads: int) -> np.ndarray:
    """softmax(q k^T / sqrt(D)) v per (batch, head), in float64, straight from the definition."""
    B, P, C3 = qkv.shape
    D = C3 // (3 * heads)
    x = qkv.astype(np.float64).reshape(B, P, 3, heads, D)
    q, k, v = x[:, :, 0], x[:, :, 1], x[:, :, 2]  # (B, P, H, D)
    s = np.einsum("bihd,bjhd->bhij", q, k) / np.sqrt(D)
    s -= s.max(axis=-1, keepdims=True)
    p = np.exp(s)
    p /= p.sum(axis=-1, keepdims=True)
    out = np.einsum("bhij,bjhd->bihd", p, v)
    return out.reshape(B, P, heads * D)


def make_qkv(B, P, H, D, seed=0, scale=2.0):
    gen = torch.Generator().manual_seed(seed)
    return torch.randn(B, P, 3 * H * D, generator=gen) * scale


KERNELS = [True, False]  # portable, and the AVX2 path where this CPU has it


@pytest.mark.parametrize("portable", KERNELS)
@pytest.mark.parametrize(
    "B,P,H,D",
    [(1, 1, 1, 8), (2, 5, 2, 16), (3, 13, 4, 16), (2, 37, 3, 8), (1, 40, 2, 24), (2, 33, 1, 32),
     (1, 9, 2, 12), (4, 256, 4, 16)],
)
def test_matches_numpy_reference(B, P, H, D, portable):
    qkv = make_qkv(B, P, H, D, seed=P + D)
    with torch.inference_mode():
        out = attention(qkv, H, impl="core", portable=portable)
    assert out.shape == (B, P, H * D) and out.dtype == torch.float32
    np.testing.assert_allclose(out.numpy(), reference(qkv.numpy(), H), atol=2e-5, rtol=1e-4)


@pytest.mark.parametrize("portable", KERNELS)
def test_large_scores_stay_finite(portable):
    # Scores spanning hundreds of units: the max-shifted softmax must not overflow or NaN,
    # and exp's underflow clamp must give (near) one-hot weights.
    qkv = make_qkv(2, 64, 2, 16, seed=3, scale=30.0)
    with torch.inference_mode():
        out = attention(qkv, 2, impl="core", portable=portable).numpy()
    assert np.isfinite(out).all()
    # Scores of ~1e3 carry float32 rounding of ~1e-4 into the weights: a conditioning bound.
    np.testing.assert_allclose(out, reference(qkv.numpy(), 2), atol=1e-2, rtol=1e-3)


def test_matches_sdpa_and_non_contiguous_input():
    base = make_qkv(2, 300, 4, 16, seed=1)
    qkv = torch.cat([base, base], dim=-1)[..., ::2]  # non-contiguous view, copied once
    assert not qkv.is_contiguous()
    with torch.inference_mode():
        a = attention(qkv, 4)
        b = attention_sdpa(qkv.contiguous(), 4)
    torch.testing.assert_close(a, b, atol=2e-5, rtol=1e-4)


def test_dropout_goes_to_sdpa():
    qkv = make_qkv(2, 17, 2, 8)
    torch.manual_seed(0)
    a = attention(qkv, 2, dropout_p=0.5)
    torch.manual_seed(0)
    b = attention_sdpa(qkv, 2, dropout_p=0.5)
    torch.testing.assert_close(a, b)
    with pytest.raises(TypeError, match="no dropout"):
        attention(qkv, 2, impl="core", dropout_p=0.5)


def test_kernel_dispatch_names():
    assert kernel_name(12) == "portable"  # no AVX2 path for D % 8 != 0
    assert kernel_name(16) in ("avx2", "portable")
    assert _core.attention_kernel(16, True) == "portable"


def test_autograd_goes_to_sdpa():
    qkv = make_qkv(2, 17, 2, 8).requires_grad_(True)
    out = attention(qkv, 2)  # grad mode + requires_grad -> SDPA, differentiable
    out.sum().backward()
    assert qkv.grad is not None and torch.isfinite(qkv.grad).all()
    with pytest.raises(TypeError, match="impl='core'"):
        attention(qkv, 2, impl="core")


@pytest.mark.parametrize(
    "args,exc,match",
    [
        ((torch.zeros(2, 3, 12), 5), ValueError, "3 \\* heads"),
        ((torch.zeros(2, 12), 1), ValueError, r"\(B, P, 3C\)"),
        ((torch.zeros(2, 3, 12), 0), ValueError, "heads"),
    ],
)
def test_bad_input(args, exc, match):
    with pytest.raises(exc, match=match):
        attention(*args)
    with pytest.raises(ValueError, match="impl"):
        attention(torch.zeros(1, 2, 6), 1, impl="fast")


def test_core_rejects_bad_shape():
    with pytest.raises(ValueError, match="qkv"):
        _core.attention_f32(np.zeros((2, 3, 2, 1, 4), np.float32), 0.5)


def test_model_same_output_with_either_attention():
    torch.manual_seed(0)
    cfg = ModelConfig(patch_size=64, k_graph=8, dim=32, layers=2, heads=2)
    model = SNETransformer(cfg).eval()
    local = torch.randn(3, 64, 3)
    graph = torch.randint(0, 64, (3, 64, 8))
    with torch.inference_mode():
        a = model(local, graph)
        for blk in model.blocks:
            blk.attention_impl = "sdpa"
        b = model(local, graph)
    torch.testing.assert_close(a, b, atol=2e-5, rtol=1e-4)


@pytest.mark.parametrize("portable", KERNELS)
@pytest.mark.parametrize("B,P,H,D", [(2, 17, 2, 16), (1, 7, 3, 8), (2, 250, 4, 16), (1, 19, 1, 32)])
def test_bias_is_added_as_q_k_v_are_read(B, P, H, D, portable):
    # The fused inference path runs the qkv linear without its bias and hands it to the kernel.
    qkv = make_qkv(B, P, H, D, seed=7 + P)
    bias = torch.randn(3 * H * D, generator=torch.Generator().manual_seed(P)) * 3.0
    with torch.inference_mode():
        out = attention(qkv, H, impl="core", portable=portable, bias=bias)
        sdpa = attention(qkv, H, impl="sdpa", bias=bias)
    ref = reference((qkv + bias).numpy(), H)
    np.testing.assert_allclose(out.numpy(), ref, atol=2e-5, rtol=1e-4)
    np.testing.assert_allclose(sdpa.numpy(), ref, atol=2e-5, rtol=1e-4)


def test_bias_of_the_wrong_shape_is_rejected():
    qkv = make_qkv(1, 4, 2, 8)
    with pytest.raises(ValueError, match="bias must have shape"):
        attention(qkv, 2, bias=torch.zeros(5))
    with pytest.raises(ValueError, match="bias: expected shape"):
        _core.attention_f32(qkv.numpy().reshape(1, 4, 3, 2, 8), 0.5, 1, False, np.zeros(5, np.float32))
