"""The model's CPU inference engine: a whole forward per patch in C++ (`_core.ModelEngine`).

`SNETransformer.forward` hands CPU float32 inference (eval mode, no autograd) to the
engine when `engine_for(model)` returns one: each thread runs whole patches through
every layer with all intermediates in its own cache-resident buffers, instead of op
by op over a batch (see csrc/engine.cpp for why that is faster and steadier under
load). Same parameters and math as the module; the outputs agree with the torch path
to float32 rounding (tests/test_engine.py). Without AVX2+FMA, or for sizes the
kernels do not serve, `engine_for` returns None and the op-by-op path runs.

The packed weights are cached per module (outside it) and rebuilt whenever a parameter is
replaced or changed in place (a training step, `load_state_dict`).
"""
from __future__ import annotations

import os
import weakref

import torch
from torch import nn

from .. import _core

__all__ = ["engine_for", "engine_enabled"]

# SNE_MODEL_ENGINE=0 turns the engine off (A/B timing, bisecting a numerical question).
_ENV = "SNE_MODEL_ENGINE"

# model -> (parameter key, engine); outside the module, so pickling, deepcopy and
# state_dict never see the engine, and it goes away with its model.
_CACHE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def engine_enabled() -> bool:
    """False when the environment variable SNE_MODEL_ENGINE is set to 0."""
    return os.environ.get(_ENV, "1") != "0"


def _np(t: torch.Tensor):
    return t.detach().to(torch.float32).contiguous().numpy()


def _edge_weights(conv) -> tuple:
    """The graph conv's linear decomposed into per-point terms `[a | centre]`: `(2C, 3 + F)`
    and `(2C,)`, the same decomposition as `EdgeConv`'s fused path."""
    W, b = conv.linear.weight.detach(), conv.linear.bias.detach()
    F = conv.in_features
    Wa, Wb, Wc = W[:, 0:3], W[:, 3:6], W[:, 6:9]
    Wd, We = W[:, 9:9 + F], W[:, 9 + F:]
    W2 = torch.cat([torch.cat([Wa + Wc, Wd + We], dim=1), torch.cat([Wb - Wa, -We], dim=1)], dim=0)
    return _np(W2), _np(torch.cat([torch.zeros_like(b), b]))


def _version_key(model: nn.Module) -> tuple:
    # A parameter replaced (new storage) or changed in place (version counter) changes this.
    return tuple((p.data_ptr(), p._version) for p in model.parameters())


def _build(model) -> _core.ModelEngine:
    layers = []
    for conv, norm, block in zip(model.convs, model.conv_norms, model.blocks):
        ew, eb = _edge_weights(conv)
        lin1, lin2 = block.ffn[0], block.ffn[2]
        layers.append({
            "edge_weight": ew, "edge_bias": eb, "slope": float(conv.negative_slope),
            "conv_norm_weight": _np(norm.weight), "conv_norm_bias": _np(norm.bias), "conv_norm_eps": norm.eps,
            "norm1_weight": _np(block.norm1.weight), "norm1_bias": _np(block.norm1.bias), "norm1_eps": block.norm1.eps,
            "qkv_weight": _np(block.qkv.weight), "qkv_bias": _np(block.qkv.bias),
            "proj_weight": _np(block.proj.weight), "proj_bias": _np(block.proj.bias),
            "norm2_weight": _np(block.norm2.weight), "norm2_bias": _np(block.norm2.bias), "norm2_eps": block.norm2.eps,
            "ffn1_weight": _np(lin1.weight), "ffn1_bias": _np(lin1.bias),
            "ffn2_weight": _np(lin2.weight), "ffn2_bias": _np(lin2.bias),
        })
    h1, h2 = model.head[0], model.head[2]
    head = {"head1_weight": _np(h1.weight), "head1_bias": _np(h1.bias),
            "head2_weight": _np(h2.weight), "head2_bias": _np(h2.bias)}
    cfg = model.config
    return _core.ModelEngine(cfg.dim, cfg.heads, model.blocks[0].ffn[0].out_features, layers, head)


def _layout_ok(model) -> bool:
    """The module is the plain SNETransformer layout the engine implements."""
    for block in model.blocks:
        ffn = block.ffn
        if not (len(ffn) == 3 and isinstance(ffn[1], nn.GELU) and ffn[1].approximate == "none"):
            return False
    head = model.head
    return len(head) == 3 and isinstance(head[1], nn.GELU) and head[1].approximate == "none"


def engine_for(model) -> _core.ModelEngine | None:
    """The packed engine for `model` (an `SNETransformer`), built on first use and
    rebuilt when its parameters change; None where the engine cannot serve it."""
    if not engine_enabled():
        return None
    cfg = model.config
    hidden = model.blocks[0].ffn[0].out_features
    if not _core.ModelEngine.supported(cfg.dim, cfg.heads, hidden) or not _layout_ok(model):
        return None
    key = _version_key(model)
    cached = _CACHE.get(model)
    if cached is not None and cached[0] == key:
        return cached[1]
    engine = _build(model)
    _CACHE[model] = (key, engine)
    return engine
