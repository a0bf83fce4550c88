"""Sensor (scanner) positions stored with a cloud, for orienting normals towards them.

Stage: after `read_cloud`, before `sne.orient_normals(..., viewpoint=...)`. In: a `Cloud`.
Out: the sensor position of every point, `(N, 3)` float64, or None.

Where files keep them:
* per-point columns (PLY vertex properties, LAS/LAZ extra bytes, `.npy` structured fields,
  PCD fields): x/y/z fields under a common prefix. Recognised prefixes, in this order:
  ``sensor``, ``scanner``, ``viewpoint``, ``vp`` (PCL's ``PointWithViewpoint``: vp_x vp_y
  vp_z), ``origin``, ``scan_origin``, ``sensor_origin``, ``scanner_origin``, with ``_``,
  ``.`` or nothing before x/y/z (``sensor_x``, ``scannerX``), any case. Other names can be
  given explicitly (`fields=`; `.xyz` columns are ``col3``, ``col4``, ...).
* a PCD header's VIEWPOINT (one position): read by the CLI as before (`Cloud.meta`).

What cannot be read: a LAS point record has no sensor position. Scanners that export one
write it as extra bytes (read here when named as above); otherwise it must come from the
trajectory (an SBET/GNSS file matched by GPS time) or the scan's registration, which are
not part of the point file: pass `--viewpoint X Y Z` for a static scan instead.
"""
from __future__ import annotations

import numpy as np

from ._common import Cloud

__all__ = ["SENSOR_PREFIXES", "pcd_viewpoint", "sensor_positions"]

SENSOR_PREFIXES = ("sensor", "scanner", "viewpoint", "vp", "origin", "scan_origin", "sensor_origin",
                   "scanner_origin")
_SEPARATORS = ("_", ".", "")


def _find_fields(names) -> tuple[str, str, str] | None:
    lower = {str(n).lower(): n for n in names}
    for prefix in SENSOR_PREFIXES:
        for sep in _SEPARATORS:
            hit = [lower.get(f"{prefix}{sep}{axis}") for axis in "xyz"]
            if all(h is not None for h in hit):
                return tuple(hit)  # type: ignore[return-value]
    return None


def pcd_viewpoint(meta: dict) -> np.ndarray | None:
    """A .pcd header's VIEWPOINT translation `(3,)` float64 (`meta` of the cloud or stream
    source), or None for other formats, the default origin, or a value that is not numbers."""
    vp = meta.get("viewpoint") if meta.get("format") == ".pcd" else None
    if not vp:
        return None
    try:
        xyz = np.asarray([float(v) for v in vp[:3]])
    except (TypeError, ValueError):
        return None
    return xyz if np.isfinite(xyz).all() and np.any(xyz != 0) else None


def sensor_positions(cloud: Cloud, fields=None) -> tuple[np.ndarray, tuple[str, str, str]] | None:
    """The per-point sensor positions of `cloud` and the three property names they came from,
    or None when it has none.

    fields: three property names to use instead of looking for the common ones (see the
        module doc); a missing name or a non-numeric or multi-column field raises ValueError.
    Returns `((N, 3) float64, (name_x, name_y, name_z))`. Rows with NaN/inf stay NaN/inf
    (the caller decides); positions are in the cloud's coordinates.
    """
    props = cloud.properties or {}
    if fields is not None:
        fields = tuple(fields)
        if len(fields) != 3:
            raise ValueError(f"sensor fields: expected three names (x y z), got {len(fields)}")
        missing = [f for f in fields if f not in props]
        if missing:
            have = ", ".join(map(str, props)) or "none"
            raise ValueError(f"sensor fields: no property {missing[0]!r} in the cloud (it has: {have})")
        names = fields
    else:
        names = _find_fields(props)
        if names is None:
            return None
    cols = []
    for name in names:
        col = np.asarray(props[name])
        if col.ndim != 1 or col.shape[0] != len(cloud) or col.dtype.kind not in "biuf":
            raise ValueError(f"sensor field {name!r}: expected one number per point, got shape {col.shape} "
                             f"dtype {col.dtype}")
        cols.append(col.astype(np.float64))
    return np.column_stack(cols), names
