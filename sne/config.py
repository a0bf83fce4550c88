"""Helpers shared by the configuration dataclasses (ModelConfig, TrainConfig)."""
from __future__ import annotations

import dataclasses


def dataclass_from_dict(cls, d: dict, what: str):
    """Build dataclass `cls` from `d`, rejecting unknown keys with a message naming `what`."""
    unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
    if unknown:
        raise ValueError(f"unknown {what} fields: {sorted(unknown)}")
    return cls(**d)
