"""Saving and loading SNEtransformer checkpoints (the model itself does no I/O).

A checkpoint is a dict of plain tensors and Python values, loadable with
`torch.load(..., weights_only=True)`:
    {"format": "sne-checkpoint", "version": 1, "config": ModelConfig dict,
     "state_dict": ..., "metadata": {...}, optionally "optimizer", "scheduler", "train_state"}
"""
from __future__ import annotations

import io
import os
import pickle
import re
import warnings
import zipfile
from pathlib import Path

import torch

from .._atomic import atomic_write
from ..inference import DEFAULT_WEIGHTS, FORMAT
from .model import ModelConfig, SNETransformer

__all__ = ["FORMAT", "DEFAULT_WEIGHTS", "save_checkpoint", "read_checkpoint", "load_model", "export_model"]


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


def _check_container(path: Path) -> bool:
    """ValueError naming `path` when it cannot be a torch.save file at all (cheap, before
    unpickling). Returns whether it is a zip archive (torch.save's format since 1.6)."""
    try:
        size = path.stat().st_size
        with open(path, "rb") as fh:
            head = fh.read(4)
    except IsADirectoryError:
        raise ValueError(f"{path}: is a directory, expected an sne checkpoint file") from None
    except OSError as exc:
        raise OSError(f"{path}: cannot read the weights file: {exc.strerror or exc}") from None
    if size == 0:
        raise ValueError(f"{path}: empty file, not an sne checkpoint")
    if head.startswith(b"PK"):
        # torch.save writes a zip archive; a copy cut short loses the central directory at its end.
        if not zipfile.is_zipfile(path):
            raise ValueError(f"{path}: truncated or damaged sne checkpoint (incomplete zip archive, {size} bytes)")
        return True
    if not head.startswith(b"\x80"):   # torch's legacy format is a plain pickle stream
        raise ValueError(f"{path}: not an sne checkpoint (not a PyTorch file: sne checkpoints are "
                         "torch.save archives, e.g. sne/weights/default.pt)")
    return False


def read_checkpoint(path: str | os.PathLike | None = None) -> dict:
    """Load the raw checkpoint dict (weights_only, safe). `None` means the shipped default.

    Raises FileNotFoundError for a missing file and ValueError naming the file and what is
    wrong with it: not a PyTorch file, truncated or damaged, or a PyTorch file that is not
    an sne model.
    """
    path = Path(path) if path is not None else DEFAULT_WEIGHTS
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such weights file")
    is_zip = _check_container(path)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # torch's pickle-protocol notes: the errors below say it all
            ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        raise ValueError(f"{path}: not an sne checkpoint (a pickle that is not a torch.save file of tensors "
                         "and plain values; not loading it)") from None
    except (RuntimeError, EOFError, KeyError, ValueError, OSError, IndexError, TypeError) as exc:
        text = re.sub(r"^\[enforce fail at [^\]]*\]\s*\.?\s*", "", " ".join(str(exc).split()))
        first = text.split(". ")[0].strip() or type(exc).__name__
        if not is_zip:
            raise ValueError(f"{path}: not an sne checkpoint (a pickle stream, not a torch.save file: "
                             f"{first})") from None
        raise ValueError(f"{path}: truncated or damaged checkpoint ({first})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise ValueError(f"{path}: not an sne checkpoint (a PyTorch file, but not an sne model: no {FORMAT!r} "
                         f"format tag; it holds {'a dict' if isinstance(ckpt, dict) else type(ckpt).__name__})")
    if not all(isinstance(ckpt.get(key), dict) for key in ("config", "state_dict")):
        raise ValueError(f"{path}: damaged sne checkpoint (no model config or no weights)")
    return ckpt


def load_model(path: str | os.PathLike | None = None, device: str | torch.device = "cpu") -> tuple[SNETransformer, dict]:
    """Build the model from a checkpoint; returns (model in eval mode, metadata).

    ValueError naming the file when its weights do not fit its model config.
    """
    ckpt = read_checkpoint(path)
    where = Path(path) if path is not None else DEFAULT_WEIGHTS
    try:
        model = SNETransformer(ModelConfig.from_dict(ckpt["config"]))
    except (ValueError, TypeError) as exc:
        raise ValueError(f"{where}: damaged sne checkpoint (its model config is invalid: {exc})") from None
    try:
        model.load_state_dict(ckpt["state_dict"])
    except RuntimeError as exc:
        lines = [ln.strip() for ln in str(exc).splitlines()[1:] if ln.strip()] or [str(exc)]
        detail = lines[0].split(", the shape in current model")[0].split(": copying a param")[0]
        raise ValueError(f"{where}: damaged sne checkpoint (its weights do not fit its model config; "
                         f"{detail[:120]})") from None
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
