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

import numpy as np

from . import _core
from ._validate import as_cloud, check_int, resolve_workers

DEFAULT_K = 30
METHODS = ("pca", "jet")
STATUS = {0: "ok", 1: "jet_fallback", 2: "collinear", 3: "identical"}

__all__ = ["classical_normals", "DEFAULT_K", "METHODS", "STATUS"]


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

    points: `(N, 3)` array-like of any real dtype (NumPy, torch tensor); brought
        into the internal frame once (`sne._validate.as_cloud`: float64 centring and
        power-of-two scaling, so georeferenced coordinates keep their resolution).
    method: "pca" (plane fit) or "jet" (n-jet of order `order`).
    k: neighbours per point, the point itself included; default 30 when
        `radius` is None. With `radius`, the cap on the neighbour count
        (None: no cap). Must satisfy 3 <= k <= N.
    radius: neighbourhood radius (> 0, in the points' units), or None for pure kNN.
    order: jet order 1..4 (method="jet" only); needs (order+1)(order+2)/2
        neighbours, so with pure kNN `k` must be at least that.
    workers: threads; -1 = the CPUs this process may use.
    return_info: also return a dict of diagnostics.

    Returns `(N, 3)` float32 unit normals (unoriented; see the module docstring
    for the sign convention), or `(normals, info)` with info keys:
    ``method, k, radius, order, degenerate`` (count of collinear/identical
    neighbourhoods), ``collinear, identical, jet_fallback`` (counts),
    ``status`` `(N,)` uint8 per point (see `STATUS`), ``neighbours`` `(N,)`
    int32 neighbourhood sizes, ``reach`` `(N,)` float64 the radius (in the points'
    units) of the ball each neighbourhood was taken from: the k-th neighbour distance,
    capped by `radius` (every point within it was a candidate; `sne.tiles` checks a
    tile's halo by it).
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    cloud = as_cloud(points, "points")
    pts = cloud.points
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
        k = check_int(k, "k", lo=3)  # a plane needs three points
        if k > n:
            raise ValueError(f"k={k} exceeds the number of points N={n}")
    order = check_int(order, "order", lo=1, hi=4)
    need = (order + 1) * (order + 2) // 2
    if method == "jet" and radius is None and k < need:
        raise ValueError(f"k={k} is too small for a jet of order {order}, which needs at least {need} neighbours")
    workers = resolve_workers(workers)
    radius_internal = float(radius) / cloud.frame.scale if radius is not None else 0.0

    normals, status, counts, reach = _core.classical_normals(
        pts, METHODS.index(method), int(k), radius_internal, int(order), int(workers)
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
        "reach": reach.astype(np.float64) * cloud.frame.scale,
    }
    return normals, info
