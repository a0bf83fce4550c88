"""The cover: which patch centres the model runs on so that every point is predicted.

Stage: after de-duplication, before the model. In: `(N, 3)` points (float32, in one
frame with the kd-tree built on them), the patch size P and `cover_fraction`.
Out: `(C,)` int64 centre indices such that every (candidate) point lies in the
*inner part* of at least one centre's patch, and optionally the narrowest radius of
any cover patch holding each point (`(N,)` float64, for the merge's outlier guard).

Inner part: a patch covers its points whose in-plane distance from the centre, in the
patch's PCA frame (local x, y; the patch radius is 1), is at most `sqrt(cover_fraction)`.
Construction: greedy seeds at a wider spacing, a few Lloyd steps to even them out,
then a greedy gap fill with the true rule (see `select_centers`).
"""
from __future__ import annotations

import numpy as np

from . import patches as _patches
from ._validate import Frame, as_cloud, check_int
from .knn import KDTree

# Below this the cover degenerates into ~one patch per point (0.0001 took 76 s for 2k points).
MIN_COVER_FRACTION = 0.05
RELAX_ITERATIONS = 3  # Lloyd steps of the cover (select_centers)
COVER_BLOCK = 256  # cover candidates whose patches are extracted at once

__all__ = ["select_centers", "cover", "check_cover_fraction", "MIN_COVER_FRACTION", "RELAX_ITERATIONS"]

IDENTITY = Frame(np.zeros(3), 1.0)  # the frame of points already behind the boundary


def check_cover_fraction(cover_fraction) -> float:
    if not (MIN_COVER_FRACTION <= float(cover_fraction) <= 1.0):
        raise ValueError(f"cover_fraction must be in [{MIN_COVER_FRACTION}, 1], got {cover_fraction!r}")
    return float(cover_fraction)


def splitmix64(keys: np.ndarray, seed: int) -> np.ndarray:
    """`(N,)` uint64 splitmix64 hashes of int64 `keys` under `seed`: a pseudo-random value
    that depends on nothing but the key (the cover's visiting order; the tiles' orientation
    sample, `sne.orient_tiles`)."""
    mask = np.uint64(0xFFFFFFFFFFFFFFFF)
    with np.errstate(over="ignore"):
        z = keys.astype(np.uint64) + np.uint64((int(seed) * 0x9E3779B97F4A7C15 + 1) & 0xFFFFFFFFFFFFFFFF)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9) & mask
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB) & mask
        return z ^ (z >> np.uint64(31))


def visit_order(candidates: np.ndarray, keys: np.ndarray, seed: int) -> np.ndarray:
    """The candidates `(M,)` int64 in the cover's visiting order: sorted by a hash
    (splitmix64) of their `keys` `(N,)` int64 and the seed, ties by index. A pseudo-random
    order that depends on nothing but each point's own key, so a sub-cloud whose keys are
    its rows in a larger cloud visits its points in the larger cloud's relative order."""
    return candidates[np.argsort(splitmix64(keys[candidates], seed), kind="stable")]


def _inside(pt, reach2: float) -> np.ndarray:
    """(B, P) bool: patch points within in-plane distance sqrt(reach2) of the centre."""
    local = np.asarray(pt.local)
    return local[:, :, 0] ** 2 + local[:, :, 1] ** 2 <= reach2


def _greedy_fill(tree, order, covered, P, reach2, workers, block_size, r_min=None) -> list:
    """Visits `order`; each still-uncovered point becomes a centre and covers its patch's
    inner part (updates `covered` in place; with `r_min`, also the narrowest radius of
    an accepted patch holding each point). Returns the new centres."""
    centres: list[int] = []
    pos = 0
    while pos < order.size:
        block = order[pos : pos + block_size]
        pos += block.size
        block = block[~covered[block]]
        if block.size == 0:
            continue
        pt = _patches.extract_at(None, block, P, tree=tree, workers=workers, allow_smaller=True)
        inside = _inside(pt, reach2)
        idx = np.asarray(pt.indices)
        radii = np.asarray(pt.radii)
        for i in range(block.size):
            c = block[i]
            if covered[c]:
                continue
            covered[idx[i][inside[i]]] = True
            covered[c] = True
            centres.append(int(c))
            if r_min is not None:  # a patch's indices are distinct: no .at needed
                r_min[idx[i]] = np.minimum(r_min[idx[i]], radii[i])
    return centres


def _lloyd(points, cand, centres, tree, cand_tree, iterations, workers) -> np.ndarray:
    """Lloyd steps over the candidate points: each centre moves to the candidate nearest
    the mean of the candidates closest to it. Spreads the centres evenly. (Means from
    a random quarter of the candidates were tried: 4 % more patches.)"""
    ps = np.ascontiguousarray(points[cand])
    pc = ps.astype(np.float64)
    for _ in range(iterations):
        _, a = KDTree._from_internal(points[centres], IDENTITY)._query_internal(ps, 1, workers)
        a = np.asarray(a, dtype=np.int64).reshape(-1)
        m = centres.size
        cnt = np.bincount(a, minlength=m)
        keep = cnt > 0
        mean = np.stack([np.bincount(a, weights=pc[:, d], minlength=m) for d in range(3)], axis=1)
        mean = (mean[keep] / cnt[keep, None]).astype(np.float32)
        # Snap to the nearest candidate (all points, when every point is a candidate).
        _, snap = (tree if cand_tree is None else cand_tree)._query_internal(mean, 1, workers)
        snap = np.asarray(snap, dtype=np.int64).reshape(-1)
        centres = np.unique(snap if cand_tree is None else cand[snap])
    return centres


def select_centers(
    points: np.ndarray,
    patch_size: int,
    cover_fraction: float = 0.35,
    *,
    tree=None,
    candidates: np.ndarray | None = None,
    seed: int = 0,
    keys: np.ndarray | None = None,
    workers: int = -1,
    relax_iterations: int = RELAX_ITERATIONS,
    block_size: int = COVER_BLOCK,
) -> np.ndarray:
    """Patch centres such that every candidate lies in the inner part of at least one
    centre's patch.

    points: `(N, 3)` float32. patch_size: P, the points per patch (clipped to N).
    Inner part: a patch covers its points whose in-plane distance from the centre, in
    the patch's PCA frame (local x, y; the patch radius is 1), is at most
    `sqrt(cover_fraction)`; on a flat, evenly sampled patch those are the
    `cover_fraction * P` points nearest the centre. In-plane rather than 3-D distance
    because on noisy scans a 3-D ball of fixed count is a thick slab that leaves the
    noise layer's outer points uncovered: the 3-D rule needed ~30 % more patches on
    the noisy validation clouds for the same in-plane spacing.

    Construction (all steps seeded by `seed`, deterministic):
    1. greedy seeds at a wider spacing (cover_fraction x 1.3): candidates in a
       pseudo-random order (`visit_order`: a hash of each point's key), an uncovered
       one becomes a centre;
    2. `relax_iterations` Lloyd steps over the candidates even out the spacing
       (random greedy centres cluster; this saved ~11 % of the patches on clean clouds);
    3. greedy gap filling with the true rule, so the cover is complete.
    relax_iterations=0 is the plain random greedy.

    candidates: `(M,)` int64 point indices that must be covered (default all); centres
    are drawn from them. keys: `(N,)` int64 distinct ids that set the visiting order
    (default the row numbers), increasing with the row. Every step is local (a centre
    depends only on points within a few patch radii), so a sub-cloud whose keys are its
    rows in a larger cloud gets, away from its edges, the larger cloud's centres: how
    tiles reproduce the whole-cloud run (sne.tiles). block_size: candidates whose patches are extracted at once
    (does not change the result). Returns `(C,)` int64 centre indices.
    """
    return cover(points, patch_size, cover_fraction, tree=tree, candidates=candidates, seed=seed, keys=keys,
                  workers=workers, relax_iterations=relax_iterations, block_size=block_size)[0]


def cover(points, patch_size, cover_fraction, *, tree=None, candidates=None, seed=0, keys=None, workers=-1,
           relax_iterations=RELAX_ITERATIONS, block_size=COVER_BLOCK, min_radius: bool = False):
    """`select_centers`, plus (with `min_radius`) the narrowest radius of any cover patch
    holding each point, `(N,)` float64, taken from the patches the cover extracts anyway
    (inf for points in no patch). Returns `(centres, r_min or None)`."""
    if tree is None:
        points = as_cloud(points, "points").points
        tree = KDTree._from_internal(points, IDENTITY)
    else:
        shape = np.shape(points)
        if len(shape) != 2 or shape[1] != 3:
            raise ValueError(f"points: expected shape (N, 3), got {shape}")
        if tree.n != shape[0]:
            raise ValueError(f"tree holds {tree.n} points but points has {shape[0]}")
        points = tree.internal  # one frame for every step below: the tree's
    n = points.shape[0]
    P = min(check_int(patch_size, "patch_size"), n)
    check_cover_fraction(cover_fraction)
    if candidates is None:
        cand = np.arange(n, dtype=np.int64)
    else:
        cand = np.unique(np.asarray(candidates, dtype=np.int64))
    if keys is None:
        keys = np.arange(n, dtype=np.int64)
    else:
        keys = np.asarray(keys)
        if keys.shape != (n,) or keys.dtype.kind not in "iu":
            raise ValueError(f"keys: expected a ({n},) integer array, got shape {keys.shape} dtype {keys.dtype}")
    order = visit_order(cand, keys, seed)
    reach2 = float(cover_fraction)  # squared in-plane radius
    covered = np.zeros(n, dtype=bool)
    r_min = np.full(n, np.inf, dtype=np.float64) if min_radius else None
    relax_iterations = int(relax_iterations)
    if relax_iterations <= 0 or cand.size < 8:
        centres = _greedy_fill(tree, order, covered, P, reach2, workers, block_size, r_min)
        return np.asarray(centres, dtype=np.int64), r_min

    seeds = np.asarray(_greedy_fill(tree, order, covered.copy(), P, min(1.0, 1.3 * reach2), workers, block_size),
                       dtype=np.int64)
    cand_tree = None if candidates is None else KDTree._from_internal(points[cand], IDENTITY)
    centres = _lloyd(points, cand, seeds, tree, cand_tree, relax_iterations, workers)
    for c0 in range(0, centres.size, 4096):
        pt = _patches.extract_at(None, centres[c0 : c0 + 4096], P, tree=tree, workers=workers, allow_smaller=True)
        idx = np.asarray(pt.indices)
        covered[idx[_inside(pt, reach2)]] = True
        if r_min is not None:
            np.minimum.at(r_min, idx.reshape(-1), np.repeat(np.asarray(pt.radii, dtype=np.float64), idx.shape[1]))
    covered[centres] = True
    fill = _greedy_fill(tree, order, covered, P, reach2, workers, block_size, r_min)
    return np.concatenate([centres, np.asarray(fill, dtype=np.int64)]), r_min
