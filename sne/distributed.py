"""Tiles on a Dask cluster: the engine behind `sne estimate --dask` and
`sne.estimate_normals_file(..., client=)`.

Stage: an alternative to the one-process tile loop of `sne.tiles.estimate_normals_file`.
In: a `sne.tiles.TilePlan` (the work folder, on storage every worker sees, holds the
bucketed input) and the tiles still to do. Out: each tile's `TileResult`, handed to the
driver as it completes, which writes it as a part file and, at the end, the output.
Before that, for inputs that can be read from any row (.npy, binary PLY/PCD, LAS/LAZ), the
bounds and bucketing passes run here too, one task per row range (`map_tasks` with
`sne.tiles.bounds_range` / `bucket_range`): each worker reads its rows straight from
the input path, which must then be on storage every worker sees as well.

Dask's scheduler does the scheduling (`distributed` is the optional extra `sne[dask]`):
one task per tile, no retries for exceptions, so a tile that fails deterministically
stops the job with its error (`TileError` naming the tile; the driver leaves no output);
a worker that dies (killed, out of memory) has its tasks re-run elsewhere by the
scheduler (up to `distributed.scheduler.allowed-failures` deaths per task), and since a
task depends on nothing but the plan and its tile number, the re-run gives the same
bits. The model is loaded once per worker process (`cached_model`), never shipped with
the tasks. Workers use their own thread count (`local:N` starts N processes with one
thread each).
"""
from __future__ import annotations

import functools
import uuid

__all__ = ["INSTALL", "cached_model", "connect", "map_tasks", "run_tiles"]

INSTALL = 'pip install "sne[dask]" (or pip install "dask[distributed]")'


@functools.lru_cache(maxsize=4)
def cached_model(weights, device: str = "cpu"):
    """The model of `weights` (a path, or None for the shipped one), loaded once per process."""
    from .predict import _check_device, _resolve_model

    return _resolve_model(None, weights, _check_device(device))


def _distributed():
    try:
        import distributed
    except ImportError:
        raise ImportError(f"Dask needs the Python package 'distributed': {INSTALL}") from None
    return distributed


def connect(spec: str, timeout: str = "20s"):
    """A `distributed.Client` for `spec`: "local:N" (a LocalCluster of N worker processes,
    one thread each) or a scheduler address ("tcp://host:8786"). Returns (client, close)."""
    distributed = _distributed()
    spec = str(spec).strip()
    if spec.startswith("local:") or spec == "local":
        text = spec.partition(":")[2] or "2"
        if not text.isdigit() or int(text) < 1:
            raise ValueError(f"--dask local:N needs a positive number of workers, got {spec!r}")
        cluster = distributed.LocalCluster(n_workers=int(text), threads_per_worker=1, processes=True,
                                           dashboard_address=":0")
        client = distributed.Client(cluster)

        def close():
            client.close()
            cluster.close()

        return client, close
    try:
        client = distributed.Client(spec, timeout=timeout)
    except (OSError, TimeoutError, ValueError) as exc:
        raise ValueError(f"--dask {spec}: cannot reach the Dask scheduler ({exc})") from None
    return client, client.close


def worker_threads() -> int | None:
    """The thread count of the Dask worker this runs on (None outside a worker)."""
    try:
        from distributed import get_worker

        return get_worker().state.nthreads
    except (ImportError, ValueError, AttributeError):
        return None


def _tile_task(plan, t: int):
    """On a worker: one tile with the worker's thread count."""
    from . import tiles

    return tiles.run_tile(plan, t, worker_threads())


def run_tiles(client, plan, todo, take) -> None:
    """Submit one task per tile of `todo` and call `take(TileResult)` as each completes;
    on the first failed tile cancel the rest and raise `TileError` naming it."""
    distributed = _distributed()
    from .tiles import TileError, _cell_name

    if not todo:
        return
    [plan_f] = client.scatter([plan], broadcast=True, hash=False)
    token = uuid.uuid4().hex[:12]  # keys unique per run: a reused key would return an old result
    futures = {}
    for t in todo:
        f = client.submit(_tile_task, plan_f, t, key=f"sne-tile-{token}-{t}", pure=False, retries=0)
        futures[f] = t
    try:
        for f in distributed.as_completed(list(futures)):
            t = futures[f]
            if f.status != "finished":
                exc = f.exception()
                kind = "its worker died repeatedly" if type(exc).__name__ == "KilledWorker" else str(exc)
                raise TileError(f"tile {t + 1}/{len(plan.cells)} {_cell_name(plan, t)}: {kind}")
            take(f.result())
            f.release()
    finally:
        client.cancel(list(futures))


def map_tasks(client, fn, args_list, what: str) -> list:
    """`[fn(*args) for args in args_list]` as one Dask task each (the row ranges of the
    bounds and bucketing passes, `sne.tiles.bucket_range`), results in order. An error a
    task raises is raised here as it is (it names the file); a task whose worker died
    repeatedly raises RuntimeError naming `what` and the task."""
    distributed = _distributed()
    token = uuid.uuid4().hex[:12]
    futures = [client.submit(fn, *args, key=f"sne-{fn.__name__}-{token}-{i}", pure=False, retries=0)
               for i, args in enumerate(args_list)]
    try:
        out = []
        for i, f in enumerate(futures):
            try:
                out.append(f.result())
            except distributed.KilledWorker:
                raise RuntimeError(f"{what}: task {i + 1}/{len(futures)}: its worker died repeatedly") from None
            f.release()
        return out
    finally:
        client.cancel(futures)
