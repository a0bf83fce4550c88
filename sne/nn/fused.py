"""The model's CPU inference path: LayerNorm, bias and GELU in one pass each (C++).

`TransformerLayer` and the head use these instead of the torch modules when
`fused_ok` holds (CPU, float32, no autograd, eval mode). Same parameters, same
math; the outputs agree with the torch path to float rounding (tests/test_fused.py).
What it saves is memory passes: torch's addmm first copies its bias into the
output, LayerNorm and GELU are separate passes at 1.5-3.5 ns per element at the
model's width, and each residual add is another. Here a linear runs bias-free
(`torch.mm`, or `addmm_` into the residual stream), and its bias is added by the
next op that reads its output anyway.
"""
from __future__ import annotations

import torch
from torch import nn

from .. import _core
from .._validate import resolve_workers

__all__ = ["fused_ok", "layer_norm", "bias_gelu_"]


def fused_ok(t: torch.Tensor, module: nn.Module) -> bool:
    """True when the fused inference ops may replace the torch ones for input `t`."""
    return (
        not module.training
        and t.device.type == "cpu"
        and t.dtype == torch.float32
        and not torch.is_grad_enabled()
    )


def layer_norm(x: torch.Tensor, norm: nn.LayerNorm, bias: torch.Tensor | None = None,
               carry: torch.Tensor | None = None) -> torch.Tensor:
    """`norm(x + bias)` for `x` `(..., C)`; with `bias` or `carry` `(C,)`, `x` itself becomes
    `x + bias + carry` in place (it must then be contiguous). Returns a new `(..., C)` tensor."""
    inplace = bias is not None or carry is not None
    xa = x.numpy() if inplace else x.contiguous().numpy()
    y = _core.layer_norm_f32(
        xa, norm.weight.detach().numpy(), norm.bias.detach().numpy(), norm.eps,
        None if bias is None else bias.detach().numpy(),
        None if carry is None else carry.detach().numpy(),
        resolve_workers(-1),
    )
    return torch.from_numpy(y)


def bias_gelu_(x: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """`x = gelu(x + bias)` in place (exact erf GELU) for a contiguous `(..., C)` float32 `x`."""
    _core.bias_gelu_f32(x.numpy(), None if bias is None else bias.detach().numpy(), resolve_workers(-1))
    return x
