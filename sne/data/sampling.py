"""Mesh loading, area-uniform sampling, PCPNet-style noise and density variants, shape splits.

Shared by `sne make-benchmark` and the training pipeline, so both see the same
data distribution and the same train/val/test split.

Conventions
-----------
* Ground-truth normals are the sampled triangle's face normal (meshes) or the
  exact analytic normal (`sne.data.shapes`), unit length, float32.
* Noise: Gaussian with sigma = `sigma_frac` x bounding-box diagonal of the clean
  cloud (PCPNet: 0.0012, 0.006, 0.012); normals unchanged.
* Density variants keep a random subset. `make_variant` draws the random
  direction first, then samples `oversample x n_points` clean points, keeps each
  with its keep-probability, and if at least `n_points` survive picks exactly
  `n_points` of them uniformly at random (which preserves the relative density);
  if fewer survive it doubles the oversampling and tries again. So every
  variant has exactly `n_points` points.
"""
from __future__ import annotations

import hashlib
import os
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .._validate import check_int

__all__ = [
    "MESH_EXTENSIONS", "load_mesh", "normalize_vertices", "sample_mesh", "add_gaussian_noise",
    "striped_density", "gradient_density", "Variant", "VARIANTS", "TRAIN_VARIANTS", "SCAN_VARIANT",
    "make_variant",
    "split_shapes", "list_meshes", "mesh_names", "is_flat", "shape_catalog",
]

#: File extensions (lower case) that `list_meshes` picks up; all load with trimesh.
MESH_EXTENSIONS = (".obj", ".off", ".stl", ".ply", ".glb", ".gltf")


# --------------------------------------------------------------------------- meshes
def _import_trimesh():
    try:
        import trimesh
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise ImportError(
            "loading meshes needs trimesh: pip install trimesh (or, from an sne checkout, "
            "pip install '.[mesh]')"
        ) from exc
    return trimesh


def load_mesh(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Load a triangle mesh (.obj .off .stl .ply ...) with trimesh.

    Scenes (several bodies) are concatenated; faces with zero area (or repeated
    vertex indices) are dropped. Returns `(vertices (V, 3) float64, faces (F, 3) int64)`.
    Raises FileNotFoundError for a missing file and ValueError when no usable
    triangle is left.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    trimesh = _import_trimesh()
    try:
        loaded = trimesh.load(str(path), force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types on bad files
        raise ValueError(f"{path}: cannot load mesh: {exc}") from exc
    if isinstance(loaded, trimesh.Scene):  # pragma: no cover - force="mesh" concatenates already
        geoms = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)]
        loaded = trimesh.util.concatenate(geoms) if geoms else None
    if loaded is None or not hasattr(loaded, "faces") or len(loaded.faces) == 0:
        raise ValueError(f"{path}: no triangles in the file")
    v = np.asarray(loaded.vertices, dtype=np.float64)
    f = np.asarray(loaded.faces, dtype=np.int64).reshape(-1, 3)
    if not np.all(np.isfinite(v)):
        finite = np.all(np.isfinite(v), axis=1)
        f = f[np.all(finite[f], axis=1)]
    area = _face_areas(v, f)
    scale = float(np.ptp(v[np.unique(f)], axis=0).max()) if len(f) else 0.0
    keep = (area > (1e-12 * scale) ** 2) & (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    f = f[keep]
    if len(f) == 0:
        raise ValueError(f"{path}: every triangle is degenerate (zero area)")
    return v, f


def _face_areas(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    if len(f) == 0:
        return np.zeros(0)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def normalize_vertices(vertices: np.ndarray) -> np.ndarray:
    """Centre the bounding box at the origin and scale its diagonal to 1 (like `sne.data.shapes`)."""
    v = np.asarray(vertices, dtype=np.float64)
    lo, hi = v.min(axis=0), v.max(axis=0)
    diag = float(np.linalg.norm(hi - lo))
    if diag == 0:
        raise ValueError("vertices: all vertices coincide, cannot normalise")
    return (v - (lo + hi) / 2) / diag


def sample_mesh(vertices, faces, n: int, rng: np.random.Generator | int | None = None):
    """Area-uniform sample of `n` points on a triangle mesh (`sne.data.shapes.sample_triangles`).

    vertices `(V, 3)`, faces `(F, 3)` integer. Ground truth normal = the sampled
    triangle's unit face normal (right-hand winding). Zero-area faces are never
    picked. Returns `(points (n, 3) float32, normals (n, 3) float32)`.
    """
    from .shapes import sample_triangles

    pts, nrm = sample_triangles(vertices, faces, n, rng)
    return pts.astype(np.float32), nrm.astype(np.float32)


# --------------------------------------------------------------------------- variants
def _bbox_diag(points: np.ndarray) -> float:
    p = np.asarray(points, dtype=np.float64)
    return float(np.linalg.norm(p.max(axis=0) - p.min(axis=0)))


def add_gaussian_noise(points, sigma_frac: float, rng: np.random.Generator | int | None = None) -> np.ndarray:
    """Add isotropic Gaussian noise, sigma = sigma_frac x bounding-box diagonal of `points`.

    Returns `(N, 3)` float32 (normals are not touched: ground truth stays the clean one).
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
        raise ValueError(f"points must have shape (N, 3) with N >= 1, got {p.shape}")
    if not np.isfinite(sigma_frac) or sigma_frac < 0:
        raise ValueError(f"sigma_frac must be a finite number >= 0, got {sigma_frac!r}")
    rng = np.random.default_rng(rng)
    sigma = sigma_frac * _bbox_diag(p)
    return (p + rng.standard_normal(p.shape) * sigma).astype(np.float32)


def _random_direction(rng: np.random.Generator) -> np.ndarray:
    d = rng.standard_normal(3)
    return d / np.linalg.norm(d)


def _position_along(points: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """Projection on `direction`, mapped to [0, 1] over the points' extent."""
    t = np.asarray(points, dtype=np.float64) @ np.asarray(direction, dtype=np.float64)
    lo, hi = t.min(), t.max()
    return (t - lo) / (hi - lo) if hi > lo else np.zeros_like(t)


def _striped_keep(points, direction, bands: int = 8, sparse_keep: float = 0.1) -> np.ndarray:
    band = np.minimum((_position_along(points, direction) * bands).astype(np.int64), bands - 1)
    return np.where(band % 2 == 0, 1.0, sparse_keep)


def _gradient_keep(points, direction, min_keep: float = 0.05) -> np.ndarray:
    return 1.0 - (1.0 - min_keep) * _position_along(points, direction)


def _subset(points, normals, prob, rng):
    p = np.asarray(points)
    nr = np.asarray(normals)
    if p.shape != nr.shape or p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points and normals must both have shape (N, 3), got {p.shape} and {nr.shape}")
    keep = rng.random(len(p)) < prob
    return p[keep], nr[keep]


def striped_density(points, normals, rng=None, bands: int = 8, sparse_keep: float = 0.1, direction=None):
    """Stripes of alternating density (PCPNet "vardensity_striped").

    The extent along a random unit `direction` is cut into `bands` equal slabs;
    points in even slabs are all kept, points in odd slabs with probability
    `sparse_keep`. Returns the kept `(points, normals)`.
    """
    rng = np.random.default_rng(rng)
    if not 0 <= sparse_keep <= 1 or bands < 1:
        raise ValueError("sparse_keep must be in [0, 1] and bands >= 1")
    d = _random_direction(rng) if direction is None else np.asarray(direction, dtype=np.float64)
    return _subset(points, normals, _striped_keep(points, d, bands, sparse_keep), rng)


def gradient_density(points, normals, rng=None, min_keep: float = 0.05, direction=None):
    """Density falling linearly along a random direction (PCPNet "vardensity_gradient").

    Keep probability goes from 1 at one end of the extent along `direction` to
    `min_keep` at the other. Returns the kept `(points, normals)`.
    """
    rng = np.random.default_rng(rng)
    if not 0 <= min_keep <= 1:
        raise ValueError("min_keep must be in [0, 1]")
    d = _random_direction(rng) if direction is None else np.asarray(direction, dtype=np.float64)
    return _subset(points, normals, _gradient_keep(points, d, min_keep), rng)


@dataclass(frozen=True)
class Variant:
    """One PCPNet test category: how to corrupt a clean, uniform sample."""

    name: str  # PCPNet category without the "testset_" prefix
    suffix: str  # file-name suffix after the shape name
    kind: str  # "clean" | "noise" | "striped" | "gradient"
    params: dict = field(default_factory=dict)


VARIANTS: OrderedDict[str, Variant] = OrderedDict(
    (v.name, v)
    for v in (
        Variant("no_noise", "", "clean"),
        Variant("low_noise", "_noise_white_1.20e-03", "noise", {"sigma_frac": 0.0012}),
        Variant("med_noise", "_noise_white_6.00e-03", "noise", {"sigma_frac": 0.006}),
        Variant("high_noise", "_noise_white_1.20e-02", "noise", {"sigma_frac": 0.012}),
        Variant("vardensity_striped", "_ddist_minmax_layers", "striped", {"bands": 8, "sparse_keep": 0.1}),
        Variant("vardensity_gradient", "_ddist_minmax", "gradient", {"min_keep": 0.05}),
    )
)


# Training-only variants (not benchmark categories): make_variant accepts these names too.
TRAIN_VARIANTS: OrderedDict[str, Variant] = OrderedDict(
    (v.name, v)
    for v in (
        # sigma log-uniform in [0.0005, 1.5] % of the diagonal, 10 % of clouds exactly clean:
        # covers the noise between and beyond the four PCPNet levels.
        Variant("noise_range", "", "noise_range", {"lo": 5e-6, "hi": 0.015, "clean_fraction": 0.1}),
    )
)


#: The virtual range scanner (`sne.data.scanner.scan`): the benchmark's `scan` category and a
#: training variant. It ray-casts, so it needs a (vertices, faces) pair or an analytic name.
SCAN_VARIANT = Variant("scan", "_scan", "scan")


def _source_fn(source) -> Callable:
    """(n, rng) -> (points, normals) for a callable, a (vertices, faces) pair or an analytic name."""
    if callable(source):
        return source
    if isinstance(source, str):
        from .shapes import sample_analytic

        return lambda n, rng: sample_analytic(source, n, rng)
    if isinstance(source, (tuple, list)) and len(source) == 2:
        v, f = np.asarray(source[0], dtype=np.float64), np.asarray(source[1])
        return lambda n, rng: sample_mesh(v, f, n, rng)
    raise TypeError("source must be a callable (n, rng) -> (points, normals), a (vertices, faces) pair "
                    f"or an analytic shape name, got {type(source).__name__}")


def make_variant(source, variant: str | Variant, n_points: int, rng=None, oversample: float = 2.5):
    """Make one benchmark/training cloud of exactly `n_points` points.

    source: a callable `(n, rng) -> (points, normals)` (e.g. a partial of
        `sne.data.shapes.sample_analytic`), a `(vertices, faces)` pair, or an analytic
        shape name.
    variant: a key of `VARIANTS` (or a `Variant`).
    Returns `(points (n_points, 3) float32, normals (n_points, 3) float32)`;
    normals are the clean ground truth.
    """
    n_points = check_int(n_points, "n_points")
    if isinstance(variant, str):
        known = {**VARIANTS, **TRAIN_VARIANTS, SCAN_VARIANT.name: SCAN_VARIANT}
        if variant not in known:
            raise ValueError(f"variant must be one of {', '.join(known)}, got {variant!r}")
        variant = known[variant]
    rng = np.random.default_rng(rng)
    if variant.kind == "scan":
        if callable(source):
            raise TypeError("the scan variant needs a (vertices, faces) pair or an analytic shape name, "
                            "not a sampler")
        from .scanner import scan

        s = scan(source, n_points, rng, **variant.params)
        return s.points, s.normals
    fn = _source_fn(source)
    if variant.kind == "noise_range":
        p, nr = fn(n_points, rng)
        prm = variant.params
        if rng.random() < prm["clean_fraction"]:
            return np.asarray(p, dtype=np.float32), np.asarray(nr, dtype=np.float32)
        sigma = float(np.exp(rng.uniform(np.log(prm["lo"]), np.log(prm["hi"]))))
        return add_gaussian_noise(p, sigma, rng), np.asarray(nr, dtype=np.float32)
    if variant.kind == "clean":
        p, nr = fn(n_points, rng)
        return np.asarray(p, dtype=np.float32), np.asarray(nr, dtype=np.float32)
    if variant.kind == "noise":
        p, nr = fn(n_points, rng)
        return add_gaussian_noise(p, variant.params["sigma_frac"], rng), np.asarray(nr, dtype=np.float32)
    if variant.kind not in ("striped", "gradient"):
        raise ValueError(f"unknown variant kind {variant.kind!r}")
    direction = _random_direction(rng)
    m = int(np.ceil(n_points * oversample))
    for _ in range(20):
        p, nr = fn(m, rng)
        if variant.kind == "striped":
            prob = _striped_keep(p, direction, **variant.params)
        else:
            prob = _gradient_keep(p, direction, **variant.params)
        keep = np.flatnonzero(rng.random(m) < prob)
        if len(keep) >= n_points:
            keep = np.sort(rng.choice(keep, size=n_points, replace=False))
            return np.asarray(p[keep], dtype=np.float32), np.asarray(nr[keep], dtype=np.float32)
        m *= 2
    raise RuntimeError("density variant kept too few points; is the keep probability ~0?")  # pragma: no cover


# --------------------------------------------------------------------------- splits
def split_shapes(names: Sequence[str], seed: int = 0, fractions=(0.7, 0.1, 0.2)) -> dict[str, list[str]]:
    """Deterministic train/val/test split of shape names.

    The names are sorted and de-duplicated first, so the result depends only on
    the set of names and `seed`. Counts: test = round(f_test N), val = round(f_val N)
    (at least 1 each when N >= 3 and the fraction is > 0), train = the rest.
    Returns `{"train": [...], "val": [...], "test": [...]}`, each sorted.
    """
    fr = [float(x) for x in fractions]
    if len(fr) != 3 or any(x < 0 for x in fr) or sum(fr) <= 0:
        raise ValueError(f"fractions must be three non-negative numbers (train, val, test), got {fractions!r}")
    total = sum(fr)
    fr = [x / total for x in fr]
    uniq = sorted(set(names))
    n = len(uniq)
    # A seed-keyed hash order: stable across NumPy versions and platforms.
    order = sorted(uniq, key=lambda s: hashlib.sha256(f"{seed}:{s}".encode()).hexdigest())
    n_test = int(round(fr[2] * n))
    n_val = int(round(fr[1] * n))
    if n >= 3:
        n_test = max(n_test, 1 if fr[2] > 0 else 0)
        n_val = max(n_val, 1 if fr[1] > 0 else 0)
    n_test = min(n_test, n)
    n_val = min(n_val, n - n_test)
    test = order[:n_test]
    val = order[n_test:n_test + n_val]
    train = order[n_test + n_val:]
    return {"train": sorted(train), "val": sorted(val), "test": sorted(test)}


def list_meshes(folder: str | os.PathLike) -> list[Path]:
    """Mesh files in `folder` (not recursive) with a `MESH_EXTENSIONS` suffix, sorted by name."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: not a folder")
    return sorted((p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in MESH_EXTENSIONS),
                  key=lambda p: p.name)


def mesh_names(paths: Sequence[Path]) -> dict[str, Path]:
    """Shape name for each mesh path: the file stem, or stem + extension when stems collide."""
    paths = list(paths)
    stems = [p.stem for p in paths]
    out = {}
    for p, s in zip(paths, stems):
        name = s if stems.count(s) == 1 else f"{s}_{p.suffix.lstrip('.').lower()}"
        out[name] = p
    return out


#: Prefix of analytic shape names in a benchmark, so they never collide with mesh names.
ANALYTIC_PREFIX = "analytic_"


def is_flat(vertices, rel_tol: float = 1e-6) -> bool:
    """True when the vertices span no volume (a planar, 2-D mesh): smallest principal
    extent <= rel_tol x bounding-box diagonal. Such meshes (alligator.obj, woody.obj)
    make trivial clean benchmark clouds."""
    v = np.asarray(vertices, dtype=np.float64)
    c = v - v.mean(axis=0)
    diag = float(np.linalg.norm(np.ptp(v, axis=0)))
    if diag == 0:
        return True
    _, s, vt = np.linalg.svd(c, full_matrices=False)
    extent = float(np.ptp(c @ vt[-1]))
    return extent <= rel_tol * diag


def shape_catalog(meshes_dir=None, analytic: bool = True, seed: int = 0,
                  fractions=(0.7, 0.1, 0.2), drop_flat: bool = True) -> dict[str, list[tuple[str, object]]]:
    """The single source of truth for which shape goes to which split.

    Meshes (named by `mesh_names`) and analytic shapes (named `analytic_<shape>`)
    are split separately with `split_shapes(names, seed, fractions)`, so each
    split holds both kinds. The split is computed over *all* mesh names found,
    then, with `drop_flat`, planar meshes (`is_flat`) are removed from whichever
    split they fell in, so dropping them never moves another shape between
    splits. A mesh that fails to load is kept here (the benchmark skips it with
    a warning). Returns `{split: [(name, source), ...]}` where source is a mesh
    `Path` or an analytic shape name (`str`, for `sne.data.shapes`).
    """
    out = {"train": [], "val": [], "test": []}
    if meshes_dir is not None:
        by_name = mesh_names(list_meshes(meshes_dir))
        for split, names in split_shapes(list(by_name), seed, fractions).items():
            for nm in names:
                if drop_flat:
                    try:
                        if is_flat(load_mesh(by_name[nm])[0]):
                            continue
                    except (ValueError, OSError):
                        pass
                out[split].append((nm, by_name[nm]))
    if analytic:
        from .shapes import ANALYTIC_SHAPES

        for split, names in split_shapes(list(ANALYTIC_SHAPES), seed, fractions).items():
            out[split] += [(ANALYTIC_PREFIX + nm, nm) for nm in names]
    return out
