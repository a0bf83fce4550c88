"""Whole-cloud prediction with an SNEtransformer model: the pipeline's driver.

Stages, each its own module (in -> out):

1. `sne._validate.as_cloud`: the user's cloud -> `(M, 3)` float32 internal coordinates
   (float64 centring, power-of-two scaling) and the finite-row mask.
2. `sne.dedupe`: exact duplicates -> one representative per location.
3. `sne.cover` (cover mode): patch centres such that every point is in the inner part
   of some patch; per-point mode uses one patch per query point instead. With two
   cover passes (optional) the first cover is sparse, and after its merge a second
   cover runs over the points whose predictions disagree (`spread`).
4. `sne.patches` + the model (`_patch_predictions` here): for each batch of centres,
   the canonical patches and the model's per-point normals, back in the world frame.
   On the CPU the shipped model (or a weights file) runs on the C++ engine without
   torch (`sne.inference`); a torch module, a GPU or an unusual file takes torch.
5. `sne.merge` (cover mode): every point's predictions merged into one normal; per-point
   mode keeps each patch centre's own prediction.
6. Back onto the caller's rows (copies of duplicates, NaN for dropped rows).

cover (default)
    Pick patch centres so that every point lies in the *inner* part of at
    least one patch (in-plane distance from the centre at most
    `sqrt(cover_fraction)` patch radii, i.e. about the `cover_fraction * P`
    points nearest to it; see `sne.cover.select_centers`), run the model on those
    patches only, and merge each point's predictions from all patches that contain
    it (`sne.merge`). A cloud needs roughly `1.7-1.9 N / (cover_fraction * P)`
    patches instead of `N`. With `cover_passes=2` this runs twice: a sparse cover of
    every point (`first_pass_fraction`), then a cover at `cover_fraction` of only the
    points whose merged predictions still disagree by more than `refine_spread` radians,
    both merged.

per-point
    One patch per query point; the point's normal is the prediction for the
    patch's centre (index 0 of the nearest-first patch). Slow (one patch per
    point); meant for `.pidx` evaluation of a few thousand points and as the
    accuracy reference for the cover.

Memory stays bounded: the centres are chosen up front (an int64 array), then
patches are extracted, run and merged `chunk_size` patches at a time; the
accumulators are `(N, 6)` float64 plus `(N, 4)` for the best contribution.
"""
from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable, Iterator
from typing import NamedTuple

import numpy as np

from . import _core
from . import patches as _patches
from ._signals import import_torch
from ._validate import as_cloud, check_int, check_workers, resolve_workers
from .cover import IDENTITY, MIN_COVER_FRACTION, check_cover_fraction, cover, select_centers
from .dedupe import dedupe
from .inference import DEFAULT_WEIGHTS, EngineModel, load_engine_model
from .knn import KDTree
from .merge import Merger, merge_normals, patch_weights

MODES = ("cover", "per-point")
MIN_POINTS = 3

__all__ = ["predict_normals", "select_centers", "merge_normals", "MODES", "MIN_POINTS", "MIN_COVER_FRACTION"]


class _CpuDevice:
    """torch.device("cpu") where torch is not loaded: the torch-free path (sne.inference)."""

    type = "cpu"
    index = None

    def __str__(self) -> str:
        return "cpu"


def _check_device(device):
    """The device as a torch.device, or `_CpuDevice` for the string "cpu" (no torch import)."""
    if isinstance(device, str) and device.strip() == "cpu":
        return _CpuDevice()
    torch = import_torch()  # Ctrl-C held back during torch's import: see sne._signals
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


def _torch_device(dev):
    return "cpu" if isinstance(dev, _CpuDevice) else dev


def _resolve_model(model, weights, dev):
    """The model to run: `model`, or the weights file (None: the shipped model) loaded on the
    C++ engine without torch where it can (`sne.inference`), else as a torch module."""
    if model is not None and weights is not None:
        raise ValueError("pass either model= or weights=, not both")
    if model is None:
        if weights is None and not DEFAULT_WEIGHTS.exists():
            raise FileNotFoundError(
                f"the shipped default model {DEFAULT_WEIGHTS} is missing from this install; "
                "pass weights=PATH (CLI: --weights PATH) or use method='pca'/'jet'"
            )
        fast = load_engine_model(weights) if dev.type == "cpu" else None
        if fast is not None:
            return fast
        import_torch()
        from .nn.checkpoint import load_model

        model, _ = load_model(weights, device=_torch_device(dev))
    if isinstance(model, EngineModel) and dev.type != "cpu":
        raise ValueError(f"device={str(dev)!r}: this model runs on the CPU engine only; pass weights=PATH "
                         "(or a torch SNETransformer) to run on a GPU")
    if not hasattr(model, "config") or not hasattr(model.config, "patch_size"):
        raise TypeError(f"model must be an sne SNETransformer (with a .config), got {type(model).__name__}")
    return model


def _as_numpy(x) -> np.ndarray:
    if type(x).__module__.startswith("torch"):
        return x.detach().cpu().numpy()
    return np.asarray(x)


class PatchBatch(NamedTuple):
    """One model batch of B patches (stage 4's output)."""

    start: int  #: position of the batch's first centre in the centre list
    indices: np.ndarray  #: (B, P) int64 point indices, nearest first
    local: np.ndarray  #: (B, P, 3) float32 patch-local coordinates
    radii: np.ndarray  #: (B,) float32 patch radii
    rotations: np.ndarray  #: (B, 3, 3) float32 local -> world
    predicted: np.ndarray  #: (B, P, 3) float32 model output, in the local frame


def _run_batches(model, tree: KDTree, ctr: np.ndarray, start: int, P: int, k: int, batch_size: int,
                 dev, kernel_workers: int) -> tuple[list[PatchBatch], float]:
    """One task of stage 4: the patches around `ctr` `(C,)` int64, run through `model`
    `batch_size` at a time. Returns the batches and the seconds spent in the model."""
    pt = _patches.extract_at(None, ctr, P, tree=tree, workers=kernel_workers)
    idx_chunk = _as_numpy(pt.indices)
    local_chunk = _as_numpy(pt.local)
    rot_chunk = _as_numpy(pt.rotations)
    rad_chunk = _as_numpy(pt.radii)
    out_batches, t_model = [], 0.0
    if isinstance(model, EngineModel):  # NumPy in and out, no torch (sne.inference)
        def forward(local_b, g):
            return model(local_b, np.ascontiguousarray(g, dtype=np.int64), kernel_workers)
        context = contextlib.nullcontext()
    else:
        torch, tdev = import_torch(), _torch_device(dev)

        def forward(local_b, g):
            out = model(torch.from_numpy(local_b).to(tdev), torch.from_numpy(np.ascontiguousarray(g, dtype=np.int64)).to(tdev))
            return out.float().cpu().numpy()
        # inference_mode is thread-local: each worker thread enters it itself.
        context = torch.inference_mode()
    with context:
        for b0 in range(0, ctr.size, batch_size):
            b1 = min(ctr.size, b0 + batch_size)
            local_b = np.ascontiguousarray(local_chunk[b0:b1], dtype=np.float32)
            g = _as_numpy(_patches.graph(local_b, k, workers=kernel_workers))
            tm = time.perf_counter()
            out = forward(local_b, g)
            t_model += time.perf_counter() - tm
            out_batches.append(PatchBatch(start + b0, idx_chunk[b0:b1], local_b, rad_chunk[b0:b1],
                                          np.ascontiguousarray(rot_chunk[b0:b1], dtype=np.float32), out))
    return out_batches, t_model


def _patch_predictions(model, tree: KDTree, centres: np.ndarray, P: int, k: int, *, batch_size: int,
                       chunk_size: int, dev, workers: int, parallel: str,
                       timing: dict) -> Iterator[PatchBatch]:
    """Stage 4: patches around `centres` `(C,)` int64, `chunk_size` extracted at a time and
    run through `model` `batch_size` at a time, yielded in centre order. Adds the model's
    time (summed over threads) to timing["model"].

    parallel="batches": `workers` threads each run whole chunks, every kernel and torch
    op on one thread. There is no barrier between threads, so a core taken by another
    process slows only the thread on it: a thread pool per op (parallel="intra-op",
    torch's and the C++ loops' OpenMP teams) waits at every op for its slowest,
    descheduled thread and collapsed 4-9x under load. Chunks are small then (four
    batches) so that both threads stay busy to the end.
    """
    if parallel == "intra-op" or workers <= 1:
        for c0 in range(0, centres.size, chunk_size):
            batches, t = _run_batches(model, tree, centres[c0 : c0 + chunk_size], c0, P, k, batch_size, dev, workers)
            timing["model"] += t
            yield from batches
        return
    from concurrent.futures import ThreadPoolExecutor

    step = min(chunk_size, 4 * batch_size)
    starts = range(0, centres.size, step)
    with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="sne-predict") as pool:
        pending: list = []
        it = iter(starts)
        # A bounded window of chunks in flight keeps memory at O(workers * chunk).
        for c0 in it:
            pending.append(pool.submit(_run_batches, model, tree, centres[c0 : c0 + step], c0, P, k,
                                       batch_size, dev, 1))
            if len(pending) >= 2 * workers:
                break
        while pending:
            batches, t = pending.pop(0).result()
            nxt = next(it, None)
            if nxt is not None:
                pending.append(pool.submit(_run_batches, model, tree, centres[nxt : nxt + step], nxt, P, k,
                                           batch_size, dev, 1))
            timing["model"] += t
            yield from batches


def _merge_cover(batches: Iterator[PatchBatch], merger: Merger, merge_sigma: float, r_min, outlier_ratio,
                 progress, done: int, total: int) -> int:
    """Stage 5, cover mode: every point's predictions added to `merger`. Returns the
    patches done so far (`done` plus this pass's)."""
    for b in batches:
        nw = _as_numpy(_patches.to_world(b.predicted, b.rotations))
        w = patch_weights(b.local, b.indices, b.radii, merge_sigma, r_min, outlier_ratio)
        merger.add(b.indices, nw, w)
        done += b.indices.shape[0]
        if progress is not None:
            progress(done, total)
    return done


def spread(acc: np.ndarray, merged: np.ndarray) -> np.ndarray:
    """How much each point's predictions disagree: the RMS angle (radians, small-angle)
    `sqrt(1 - n^T S n / tr S)` of the weighted scatter `S = sum w n_i n_i^T` (`acc`, `(N, 6)`
    upper triangle, as `sne.merge.Merger` keeps it) about the merged normal `n`
    (`merged`, `(N, 3)`). `(N,)` float64; inf where a point has no prediction."""
    xx, xy, xz, yy, yz, zz = acc.T
    n = merged.astype(np.float64)
    tr = xx + yy + zz
    q = (xx * n[:, 0] ** 2 + yy * n[:, 1] ** 2 + zz * n[:, 2] ** 2
         + 2.0 * (xy * n[:, 0] * n[:, 1] + xz * n[:, 0] * n[:, 2] + yz * n[:, 1] * n[:, 2]))
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.sqrt(np.clip(1.0 - q / tr, 0.0, None))
    return np.where(np.isfinite(s) & (tr > 0), s, np.inf)


def _centre_predictions(batches: Iterator[PatchBatch], progress, total: int) -> np.ndarray:
    """Stage 5, per-point mode: each patch centre's own prediction -> `(total, 3)` float32."""
    out = np.full((total, 3), np.nan, dtype=np.float32)
    done = 0
    for b in batches:
        B = b.indices.shape[0]
        nw = _as_numpy(_patches.to_world(np.ascontiguousarray(b.predicted[:, :1]), b.rotations))
        out[b.start : b.start + B] = nw[:, 0]
        done += B
        if progress is not None:
            progress(done, total)
    return out


def _point_ids(point_ids, n_total: int, valid) -> np.ndarray:
    """`(n_valid,)` int64 cover keys: the given ids (checked) or the input rows."""
    if point_ids is None:
        return np.arange(n_total, dtype=np.int64) if valid is None else np.flatnonzero(valid).astype(np.int64)
    ids = np.asarray(point_ids)
    if ids.shape != (n_total,) or ids.dtype.kind not in "iu":
        raise ValueError(f"point_ids: expected a ({n_total},) integer array, got shape {ids.shape} dtype {ids.dtype}")
    ids = ids.astype(np.int64, copy=False)
    if n_total > 1 and not np.all(ids[1:] > ids[:-1]):
        raise ValueError("point_ids: expected distinct ids increasing with the row")
    return ids if valid is None else ids[valid]


def _holding(tree: KDTree, centres: np.ndarray, q_local: np.ndarray, P: int, workers: int) -> np.ndarray:
    """The centres `(C,)` whose P-point patches hold at least one of the points `q_local`."""
    wanted = np.zeros(tree.n, dtype=bool)
    wanted[q_local] = True
    keep = np.zeros(centres.size, dtype=bool)
    for c0 in range(0, centres.size, 4096):
        pt = _patches.extract_at(None, centres[c0 : c0 + 4096], P, tree=tree, workers=workers, allow_smaller=True)
        keep[c0 : c0 + 4096] = wanted[np.asarray(pt.indices)].any(axis=1)
    return centres[keep]


def _query_rows(query_indices, valid, n_total):
    """Query indices refer to the caller's rows; map them onto the valid subset.
    Returns (q (M,) int64 or None, q_valid (M,) bool or None, q_local (M',) int64 or None)."""
    if query_indices is None:
        return None, None, None
    q = np.asarray(query_indices)
    if q.ndim != 1 or not (np.issubdtype(q.dtype, np.integer) or q.size == 0):
        raise ValueError(f"query_indices must be a 1-D integer array, got shape {q.shape} dtype {q.dtype}")
    q = q.astype(np.int64)
    if q.size and (q.min() < 0 or q.max() >= n_total):
        raise ValueError(f"query_indices must lie in [0, {n_total}), got range [{q.min()}, {q.max()}]")
    if valid is None:
        return q, None, q
    remap = np.cumsum(valid) - 1
    q_valid = valid[q]
    return q, q_valid, remap[q[q_valid]]


def predict_normals(
    points,
    *,
    model=None,
    weights=None,
    mode: str = "cover",
    query_indices=None,
    cover_scope: str = "query",
    point_ids=None,
    batch_size: int = 16,
    threads: int | None = None,
    workers: int | None = None,
    parallel: str = "batches",
    device="cpu",
    seed: int = 0,
    progress: Callable[[int, int], None] | None = None,
    drop_invalid: bool = False,
    chunk_size: int | None = None,
    cover_fraction: float | None = None,
    cover_passes: int = 1,
    first_pass_fraction: float = 0.9,
    refine_spread: float = 0.08,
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
    cover_scope: with query_indices in cover mode, "query" (default) covers only the
        query points; "cloud" computes the whole cloud's cover and runs only its
        patches that hold a query point, so the query points get the normals of the
        whole-cloud run (up to float rounding), at the cost of the patches near them.
    point_ids: `(N,)` integer ids, distinct and increasing with the row, that seed the
        cover's visiting order (default the row numbers). A tile given its rows in the
        whole cloud then gets, away from its edges, the whole cloud's cover (sne.tiles).
    batch_size: patches per model call. chunk_size: patches extracted and merged at a
        time (bounds memory; default `max(64 * batch_size, 1024)`); it does not change
        the result.
    threads: threads for this call; None = the CPUs this process may use (affinity,
        cgroup quota, and at most torch's thread count: `sne._validate.resolve_workers`).
    workers: the same in the classical methods' spelling: -1 = the CPUs this process may
        use, >= 1 = that many threads (give `threads` or `workers`, not both).
    parallel: "batches" (default on the CPU): each thread runs whole chunks of patches
        with every op single-threaded, so the threads never wait for each other and
        the run degrades gracefully when other processes share the cores.
        "intra-op": chunks in sequence, each op on a thread team (torch's intra-op
        pool and the C++ loops); the only mode on a GPU. torch's thread count is
        restored afterwards in both.
    device: "cpu" or "cuda[:i]" (ValueError when CUDA is not available).
    seed: seeds the cover's visiting order (results are deterministic for a seed).
    progress: called as `progress(done_patches, total_patches)` after each batch.
    drop_invalid: rows with NaN/inf raise ValueError by default; with True they are
        left out of the computation and their output rows are NaN (so rows stay
        aligned with the input).
    cover_fraction: the inner part of a patch that counts as covered (in-plane radius
        sqrt(cover_fraction), about that share of its P points; see `select_centers`).
        Smaller = more patches, slower, a little more accurate: more patches mean more
        predictions per point to merge. Default: 0.6 with two passes, 0.35 with one.
    cover_passes: 1 (default) is the single even cover at `cover_fraction`. 2 is faster
        on most clouds for a little accuracy: a sparse cover first (`first_pass_fraction`),
        then, after its merge, a cover at `cover_fraction` of only the points whose
        predictions disagree by more than `refine_spread` radians RMS (`spread`), both
        passes merged. Predictions that already agree gain nothing from more patches;
        noisy regions and sharp features do. (0.9, 0.6, 0.08) were chosen on the
        validation shapes: 21 % fewer patches than one pass at 0.35 for +0.03 deg there
        (one pass at 0.5: 29 % fewer for +0.25); on the held-out test split +0.09 deg
        (7.98 vs 7.89), with 0.69-0.73x the patches on clean, low-noise and
        variable-density clouds but 1.1-1.2x at medium and high noise (bench/RESULTS.md).
        Which points are refined is a threshold on a computed quantity, so float rounding
        (another offset or scale of the same cloud) can change a few of them and the
        greedy second cover around them: normals then differ by up to a few degrees
        there, where one pass is stable to rounding.
    merge_sigma: width of the merge weight (see module doc); 1.0 was chosen on the
        validation shapes (1.5 made no difference).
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
    if workers is not None:
        if threads is not None:
            raise ValueError("give threads or workers, not both (they mean the same)")
        workers = check_workers(workers)
        threads = None if workers == -1 else workers
    if parallel not in ("batches", "intra-op"):
        raise ValueError(f"parallel must be 'batches' or 'intra-op', got {parallel!r}")
    if cover_passes not in (1, 2) or isinstance(cover_passes, bool):
        raise ValueError(f"cover_passes must be 1 or 2, got {cover_passes!r}")
    if cover_fraction is None:
        cover_fraction = 0.6 if cover_passes == 2 else 0.35
    check_cover_fraction(cover_fraction)
    check_cover_fraction(first_pass_fraction)
    if not float(refine_spread) >= 0.0:  # inf: no second pass
        raise ValueError(f"refine_spread must be a number >= 0 (radians), got {refine_spread!r}")
    if not (float(merge_sigma) > 0.0 and math.isfinite(float(merge_sigma))):
        raise ValueError(f"merge_sigma must be a positive number, got {merge_sigma!r}")
    if outlier_ratio is not None and not (float(outlier_ratio) > 0.0 and math.isfinite(float(outlier_ratio))):
        raise ValueError(f"outlier_ratio must be a positive number or None, got {outlier_ratio!r}")
    if progress is not None and not callable(progress):
        raise TypeError("progress must be a callable progress(done, total)")
    if cover_scope not in ("query", "cloud"):
        raise ValueError(f"cover_scope must be 'query' or 'cloud', got {cover_scope!r}")
    dev = _check_device(device)

    # Stage 1: the boundary.
    cloud = as_cloud(points, "points", allow_invalid=drop_invalid, min_points=MIN_POINTS)
    pts_all, valid = cloud.points, cloud.valid
    n_total, n = cloud.n_input, cloud.points.shape[0]
    q, q_valid, q_local = _query_rows(query_indices, valid, n_total)
    ids = _point_ids(point_ids, n_total, valid)

    # Stage 2: exact duplicates are predicted once; `expand` maps results back.
    dup = dedupe(pts_all)
    expand = None
    if dup is not None:
        keep, expand = dup
        pts_all = np.ascontiguousarray(pts_all[keep])
        ids = ids[keep]
        if q_local is not None:
            q_local = expand[q_local]
    n_unique = pts_all.shape[0]

    model = _resolve_model(model, weights, dev)
    cfg = model.config
    P = int(min(cfg.patch_size, n_unique))
    k = int(min(cfg.k_graph, P))
    workers = resolve_workers(threads if threads is not None else -1)
    if dev.type != "cpu":
        parallel = "intra-op"  # one stream of batches feeds the GPU
    if chunk_size is None:
        chunk_size = max(64 * batch_size, 1024)

    # The torch-free engine takes its thread count per call; a torch module needs torch's set.
    torch = None if isinstance(model, EngineModel) else import_torch()
    old_threads = torch.get_num_threads() if torch is not None else None
    was_training = model.training
    timing = {"model": 0.0}
    try:
        if torch is not None:
            if parallel == "batches":
                torch.set_num_threads(1)
            elif threads is not None:
                torch.set_num_threads(threads)
            model.eval()
            model.to(_torch_device(dev))
        tree = KDTree._from_internal(pts_all, IDENTITY)
        # Stage 3: the centres (cover mode: of the first pass; the second follows its merge).
        t_cover = time.perf_counter()
        r_min = None
        whole = q_local is not None and cover_scope == "cloud"

        def cover_pass(fraction, candidates, holding):
            c, r = cover(pts_all, P, fraction, tree=tree, candidates=candidates, seed=seed, keys=ids,
                         workers=workers, min_radius=outlier_ratio is not None)
            if holding:  # only the patches that reach a query point run
                c = _holding(tree, c, q_local, P, workers)
            # Spatially coherent order: each chunk of centres then shares tree nodes and
            # cache lines (the chunks are small in parallel="batches").
            return c[_core.morton_order(np.ascontiguousarray(pts_all[c]))], r

        def run(c):
            return _patch_predictions(model, tree, c, P, k, batch_size=batch_size, chunk_size=chunk_size,
                                      dev=dev, workers=workers, parallel=parallel, timing=timing)

        n_first, n_second = None, None
        if mode == "cover":
            two = cover_passes == 2
            # r_min: narrowest cover patch holding each point, for the merge's outlier guard.
            # With two passes and cover_scope="cloud", every first-pass patch runs: the
            # spreads near the query points decide the second pass there.
            centres, r_min = cover_pass(first_pass_fraction if two else cover_fraction,
                                        None if whole else q_local, whole and not two)
        else:
            centres = np.arange(n_unique, dtype=np.int64) if q_local is None else q_local
        t_cover = time.perf_counter() - t_cover
        total = int(centres.size)
        # Stages 4 and 5.
        if mode == "cover":
            merger = Merger(n_unique, workers)
            done = _merge_cover(run(centres), merger, merge_sigma, r_min, outlier_ratio, progress, 0, total)
            if two:
                t1 = time.perf_counter()
                disagree = spread(merger.acc, merger.result()) > float(refine_spread)
                cand = np.flatnonzero(disagree) if q_local is None or whole else q_local[disagree[q_local]]
                c2 = cand  # empty: no second pass
                if cand.size:
                    c2, r2 = cover_pass(cover_fraction, cand, whole)
                    if r_min is not None:
                        r_min = np.minimum(r_min, r2)
                t_cover += time.perf_counter() - t1
                n_first, n_second = total, int(c2.size)
                if c2.size:
                    total += int(c2.size)
                    _merge_cover(run(c2), merger, merge_sigma, r_min, outlier_ratio, progress, done, total)
            merged = merger.result()
            if q_local is not None:
                merged = merged[q_local]
        else:
            merged = _centre_predictions(run(centres), progress, total)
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
            "cover_passes": cover_passes if mode == "cover" else None,
            "n_patches_first_pass": n_first,
            "n_patches_second_pass": n_second,
            "device": str(dev),
            "threads": workers,
            "parallel": parallel,
            "seconds_cover": t_cover,
            "seconds_model": timing["model"],
        }
    finally:
        if torch is not None:
            if torch.get_num_threads() != old_threads:
                torch.set_num_threads(old_threads)
            model.train(was_training)

    # Stage 6: back onto the caller's rows (NaN for invalid points).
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
