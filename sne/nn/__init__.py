"""The learned model: SNEtransformer and the parts it is built from.

`edgeconv` (the enhanced graph convolution, with the fused C++ gather-max), `attention`
(the patch self-attention, a C++ kernel for inference), `fused` (one-pass LayerNorm and
GELU for op-by-op CPU inference), `engine` (the whole forward per patch in C++, the
default for CPU inference), `model` (`ModelConfig`, `SNETransformer`, the sin loss) and
`checkpoint` (saving and loading weights with the
config inside). In: patch-local coordinates `(B, P, 3)` and in-patch graphs `(B, P, k)`;
out: per-point unoriented normals `(B, P, 3)` in the patch frame. No file or cloud I/O
beyond the checkpoint files.
"""
from .._signals import import_torch

# First, before the submodules' own `import torch`: torch's import with Ctrl-C held back.
import_torch()
