"""Spatial tiling with halos: a cloud's normals estimated one x-y tile at a time.

Stage: an alternative driver around `sne.api.estimate_normals`, for clouds too large to
estimate in one piece. In: a cloud `(N, 3)` and a tile size in the cloud's units. Out:
`(N, 3)` float32 normals, row for row with the input (NaN rows for dropped invalid points).

Tiles: the cloud crosses the boundary once (`sne._validate.as_cloud`), so every tile
lives in the same internal frame and georeferenced input stays exact. The x-y plane is
cut into squares of `tile_size` starting at the cloud's minimum x and y (z is not cut:
a tile is an infinite prism); every point belongs to exactly one tile, its *interior*.
Each tile is estimated on its interior plus a *halo* (the points within `halo` of the
tile's square in x and y) and only the interior's normals are kept. One tile is in
flight at a time: apart from the input, its internal float32 copy, the output and a
per-point tile order (int64), memory is bounded by the largest
tile plus its halo.

Halo, derived from the data, never guessed. A point `p` of the interior needs the
points within its *reach* `r(p)`: its k-th nearest-neighbour distance for PCA/jet (capped
by `radius`, or `radius` alone when only a radius is given), its P-th for the model
(P = the model's patch size: the patch centred at `p`). A point `q` outside the prism
within `r(p)` of `p` lies within `r(p) - b(p)` of the prism, `b(p)` being `p`'s x-y
distance to the tile's border. So a halo `h >= max_p (r(p) - b(p))` holds every point
every interior point needs. `r(p)` is computed on the tile plus the current halo with
`sne.KDTree`; on a subset the k-th distance can only be larger, so it is an upper
bound; if `h` computed so exceeds the current halo, the halo grows to `h` and `r` is
computed again, which can only shrink `h`: the second pass always satisfies the bound,
and then the subset holds every true neighbourhood and `r(p)` is exact. The halo is
then trimmed to `h`. (A 1e-5 relative and a float32-resolution absolute allowance cover
the rounding of float32 distances.)

Identity for PCA and jet. Besides the same neighbours, the C++ fit must see the same
float32 coordinates: it re-centres its input on the input's bounding-box centre. Each
tile is therefore passed with the whole cloud's extreme points (per axis, the points of
minimum and maximum coordinate; at most 6) appended when they are not in the tile
already: the tile's bounding box is then the cloud's, the re-centred coordinates are
bit for bit those of the whole-cloud run, and these points lie outside the halo, hence
(by the bound above) farther from every interior point than its reach, so they are no
interior point's neighbours. Neighbours come back sorted by distance with ties ordered
by input row, and a tile keeps the input's row order, so the fit sums in the same
order. Interior normals are then identical to `estimate_normals` on the whole cloud.
One exception: distinct points at exactly the same float32 distance competing for the
k-th place (lattice data; copies of one point are harmless) are chosen by kd-tree
position, which differs between a tile and the whole cloud (on a 60 x 60 lattice 9 % of
the normals differ, by at most 0.03 deg).

The model (method "sne") sees complete patches around every interior centre (the reach
is the P-th neighbour distance), but its cover (which centres, hence which patches reach
a point) is chosen per tile by the cover's seeded random visiting order, so tiled and
whole-cloud normals differ everywhere, by as much as two whole-cloud runs with different
cover seeds differ (`bench/RESULTS.md`, "Tiling"); the accuracy is the same. Only interior
points are covered (`query_indices`), so the halo costs kNN work, not patches.
"""
from __future__ import annotations

import math
import numbers
import time
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from ._validate import InternalCloud, as_cloud, check_int

__all__ = ["TileReport", "TileGrid", "check_tile_size", "estimate_normals_tiled", "tile_rows"]

# Allowances on the reach bound for float32 distances (relative, and in float32 ulps
# of the internal frame, whose coordinates lie in [-1, 1]).
_REL_SLACK = 1e-5
_ABS_SLACK = 64 * float(np.finfo(np.float32).eps)
_QUERY_CHUNK = 16384  # interior points per reach query (bounds the (chunk, k) buffers)
_MAX_PASSES = 64
_ANCHOR_RUN = 16  # interior points per anchor of the cheap reach bound
_COARSE = 8  # the anchors' reach is bounded on every 8th point of the tile plus halo


class TileReport(NamedTuple):
    """What `progress` receives after each tile."""

    number: int  #: 1-based position of this tile
    n_tiles: int  #: non-empty tiles in all
    cell: tuple[int, int]  #: the tile's (column, row) in the x-y grid
    n_interior: int  #: points whose normals this tile gives
    n_halo: int  #: extra points it was estimated with
    halo: float  #: halo width in the cloud's units
    points_done: int  #: interior points finished so far
    n_points: int  #: valid points in all
    seconds: float  #: time spent on this tile


def check_tile_size(tile_size, name: str = "tile_size") -> float:
    """`tile_size` as a finite float > 0 (the cloud's units)."""
    if isinstance(tile_size, (bool, np.bool_)) or not isinstance(tile_size, numbers.Real):
        raise TypeError(f"{name}: expected a positive number (the cloud's units), got {tile_size!r}")
    value = float(tile_size)
    if not (math.isfinite(value) and value > 0.0):
        raise ValueError(f"{name}: expected a finite number > 0 (the cloud's units), got {tile_size!r}")
    return value


class TileGrid:
    """The x-y grid of square tiles over `(M, 3)` internal points, and the lookup of the
    points in a tile's square widened by a halo.

    points: `(M, 3)` float32 internal coordinates (`as_cloud(...).points`).
    size: tile edge in internal units (> 0).
    Memory: one `(M,)` int64 array (the rows in tile order) and a few per non-empty tile;
    a few more `(M,)` while sorting.
    """

    def __init__(self, points: np.ndarray, size: float):
        self.points = points
        self.size = float(size)
        x = points[:, 0].astype(np.float64)
        y = points[:, 1].astype(np.float64)
        self.lo = np.array([x.min(), y.min()])
        span = np.array([x.max(), y.max()]) - self.lo
        with np.errstate(over="ignore"):
            counts = np.floor(span / self.size) + 1
        if not np.isfinite(counts).all() or float(counts[0]) * float(counts[1]) > 2.0**62:
            raise ValueError(
                f"tile_size: {counts[0]:.3g} x {counts[1]:.3g} tiles over the cloud are too many; "
                "use a larger tile_size")
        self.nx, self.ny = int(counts[0]), int(counts[1])
        cell = np.minimum(np.floor((x - self.lo[0]) / self.size), self.nx - 1).astype(np.int64)
        del x
        cell *= self.ny
        cell += np.minimum(np.floor((y - self.lo[1]) / self.size), self.ny - 1).astype(np.int64)
        del y
        # Stable: each tile's rows stay ascending, i.e. in input order.
        self.order = np.argsort(cell, kind="stable")
        sorted_cell = cell[self.order]
        del cell
        # Per non-empty tile only: its cell id and its run in `order`.
        self.cells, self.starts = np.unique(sorted_cell, return_index=True)
        self.ends = np.append(self.starts[1:], sorted_cell.size)

    def __len__(self) -> int:
        return int(self.cells.size)

    def interior(self, t: int) -> np.ndarray:
        """`(m,)` int64 ascending rows of the `t`-th non-empty tile."""
        return self.order[self.starts[t]:self.ends[t]]

    def cell(self, t: int) -> tuple[int, int]:
        c = int(self.cells[t])
        return c // self.ny, c % self.ny

    def square(self, t: int, rows: np.ndarray) -> np.ndarray:
        """The tile's square `(x0, x1, y0, y1)` (internal units), widened to its points'
        bounding box so that rounding in the cell assignment can never put an interior
        point outside it."""
        cx, cy = self.cell(t)
        x0 = self.lo[0] + cx * self.size
        y0 = self.lo[1] + cy * self.size
        xy = self.points[rows, :2].astype(np.float64)
        return np.array([min(x0, xy[:, 0].min()), max(x0 + self.size, xy[:, 0].max()),
                         min(y0, xy[:, 1].min()), max(y0 + self.size, xy[:, 1].max())])

    def within(self, box: np.ndarray, margin: float) -> np.ndarray:
        """`(s,)` int64 ascending rows of every point whose x and y lie within `margin` of
        `box` (x0, x1, y0, y1); widened square, so a superset of the Euclidean halo."""
        ex = (box[0] - margin, box[1] + margin)
        ey = (box[2] - margin, box[3] + margin)
        cx = np.clip(np.floor((np.array(ex) - self.lo[0]) / self.size), 0, self.nx - 1).astype(np.int64)
        cy = np.clip(np.floor((np.array(ey) - self.lo[1]) / self.size), 0, self.ny - 1).astype(np.int64)
        cols = np.arange(cx[0], cx[1] + 1, dtype=np.int64) * self.ny
        # Per column, the non-empty tiles in [cy0, cy1] are one run of `cells`, whose
        # points are one run of `order`.
        a = np.searchsorted(self.cells, cols + cy[0], side="left")
        b = np.searchsorted(self.cells, cols + cy[1], side="right")
        runs = [(self.starts[i], self.ends[j - 1]) for i, j in zip(a, b) if j > i]
        rows = np.concatenate([self.order[i:j] for i, j in runs]) if runs else np.zeros(0, dtype=np.int64)
        xy = self.points[rows, :2].astype(np.float64)
        keep = (xy[:, 0] >= ex[0]) & (xy[:, 0] <= ex[1]) & (xy[:, 1] >= ey[0]) & (xy[:, 1] <= ey[1])
        return np.sort(rows[keep])


def tile_rows(points, tile_size, *, drop_invalid: bool = False) -> list[np.ndarray]:
    """The tiles' interiors: one `(m,)` int64 array of input rows per non-empty tile,
    ascending; together they hold every (valid) row exactly once."""
    cloud = as_cloud(points, "points", allow_invalid=drop_invalid)
    grid = TileGrid(cloud.points, check_tile_size(tile_size) / cloud.frame.scale)
    rows_of = np.flatnonzero(cloud.valid) if cloud.valid is not None else None
    out = []
    for t in range(len(grid)):
        r = grid.interior(t)
        out.append(rows_of[r] if rows_of is not None else r.copy())
    return out


def _border_distance(xy: np.ndarray, box: np.ndarray) -> np.ndarray:
    """`(m,)` x-y distance of interior points to their tile square's border (>= 0)."""
    b = np.minimum(np.minimum(xy[:, 0] - box[0], box[1] - xy[:, 0]),
                   np.minimum(xy[:, 1] - box[2], box[3] - xy[:, 1]))
    return np.maximum(b, 0.0)


def _slack(r: np.ndarray) -> np.ndarray:
    return r * (1.0 + _REL_SLACK) + _ABS_SLACK


def _kth_distance(tree, queries: np.ndarray, k: int, workers: int) -> np.ndarray:
    """`(m,)` float64 distance from each query `(m, 3)` to its k-th nearest tree point, in
    chunks (bounded buffers). Queries in Morton order are the cache-friendly case."""
    out = np.empty(queries.shape[0], dtype=np.float64)
    for s in range(0, queries.shape[0], _QUERY_CHUNK):
        d, _ = tree._query_internal(queries[s:s + _QUERY_CHUNK], k, workers)
        out[s:s + d.shape[0]] = d[:, -1]
    return out


def _halo_needed(points: np.ndarray, rows: np.ndarray, interior_pos: np.ndarray, box: np.ndarray,
                 border: np.ndarray, k: int, radius: float | None, workers: int) -> float:
    """The halo the interior points need, judged on the subset `points[rows]`: the
    largest `reach - border` (>= 0; inf when the subset has fewer than k points). The
    reach is the k-th neighbour distance in the subset (capped by `radius`; `radius`
    alone when k == 0), an upper bound on the whole cloud's; `box` is the tile's square.

    Cheaply first, with upper bounds (the k-th distance within any subset is one):
    along the Morton curve every 16th interior point is an anchor, its reach bounded on
    an eighth of the subset, and a point's reach is at most its distance to an anchor
    plus that anchor's reach (the anchor's k neighbours are all that close): its run's
    anchor, or where that bound crosses the border its nearest one. Only
    points whose bound crosses the border (a band a few spacings wide) get their exact
    reach, from a kd-tree over the band that holds each one's bounding ball."""
    from . import _core
    from .knn import KDTree

    if k == 0:
        return max(float(np.max(_slack(np.full(border.shape, float(radius))) - border)), 0.0)
    if rows.size < k:
        return math.inf
    interior = rows[interior_pos]
    order = _core.morton_order(np.ascontiguousarray(points[interior]))
    queries = np.ascontiguousarray(points[interior[order]])
    border = border[order]
    run = _ANCHOR_RUN if queries.shape[0] >= 4 * _ANCHOR_RUN else 1
    coarse = rows[::_COARSE] if rows.size >= _COARSE * k else rows
    anchor_reach = _kth_distance(KDTree._from_internal(points[coarse], None), queries[::run], k, workers)
    # Through the run's own anchor first (cheap); where that crosses the border, through
    # the nearest anchor (a run can straddle a jump of the Morton curve).
    group = np.arange(queries.shape[0]) // run
    bound = np.linalg.norm(queries.astype(np.float64) - queries[group * run].astype(np.float64), axis=1)
    bound += anchor_reach[group]
    bound = _slack(bound)
    if radius is not None:
        np.minimum(bound, _slack(radius), out=bound)
    cand = np.flatnonzero(bound > border)
    if cand.size:
        atree = KDTree._from_internal(queries[::run], None)
        for s in range(0, cand.size, _QUERY_CHUNK):
            c = cand[s:s + _QUERY_CHUNK]
            d, i = atree._query_internal(queries[c], 1, workers)
            bound[c] = np.minimum(bound[c], _slack(d[:, 0].astype(np.float64) + anchor_reach[i[:, 0]]))
    refine = cand[bound[cand] > border[cand]]  # ascending: still in Morton order
    if refine.size == 0:
        return 0.0
    # Every point within `bound` of a refined point lies within `width` of the border
    # (the border distance is 1-Lipschitz); points outside the square are all kept.
    width = float(np.max(border[refine] + bound[refine]))
    xy = points[rows, :2].astype(np.float64)
    inside = np.minimum(np.minimum(xy[:, 0] - box[0], box[1] - xy[:, 0]),
                        np.minimum(xy[:, 1] - box[2], box[3] - xy[:, 1]))
    band = rows[inside <= width]
    reach = _kth_distance(KDTree._from_internal(points[band], None), queries[refine], k, workers)
    if radius is not None:
        np.minimum(reach, radius, out=reach)
    return max(float(np.max(_slack(reach) - border[refine])), 0.0)


def _halo(grid: TileGrid, t: int, interior: np.ndarray, k: int, radius: float | None, need: int,
          start: float, workers: int) -> tuple[np.ndarray, float]:
    """The rows (ascending) of tile `t` plus a provably sufficient halo, and its width
    (internal units); see the module doc. `need`: fewest points the estimate takes."""
    box = grid.square(t, interior)
    border = _border_distance(grid.points[interior, :2].astype(np.float64), box)
    n_all = grid.points.shape[0]
    margin = max(float(start), 0.0)
    for _ in range(_MAX_PASSES):
        rows = grid.within(box, margin)
        if rows.size == n_all:  # the whole cloud: nothing is missing
            return rows, margin
        if rows.size < min(max(need, k), n_all):  # too few to hold a neighbourhood: widen
            margin = max(2.0 * margin, grid.size)
            continue
        h = _halo_needed(grid.points, rows, np.searchsorted(rows, interior), box, border, k, radius, workers)
        if h <= margin:
            xy = grid.points[rows, :2].astype(np.float64)
            keep = ((xy[:, 0] >= box[0] - h) & (xy[:, 0] <= box[1] + h)
                    & (xy[:, 1] >= box[2] - h) & (xy[:, 1] <= box[3] + h))
            return rows[keep], h
        # A wider halo can only lower the bound, so the next pass settles (module doc).
        margin = h if math.isfinite(h) else max(2.0 * margin, grid.size)
    raise RuntimeError(f"tile {grid.cell(t)}: the halo did not settle in {_MAX_PASSES} passes")  # pragma: no cover


def _extreme_rows(points: np.ndarray) -> np.ndarray:
    """Rows of minimum and maximum coordinate on each axis (at most 6, ascending)."""
    return np.unique(np.concatenate([points.argmin(axis=0), points.argmax(axis=0)]).astype(np.int64))


def estimate_normals_tiled(
    points,
    tile_size,
    method: str = "sne",
    k: int | None = None,
    *,
    drop_invalid: bool = False,
    progress: Callable[[TileReport], None] | None = None,
    **options,
):
    """`sne.estimate_normals` one x-y tile at a time (see the module doc).

    points: `(N, 3)` array-like, as for `estimate_normals` (georeferenced is fine).
    tile_size: tile edge in the cloud's units (finite, > 0).
    method, k, drop_invalid, options: as for `estimate_normals`; "pca"/"jet" also take
        `radius` and `order`; "sne" takes everything but `query_indices`, and its
        `progress` is replaced by this function's.
    progress: called with a `TileReport` after each tile.
    Returns `(N, 3)` float32 normals in input order: for "pca"/"jet" identical to the
    whole-cloud run (see the module doc for the one exception). With `return_info=True`
    also a dict: n_tiles, tile_size, halo_max (cloud units), halo_points (extra points
    estimated over all tiles), n_points, n_valid, n_invalid, seconds_halo, and for "sne"
    n_patches.
    """
    from .api import METHODS, estimate_normals

    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    tile_size = check_tile_size(tile_size)
    if progress is not None and not callable(progress):
        raise TypeError("progress must be a callable progress(report)")
    want_info = bool(options.pop("return_info", False))
    threads = options.get("threads")
    workers = check_int(threads, "threads", allow_none=True) or -1
    radius = None
    if method == "sne":
        if k is not None:
            raise ValueError("k is not used by method 'sne' (the model fixes its patch size and graph k)")
        if options.get("query_indices") is not None:
            raise ValueError("query_indices is not supported with tile_size; estimate the whole cloud instead")
        options.pop("query_indices", None)
        from .predict import MIN_POINTS, _check_device, _resolve_model

        # Loaded once, not per tile.
        model = _resolve_model(options.pop("model", None), options.pop("weights", None),
                               _check_device(options.get("device", "cpu")))
        options["model"] = model
        reach_k, need = int(model.config.patch_size), MIN_POINTS
        cloud = as_cloud(points, "points", allow_invalid=drop_invalid, min_points=MIN_POINTS)
    else:
        from .classical import DEFAULT_K

        cloud = as_cloud(points, "points", allow_invalid=drop_invalid, min_points=1)
        radius = options.get("radius")
        n_valid = cloud.points.shape[0]
        kk = k if k is not None else (DEFAULT_K if radius is None else None)
        if kk is not None:
            kk = check_int(kk, "k", lo=3)
        if (kk is not None and kk > n_valid) or n_valid == 1:
            # Too small to tile: the whole-cloud path (which says what is wrong, if anything).
            return estimate_normals(points, method=method, k=k, drop_invalid=drop_invalid, return_info=want_info,
                                    **options)
        if radius is not None:
            radius = float(radius)
            if not (math.isfinite(radius) and radius > 0):
                raise ValueError(f"radius must be a finite number > 0, got {radius}")
            radius = radius / cloud.frame.scale
        reach_k, need = (kk or 0), 3
    pts = cloud.points
    n_valid = pts.shape[0]
    grid = TileGrid(pts, tile_size / cloud.frame.scale)
    n_tiles = len(grid)
    extremes = _extreme_rows(pts) if method != "sne" else None

    est = np.empty((n_valid, 3), dtype=np.float32)
    status = np.empty(n_valid, dtype=np.uint8) if (want_info and method != "sne") else None
    # First guess for the first tile: three times the reach on an evenly sampled surface of the
    # tile's density (k points in a disc of radius r); later tiles start from their
    # neighbour's halo. A guess only saves a pass: the halo is derived either way.
    if reach_k == 0:
        halo_start = float(radius)
    else:
        m0 = grid.interior(0).size
        halo_start = 3.0 * grid.size * math.sqrt(reach_k / (math.pi * m0))
    halo_max, halo_points, n_patches, done, t_halo = 0.0, 0, 0, 0, 0.0
    for t in range(n_tiles):
        t0 = time.perf_counter()
        interior = grid.interior(t)
        rows, h = _halo(grid, t, interior, reach_k, radius, need, halo_start, workers)
        t_halo += time.perf_counter() - t0
        halo_start = 1.25 * h  # the next tile's first guess: likely enough, so one pass
        halo_max = max(halo_max, h)
        pos = np.searchsorted(rows, interior)
        if method == "sne":
            sub = InternalCloud(np.ascontiguousarray(pts[rows]), cloud.frame, None, int(rows.size))
            res = estimate_normals(sub, method="sne", query_indices=pos, return_info=True, **options)
            est[interior] = res[0]
            n_patches += int(res[1].get("n_patches", 0))
        else:
            ghosts = extremes[~np.isin(extremes, rows)]
            fed = np.concatenate([rows, ghosts]) if ghosts.size else rows
            sub = InternalCloud(np.ascontiguousarray(pts[fed]), cloud.frame, None, int(fed.size))
            res = estimate_normals(sub, method=method, k=k, return_info=status is not None, **options)
            if status is not None:
                est[interior] = res[0][pos]
                status[interior] = res[1]["status"][pos]
            else:
                est[interior] = res[pos]
        halo_points += int(rows.size - interior.size)
        done += int(interior.size)
        if progress is not None:
            progress(TileReport(t + 1, n_tiles, grid.cell(t), int(interior.size), int(rows.size - interior.size),
                                h * cloud.frame.scale, done, n_valid, time.perf_counter() - t0))
    del grid

    if cloud.valid is not None:
        normals = np.full((cloud.n_input, 3), np.nan, dtype=np.float32)
        normals[cloud.valid] = est
        del est
    else:
        normals = est
    if not want_info:
        return normals
    info = {
        "method": method, "n_tiles": n_tiles, "tile_size": tile_size,
        "halo_max": halo_max * cloud.frame.scale, "halo_points": halo_points,
        "n_points": cloud.n_input, "n_valid": n_valid, "n_invalid": cloud.n_input - n_valid,
        "seconds_halo": t_halo,
    }
    if method == "sne":
        info.update(n_patches=n_patches, mode=options.get("mode", "cover"))
    elif status is not None:
        bc = np.bincount(status, minlength=4)
        info.update(status=status, jet_fallback=int(bc[1]), collinear=int(bc[2]), identical=int(bc[3]),
                    degenerate=int(bc[2] + bc[3]))
    return normals, info

