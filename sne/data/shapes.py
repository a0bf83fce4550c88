"""Analytic shapes with exact normals, for training data and the benchmark.

Every shape is defined in its own natural coordinates with a known axis-aligned
bounding box, and returned **normalised: its bounding box is centred at the
origin and has diagonal 1** (the same convention `sne.data.sampling.normalize_vertices`
applies to meshes). Sampling is area-uniform (exactly for flat pieces, by
rejection for curved ones); normals are exact and outward (the benchmark metric
is unoriented, but outward orientation is kept consistent anyway).

Shapes (`ANALYTIC_SHAPES`):

smooth
    sphere, ellipsoid (semi-axes 1, 0.7, 0.45), torus (R=1, r=0.35),
    sine_sheet (open height field z = 0.25 sin(2x) sin(3y) on [-1.5, 1.5]^2),
    capsule (cylinder of radius 0.5, length 1, with hemispherical ends).
creased
    cylinder (**capped**: side plus two flat discs, sharp rims),
    cone (capped: lateral surface plus flat base disc),
    box (1 x 0.7 x 0.5 cuboid), rounded_box (box with edges and corners rounded,
    radius 0.12: creases replaced by tight curvature), octahedron, tetrahedron,
    l_block (an L-shaped extrusion, with one concave crease),
    steps (a three-step staircase extrusion, with concave and convex creases).

`implicit(name, points)` evaluates a function whose zero set is the
(normalised) surface and whose gradient on the surface is the normal; the tests
use it, and it is handy to check a generator.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .._validate import check_int

__all__ = ["ANALYTIC_SHAPES", "SMOOTH_SHAPES", "CREASED_SHAPES", "sample_analytic", "sample_triangles", "implicit",
           "shape_bbox"]


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _rejection(n: int, rng: np.random.Generator, propose: Callable, weight: Callable, wmax: float):
    """Draw `n` samples from `propose(m, rng)` accepted with probability weight/wmax."""
    out = []
    have = 0
    while have < n:
        m = max(64, int((n - have) * 1.3) + 16)
        cand = propose(m, rng)
        w = weight(cand)
        keep = rng.random(m) * wmax < w
        cand = cand[keep]
        out.append(cand)
        have += len(cand)
    return np.concatenate(out)[:n]


def _choose_parts(n: int, areas, rng: np.random.Generator) -> np.ndarray:
    """Which piece each of `n` samples lands on, proportional to piece area."""
    areas = np.asarray(areas, dtype=np.float64)
    return rng.choice(len(areas), size=n, p=areas / areas.sum())


# --------------------------------------------------------------------------- pieces
def _sphere_dirs(m, rng):
    return _unit(rng.standard_normal((m, 3)))


def _disc(m, rng, radius):
    """Area-uniform points in a disc of `radius` in the xy plane: (m, 2)."""
    r = radius * np.sqrt(rng.random(m))
    t = rng.random(m) * 2 * np.pi
    return np.stack([r * np.cos(t), r * np.sin(t)], axis=1)


def sample_triangles(vertices, faces, n: int, rng: np.random.Generator | int | None = None):
    """Area-uniform sample of `n` points on a triangle mesh.

    vertices `(V, 3)`, faces `(F, 3)` integer. Ground truth normal = the sampled
    triangle's unit face normal (right-hand winding). Zero-area faces are never
    picked. The one triangle sampler: meshes (`sne.data.sampling.sample_mesh`) and the
    polyhedral analytic shapes both use it. Returns `(points (n, 3) float64, normals (n, 3)
    float64)`.
    """
    n = check_int(n, "n")
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices must have shape (V, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise ValueError(f"faces must have shape (F, 3) with F >= 1, got {f.shape}")
    if not np.issubdtype(f.dtype, np.integer):
        raise TypeError(f"faces must be integer indices, got {f.dtype}")
    f = f.astype(np.int64)
    if f.min() < 0 or f.max() >= len(v):
        raise ValueError(f"faces index vertices out of range [0, {len(v)})")
    rng = np.random.default_rng(rng)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    cross = np.cross(b - a, c - a)
    area = 0.5 * np.linalg.norm(cross, axis=1)
    total = area.sum()
    if not np.isfinite(total) or total <= 0:
        raise ValueError("faces: the mesh has zero total area")
    cdf = np.cumsum(area)
    idx = np.searchsorted(cdf, rng.random(n) * cdf[-1], side="right")
    idx = np.minimum(idx, len(f) - 1)
    u = np.sqrt(rng.random(n))
    w = rng.random(n)
    pts = (1 - u)[:, None] * a[idx] + (u * (1 - w))[:, None] * b[idx] + (u * w)[:, None] * c[idx]
    nrm = cross[idx] / (2 * area[idx])[:, None]
    return pts, nrm


# --------------------------------------------------------------------------- shapes
@dataclass(frozen=True)
class _Shape:
    sample: Callable  # (n, rng) -> (points, normals) in natural coordinates
    implicit: Callable  # (points) -> (m,) in natural coordinates
    lo: tuple
    hi: tuple


def _sphere():
    def sample(n, rng):
        d = _sphere_dirs(n, rng)
        return d, d

    return _Shape(sample, lambda p: np.linalg.norm(p, axis=1) - 1.0, (-1, -1, -1), (1, 1, 1))


_ELL = np.array([1.0, 0.7, 0.45])


def _ellipsoid():
    a = _ELL

    def weight(u):  # area element of the map unit sphere -> ellipsoid (up to a constant)
        return np.sqrt(np.sum((u / a) ** 2, axis=1))

    def sample(n, rng):
        u = _rejection(n, rng, _sphere_dirs, weight, float(1.0 / a.min()))
        p = u * a
        return p, _unit(p / a**2)

    return _Shape(sample, lambda p: np.sqrt(np.sum((p / a) ** 2, axis=1)) - 1.0, tuple(-a), tuple(a))


_TOR_R, _TOR_r = 1.0, 0.35


def _torus():
    R, r = _TOR_R, _TOR_r

    def propose(m, rng):
        return rng.random((m, 2)) * 2 * np.pi

    def sample(n, rng):
        tp = _rejection(n, rng, propose, lambda tp: R + r * np.cos(tp[:, 1]), R + r)
        t, ph = tp[:, 0], tp[:, 1]
        nrm = np.stack([np.cos(ph) * np.cos(t), np.cos(ph) * np.sin(t), np.sin(ph)], axis=1)
        centre = np.stack([R * np.cos(t), R * np.sin(t), np.zeros_like(t)], axis=1)
        return centre + r * nrm, nrm

    def f(p):
        q = np.hypot(p[:, 0], p[:, 1]) - R
        return np.hypot(q, p[:, 2]) - r

    return _Shape(sample, f, (-R - r, -R - r, -r), (R + r, R + r, r))


_SINE_A, _SINE_FX, _SINE_FY, _SINE_L = 0.25, 2.0, 3.0, 1.5


def _sine_sheet():
    A, fx, fy, L = _SINE_A, _SINE_FX, _SINE_FY, _SINE_L

    def grad(xy):
        x, y = xy[:, 0], xy[:, 1]
        return A * fx * np.cos(fx * x) * np.sin(fy * y), A * fy * np.sin(fx * x) * np.cos(fy * y)

    def weight(xy):
        hx, hy = grad(xy)
        return np.sqrt(1 + hx**2 + hy**2)

    def sample(n, rng):
        xy = _rejection(n, rng, lambda m, g: (g.random((m, 2)) * 2 - 1) * L, weight,
                        float(np.sqrt(1 + (A * fx) ** 2 + (A * fy) ** 2)))
        hx, hy = grad(xy)
        z = A * np.sin(fx * xy[:, 0]) * np.sin(fy * xy[:, 1])
        return np.column_stack([xy, z]), _unit(np.column_stack([-hx, -hy, np.ones_like(hx)]))

    def f(p):
        return p[:, 2] - A * np.sin(fx * p[:, 0]) * np.sin(fy * p[:, 1])

    return _Shape(sample, f, (-L, -L, -A), (L, L, A))


def _capsule():
    r, h = 0.5, 1.0  # radius, length of the cylindrical part (along z, centred)

    def sample(n, rng):
        part = _choose_parts(n, [2 * np.pi * r * h, 4 * np.pi * r**2], rng)
        p = np.empty((n, 3))
        nr = np.empty((n, 3))
        s = part == 0
        t = rng.random(s.sum()) * 2 * np.pi
        nr[s] = np.column_stack([np.cos(t), np.sin(t), np.zeros_like(t)])
        p[s] = r * nr[s] + np.column_stack([np.zeros((s.sum(), 2)), (rng.random(s.sum()) - 0.5) * h])
        c = ~s
        d = _sphere_dirs(c.sum(), rng)
        nr[c] = d
        p[c] = r * d + np.column_stack([np.zeros((c.sum(), 2)), np.sign(d[:, 2]) * h / 2])
        return p, nr

    def f(p):
        z = np.clip(p[:, 2], -h / 2, h / 2)
        return np.linalg.norm(p - np.column_stack([np.zeros((len(p), 2)), z]), axis=1) - r

    return _Shape(sample, f, (-r, -r, -h / 2 - r), (r, r, h / 2 + r))


def _cylinder():
    r, h = 0.5, 1.5  # capped: side plus two discs

    def sample(n, rng):
        part = _choose_parts(n, [2 * np.pi * r * h, np.pi * r**2, np.pi * r**2], rng)
        p = np.empty((n, 3))
        nr = np.zeros((n, 3))
        s = part == 0
        t = rng.random(s.sum()) * 2 * np.pi
        nr[s] = np.column_stack([np.cos(t), np.sin(t), np.zeros_like(t)])
        p[s] = np.column_stack([r * nr[s, :2], (rng.random(s.sum()) - 0.5) * h])
        for k, z in ((1, h / 2), (2, -h / 2)):
            c = part == k
            p[c] = np.column_stack([_disc(c.sum(), rng, r), np.full(c.sum(), z)])
            nr[c, 2] = np.sign(z)
        return p, nr

    def f(p):
        return np.maximum(np.hypot(p[:, 0], p[:, 1]) - r, np.abs(p[:, 2]) - h / 2)

    return _Shape(sample, f, (-r, -r, -h / 2), (r, r, h / 2))


def _cone():
    R, H = 0.6, 1.2  # base radius, height; base disc at z=0, apex at z=H
    L = np.hypot(R, H)

    def sample(n, rng):
        part = _choose_parts(n, [np.pi * R * L, np.pi * R**2], rng)
        p = np.empty((n, 3))
        nr = np.zeros((n, 3))
        s = part == 0
        m = s.sum()
        frac = np.sqrt(rng.random(m))  # distance from apex, area-uniform
        t = rng.random(m) * 2 * np.pi
        ct, st = np.cos(t), np.sin(t)
        p[s] = np.column_stack([R * frac * ct, R * frac * st, H * (1 - frac)])
        nr[s] = np.column_stack([H * ct, H * st, np.full(m, R)]) / L
        c = ~s
        p[c] = np.column_stack([_disc(c.sum(), rng, R), np.zeros(c.sum())])
        nr[c, 2] = -1.0
        return p, nr

    def f(p):
        q = np.hypot(p[:, 0], p[:, 1])
        return np.maximum((q * H + (p[:, 2] - H) * R) / L, -p[:, 2])

    return _Shape(sample, f, (-R, -R, 0.0), (R, R, H))


def _box_implicit(p, lo, hi):
    c = (np.asarray(lo) + np.asarray(hi)) / 2
    e = (np.asarray(hi) - np.asarray(lo)) / 2
    return np.max(np.abs(p - c) - e, axis=1)


def _box_mesh(lo, hi):
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    v = np.array([[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0],
                  [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]], dtype=np.float64)
    f = np.array([[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
                  [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]], dtype=np.int64)
    return v, f


def _box():
    lo, hi = (-0.5, -0.35, -0.25), (0.5, 0.35, 0.25)
    v, f = _box_mesh(lo, hi)
    return _Shape(lambda n, rng: sample_triangles(v, f, n, rng),
                  lambda p: _box_implicit(p, lo, hi), lo, hi)


def _rounded_box():
    e = np.array([0.38, 0.23, 0.13])  # inner box half extents
    rr = 0.12
    L = 2 * e  # inner box edge lengths

    def sample(n, rng):
        # pieces: 3 face pairs, 3 edge groups (4 quarter cylinders each = 1 full cylinder), corners (1 sphere)
        face_areas = [2 * L[1] * L[2], 2 * L[0] * L[2], 2 * L[0] * L[1]]
        edge_areas = [2 * np.pi * rr * L[a] for a in range(3)]
        part = _choose_parts(n, face_areas + edge_areas + [4 * np.pi * rr**2], rng)
        p = np.empty((n, 3))
        nr = np.zeros((n, 3))
        for a in range(3):  # faces normal to axis a
            s = part == a
            m = s.sum()
            q = (rng.random((m, 3)) * 2 - 1) * e
            sign = np.where(rng.random(m) < 0.5, -1.0, 1.0)
            q[:, a] = sign * e[a]
            nr_s = np.zeros((m, 3))
            nr_s[:, a] = sign
            p[s], nr[s] = q + rr * nr_s, nr_s
        for a in range(3):  # edges parallel to axis a
            s = part == 3 + a
            m = s.sum()
            b, c = [i for i in range(3) if i != a]
            t = rng.random(m) * 2 * np.pi
            d = np.zeros((m, 3))
            d[:, b], d[:, c] = np.cos(t), np.sin(t)
            q = np.zeros((m, 3))
            q[:, a] = (rng.random(m) * 2 - 1) * e[a]
            q[:, b] = np.sign(d[:, b]) * e[b]
            q[:, c] = np.sign(d[:, c]) * e[c]
            p[s], nr[s] = q + rr * d, d
        s = part == 6
        d = _sphere_dirs(s.sum(), rng)
        p[s], nr[s] = np.sign(d) * e + rr * d, d
        return p, nr

    def f(p):
        q = np.abs(p) - e
        return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0) - rr

    return _Shape(sample, f, tuple(-e - rr), tuple(e + rr))


def _convex_polyhedron(vertices, faces):
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    nrm = _unit(np.cross(b - a, c - a))
    off = np.sum(nrm * a, axis=1)
    if np.any(off <= 0):  # pragma: no cover - guards the tables below
        raise AssertionError("polyhedron faces must wind outward around the origin")
    return _Shape(lambda n, rng: sample_triangles(v, f, n, rng),
                  lambda p: np.max(p @ nrm.T - off, axis=1), tuple(v.min(0)), tuple(v.max(0)))


def _octahedron():
    v = [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]]
    f = [[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]]
    return _convex_polyhedron(v, f)


def _tetrahedron():
    v = [[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]]
    f = [[0, 1, 2], [0, 3, 1], [0, 2, 3], [1, 3, 2]]
    return _convex_polyhedron(v, f)


def extrusion_mesh(polygon, rects, depth):
    """Closed triangle mesh of a rectilinear polygon (CCW, xy) extruded along z by `depth`:
    `(vertices (V, 3) float64, faces (F, 3) int64)`, faces CCW seen from outside. `rects`
    is a decomposition of the polygon into axis-aligned rectangles (x0, y0, x1, y1), from
    which the caps are triangulated. (Also the ray-casting mesh of `sne.data.scanner`.)"""
    verts, faces = [], []

    def quad(a, b, c, d):  # CCW seen from outside
        i = len(verts)
        verts.extend([a, b, c, d])
        faces.extend([[i, i + 1, i + 2], [i, i + 2, i + 3]])

    for x0, y0, x1, y1 in rects:
        quad((x0, y0, depth), (x1, y0, depth), (x1, y1, depth), (x0, y1, depth))
        quad((x0, y0, 0), (x0, y1, 0), (x1, y1, 0), (x1, y0, 0))
    for i in range(len(polygon)):
        (ax, ay), (bx, by) = polygon[i], polygon[(i + 1) % len(polygon)]
        quad((ax, ay, 0), (bx, by, 0), (bx, by, depth), (ax, ay, depth))
    return np.array(verts, dtype=np.float64), np.array(faces, dtype=np.int64)


def _extrusion(polygon, rects, depth):
    """`extrusion_mesh` as an analytic shape: area-uniform samples plus its implicit, the
    min over the rectangles' boxes (a union)."""
    v, f = extrusion_mesh([tuple(map(float, q)) for q in polygon], rects, depth)
    boxes = [((x0, y0, 0.0), (x1, y1, depth)) for x0, y0, x1, y1 in rects]

    def implicit_fn(p):
        return np.min([_box_implicit(p, lo, hi) for lo, hi in boxes], axis=0)

    return _Shape(lambda n, rng: sample_triangles(v, f, n, rng), implicit_fn,
                  tuple(v.min(0)), tuple(v.max(0)))


def _l_block():
    poly = [(0, 0), (2, 0), (2, 1), (1, 1), (1, 2), (0, 2)]
    return _extrusion(poly, [(0, 0, 2, 1), (0, 1, 1, 2)], 0.8)


def _steps():
    poly = [(0, 0), (3, 0), (3, 1), (2, 1), (2, 2), (1, 2), (1, 3), (0, 3)]
    return _extrusion(poly, [(0, 0, 3, 1), (0, 1, 2, 2), (0, 2, 1, 3)], 1.2)


_BUILDERS = {
    "sphere": _sphere,
    "ellipsoid": _ellipsoid,
    "torus": _torus,
    "sine_sheet": _sine_sheet,
    "capsule": _capsule,
    "cylinder": _cylinder,
    "cone": _cone,
    "box": _box,
    "rounded_box": _rounded_box,
    "octahedron": _octahedron,
    "tetrahedron": _tetrahedron,
    "l_block": _l_block,
    "steps": _steps,
}

ANALYTIC_SHAPES: tuple[str, ...] = tuple(_BUILDERS)
SMOOTH_SHAPES: tuple[str, ...] = ("sphere", "ellipsoid", "torus", "sine_sheet", "capsule", "rounded_box")
CREASED_SHAPES: tuple[str, ...] = tuple(s for s in ANALYTIC_SHAPES if s not in SMOOTH_SHAPES)

_CACHE: dict[str, _Shape] = {}


def _get(name: str) -> _Shape:
    if name not in _BUILDERS:
        raise ValueError(f"name must be one of {', '.join(ANALYTIC_SHAPES)}, got {name!r}")
    if name not in _CACHE:
        _CACHE[name] = _BUILDERS[name]()
    return _CACHE[name]


def _transform(shape: _Shape):
    lo, hi = np.asarray(shape.lo, dtype=np.float64), np.asarray(shape.hi, dtype=np.float64)
    centre = (lo + hi) / 2
    scale = 1.0 / np.linalg.norm(hi - lo)
    return centre, scale


def shape_bbox(name: str) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) of the normalised shape's bounding box: centred, diagonal 1."""
    shape = _get(name)
    centre, scale = _transform(shape)
    return ((np.asarray(shape.lo) - centre) * scale, (np.asarray(shape.hi) - centre) * scale)


def sample_analytic(name: str, n: int, rng: np.random.Generator | int | None = None):
    """Sample `n` area-uniform points of analytic shape `name` with exact unit normals.

    The shape is normalised: bounding box centred at the origin, diagonal 1.
    rng: a `numpy.random.Generator` (or a seed). Returns `(points (n, 3) float32,
    normals (n, 3) float32)`, normals unit length and outward.
    """
    shape = _get(name)
    n = check_int(n, "n")
    rng = np.random.default_rng(rng)
    p, nr = shape.sample(int(n), rng)
    centre, scale = _transform(shape)
    p = (p - centre) * scale
    return p.astype(np.float32), _unit(nr).astype(np.float32)


def implicit(name: str, points) -> np.ndarray:
    """Implicit function of the normalised shape: 0 on the surface, gradient = normal there.

    points: `(M, 3)`. Returns `(M,)` float64 (a signed distance for most shapes;
    for creased shapes a max/min of plane distances, exact on the surface).
    """
    shape = _get(name)
    centre, scale = _transform(shape)
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    return shape.implicit(p / scale + centre) * scale
