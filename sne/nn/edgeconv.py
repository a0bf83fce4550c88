"""Enhanced graph convolution (EdgeConv) with its edge-feature ops in the C++ core.

For each patch point ``c`` and each of its ``k`` graph neighbours ``j``
(``graph[b, c, :]``, usually including ``c`` itself)::

    e_cj = [x_j - x_c, x_c, x_j, f_j, f_j - f_c]            # 9 + 2F channels
    f_c' = max_j LeakyReLU(W e_cj + b)

Three implementations share one parameter layout (``EdgeConv.linear``, an
``nn.Linear(9 + 2F, out)``), so a module can switch ``impl`` at any time:

``"fused"`` (default, fastest)
    Decomposes the first linear layer. With ``W = [Wa | Wb | Wc | Wd | We]``
    (column blocks of 3, 3, 3, F, F)::

        W e_cj + b = (Wa + Wc) x_j + (Wd + We) f_j          # a[j],      per point
                   + (Wb - Wa) x_c - We f_c + b             # centre[c], per point

    Both terms are ``(B, P, out)`` torch matmuls; the C++ op :func:`gather_max`
    computes ``centre[c] + max_j a[j]`` without ever forming the
    ``(B, P, k, ·)`` edge tensor, and routes the gradient to the arg-max.
    Exact only for the MLP this module has: ONE linear layer followed by a
    monotone non-decreasing activation (LeakyReLU with slope >= 0, ReLU), since
    then ``max_j act(z_j) = act(max_j z_j)``. A multi-layer MLP, a norm with
    possibly negative scale (BatchNorm) before the max, or a non-monotone
    activation (GELU, SiLU) are NOT supported by this variant: use ``"gather"``.
``"gather"``
    The C++ op :func:`edge_features` builds the full ``(B, P, k, 9 + 2F)`` edge
    tensor (backward: scatter-add into ``x`` and ``f``); any MLP can follow it.
    Here it is followed by Linear -> LeakyReLU -> max.
``"torch"``
    The literal formula in plain torch (``torch.gather``, ``cat``, ``Linear``,
    ``leaky_relu``, ``max``): the reference for tests and the benchmark baseline.

The C++ ops take float32 (training) or float64 (gradcheck) CPU tensors; a
non-contiguous tensor is copied once to a contiguous one. CUDA tensors fall
back to the same math written in torch, so GPU runs work with any ``impl``.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F_
from torch import nn

from .. import _core
from .._validate import check_workers, resolve_workers

__all__ = [
    "EdgeConv",
    "edge_features",
    "edge_features_torch",
    "gather_max",
    "gather_max_torch",
    "IMPLS",
]

IMPLS = ("fused", "gather", "torch")
_FLOATS = {torch.float32: "f32", torch.float64: "f64"}


# --------------------------------------------------------------------------
# validation


def _check_float(name: str, t, ndim: int) -> None:
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if t.dtype not in _FLOATS:
        raise TypeError(f"{name} must be float32 or float64, got {t.dtype}")
    if t.ndim != ndim:
        raise ValueError(f"{name} must have {ndim} dimensions, got shape {tuple(t.shape)}")


def _check_finite(name: str, t: torch.Tensor) -> None:
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name} contains NaN or inf")


def _check_graph(graph, B: int, P: int, check_range: bool = True) -> torch.Tensor:
    """Returns graph as int64; raises on wrong type/shape or out-of-range indices.

    ``check_range=False`` skips the range pass for the C++ kernels, which check
    every index themselves and raise the same ValueError.
    """
    if not isinstance(graph, torch.Tensor):
        raise TypeError(f"graph must be a torch.Tensor of int64 indices, got {type(graph).__name__}")
    if graph.dtype.is_floating_point or graph.dtype.is_complex or graph.dtype == torch.bool:
        raise TypeError(f"graph must hold integer indices (int64), got {graph.dtype}")
    if graph.ndim != 3 or graph.shape[0] != B or graph.shape[1] != P:
        raise ValueError(f"graph must have shape (B, P, k) = ({B}, {P}, k), got {tuple(graph.shape)}")
    if graph.shape[2] < 1:
        raise ValueError("graph must have k >= 1 neighbours per point")
    graph = graph.to(torch.int64)
    if check_range and graph.numel():
        lo, hi = int(graph.min()), int(graph.max())
        if lo < 0 or hi >= P:
            raise ValueError(
                f"graph indices must lie in [0, P) = [0, {P}), got values in [{lo}, {hi}]"
            )
    return graph


def _check_xf(x, f) -> None:
    _check_float("x", x, 3)
    _check_float("f", f, 3)
    if x.shape[2] != 3:
        raise ValueError(f"x must have shape (B, P, 3), got {tuple(x.shape)}")
    if f.shape[:2] != x.shape[:2]:
        raise ValueError(f"f must have shape (B, P, F) = ({x.shape[0]}, {x.shape[1]}, F), got {tuple(f.shape)}")
    if f.dtype != x.dtype:
        raise TypeError(f"x and f must have the same dtype, got {x.dtype} and {f.dtype}")
    if f.device != x.device:
        raise ValueError(f"x and f must be on the same device, got {x.device} and {f.device}")
    if x.shape[0] < 1 or x.shape[1] < 1:
        raise ValueError(f"x must be non-empty, got shape {tuple(x.shape)}")


def _check_edge_inputs(x, f, graph, *, torch_impl: bool = False,
                       in_features: int | None = None) -> tuple[torch.Tensor, bool]:
    """The checks shared by `edge_features` and `EdgeConv.forward`. Returns (graph as int64,
    whether the C++ core runs). The C++ kernels check the index range themselves; torch
    needs it checked here."""
    _check_xf(x, f)
    core = _uses_core(x) and not torch_impl
    if in_features is not None and f.shape[2] != in_features:
        raise ValueError(f"f must have {in_features} channels, got shape {tuple(f.shape)}")
    if not isinstance(graph, torch.Tensor) or graph.device != x.device:
        raise ValueError(f"graph must be a tensor on the same device as x ({x.device})")
    return _check_graph(graph, x.shape[0], x.shape[1], check_range=not core), core


def _np(t: torch.Tensor) -> np.ndarray:
    """Zero-copy NumPy view of a CPU tensor (copied once if not contiguous)."""
    return t.detach().contiguous().numpy()


def _uses_core(*ts: torch.Tensor) -> bool:
    return all(t.device.type == "cpu" for t in ts)


# --------------------------------------------------------------------------
# plain-torch versions (reference, and the CUDA path)


def edge_features_torch(x: torch.Tensor, f: torch.Tensor, graph: torch.Tensor) -> torch.Tensor:
    """``[x_j - x_c, x_c, x_j, f_j, f_j - f_c]`` as ``(B, P, k, 9 + 2F)``, in plain torch."""
    B, P, k = graph.shape
    Fd = f.shape[2]
    idx = graph.reshape(B, P * k, 1)
    xj = torch.gather(x, 1, idx.expand(B, P * k, 3)).reshape(B, P, k, 3)
    fj = torch.gather(f, 1, idx.expand(B, P * k, Fd)).reshape(B, P, k, Fd)
    xc = x.unsqueeze(2).expand(B, P, k, 3)
    fc = f.unsqueeze(2).expand(B, P, k, Fd)
    return torch.cat([xj - xc, xc, xj, fj, fj - fc], dim=-1)


def gather_max_torch(a: torch.Tensor, centre: torch.Tensor, graph: torch.Tensor) -> torch.Tensor:
    """``centre[b, c] + max_s a[b, graph[b, c, s]]`` as ``(B, P, C)``, in plain torch."""
    B, P, k = graph.shape
    C = a.shape[2]
    aj = torch.gather(a, 1, graph.reshape(B, P * k, 1).expand(B, P * k, C)).reshape(B, P, k, C)
    return centre + aj.max(dim=2).values


# --------------------------------------------------------------------------
# autograd wrappers of the C++ ops


class _EdgeGather(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, f, graph, workers):
        sfx = _FLOATS[x.dtype]
        g = _np(graph)
        E = getattr(_core, "edge_gather_" + sfx)(_np(x), _np(f), g, workers)
        ctx.save_for_backward(graph)
        ctx.F = f.shape[2]
        ctx.workers = workers
        return torch.from_numpy(E)

    @staticmethod
    def backward(ctx, dE):
        (graph,) = ctx.saved_tensors
        sfx = _FLOATS[dE.dtype]
        dx, df = getattr(_core, "edge_gather_backward_" + sfx)(_np(dE), _np(graph), ctx.F, ctx.workers)
        return torch.from_numpy(dx), torch.from_numpy(df), None, None


class _GatherMax(torch.autograd.Function):
    """``ac (B, P, 2C)`` = [a | centre] -> ``leaky_relu(centre + max_j a[j], slope)``."""

    @staticmethod
    def forward(ctx, ac, graph, slope, workers):
        sfx = _FLOATS[ac.dtype]
        # Without autograd (inference) the arg-max is not needed: a plain max is faster.
        with_arg = ctx.needs_input_grad[0]
        out, arg = getattr(_core, "gather_max_" + sfx)(_np(ac), _np(graph), slope, workers, with_arg)
        out = torch.from_numpy(out)
        ctx.save_for_backward(out, torch.from_numpy(arg))
        ctx.slope = slope
        ctx.workers = workers
        return out

    @staticmethod
    def backward(ctx, dout):
        out, arg = ctx.saved_tensors
        sfx = _FLOATS[dout.dtype]
        dac = getattr(_core, "gather_max_backward_" + sfx)(_np(dout), _np(out), _np(arg), ctx.slope, ctx.workers)
        return torch.from_numpy(dac), None, None, None


# --------------------------------------------------------------------------
# public functional ops


def edge_features(x: torch.Tensor, f: torch.Tensor, graph: torch.Tensor, *, workers: int = -1) -> torch.Tensor:
    """Edge tensor ``E[b, c, s] = [x_j - x_c, x_c, x_j, f_j, f_j - f_c]``, ``j = graph[b, c, s]``.

    x: ``(B, P, 3)``, f: ``(B, P, F)`` float32/float64 (same dtype), graph:
    ``(B, P, k)`` integer indices into ``[0, P)`` (converted to int64).
    Returns ``(B, P, k, 9 + 2F)``, differentiable w.r.t. x and f. On CPU it runs
    in the C++ core (GIL released, ``workers`` threads, -1 = all cores); on
    other devices it runs :func:`edge_features_torch`.
    """
    workers = resolve_workers(workers)
    graph, core = _check_edge_inputs(x, f, graph)
    _check_finite("x", x)
    _check_finite("f", f)
    if not core:
        return edge_features_torch(x, f, graph)
    return _EdgeGather.apply(x, f, graph, workers)


def gather_max(a: torch.Tensor, centre: torch.Tensor, graph: torch.Tensor, *,
               negative_slope: float | None = None, workers: int = -1) -> torch.Tensor:
    """``out[b, c] = act(centre[b, c] + max_s a[b, graph[b, c, s]])`` (channel-wise max).

    a, centre: ``(B, P, C)`` float32/float64 (same dtype); graph: ``(B, P, k)``
    integer indices into ``[0, P)``. ``act`` is LeakyReLU(negative_slope), or the
    identity for ``negative_slope=None``. Returns ``(B, P, C)``, differentiable
    w.r.t. a (the gradient goes to the arg-max neighbour per channel; among
    exactly equal values the first in graph order wins) and centre. CPU runs in
    the C++ core (a and centre are concatenated once to one ``(B, P, 2C)``
    array, the layout the kernel reads); other devices run
    :func:`gather_max_torch`.
    """
    workers = resolve_workers(workers)
    slope = _check_slope(negative_slope)
    _check_float("a", a, 3)
    _check_float("centre", centre, 3)
    if centre.shape != a.shape:
        raise ValueError(f"centre must have the shape of a {tuple(a.shape)}, got {tuple(centre.shape)}")
    if centre.dtype != a.dtype:
        raise TypeError(f"a and centre must have the same dtype, got {a.dtype} and {centre.dtype}")
    if a.shape[0] < 1 or a.shape[1] < 1:
        raise ValueError(f"a must be non-empty, got shape {tuple(a.shape)}")
    if not (a.device == centre.device == graph.device):
        raise ValueError("a, centre and graph must be on the same device")
    core = _uses_core(a)
    graph = _check_graph(graph, a.shape[0], a.shape[1], check_range=not core)
    _check_finite("a", a)
    _check_finite("centre", centre)
    if not core:
        out = gather_max_torch(a, centre, graph)
        return out if negative_slope is None else F_.leaky_relu(out, slope)
    return _GatherMax.apply(torch.cat([a, centre], dim=-1), graph, slope, workers)


def _check_slope(negative_slope) -> float:
    if negative_slope is None:
        return 1.0  # LeakyReLU with slope 1 is the identity, exactly
    slope = float(negative_slope)
    if not slope >= 0:
        raise ValueError(f"negative_slope must be >= 0 (a monotone activation), got {negative_slope}")
    return slope


# --------------------------------------------------------------------------
# module


class EdgeConv(nn.Module):
    """``f_c' = max_j LeakyReLU(W [x_j - x_c, x_c, x_j, f_j, f_j - f_c] + b)``.

    Parameters
    ----------
    in_features : F, channels of ``f``.
    out_features : output channels.
    negative_slope : LeakyReLU slope, must be >= 0 (monotone activation, which
        the ``"fused"`` variant relies on; 0 gives ReLU).
    impl : ``"fused"`` (default, fastest; C++ gather-max over a decomposed
        linear layer), ``"gather"`` (C++ edge tensor + Linear) or ``"torch"``
        (plain-torch reference). All share ``self.linear`` (``nn.Linear(9 + 2F,
        out)``, input columns ordered ``[x_j - x_c, x_c, x_j, f_j, f_j - f_c]``),
        so ``impl`` can be changed on a trained module.
    workers : threads for the C++ ops (-1 = all cores).

    ``forward(x (B, P, 3), f (B, P, F), graph (B, P, k) int64) -> (B, P, out)``.
    CUDA inputs use the same math in torch.
    """

    def __init__(self, in_features: int, out_features: int, negative_slope: float = 0.2,
                 impl: str = "fused", workers: int = -1):
        super().__init__()
        if int(in_features) < 0 or int(out_features) < 1:
            raise ValueError(f"need in_features >= 0 and out_features >= 1, got {in_features}, {out_features}")
        _check_slope(negative_slope)
        self.in_features = int(in_features)
        self.out_features = int(out_features)
        self.negative_slope = float(negative_slope)
        self.impl = impl
        self.workers = check_workers(workers)
        self.linear = nn.Linear(9 + 2 * self.in_features, self.out_features)

    @property
    def impl(self) -> str:
        return self._impl

    @impl.setter
    def impl(self, value: str) -> None:
        if value not in IMPLS:
            raise ValueError(f"impl must be one of {IMPLS}, got {value!r}")
        self._impl = value

    def extra_repr(self) -> str:
        return (f"in_features={self.in_features}, out_features={self.out_features}, "
                f"negative_slope={self.negative_slope}, impl={self.impl!r}")

    def forward(self, x: torch.Tensor, f: torch.Tensor, graph: torch.Tensor) -> torch.Tensor:
        graph, core = _check_edge_inputs(x, f, graph, torch_impl=self.impl == "torch", in_features=self.in_features)
        slope = self.negative_slope
        if self.impl == "torch":
            E = edge_features_torch(x, f, graph)
            z = F_.leaky_relu(self.linear(E), slope)
            return z.max(dim=2).values
        if self.impl == "gather":
            E = _EdgeGather.apply(x, f, graph, self.workers) if core else edge_features_torch(x, f, graph)
            B, P, k, D = E.shape
            # 2-D matmul: torch's Linear on a small 4-D float64 input takes a slow path.
            z = F_.linear(E.reshape(B * P * k, D), self.linear.weight, self.linear.bias)
            z = F_.leaky_relu(z, slope).reshape(B, P, k, self.out_features)
            return z.max(dim=2).values
        # fused: one matmul gives both per-point terms [a | centre] (B, P, 2C),
        # then act(centre + max_j a[j]) in one C++ pass.
        W, b = self.linear.weight, self.linear.bias
        Fd, C = self.in_features, self.out_features
        Wa, Wb, Wc = W[:, 0:3], W[:, 3:6], W[:, 6:9]
        Wd, We = W[:, 9:9 + Fd], W[:, 9 + Fd:]
        W2 = torch.cat([torch.cat([Wa + Wc, Wd + We], dim=1), torch.cat([Wb - Wa, -We], dim=1)], dim=0)
        b2 = torch.cat([torch.zeros_like(b), b])
        ac = F_.linear(torch.cat([x, f], dim=-1), W2, b2)
        if not core:
            return F_.leaky_relu(gather_max_torch(ac[..., :C], ac[..., C:], graph), slope)
        return _GatherMax.apply(ac, graph, slope, self.workers)
