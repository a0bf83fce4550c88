"""Local patches for the learned model: k-NN patches in a canonical PCA frame.

``extract(points, centers, patch_size)`` returns, per centre ``c``, its
``P = patch_size`` nearest points (nearest first), expressed as

    local = (p - c) @ R / r

where

* ``c`` is the centre coordinate (``centers[b]``), not the patch mean;
* ``R`` (3x3, columns = axes) holds the eigenvectors of the patch covariance
  (mean-centred, accumulated in float64), sorted by DESCENDING eigenvalue, so
  the local z axis is the smallest-variance direction (~ the surface normal);
* sign convention (deterministic, rotation-covariant): column j = 0, 1 is
  signed so that the third moment ``sum_i (local[i, j])**3 > 0``; where that
  moment is ~0 (``|m3| <= 1e-6 * sum_i |local[i, j]|**3``, e.g. symmetric
  grids), the column's largest-|.| component is made positive instead
  (first such component on ties). Column 2 = column 0 x column 1, so ``R`` is a
  proper rotation (det = +1);
* ``r`` = distance from ``c`` to the farthest patch point, so the largest
  row norm of ``local`` is 1. For an all-duplicate patch (r = 0) ``local`` is
  all zeros, ``radii`` is 0 and ``R`` is the identity.

Normals predicted in the local frame go back with ``to_world`` (``n_world =
R @ n_local``); targets go into the frame with ``to_local``. Both accept NumPy
arrays or torch tensors.

Patch size rule: ``patch_size > N`` raises ValueError unless
``allow_smaller=True``, in which case ``P = N``.

``graph(local, k)`` builds the in-patch k-NN graph used by the edge-conv
layers: row i lists i itself first (self-loop, distance 0, as in DGCNN, so a
max over neighbours includes the centre), then its k-1 nearest other points.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from . import _core
from ._validate import as_array3, check_int, resolve_workers
from .knn import KDTree

__all__ = ["Patches", "extract", "extract_at", "graph", "to_world", "to_local"]


class Patches(NamedTuple):
    """Output of :func:`extract` (B centres, P points per patch)."""

    indices: np.ndarray  #: (B, P) int64 indices into the points, nearest first
    local: np.ndarray  #: (B, P, 3) float32 (p - c) @ R / r
    rotations: np.ndarray  #: (B, 3, 3) float32 R, columns = PCA axes (desc. variance)
    radii: np.ndarray  #: (B,) float32 r, in the caller's units


def _resolve_tree(points, tree: KDTree | None) -> KDTree:
    if tree is None:
        if points is None:
            raise ValueError("points: expected an (N, 3) array (or pass tree=)")
        return KDTree(points)
    if not isinstance(tree, KDTree):
        raise TypeError(f"tree: expected an sne.KDTree, got {type(tree).__name__}")
    if points is not None:
        shape = np.shape(points)
        if shape != (tree.n, 3):
            raise ValueError(f"points: shape {shape} does not match tree with {tree.n} points")
    return tree


def extract(points, centers, patch_size: int = 700, *, tree: KDTree | None = None,
            workers: int = -1, allow_smaller: bool = False) -> Patches:
    """Extract one canonical patch per centre.

    Parameters
    ----------
    points : array_like (N, 3) or None
        The cloud. May be None when ``tree`` is given. If ``tree`` is given the
        points are not re-read (only their shape is checked), so pass the
        points the tree was built on.
    centers : array_like (B, 3)
        Patch centres (any coordinates; typically cloud points). B may be 0.
    patch_size : int
        P, points per patch (the centre itself included when it is a cloud point).
    tree : sne.KDTree, optional
        Prebuilt tree over ``points``, to reuse across calls.
    workers : int
        -1 = all cores, or a positive thread count.
    allow_smaller : bool
        If True and ``patch_size > N``, use ``P = N`` instead of raising.

    Returns
    -------
    Patches(indices (B, P) int64, local (B, P, 3) float32,
            rotations (B, 3, 3) float32, radii (B,) float32)
    """
    tree = _resolve_tree(points, tree)
    return _extract(tree, tree._queries(centers, "centers"), patch_size, workers, allow_smaller)


def _extract(tree: KDTree, centers_internal: np.ndarray, patch_size, workers, allow_smaller) -> Patches:
    """`extract` with `(B, 3)` float32 centres already in the tree's internal frame."""
    P = check_int(patch_size, "patch_size")
    if P > tree.n:
        if not allow_smaller:
            raise ValueError(
                f"patch_size: {P} exceeds the number of points ({tree.n}); "
                "pass allow_smaller=True to use P = N")
        P = tree.n
    idx, local, rot, rad = _core.extract_patches(tree._tree, centers_internal, P, resolve_workers(workers))
    if tree.frame.scale != 1.0:
        rad = (rad.astype(np.float64) * tree.frame.scale).astype(np.float32)
    return Patches(idx, local, rot, rad)


def extract_at(points, center_indices, patch_size: int = 700, *, tree: KDTree | None = None,
               workers: int = -1, allow_smaller: bool = False) -> Patches:
    """:func:`extract` with centres given as indices into the cloud, shape (B,)."""
    tree = _resolve_tree(points, tree)
    ci = np.asarray(center_indices)
    if ci.ndim != 1 or not (np.issubdtype(ci.dtype, np.integer) or ci.size == 0):
        raise ValueError(f"center_indices: expected a 1-d integer array, got shape {ci.shape} "
                         f"dtype {ci.dtype}")
    ci = ci.astype(np.int64, copy=False)
    if ci.size and (ci.min() < 0 or ci.max() >= tree.n):
        raise ValueError(f"center_indices: values must be in [0, {tree.n}), got "
                         f"[{ci.min()}, {ci.max()}]")
    return _extract(tree, np.ascontiguousarray(tree.internal[ci]), patch_size, workers, allow_smaller)


def _is_torch(x) -> bool:
    return type(x).__module__.startswith("torch")


def graph(local, k: int = 16, *, workers: int = -1):
    """In-patch k-NN graph of ``local`` (B, P, 3) -> (B, P, k) int64.

    ``out[b, i, 0] == i`` (self-loop); ``out[b, i, 1:]`` are the k-1 nearest
    other points of the patch, ascending by distance (ties by index). Indices
    are in 0..P-1. Requires 1 <= k <= P. A torch tensor input gives a torch
    tensor output (computed on CPU, returned on the input's device).
    """
    device = None
    if _is_torch(local):
        device = local.device
        local = local.detach().cpu().numpy()
    x = as_array3(local, "local", ndim=3, allow_empty=True)
    k = check_int(k, "k")
    if x.shape[1] == 0:
        raise ValueError(f"local: expected P >= 1 points per patch, got shape {x.shape}")
    if k > x.shape[1]:
        raise ValueError(f"k: expected k <= P ({x.shape[1]}), got {k}")
    out = _core.patch_graph(x, k, resolve_workers(workers))
    if device is not None:
        import torch

        return torch.from_numpy(out).to(device)
    return out


def _check_frame(v, rotations):
    if tuple(rotations.shape[-2:]) != (3, 3) or rotations.ndim != 3:
        raise ValueError(f"rotations: expected shape (B, 3, 3), got {tuple(rotations.shape)}")
    B = rotations.shape[0]
    if v.ndim not in (2, 3) or v.shape[0] != B or v.shape[-1] != 3:
        raise ValueError(f"vectors: expected shape (B, 3) or (B, P, 3) with B = {B}, "
                         f"got {tuple(v.shape)}")


def _apply(v, rotations, transpose: bool):
    _check_frame(v, rotations)
    if _is_torch(v) or _is_torch(rotations):
        import torch

        v = torch.as_tensor(v)
        R = torch.as_tensor(rotations, dtype=v.dtype, device=v.device)
        Rm = R if transpose else R.transpose(-1, -2)
        if v.ndim == 2:
            return torch.matmul(v.unsqueeze(1), Rm).squeeze(1)
        return torch.matmul(v, Rm)
    v = np.asarray(v)
    R = np.asarray(rotations)
    Rm = R if transpose else np.swapaxes(R, -1, -2)
    if v.ndim == 2:
        return np.matmul(v[:, None, :], Rm)[:, 0, :]
    return np.matmul(v, Rm)


def to_world(v_local, rotations):
    """Local-frame vectors (B, 3) or (B, P, 3) -> world: ``v_world = R @ v_local``."""
    return _apply(v_local, rotations, transpose=False)


def to_local(v_world, rotations):
    """World vectors (B, 3) or (B, P, 3) -> local frame: ``v_local = R^T @ v_world``."""
    return _apply(v_world, rotations, transpose=True)
