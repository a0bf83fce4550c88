"""The merge: one normal per point from the predictions of every patch holding it.

Stage: after the model, last. In: per patch, its points' indices `(B, P)` int64,
world-frame predicted normals `(B, P, 3)`, local coordinates `(B, P, 3)` and radii
`(B,)`. Out: `(N, 3)` float32 unit normals (NaN for points no patch holds).

Normals are unoriented, so contributions are merged sign-invariantly: the weighted sum
of outer products `sum_i w_i n_i n_i^T` is accumulated and its principal eigenvector is
the merged normal, signed like the contribution with the largest weight. The weight
favours patches whose centre is near the point, `w = exp(-(d / (sigma r))^2)`, and the
outlier guard scales it by `min(1, ratio * r_min / r)^4` with `r_min` the narrowest
cover patch holding the point (see `patch_weights`). The loops are
`sne._core.merge_add` / `merge_finish`.
"""
from __future__ import annotations

import numpy as np

from . import _core

__all__ = ["Merger", "merge_normals", "patch_weights"]


def patch_weights(local: np.ndarray, indices: np.ndarray, radii: np.ndarray, merge_sigma: float,
                  r_min: np.ndarray | None, outlier_ratio: float | None) -> np.ndarray:
    """Merge weights `(B, P)` float64 of a batch of patches.

    local `(B, P, 3)` float32: `(p - c) R / r`, so `|local|` is the distance to the centre
    over the patch radius (0 for a radius-0 patch of duplicates). indices `(B, P)` int64,
    radii `(B,)`. r_min `(N,)` float64 or None (no outlier guard).
    """
    d = np.linalg.norm(local.astype(np.float64), axis=-1)
    w = np.exp(-np.square(d / float(merge_sigma)))
    if r_min is not None and outlier_ratio is not None:
        # A patch much wider than the narrowest one holding a point (one centred on a
        # stray point off the surface) is not local to it.
        rad = np.asarray(radii).astype(np.float64)[:, None]
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(rad > 0, outlier_ratio * r_min[indices] / rad, 1.0)
        w *= np.minimum(1.0, ratio) ** 4
    return w


class Merger:
    """Sign-invariant weighted merge of per-point normal contributions.

    Accumulators `(N, 6)` float64 (upper triangle of `sum w n n^T`) and the
    largest-weight contribution per point; the loops are `sne._core.merge_add` /
    `merge_finish` (sequential adds, so the result does not depend on chunking).
    """

    def __init__(self, n: int, workers: int = -1):
        self.acc = np.zeros((n, 6), dtype=np.float64)
        self.best_w = np.full(n, -1.0, dtype=np.float64)
        self.best_n = np.zeros((n, 3), dtype=np.float64)
        self.workers = workers

    def add(self, indices: np.ndarray, normals: np.ndarray, weights: np.ndarray) -> None:
        """indices `(E,)` int64, normals `(E, 3)`, weights `(E,)`; non-finite normals are skipped."""
        indices = np.ascontiguousarray(indices, dtype=np.int64).reshape(-1)
        normals = np.ascontiguousarray(normals, dtype=np.float32).reshape(-1, 3)
        weights = np.ascontiguousarray(weights, dtype=np.float64).reshape(-1)
        if not (indices.size == normals.shape[0] == weights.size):
            raise ValueError(
                f"indices, normals and weights must have matching lengths, got "
                f"{indices.size}, {normals.shape[0]}, {weights.size}"
            )
        _core.merge_add(self.acc, self.best_w, self.best_n, indices, normals, weights)

    def result(self) -> np.ndarray:
        return _core.merge_finish(self.acc, self.best_w, self.best_n, self.workers)


def merge_normals(n_points: int, indices, normals, weights) -> np.ndarray:
    """Merge unoriented normal contributions per point (the cover's merge rule).

    indices: `(E,)` int64 point indices; normals: `(E, 3)` unit normals; weights: `(E,)` > 0.
    Returns `(n_points, 3)` float32: the principal eigenvector of `sum w n n^T` per point,
    signed like that point's largest-weight contribution; NaN rows for points without one.
    Flipping the sign of any contribution gives the same result.
    """
    m = Merger(int(n_points))
    m.add(indices, normals, weights)
    return m.result()
