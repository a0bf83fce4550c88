"""Exact k-nearest-neighbour search over 3-D points (``sne.KDTree``).

A thin policy layer over the compiled ``sne._core.KDTree`` (nanoflann): input
validation and dtype conversion happen here, the threaded search in C++ with
the GIL released.

Input conversion: float32 C-contiguous ``(N, 3)`` arrays are used without a
copy; anything else (float64, non-contiguous, integer, lists) is converted
once to float32 C-contiguous.
"""
from __future__ import annotations

import numbers
from typing import Tuple

import numpy as np

from . import _core

__all__ = ["KDTree", "as_points", "check_workers"]

DEFAULT_LEAF_SIZE = 16


def as_points(a, name: str, *, ndim: int = 2, allow_empty: bool = False) -> np.ndarray:
    """Validate ``a`` as finite 3-D coordinates with ``ndim`` dims, last dim 3.

    Returns a float32 C-contiguous array (no copy when it already is one).
    Raises TypeError for non-numeric input, ValueError for a wrong shape,
    emptiness or NaN/inf.
    """
    try:
        arr = np.asarray(a)
    except Exception as exc:  # pragma: no cover - exotic objects
        raise TypeError(f"{name}: expected an array of shape (..., 3), got {type(a).__name__}") from exc
    if arr.dtype == object or not (np.issubdtype(arr.dtype, np.number) or arr.dtype == bool):
        raise TypeError(f"{name}: expected a numeric array, got dtype {arr.dtype}")
    if np.issubdtype(arr.dtype, np.complexfloating) or arr.dtype == bool:
        raise TypeError(f"{name}: expected real coordinates, got dtype {arr.dtype}")
    shape_txt = {2: "(N, 3)", 3: "(B, P, 3)"}.get(ndim, f"{ndim}-d (..., 3)")
    if arr.ndim != ndim or arr.shape[-1] != 3:
        raise ValueError(f"{name}: expected shape {shape_txt}, got {arr.shape}")
    if arr.size == 0 and not allow_empty:
        raise ValueError(f"{name}: expected at least one point, got shape {arr.shape}")
    with np.errstate(over="ignore", invalid="ignore"):
        out = np.ascontiguousarray(arr, dtype=np.float32)
    if not np.isfinite(out).all():
        if np.isfinite(arr).all():
            raise ValueError(f"{name}: values overflow float32 (|x| > 3.4e38)")
        raise ValueError(f"{name}: contains NaN or inf")
    return out


def coerce_cloud(points, name: str = "points") -> np.ndarray:
    """The checks every whole-cloud entry point shares: a NumPy array or torch
    tensor of real numbers with shape `(N, 3)`, N >= 1. Returns the array as
    given (dtype and layout untouched); each caller applies its own NaN/inf and
    conversion policy."""
    if type(points).__module__.startswith("torch"):
        points = points.detach().cpu().numpy()
    arr = np.asarray(points)
    if arr.dtype == object or not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise TypeError(f"{name} must be a real numeric (N, 3) array, got dtype {arr.dtype}")
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {arr.shape}")
    if arr.shape[0] == 0:
        raise ValueError(f"{name} is empty (0 points): expected (N, 3) with N >= 1")
    return arr


def check_workers(workers) -> int:
    """``workers`` must be -1 (all cores) or a positive int."""
    if isinstance(workers, bool) or not isinstance(workers, numbers.Integral):
        raise TypeError(f"workers: expected an int (-1 = all cores, or >= 1), got {workers!r}")
    workers = int(workers)
    if workers == 0 or workers < -1:
        raise ValueError(f"workers: expected -1 (all cores) or a positive int, got {workers}")
    return workers


def check_count(value, name: str, lo: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name}: expected an int, got {value!r}")
    value = int(value)
    if value < lo:
        raise ValueError(f"{name}: expected an int >= {lo}, got {value}")
    return value


class KDTree:
    """kd-tree over ``(N, 3)`` points for exact Euclidean k-NN queries.

    Parameters
    ----------
    points : array_like, shape (N, 3)
        Finite coordinates. The tree keeps its own float32 copy, so later
        changes to ``points`` do not affect it.
    leaf_size : int, default 16
        Maximum number of points per leaf.

    Attributes
    ----------
    n : int
        Number of points N.
    data : ndarray, shape (N, 3), float32
        Read-only view of the tree's copy of the points (original order).
    """

    def __init__(self, points, leaf_size: int = DEFAULT_LEAF_SIZE):
        pts = as_points(points, "points")
        leaf_size = check_count(leaf_size, "leaf_size")
        self._tree = _core.KDTree(pts, leaf_size)

    @property
    def n(self) -> int:
        return self._tree.n

    @property
    def leaf_size(self) -> int:
        return self._tree.leaf_size

    @property
    def data(self) -> np.ndarray:
        return self._tree.data

    def __len__(self) -> int:
        return self._tree.n

    def __repr__(self) -> str:
        return f"sne.KDTree(n={self.n}, leaf_size={self.leaf_size})"

    def query(self, queries, k: int = 1, workers: int = -1) -> Tuple[np.ndarray, np.ndarray]:
        """The k nearest tree points of each query point.

        Parameters
        ----------
        queries : array_like, shape (M, 3)
            Finite query coordinates (M may be 0).
        k : int
            Number of neighbours, 1 <= k <= n.
        workers : int
            Threads: -1 = all cores, or a positive count.

        Returns
        -------
        distances : ndarray, shape (M, k), float32
            Euclidean distances, ascending along each row.
        indices : ndarray, shape (M, k), int64
            Indices into the tree's points. Equal distances are ordered by
            index. Unlike scipy, the shape is always (M, k), also for k = 1.
        """
        q = as_points(queries, "queries", allow_empty=True)
        k = check_count(k, "k")
        if k > self.n:
            raise ValueError(f"k: expected k <= number of points ({self.n}), got {k}")
        workers = check_workers(workers)
        return self._tree.query(q, k, workers)

    def query_radius(self, queries, r: float, max_nn: int, workers: int = -1):
        """Hybrid search: up to ``max_nn`` nearest points within distance ``r``.

        Returns
        -------
        distances : ndarray, shape (M, max_nn), float32
            Ascending; padded with ``inf`` past ``counts``.
        indices : ndarray, shape (M, max_nn), int64
            Padded with -1 past ``counts``.
        counts : ndarray, shape (M,), int64
            Number of valid neighbours per query, ``<= min(max_nn, n)``.
        """
        q = as_points(queries, "queries", allow_empty=True)
        max_nn = check_count(max_nn, "max_nn")
        if isinstance(r, bool) or not isinstance(r, numbers.Real):
            raise TypeError(f"r: expected a real number, got {r!r}")
        r = float(r)
        if not np.isfinite(r) or r < 0:
            raise ValueError(f"r: expected a finite radius >= 0, got {r}")
        workers = check_workers(workers)
        return self._tree.query_hybrid(q, np.float32(r), max_nn, workers)
