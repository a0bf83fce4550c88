"""SNEtransformer (Hu, Liang et al., CVPR 2024): the network, free of I/O.

A patch of P points, centred, scaled to unit radius and rotated into its PCA
frame, goes through L layers of

    enhanced graph convolution   e_cj = MLP([x_j - x_c, x_c, x_j, f_j, f_j - f_c]),
                                 f_c' = max_j e_cj        (static in-patch kNN graph)
    Transformer encoder layer    global self-attention over all P points

and a head predicts an unoriented unit normal for every patch point, in the
patch's local frame. Checkpoint loading lives in `sne.nn.checkpoint`.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .._validate import resolve_workers
from ..config import ModelConfig
from .attention import attention
from .edgeconv import EdgeConv
from .engine import engine_for
from .fused import bias_gelu_, fused_ok, layer_norm

__all__ = ["ModelConfig", "TransformerLayer", "SNETransformer", "sin_loss"]  # ModelConfig lives in sne.config


class TransformerLayer(nn.Module):
    """Pre-norm Transformer encoder layer on `F.scaled_dot_product_attention`."""

    def __init__(self, dim: int, heads: int, ffn_ratio: float, dropout: float):
        super().__init__()
        self.heads = heads
        self.norm1 = nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.norm2 = nn.LayerNorm(dim)
        hidden = int(round(dim * ffn_ratio))
        self.ffn = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim))
        self.dropout = dropout
        # "auto": the C++ kernel for CPU inference, SDPA whenever autograd, dropout or a GPU is involved.
        self.attention_impl = "auto"

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        if fused_ok(h, self):
            return self._forward_fused(h)
        qkv = self.qkv(self.norm1(h))  # (B, P, 3C) = (B, P, 3, heads, C/heads)
        drop = self.dropout if self.training else 0.0
        a = attention(qkv, self.heads, impl=self.attention_impl, dropout_p=drop)  # (B, P, C)
        h = h + F.dropout(self.proj(a), drop, self.training)
        return h + F.dropout(self.ffn(self.norm2(h)), drop, self.training)

    def _forward_fused(self, h: torch.Tensor) -> torch.Tensor:
        """`forward` for CPU inference: bias-free linears, their biases added by the next
        op that reads their output (`sne.nn.fused`); same math, one pass per step."""
        B, P, C = h.shape
        x = layer_norm(h, self.norm1).view(B * P, C)
        qkv = torch.mm(x, self.qkv.weight.t()).view(B, P, 3 * C)
        a = attention(qkv, self.heads, impl=self.attention_impl, bias=self.qkv.bias).view(B * P, C)
        r = torch.addmm(h.reshape(B * P, C), a, self.proj.weight.t())  # h + a Wp^T, a new tensor
        lin1, lin2 = self.ffn[0], self.ffn[2]
        # r += proj bias (the norm's input) and the FFN's output bias (kept out of it).
        x = layer_norm(r, self.norm2, bias=self.proj.bias, carry=lin2.bias)
        u = bias_gelu_(torch.mm(x, lin1.weight.t()), lin1.bias)
        return r.addmm_(u, lin2.weight.t()).view(B, P, C)


class SNETransformer(nn.Module):
    """Per-point unoriented normals for normalised patches.

    forward(local, graph):
        local: `(B, P, 3)` float, patch coordinates in the PCA frame, unit radius.
        graph: `(B, P, k)` int64, in-patch kNN indices (see `sne.patches.graph`).
        returns `(B, P, 3)` unit normals in the same local frame.
    """

    def __init__(self, config: ModelConfig):
        super().__init__()
        config.validate()
        self.config = config
        d = config.dim
        self.convs = nn.ModuleList()
        self.conv_norms = nn.ModuleList()
        self.blocks = nn.ModuleList()
        for i in range(config.layers):
            self.convs.append(EdgeConv(3 if i == 0 else d, d))
            self.conv_norms.append(nn.LayerNorm(d))
            self.blocks.append(TransformerLayer(d, config.heads, config.ffn_ratio, config.dropout))
        self.head = nn.Sequential(nn.Linear(d, d), nn.GELU(), nn.Linear(d, 3))

    def forward(self, local: torch.Tensor, graph: torch.Tensor) -> torch.Tensor:
        if local.ndim != 3 or local.shape[-1] != 3:
            raise ValueError(f"local must have shape (B, P, 3), got {tuple(local.shape)}")
        if graph.ndim != 3 or graph.shape[:2] != local.shape[:2]:
            raise ValueError(f"graph must have shape (B, P, k) matching local, got {tuple(graph.shape)}")
        fused = fused_ok(local, self)  # CPU inference: the one-pass ops of sne.nn.fused
        engine = engine_for(self) if fused else None
        if engine is not None:  # CPU inference, AVX2: whole patches in C++ (sne.nn.engine)
            out = engine.forward(local.detach().contiguous().numpy(), graph.detach().to(torch.int64).contiguous().numpy(),
                                 resolve_workers(-1))
            return torch.from_numpy(out)
        f = local
        for i, (conv, norm, block) in enumerate(zip(self.convs, self.conv_norms, self.blocks)):
            c = conv(local, f, graph)
            g = layer_norm(c, norm) if fused else norm(c)
            if i == 0:
                f = g
            else:  # f is this forward's own tensor (a block's output) in the fused path
                f = f.add_(g) if fused else f + g
            f = block(f)
        if fused:
            lin1, lin2 = self.head[0], self.head[2]
            B, P, C = f.shape
            u = bias_gelu_(torch.mm(f.reshape(B * P, C), lin1.weight.t()), lin1.bias)
            return F.normalize(torch.addmm(lin2.bias, u, lin2.weight.t()).view(B, P, 3), dim=-1, eps=1e-8)
        return F.normalize(self.head(f), dim=-1, eps=1e-8)


def sin_loss(pred: torch.Tensor, target: torch.Tensor, weights: torch.Tensor | None = None) -> torch.Tensor:
    """Unoriented sin loss `||n_hat x n||`, averaged (optionally weighted) over points.

    pred, target: `(..., 3)`; weights: broadcastable to `pred.shape[:-1]`.
    """
    target = F.normalize(target, dim=-1, eps=1e-8)
    s = torch.linalg.vector_norm(torch.cross(pred, target, dim=-1), dim=-1)
    if weights is None:
        return s.mean()
    w = weights.expand_as(s)
    return (s * w).sum() / w.sum().clamp_min(1e-12)
