"""A virtual range scanner: scanner-like point clouds of meshes and analytic shapes.

`scan(source, n_points, rng)` ray-casts the source from several viewpoints and returns
exactly `n_points` points with ground-truth normals and a per-point flag. It is the
`"scan"` variant of `sne.data.sampling.make_variant` (training) and the `scan` category of
`sne make-benchmark`.

The sensor model (all lengths relative to the source's bounding-box diagonal D, so a
mesh in millimetres and a normalised shape scan alike):

* **Viewpoints**: `views` scanners on random directions around the bounding-box
  centre, each at `distance` x D from it, looking at the centre. Occlusion comes from
  the closest hit, so each view sees only its side; overlaps where views meet get the
  sum of their densities (**mixed density**), and each view's point budget is scaled by
  its own `view_density` factor, so views differ in density too.
* **Angular grid**: each view sweeps scan lines of constant elevation; within a line,
  rays are `delta` apart in azimuth, and the lines are `line_ratio` x `delta` apart, so
  points are `line_ratio` times denser **along** a scan line than **across** the lines
  (the line direction is rolled at random per view). `delta` is set from a coarse pilot
  pass so the scan yields slightly more than `n_points` points; a uniform random
  subset of exactly `n_points` is kept (this keeps the relative density).
* **Depth noise** along the ray: Gaussian with sigma = `noise` x range / max(cos
  theta, 0.25), theta the incidence angle (ray vs surface normal): it grows linearly
  with range and as 1/cos theta towards grazing incidence. `noise` is drawn per scan.
* **Dropout at grazing angles**: a return survives with probability falling linearly
  in cos theta from 1 at `grazing[0]` degrees to 0 at `grazing[1]` degrees.
* **Mixed pixels** at silhouettes: where a ray's grid neighbour sees a much farther
  surface (or nothing), the ray returns, with probability `mixed`, a range between
  its own hit and the neighbour's (nothing behind: up to 0.05 D behind the edge).
  Flag `MIXED`.
* **Outliers**: a fraction `outliers` of the points are spurious returns on a kept
  ray, at 0.3-0.95 of the hit's range (in front, 70 %) or 1.05-1.4 of it (behind).
  Flag `OUTLIER`.

Ground truth: the unit face normal of the hit triangle (right-hand winding) for
meshes. Analytic shapes (`sne.data.shapes`) are ray-cast against a fine triangulation and
each hit is then projected onto the exact surface (Newton steps on
`sne.data.shapes.implicit`), with the exact normal there, so a scan of a sphere lies on the
sphere, not on its facets. Polyhedral shapes (box, octahedron, tetrahedron, l_block,
steps) are triangulated exactly and keep face normals. **Outliers and mixed pixels
carry the normal of the surface their ray hit** (a defined unit vector for every row),
but they are not on that surface: evaluation excludes them from the `.pidx` queries,
as evaluation protocols usually do.

Speed: see "Virtual scanner" in bench/RESULTS.md.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from functools import cache, lru_cache
from pathlib import Path
from typing import NamedTuple

import numpy as np

from .. import _core
from .._validate import check_int, resolve_workers
from . import shapes

__all__ = ["DEFAULTS", "MIXED", "OUTLIER", "SURFACE", "RayHits", "RayMesh", "Scan", "ScanTarget",
           "analytic_mesh", "prepare", "scan"]

#: Per-point flags of a `Scan`.
SURFACE, OUTLIER, MIXED = 0, 1, 2

#: Default sensor parameters (see the module doc). A pair is a range drawn per scan
#: (per view for `distance` and `view_density`); `noise` and `view_density` are drawn
#: log-uniformly, the others uniformly; a single number fixes the value.
DEFAULTS = {
    "views": (3, 6),  # integers, inclusive
    "distance": (1.0, 2.5),  # x D, from the bounding-box centre
    "line_ratio": (1.5, 4.0),  # spacing across scan lines / along a line
    "view_density": (0.5, 2.0),  # relative point budget of each view
    # depth sigma / range at normal incidence: at 1.5 D, 1.5e-4 to 3e-3 D (x1-4 with incidence),
    # i.e. from below PCPNet's low level to about its medium one
    "noise": (1e-4, 2e-3),
    "grazing": (70.0, 85.0),  # degrees: dropout ramp (start, all dropped); None: no dropout
    "mixed": 0.3,  # probability that a silhouette ray returns a mixed pixel
    "outliers": 0.005,  # fraction of the points
}

_PILOT = 40  # pilot grid side per view
_OVERSHOOT = 1.12  # aim for this many times the needed surface points
_MAX_RAYS_PER_POINT = 60
_VIEW_ATTEMPTS = 5  # view draws before a scan gives up on a barely visible mesh


# --------------------------------------------------------------------------- ray casting
class RayHits(NamedTuple):
    """Closest hits of R rays: `t (R,)` float64 (inf: miss), `triangle (R,)` int64 (-1: miss),
    `bary (R, 2)` float64 (u, v): hit = (1-u-v) a + u b + v c of the triangle."""

    t: np.ndarray
    triangle: np.ndarray
    bary: np.ndarray


class RayMesh:
    """A triangle mesh prepared for closest-hit ray casting (a BVH in the compiled core).

    vertices `(V, 3)` finite reals, faces `(F, 3)` integer indices into them (F >= 1).
    The BVH keeps its own float64 copy. `face_normals` `(F, 3)` float64 are unit
    (right-hand winding), zero rows for zero-area faces (which are never hit).
    """

    def __init__(self, vertices, faces, leaf_size: int = 4):
        v = np.asarray(vertices)
        f = np.asarray(faces)
        if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0 or not np.issubdtype(v.dtype, np.number):
            raise ValueError(f"vertices: expected shape (V, 3) of numbers with V >= 1, got {v.shape}")
        v = np.ascontiguousarray(v, dtype=np.float64)
        if not np.isfinite(v).all():
            raise ValueError("vertices: contains NaN or inf")
        if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
            raise ValueError(f"faces: expected shape (F, 3) with F >= 1, got {f.shape}")
        if not np.issubdtype(f.dtype, np.integer):
            raise TypeError(f"faces: expected integer indices, got {f.dtype}")
        if f.min() < 0 or f.max() >= len(v):
            raise ValueError(f"faces: indices must lie in [0, {len(v)}), got [{f.min()}, {f.max()}]")
        f = np.ascontiguousarray(f, dtype=np.int64)
        leaf_size = check_int(leaf_size, "leaf_size")
        self.vertices, self.faces = v, f
        cross = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        norm = np.linalg.norm(cross, axis=1)
        scale = float(np.ptp(v, axis=0).max())
        ok = norm > (1e-12 * scale) ** 2
        self.face_normals = np.zeros_like(cross)
        self.face_normals[ok] = cross[ok] / norm[ok, None]
        # Zero-area faces are left out of the tree: their hits would have no normal.
        self._ids = np.flatnonzero(ok)
        if len(self._ids) == 0:
            raise ValueError("faces: every triangle has zero area")
        self._bvh = _core.TriangleBVH(v, f[self._ids], leaf_size)
        lo, hi = v[f.ravel()].min(axis=0), v[f.ravel()].max(axis=0)
        self.center = (lo + hi) / 2
        self.diagonal = float(np.linalg.norm(hi - lo))

    @property
    def n_triangles(self) -> int:
        return len(self.faces)

    def intersect(self, origins, directions, t_min: float = 0.0, t_max: float = np.inf,
                  workers: int = -1) -> RayHits:
        """Closest hit of each ray origin + t direction with t_min < t <= t_max.

        origins `(R, 3)` or `(3,)` (shared), directions `(R, 3)` (any non-zero length; t is
        in units of it). Returns `RayHits`; `triangle` indexes `faces`.
        """
        d = np.asarray(directions, dtype=np.float64)
        if d.ndim != 2 or d.shape[1] != 3:
            raise ValueError(f"directions: expected shape (R, 3), got {d.shape}")
        o = np.asarray(origins, dtype=np.float64)
        if o.shape == (3,):
            o = np.broadcast_to(o, d.shape)
        if o.shape != d.shape:
            raise ValueError(f"origins: expected shape (3,) or {d.shape} like directions, got {o.shape}")
        if not (np.isfinite(o).all() and np.isfinite(d).all()):
            raise ValueError("origins and directions must be finite")
        if not (np.isfinite(t_min) and t_min >= 0 and t_max >= t_min):
            raise ValueError(f"t_min, t_max: expected 0 <= t_min <= t_max, t_min finite, got {t_min}, {t_max}")
        t, tri, bary = self._bvh.intersect(np.ascontiguousarray(o), np.ascontiguousarray(d), float(t_min),
                                           float(t_max), resolve_workers(workers))
        hit = tri >= 0
        tri[hit] = self._ids[tri[hit]]
        return RayHits(t, tri, bary)


# --------------------------------------------------------------------------- analytic shapes
def _grid_faces(rows: int, cols: int, offset: int = 0, wrap_cols: bool = False, wrap_rows: bool = False):
    """Two triangles per cell of a rows x cols vertex grid (row-major), optionally periodic."""
    r_end = rows if wrap_rows else rows - 1
    c_end = cols if wrap_cols else cols - 1
    i, j = np.meshgrid(np.arange(r_end), np.arange(c_end), indexing="ij")
    i, j = i.ravel(), j.ravel()
    i1, j1 = (i + 1) % rows, (j + 1) % cols
    a, b, c, d = i * cols + j, i * cols + j1, i1 * cols + j1, i1 * cols + j
    return np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)]) + offset


def _rounded_box_mesh(e, rr, spacing):
    """Points at distance rr from the box [-e, e] (sphere: e = 0; capsule: e = (0, 0, h/2)),
    mapped from a grid on the faces of the box [-(e+rr), e+rr]."""
    e = np.asarray(e, dtype=np.float64)
    big = e + rr
    verts, faces = [], []
    for a in range(3):
        b, c = [k for k in range(3) if k != a]
        nb = max(4, 2 * int(np.ceil(big[b] / spacing)))
        nc = max(4, 2 * int(np.ceil(big[c] / spacing)))
        gb, gc = np.meshgrid(np.linspace(-big[b], big[b], nb + 1), np.linspace(-big[c], big[c], nc + 1),
                             indexing="ij")
        for sign in (-1.0, 1.0):
            p = np.zeros((gb.size, 3))
            p[:, a], p[:, b], p[:, c] = sign * big[a], gb.ravel(), gc.ravel()
            faces.append(_grid_faces(nb + 1, nc + 1, sum(len(x) for x in verts)))
            verts.append(p)
    p = np.concatenate(verts)
    q = np.clip(p, -e, e)
    d = p - q
    return q + rr * d / np.linalg.norm(d, axis=1, keepdims=True), np.concatenate(faces)


def _disc_mesh(radius, z, n_theta, n_rings, offset):
    """Polar grid of a disc at height z: centre vertex + n_rings rings of n_theta vertices."""
    th = np.linspace(0, 2 * np.pi, n_theta, endpoint=False)
    rad = radius * np.arange(1, n_rings + 1) / n_rings
    ring = np.stack([np.outer(rad, np.cos(th)).ravel(), np.outer(rad, np.sin(th)).ravel(),
                     np.full(rad.size * n_theta, z)], 1)
    v = np.concatenate([[[0.0, 0.0, z]], ring])
    j = np.arange(n_theta)
    fan = np.stack([np.zeros(n_theta, np.int64), 1 + j, 1 + (j + 1) % n_theta], 1)
    rest = _grid_faces(n_rings, n_theta, 1, wrap_cols=True)
    return v, np.concatenate([fan, rest]) + offset


def _natural_mesh(name: str, spacing: float):
    """(vertices, faces, exact) of shape `name` in its natural coordinates (see sne.data.shapes;
    the tests check every vertex lies on `sne.data.shapes.implicit`'s zero set)."""
    if name == "sphere":
        return (*_rounded_box_mesh((0, 0, 0), 1.0, spacing), False)
    if name == "ellipsoid":
        v, f = _rounded_box_mesh((0, 0, 0), 1.0, 1.4 * spacing)  # the x0.45 axis makes it finer
        return v * np.array([1.0, 0.7, 0.45]), f, False
    if name == "capsule":
        return (*_rounded_box_mesh((0, 0, 0.5), 0.5, spacing), False)
    if name == "rounded_box":
        return (*_rounded_box_mesh((0.38, 0.23, 0.13), 0.12, spacing), False)
    if name == "torus":
        R, r = 1.0, 0.35
        nu = 4 * int(np.ceil(2 * np.pi * (R + r) / spacing / 4))
        nv = 4 * int(np.ceil(2 * np.pi * r / spacing / 4))
        t, ph = np.meshgrid(np.linspace(0, 2 * np.pi, nu, endpoint=False),
                            np.linspace(0, 2 * np.pi, nv, endpoint=False), indexing="ij")
        v = np.stack([(R + r * np.cos(ph)) * np.cos(t), (R + r * np.cos(ph)) * np.sin(t), r * np.sin(ph)], -1)
        return v.reshape(-1, 3), _grid_faces(nu, nv, wrap_cols=True, wrap_rows=True), False
    if name == "sine_sheet":
        A, fx, fy, L = 0.25, 2.0, 3.0, 1.5
        n = int(np.ceil(2 * L / spacing)) + 1
        x, y = np.meshgrid(np.linspace(-L, L, n), np.linspace(-L, L, n), indexing="ij")
        v = np.stack([x, y, A * np.sin(fx * x) * np.sin(fy * y)], -1).reshape(-1, 3)
        return v, _grid_faces(n, n), False
    if name == "cylinder":
        r, h = 0.5, 1.5
        nt = 4 * int(np.ceil(2 * np.pi * r / spacing / 4))
        nz = int(np.ceil(h / spacing)) + 1
        t, z = np.meshgrid(np.linspace(0, 2 * np.pi, nt, endpoint=False), np.linspace(-h / 2, h / 2, nz),
                           indexing="ij")
        side = np.stack([r * np.cos(t), r * np.sin(t), z], -1).reshape(-1, 3)
        fs = _grid_faces(nt, nz, wrap_rows=True)
        nr = int(np.ceil(r / spacing))
        top, ft = _disc_mesh(r, h / 2, nt, nr, len(side))
        bot, fb = _disc_mesh(r, -h / 2, nt, nr, len(side) + len(top))
        return np.concatenate([side, top, bot]), np.concatenate([fs, ft, fb]), False
    if name == "cone":
        R, H = 0.6, 1.2
        nt = 4 * int(np.ceil(2 * np.pi * R / spacing / 4))
        nf = int(np.ceil(np.hypot(R, H) / spacing))
        frac = np.arange(1, nf + 1) / nf  # distance from the apex / slant length
        t = np.linspace(0, 2 * np.pi, nt, endpoint=False)
        side = np.stack([R * np.outer(frac, np.cos(t)).ravel(), R * np.outer(frac, np.sin(t)).ravel(),
                         np.repeat(H * (1 - frac), nt)], 1)
        apex = np.array([[0.0, 0.0, H]])
        j = np.arange(nt)
        fan = np.stack([np.zeros(nt, np.int64), 1 + j, 1 + (j + 1) % nt], 1)
        fs = np.concatenate([fan, _grid_faces(nf, nt, 1, wrap_cols=True)])
        base, fb = _disc_mesh(R, 0.0, nt, int(np.ceil(R / spacing)), 1 + len(side))
        return np.concatenate([apex, side, base]), np.concatenate([fs, fb]), False
    if name == "box":
        (x0, y0, z0), (x1, y1, z1) = (-0.5, -0.35, -0.25), (0.5, 0.35, 0.25)
        v = np.array([[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0],
                      [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]], dtype=np.float64)
        f = np.array([[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
                      [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]], dtype=np.int64)
        return v, f, True
    if name == "octahedron":
        v = [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]]
        f = [[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]]
        return np.array(v, dtype=np.float64), np.array(f, dtype=np.int64), True
    if name == "tetrahedron":
        v = [[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]]
        f = [[0, 1, 2], [0, 3, 1], [0, 2, 3], [1, 3, 2]]
        return np.array(v, dtype=np.float64), np.array(f, dtype=np.int64), True
    if name == "l_block":
        return (*shapes.extrusion_mesh([(0, 0), (2, 0), (2, 1), (1, 1), (1, 2), (0, 2)],
                                 [(0, 0, 2, 1), (0, 1, 1, 2)], 0.8), True)
    if name == "steps":
        return (*shapes.extrusion_mesh([(0, 0), (3, 0), (3, 1), (2, 1), (2, 2), (1, 2), (1, 3), (0, 3)],
                                 [(0, 0, 3, 1), (0, 1, 2, 2), (0, 2, 1, 3)], 1.2), True)
    raise ValueError(f"no triangulation for analytic shape {name!r}")  # pragma: no cover


#: Triangulation spacing for curved analytic shapes, as a fraction of the natural bounding-box
#: diagonal: ~20-35k triangles. Hits are projected onto the exact surface, so this only
#: sets how closely visibility and silhouettes follow the true shape.
ANALYTIC_SPACING = 1 / 100


@cache
def analytic_mesh(name: str, spacing: float = ANALYTIC_SPACING) -> tuple[np.ndarray, np.ndarray, bool]:
    """Triangulation of the normalised analytic shape `name` (`sne.data.shapes`).

    Returns `(vertices (V, 3) float64, faces (F, 3) int64, exact)`; `exact` is True for the
    polyhedra (the mesh is the shape), False for curved shapes (vertices on the surface).
    Arrays are read-only (cached).
    """
    if name not in shapes.ANALYTIC_SHAPES:
        raise ValueError(f"name must be one of {', '.join(shapes.ANALYTIC_SHAPES)}, got {name!r}")
    shape = shapes._get(name)
    centre, scale = shapes._transform(shape)
    v, f, exact = _natural_mesh(name, spacing / scale)
    v = (v - centre) * scale
    v.setflags(write=False)
    f.setflags(write=False)
    return v, f, exact


def _implicit_grad(name: str, p: np.ndarray, h: float = 1e-7):
    from .shapes import implicit

    g = np.empty_like(p)
    for k in range(3):
        dp = np.zeros(3)
        dp[k] = h
        g[:, k] = (implicit(name, p + dp) - implicit(name, p - dp)) / (2 * h)
    return implicit(name, p), g


def _project_to_shape(name: str, p: np.ndarray, steps: int = 3):
    """Newton steps onto the zero set of `sne.data.shapes.implicit`; returns (points, unit normals)."""
    for _ in range(steps):
        f, g = _implicit_grad(name, p)
        p = p - (f / np.maximum(np.sum(g * g, axis=1), 1e-300))[:, None] * g
    _, g = _implicit_grad(name, p)
    return p, g / np.linalg.norm(g, axis=1, keepdims=True)


# --------------------------------------------------------------------------- targets
@dataclass
class ScanTarget:
    """What `scan` casts against: a `RayMesh`, plus the analytic shape whose exact surface
    hits are projected onto (None for meshes). Build with `prepare`; reuse it to save the BVH
    build when scanning one source many times."""

    mesh: RayMesh
    analytic: str | None = None


@lru_cache(maxsize=32)
def _analytic_target(name: str) -> ScanTarget:
    v, f, exact = analytic_mesh(name)
    return ScanTarget(RayMesh(v, f), None if exact else name)


def prepare(source) -> ScanTarget:
    """A `ScanTarget` for an analytic shape name, a `(vertices, faces)` pair, a mesh file
    path (`pathlib.Path`, loaded with `sne.data.sampling.load_mesh`), a `RayMesh` or a `ScanTarget`.
    Analytic targets are cached."""
    if isinstance(source, ScanTarget):
        return source
    if isinstance(source, RayMesh):
        return ScanTarget(source)
    if isinstance(source, str):
        return _analytic_target(source)
    if isinstance(source, os.PathLike):
        from .sampling import load_mesh

        return ScanTarget(RayMesh(*load_mesh(Path(source))))
    if isinstance(source, (tuple, list)) and len(source) == 2:
        return ScanTarget(RayMesh(source[0], source[1]))
    raise TypeError("source must be an analytic shape name, a (vertices, faces) pair, a mesh path, "
                    f"a RayMesh or a ScanTarget, got {type(source).__name__}")


# --------------------------------------------------------------------------- scanning
@dataclass
class Scan:
    """A merged multi-view scan of N points.

    points `(N, 3)` float32; normals `(N, 3)` float32 unit (ground truth, see the module
    doc); flags `(N,)` int8 (`SURFACE`, `OUTLIER`, `MIXED`); view `(N,)` int16 (index into
    origins); pixel `(N, 2)` int32 (scan line, position along the line) of the point's
    ray; triangle `(N,)` int64 (hit triangle of its ray, in the target mesh); origins
    `(V, 3)` float64 scanner positions; params: the values drawn for this scan.
    """

    points: np.ndarray
    normals: np.ndarray
    flags: np.ndarray
    view: np.ndarray
    pixel: np.ndarray
    triangle: np.ndarray
    origins: np.ndarray
    params: dict = field(default_factory=dict)


def _check_params(params: dict) -> dict:
    unknown = set(params) - set(DEFAULTS) - {"directions", "workers"}
    if unknown:
        raise TypeError(f"scan: unknown parameter(s) {', '.join(sorted(unknown))}; "
                        f"expected some of {', '.join(list(DEFAULTS) + ['directions', 'workers'])}")
    p = {**DEFAULTS, **params}

    def pair(name, lo_ok, hi_ok=np.inf):
        val = p[name]
        lo, hi = (val, val) if np.isscalar(val) else tuple(val)
        if not (np.isfinite(lo) and np.isfinite(hi) and lo_ok <= lo <= hi <= hi_ok):
            raise ValueError(f"{name}: expected a number or a (lo, hi) pair with {lo_ok} <= lo <= hi"
                             f"{'' if hi_ok == np.inf else f' <= {hi_ok}'}, got {val!r}")
        return float(lo), float(hi)

    out = {"distance": pair("distance", 0.6), "line_ratio": pair("line_ratio", 0.1, 10.0),
           "view_density": pair("view_density", 1e-3), "noise": pair("noise", 0.0, 0.1),
           "mixed": pair("mixed", 0.0, 1.0)[0], "outliers": pair("outliers", 0.0, 0.5)[0]}
    if out["view_density"][0] <= 0:
        raise ValueError("view_density: must be > 0")
    views = p["views"]
    vlo, vhi = (views, views) if np.isscalar(views) else tuple(views)
    vlo, vhi = check_int(vlo, "views", lo=1, hi=64), check_int(vhi, "views", lo=1, hi=64)
    if vlo > vhi:
        raise ValueError(f"views: expected lo <= hi, got {views!r}")
    out["views"] = (vlo, vhi)
    if p["grazing"] is None:
        out["grazing"] = None
    else:
        g0, g1 = pair("grazing", 0.0, 90.0)
        if g1 <= g0:
            raise ValueError(f"grazing: expected start < end in degrees, got {p['grazing']!r}")
        out["grazing"] = (g0, g1)
    dirs = p.get("directions")
    if dirs is not None:
        d = np.asarray(dirs, dtype=np.float64).reshape(-1, 3)
        n = np.linalg.norm(d, axis=1)
        if len(d) == 0 or not np.all(np.isfinite(d)) or np.any(n == 0):
            raise ValueError("directions: expected (V, 3) finite non-zero view directions")
        out["directions"] = d / n[:, None]
    else:
        out["directions"] = None
    out["workers"] = p.get("workers", -1)
    return out


def _uniform(rng, lo_hi, size=None, log=False):
    lo, hi = lo_hi
    if lo == hi:
        return np.full(size, lo) if size is not None else lo
    if log and lo > 0:
        return np.exp(rng.uniform(np.log(lo), np.log(hi), size))
    return rng.uniform(lo, hi, size)


@dataclass
class _View:
    origin: np.ndarray
    forward: np.ndarray
    right: np.ndarray
    up: np.ndarray
    alpha: float  # half field of view (rad)
    ratio: float  # line spacing / along-line spacing
    weight: float  # relative budget


def _ray_grid(view: _View, n_rays: float):
    """Unit ray directions `(H, W, 3)` of a view with about n_rays rays."""
    delta = 2 * view.alpha / np.sqrt(max(n_rays, 64.0) * view.ratio)  # >= ~8 x 8: tiny scans hit too
    w = max(2, round(2 * view.alpha / delta) + 1)
    h = max(2, round(2 * view.alpha / (delta * view.ratio)) + 1)
    az = np.linspace(-view.alpha, view.alpha, w)
    el = np.linspace(-view.alpha, view.alpha, h)
    horiz = np.cos(az)[:, None] * view.forward + np.sin(az)[:, None] * view.right  # (W, 3)
    return np.cos(el)[:, None, None] * horiz[None] + np.sin(el)[:, None, None] * view.up


def _keep_probability(cos_inc, grazing):
    if grazing is None:
        return np.ones_like(cos_inc)
    c0, c1 = np.cos(np.radians(grazing[0])), np.cos(np.radians(grazing[1]))
    return np.clip((cos_inc - c1) / (c0 - c1), 0.0, 1.0)


def _cast_view(target: ScanTarget, view: _View, dirs, workers):
    """Hits of one view's grid: t (H, W), triangle (H, W), points (H, W, 3), normals (H, W, 3)."""
    h, w, _ = dirs.shape
    flat = dirs.reshape(-1, 3)
    hits = target.mesh.intersect(view.origin, flat, workers=workers)
    ok = hits.triangle >= 0
    pts = np.full((len(flat), 3), np.nan)
    nrm = np.zeros((len(flat), 3))
    tri = hits.triangle
    pts[ok] = view.origin + hits.t[ok, None] * flat[ok]
    if target.analytic is not None and ok.any():
        pts[ok], nrm[ok] = _project_to_shape(target.analytic, pts[ok])
    else:
        nrm[ok] = target.mesh.face_normals[tri[ok]]
    return hits.t.reshape(h, w), tri.reshape(h, w), pts.reshape(h, w, 3), nrm.reshape(h, w, 3)


def _background_depth(t, jump):
    """Per pixel, the farthest 4-neighbour depth more than `jump` behind it (inf: a miss
    neighbour; nan: no such neighbour). Misses themselves get nan."""
    h, w = t.shape
    pad = np.full((h + 2, w + 2), np.nan)
    pad[1:-1, 1:-1] = t
    out = np.full((h, w), -np.inf)
    for dy, dx in ((0, 1), (2, 1), (1, 0), (1, 2)):
        nb = pad[dy:dy + h, dx:dx + w]
        far = nb > t + jump  # inf > finite: a miss neighbour counts; nan (outside) never
        out = np.where(far & (nb > out), nb, out)
    out[~np.isfinite(t)] = np.nan
    out[out == -np.inf] = np.nan
    return out


def scan(source, n_points: int, rng=None, **params) -> Scan:
    """Scan `source` with the virtual range scanner; exactly `n_points` points.

    source: an analytic shape name (`sne.data.shapes.ANALYTIC_SHAPES`), a `(vertices (V, 3),
        faces (F, 3))` pair, a mesh path, or a `ScanTarget` from `prepare` (reuse it to
        scan one mesh many times without rebuilding its BVH).
    rng: a `numpy.random.Generator` or a seed; the scan is a deterministic function of it.
    params: sensor parameters overriding `DEFAULTS` (see the module doc), plus
        `directions` `(V, 3)`: fixed view directions from the centre (instead of `views`
        random ones) and `workers` for the ray casting (-1: all available CPUs).
    Returns a `Scan` (points in the source's coordinates).
    """
    n_points = check_int(n_points, "n_points")
    prm = _check_params(params)
    target = prepare(source)
    rng = np.random.default_rng(rng)
    mesh = target.mesh
    diag, centre = mesh.diagonal, mesh.center
    if not diag > 0:
        raise ValueError("source: the mesh has no extent")
    radius = 0.5 * diag * 1.02
    # Random view directions can all but miss a mesh (a thin part seen edge-on from afar):
    # draw new views, from the same stream, a few times before giving up. Scans that
    # succeed first time, i.e. every fixed-direction scan, are unchanged by the retries.
    attempts = 1 if prm["directions"] is not None else _VIEW_ATTEMPTS
    for attempt in range(attempts):
        try:
            return _scan_once(target, n_points, rng, prm, diag, centre, radius)
        except _TooLittleVisible:
            if attempt == attempts - 1:
                raise


class _TooLittleVisible(ValueError):
    """The drawn views would need more than _MAX_RAYS_PER_POINT rays per returned point."""


def _scan_once(target, n_points, rng, prm, diag, centre, radius) -> Scan:
    """One scan with freshly drawn views (see `scan`)."""
    if prm["directions"] is not None:
        dirs = prm["directions"]
    else:
        nv = int(rng.integers(prm["views"][0], prm["views"][1] + 1))
        dirs = rng.standard_normal((nv, 3))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    nv = len(dirs)
    dist = _uniform(rng, prm["distance"], nv) * diag
    ratios = _uniform(rng, prm["line_ratio"], nv)
    weights = _uniform(rng, prm["view_density"], nv, log=True)
    rolls = rng.uniform(0, 2 * np.pi, nv)
    noise = float(_uniform(rng, prm["noise"], log=True))
    views = []
    for k in range(nv):
        fwd = -dirs[k]
        helper = np.array([0.0, 0.0, 1.0]) if abs(fwd[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
        r0 = np.cross(fwd, helper)
        r0 /= np.linalg.norm(r0)
        u0 = np.cross(r0, fwd)
        c, s = np.cos(rolls[k]), np.sin(rolls[k])
        views.append(_View(centre + dist[k] * dirs[k], fwd, c * r0 + s * u0, -s * r0 + c * u0,
                           float(np.arcsin(min(radius / dist[k], 0.99))), float(ratios[k]), float(weights[k])))

    n_out = int(rng.binomial(n_points, prm["outliers"])) if prm["outliers"] > 0 else 0
    n_out = min(n_out, n_points - 1)
    n_need = n_points - n_out

    # Pilot pass: the fraction of a view's rays that yield a kept return.
    yields = []
    for v in views:
        pd = _ray_grid(v, _PILOT * _PILOT * v.ratio)
        t, _, _, nrm = _cast_view(target, v, pd, prm["workers"])
        cos_inc = np.abs(np.sum(nrm * pd, axis=-1))
        yields.append(float(np.mean(np.where(np.isfinite(t), _keep_probability(cos_inc, prm["grazing"]), 0.0))))
    yields = np.asarray(yields)
    if not np.any(yields > 0):
        raise _TooLittleVisible("source: no ray of the pilot scan hit the mesh (is it degenerate?)")
    scale = _OVERSHOOT * n_need / float(np.sum(weights * yields))

    for _attempt in range(10):
        if scale * weights.sum() > _MAX_RAYS_PER_POINT * n_points:
            raise _TooLittleVisible("source: too little of the mesh is visible to the scanner "
                                    f"(would need more than {_MAX_RAYS_PER_POINT} rays per point)")
        cand = _scan_views(target, views, scale, noise, prm, rng, diag)
        if len(cand["flags"]) >= n_need:
            break
        got = len(cand["flags"])
        scale *= 2.0 if got == 0 else max(1.25 * n_need / got, 1.1)
    else:  # pragma: no cover - the pilot's estimate is within a few per cent
        raise RuntimeError("scan: could not reach n_points returns")

    m = len(cand["flags"])
    keep = np.sort(rng.choice(m, size=n_need, replace=False))
    sel = {k: v[keep] for k, v in cand.items()}
    if n_out:
        src = np.flatnonzero(sel["flags"] == SURFACE)
        if len(src) == 0:  # pragma: no cover - only with mixed=1 on a tiny scan
            src = np.arange(n_need)
        pick = rng.choice(src, size=n_out, replace=n_out > len(src))
        front = rng.random(n_out) < 0.7
        frac = np.where(front, rng.uniform(0.3, 0.95, n_out), rng.uniform(1.05, 1.4, n_out))
        o = np.asarray([views[i].origin for i in sel["view"][pick]])
        out_pts = o + frac[:, None] * (sel["points"][pick] - o)
        extra = {k: v[pick] for k, v in sel.items()}
        extra["points"] = out_pts
        extra["flags"] = np.full(n_out, OUTLIER, np.int8)
        extra["key"] = extra["key"] + 1  # right after its source ray
        sel = {k: np.concatenate([sel[k], extra[k]]) for k in sel}
    order = np.argsort(sel["key"], kind="stable")
    sel = {k: v[order] for k, v in sel.items()}
    return Scan(
        points=sel["points"].astype(np.float32), normals=sel["normals"].astype(np.float32),
        flags=sel["flags"].astype(np.int8), view=sel["view"].astype(np.int16),
        pixel=sel["pixel"].astype(np.int32), triangle=sel["triangle"].astype(np.int64),
        origins=np.asarray([v.origin for v in views]),
        params={"views": nv, "distance": [float(x) for x in dist / diag], "line_ratio": [float(x) for x in ratios],
                "view_density": [float(x) for x in weights], "noise": noise, "grazing": prm["grazing"],
                "mixed": prm["mixed"], "outliers": n_out},
    )


def _scan_views(target, views, scale, noise, prm, rng, diag):
    """Every kept return of every view (before thinning), with sort keys in scan order."""
    out = {k: [] for k in ("points", "normals", "flags", "view", "pixel", "triangle", "key")}
    for k, v in enumerate(views):
        dirs = _ray_grid(v, scale * v.weight)
        h, w, _ = dirs.shape
        t, tri, pts, nrm = _cast_view(target, v, dirs, prm["workers"])
        hit = np.isfinite(t)
        cos_inc = np.abs(np.sum(nrm * dirs, axis=-1))
        keep = hit & (rng.random((h, w)) < _keep_probability(cos_inc, prm["grazing"]))
        flags = np.zeros((h, w), np.int8)
        rng_t = t.copy()  # returned range
        if prm["mixed"] > 0:
            # A jump well beyond what a steep surface gives between neighbouring rays.
            step = 2 * v.alpha / max(min(h, w) - 1, 1)
            jump = 0.02 * diag + 10 * np.where(hit, t, 0) * step
            bg = _background_depth(t, jump)
            edge = keep & np.isfinite(t) & ~np.isnan(bg)
            mix = edge & (rng.random((h, w)) < prm["mixed"])
            wgt = rng.random((h, w))
            t0 = np.where(mix, t, 0.0)  # finite wherever it is used
            behind = np.where(np.isinf(bg), t0 + 0.05 * diag, np.where(mix, bg, 0.0))
            rng_t = np.where(mix, t0 + wgt * (behind - t0), rng_t)
            flags[mix] = MIXED
        sigma = noise * np.where(hit, t, 0.0) / np.maximum(cos_inc, 0.25)
        dr = np.where(keep, rng.standard_normal((h, w)) * np.where(keep, sigma, 0.0), 0.0)
        dr = dr + np.where(flags == MIXED, rng_t - np.where(flags == MIXED, t, 0.0), 0.0)
        pts = pts + dr[..., None] * dirs
        idx = np.flatnonzero(keep.ravel())
        out["points"].append(pts.reshape(-1, 3)[idx])
        out["normals"].append(nrm.reshape(-1, 3)[idx])
        out["flags"].append(flags.ravel()[idx])
        out["view"].append(np.full(len(idx), k))
        out["pixel"].append(np.stack([idx // w, idx % w], 1))
        out["triangle"].append(tri.ravel()[idx])
        out["key"].append((np.int64(k) << 40) + 2 * idx.astype(np.int64))
    return {k: np.concatenate(v) for k, v in out.items()}
