"""Normal-estimation metrics, PCPNet protocol (maths only; file handling is in `sne.evaluate`).

* Errors are **unoriented**: the angle between the lines spanned by the two
  normals, arccos(clip(|n_pred . n_gt|, 0, 1)) in degrees, so a flipped normal
  scores 0. Both vectors are normalised first. A zero (or non-finite) predicted
  or ground-truth vector scores 90 degrees, the worst unoriented error, so a
  method cannot gain by abstaining.
* Per shape: RMSE of the angle errors over the `.pidx` query points.
* Per category: mean of the shape RMSEs; "average": mean over the six PCPNet
  categories (`CATEGORIES`) only. Other lists, such as `sne make-benchmark`'s
  `testset_scan` (`EXTRA_CATEGORIES`), are reported on their own.
"""
from __future__ import annotations

from collections import OrderedDict

import numpy as np

__all__ = ["CATEGORIES", "DEFAULT_ALPHAS", "EXTRA_CATEGORIES", "angle_errors_deg", "average_over_categories",
           "display_name", "pgp", "rmse_deg"]

#: PCPNet's six test lists, in table order, with display names.
CATEGORIES: OrderedDict[str, str] = OrderedDict(
    [
        ("testset_no_noise", "No noise"),
        ("testset_low_noise", "Low noise"),
        ("testset_med_noise", "Med noise"),
        ("testset_high_noise", "High noise"),
        ("testset_vardensity_striped", "Stripes"),
        ("testset_vardensity_gradient", "Gradient"),
    ]
)

#: Categories of our own benchmark beyond PCPNet's six, in table order: reported, never averaged.
EXTRA_CATEGORIES: OrderedDict[str, str] = OrderedDict([("testset_scan", "Scan")])

DEFAULT_ALPHAS = np.arange(0, 31)


def display_name(category: str) -> str:
    """Table name of a list stem (`testset_med_noise` -> `Med noise`); unknown lists keep their stem."""
    return CATEGORIES.get(category) or EXTRA_CATEGORIES.get(category) or category


def _as_vectors(a, name: str) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name} must have shape (M, 3), got {a.shape}")
    return a


def angle_errors_deg(pred, gt) -> np.ndarray:
    """Unoriented angle errors in degrees, `(M,)` float64.

    pred, gt: `(M, 3)`; any scale (both are normalised). A zero or non-finite
    row in either scores 90 degrees.
    """
    p = _as_vectors(pred, "pred")
    g = _as_vectors(gt, "gt")
    if p.shape != g.shape:
        raise ValueError(f"pred and gt must have the same shape, got {p.shape} and {g.shape}")
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        pn = np.linalg.norm(p, axis=1)
        gn = np.linalg.norm(g, axis=1)
        valid = (pn > 0) & (gn > 0) & np.isfinite(pn) & np.isfinite(gn)
        cos = np.zeros(len(p))
        cos[valid] = np.abs(np.sum(p[valid] * g[valid], axis=1)) / (pn[valid] * gn[valid])
    return np.degrees(np.arccos(np.clip(cos, 0.0, 1.0)))


def rmse_deg(pred, gt) -> float:
    """sqrt(mean(angle_errors_deg(pred, gt) ** 2)): PCPNet's per-shape figure, in degrees."""
    err = angle_errors_deg(pred, gt)
    if err.size == 0:
        raise ValueError("pred and gt are empty: RMSE of no points is undefined")
    return float(np.sqrt(np.mean(err**2)))


def pgp(errors, alphas=DEFAULT_ALPHAS) -> np.ndarray:
    """PGP(alpha): fraction of points whose error is strictly below each alpha (degrees).

    errors: `(M,)` degrees; alphas: `(A,)`. Returns `(A,)` float64 in [0, 1].
    """
    e = np.asarray(errors, dtype=np.float64).reshape(-1)
    a = np.asarray(alphas, dtype=np.float64).reshape(-1)
    if e.size == 0:
        raise ValueError("errors is empty")
    e = np.sort(e)
    return np.searchsorted(e, a, side="left") / e.size


def average_over_categories(category_rmse: dict) -> float | None:
    """Mean over those of the six PCPNet categories present in `category_rmse` (None if none).
    Any other key (`testset_scan`, a custom list) is ignored."""
    vals = [category_rmse[c] for c in CATEGORIES if c in category_rmse]
    return float(np.mean(vals)) if vals else None
