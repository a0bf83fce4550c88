"""Saving and loading SNEtransformer checkpoints (the model itself does no I/O).

A checkpoint is a dict of plain tensors and Python values, loadable with
`torch.load(..., weights_only=True)`:
    {"format": "sne-checkpoint", "version": 1, "config": ModelConfig dict,
     "state_dict": ..., "metadata": {...}, optionally "optimizer", "scheduler", "train_state"}
"""
from __future__ import annotations

import io
import os
from pathlib import Path

import torch

from ._atomic import atomic_write
from .model import ModelConfig, SNETransformer

FORMAT = "sne-checkpoint"
DEFAULT_WEIGHTS = Path(__file__).parent / "weights" / "default.pt"


def save_checkpoint(path: str | os.PathLike, model: SNETransformer, metadata: dict | None = None, **extra) -> None:
    """Atomically write a checkpoint (model config, weights, metadata, extra state)."""
    payload = {
        "format": FORMAT,
        "version": 1,
        "config": model.config.to_dict(),
        "state_dict": model.state_dict(),
        "metadata": dict(metadata or {}),
        **extra,
    }
    buf = io.BytesIO()
    torch.save(payload, buf)
    with atomic_write(path, "wb") as fh:
        fh.write(buf.getvalue())


def read_checkpoint(path: str | os.PathLike | None = None) -> dict:
    """Load the raw checkpoint dict (weights_only, safe). `None` means the shipped default."""
    path = Path(path) if path is not None else DEFAULT_WEIGHTS
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such weights file")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise ValueError(f"{path}: not a readable sne checkpoint ({exc})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise ValueError(f"{path}: not an sne checkpoint (missing format tag {FORMAT!r})")
    return ckpt


def load_model(path: str | os.PathLike | None = None, device: str | torch.device = "cpu") -> tuple[SNETransformer, dict]:
    """Build the model from a checkpoint; returns (model in eval mode, metadata)."""
    ckpt = read_checkpoint(path)
    model = SNETransformer(ModelConfig.from_dict(ckpt["config"]))
    model.load_state_dict(ckpt["state_dict"])
    model.eval().to(device)
    return model, ckpt.get("metadata", {})


def export_model(src: str | os.PathLike, dst: str | os.PathLike, extra_metadata: dict | None = None) -> dict:
    """Write a model-only copy of a training checkpoint (no optimizer state), e.g. for shipping.

    Returns the metadata written.
    """
    ckpt = read_checkpoint(src)
    meta = {**ckpt.get("metadata", {}), **(extra_metadata or {})}
    payload = {"format": FORMAT, "version": 1, "config": ckpt["config"],
               "state_dict": {k: v.clone() for k, v in ckpt["state_dict"].items()}, "metadata": meta}
    buf = io.BytesIO()
    torch.save(payload, buf)
    with atomic_write(dst, "wb") as fh:
        fh.write(buf.getvalue())
    return meta
