"""Spatial tiling with halos: a cloud's normals estimated one x-y tile at a time, in
memory (`estimate_normals_tiled`) or streamed from a file larger than memory
(`estimate_normals_file`, see "out of core" below; on Dask through `sne.distributed`).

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
every interior point needs. `r(p)` is computed on the tile plus the current halo (for
PCA/jet by the fit itself, which reports each neighbourhood's reach, so a good first
guess costs no extra pass; for the model with `sne.KDTree`); on a subset the k-th
distance can only be larger, so it is an upper bound; if `h` computed so exceeds the
current halo, the halo grows to `h` and `r` is computed again, which can only shrink `h`: the second pass always satisfies the bound,
and then the subset holds every true neighbourhood and `r(p)` is exact. The halo is
then trimmed to `h`. (A 1e-5 relative and a float32-resolution absolute allowance cover
the rounding of float32 distances.)

Identity for PCA and jet. Besides the same neighbours, the C++ fit must see the same
float32 coordinates: it fits in the internal frame as given (no re-centring of its own;
csrc/normals.cpp), so a tile's points are bit for bit those of the whole-cloud run, and
so is its float32-resolution threshold (fixed by the frame's [-1, 1] bound, not by the
tile's extent). Neighbours come back sorted by distance with ties ordered
by input row, and a tile keeps the input's row order, so the fit sums in the same
order. Interior normals are then identical to `estimate_normals` on the whole cloud.
Distinct points at exactly the same float32 distance competing for the k-th place
(lattice data) go to the lower input row (`csrc/leaftree.h`), which does not depend on
the tree, so lattices are identical too (a radius-only neighbourhood takes every point
within the radius, so it has no such tie).

The model (method "sne"): its cover (which centres, hence which patches reach a point) is
local. The visiting order is a hash of each point's input row (`sne.cover.visit_order`),
and the greedy, Lloyd and gap-filling steps each look only a patch radius or so around a
point, so a tile estimated on its interior plus a wide enough halo, keyed by input rows
(`point_ids`), gets the whole cloud's centres near its interior, hence the whole cloud's
patches and merge there (`cover_scope="cloud"`: only the patches holding an interior point
run). The halo is the one that holds every interior point's P nearest neighbours plus
MODEL_HALO typical patch radii; then interior normals equal the whole-cloud run's up to float rounding in
practice (`bench/RESULTS.md`, "Tiling"), not provably: the greedy's chains of decisions
can in principle reach farther.
"""
from __future__ import annotations

import math
import numbers
import time
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from ._validate import InternalCloud, as_cloud, check_int, column_bounds, finite_rows

__all__ = ["TileReport", "TileGrid", "check_tile_size", "estimate_normals_tiled", "tile_rows"]

# Allowances on the reach bound for float32 distances (relative, and in float32 ulps
# of the internal frame, whose coordinates lie in [-1, 1]).
_REL_SLACK = 1e-5
_ABS_SLACK = 64 * float(np.finfo(np.float32).eps)
_QUERY_CHUNK = 16384  # interior points per reach query (bounds the (chunk, k) buffers)
_MAX_PASSES = 64
_ANCHOR_RUN = 16  # interior points per anchor of the cheap reach bound
# The model's halo: the one that holds every interior point's P nearest neighbours (about
# one patch radius at the border) plus this many typical patch radii, because the cover is
# local but reaches a few patch radii (bench/RESULTS.md, "Tiling").
MODEL_HALO = 5.0
# With two cover passes the second covers the points whose first-pass predictions disagree,
# and those are right only a few radii in from the halo's outer edge: with 5, 98.6 % of a
# test's points were within 0.5 deg of the whole-cloud run, with 8 over 99.9 %.
MODEL_HALO_TWO_PASS = 8.0
_REACH_SAMPLE = 256  # interior points whose P-th neighbour distance gives the typical patch radius
_COARSE = 8  # the anchors' reach is bounded on every 8th point of the tile plus halo


def _model_halo(options: dict) -> float:
    """The model's extra halo reaches for these estimate options (two cover passes reach further)."""
    return MODEL_HALO_TWO_PASS if options.get("cover_passes", 1) == 2 else MODEL_HALO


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


def grid_layout(lo_xy, hi_xy, size: float) -> tuple[np.ndarray, int, int]:
    """The grid over internal x-y bounds `lo_xy`, `hi_xy` (float32 values): its origin
    `(2,)` float64 and its tile counts nx, ny."""
    lo = np.asarray(lo_xy, dtype=np.float32).astype(np.float64)
    span = np.asarray(hi_xy, dtype=np.float32).astype(np.float64) - lo
    with np.errstate(over="ignore"):
        counts = np.floor(span / size) + 1
    if not np.isfinite(counts).all() or float(counts[0]) * float(counts[1]) > 2.0**62:
        raise ValueError(
            f"tile_size: {counts[0]:.3g} x {counts[1]:.3g} tiles over the cloud are too many; "
            "use a larger tile_size")
    return lo, int(counts[0]), int(counts[1])


def cell_ids(points: np.ndarray, lo: np.ndarray, size: float, nx: int, ny: int) -> np.ndarray:
    """`(M,)` int64 cell id (column * ny + row) of `(M, 3)` float32 internal points."""
    cell = np.minimum(np.floor((points[:, 0].astype(np.float64) - lo[0]) / size), nx - 1).astype(np.int64)
    cell *= ny
    cell += np.minimum(np.floor((points[:, 1].astype(np.float64) - lo[1]) / size), ny - 1).astype(np.int64)
    return cell


def _stable_argsort(ids: np.ndarray) -> np.ndarray:
    """`np.argsort(ids, kind="stable")`, as a radix sort when the ids span < 2^16 (NumPy sorts
    16-bit keys by radix): the same permutation, several times faster on a tile's cells."""
    if ids.size:
        lo = int(ids.min())
        if int(ids.max()) - lo < 1 << 16:
            return np.argsort((ids - lo).astype(np.uint16), kind="stable")
    return np.argsort(ids, kind="stable")


class TileGrid:
    """The x-y grid of square tiles over `(M, 3)` internal points, and the lookup of the
    points in a tile's square widened by a halo.

    points: `(M, 3)` float32 internal coordinates (`as_cloud(...).points`).
    size: tile edge in internal units (> 0).
    Memory: one `(M,)` int64 array (the rows in tile order) and a few per non-empty tile;
    a few more `(M,)` while sorting.
    """

    def __init__(self, points: np.ndarray, size: float, layout: tuple | None = None):
        self.points = points
        self.size = float(size)
        if layout is None:
            self.lo, self.nx, self.ny = grid_layout(*column_bounds(points[:, :2]), self.size)
        else:  # a part of a larger cloud, on that cloud's grid (sne.tiles.estimate_normals_file)
            self.lo, self.nx, self.ny = np.asarray(layout[0], dtype=np.float64), int(layout[1]), int(layout[2])
        cell = cell_ids(points, self.lo, self.size, self.nx, self.ny)
        # Stable: each tile's rows stay ascending, i.e. in input order.
        self.order = _stable_argsort(cell)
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
                 border: np.ndarray, k: int, workers: int) -> float:
    """The halo the interior points need, judged on the subset `points[rows]`: the
    largest `reach - border` (>= 0; inf when the subset has fewer than k points). The
    reach is the k-th neighbour distance in the subset, an upper bound on the whole
    cloud's; `box` is the tile's square. (The model's: PCA/jet tiles take their reach
    from the fit, `_classical_tile`.)

    Cheaply first, with upper bounds (the k-th distance within any subset is one):
    along the Morton curve every 16th interior point is an anchor, its reach bounded on
    an eighth of the subset, and a point's reach is at most its distance to an anchor
    plus that anchor's reach (the anchor's k neighbours are all that close): its run's
    anchor, or where that bound crosses the border its nearest one. Only
    points whose bound crosses the border (a band a few spacings wide) get their exact
    reach, from a kd-tree over the band that holds each one's bounding ball."""
    from . import _core
    from .knn import KDTree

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
    return max(float(np.max(_slack(reach) - border[refine])), 0.0)


class _NeedWider(Exception):
    """`_halo` wants points beyond the part of the cloud that is loaded."""

    def __init__(self, margin: float):
        super().__init__(margin)
        self.margin = margin


def _halo(grid: TileGrid, t: int, interior: np.ndarray, k: int, need: int,
          start: float, workers: int, n_total: int | None = None,
          complete: float = math.inf, extra_reaches: float = 0.0) -> tuple[np.ndarray, float]:
    """The rows (ascending) of tile `t` plus a provably sufficient halo, and its width
    (internal units); see the module doc. `need`: fewest points the estimate takes.
    When `grid` holds only part of a cloud of `n_total` points, `complete` is the margin
    up to which it holds every point; a wider one raises `_NeedWider`. `extra_reaches`:
    the halo returned is the sufficient one plus this many typical reaches (the median
    k-th neighbour distance over a sample of interior points: a few stray points with a
    long reach widen the sufficient halo, not the extra); the model's MODEL_HALO."""
    rows, h = _sufficient_halo(grid, t, interior, k, need, start, workers, n_total, complete)
    if extra_reaches <= 0.0 or rows.size == (grid.points.shape[0] if n_total is None else int(n_total)):
        return rows, h
    from .knn import KDTree

    sample = interior[:: max(1, interior.size // _REACH_SAMPLE)]
    typical = float(np.median(_kth_distance(KDTree._from_internal(grid.points[rows], None),
                                            np.ascontiguousarray(grid.points[sample]), k, workers)))
    h += extra_reaches * typical
    if h > complete:
        raise _NeedWider(h)
    return grid.within(grid.square(t, interior), h), h


def _sufficient_halo(grid: TileGrid, t: int, interior: np.ndarray, k: int, need: int,
                     start: float, workers: int, n_total: int | None, complete: float) -> tuple[np.ndarray, float]:
    box = grid.square(t, interior)
    border = _border_distance(grid.points[interior, :2].astype(np.float64), box)
    n_all = grid.points.shape[0] if n_total is None else int(n_total)
    margin = max(float(start), 0.0)
    for _ in range(_MAX_PASSES):
        if margin > complete:
            raise _NeedWider(margin)
        rows = grid.within(box, margin)
        if rows.size == n_all:  # the whole cloud: nothing is missing
            return rows, margin
        if rows.size < min(max(need, k), n_all):  # too few to hold a neighbourhood: widen
            margin = max(2.0 * margin, grid.size)
            continue
        h = _halo_needed(grid.points, rows, np.searchsorted(rows, interior), box, border, k, workers)
        if h <= margin:
            xy = grid.points[rows, :2].astype(np.float64)
            keep = ((xy[:, 0] >= box[0] - h) & (xy[:, 0] <= box[1] + h)
                    & (xy[:, 1] >= box[2] - h) & (xy[:, 1] <= box[3] + h))
            return rows[keep], h
        # A wider halo can only lower the bound, so the next pass settles (module doc).
        margin = h if math.isfinite(h) else max(2.0 * margin, grid.size)
    raise RuntimeError(f"tile {grid.cell(t)}: the halo did not settle in {_MAX_PASSES} passes")  # pragma: no cover


def _classical_tile(grid: TileGrid, t: int, interior: np.ndarray, k: int, radius: float | None, start: float,
                    frame, method: str, k_arg, options: dict, want_status: bool, n_total: int | None = None,
                    complete: float = math.inf):
    """PCA/jet on tile `t` plus a halo that the fit itself proves sufficient: fit on the
    tile plus a halo of `start` (internal units); every interior point's reach (the ball
    its neighbourhood came from, `info["reach"]`) is then known on that subset, an upper
    bound on the whole cloud's; if no reach crosses the halo (`reach - border <= halo`)
    every interior neighbourhood was complete and the fit is the whole-cloud one,
    otherwise the halo grows to the largest crossing and the tile is fitted again (which
    can only shrink the reaches, so the second fit settles; module doc). One fit when the
    guess is good, no separate derivation pass. Returns (rows, halo needed, interior
    normals or (normals, status))."""
    from .api import estimate_normals

    box = grid.square(t, interior)
    border = _border_distance(grid.points[interior, :2].astype(np.float64), box)
    n_all = grid.points.shape[0] if n_total is None else int(n_total)
    margin = max(float(start), 0.0)
    if k == 0:  # radius only: the reach is the radius itself
        margin = float(_slack(np.float64(radius)))
    for _ in range(_MAX_PASSES):
        if margin > complete:
            raise _NeedWider(margin)
        rows = grid.within(box, margin)
        if rows.size < min(max(3, k), n_all):  # too few to hold a neighbourhood: widen
            margin = max(2.0 * margin, grid.size)
            continue
        pos = np.searchsorted(rows, interior)
        sub = InternalCloud(np.ascontiguousarray(grid.points[rows]), frame, None, int(rows.size))
        normals, info = estimate_normals(sub, method=method, k=k_arg, return_info=True, **options)
        reach = info["reach"][pos] / frame.scale  # the frame's scale is a power of two: exact
        h = max(float(np.max(_slack(reach) - border)), 0.0) if pos.size else 0.0
        if h <= margin or rows.size == n_all:
            res = (normals[pos], info["status"][pos]) if want_status else normals[pos]
            return rows, min(h, margin), res
        margin = h
    raise RuntimeError(f"tile {grid.cell(t)}: the halo did not settle in {_MAX_PASSES} passes")  # pragma: no cover


def _estimate_tile(pts: np.ndarray, rows: np.ndarray, pos: np.ndarray, frame, options: dict, ids: np.ndarray):
    """One model tile: the estimate on `pts[rows]` (the tile plus its halo, internal
    frame), kept at the interior positions `pos`; `ids` `(len(rows),)` are those points'
    input rows (the cover's keys). Returns (`(m, 3)` float32 normals, patches run)."""
    from .api import estimate_normals

    sub = InternalCloud(np.ascontiguousarray(pts[rows]), frame, None, int(rows.size))
    # The whole cloud's cover, keyed by the points' ids (input rows): the interior's
    # patches are then the whole-cloud run's, away from the halo's outer edge.
    res = estimate_normals(sub, method="sne", query_indices=pos, cover_scope="cloud", point_ids=ids,
                           return_info=True, **options)
    return res[0], int(res[1].get("n_patches", 0))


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
    valid_rows = None if cloud.valid is None else np.flatnonzero(cloud.valid)
    # The next tile's first guess of its sufficient halo (the model's adds MODEL_HALO reaches).
    guess_per_halo = 1.25 / (1.0 + _model_halo(options)) if method == "sne" else 1.25
    grid = TileGrid(pts, tile_size / cloud.frame.scale)
    n_tiles = len(grid)

    est = np.empty((n_valid, 3), dtype=np.float32)
    status = np.empty(n_valid, dtype=np.uint8) if (want_info and method != "sne") else None
    # First guess for the first tile: three times the reach on an evenly sampled surface of the
    # tile's density (k points in a disc of radius r); later tiles start from their
    # neighbour's halo. A guess only saves a pass: the halo is derived either way.
    if reach_k == 0:
        halo_start = float(radius)
    else:
        halo_start = _first_guess(grid.size, reach_k, grid.interior(0).size, grid.ends - grid.starts, factor=3.0)
    halo_max, halo_points, n_patches, done, t_halo = 0.0, 0, 0, 0, 0.0
    for t in range(n_tiles):
        t0 = time.perf_counter()
        interior = grid.interior(t)
        if method == "sne":
            rows, h = _halo(grid, t, interior, reach_k, need, halo_start, workers,
                            extra_reaches=_model_halo(options))
            t_halo += time.perf_counter() - t0
            pos = np.searchsorted(rows, interior)
            res, n_p = _estimate_tile(pts, rows, pos, cloud.frame, options,
                                      rows if valid_rows is None else valid_rows[rows])
        else:
            rows, h, res = _classical_tile(grid, t, interior, reach_k, radius, halo_start, cloud.frame, method, k,
                                           options, status is not None)
            n_p = 0
        halo_start = guess_per_halo * h  # likely enough, so one pass
        halo_max = max(halo_max, h)
        n_patches += n_p
        if status is not None:
            est[interior], status[interior] = res
        else:
            est[interior] = res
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



# --------------------------------------------------------------------------- out of core
#
# `estimate_normals_file`: the same tiles, from a file, with memory bounded by the tile
# size. Three passes over the input (sne.io.stream reads it in chunks): bounds (the
# frame, so internal coordinates are those of the whole-cloud run), bucketing (each
# valid point's input row and internal float32 coordinates appended to its cell's file,
# 20 bytes a point, in input order), and the output pass (the input again, with its
# properties, merged with the tiles' normals in input order). In between, one task per
# non-empty tile (`run_tile`): it loads its cell and the neighbouring cells its halo
# reaches, derives the halo exactly as `estimate_normals_tiled` does, estimates, and
# returns its interior rows and normals, which the driver saves as a part file. The
# tasks share nothing but the work folder, so they run one after the other here or on
# a Dask cluster (sne.distributed) with identical results.
#
# On Dask, a file that can be read from any row (`Source.ranged`: .npy, binary PLY/PCD
# memory-mapped, LAS/LAZ by seeking) is not read by the driver for the first two passes:
# each worker reads a row range straight from the input path (`bounds_range`,
# `bucket_range`) and writes one bucket file sorted by cell, and the driver merges the
# ranges' small summaries (`_merge_ranges`; the plan's `ranges` table says where each
# cell's records lie). A tile then loads the same records, sorted by row, so the
# result is identical to the one-file-per-cell run. Text has no row offsets (a row's
# place is only known by counting lines), so the driver buckets it. The output pass
# stays on the driver: it writes one file in input order.

_BUCKET = np.dtype([("row", "<i8"), ("xyz", "<f4", (3,))])
_FILE_CHUNK = 1 << 19  # rows per chunk of the bounds, bucketing and output passes
#: Peak bytes per point of an in-memory `sne estimate` (RESULTS: 1M points, model 421 MB;
#: 20M points, PCA 2.74 GB), and of the process without a cloud.
BYTES_PER_POINT = {"sne": 450, "pca": 140, "jet": 160}
_BASE_BYTES = {"sne": 400 << 20, "pca": 150 << 20, "jet": 150 << 20}
_MIN_TILE_POINTS = 20_000
# A tile's first halo guess, in units of the k-th neighbour distance on an even surface of
# its x-y density: generous, since a second pass costs a whole halo derivation.
_GUESS = 5.0
_MANIFEST = "sne-tiles.json"


def _first_guess(size: float, k: int, count: int, counts: np.ndarray, factor: float = _GUESS) -> float:
    """A tile's first halo guess: `factor` k-th neighbour distances on an even surface of
    the tile's x-y density, but at least the median tile's density: a sliver of a few
    points at the cloud's edge would otherwise guess a halo wider than the cloud, and the
    first pass would load (and, for the model, cover) everything."""
    dense = max(int(count), int(np.median(counts)), 1)
    return factor * size * math.sqrt(k / (math.pi * dense))


def parse_memory(text) -> int:
    """Bytes from "800M", "1.5G", "2GiB", "1e9" or a number (K, M, G, T are powers of 1024)."""
    if isinstance(text, numbers.Real) and not isinstance(text, bool):
        value = float(text)
    else:
        t = str(text).strip().upper().removesuffix("B").removesuffix("I")
        mult = 1
        if t and t[-1] in "KMGT":
            mult = 1024 ** ("KMGT".index(t[-1]) + 1)
            t = t[:-1]
        try:
            value = float(t) * mult
        except ValueError:
            raise ValueError(f"memory_limit: expected bytes or a size such as 800M or 2G, got {text!r}") from None
    if not (math.isfinite(value) and value >= 1 << 20):
        raise ValueError(f"memory_limit: expected at least 1M, got {text!r}")
    return int(value)


def available_memory() -> int:
    """Bytes this process may still use: MemAvailable, capped by a cgroup limit."""
    avail = None
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    avail = int(line.split()[1]) * 1024
    except OSError:
        pass
    if avail is None:
        import os

        try:
            avail = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError, AttributeError):
            avail = 4 << 30
    for path in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            with open(path) as fh:
                limit = fh.read().strip()
            if limit.isdigit() and int(limit) < 1 << 60:
                with open(path.replace("memory.max", "memory.current").replace("limit_in_bytes", "usage_in_bytes")) as fh:
                    avail = min(avail, int(limit) - int(fh.read().strip()))
        except (OSError, ValueError):
            pass
    return max(int(avail), 1 << 28)


def default_memory_limit() -> int:
    """Half of `available_memory()`: the default budget of `sne estimate`."""
    return available_memory() // 2


def whole_cloud_bytes(n_points: int, method: str, file_bytes: int = 0, orient_graph: bool = False) -> int:
    """Rough peak of an in-memory estimate of `n_points` (plus the file read whole); with
    `orient_graph`, or of the spanning-tree orientation after it (`sne.orient.BYTES_PER_POINT`:
    the estimate's own buffers are gone by then, its normals and the cloud stay), the larger."""
    need = int(_BASE_BYTES[method] + n_points * BYTES_PER_POINT[method] + file_bytes)
    if orient_graph:
        from .orient import BYTES_PER_POINT as ORIENT_BYTES_PER_POINT

        need = max(need, int(_BASE_BYTES[method] + file_bytes + n_points * ORIENT_BYTES_PER_POINT))
    return need


def file_points_hint(path, file_bytes: int) -> int:
    """Points in the file at `path`: its header's or a counting pass's figure
    (`sne.io.stream.count_hint`), else a guess from its size (PCD, or a file the in-memory
    reader will describe)."""
    from .io import stream

    n = stream.count_hint(path)
    return n if n is not None else file_bytes // 16


def tile_points_for(memory_limit: int, method: str, orient_graph: bool = False) -> int:
    """Points per tile that keep a tiled run under `memory_limit`: a tile is estimated
    with its halo (~1.5x) and loaded with its neighbour cells (20 B a point, ~9x); with
    `orient_graph` it is also oriented (`sne.orient.BYTES_PER_POINT`, interior only)."""
    per_point = 1.6 * BYTES_PER_POINT[method]
    if orient_graph:
        from .orient import BYTES_PER_POINT as ORIENT_BYTES_PER_POINT

        per_point = max(per_point, ORIENT_BYTES_PER_POINT + 100.0)  # + the vote's buffers
    per_point += 9 * _BUCKET.itemsize
    return max(int((memory_limit - _BASE_BYTES[method]) / per_point), _MIN_TILE_POINTS)


class TilePlan(NamedTuple):
    """Everything a tile task needs (small and picklable: sent to Dask workers)."""

    work: str  #: the work folder, on storage every worker sees
    center: np.ndarray  #: (3,) float64, the frame of the whole cloud
    scale: float
    lo: np.ndarray  #: (2,) float64 grid origin (internal units)
    size: float  #: tile edge (internal units)
    nx: int
    ny: int
    cells: np.ndarray  #: (T,) int64 non-empty cell ids, ascending
    counts: np.ndarray  #: (T,) int64 points per cell
    fine: int  #: bucket cells per tile edge (a power of two): a tile loads only the band its halo needs
    subs: np.ndarray  #: (S,) int64 non-empty bucket cells (ids on the grid `fine` times finer)
    boxes: np.ndarray  #: (T, 4) float64 x0 x1 y0 y1 of each tile's points (internal units)
    n_valid: int
    method: str
    k: int | None
    reach_k: int
    radius: float | None  #: internal units
    need: int
    options: dict  #: estimate_normals options (picklable; "weights" a path or None for "sne")
    #: (E, 4) int64 (range, bucket cell, first record, count) when workers bucketed row
    #: ranges (`bucket_range`: one file per range); None: one file per bucket cell
    ranges: np.ndarray | None = None

    def origin(self, t: int) -> tuple[int, int, float, float]:
        """Tile `t`'s column, row and its square's lower x-y corner (internal units)."""
        cell = int(self.cells[t])
        cx, cy = cell // self.ny, cell % self.ny
        return cx, cy, self.lo[0] + cx * self.size, self.lo[1] + cy * self.size

    def cell_file(self, sub: int) -> str:
        return f"{self.work}/cells/{int(sub)}.bin"

    def part_file(self, t: int) -> str:
        return f"{self.work}/parts/{int(t)}.bin"


class TileResult(NamedTuple):
    """What a tile task returns."""

    t: int
    rows: np.ndarray  #: (m,) int64 input rows of the interior, ascending
    normals: np.ndarray  #: (m, 3) float32
    n_halo: int
    halo: float  #: cloud units
    n_patches: int
    seconds: float


class TileError(RuntimeError):
    """A tile failed: the message names it."""


def _load_cells(plan: TilePlan, cells: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The points of `cells`: `(m,)` int64 input rows, ascending, and `(m, 3)` float32."""
    if plan.ranges is None:
        parts = [np.fromfile(plan.cell_file(c), dtype=_BUCKET) for c in cells]
    else:
        parts = _range_slices(plan, cells)
    rec = np.concatenate(parts) if len(parts) > 1 else parts[0]
    order = np.argsort(rec["row"], kind="stable")
    rec = rec[order]
    return np.ascontiguousarray(rec["row"]), np.ascontiguousarray(rec["xyz"])


def _range_slices(plan: TilePlan, cells: np.ndarray) -> list[np.ndarray]:
    """The records of `cells` from each range file (cells adjacent in a file read at once)."""
    table = plan.ranges
    pick = table[np.isin(table[:, 1], cells)]
    parts = []
    for r in np.unique(pick[:, 0]):
        runs: list[list[int]] = []  # adjacent slices (a band's cells mostly are) read at once
        for first, count in pick[pick[:, 0] == r][:, 2:4].tolist():
            if runs and runs[-1][1] == first:
                runs[-1][1] = first + count
            else:
                runs.append([first, first + count])
        with open(f"{plan.work}/cells/range{int(r)}.bin", "rb") as fh:
            for lo, hi in runs:
                fh.seek(lo * _BUCKET.itemsize)
                parts.append(np.fromfile(fh, dtype=_BUCKET, count=hi - lo))
    return parts


def _subs_near(plan: TilePlan, box: np.ndarray, margin: float) -> tuple[np.ndarray, bool]:
    """Non-empty bucket cells that hold every point within `margin` of `box` in x and y
    (a superset), and whether that is every bucket cell."""
    f = plan.fine
    step = plan.size / f  # exact: f is a power of two
    ex = np.array([box[0] - margin, box[1] + margin])
    ey = np.array([box[2] - margin, box[3] + margin])
    sx = np.clip(np.floor((ex - plan.lo[0]) / step), 0, plan.nx * f - 1).astype(np.int64)
    sy = np.clip(np.floor((ey - plan.lo[1]) / step), 0, plan.ny * f - 1).astype(np.int64)
    col, row = plan.subs // (plan.ny * f), plan.subs % (plan.ny * f)
    pick = (col >= sx[0]) & (col <= sx[1]) & (row >= sy[0]) & (row <= sy[1])
    everything = sx[0] == 0 and sy[0] == 0 and sx[1] == plan.nx * f - 1 and sy[1] == plan.ny * f - 1
    return plan.subs[pick], bool(everything)


def _subs_of_tile(plan: TilePlan, cell: int) -> np.ndarray:
    f = plan.fine
    col, row = plan.subs // (plan.ny * f), plan.subs % (plan.ny * f)
    return plan.subs[(col // f) * plan.ny + row // f == cell]


def sub_ids(points: np.ndarray, lo: np.ndarray, size: float, nx: int, ny: int, fine: int) -> np.ndarray:
    """`(M,)` int64 bucket cell ids on the grid `fine` times finer than the tiles'. A
    point's tile is (id // (ny fine)) // fine, (id % (ny fine)) // fine, exactly its
    `cell_ids` tile: `size / fine` is exact, and so is the scaling of the quotient."""
    return cell_ids(points, lo, size / fine, nx * fine, ny * fine)


def _tile_model(plan: TilePlan, model):
    if plan.method != "sne" or model is not None:
        return model
    from .distributed import cached_model

    return cached_model(plan.options.get("weights"), plan.options.get("device", "cpu"))


def run_tile(plan: TilePlan, t: int, threads: int | None = None, model=None) -> TileResult:
    """Tile `t` of `plan`: read its cell and the cells its halo reaches from the work
    folder, derive the halo (the same passes as `estimate_normals_tiled`), estimate.
    Depends on nothing but `plan` and `t` (the first halo guess comes from the tile's
    own density), so every engine gives the same result."""
    t0 = time.perf_counter()
    cell = int(plan.cells[t])
    workers = threads or -1
    cx, cy, x0, y0 = plan.origin(t)
    b = plan.boxes[t]  # the square, widened to the points' box as TileGrid.square does
    box = np.array([min(x0, b[0]), max(x0 + plan.size, b[1]), min(y0, b[2]), max(y0 + plan.size, b[3])])
    if plan.reach_k == 0:
        start = float(plan.radius)
    else:
        start = _first_guess(plan.size, plan.reach_k, int(plan.counts[t]), plan.counts)
    from ._validate import Frame

    frame = Frame(plan.center, plan.scale)
    options = dict(plan.options)
    options.pop("weights", None)
    if threads is not None:
        options["threads"] = threads
    if plan.method == "sne":
        options["model"] = _tile_model(plan, model)
    loaded = 1.5 * start
    n_patches = 0
    for _ in range(_MAX_PASSES):
        near, everything = _subs_near(plan, box, loaded)
        g_rows, pts = _load_cells(plan, near)
        grid = TileGrid(pts, plan.size, layout=(plan.lo, plan.nx, plan.ny))
        tl = int(np.searchsorted(grid.cells, cell))
        interior = grid.interior(tl)
        complete = math.inf if everything else loaded
        try:
            if plan.method == "sne":
                rows, h = _halo(grid, tl, interior, plan.reach_k, plan.need, start, workers,
                                n_total=plan.n_valid, complete=complete,
                                extra_reaches=_model_halo(plan.options))
            else:
                rows, h, normals = _classical_tile(grid, tl, interior, plan.reach_k, plan.radius, start, frame,
                                                   plan.method, plan.k, options, False, n_total=plan.n_valid,
                                                   complete=complete)
            break
        except _NeedWider as wider:
            loaded = 1.5 * wider.margin
    else:  # pragma: no cover
        raise RuntimeError(f"tile {cx, cy}: the halo did not settle in {_MAX_PASSES} passes")
    del grid
    if plan.method == "sne":
        pos = np.searchsorted(rows, interior)
        normals, n_patches = _estimate_tile(pts, rows, pos, frame, options, g_rows[rows])
    return TileResult(t, g_rows[interior], np.asarray(normals, dtype=np.float32), int(rows.size - interior.size),
                      h * plan.scale, n_patches, time.perf_counter() - t0)


def read_part(path: str, m: int) -> tuple[np.ndarray, np.ndarray]:
    """A whole part file (`save_part`): `(m,)` int64 rows, ascending, and `(m, 3)` float32."""
    with open(path, "rb") as fh:
        rows = np.fromfile(fh, dtype="<i8", count=m)
        normals = np.fromfile(fh, dtype="<f4", count=3 * m).reshape(m, 3)
    if rows.size != m or normals.shape[0] != m:
        raise RuntimeError(f"{path}: a part file is shorter than its tile ({m} points)")
    return rows, normals


def save_part(path: str, rows: np.ndarray, normals: np.ndarray) -> None:
    """rows (int64) then normals (float32), atomically: a part file is a finished tile."""
    import os

    with open(path + ".tmp", "wb") as fh:
        fh.write(np.ascontiguousarray(rows, dtype="<i8").tobytes())
        fh.write(np.ascontiguousarray(normals, dtype="<f4").tobytes())
    os.replace(path + ".tmp", path)


def tile_points(plan: TilePlan, t: int) -> tuple[np.ndarray, np.ndarray]:
    """Tile `t`'s interior from the work folder: `(m,)` int64 input rows, ascending (those
    of its part file), and `(m, 3)` float32 internal coordinates."""
    return _load_cells(plan, _subs_of_tile(plan, int(plan.cells[t])))


class _PartReader:
    """A part file read forwards in row order, a block at a time."""

    _BLOCK = 1 << 16

    def __init__(self, path: str, m: int):
        self.path, self.m, self.pos = path, int(m), 0
        self.rows = np.zeros(0, dtype=np.int64)
        self.normals = np.zeros((0, 3), dtype=np.float32)

    def take_below(self, end: int) -> tuple[np.ndarray, np.ndarray]:
        out_r, out_n = [], []
        while True:
            if not self.rows.size:
                if self.pos >= self.m:
                    break
                c = min(self._BLOCK, self.m - self.pos)
                with open(self.path, "rb") as fh:
                    fh.seek(8 * self.pos)
                    self.rows = np.fromfile(fh, dtype="<i8", count=c)
                    fh.seek(8 * self.m + 12 * self.pos)
                    self.normals = np.fromfile(fh, dtype="<f4", count=3 * c).reshape(c, 3)
                self.pos += c
            j = int(np.searchsorted(self.rows, end))
            out_r.append(self.rows[:j])
            out_n.append(self.normals[:j])
            self.rows, self.normals = self.rows[j:], self.normals[j:]
            if self.rows.size:
                break
        if not out_r:
            return np.zeros(0, dtype=np.int64), np.zeros((0, 3), dtype=np.float32)
        return np.concatenate(out_r), np.concatenate(out_n)


def _manifest(input_path, method, k, tile_size, options) -> dict:
    import os

    st = os.stat(input_path)
    keep = {key: (str(v) if key == "weights" and v is not None else v) for key, v in options.items()
            if isinstance(v, (str, int, float, bool, type(None)))}
    return {"input": os.path.abspath(input_path), "size": st.st_size, "mtime_ns": st.st_mtime_ns,
            "method": method, "k": k, "tile_size": tile_size, "options": keep, "version": 1}


def _bounds_of(chunks) -> tuple[int, int, int | None, np.ndarray, np.ndarray]:
    """Rows, invalid rows, the first invalid row (or None) and the finite bounds `(3,)` lo,
    hi (float64) of `chunks`."""
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    n = n_bad = 0
    first_bad = None
    for ch in chunks:
        ok = finite_rows(ch.xyz)
        bad = int(ok.size - np.count_nonzero(ok))
        if bad and first_bad is None:
            first_bad = ch.start + int(np.flatnonzero(~ok)[0])
        n_bad += bad
        good = ch.xyz[ok] if bad else ch.xyz
        if good.shape[0]:
            glo, ghi = column_bounds(good)
            np.minimum(lo, glo, out=lo)
            np.maximum(hi, ghi, out=hi)
        n += len(ch)
    return n, n_bad, first_bad, lo, hi


def _check_bounds(path, n, n_bad, first_bad, drop_invalid: bool) -> None:
    from .io import CloudFileError

    if n == 0:
        raise CloudFileError(f"{path}: empty point cloud (0 points)")
    if n_bad and not drop_invalid:
        raise CloudFileError(f"{path}: point {first_bad} has NaN or inf coordinates ({n_bad} such points); "
                             "remove invalid points first")
    if n_bad == n:
        raise ValueError(f"{path}: every point has NaN or inf coordinates")


def _bounds_pass(src, drop_invalid: bool):
    """Pass 1: row count, invalid rows, and the finite bounds `(3,)` lo, hi (float64)."""
    n, n_bad, first_bad, lo, hi = _bounds_of(src.chunks(_FILE_CHUNK, properties=False))
    _check_bounds(src.path, n, n_bad, first_bad, drop_invalid)
    return n, n_bad, lo, hi


def _bucket_records(ch, frame, layout, size: float, fine: int, seen_lo: np.ndarray, seen_hi: np.ndarray):
    """One chunk's valid points as bucket records `(m,)` (input row, internal float32
    coordinates) and their bucket cells `(m,)` int64, sorted by cell (stable: input order
    within a cell). Widens `seen_lo` / `seen_hi` to the chunk's finite bounds."""
    lo, nx, ny = layout
    ok = np.flatnonzero(finite_rows(ch.xyz))
    good = ch.xyz[ok] if ok.size < len(ch) else ch.xyz
    if ok.size:
        glo, ghi = column_bounds(good)
        np.minimum(seen_lo, glo, out=seen_lo)
        np.maximum(seen_hi, ghi, out=seen_hi)
    internal = frame.to_internal(good)
    sub = sub_ids(internal, lo, size, nx, ny, fine)
    order = _stable_argsort(sub)
    rec = np.empty(order.size, dtype=_BUCKET)
    rec["row"] = ch.start + ok[order]
    rec["xyz"] = internal[order]
    return rec, sub[order]


def _cell_runs(rec: np.ndarray, sub: np.ndarray):
    """Records sorted by cell -> per non-empty cell: its id, first record, count, and the
    x-y box `(S, 4)` (x0 x1 y0 y1, float64) of its points."""
    if sub.size == 0:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty, empty, np.zeros((0, 4))
    first = np.concatenate([[0], np.flatnonzero(np.diff(sub)) + 1]).astype(np.int64)
    count = np.diff(np.append(first, sub.size)).astype(np.int64)
    xy = rec["xyz"][:, :2].astype(np.float64)
    boxes = np.stack([np.minimum.reduceat(xy[:, 0], first), np.maximum.reduceat(xy[:, 0], first),
                      np.minimum.reduceat(xy[:, 1], first), np.maximum.reduceat(xy[:, 1], first)], axis=1)
    return sub[first], first, count, boxes


def _reduce_boxes(inverse: np.ndarray, n: int, boxes: np.ndarray) -> np.ndarray:
    """`(n, 4)` union of the x-y boxes `(E, 4)` grouped by `inverse` `(E,)` (ids in [0, n))."""
    out = np.tile([np.inf, -np.inf, np.inf, -np.inf], (n, 1))
    for j, red in ((0, np.minimum), (1, np.maximum), (2, np.minimum), (3, np.maximum)):
        col = out[:, j].copy()
        red.at(col, inverse, boxes[:, j])
        out[:, j] = col
    return out


def _bucket_pass(src, plan_frame, layout, size: float, fine: int, work: str):
    """Pass 2: each valid point appended to its bucket cell's file (input order within a
    file); returns the non-empty tiles, their counts, the non-empty bucket cells, their
    boxes, and the bounds `(lo, hi)` of the points it saw."""
    import os

    os.makedirs(f"{work}/cells", exist_ok=True)
    cells_seen, counts_seen, boxes_seen = [], [], []
    seen_lo, seen_hi = np.full(3, np.inf), np.full(3, -np.inf)
    for ch in src.chunks(_FILE_CHUNK, properties=False):
        rec, sub = _bucket_records(ch, plan_frame, layout, size, fine, seen_lo, seen_hi)
        cells, first, count, boxes = _cell_runs(rec, sub)
        for c, f0, m in zip(cells.tolist(), first.tolist(), count.tolist()):
            with open(f"{work}/cells/{c}.bin", "ab") as fh:
                fh.write(rec[f0:f0 + m].tobytes())
        cells_seen.append(cells)
        counts_seen.append(count)
        boxes_seen.append(boxes)
    all_cells = np.concatenate(cells_seen) if cells_seen else np.zeros(0, dtype=np.int64)
    subs, inverse = np.unique(all_cells, return_inverse=True)
    sub_counts = np.bincount(inverse, weights=np.concatenate(counts_seen) if counts_seen else None,
                             minlength=subs.size).astype(np.int64)
    sub_boxes = _reduce_boxes(inverse, subs.size, np.concatenate(boxes_seen).reshape(-1, 4) if boxes_seen
                              else np.zeros((0, 4)))
    return (*_tiles_of_subs(subs, sub_counts, sub_boxes, layout[2], fine), (seen_lo, seen_hi))


def _tiles_of_subs(subs, sub_counts, sub_boxes, ny: int, fine: int):
    """From the non-empty bucket cells `(S,)` ascending, their counts and boxes `(S, 4)`:
    the non-empty tiles, their counts, the bucket cells, and the tiles' boxes."""
    tile = (subs // (ny * fine) // fine) * ny + (subs % (ny * fine)) // fine
    cells, inverse = np.unique(tile, return_inverse=True)
    return (cells, np.bincount(inverse, weights=sub_counts).astype(np.int64), subs,
            _reduce_boxes(inverse, cells.size, sub_boxes))


# Row ranges (Dask): each worker reads rows [a, b) straight from the input path and writes
# one bucket file, its records sorted by bucket cell (input order within a cell), so a
# tile reads each range file's slices of the cells it needs. At most this many rows a
# range: the range's records are sorted in the worker's memory (20 B a point).
_RANGE_ROWS = 1 << 22


def row_ranges(n: int, workers: int) -> list[tuple[int, int]]:
    """`[(a, b), ...]` covering rows 0..n: at least 2 per worker (for balance), at most
    _RANGE_ROWS rows each."""
    m = max(2 * max(int(workers), 1), -(-int(n) // _RANGE_ROWS), 1)
    m = min(m, max(int(n), 1))
    edges = np.linspace(0, n, m + 1).round().astype(np.int64)
    return [(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:]) if b > a]


def bounds_range(path, a: int, b: int):
    """A task: `_bounds_of` rows [a, b) of the file at `path`."""
    from .io import stream

    src = stream.open_source(path)
    try:
        return _bounds_of(src.chunks(_FILE_CHUNK, properties=False, start=a, stop=b))
    finally:
        src.close()


def bucket_range(path, r: int, a: int, b: int, center, scale: float, layout, size: float, fine: int, work: str):
    """A task: rows [a, b) of the file at `path` bucketed into `work/cells/range{r}.bin`
    (the records sorted by bucket cell, stable). Returns the range's non-empty bucket
    cells `(S_r,)` ascending, their counts, boxes `(S_r, 4)`, and the bounds `(lo, hi)`
    of the points it saw."""
    import os

    from ._validate import Frame
    from .io import stream

    frame = Frame(np.asarray(center, dtype=np.float64), float(scale))
    seen_lo, seen_hi = np.full(3, np.inf), np.full(3, -np.inf)
    recs, subs = [], []
    src = stream.open_source(path)
    try:
        for ch in src.chunks(_FILE_CHUNK, properties=False, start=a, stop=b):
            rec, sub = _bucket_records(ch, frame, layout, size, fine, seen_lo, seen_hi)
            recs.append(rec)
            subs.append(sub)
    finally:
        src.close()
    rec = np.concatenate(recs) if recs else np.zeros(0, dtype=_BUCKET)
    sub = np.concatenate(subs) if subs else np.zeros(0, dtype=np.int64)
    del recs, subs
    order = _stable_argsort(sub)  # the chunks are each sorted; stable keeps input order within a cell
    rec, sub = rec[order], sub[order]
    os.makedirs(f"{work}/cells", exist_ok=True)
    path_r = f"{work}/cells/range{int(r)}.bin"
    with open(path_r + ".tmp", "wb") as fh:
        fh.write(rec.tobytes())
    os.replace(path_r + ".tmp", path_r)
    cells, _, count, boxes = _cell_runs(rec, sub)
    return cells, count, boxes, (seen_lo, seen_hi)


def _merge_ranges(results, ny: int, fine: int):
    """The driver's side of `bucket_range`: the tiles (as `_bucket_pass` returns them),
    the seen bounds, and the plan's `ranges` table `(E, 4)` int64 (range, bucket cell,
    first record, count), one row per non-empty (range, cell), by range then cell."""
    table = []
    for r, (subs_r, counts_r, _, _) in enumerate(results):
        starts = np.concatenate([[0], np.cumsum(counts_r)[:-1]]).astype(np.int64) if counts_r.size else counts_r
        table.append(np.stack([np.full(subs_r.size, r, dtype=np.int64), subs_r, starts, counts_r], axis=1))
    table = np.concatenate(table).astype(np.int64).reshape(-1, 4)
    subs, inverse = np.unique(table[:, 1], return_inverse=True)
    sub_counts = np.bincount(inverse, weights=table[:, 3], minlength=subs.size).astype(np.int64)
    sub_boxes = _reduce_boxes(inverse, subs.size, np.concatenate([res[2] for res in results]).reshape(-1, 4))
    seen_lo = np.min([res[3][0] for res in results], axis=0)
    seen_hi = np.max([res[3][1] for res in results], axis=0)
    return (*_tiles_of_subs(subs, sub_counts, sub_boxes, ny, fine), (seen_lo, seen_hi)), table


def _n_workers(client) -> int:
    try:
        return max(len(client.scheduler_info().get("workers", {})), 1)
    except Exception:  # noqa: BLE001 -- only sizes the ranges
        return 1


def _bounds_on(client, path, ranges, drop_invalid: bool):
    """`_bounds_pass` as one task per row range."""
    import os

    from .distributed import map_tasks

    # Absolute: a worker's working folder need not be the driver's.
    parts = map_tasks(client, bounds_range, [(os.path.abspath(path), a, b) for a, b in ranges],
                      what=f"{path}: reading rows")
    n = sum(p[0] for p in parts)
    n_bad = sum(p[1] for p in parts)
    first_bad = next((p[2] for p in parts if p[2] is not None), None)
    lo = np.min([p[3] for p in parts], axis=0)
    hi = np.max([p[4] for p in parts], axis=0)
    _check_bounds(path, n, n_bad, first_bad, drop_invalid)
    return n, n_bad, lo, hi


def _fineness(points_per_tile: float) -> int:
    """Bucket cells per tile edge: 8 for large tiles, fewer where a bucket would hold
    fewer than ~16k points (many small files)."""
    f = 8
    while f > 1 and points_per_tile / (f * f) < 16384:
        f //= 2
    return f


def estimate_normals_file(
    input_path,
    output_path,
    method: str = "sne",
    k: int | None = None,
    *,
    tile_size: float | None = None,
    memory_limit=None,
    drop_invalid: bool = False,
    client=None,
    resume=None,
    progress: Callable[[TileReport], None] | None = None,
    log: Callable[[str], None] | None = None,
    orient: str | None = None,
    viewpoint=None,
    sensor_fields=None,
    orient_k: int | None = None,
    thin_walls: bool = True,
    **options,
) -> dict:
    """Normals for a point cloud file, written to `output_path`, in tiles when it is large
    (see the section comment above and `sne.api.estimate_normals_file`)."""
    import os
    import shutil
    import tempfile

    from . import io as sio
    from ._atomic import atomic_write
    from ._validate import Frame
    from .api import METHODS
    from .io import stream

    t_start = time.perf_counter()
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    if method == "sne" and k is not None:
        raise ValueError("k is not used by method 'sne' (the model fixes its patch size and graph k)")
    if options.get("query_indices") is not None:
        raise ValueError("query_indices is not supported for files; use sne.estimate_normals")
    options.pop("query_indices", None)
    options.pop("return_info", None)
    if tile_size is not None:
        tile_size = check_tile_size(tile_size)
    limit = parse_memory(memory_limit) if memory_limit is not None else default_memory_limit()
    say = log or (lambda text: None)
    model = options.pop("model", None)
    if client is not None and model is not None:
        raise ValueError("with client=, pass weights= (a path every worker can read), not model=")
    if client is not None and isinstance(options.get("weights"), (str, os.PathLike)):
        options["weights"] = os.path.abspath(options["weights"])  # the workers' folder may differ
    if method == "sne" and model is None:
        from .distributed import cached_model
        from .predict import _check_device

        model = cached_model(options.get("weights"), options.get("device", "cpu"))  # a bad file fails now
        _check_device(options.get("device", "cpu"))
    threads = options.get("threads")
    check_int(threads, "threads", allow_none=True)

    if orient not in (None, "viewpoint", "mst", "auto"):
        raise ValueError(f"orient: expected None, 'auto', 'mst' or 'viewpoint', got {orient!r}")
    if orient is None and (viewpoint is not None or sensor_fields is not None):
        raise ValueError("viewpoint and sensor_fields apply with orient='viewpoint' or 'auto' only")
    if orient == "mst" and (viewpoint is not None or sensor_fields is not None):
        raise ValueError("viewpoint and sensor_fields are not used by orient='mst' (use 'viewpoint' or 'auto')")
    if orient in (None, "viewpoint") and (orient_k is not None or thin_walls is not True):
        raise ValueError("orient_k and thin_walls apply with orient='mst' or 'auto' only")
    if orient_k is not None:
        check_int(orient_k, "orient_k")
    if not isinstance(thin_walls, (bool, np.bool_)):
        raise TypeError(f"thin_walls: expected True or False, got {thin_walls!r}")
    if viewpoint is not None and sensor_fields is not None:
        raise ValueError("give viewpoint= or sensor_fields=, not both")
    if viewpoint is not None:
        from .orient import _check_viewpoint

        # one position; per-point positions come from the file's own fields (sensor_fields)
        if np.shape(viewpoint) != (3,):
            raise ValueError(f"viewpoint: expected one sensor position (3,), got shape {np.shape(viewpoint)}; "
                             "per-point positions are read from the file (sensor_fields=)")
        viewpoint = _check_viewpoint(viewpoint, 0)

    src = stream.open_source(input_path)
    try:
        sensor = None
        if orient in ("viewpoint", "auto"):
            sensor = viewpoint if viewpoint is not None else _file_sensor(src, input_path, sensor_fields)
            if sensor is None and orient == "viewpoint":
                from .io.sensor import SENSOR_PREFIXES

                raise ValueError(f"orient='viewpoint': {input_path} has no sensor position fields (looked for "
                                 f"{', '.join(p + '_x' for p in SENSOR_PREFIXES)}, ...); pass viewpoint= (X, Y, Z) "
                                 "or sensor_fields= (three property names)")
        # auto without a sensor position, and mst: the k-NN graph's spanning forest
        graph = None
        if orient is not None and sensor is None:
            from .orient_tiles import OrientSpec, sample_points_for

            graph = OrientSpec(orient, orient_k, method != "pca", bool(thin_walls),
                               sample_points_for(limit, _BASE_BYTES[method]))
        file_bytes = os.path.getsize(input_path)
        tiled = tile_size is not None or client is not None or resume is not None
        if not tiled and whole_cloud_bytes(src.size_hint(), method, file_bytes, graph is not None) <= limit:
            cloud = getattr(src, "cloud", None)  # read whole already (formats without a chunked reader)
            if cloud is not None and not drop_invalid and not np.isfinite(cloud.points).all():
                cloud = None  # read again, so that the reader's own error names the first bad point
            src.close()
            return _whole_file(input_path, output_path, method, k, drop_invalid, model, options, t_start, cloud,
                               sensor, graph)

        work_made, work = False, None
        if resume is not None:
            work = os.path.abspath(os.fspath(resume))
            os.makedirs(work, exist_ok=True)
        try:
            manifest = _manifest(input_path, method, k, tile_size, options)
            plan = _load_plan(work, manifest) if work else None
            ranges = None
            if plan is None:
                # LAS states its bounds (and cannot hold NaN): no bounds pass. The claim is
                # checked by the bucketing pass, and if it was wrong the points are bucketed
                # again in the frame of their true bounds (the in-memory run's frame).
                claimed = src.header_bounds()
                # On Dask, a file that can be read from any row is read by the workers, a
                # row range each; the driver only merges their summaries.
                ranges = (row_ranges(src.n, _n_workers(client))
                          if client is not None and src.ranged and src.n is not None else None)
                if claimed is None:
                    say(f"reading {input_path} (bounds)")
                    if ranges is None:
                        n, n_bad, lo, hi = _bounds_pass(src, drop_invalid)
                    else:
                        n, n_bad, lo, hi = _bounds_on(client, input_path, ranges, drop_invalid)
                else:
                    n, n_bad, (lo, hi) = int(src.n), 0, claimed
                if work is None:
                    parent = os.path.dirname(os.path.abspath(output_path))
                    work = tempfile.mkdtemp(prefix=f".{os.path.basename(output_path)}.sne-tiles-", dir=parent)
                    work_made = True
                asked_tile_size = tile_size
                for _ in range(2):
                    frame = Frame.fit(np.stack([lo, hi]))
                    tile_size = asked_tile_size
                    if tile_size is None:
                        area = float(max(hi[0] - lo[0], 1e-300) * max(hi[1] - lo[1], 1e-300))
                        per_tile = tile_points_for(limit, method, graph is not None)
                        tile_size = max(math.sqrt(area * per_tile / max(n - n_bad, 1)), frame.scale * 2.0**-20)
                    size = tile_size / frame.scale
                    ilo, ihi = frame.to_internal(lo[None]), frame.to_internal(hi[None])
                    layout = grid_layout(ilo[0, :2], ihi[0, :2], size)
                    for sub in ("cells", "parts"):
                        shutil.rmtree(os.path.join(work, sub), ignore_errors=True)
                    say(f"bucketing {n - n_bad:,} points into {size * frame.scale:.4g}-wide tiles")
                    area = float(max(hi[0] - lo[0], tile_size) * max(hi[1] - lo[1], tile_size))
                    fine = _fineness((n - n_bad) * tile_size**2 / area)
                    if ranges is None:
                        cells, counts, subs, boxes, seen = _bucket_pass(src, frame, layout, size, fine, work)
                        table = None
                    else:
                        from .distributed import map_tasks

                        results = map_tasks(client, bucket_range, [
                            (os.path.abspath(input_path), r, a, b, frame.center, frame.scale, layout, size, fine,
                             work) for r, (a, b) in enumerate(ranges)], what=f"{input_path}: bucketing rows")
                        (cells, counts, subs, boxes, seen), table = _merge_ranges(results, layout[2], fine)
                    if np.array_equal(seen[0], lo) and np.array_equal(seen[1], hi):
                        break
                    if claimed is None:  # pragma: no cover - the bounds pass saw the same points
                        raise RuntimeError(f"{input_path}: the input changed while it was read")
                    lo, hi, claimed = seen[0], seen[1], None
                plan = _make_plan(work, frame, layout, size, cells, counts, fine, subs, boxes, n - n_bad, method, k,
                                  options, model, table)
                _save_plan(work, manifest, plan, n, n_bad, lo, hi)
            else:
                say(f"resuming from {work}")
            os.makedirs(f"{work}/parts", exist_ok=True)
            meta = _plan_meta(work)
            n, n_bad, lo, hi = meta["n"], meta["n_invalid"], np.array(meta["lo"]), np.array(meta["hi"])
            if n_bad and sio.ext_of(output_path) in (".las", ".laz"):
                raise ValueError(f"{output_path}: LAS cannot store the {n_bad} point(s) with NaN/inf coordinates "
                                 "that drop_invalid keeps in place; write .ply, .pcd, .xyz, .npy or .normals")
            info = _run_tiles(plan, client, model, threads, progress)
            part_file = plan.part_file
            if graph is not None:
                from .orient_tiles import orient_tiles, oriented_file

                info.update(orient_tiles(plan, graph, client, threads, say))
                part_file = lambda t: oriented_file(plan.work, t)  # noqa: E731
            say(f"writing {output_path}")
            with atomic_write(output_path, "wb") as fh:
                writer = stream.open_writer(output_path, fh, src, n, lo, hi)
                readers = [_PartReader(part_file(t), plan.counts[t]) for t in range(len(plan.cells))]
                for ch in src.chunks(_FILE_CHUNK, properties=True):
                    end = ch.start + len(ch)
                    normals = np.full((len(ch), 3), np.nan, dtype=np.float32)
                    filled = 0
                    for r in readers:
                        rows, nrm = r.take_below(end)
                        normals[rows - ch.start] = nrm
                        filled += rows.size
                    if filled != np.count_nonzero(finite_rows(ch.xyz)):  # the input changed?
                        raise RuntimeError(f"{input_path}: rows {ch.start}..{end - 1} do not match the tiles")
                    if sensor is not None:
                        normals = _towards_sensor(input_path, ch.xyz, normals, sensor, ch.props, ch.start)
                    writer.write(ch, normals)
                writer.close()
            if resume is not None:
                _remove_work(work, keep_folder=True)
            info.update(n_points=n, n_valid=n - n_bad, n_invalid=n_bad, tile_size=float(plan.size * plan.scale),
                        tiled=True, streamed=src.streamed, method=method, seconds=time.perf_counter() - t_start,
                        row_ranges=0 if ranges is None else len(ranges))
            if method == "sne":
                info["mode"] = options.get("mode", "cover")
            if sensor is not None:
                info["orient"] = "viewpoint"
            return info
        finally:
            if work_made:
                shutil.rmtree(work, ignore_errors=True)
    finally:
        src.close()


def _file_sensor(src, path, fields):
    """The names `(3,)` of `src`'s per-point sensor position properties (`fields`, checked, or
    the common names of `sne.io.sensor`), or None when it has none; a .pcd's VIEWPOINT
    header (not the default origin) as a `(3,)` position."""
    from .io._common import Cloud
    from .io.sensor import pcd_viewpoint, sensor_positions

    first = next(iter(src.chunks(1, properties=True)), None)
    if first is not None:
        try:
            found = sensor_positions(Cloud(points=first.xyz, properties=first.props), fields)
        except ValueError as exc:
            raise ValueError(f"{path}: {exc}") from None
        if found is not None:
            return found[1]
    return pcd_viewpoint(src.meta) if fields is None else None


def _towards_sensor(path, xyz: np.ndarray, normals: np.ndarray, sensor, props: dict, start: int) -> np.ndarray:
    """`normals` `(m, 3)` float32 (NaN rows: points left out) turned towards the sensor: a
    `(3,)` position, or the names of the per-point position properties in `props`. The
    rule of `sne.orient_normals(method="viewpoint")`, on the file's float64 coordinates."""
    from .orient import _towards_viewpoint

    if isinstance(sensor, np.ndarray):
        position = sensor
    else:
        pos = np.column_stack([np.asarray(props[name], dtype=np.float64) for name in sensor])
        bad = finite_rows(normals) & ~finite_rows(pos)
        if bad.any():
            raise ValueError(f"{path}: sensor position fields {' '.join(map(str, sensor))} are NaN/inf at "
                             f"{int(np.count_nonzero(bad))} point(s) of rows {start}..{start + len(xyz) - 1} "
                             f"(first at row {start + int(np.argmax(bad))})")
        position = pos
    sign, _ = _towards_viewpoint(xyz, normals.astype(np.float64), position)  # NaN rows keep +1 and stay NaN
    return normals * sign.astype(np.float32)[:, None]


def _whole_file(input_path, output_path, method, k, drop_invalid, model, options, t_start, cloud=None,
                sensor=None, graph=None) -> dict:
    """A cloud that fits the budget: read whole, estimate, write (as `sne estimate` always did)."""
    from . import io as sio
    from .api import estimate_normals

    if cloud is None:
        cloud = sio.read_cloud(input_path, allow_invalid=drop_invalid)
    opts = dict(options)
    if method == "sne":
        opts.pop("weights", None)
        opts["model"] = model
    normals, info = estimate_normals(cloud.points, method=method, k=k, drop_invalid=drop_invalid,
                                     return_info=True, **opts)
    if info.get("n_invalid") and sio.ext_of(output_path) in (".las", ".laz"):
        raise ValueError(f"{output_path}: LAS cannot store the {info['n_invalid']} point(s) with NaN/inf coordinates "
                         "that drop_invalid keeps in place; write .ply, .pcd, .xyz, .npy or .normals")
    if sensor is not None:
        normals = _towards_sensor(input_path, cloud.points, np.asarray(normals, dtype=np.float32), sensor,
                                  cloud.properties, 0)
        info["orient"] = "viewpoint"
    if graph is not None:
        from .orient import orient_normals
        from .orient_tiles import _orient_kwargs

        normals = orient_normals(cloud.points, normals, method=graph.method,
                                 **_orient_kwargs(graph, options.get("threads") or -1))
        info["orient"] = graph.method
    sio.write_cloud(output_path, cloud.points, normals, like=cloud)
    info = {key: v for key, v in info.items() if key != "status"}
    info.update(tiled=False, streamed=False, n_tiles=1, seconds=time.perf_counter() - t_start)
    return info


def _make_plan(work, frame, layout, size, cells, counts, fine, subs, boxes, n_valid, method, k, options,
               model, ranges=None) -> TilePlan:
    radius = None
    if method == "sne":
        from .predict import MIN_POINTS

        reach_k = int(model.config.patch_size)
        need = MIN_POINTS
    else:
        from .classical import DEFAULT_K

        r = options.get("radius")
        kk = k if k is not None else (DEFAULT_K if r is None else None)
        if kk is not None:
            kk = check_int(kk, "k", lo=3)
        if r is not None:
            r = float(r)
            if not (math.isfinite(r) and r > 0):
                raise ValueError(f"radius must be a finite number > 0, got {r}")
            radius = r / frame.scale
        reach_k, need = min(kk or 0, n_valid), 3
    opts = {key: v for key, v in options.items() if key != "model"}
    return TilePlan(str(work), np.asarray(frame.center, dtype=np.float64), float(frame.scale),
                    np.asarray(layout[0], dtype=np.float64), float(size), int(layout[1]), int(layout[2]),
                    cells, counts, int(fine), subs, boxes, int(n_valid), method, k, reach_k, radius, need, opts,
                    ranges)


def _save_plan(work, manifest, plan: TilePlan, n, n_bad, lo, hi) -> None:
    import json
    import os

    extra = {} if plan.ranges is None else {"ranges": plan.ranges}
    np.savez(f"{work}/plan.npz", cells=plan.cells, counts=plan.counts, subs=plan.subs, boxes=plan.boxes,
             center=plan.center, lo=plan.lo, **extra)
    meta = dict(manifest, n=int(n), n_invalid=int(n_bad), lo=[float(v) for v in lo], hi=[float(v) for v in hi],
                scale=plan.scale, fine=plan.fine, grid_size=plan.size, nx=plan.nx, ny=plan.ny, n_valid=plan.n_valid,
                reach_k=plan.reach_k, radius=plan.radius, need=plan.need)
    with open(f"{work}/{_MANIFEST}.tmp", "w") as fh:
        json.dump(meta, fh)
    os.replace(f"{work}/{_MANIFEST}.tmp", f"{work}/{_MANIFEST}")  # last: the buckets are complete


def _plan_meta(work) -> dict:
    import json

    with open(f"{work}/{_MANIFEST}") as fh:
        return json.load(fh)


def _load_plan(work, manifest) -> TilePlan | None:
    """The plan saved in `work` (a --resume folder) when it is for the same input and options."""
    import os

    if not os.path.exists(f"{work}/{_MANIFEST}"):
        return None
    meta = _plan_meta(work)
    differ = [key for key, v in manifest.items() if meta.get(key) != v]
    if differ:
        raise ValueError(f"{work}: holds a run for another input or other options ({', '.join(differ)} differ); "
                         "remove it or pick another folder")
    z = np.load(f"{work}/plan.npz")
    opts = dict(meta["options"])
    return TilePlan(str(work), z["center"], float(meta["scale"]), z["lo"], float(meta["grid_size"]), int(meta["nx"]),
                    int(meta["ny"]), z["cells"], z["counts"], int(meta["fine"]), z["subs"], z["boxes"],
                    int(meta["n_valid"]), meta["method"], meta["k"],
                    int(meta["reach_k"]), meta["radius"], int(meta["need"]), opts,
                    z["ranges"] if "ranges" in z.files else None)


def _remove_work(work, keep_folder: bool) -> None:
    import os
    import shutil

    for sub in ("cells", "parts", "oriented"):
        shutil.rmtree(os.path.join(work, sub), ignore_errors=True)
    for name in (_MANIFEST, "plan.npz"):
        try:
            os.unlink(os.path.join(work, name))
        except FileNotFoundError:
            pass
    if not keep_folder:
        os.rmdir(work)
    else:
        try:
            os.rmdir(work)
        except OSError:
            pass


def _run_tiles(plan: TilePlan, client, model, threads, progress) -> dict:
    """Every tile without a part file yet, here or on `client`; saves each as it comes."""
    import os

    n_tiles = len(plan.cells)
    todo = [t for t in range(n_tiles) if not os.path.exists(plan.part_file(t))]
    done_pts = int(plan.counts.sum() - plan.counts[todo].sum()) if todo else int(plan.counts.sum())
    stats = {"halo_max": 0.0, "halo_points": 0, "n_patches": 0, "n_tiles": n_tiles, "tiles_resumed": n_tiles - len(todo)}
    number = stats["tiles_resumed"]

    def take(res: TileResult):
        nonlocal number, done_pts
        save_part(plan.part_file(res.t), res.rows, res.normals)
        number += 1
        done_pts += int(res.rows.size)
        stats["halo_max"] = max(stats["halo_max"], res.halo)
        stats["halo_points"] += res.n_halo
        stats["n_patches"] += res.n_patches
        if progress is not None:
            cell = int(plan.cells[res.t])
            progress(TileReport(number, n_tiles, (cell // plan.ny, cell % plan.ny), int(res.rows.size), res.n_halo,
                                res.halo, done_pts, plan.n_valid, res.seconds))

    if client is not None:
        from .distributed import run_tiles

        run_tiles(client, plan, todo, take)
    else:
        for t in todo:
            try:
                res = run_tile(plan, t, threads, model)
            except (KeyboardInterrupt, MemoryError):
                raise
            except Exception as exc:  # noqa: BLE001 -- named by tile, one line
                raise TileError(f"tile {t + 1}/{n_tiles} {_cell_name(plan, t)}: {exc}") from exc
            take(res)
    return stats


def _cell_name(plan: TilePlan, t: int) -> str:
    cell = int(plan.cells[t])
    return f"(column {cell // plan.ny}, row {cell % plan.ny})"
