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

import weakref

import torch
from torch import nn

from .. import _core
from ..inference import build_engine, engine_enabled

__all__ = ["engine_for", "engine_enabled"]

# model -> (parameter key, engine); outside the module, so pickling, deepcopy and
# state_dict never see the engine, and it goes away with its model.
_CACHE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _version_key(model: nn.Module) -> tuple:
    # A parameter replaced (new storage) or changed in place (version counter) changes this.
    return tuple((p.data_ptr(), p._version) for p in model.parameters())


def _build(model) -> _core.ModelEngine:
    # The same mapping as the torch-free path (sne.inference), with this module's own slopes and eps.
    state = {k: v.detach().to(torch.float32).contiguous().numpy() for k, v in model.state_dict().items()}
    eps = {name: m.eps for name, m in model.named_modules() if isinstance(m, nn.LayerNorm)}
    return build_engine(model.config, state, slopes=[c.negative_slope for c in model.convs], norm_eps=eps)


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
