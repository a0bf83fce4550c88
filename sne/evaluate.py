"""The PCPNet evaluation protocol: score a method, or predicted normals, on a benchmark folder.

Protocol (as in PCPNet and its successors): for every shape named in a list
file, the unoriented angle RMSE (degrees) over the points listed in
`<shape>.pidx`; a list's figure is the mean of its shapes' RMSEs; "average" is
the mean over the six PCPNet categories present (`sne.metrics.CATEGORIES`).
Works unchanged on the real PCPNet dataset folder. Other lists (`testset_scan` of
`sne make-benchmark`, custom lists) get their own row after the average and never
enter it; each category's `in_average` says which kind it is.

Predicted `.normals` files (`--pred DIR`) may hold one row per point of the
cloud or one row per `.pidx` entry (PCPNet's own output), like PCPNet's
evaluation script accepts.

PGP curves (`--plot`): for each category, the mean over its shapes of the
shape's PGP(alpha) (fraction of query points with error < alpha), alpha 0..30.
"""
from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from . import metrics
from .io import read_normals, read_pidx, read_xyz


# --------------------------------------------------------------------------- lists
def resolve_lists(data_dir: Path, lists: Sequence | None) -> list[Path]:
    """List-file paths: given ones (paths or bare names in data_dir), or every testset_*.txt but _all."""
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise FileNotFoundError(f"{data_dir}: benchmark folder does not exist")
    if not lists:
        found = sorted(p for p in data_dir.glob("testset_*.txt") if p.name != "testset_all.txt")
        if not found:
            raise FileNotFoundError(f"{data_dir}: no testset_*.txt list files")
        order = list(metrics.CATEGORIES) + list(metrics.EXTRA_CATEGORIES)
        return sorted(found, key=lambda p: (order.index(p.stem) if p.stem in order else len(order), p.name))
    out = []
    for item in lists:
        cand = [Path(item), data_dir / str(item), data_dir / f"{item}.txt"]
        hit = next((c for c in cand if c.is_file()), None)
        if hit is None:
            raise FileNotFoundError(f"list file {item}: not found (looked for {', '.join(map(str, cand))})")
        out.append(hit)
    return out


def read_list(path: Path) -> list[str]:
    names = [ln.strip() for ln in Path(path).read_text().splitlines()]
    names = [n for n in names if n and not n.startswith("#")]
    if not names:
        raise ValueError(f"{path}: list file names no shape")
    return names


# --------------------------------------------------------------------------- core
def _select(normals: np.ndarray, pidx: np.ndarray, n_points: int, what: str) -> np.ndarray:
    normals = np.asarray(normals)
    if normals.ndim != 2 or normals.shape[1] != 3:
        raise ValueError(f"{what}: expected (N, 3) normals, got shape {normals.shape}")
    if len(normals) == len(pidx) and len(normals) != n_points:
        return normals
    if len(normals) == n_points:
        return normals[pidx]
    raise ValueError(f"{what}: has {len(normals)} rows; expected {n_points} (one per point) "
                     f"or {len(pidx)} (one per .pidx entry)")


def _score(data_dir: Path, lists: Sequence | None, shape_errors: Callable[[str], np.ndarray], label) -> dict:
    data_dir = Path(data_dir)
    list_paths = resolve_lists(data_dir, lists)
    cache: dict[str, np.ndarray] = {}
    categories = {}
    for lp in list_paths:
        names = read_list(lp)
        rmses = []
        for nm in names:
            if nm not in cache:
                cache[nm] = shape_errors(nm)
            rmses.append(float(np.sqrt(np.mean(cache[nm] ** 2))))
        categories[lp.stem] = {"rmse": float(np.mean(rmses)), "shapes": len(names),
                               "display": metrics.display_name(lp.stem),
                               "in_average": lp.stem in metrics.CATEGORIES}
        categories[lp.stem]["_names"] = names
    result = {
        "method": label,
        "categories": categories,
        "average": metrics.average_over_categories({k: v["rmse"] for k, v in categories.items()}),
        "per_shape": {nm: float(np.sqrt(np.mean(e**2))) for nm, e in cache.items()},
    }
    result["_errors"] = cache
    return result


def _public(result: dict) -> dict:
    """Drop the private keys (errors arrays, names) used for plotting."""
    out = {k: v for k, v in result.items() if not k.startswith("_")}
    out["categories"] = {c: {k: v for k, v in d.items() if not k.startswith("_")}
                         for c, d in result["categories"].items()}
    return out


def _load_shape(data_dir: Path, name: str):
    pts = read_xyz(data_dir / f"{name}.xyz")
    gt = read_normals(data_dir / f"{name}.normals")
    pidx = read_pidx(data_dir / f"{name}.pidx")
    if len(gt) != len(pts):
        raise ValueError(f"{data_dir / (name + '.normals')}: {len(gt)} rows but the .xyz has {len(pts)} points")
    if len(pidx) and pidx.max() >= len(pts):
        raise ValueError(f"{data_dir / (name + '.pidx')}: index {pidx.max()} out of range for {len(pts)} points")
    return pts, gt, pidx


def evaluate_normals_fn(data_dir, lists, fn: Callable, label: str = "custom", _private: bool = False) -> dict:
    """Score `fn(points (N, 3) float32, pidx (M,) int64) -> normals (M, 3)` (or (N, 3)) on a benchmark.

    Returns the same structure as `evaluate`.
    """
    data_dir = Path(data_dir)

    def errors(name):
        pts, gt, pidx = _load_shape(data_dir, name)
        pred = _select(fn(pts, pidx), pidx, len(pts), f"normals returned for {name}")
        return metrics.angle_errors_deg(pred, gt[pidx])

    res = _score(data_dir, lists, errors, label)
    return res if _private else _public(res)


def _method_fn(method: str, k, weights=None, workers=None, queries_only: bool = False, **opts) -> Callable:
    """fn(points, pidx) for `sne.estimate_normals`. pca/jet and the sne cover run on the whole
    cloud, as `sne estimate` does, and are scored at the .pidx points; with `queries_only` the
    sne cover covers the .pidx points only (fewer patches, slightly different normals), and
    per-point mode always runs one patch per .pidx point."""
    from . import estimate_normals

    kw = dict(opts)
    if queries_only and method != "sne":
        raise ValueError("queries_only applies to method 'sne' only")
    if method == "sne":
        if k is not None:
            raise ValueError("k is not used by method 'sne' (the model fixes its patch size)")
        if weights is not None:
            kw["weights"] = weights
        if workers is not None:
            kw["threads"] = None if workers == -1 else workers
        if queries_only or kw.get("mode", "cover") == "per-point":
            return lambda points, pidx: estimate_normals(points, method="sne", query_indices=pidx, **kw)
        return lambda points, pidx: estimate_normals(points, method="sne", **kw)
    if workers is not None:
        kw["workers"] = workers
    return lambda points, pidx: estimate_normals(points, method=method, k=k, **kw)


def evaluate(data_dir, lists=None, method: str | None = None, k: int | None = None, pred_dir=None,
             _private: bool = False, **opts) -> dict:
    """Run the PCPNet protocol for `method` (pca/jet/sne) or the `.normals` files in `pred_dir`.

    Returns `{"method": str, "categories": {list_stem: {"rmse", "shapes", "display"}},
    "average": float | None, "per_shape": {stem: rmse}}`. `opts` (weights, workers,
    ...) go to `sne.estimate_normals`.
    """
    if (method is None) == (pred_dir is None):
        raise ValueError("give exactly one of method and pred_dir")
    data_dir = Path(data_dir)
    if pred_dir is not None:
        pred_dir = Path(pred_dir)
        if not pred_dir.is_dir():
            raise FileNotFoundError(f"{pred_dir}: prediction folder does not exist")

        def errors(name):
            pts, gt, pidx = _load_shape(data_dir, name)
            f = pred_dir / f"{name}.normals"
            if not f.is_file():
                raise FileNotFoundError(f"{f}: missing predicted normals for shape {name}")
            pred = _select(read_normals(f), pidx, len(pts), str(f))
            return metrics.angle_errors_deg(pred, gt[pidx])

        res = _score(data_dir, lists, errors, f"pred:{pred_dir}")
    else:
        if method not in ("pca", "jet", "sne"):
            raise ValueError(f"method must be one of pca, jet, sne, got {method!r}")
        label = method if k is None else f"{method} k={k}"
        res = evaluate_normals_fn(data_dir, lists, _method_fn(method, k, **opts), label, _private=True)
    return res if _private else _public(res)


# --------------------------------------------------------------------------- output
def markdown_table(result: dict) -> str:
    """The PCPNet categories, their average, then the other lists (not in the average)."""
    lines = [f"| Category ({result['method']}) | RMSE (deg) | Shapes |", "|---|---:|---:|"]
    cats = result["categories"].items()
    for c, d in [(c, d) for c, d in cats if c in metrics.CATEGORIES]:
        lines.append(f"| {d.get('display', c)} | {d['rmse']:.2f} | {d['shapes']} |")
    if result["average"] is not None:
        lines.append(f"| **Average** (PCPNet categories) | **{result['average']:.2f}** | |")
    for c, d in [(c, d) for c, d in cats if c not in metrics.CATEGORIES]:
        lines.append(f"| {d.get('display', c)} | {d['rmse']:.2f} | {d['shapes']} |")
    return "\n".join(lines)


def plot_pgp(result: dict, path: Path, alphas=metrics.DEFAULT_ALPHAS) -> None:
    """PGP curves, one per category (mean of per-shape PGP), as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ._atomic import atomic_write

    fig, ax = plt.subplots(figsize=(6, 4.5))
    for c, d in result["categories"].items():
        curves = [metrics.pgp(result["_errors"][nm], alphas) for nm in d["_names"]]
        ax.plot(alphas, np.mean(curves, axis=0), label=d.get("display", c))
    ax.set_xlabel("angle threshold (deg)")
    ax.set_ylabel("PGP (fraction of points)")
    ax.set_xlim(alphas[0], alphas[-1])
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    ax.set_title(f"PGP: {result['method']}")
    fig.tight_layout()
    with atomic_write(path, "wb") as fh:
        fig.savefig(fh, format="png", dpi=100)
    plt.close(fig)
