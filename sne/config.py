"""The model's configuration (`ModelConfig`, saved inside every checkpoint) and the helpers
shared by the configuration dataclasses (ModelConfig, TrainConfig). Free of torch: the
torch-free CPU inference (`sne.inference`) reads it too."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass


def dataclass_from_dict(cls, d: dict, what: str):
    """Build dataclass `cls` from `d`, rejecting unknown keys with a message naming `what`."""
    unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
    if unknown:
        raise ValueError(f"unknown {what} fields: {sorted(unknown)}")
    return cls(**d)


@dataclass
class ModelConfig:
    """Architecture hyper-parameters; saved inside every checkpoint."""

    patch_size: int = 700  # points per patch (P)
    k_graph: int = 16  # neighbours per point in the in-patch graph (self included)
    dim: int = 64  # feature width
    layers: int = 4  # number of (graph conv + transformer) layers (L)
    heads: int = 4  # attention heads
    ffn_ratio: float = 2.0  # transformer feed-forward width / dim
    dropout: float = 0.0

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> ModelConfig:
        return dataclass_from_dict(cls, d, "ModelConfig")

    def validate(self) -> None:
        if self.patch_size < 2:
            raise ValueError(f"patch_size must be >= 2, got {self.patch_size}")
        if not 1 <= self.k_graph <= self.patch_size:
            raise ValueError(f"k_graph must be in [1, patch_size], got {self.k_graph}")
        if self.dim % self.heads:
            raise ValueError(f"dim ({self.dim}) must be divisible by heads ({self.heads})")
        if self.layers < 1:
            raise ValueError(f"layers must be >= 1, got {self.layers}")
