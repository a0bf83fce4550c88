"""Exact duplicate points, found once at the boundary of the model pipeline.

Stage: after `sne._validate.as_cloud`, before the cover. In: `(N, 3)` float32 internal
coordinates. Out: which rows to keep and how to expand results back to all N rows.
Why: a kNN patch cannot tell tied points apart, so a pile of copies fills patches
with one location and leaves copies outside every patch; each distinct location is
predicted once and its normal goes to all of its copies.
"""
from __future__ import annotations

import numpy as np

__all__ = ["dedupe"]


def dedupe(points: np.ndarray):
    """Exact duplicate rows: None when all rows are distinct, else `(keep, inverse)` with
    `keep` (U,) ascending row indices of one representative per distinct point and
    `inverse` (N,) int64 such that `points[keep][inverse] == points`.

    """
    key = points + np.float32(0.0)  # -0.0 -> +0.0: equal coordinates compare equal
    order = np.lexsort((key[:, 2], key[:, 1], key[:, 0]))
    srt = key[order]
    new = np.ones(len(srt), dtype=bool)
    new[1:] = np.any(srt[1:] != srt[:-1], axis=1)
    if new.all():
        return None
    group = np.cumsum(new) - 1  # group id per sorted row
    first = order[new]  # representative row per group (the first in sorted order)
    keep = np.sort(first)
    rank = np.empty(first.size, dtype=np.int64)
    rank[np.argsort(first)] = np.arange(first.size)
    inverse = np.empty(len(points), dtype=np.int64)
    inverse[order] = rank[group]
    return keep, inverse
