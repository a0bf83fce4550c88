"""`sne make-benchmark`: write a PCPNet-layout benchmark from meshes and analytic shapes.

Layout (exactly PCPNet's, so `sne eval` runs unchanged on the real dataset):

* per shape and variant: `<stem>.xyz` ("x y z" per line), `<stem>.normals`
  ("nx ny nz", ground truth), `<stem>.pidx` (query point indices, one per
  line, random order, drawn without replacement);
  stem = `<shape>` + the variant's suffix (see `sne.data.sampling.VARIANTS`):
  clean `<shape>`, `<shape>_noise_white_1.20e-03`, `_6.00e-03`, `_1.20e-02`,
  `<shape>_ddist_minmax_layers` (striped), `<shape>_ddist_minmax` (gradient);
  and, unless `--no-scan`, `<shape>_scan` (the `scan` category, not a PCPNet one);
* list files `testset_<variant>.txt` (one stem per line; `testset_scan.txt`) and
  `testset_all.txt` (every stem);
* `benchmark.json`: the generator settings and the shape list (not read by eval).

Sampling: a shape's clean cloud is one area-uniform sample of `--points` points;
the three noise variants add Gaussian noise to that same clean cloud and share
its `.pidx` (as in PCPNet). Each density variant is a fresh sample with exactly
`--points` points (see `sne.data.sampling.make_variant`) and its own `.pidx`. Meshes
are normalised first (bounding box centred, diagonal 1), like the analytic
shapes. Every random draw is seeded from (`--seed`, shape name, variant), so a
shape's files do not depend on which other shapes are written.

The `scan` category is a multi-view virtual range scan (`sne.data.scanner.scan`, default
sensor parameters drawn per shape) of exactly `--points` points: occlusion, scan-line
anisotropy, range- and incidence-dependent depth noise, grazing dropout, mixed
density, and a few outliers and mixed pixels. Its `.pidx` holds only points on the
surface (`sne.data.scanner.SURFACE`): outliers and mixed pixels stay in the cloud, so they
disturb the estimate around them, but are never scored. `sne eval` reports it as its
own row, outside the six-category PCPNet average.
"""
from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import numpy as np

from .._atomic import atomic_write
from ..io import write_normals, write_pidx, write_xyz
from . import sampling

SPLITS = ("test", "train", "val", "all")


def _rng(seed: int, *keys) -> np.random.Generator:
    h = hashlib.sha256(":".join(str(k) for k in (seed,) + keys).encode()).digest()
    return np.random.default_rng([int.from_bytes(h[i:i + 4], "little") for i in range(0, 16, 4)])


def write_shape_files(folder: Path, stem: str, points, normals, pidx) -> None:
    """Write `<stem>.xyz`, `<stem>.normals` and `<stem>.pidx` into `folder` (atomically each),
    with sne.io's one text writer."""
    write_xyz(folder / f"{stem}.xyz", points)
    write_normals(folder / f"{stem}.normals", normals)
    write_pidx(folder / f"{stem}.pidx", pidx)


def _sources(kind_source):
    """(sampler, scan source) for a catalog source (mesh Path or analytic name): the sampler
    is (n, rng) -> (points, normals); the scan source the normalised (vertices, faces) pair
    or the analytic name."""
    if isinstance(kind_source, Path):
        v, f = sampling.load_mesh(kind_source)
        v = sampling.normalize_vertices(v)
        return (lambda n, rng: sampling.sample_mesh(v, f, n, rng)), (v, f)
    from .shapes import sample_analytic

    return (lambda n, rng: sample_analytic(kind_source, n, rng)), kind_source


def generate_scan(folder: Path, name: str, scan_source, n_points: int, n_queries: int, seed: int):
    """Write `<name>_scan` (see the module doc); returns (stem, scan params with the counts)."""
    from . import scanner

    rng = _rng(seed, name, sampling.SCAN_VARIANT.name)
    s = scanner.scan(scan_source, n_points, rng)
    surface = np.flatnonzero(s.flags == scanner.SURFACE)
    if len(surface) < n_queries:  # pragma: no cover - needs a scan that is > ~5 % outliers
        raise ValueError(f"{name}: the scan has only {len(surface)} surface points, fewer than --queries")
    pidx = rng.choice(surface, size=n_queries, replace=False)
    stem = name + sampling.SCAN_VARIANT.suffix
    write_shape_files(folder, stem, s.points, s.normals, pidx)
    info = dict(s.params, outliers=int(np.sum(s.flags == scanner.OUTLIER)),
                mixed_pixels=int(np.sum(s.flags == scanner.MIXED)))
    return stem, info


def generate_shape(folder: Path, name: str, fn, n_points: int, n_queries: int, seed: int) -> list[str]:
    """Write the six PCPNet variants of one shape; returns the stems written, in VARIANTS order."""
    stems = []
    clean_p, clean_n = fn(n_points, _rng(seed, name, "clean"))
    clean_pidx = _rng(seed, name, "pidx").choice(n_points, size=n_queries, replace=False)
    for vname, var in sampling.VARIANTS.items():
        stem = name + var.suffix
        if var.kind == "clean":
            p, nr, pidx = clean_p, clean_n, clean_pidx
        elif var.kind == "noise":
            p = sampling.add_gaussian_noise(clean_p, var.params["sigma_frac"], _rng(seed, name, vname))
            nr, pidx = clean_n, clean_pidx
        else:
            rng = _rng(seed, name, vname)
            p, nr = sampling.make_variant(fn, var, n_points, rng)
            pidx = rng.choice(n_points, size=n_queries, replace=False)
        write_shape_files(folder, stem, p, nr, pidx)
        stems.append(stem)
    return stems


def make_benchmark(out, *, meshes=None, analytic: bool = False, points: int = 100_000, queries: int = 5000,
                   seed: int = 0, split: str = "test", scan: bool = True) -> dict:
    """Write a benchmark folder (see the module doc); returns its manifest (`benchmark.json`).

    out: folder (created if missing). meshes: folder of meshes or None; analytic: add
    the analytic shapes; points / queries: per cloud; split: which shapes of
    `sampling.split_shapes` (or "all"); scan: also the `scan` category.
    ValueError for arguments that cannot work (and when no shape could be written).
    """
    if meshes is None and not analytic:
        raise ValueError("give meshes, analytic shapes, or both")
    if points < 1:
        raise ValueError(f"points must be >= 1, got {points}")
    if not 1 <= queries <= points:
        raise ValueError(f"queries must be in [1, points={points}], got {queries}")
    if split not in SPLITS:
        raise ValueError(f"split must be one of {', '.join(SPLITS)}, got {split!r}")
    if meshes is not None and not Path(meshes).is_dir():
        raise ValueError(f"meshes {meshes}: not a folder")
    catalog = sampling.shape_catalog(meshes, analytic, seed)
    chosen = [s for sp in ("train", "val", "test") for s in catalog[sp]] if split == "all" else catalog[split]
    chosen = sorted(chosen, key=lambda s: s[0])
    if not chosen:
        raise ValueError(f"no shapes in the {split} split")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)

    with_scan = bool(scan)
    lists: dict[str, list[str]] = {v: [] for v in sampling.VARIANTS}
    if with_scan:
        lists[sampling.SCAN_VARIANT.name] = []
    written, skipped, scans = [], [], {}
    for i, (name, src) in enumerate(chosen):
        try:
            fn, scan_source = _sources(src)
        except (ValueError, OSError) as exc:
            print(f"sne make-benchmark: warning: skipping {src}: {exc}", file=sys.stderr)
            skipped.append(name)
            continue
        stems = generate_shape(out, name, fn, points, queries, seed)
        for vname, stem in zip(sampling.VARIANTS, stems):
            lists[vname].append(stem)
        if with_scan:
            stem, scans[name] = generate_scan(out, name, scan_source, points, queries, seed)
            lists[sampling.SCAN_VARIANT.name].append(stem)
        written.append(name)
        print(f"[{i + 1}/{len(chosen)}] {name}", file=sys.stderr)
    if not written:
        raise ValueError("no shape could be written")

    every = []
    for vname, stems in lists.items():
        _write_lines(out / f"testset_{vname}.txt", stems)
        every += stems
    _write_lines(out / "testset_all.txt", every)
    manifest = {
        "seed": seed, "split": split, "points": points, "queries": queries,
        "meshes": str(meshes) if meshes is not None else None, "analytic": bool(analytic),
        "shapes": written, "skipped": skipped,
        "variants": {k: {"suffix": v.suffix, "kind": v.kind, **v.params} for k, v in sampling.VARIANTS.items()},
    }
    if with_scan:
        from .scanner import DEFAULTS

        manifest["variants"]["scan"] = {"suffix": sampling.SCAN_VARIANT.suffix, "kind": "scan",
                                        "defaults": DEFAULTS, "per_shape": scans}
    with atomic_write(out / "benchmark.json", "w") as fh:
        json.dump(manifest, fh, indent=2)
    print(f"wrote {len(written)} shapes x {len(lists)} variants to {out}", file=sys.stderr)
    return manifest


def _write_lines(path: Path, lines: list[str]) -> None:
    with atomic_write(path, "w") as fh:
        fh.write("".join(f"{s}\n" for s in lines))
