"""Exact k-nearest-neighbour search over 3-D points (``sne.KDTree``).

A thin policy layer over the compiled ``sne._core.KDTree`` (nanoflann): input
validation and dtype conversion happen here, the threaded search in C++ with
the GIL released.

Input conversion goes through the boundary (`sne._validate.as_cloud`): any real
dtype, torch tensors included, is centred in float64 and scaled by a power of two
into the tree's internal float32 frame. Queries are brought into the same frame,
and distances are returned in the caller's units, so georeferenced coordinates
(UTM, 1e6 m) keep their resolution.
"""
from __future__ import annotations

import numbers

import numpy as np

from . import _core
from ._validate import Frame, as_cloud, check_int, resolve_workers

__all__ = ["KDTree"]

DEFAULT_LEAF_SIZE = 16


class KDTree:
    """kd-tree over ``(N, 3)`` points for exact Euclidean k-NN queries.

    Parameters
    ----------
    points : array_like, shape (N, 3)
        Finite coordinates of any real dtype (NumPy, lists, torch tensors). The tree
        keeps its own float32 copy in an internal frame (see the module doc), so later
        changes to ``points`` do not affect it.
    leaf_size : int, default 16
        Maximum number of points per leaf.

    Attributes
    ----------
    n : int
        Number of points N.
    frame : sne._validate.Frame
        ``user = internal * frame.scale + frame.center``.
    data : ndarray, shape (N, 3), float64
        The tree's points in the caller's coordinates (original order), as stored
        (float32 resolution relative to the cloud's extent).
    """

    def __init__(self, points, leaf_size: int = DEFAULT_LEAF_SIZE):
        cloud = as_cloud(points, "points")
        leaf_size = check_int(leaf_size, "leaf_size")
        self.frame: Frame = cloud.frame
        self._tree = _core.KDTree(cloud.points, leaf_size)

    @classmethod
    def _from_internal(cls, internal: np.ndarray, frame: Frame, leaf_size: int = DEFAULT_LEAF_SIZE) -> KDTree:
        """A tree over points already in the internal frame `(N, 3)` float32 (no copy or checks
        beyond the core's): for the pipeline stages behind the boundary."""
        self = cls.__new__(cls)
        self.frame = frame
        self._tree = _core.KDTree(np.ascontiguousarray(internal, dtype=np.float32), leaf_size)
        return self

    @property
    def n(self) -> int:
        return self._tree.n

    @property
    def leaf_size(self) -> int:
        return self._tree.leaf_size

    @property
    def internal(self) -> np.ndarray:
        """`(N, 3)` float32 read-only view of the points in the internal frame."""
        return self._tree.data

    @property
    def data(self) -> np.ndarray:
        out = self.frame.to_user(self._tree.data)
        out.flags.writeable = False
        return out

    def __len__(self) -> int:
        return self._tree.n

    def __repr__(self) -> str:
        return f"sne.KDTree(n={self.n}, leaf_size={self.leaf_size})"

    def _queries(self, queries, name: str = "queries") -> np.ndarray:
        """`(M, 3)` query coordinates -> float32 in this tree's internal frame."""
        return as_cloud(queries, name, min_points=0, frame=self.frame).points

    def query(self, queries, k: int = 1, workers: int = -1) -> tuple[np.ndarray, np.ndarray]:
        """The k nearest tree points of each query point.

        Parameters
        ----------
        queries : array_like, shape (M, 3)
            Finite query coordinates (M may be 0), in the same coordinates as the tree.
        k : int
            Number of neighbours, 1 <= k <= n.
        workers : int
            Threads: -1 = the CPUs this process may use, or a positive count.

        Returns
        -------
        distances : ndarray, shape (M, k), float32
            Euclidean distances in the caller's units, ascending along each row.
        indices : ndarray, shape (M, k), int64
            Indices into the tree's points. Equal distances are ordered by
            index. Unlike scipy, the shape is always (M, k), also for k = 1.
        """
        q = self._queries(queries)
        k = check_int(k, "k")
        if k > self.n:
            raise ValueError(f"k: expected k <= number of points ({self.n}), got {k}")
        d, i = self._tree.query(q, k, resolve_workers(workers))
        return self._scale(d), i

    def query_radius(self, queries, r: float, max_nn: int, workers: int = -1):
        """Hybrid search: up to ``max_nn`` nearest points within distance ``r``.

        Returns
        -------
        distances : ndarray, shape (M, max_nn), float32
            Ascending, in the caller's units; padded with ``inf`` past ``counts``.
        indices : ndarray, shape (M, max_nn), int64
            Padded with -1 past ``counts``.
        counts : ndarray, shape (M,), int64
            Number of valid neighbours per query, ``<= min(max_nn, n)``.
        """
        q = self._queries(queries)
        max_nn = check_int(max_nn, "max_nn")
        if isinstance(r, (bool, np.bool_)) or not isinstance(r, numbers.Real):
            raise TypeError(f"r: expected a real number, got {r!r}")
        r = float(r)
        if not np.isfinite(r) or r < 0:
            raise ValueError(f"r: expected a finite radius >= 0, got {r}")
        d, i, c = self._tree.query_hybrid(q, np.float32(r / self.frame.scale), max_nn, resolve_workers(workers))
        return self._scale(d), i, c

    def _query_internal(self, internal: np.ndarray, k: int, workers: int = -1):
        """`query` for `(M, 3)` float32 queries already in this tree's frame; distances
        in that frame too (for pipeline stages behind the boundary)."""
        return self._tree.query(np.ascontiguousarray(internal, dtype=np.float32), k, resolve_workers(workers))

    def _scale(self, d: np.ndarray) -> np.ndarray:
        if self.frame.scale != 1.0:
            d = (d.astype(np.float64) * self.frame.scale).astype(np.float32)
        return d

