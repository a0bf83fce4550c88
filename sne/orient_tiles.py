"""Graph orientation (mst / auto) of a cloud whose normals were estimated on tiles.

Stage: between the tiles' normals (the part files of `sne.tiles.estimate_normals_file`) and
the output. In: the tile plan, whose work folder holds every tile's points and unoriented
normals. Out: one oriented part file per tile (`oriented/<t>.bin`, same layout), which the
writer reads instead. Used for clouds whose graph orientation does not fit in memory whole
(`sne.orient.BYTES_PER_POINT` a point), and wherever tiles or Dask were asked for.

How
    1. A sample of the cloud: every point whose input row hashes (splitmix64) below
       ``sample / N``, at most `ORIENT_SAMPLE` points (fewer when the memory limit says so),
       read from the tiles. It is oriented whole by `sne.orient_normals` with the method
       asked for: the spanning forest, the thin-wall rules, and for auto the outward check,
       the dipole step and the split vote, on the sample's own k-NN graph.
    2. Each tile's interior is oriented on its own by the same method (the thin-wall rules
       at full density; for auto also its dipole step), which fixes its signs up to one per
       connected component of the tile's graph. Each such component then takes the sign its
       points vote for (`sne.orient_vote`): a point's vote is ``sum_j w_j (n_i . m_j)`` over
       its `VOTE_K` nearest sample points j (oriented normals m_j), where ``w_j`` falls from 1 to 0 as the chord
       p_i - p_j leaves j's tangent plane (sine 0 -> `SIDE_LIMIT`): across a thin wall, the
       other face's sample points, whose normals are opposite, weigh little or nothing.
       Then each segment of the tile's spanning forest (the subtrees between its weak or
       plane-leaving edges, where a wrong flip turns a whole piece) of at least
       `SEGMENT_MIN` points is turned where the votes against it clearly outweigh those
       for it (`SEGMENT_AGAINST`), and last each point whose own vote is against it by
       nearly all its weight (`POINT_AGAINST`).
       Two kinds of tile component keep all their own signs instead: (a) where the tile
       found thin walls that the sample cannot see (a sample sparser than a wall is thick
       orients its two faces alike, one of them wrong), a walled component that agrees
       with the sample at the sample's own points (tile points too) less than `WALL_TRUST`;
       the wall rules already turned its wall points away from the other face; (b) for
       auto, a component the tile's own outward check decided (a closed surface inside the
       tile, seen at full density) whose sample vote says the other side; (c) a component
       wholly inside its tile, away from the sides it shares with other tiles: a whole
       component of the cloud, oriented as the in-memory run would.
    When the sample is the whole cloud (N at most the sample size), step 1 is the whole
    cloud's orientation and each point takes its own oriented sign from it (step 2 is
    skipped): the result is `sne.orient_normals` on the whole cloud, up to the float32
    coordinates of the tiles.

What neither sees: a wrong flip inside a tile over a piece smaller than `SEGMENT_MIN`
points or with a split vote stays where the sample is not nearly unanimous; a walled
component the sample cannot judge takes the sign its tile gave it.
Measured against the whole-cloud run in bench/RESULTS.md ("Orientation on tiles").

Memory: the sample's orientation, ``sample x (sne.orient.BYTES_PER_POINT + 48)`` bytes
(`sample_points_for` sizes it to the limit); a tile's, the same per point of its interior
(`sne.tiles.tile_points_for(orient_graph=True)` sizes the tiles).
"""
from __future__ import annotations

import json
import os
import shutil
import time
from typing import NamedTuple

import numpy as np

from .orient_vote import POINT_AGAINST, VOTE_K, sample_votes

__all__ = ["ORIENT_SAMPLE", "OrientSpec", "orient_tiles", "orient_tile", "sample_points_for", "oriented_file"]

ORIENT_SAMPLE = 1_000_000  # points oriented whole (a 1M-point orientation takes ~2-3 s, ~0.5 GB)
_SAMPLE_SEED = 0x5A17
_SAMPLE_BYTES = 48  # a sample point's rows, coordinates (float32 and float64) and normals, beyond the orientation
_MIN_SAMPLE = 10_000
# A segment of a tile (`_segments`) of at least SEGMENT_MIN points is turned when the
# sample's votes against it outweigh those for it by this share of their total weight.
# Smaller segments and closer votes keep the tile's own signs: at high noise most segments
# are small and their votes noisy. 300k points, 30k sample, auto tiles (bench/RESULTS.md,
# "Orientation on tiles"): box.STL low noise 92.45 % without the step, 92.97 % with these
# limits, gradient density 93.99 -> 95.35 %; turning every segment down to one point
# (share 0.3, segments of the k-NN graph) took ballA med noise from 94.82 to 92.35 % and
# decimated-max med noise from 93.33 to 90.14 %.
SEGMENT_MIN = 50
SEGMENT_AGAINST = 0.5
# Then single points the sample all but unanimously votes against: `sne.orient_vote.POINT_AGAINST`.
TILE_WALL_SAMPLE_MIN = 1000  # fewer points than that make no wall test (tiles of a very large cloud)
WALL_TRUST = 0.9  # agreement with the sample at its points that a walled tile component needs for those steps


class OrientSpec(NamedTuple):
    """How the tiles are oriented (small and picklable: sent to Dask workers)."""

    method: str  #: "auto" or "mst"
    k: int | None  #: neighbours per point in the spanning-tree graph (None: the default)
    guide: bool  #: propagate over PCA normals (the model's and jet's sharp normals; sne/orient.py)
    thin_walls: bool
    sample: int  #: points in the sample oriented whole

    def as_json(self) -> dict:
        return {"method": self.method, "k": self.k, "guide": self.guide, "thin_walls": self.thin_walls,
                "sample": self.sample}


def sample_points_for(memory_limit: int, base_bytes: int) -> int:
    """The sample size that orients within `memory_limit` (`base_bytes`: what the process
    holds besides): at most `ORIENT_SAMPLE`, and at least 10k when that is not less."""
    from .orient import BYTES_PER_POINT

    fit = (memory_limit - base_bytes) // (BYTES_PER_POINT + _SAMPLE_BYTES)
    return int(min(ORIENT_SAMPLE, max(_MIN_SAMPLE, fit)))


def oriented_file(work: str, t: int) -> str:
    return f"{work}/oriented/{int(t)}.bin"


def _folder(work: str) -> str:
    return f"{work}/oriented"


def _sampled(rows: np.ndarray, n_valid: int, sample: int) -> np.ndarray:
    """`(m,)` bool: the rows in the sample (a hash of the row alone: the same for any tiling)."""
    if sample >= n_valid:
        return np.ones(rows.shape, dtype=bool)
    from .cover import splitmix64

    cut = np.uint64(min(int(sample / n_valid * 2.0**64), 2**64 - 1))
    return splitmix64(rows, _SAMPLE_SEED) < cut


def tile_wall_sample(tile_points: int, total_points: int) -> int:
    """The thin-wall sample of a tile (`sne.orient_normals(wall_sample=)`): its share of the
    whole cloud's `WALL_SAMPLE`, so that each tile looks for walls at the density the whole
    cloud would be tested at, not at 10k points of its own (walls a few of the cloud's
    spacings thick are thin at the whole cloud's 10k-point density only: round.stl at 300k
    points and low noise, 9 tiles, 85.0 -> 91.3 % outward); at least `TILE_WALL_SAMPLE_MIN`."""
    from .orient import WALL_SAMPLE

    share = WALL_SAMPLE * tile_points / max(total_points, 1)
    return max(TILE_WALL_SAMPLE_MIN, int(round(share)))


def _orient_kwargs(spec: OrientSpec, workers: int) -> dict:
    return {"k": spec.k, "guide": "pca" if spec.guide else None, "thin_walls": spec.thin_walls,
            "drop_invalid": True, "workers": workers}


def _tile_normals(plan, t: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Tile `t`'s interior: rows `(m,)` int64, float32 coordinates `(m, 3)` and unoriented
    normals `(m, 3)` (its points and its part file, row for row)."""
    from .tiles import read_part, tile_points

    rows, xyz = tile_points(plan, t)
    prow, normals = read_part(plan.part_file(t), int(plan.counts[t]))
    if not np.array_equal(rows, prow):  # pragma: no cover - both come from the same buckets
        raise RuntimeError(f"tile {t + 1}: its part file does not match its points")
    return rows, xyz, normals


def _orient_sample(plan, spec: OrientSpec, threads, log) -> dict:
    """Step 1: read the sample from the tiles, orient it whole, save it (atomically, last)."""
    from .knn import KDTree
    from .orient import orient_normals

    folder = _folder(plan.work)
    rows_l, xyz_l, nrm_l = [], [], []
    for t in range(len(plan.cells)):
        rows, xyz, normals = _tile_normals(plan, t)
        pick = _sampled(rows, plan.n_valid, spec.sample)
        rows_l.append(rows[pick])
        xyz_l.append(xyz[pick])
        nrm_l.append(normals[pick])
    rows = np.concatenate(rows_l)
    order = np.argsort(rows, kind="stable")
    rows = rows[order]
    xyz = np.concatenate(xyz_l)[order]
    normals = np.concatenate(nrm_l)[order]
    del rows_l, xyz_l, nrm_l
    exact = spec.sample >= plan.n_valid
    if log is not None:
        what = "the whole cloud" if exact else f"a sample of {rows.size:,} points"
        log(f"orienting {what} ({spec.method})")
    workers = threads or -1
    oriented = orient_normals(xyz.astype(np.float64), normals, method=spec.method,
                              **_orient_kwargs(spec, workers))
    spacing = 0.0
    if rows.size > VOTE_K:
        probe = xyz[:: max(1, rows.size // 10_000)]
        d, _ = KDTree(xyz).query(probe, k=VOTE_K + 1, workers=workers)
        spacing = float(np.median(d[:, -1]))
    for name, arr in (("rows", rows), ("xyz", xyz), ("normals", oriented)):
        np.save(f"{folder}/sample_{name}.npy", arr)
    meta = {"exact": bool(exact), "n": int(rows.size), "spacing": spacing}
    with open(f"{folder}/sample.json.tmp", "w") as fh:
        json.dump(meta, fh)
    os.replace(f"{folder}/sample.json.tmp", f"{folder}/sample.json")
    return meta


def _segments(pts: np.ndarray, oriented: np.ndarray, parent: np.ndarray) -> np.ndarray:
    """`(m,)` int64 segment of each point: the subtrees of the tile's spanning forest
    `parent` `(m,)` (-1 at roots) left when the edges whose oriented normals disagree
    (``n_i . n_parent < sne.dipole.TAU``) or whose chord leaves a tangent plane
    (`sne.dipole.CHORD`) are cut: the pieces a wrong flip inside the forest turned as a
    whole (`sne.dipole.tree_segments`). Across a thin wall the normals are opposite: cut."""
    from . import _core
    from .dipole import tree_segments

    child = np.flatnonzero(parent >= 0)
    agree = np.zeros(len(parent))
    agree[child] = np.einsum("ij,ij->i", oriented[child], oriented[parent[child]])
    return tree_segments(_core, parent, agree, pts, oriented)


def _complete(plan, t: int, xyz: np.ndarray, comp: np.ndarray, keep: np.ndarray, n_comp: int,
              margin: float) -> np.ndarray:
    """`(C,)` bool: the tile components with no point within `margin` of a side of tile
    `t`'s square that another tile's square could touch (sides on the grid's outer edge
    have no neighbour)."""
    cx, cy, x0, y0 = plan.origin(t)
    near = np.zeros(len(xyz), dtype=bool)
    x, y = xyz[:, 0].astype(np.float64), xyz[:, 1].astype(np.float64)
    if cx > 0:
        near |= x < x0 + margin
    if cx < plan.nx - 1:
        near |= x > x0 + plan.size - margin
    if cy > 0:
        near |= y < y0 + margin
    if cy < plan.ny - 1:
        near |= y > y0 + plan.size - margin
    touching = np.bincount(comp[keep], weights=near[keep], minlength=n_comp) > 0
    return ~touching


def orient_tile(plan, t: int, spec: OrientSpec, threads: int | None = None) -> dict:
    """Step 2 for tile `t`: orient its interior, give each component the sample's vote,
    save `oriented/<t>.bin`. Depends on nothing but the work folder, `plan` and `t`."""
    from .orient import orient_normals
    from .tiles import read_part, save_part

    folder = _folder(plan.work)
    workers = threads or -1
    with open(f"{folder}/sample.json") as fh:
        meta = json.load(fh)
    s_rows = np.load(f"{folder}/sample_rows.npy", mmap_mode="r")
    s_nrm = np.load(f"{folder}/sample_normals.npy", mmap_mode="r")
    stats = {"components": 0, "flipped_components": 0, "flipped_segments": 0, "flipped_points": 0,
             "doubted_components": 0}
    if meta["exact"]:  # the sample is the whole cloud: each point's own oriented sign
        rows, normals = read_part(plan.part_file(t), int(plan.counts[t]))
        mine = np.asarray(s_nrm[np.searchsorted(s_rows, rows)], dtype=np.float32)
        agree = np.einsum("ij,ij->i", normals, mine)
        out = np.where((agree < 0)[:, None], -normals, normals)
        out[~np.isfinite(mine).all(axis=1)] = np.nan
        save_part(oriented_file(plan.work, t), rows, out)
        return stats

    rows, xyz, normals = _tile_normals(plan, t)
    p64 = xyz.astype(np.float64)
    oriented, info = orient_normals(p64, normals, method=spec.method, return_info=True,
                                    wall_sample=tile_wall_sample(len(rows), int(np.sum(plan.counts))), clipped_xy=True,
                                    **_orient_kwargs(spec, workers))
    comp = np.asarray(info["components"])
    n_comp = int(info["n_components"])
    keep = comp >= 0
    s_xyz = np.load(f"{folder}/sample_xyz.npy", mmap_mode="r")
    # The sample points near the tile (x-y box widened by a few sample spacings; z is not cut).
    b = plan.boxes[t]
    margin = 4.0 * meta["spacing"]
    near = np.flatnonzero((s_xyz[:, 0] >= b[0] - margin) & (s_xyz[:, 0] <= b[1] + margin)
                          & (s_xyz[:, 1] >= b[2] - margin) & (s_xyz[:, 1] <= b[3] + margin))
    if near.size < VOTE_K:
        near = np.arange(len(s_xyz))
    s_nrm_near = np.asarray(s_nrm[near], dtype=np.float32)
    ok = np.isfinite(s_nrm_near).all(axis=1)
    near, s_nrm_near = near[ok], s_nrm_near[ok]
    vote, weight = np.zeros(len(rows)), np.zeros(len(rows))
    if near.size and keep.any():
        vote[keep], weight[keep] = sample_votes(xyz[keep], oriented[keep], np.asarray(s_xyz[near]), s_nrm_near, workers)
    # `turn` (m,): each point's sign relative to the tile's own orientation, step by step.
    total = np.bincount(comp[keep], weights=vote[keep], minlength=n_comp)
    flip = np.where(total < 0, -1.0, 1.0)
    turn = np.ones(len(rows))
    turn[keep] = flip[comp[keep]]

    # Three kinds of component keep all their own signs, side included, where the sample
    # disagrees. (a) Where the tile found thin walls at full density the sample may be too
    # sparse to see them: its faces then come out parallel, one of them wrong, and its votes
    # are no guide; such a component needs WALL_TRUST agreement with the sample at the
    # sample's own points (tile points too). The wall rules have already turned its wall
    # points away from the other face. (b) A component the tile's own outward check decided
    # (auto: a closed surface inside the tile, seen at full density) keeps its side against a
    # sample whose vote says the other. (c) A component wholly inside its tile (no point within
    # two sample spacings of a side the tile shares with another) is a whole component of
    # the cloud, oriented at full density as the in-memory run would.
    doubt = np.zeros(n_comp, dtype=bool)
    walled = np.asarray(info.get("wall_components", ()), dtype=np.int64)
    if walled.size:
        at = np.searchsorted(s_rows, rows)
        mine = (at < len(s_rows)) & keep
        mine[mine] = np.asarray(s_rows[at[mine]]) == rows[mine]
        now = oriented[mine] * turn[mine, None].astype(np.float32)
        same = np.einsum("ij,ij->i", now, np.asarray(s_nrm[at[mine]], dtype=np.float32)) > 0
        n_shared = np.bincount(comp[mine], minlength=n_comp)
        agree = np.bincount(comp[mine], weights=same, minlength=n_comp) / np.maximum(n_shared, 1)
        doubt[walled] = agree[walled] < WALL_TRUST
    decided = np.asarray(info.get("outward_votes", np.zeros((n_comp, 2)))).sum(axis=1) > 0
    doubt |= decided & (total < 0)
    doubt |= _complete(plan, t, xyz, comp, keep, n_comp, 2.0 * meta["spacing"])
    trusted = np.ones(len(rows), dtype=bool)
    trusted[keep] = ~doubt[comp[keep]]
    turn[~trusted] = 1.0

    n_seg = 0
    if keep.all() and len(rows) > 1:  # then the segments the sample clearly disagrees with
        seg = _segments(p64, oriented * turn[:, None].astype(np.float32), np.asarray(info["tree_parent"]))
        v = vote * turn
        seg_against = np.bincount(seg, weights=v) < -SEGMENT_AGAINST * np.bincount(seg, weights=np.abs(v))
        seg_against &= (np.bincount(seg) >= SEGMENT_MIN) & (np.bincount(seg, weights=~trusted) == 0)
        turn[seg_against[seg]] *= -1.0
        n_seg = int(np.count_nonzero(seg_against))
    # last, single points whose sample neighbours all but unanimously disagree
    point_against = (vote * turn < -POINT_AGAINST * weight) & trusted
    turn[point_against] *= -1.0
    stats.update(components=n_comp, flipped_components=int(np.count_nonzero((flip < 0) & ~doubt)),
                 flipped_segments=n_seg, flipped_points=int(np.count_nonzero(point_against)),
                 doubted_components=int(np.count_nonzero(doubt)))
    save_part(oriented_file(plan.work, t), rows, oriented * turn[:, None].astype(np.float32))
    return stats


def _orient_tile_task(plan, t: int, spec: OrientSpec):
    """On a Dask worker: `orient_tile` with the worker's thread count."""
    from .distributed import worker_threads

    return orient_tile(plan, t, spec, worker_threads())


def orient_tiles(plan, spec: OrientSpec, client=None, threads: int | None = None, log=None) -> dict:
    """Steps 1 and 2 for every tile without an oriented part yet (a --resume folder keeps
    them, and the sample, while the spec is the same). Returns the orientation's info."""
    folder = _folder(plan.work)
    spec_file = f"{folder}/spec.json"
    if os.path.exists(spec_file):
        with open(spec_file) as fh:
            if json.load(fh) != spec.as_json():
                shutil.rmtree(folder)  # another orientation: its sample and parts do not apply
    if not os.path.exists(spec_file):
        os.makedirs(folder, exist_ok=True)
        with open(spec_file + ".tmp", "w") as fh:
            json.dump(spec.as_json(), fh)
        os.replace(spec_file + ".tmp", spec_file)
    if os.path.exists(f"{folder}/sample.json"):
        with open(f"{folder}/sample.json") as fh:
            meta = json.load(fh)
    else:
        meta = _orient_sample(plan, spec, threads, log)
    n_tiles = len(plan.cells)
    todo = [t for t in range(n_tiles) if not os.path.exists(oriented_file(plan.work, t))]
    if todo and log is not None and not meta["exact"]:
        log(f"orienting {len(todo)} tile{'s' if len(todo) != 1 else ''} by the sample's vote")
    if client is not None and not meta["exact"]:
        from .distributed import map_tasks

        results = map_tasks(client, _orient_tile_task, [(plan, t, spec) for t in todo], what="orienting tiles")
    else:
        from .tiles import TileError, _cell_name

        results = []
        for i, t in enumerate(todo):
            t0 = time.perf_counter()
            try:
                results.append(orient_tile(plan, t, spec, threads))
            except (KeyboardInterrupt, MemoryError):
                raise
            except Exception as exc:  # noqa: BLE001 -- named by tile, one line
                raise TileError(f"orienting tile {t + 1}/{n_tiles} {_cell_name(plan, t)}: {exc}") from exc
            if log is not None and not meta["exact"]:
                log(f"oriented tile {i + 1}/{len(todo)} {_cell_name(plan, t)}: {int(plan.counts[t]):,} points, "
                    f"{time.perf_counter() - t0:.2f} s")
    return {"orient": spec.method, "orient_sample": int(meta["n"]), "orient_whole": bool(meta["exact"]),
            "orient_components": sum(r["components"] for r in results),
            **{f"orient_flipped_{what}": sum(r[f"flipped_{what}"] for r in results)
               for what in ("components", "segments", "points")},
            "orient_doubted_components": sum(r["doubted_components"] for r in results)}
