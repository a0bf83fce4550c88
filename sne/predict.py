"""Whole-cloud prediction with an SNEtransformer model.

The model predicts normals for fixed-size patches (the `P` nearest neighbours of
a centre point, normalised and rotated into their PCA frame; see `sne.patches`).
`predict_normals` turns that into normals for a whole cloud in one of two modes:

cover (default)
    Pick patch centres so that every point lies in the *inner* part of at
    least one patch (in-plane distance from the centre at most
    `sqrt(cover_fraction)` patch radii, i.e. about the `cover_fraction * P`
    points nearest to it; see `select_centers`), run the model on those patches
    only, and merge each point's predictions from all patches that contain it.
    A cloud needs roughly `1.7-1.9 N / (cover_fraction * P)` patches instead of `N`.

per-point
    One patch per query point; the point's normal is the prediction for the
    patch's centre (index 0 of the nearest-first patch). Slow (one patch per
    point); meant for `.pidx` evaluation of a few thousand points and as the
    accuracy reference for the cover.

Merging (cover mode). Normals are unoriented, so a point's contributions are
merged sign-invariantly: the weighted sum of outer products `sum_i w_i n_i n_i^T`
is accumulated and its principal eigenvector is the merged normal (flipping any
contribution's sign changes nothing). The weight favours patches whose centre is
near the point: `w = exp(-(d / (sigma r))^2)` with `d` the distance from the
patch centre, `r` the patch radius and `sigma = merge_sigma`. The output sign
follows the contribution with the largest weight, so a point predicted by a
single patch gets exactly that patch's prediction.

Memory stays bounded: the centres are chosen up front (an int64 array), then
patches are extracted, run and merged `chunk_size` patches at a time; the
accumulators are `(N, 6)` float64 plus `(N, 4)` for the best contribution.
"""
from __future__ import annotations

import math
import time
from typing import Callable

import numpy as np
import torch

from . import _core
from ._validate import Frame, as_cloud, check_int

MODES = ("cover", "per-point")
MIN_POINTS = 3
# Below this the cover degenerates into ~one patch per point (0.0001 took 76 s for 2k points).
MIN_COVER_FRACTION = 0.05
RELAX_ITERATIONS = 3  # Lloyd steps of the cover (select_centers)
COVER_BLOCK = 256  # cover candidates whose patches are extracted at once

__all__ = ["predict_normals", "select_centers", "merge_normals", "MODES", "MIN_POINTS", "MIN_COVER_FRACTION"]

_IDENTITY = Frame(np.zeros(3), 1.0)  # the frame of points already behind the boundary


# ----------------------------------------------------------------------------- validation


def _check_cover_fraction(cover_fraction) -> None:
    if not (MIN_COVER_FRACTION <= float(cover_fraction) <= 1.0):
        raise ValueError(f"cover_fraction must be in [{MIN_COVER_FRACTION}, 1], got {cover_fraction!r}")


def _check_device(device) -> torch.device:
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise ValueError(f"device must be 'cpu' or 'cuda[:index]', got {device!r}") from exc
    if dev.type not in ("cpu", "cuda"):
        raise ValueError(f"device must be 'cpu' or 'cuda[:index]', got {device!r}")
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(
                f"device={device!r} requested but CUDA is not available to this torch build "
                f"({torch.__version__}); use device='cpu'"
            )
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ValueError(f"device={device!r}: only {torch.cuda.device_count()} CUDA device(s) present")
    return dev


# ----------------------------------------------------------------------------- duplicates


def _dedupe(points: np.ndarray):
    """Exact duplicate rows: None when all rows are distinct, else `(keep, inverse)` with
    `keep` (U,) ascending row indices of one representative per distinct point and
    `inverse` (N,) int64 such that `points[keep][inverse] == points`.

    Why: a kNN patch cannot tell tied points apart, so a pile of copies fills patches
    with one location and leaves copies outside every patch; each distinct location is
    predicted once and its normal goes to all of its copies.
    """
    key = points + np.float32(0.0)  # -0.0 -> +0.0: equal coordinates compare equal
    order = np.lexsort((key[:, 2], key[:, 1], key[:, 0]))
    srt = key[order]
    new = np.ones(len(srt), dtype=bool)
    new[1:] = np.any(srt[1:] != srt[:-1], axis=1)
    if new.all():
        return None
    group = np.cumsum(new) - 1  # group id per sorted row
    first = order[new]  # representative row per group (the first in sorted order)
    keep = np.sort(first)
    rank = np.empty(first.size, dtype=np.int64)
    rank[np.argsort(first)] = np.arange(first.size)
    inverse = np.empty(len(points), dtype=np.int64)
    inverse[order] = rank[group]
    return keep, inverse


# ----------------------------------------------------------------------------- cover


def _inside(pt, reach2: float) -> np.ndarray:
    """(B, P) bool: patch points within in-plane distance sqrt(reach2) of the centre."""
    local = np.asarray(pt.local)
    return local[:, :, 0] ** 2 + local[:, :, 1] ** 2 <= reach2


def _greedy_fill(tree, order, covered, P, reach2, workers, block_size, r_min=None) -> list:
    """Visits `order`; each still-uncovered point becomes a centre and covers its patch's
    inner part (updates `covered` in place; with `r_min`, also the narrowest radius of
    an accepted patch holding each point). Returns the new centres."""
    from . import patches as _patches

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
    from .knn import KDTree

    ps = np.ascontiguousarray(points[cand])
    pc = ps.astype(np.float64)
    for _ in range(iterations):
        _, a = KDTree._from_internal(points[centres], _IDENTITY).query(ps, k=1, workers=workers)
        a = np.asarray(a, dtype=np.int64).reshape(-1)
        m = centres.size
        cnt = np.bincount(a, minlength=m)
        keep = cnt > 0
        mean = np.stack([np.bincount(a, weights=pc[:, d], minlength=m) for d in range(3)], axis=1)
        mean = (mean[keep] / cnt[keep, None]).astype(np.float32)
        # Snap to the nearest candidate (all points, when every point is a candidate).
        _, snap = (tree if cand_tree is None else cand_tree).query(mean, k=1, workers=workers)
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
    1. greedy seeds at a wider spacing (cover_fraction x 1.3): candidates in random
       order, an uncovered one becomes a centre;
    2. `relax_iterations` Lloyd steps over the candidates even out the spacing
       (random greedy centres cluster; this saved ~11 % of the patches on clean clouds);
    3. greedy gap filling with the true rule, so the cover is complete.
    relax_iterations=0 is the plain random greedy.

    candidates: `(M,)` int64 point indices that must be covered (default all); centres
    are drawn from them. block_size: candidates whose patches are extracted at once
    (does not change the result). Returns `(C,)` int64 centre indices.
    """
    return _cover(points, patch_size, cover_fraction, tree=tree, candidates=candidates, seed=seed,
                  workers=workers, relax_iterations=relax_iterations, block_size=block_size)[0]


def _cover(points, patch_size, cover_fraction, *, tree=None, candidates=None, seed=0, workers=-1,
           relax_iterations=RELAX_ITERATIONS, block_size=COVER_BLOCK, min_radius: bool = False):
    """`select_centers`, plus (with `min_radius`) the narrowest radius of any cover patch
    holding each point, `(N,)` float64, taken from the patches the cover extracts anyway
    (inf for points in no patch). Returns `(centres, r_min or None)`."""
    from . import patches as _patches
    from .knn import KDTree

    if tree is None:
        points = as_cloud(points, "points").points
        tree = KDTree._from_internal(points, _IDENTITY)
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points: expected shape (N, 3), got {points.shape}")
    n = points.shape[0]
    P = min(check_int(patch_size, "patch_size"), n)
    _check_cover_fraction(cover_fraction)
    if tree.n != n:
        raise ValueError(f"tree holds {tree.n} points but points has {n}")
    if candidates is None:
        cand = np.arange(n, dtype=np.int64)
    else:
        cand = np.unique(np.asarray(candidates, dtype=np.int64))
    rng = np.random.default_rng(seed)
    order = rng.permutation(cand)
    reach2 = float(cover_fraction)  # squared in-plane radius
    covered = np.zeros(n, dtype=bool)
    r_min = np.full(n, np.inf, dtype=np.float64) if min_radius else None
    relax_iterations = int(relax_iterations)
    if relax_iterations <= 0 or cand.size < 8:
        centres = _greedy_fill(tree, order, covered, P, reach2, workers, block_size, r_min)
        return np.asarray(centres, dtype=np.int64), r_min

    seeds = np.asarray(_greedy_fill(tree, order, covered.copy(), P, min(1.0, 1.3 * reach2), workers, block_size),
                       dtype=np.int64)
    cand_tree = None if candidates is None else KDTree._from_internal(points[cand], _IDENTITY)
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


# ----------------------------------------------------------------------------- merge

class _Merger:
    """Sign-invariant weighted merge of per-point normal contributions.

    Accumulators `(N, 6)` float64 (upper triangle of `sum w n n^T`) and the
    largest-weight contribution per point; the loops are `sne._core.merge_add` /
    `merge_finish` (sequential adds, so the result does not depend on chunking).
    """

    def __init__(self, n: int, workers: int = -1):
        self.acc = np.zeros((n, 6), dtype=np.float64)
        self.best_w = np.full(n, -1.0, dtype=np.float64)
        self.best_n = np.zeros((n, 3), dtype=np.float64)
        self.workers = workers

    def add(self, indices: np.ndarray, normals: np.ndarray, weights: np.ndarray) -> None:
        """indices `(E,)` int64, normals `(E, 3)`, weights `(E,)`; non-finite normals are skipped."""
        indices = np.ascontiguousarray(indices, dtype=np.int64).reshape(-1)
        normals = np.ascontiguousarray(normals, dtype=np.float32).reshape(-1, 3)
        weights = np.ascontiguousarray(weights, dtype=np.float64).reshape(-1)
        if not (indices.size == normals.shape[0] == weights.size):
            raise ValueError(
                f"indices, normals and weights must have matching lengths, got "
                f"{indices.size}, {normals.shape[0]}, {weights.size}"
            )
        _core.merge_add(self.acc, self.best_w, self.best_n, indices, normals, weights)

    def result(self) -> np.ndarray:
        return _core.merge_finish(self.acc, self.best_w, self.best_n, self.workers)


def merge_normals(n_points: int, indices, normals, weights) -> np.ndarray:
    """Merge unoriented normal contributions per point (the cover's merge rule).

    indices: `(E,)` int64 point indices; normals: `(E, 3)` unit normals; weights: `(E,)` > 0.
    Returns `(n_points, 3)` float32: the principal eigenvector of `sum w n n^T` per point,
    signed like that point's largest-weight contribution; NaN rows for points without one.
    Flipping the sign of any contribution gives the same result.
    """
    m = _Merger(int(n_points))
    m.add(indices, normals, weights)
    return m.result()


# ----------------------------------------------------------------------------- model plumbing


def _resolve_model(model, weights, dev: torch.device):
    if model is not None and weights is not None:
        raise ValueError("pass either model= or weights=, not both")
    if model is None:
        from .checkpoint import DEFAULT_WEIGHTS, load_model

        if weights is None and not DEFAULT_WEIGHTS.exists():
            raise FileNotFoundError(
                f"the shipped default model {DEFAULT_WEIGHTS} is missing from this install; "
                "pass weights=PATH (CLI: --weights PATH) or use method='pca'/'jet'"
            )
        model, _ = load_model(weights, device=dev)
    if not hasattr(model, "config") or not hasattr(model.config, "patch_size"):
        raise TypeError(f"model must be an sne SNETransformer (with a .config), got {type(model).__name__}")
    return model


def _as_numpy(x) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    return np.asarray(x)


# ----------------------------------------------------------------------------- predictor


def predict_normals(
    points,
    *,
    model=None,
    weights=None,
    mode: str = "cover",
    query_indices=None,
    batch_size: int = 16,
    threads: int | None = None,
    device: str | torch.device = "cpu",
    seed: int = 0,
    progress: Callable[[int, int], None] | None = None,
    drop_invalid: bool = False,
    chunk_size: int | None = None,
    cover_fraction: float = 0.35,
    merge_sigma: float = 1.0,
    outlier_ratio: float | None = 1.5,
    return_info: bool = False,
):
    """Unoriented unit normals for a whole cloud with an SNEtransformer model.

    points: `(N, 3)` array-like (any real dtype; converted once to float32).
    model / weights: an `SNETransformer` instance, or a checkpoint path; neither means
        the shipped default `sne/weights/default.pt`. A given model is put in eval mode
        (restored afterwards) and moved to `device`.
    mode: "cover" (patches covering the cloud, predictions merged; default) or
        "per-point" (one patch per query point, its centre's prediction).
    query_indices: `(M,)` int64 indices into `points`; only those points' normals are
        returned, `(M, 3)`. In cover mode only the query points need covering, so
        fewer patches run (they still see their full neighbourhood). Default: all points.
    batch_size: patches per model call. chunk_size: patches extracted and merged at a
        time (bounds memory; default `max(64 * batch_size, 1024)`); it does not change
        the result.
    threads: torch intra-op threads and kd-tree/patch workers for this call (restored
        afterwards); None keeps torch's setting and uses all cores for the C++ parts.
    device: "cpu" or "cuda[:i]" (ValueError when CUDA is not available).
    seed: seeds the cover's visiting order (results are deterministic for a seed).
    progress: called as `progress(done_patches, total_patches)` after each batch.
    drop_invalid: rows with NaN/inf raise ValueError by default; with True they are
        left out of the computation and their output rows are NaN (so rows stay
        aligned with the input).
    cover_fraction: the inner part of a patch that counts as covered (in-plane radius
        sqrt(cover_fraction), about that share of its P points; see `select_centers`).
        Larger = fewer patches, faster, a little less accurate: more patches mean more
        predictions per point to merge. merge_sigma: width of the merge weight (see
        module doc). Defaults (0.35, 1.0) were chosen on the validation shapes (never
        the test split; 30 clouds of 100k points, whole-cloud cover): 0.35 ran 27 %
        fewer patches than the earlier 3-D-rank greedy cover at 0.3, for +0.06 deg
        RMSE (12.88 vs 12.82); 0.3 with this cover matched the old accuracy exactly
        with 16 % fewer patches. merge_sigma 1.5 made no difference (12.877).
    outlier_ratio: a patch's contribution to a point is scaled by
        `min(1, outlier_ratio * r_min / r)^4`, with `r` the patch radius and `r_min`
        the smallest radius of any cover patch holding the point. A patch centred on a
        stray point far off the surface reaches the surface with a radius many times
        the surface patches' and would otherwise pass its (meaningless) prediction to
        ~P surface points; patches of ordinary size (r < outlier_ratio * r_min) are
        untouched. None disables it. The default 1.5 was checked on the validation
        shapes (12.87 vs 12.88 without it, same patches); on a torus with 1 % stray
        points in its bounding box it cut the surface RMSE from 2.74 to 1.44 deg
        (clean: 1.05).
    return_info: also return a dict (patches run, patch size, graph k, timings, ...).

    Small clouds: with fewer points than the model's patch size P, patches hold all
    N points (P = N) and the graph uses k = min(k_graph, N); fewer than 3 valid points
    raise ValueError. Exact duplicate points are predicted once per distinct location
    and every copy gets that normal (a kNN patch cannot tell copies apart, so a pile
    of them would otherwise fill patches and leave copies outside every patch); P
    and k are then capped by the number of distinct points.

    Returns `(N, 3)` float32 (or `(M, 3)` with query_indices), plus the info dict
    when `return_info`.
    """
    t0 = time.perf_counter()
    if mode not in MODES:
        raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    batch_size = check_int(batch_size, "batch_size")
    chunk_size = check_int(chunk_size, "chunk_size", allow_none=True)
    threads = check_int(threads, "threads", allow_none=True)
    _check_cover_fraction(cover_fraction)
    if not (float(merge_sigma) > 0.0 and math.isfinite(float(merge_sigma))):
        raise ValueError(f"merge_sigma must be a positive number, got {merge_sigma!r}")
    if outlier_ratio is not None and not (float(outlier_ratio) > 0.0 and math.isfinite(float(outlier_ratio))):
        raise ValueError(f"outlier_ratio must be a positive number or None, got {outlier_ratio!r}")
    if progress is not None and not callable(progress):
        raise TypeError("progress must be a callable progress(done, total)")
    dev = _check_device(device)

    cloud = as_cloud(points, "points", allow_invalid=drop_invalid, min_points=MIN_POINTS)
    pts_all, valid = cloud.points, cloud.valid
    n_total = cloud.n_input
    n = pts_all.shape[0]

    # Query indices refer to the caller's rows; map them onto the valid subset.
    if query_indices is not None:
        q = np.asarray(query_indices)
        if q.ndim != 1 or not (np.issubdtype(q.dtype, np.integer) or q.size == 0):
            raise ValueError(f"query_indices must be a 1-D integer array, got shape {q.shape} dtype {q.dtype}")
        q = q.astype(np.int64)
        if q.size and (q.min() < 0 or q.max() >= n_total):
            raise ValueError(f"query_indices must lie in [0, {n_total}), got range [{q.min()}, {q.max()}]")
        if valid is not None:
            remap = np.cumsum(valid) - 1
            q_valid = valid[q]
            q_local = remap[q[q_valid]]
        else:
            q_valid = None
            q_local = q
    else:
        q = None
        q_valid = None
        q_local = None

    # Exact duplicates are predicted once (see _dedupe); `expand` maps results back.
    dup = _dedupe(pts_all)
    expand = None
    if dup is not None:
        keep, expand = dup
        pts_all = np.ascontiguousarray(pts_all[keep])
        if q_local is not None:
            q_local = expand[q_local]
    n_unique = pts_all.shape[0]

    model = _resolve_model(model, weights, dev)
    from . import patches as _patches
    from .knn import KDTree

    cfg = model.config
    P = int(min(cfg.patch_size, n_unique))
    k = int(min(cfg.k_graph, P))
    workers = threads if threads is not None else -1
    if chunk_size is None:
        chunk_size = max(64 * batch_size, 1024)

    old_threads = torch.get_num_threads()
    was_training = model.training
    info: dict = {}
    try:
        if threads is not None:
            torch.set_num_threads(threads)
        model.eval()
        model.to(dev)
        tree = KDTree._from_internal(pts_all, _IDENTITY)
        t_cover = time.perf_counter()
        r_min = None
        if mode == "cover":
            # r_min: narrowest cover patch holding each point, for the outlier guard below.
            centres, r_min = _cover(pts_all, P, cover_fraction, tree=tree, candidates=q_local, seed=seed,
                                    workers=workers, min_radius=outlier_ratio is not None)
        else:
            centres = np.arange(n_unique, dtype=np.int64) if q_local is None else q_local
        t_cover = time.perf_counter() - t_cover
        total = int(centres.size)
        merger = _Merger(n_unique, workers) if mode == "cover" else None
        centre_out = np.full((total, 3), np.nan, dtype=np.float32) if mode == "per-point" else None
        done = 0
        t_model = 0.0
        with torch.inference_mode():
            for c0 in range(0, total, chunk_size):
                ctr = centres[c0 : c0 + chunk_size]
                pt = _patches.extract_at(None, ctr, P, tree=tree, workers=workers)
                idx_chunk = _as_numpy(pt.indices)
                local_chunk = _as_numpy(pt.local)
                rot_chunk = _as_numpy(pt.rotations)
                for b0 in range(0, ctr.size, batch_size):
                    b1 = min(ctr.size, b0 + batch_size)
                    local_b = np.ascontiguousarray(local_chunk[b0:b1], dtype=np.float32)
                    g = _as_numpy(_patches.graph(local_b, k))
                    tm = time.perf_counter()
                    out = model(
                        torch.from_numpy(local_b).to(dev),
                        torch.from_numpy(np.ascontiguousarray(g, dtype=np.int64)).to(dev),
                    )
                    out = out.float().cpu().numpy()
                    t_model += time.perf_counter() - tm
                    rot_b = np.ascontiguousarray(rot_chunk[b0:b1], dtype=np.float32)
                    if mode == "per-point":
                        nw = _as_numpy(_patches.to_world(np.ascontiguousarray(out[:, :1]), rot_b))
                        centre_out[c0 + b0 : c0 + b1] = nw[:, 0]
                    else:
                        nw = _as_numpy(_patches.to_world(out, rot_b))
                        # local = (p - c) R / r, so |local| is the distance to the centre over
                        # the patch radius (0 for a radius-0 patch of duplicates).
                        d = np.linalg.norm(local_b.astype(np.float64), axis=-1)
                        w = np.exp(-np.square(d / float(merge_sigma)))
                        if r_min is not None:
                            # A patch much wider than the narrowest one holding a point (one
                            # centred on a stray point off the surface) is not local to it.
                            ib = idx_chunk[b0:b1]
                            rad_b = _as_numpy(pt.radii)[b0:b1].astype(np.float64)[:, None]
                            with np.errstate(divide="ignore", invalid="ignore"):
                                ratio = np.where(rad_b > 0, outlier_ratio * r_min[ib] / rad_b, 1.0)
                            w *= np.minimum(1.0, ratio) ** 4
                        merger.add(idx_chunk[b0:b1], nw, w)
                    done += b1 - b0
                    if progress is not None:
                        progress(done, total)
        if mode == "cover":
            merged = merger.result()
            if q_local is not None:
                merged = merged[q_local]
        else:
            merged = centre_out
        if expand is not None and q_local is None:
            merged = merged[expand]
        info = {
            "mode": mode,
            "n_points": n_total,
            "n_valid": n,
            "n_invalid": n_total - n,
            "n_unique": n_unique,
            "n_patches": total,
            "patch_size": P,
            "k_graph": k,
            "cover_fraction": float(cover_fraction) if mode == "cover" else None,
            "device": str(dev),
            "threads": torch.get_num_threads(),
            "seconds_cover": t_cover,
            "seconds_model": t_model,
        }
    finally:
        if threads is not None:
            torch.set_num_threads(old_threads)
        model.train(was_training)

    # Back onto the caller's rows (NaN for invalid points).
    if q is not None:
        if q_valid is not None:
            res = np.full((q.size, 3), np.nan, dtype=np.float32)
            res[q_valid] = merged
        else:
            res = merged
    elif valid is not None:
        res = np.full((n_total, 3), np.nan, dtype=np.float32)
        res[valid] = merged
    else:
        res = merged
    res = np.ascontiguousarray(res, dtype=np.float32)
    info["seconds"] = time.perf_counter() - t0
    return (res, info) if return_info else res
