"""Multi-head self-attention over whole patches, reading the fused QKV projection.

``attention(qkv, heads)`` takes the output of the layer's ``qkv`` linear,
``(B, P, 3 * C)`` laid out as ``(B, P, 3, heads, C / heads)``, and returns
``(B, P, C)``: per head ``softmax(q k^T / sqrt(D)) v``, heads concatenated --
exactly what ``F.scaled_dot_product_attention`` plus the surrounding permutes
computes, without mask or dropout.

Inference on CPU in float32 runs the C++ kernel ``sne._core.attention_f32``
(GIL released, one thread per (batch, head) pair, ``sne._validate.resolve_workers(-1)`` (the available CPUs, at most torch's thread count)
threads; an AVX2+FMA path is picked at run time for head dims 8/16/24/32). It
reads ``qkv`` in place, so the permute/transpose copies around SDPA disappear;
on the shipped model's shapes it is about 1.2x faster than SDPA on a 2-core
Zen1 CPU (see bench/RESULTS.md). Anything that needs autograd, dropout, another dtype
or a GPU goes to ``F.scaled_dot_product_attention`` (``impl="sdpa"`` forces it).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from .. import _core
from .._validate import resolve_workers

__all__ = ["attention", "attention_sdpa", "kernel_name", "IMPLS"]

IMPLS = ("auto", "core", "sdpa")


def attention_sdpa(qkv: torch.Tensor, heads: int, dropout_p: float = 0.0) -> torch.Tensor:
    """The torch reference: `(B, P, 3C)` -> `(B, P, C)` via `F.scaled_dot_product_attention`."""
    B, P, C3 = qkv.shape
    C = C3 // 3
    q, k, v = qkv.view(B, P, 3, heads, C // heads).permute(2, 0, 3, 1, 4)
    return F.scaled_dot_product_attention(q, k, v, dropout_p=dropout_p).transpose(1, 2).reshape(B, P, C)


def _core_ok(qkv: torch.Tensor) -> bool:
    return (
        qkv.device.type == "cpu"
        and qkv.dtype == torch.float32
        and not (torch.is_grad_enabled() and qkv.requires_grad)
    )


def attention(qkv: torch.Tensor, heads: int, *, impl: str = "auto", portable: bool = False,
              dropout_p: float = 0.0, bias: torch.Tensor | None = None) -> torch.Tensor:
    """Self-attention of every patch point over all points of its patch.

    qkv: `(B, P, 3 * C)` float tensor, the fused projection laid out as
        `(B, P, 3, heads, C // heads)`; C must be divisible by `heads`.
    impl: "auto" (C++ kernel when no gradient is needed, CPU float32; SDPA otherwise),
        "core" (C++ kernel; TypeError when it cannot run), "sdpa" (always torch).
    portable: with the C++ kernel, use its plain-C++ path even on an AVX2 CPU (tests).
    dropout_p: attention dropout (training); > 0 always runs SDPA.
    bias: `(3 * C,)`, the projection's bias when `qkv` was computed without it; the C++
        kernel adds it as it reads q, k and v (SDPA adds it first).
    Returns `(B, P, C)` with qkv's dtype and device.
    """
    if impl not in IMPLS:
        raise ValueError(f"impl must be one of {', '.join(IMPLS)}, got {impl!r}")
    if not isinstance(qkv, torch.Tensor) or qkv.ndim != 3:
        raise ValueError(f"qkv must be a (B, P, 3C) tensor, got {getattr(qkv, 'shape', type(qkv))}")
    B, P, C3 = qkv.shape
    if isinstance(heads, bool) or not isinstance(heads, int) or heads < 1:
        raise ValueError(f"heads must be a positive int, got {heads!r}")
    if C3 % (3 * heads):
        raise ValueError(f"qkv's last dimension ({C3}) must be 3 * heads * head_dim with heads={heads}")
    if dropout_p and impl == "core":
        raise TypeError("impl='core' has no dropout (inference only)")
    if bias is not None and tuple(bias.shape) != (C3,):
        raise ValueError(f"bias must have shape ({C3},), got {tuple(bias.shape)}")
    use_core = impl == "core" or (impl == "auto" and _core_ok(qkv) and not dropout_p)
    if not use_core or B == 0 or P == 0:
        return attention_sdpa(qkv if bias is None else qkv + bias, heads, dropout_p)
    if not _core_ok(qkv):
        raise TypeError("impl='core' needs a CPU float32 tensor and no gradient (inference)")
    D = C3 // (3 * heads)
    arr = qkv.detach().contiguous().numpy().reshape(B, P, 3, heads, D)
    b = None if bias is None else bias.detach().to(torch.float32).contiguous().numpy()
    out = _core.attention_f32(arr, D**-0.5, resolve_workers(-1), portable, b)
    return torch.from_numpy(out).view(B, P, C3 // 3)


def kernel_name(head_dim: int) -> str:
    """Which C++ kernel serves this head dim on this CPU: "avx2" or "portable"."""
    return _core.attention_kernel(int(head_dim))
