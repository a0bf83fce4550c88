"""Classical normal estimators: PCA plane fit and n-jet fitting (C++ core).

`classical_normals(points, method="pca"|"jet", ...)` returns unoriented unit
normals. Both methods run in `sne._core`, threaded over the queries with the GIL
released; the kd-tree is built inside the call.

Neighbourhoods
    * ``k`` only (default ``k=30``): the k nearest points, the query point itself
      included (as in Open3D's ``KDTreeSearchParamKNN``).
    * ``radius`` only: every point within ``radius`` (query included).
    * ``k`` and ``radius``: the k nearest points that lie within ``radius``
      (Open3D's ``KDTreeSearchParamHybrid``).

PCA (Hoppe et al. 1992)
    The least-variance eigenvector of the neighbourhood covariance about its
    centroid. Covariance is accumulated in double; the 3x3 eigen-solver is cyclic
    Jacobi (accurate for near-repeated eigenvalues).

n-jet (Cazals & Pouget 2005)
    The neighbourhood is expressed in its PCA frame *centred at the query point*
    (as CGAL's jet fitting and PCPNet's jet baseline do), with coordinates divided
    by the neighbourhood radius (the largest query-neighbour distance) for
    conditioning. A height function ``z = J(x, y)`` of order ``order`` (1..4,
    default 2; ``(order+1)(order+2)/2`` coefficients) is fitted by least squares
    (Householder QR with column pivoting, double). The normal is
    ``(-J_x, -J_y, 1)`` at the query point, rotated back. Where the fit is
    degenerate -- fewer neighbours than coefficients, or a pivoted-QR condition
    estimate above 1e8 -- the PCA normal is returned and counted as a fallback.

Sign convention
    Normals are unoriented; each is flipped so that its component of largest
    magnitude is positive (the first such component on exact ties).

Degenerate neighbourhoods
    Never produce NaN. Fewer than two distinct points (all identical) give
    ``(0, 0, 1)``; collinear points give a unit vector perpendicular to the line
    (the line crossed with its least-aligned coordinate axis). Both are counted
    in ``info`` and flagged per point.
"""
from __future__ import annotations

import numbers
import operator

import numpy as np

from . import _core
from .knn import coerce_cloud

DEFAULT_K = 30
METHODS = ("pca", "jet")
STATUS = {0: "ok", 1: "jet_fallback", 2: "collinear", 3: "identical"}

__all__ = ["classical_normals", "DEFAULT_K", "METHODS", "STATUS"]


def _check_int(value, name: str) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (numbers.Integral, np.integer)):
        raise TypeError(f"{name} must be an integer, got {type(value).__name__} {value!r}")
    return operator.index(value)


def _as_points(points) -> np.ndarray:
    """`(N, 3)` float32 C-contiguous. float32 C-contiguous input is used as is;
    anything else is converted once (float64 input is first centred on its
    bounding box in float64, so large offsets keep their resolution)."""
    arr = coerce_cloud(points)
    if arr.dtype == np.float32 and arr.flags.c_contiguous:
        out = arr
    else:
        a64 = np.asarray(arr, dtype=np.float64)
        if np.isfinite(a64).all():
            a64 = a64 - 0.5 * (a64.min(axis=0) + a64.max(axis=0))
        out = np.ascontiguousarray(a64, dtype=np.float32)
        if np.isfinite(a64).all() and not np.isfinite(out).all():
            raise ValueError("points: coordinates overflow float32")
    finite = np.isfinite(out).all(axis=1)
    if not finite.all():
        bad = np.flatnonzero(~finite)
        raise ValueError(
            f"points has {bad.size} row(s) with NaN or inf, first at row {int(bad[0])}: {arr[bad[0]].tolist()}"
        )
    return out


def classical_normals(
    points,
    method: str = "pca",
    k: int | None = None,
    radius: float | None = None,
    order: int = 2,
    workers: int = -1,
    return_info: bool = False,
):
    """PCA or n-jet normals of a point cloud.

    points: `(N, 3)` array-like (NumPy, torch tensor); float32 C-contiguous
        input crosses without a copy, anything else is converted once.
    method: "pca" (plane fit) or "jet" (n-jet of order `order`).
    k: neighbours per point, the point itself included; default 30 when
        `radius` is None. With `radius`, the cap on the neighbour count
        (None: no cap). Must satisfy 3 <= k <= N.
    radius: neighbourhood radius (> 0), or None for pure kNN.
    order: jet order 1..4 (method="jet" only); needs (order+1)(order+2)/2
        neighbours, so with pure kNN `k` must be at least that.
    workers: threads; -1 = all cores.
    return_info: also return a dict of diagnostics.

    Returns `(N, 3)` float32 unit normals (unoriented; see the module docstring
    for the sign convention), or `(normals, info)` with info keys:
    ``method, k, radius, order, degenerate`` (count of collinear/identical
    neighbourhoods), ``collinear, identical, jet_fallback`` (counts),
    ``status`` `(N,)` uint8 per point (see `STATUS`), ``neighbours`` `(N,)`
    int32 neighbourhood sizes.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    pts = _as_points(points)
    n = pts.shape[0]
    if radius is not None:
        if isinstance(radius, (bool, np.bool_)) or not isinstance(radius, (numbers.Real, np.floating, np.integer)):
            raise TypeError(f"radius must be a positive number or None, got {type(radius).__name__}")
        radius = float(radius)
        if not np.isfinite(radius) or radius <= 0:
            raise ValueError(f"radius must be a finite number > 0, got {radius}")
    if k is None:
        k = DEFAULT_K if radius is None else 0
        if radius is None and n < k:
            raise ValueError(
                f"points has N={n} rows, fewer than the default k={DEFAULT_K} neighbours; pass a smaller k"
            )
    else:
        k = _check_int(k, "k")
        if k < 3:
            raise ValueError(f"k must be >= 3 (a plane needs three points), got {k}")
        if k > n:
            raise ValueError(f"k={k} exceeds the number of points N={n}")
    order = _check_int(order, "order")
    if not 1 <= order <= 4:
        raise ValueError(f"order must be in 1..4, got {order}")
    need = (order + 1) * (order + 2) // 2
    if method == "jet" and radius is None and k < need:
        raise ValueError(f"k={k} is too small for a jet of order {order}, which needs at least {need} neighbours")
    workers = _check_int(workers, "workers")
    if workers == 0 or workers < -1:
        raise ValueError(f"workers must be -1 (all cores) or >= 1, got {workers}")

    normals, status, counts = _core.classical_normals(
        pts, METHODS.index(method), int(k), float(radius or 0.0), int(order), int(workers)
    )
    if not return_info:
        return normals
    bc = np.bincount(status, minlength=4)
    info = {
        "method": method,
        "k": None if k == 0 else k,
        "radius": radius,
        "order": order if method == "jet" else None,
        "jet_fallback": int(bc[1]),
        "collinear": int(bc[2]),
        "identical": int(bc[3]),
        "degenerate": int(bc[2] + bc[3]),
        "status": status,
        "neighbours": counts,
    }
    return normals, info
