"""The input boundary: every entry point turns user input into the internal form here.

Stage: first, before any kd-tree, patch, model or classical fit.

In: a cloud as a NumPy array of any real dtype, a list, a torch tensor (any device,
``requires_grad``, bfloat16/half) or an ``open3d.geometry.PointCloud``; shape `(N, 3)`.
Out: an `InternalCloud`: the finite rows as `(M, 3)` float32 in an internal frame,
the frame itself (float64 centre and a power-of-two scale), and the mask of finite
rows.

Why an internal frame: georeferenced clouds (UTM, x ~ 4.5e6) cast to float32 keep
only ~0.5 m of resolution, which destroys normals on a 15 m object. Normals do not
depend on translation or scale, so the cloud is centred in float64 on its bounding
box and divided by a power of two (exact in binary floating point: an ordinary cloud
keeps exactly the float32 values it would have had after centring) so that every
internal coordinate lies in [-1, 1]. Then squared distances can neither overflow
(coordinates near 1e30) nor underflow into denormals (near 1e-30).

Also here: the integer, worker-count and thread policy checks shared by every module
(`check_int`, `check_workers`, `resolve_workers`, `available_cpus`).
"""
from __future__ import annotations

import math
import numbers
import os
import sys
import warnings
from typing import NamedTuple

import numpy as np

__all__ = [
    "Frame", "InternalCloud", "as_cloud", "as_array3", "check_int", "check_workers",
    "resolve_workers", "available_cpus", "MAX_POINTS",
]

# kd-tree and Morton indices are uint32 in the C++ core.
MAX_POINTS = 2**32 - 2


def finite_rows(a: np.ndarray) -> np.ndarray:
    """`(M,)` bool: the rows of a 2-D array `(M, C)` whose values are all finite, the same
    as `np.isfinite(a).all(axis=1)`, ~4-10x faster: one pass when everything is finite
    (the usual case), else a column at a time (NumPy reduces a length-3 inner axis slowly)."""
    if a.size == 0 or np.isfinite(a).all():
        return np.ones(a.shape[0], dtype=bool)
    ok = np.isfinite(a[:, 0])
    for j in range(1, a.shape[1]):
        ok &= np.isfinite(a[:, j])
    return ok


def column_bounds(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-column min and max `(C,)` of a 2-D array `(M, C)`, the same values as
    `a.min(axis=0)` / `a.max(axis=0)`: a column at a time, because NumPy's axis-0
    reduction over a narrow C-order array is ~15x slower (40 ms against 2.7 ms on
    (1M, 3) float32)."""
    lo = np.array([a[:, j].min() for j in range(a.shape[1])], dtype=a.dtype)
    hi = np.array([a[:, j].max() for j in range(a.shape[1])], dtype=a.dtype)
    return lo, hi


class Frame(NamedTuple):
    """The internal coordinate frame: ``user = internal * scale + center``."""

    center: np.ndarray  #: (3,) float64
    scale: float  #: a power of two, > 0

    def to_internal(self, points64: np.ndarray) -> np.ndarray:
        """`(M, 3)` float64 user coordinates -> `(M, 3)` float32 C-contiguous internal ones."""
        with np.errstate(over="ignore", invalid="ignore"):
            out = (np.asarray(points64, dtype=np.float64) - self.center) / self.scale
        return np.ascontiguousarray(out, dtype=np.float32)

    def to_user(self, internal: np.ndarray) -> np.ndarray:
        """`(M, 3)` internal coordinates -> `(M, 3)` float64 user coordinates."""
        return np.asarray(internal, dtype=np.float64) * self.scale + self.center

    @classmethod
    def fit(cls, points64: np.ndarray) -> Frame:
        """The frame of finite `(M, 3)` float64 points: bounding-box centre, and the power of
        two at or above the largest half-extent (1 for a single location)."""
        if points64.shape[0] == 0:
            return cls(np.zeros(3), 1.0)
        lo, hi = column_bounds(points64)
        center = 0.5 * lo + 0.5 * hi  # halves first: hi - lo may overflow near 1e308
        half = float(np.max(0.5 * hi - 0.5 * lo))
        if not (half > 0.0) or not math.isfinite(half):
            return cls(center, 1.0)
        return cls(center, math.ldexp(1.0, math.frexp(half)[1]))


class InternalCloud(NamedTuple):
    """Output of `as_cloud`."""

    points: np.ndarray  #: (M, 3) float32 internal coordinates of the finite rows
    frame: Frame
    valid: np.ndarray | None  #: (N,) bool finite-row mask, or None when all N rows are finite
    n_input: int  #: N, rows the caller gave


def _to_numpy(a, name: str) -> np.ndarray:
    """NumPy view of an array-like; torch tensors are detached, moved to the CPU and
    (for dtypes NumPy lacks, such as bfloat16) widened to float32 first."""
    mod = type(a).__module__
    if mod.startswith("torch"):
        import torch

        if not isinstance(a, torch.Tensor):
            raise TypeError(f"{name}: expected an array or tensor of shape (N, 3), got {type(a).__name__}")
        t = a.detach().cpu()
        if t.is_complex() or t.dtype == torch.bool:
            raise TypeError(f"{name}: expected real coordinates, got dtype {t.dtype}")
        if t.dtype in (torch.bfloat16,) or (t.is_floating_point() and t.dtype not in
                                             (torch.float16, torch.float32, torch.float64)):
            t = t.float()
        return t.numpy()
    if mod.startswith("open3d"):
        if hasattr(a, "points"):
            return np.asarray(a.points)
        raise TypeError(f"{name}: expected an open3d PointCloud, got {type(a).__name__}")
    try:
        return np.asarray(a)
    except Exception as exc:  # ragged lists and the like
        raise TypeError(f"{name}: expected an array of shape (N, 3), got {type(a).__name__} ({exc})") from None


def _real_array(a, name: str) -> np.ndarray:
    arr = _to_numpy(a, name)
    if arr.dtype == object or arr.dtype.kind not in "fiu":
        what = "real" if arr.dtype.kind in "cb" else "numeric"
        raise TypeError(f"{name}: expected {what} coordinates, got dtype {arr.dtype}")
    return arr


def _shape_text(ndim: int) -> str:
    return {2: "(N, 3)", 3: "(B, P, 3)"}.get(ndim, f"{ndim}-d (..., 3)")


def as_cloud(points, name: str = "points", *, allow_invalid: bool = False, min_points: int = 1,
             frame: Frame | None = None) -> InternalCloud:
    """Validate a whole cloud and bring it into the internal frame (see the module doc).

    points: `(N, 3)` array-like of any real dtype, a torch tensor or an open3d PointCloud.
    allow_invalid: rows with NaN/inf raise ValueError (with their count and the first
        row) unless True, in which case they are set aside (`valid` marks the others).
    min_points: fewer finite rows raise ValueError.
    frame: use this frame instead of fitting one (queries against a built tree).
    Returns an `InternalCloud`; `points` is a new float32 C-contiguous array. An
    `InternalCloud` passes through unchanged (the cloud was validated already).
    """
    if isinstance(points, InternalCloud):
        if points.points.shape[0] < min_points:
            raise ValueError(f"{name} has {points.points.shape[0]} valid point(s); at least {min_points} are needed")
        return points
    arr = _real_array(points, name)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name}: expected shape (N, 3), got {arr.shape}")
    n = int(arr.shape[0])
    if n > MAX_POINTS:
        raise ValueError(f"{name}: {n} points exceed the {MAX_POINTS} that the kd-tree's 32-bit indices hold; "
                         "split the cloud (sne estimate tiles large files)")
    with np.errstate(over="ignore", invalid="ignore"):
        a64 = np.asarray(arr, dtype=np.float64)
    finite = finite_rows(a64)
    n_bad = n - int(np.count_nonzero(finite))
    valid = None
    if n_bad:
        if not allow_invalid:
            raise ValueError(
                f"{name} has {n_bad} row(s) with NaN or inf coordinates (first at row {int(np.argmin(finite))}); "
                "remove them or pass drop_invalid=True (CLI: --drop-invalid)")
        valid = finite
        a64 = a64[finite]
    if a64.shape[0] < min_points:
        if n == 0:
            raise ValueError(f"{name} is empty (0 points): expected (N, 3) with N >= {min_points}")
        raise ValueError(f"{name} has {a64.shape[0]} valid point(s); at least {min_points} are needed")
    if frame is None:
        frame = Frame.fit(a64)
        _warn_lost_precision(arr.dtype, a64, frame, name)
    internal = frame.to_internal(a64)
    if not np.isfinite(internal).all():  # only with a given frame: a query far outside the tree's box
        raise ValueError(f"{name}: coordinates are too far (> 1e38 x the cloud's size) from the cloud")
    return InternalCloud(internal, frame, valid, n)


def _warn_lost_precision(dtype: np.dtype, a64: np.ndarray, frame: Frame, name: str) -> None:
    """Float32 (or half) input far from the origin lost its resolution before it reached
    us: say so, since only the caller can fix it (read or keep the cloud as float64)."""
    if dtype.kind != "f" or dtype.itemsize > 4 or a64.shape[0] < 2:
        return
    big = float(np.max(np.abs(a64)))
    extent = 2.0 * frame.scale
    if big > 0 and extent > 0 and np.spacing(np.asarray(big, dtype=dtype)) > 1e-4 * extent:
        warnings.warn(
            f"{name}: {dtype} coordinates of magnitude {big:.3g} have a resolution of "
            f"{float(np.spacing(np.asarray(big, dtype=dtype))):.3g}, coarse for a cloud {extent:.3g} across; "
            "pass float64 (or subtract an offset first) for accurate normals", UserWarning, stacklevel=3)


def as_array3(a, name: str, *, ndim: int = 2, allow_empty: bool = False) -> np.ndarray:
    """Finite `(..., 3)` coordinates with `ndim` dims as float32 C-contiguous, with no frame
    (for values already in a normalised frame, such as patch-local coordinates, and
    for per-row vectors). No copy when the input already is float32 C-contiguous."""
    arr = _real_array(a, name)
    if arr.ndim != ndim or arr.shape[-1] != 3:
        raise ValueError(f"{name}: expected shape {_shape_text(ndim)}, got {arr.shape}")
    if arr.size == 0 and not allow_empty:
        raise ValueError(f"{name}: expected at least one point, got shape {arr.shape}")
    with np.errstate(over="ignore", invalid="ignore"):
        out = np.ascontiguousarray(arr, dtype=np.float32)
    if not np.isfinite(out).all():
        if np.isfinite(np.asarray(arr, dtype=np.float64)).all():
            raise ValueError(f"{name}: values overflow float32 (|x| > 3.4e38)")
        raise ValueError(f"{name}: contains NaN or inf")
    return out


def check_int(value, name: str, *, lo: int | None = 1, hi: int | None = None, allow_none: bool = False):
    """`value` as a Python int in [lo, hi] (bounds None = open); None passes with allow_none.
    bool is refused (True is not a count)."""
    if value is None and allow_none:
        return None
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (numbers.Integral, np.integer)):
        raise TypeError(f"{name}: expected an int, got {type(value).__name__} {value!r}")
    value = int(value)
    if lo is not None and value < lo:
        raise ValueError(f"{name}: expected an int >= {lo}, got {value}")
    if hi is not None and value > hi:
        raise ValueError(f"{name}: expected an int <= {hi}, got {value}")
    return value


def check_workers(workers) -> int:
    """`workers` must be -1 (the CPUs this process may use) or a positive int."""
    if isinstance(workers, (bool, np.bool_)) or not isinstance(workers, (numbers.Integral, np.integer)):
        raise TypeError(f"workers: expected an int (-1 = all available CPUs, or >= 1), got {workers!r}")
    workers = int(workers)
    if workers == 0 or workers < -1:
        raise ValueError(f"workers: expected -1 (all available CPUs) or a positive int, got {workers}")
    return workers


def _cgroup_cpu_limit() -> float | None:
    """CPUs granted by the cgroup CPU quota (v2 `cpu.max`, v1 `cfs_quota/period`), or None."""
    try:
        with open("/sys/fs/cgroup/cpu.max") as fh:
            quota, period = fh.read().split()[:2]
        if quota != "max":
            return int(quota) / int(period)
        return None
    except (OSError, ValueError):
        pass
    try:
        with open("/sys/fs/cgroup/cpu/cpu.cfs_quota_us") as fh:
            quota = int(fh.read())
        with open("/sys/fs/cgroup/cpu/cpu.cfs_period_us") as fh:
            period = int(fh.read())
        if quota > 0 and period > 0:
            return quota / period
    except (OSError, ValueError):
        pass
    return None


_CPUS: int | None = None


def available_cpus() -> int:
    """The CPUs this process may use: its affinity mask, capped by the cgroup CPU quota
    (a container limited to 2 CPUs on a 64-core host gets 2, not 64)."""
    global _CPUS
    if _CPUS is None:
        try:
            n = len(os.sched_getaffinity(0))
        except (AttributeError, OSError):
            n = os.cpu_count() or 1
        quota = _cgroup_cpu_limit()
        if quota is not None:
            n = min(n, max(1, math.ceil(quota)))
        _CPUS = max(1, n)
    return _CPUS


def resolve_workers(workers) -> int:
    """The thread count for `workers`: -1 means the available CPUs, further capped by torch's
    intra-op thread count when torch is loaded (so `torch.set_num_threads(1)` also keeps
    the C++ loops on one thread and the two never oversubscribe the cores)."""
    workers = check_workers(workers)
    if workers != -1:
        return workers
    n = available_cpus()
    torch = sys.modules.get("torch")
    if torch is not None and hasattr(torch, "get_num_threads"):
        n = max(1, min(n, int(torch.get_num_threads())))
    return n
