"""`sne train`: the SNEtransformer training pipeline.

Data: clouds sampled on the fly from meshes (`--meshes DIR`, ground truth the
face normal) and/or the package's analytic shapes, in the six PCPNet variants
(clean, three Gaussian noise levels, striped and gradient density), made by the
benchmark generator's own code (`sne.data.sampling`); or PCPNet-layout folders
(`--data DIR --list FILE`). Shapes are split into train / validation by
`sne.data.sampling.split_shapes`, so the benchmark's test shapes never reach training.

Patches come from the C++ core in a background thread, so patch extraction
overlaps the model's forward and backward passes.
"""
from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import queue
import signal
import subprocess
import sys
import threading
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .config import dataclass_from_dict

# torch (via .model) is imported inside functions, so `sne --help` stays fast.
if TYPE_CHECKING:
    from .nn.model import ModelConfig


@dataclass
class TrainConfig:
    """Optimisation and data recipe; saved inside every checkpoint next to ModelConfig."""

    batch_size: int = 32
    epochs: int = 250
    patches_per_epoch: int = 100_000
    lr: float = 2e-4
    lr_decay: float = 0.99  # lr multiplied by this after every epoch (paper: fixed factor)
    warmup_steps: int = 0
    weight_decay: float = 0.0
    grad_clip: float = 1.0
    center_weight: float = 0.0  # extra loss weight exp(-(d/r)^2 / 0.1) on points near the patch centre
    seed: int = 0
    points_per_cloud: int = 100_000
    variants: list = field(default_factory=lambda: [
        "no_noise", "low_noise", "med_noise", "high_noise", "vardensity_striped", "vardensity_gradient"])
    val_variants: list = field(default_factory=list)  # validation categories (empty: the training variants)
    analytic: bool = True  # add the package's analytic shapes to the training shapes
    split_seed: int = 0  # seed of sne.data.sampling.split_shapes: must match the benchmark's
    augment_flips: bool = True  # random sign flips of the local axes
    resample_every: int = 1  # regenerate the clouds (new noise, new samples) every N epochs
    val_queries: int = 200  # query points per validation cloud (per-point protocol)
    val_points: int = 100_000
    checkpoint_minutes: float = 5.0
    time_limit_minutes: float = 0.0  # stop cleanly after this wall time (0 = no limit)
    workers: int = -1

    @classmethod
    def from_dict(cls, d: dict) -> TrainConfig:
        return dataclass_from_dict(cls, d, "[train]")


def load_config(path: str | os.PathLike) -> tuple[ModelConfig, TrainConfig]:
    """Read a TOML config with `[model]` and `[train]` tables."""
    import tomllib

    from .nn.model import ModelConfig

    path = Path(path)
    try:
        with open(path, "rb") as fh:
            raw = tomllib.load(fh)
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such config file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: invalid TOML: {exc}") from None
    unknown = set(raw) - {"model", "train", "description"}
    if unknown:
        raise ValueError(f"{path}: unknown tables {sorted(unknown)} (expected [model] and [train])")
    return ModelConfig.from_dict(raw.get("model", {})), TrainConfig.from_dict(raw.get("train", {}))


# --------------------------------------------------------------------------- data


@dataclass
class TrainingCloud:
    name: str
    variant: str
    points: np.ndarray  # (N, 3) float32
    normals: np.ndarray  # (N, 3) float32
    tree: object = None


class ShapeSource:
    """One shape that can be (re)sampled into any PCPNet variant.

    source: a mesh path or an analytic shape name, as in `sne.data.sampling.shape_catalog`.
    """

    def __init__(self, name: str, source):
        self.name, self.source = name, source
        self._mesh = None

    def make(self, variant: str, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        from .data import sampling

        if isinstance(self.source, str):
            return sampling.make_variant(self.source, variant, n, rng)
        if self._mesh is None:
            # One rule for every mesh we sample, as the benchmark does: bounding box centred,
            # diagonal 1 (noise and scanner settings are relative to the diagonal anyway).
            v, f = sampling.load_mesh(self.source)
            self._mesh = (sampling.normalize_vertices(v), f)
        return sampling.make_variant(self._mesh, variant, n, rng)


def discover_shapes(meshes: str | None, analytic: bool, split_seed: int) -> dict[str, list[ShapeSource]]:
    """Train / val / test shape sources: exactly the benchmark generator's split."""
    from .data import sampling

    catalog = sampling.shape_catalog(meshes, analytic=analytic, seed=split_seed)
    if meshes and not any(not isinstance(src, str) for items in catalog.values() for _, src in items):
        raise ValueError(f"--meshes {meshes}: no mesh files found")
    return {split: [ShapeSource(name, src) for name, src in items] for split, items in catalog.items()}


def _seed(*parts) -> np.random.Generator:
    """A generator that is a pure function of `parts` (ints or str names).

    Every random stream of training is derived this way from (seed, generation
    or epoch, step, name), so a resumed run needs no generator state: it re-derives
    the stream at the point where it stopped, and adding a variant or a shape
    does not change the other clouds' samples.
    """
    ints = [zlib.crc32(x.encode()) if isinstance(x, str) else int(x) for x in parts]
    return np.random.default_rng(np.random.SeedSequence(ints))


def build_clouds(sources, variants, n, seed: int, generation: int) -> list[TrainingCloud]:
    """One cloud per (source, variant), each sampled from its own `(seed, generation, name, variant)` stream."""
    from .knn import KDTree

    clouds = []
    for src in sources:
        for v in variants:
            pts, nrm = src.make(v, n, _seed(seed, generation, src.name, v))
            clouds.append(TrainingCloud(src.name, v, np.ascontiguousarray(pts, np.float32),
                                np.ascontiguousarray(nrm, np.float32), KDTree(pts)))
    return clouds


def load_pcpnet_clouds(data_dir: str, list_files: list[str]) -> list[TrainingCloud]:
    """Clouds from a PCPNet-layout folder: `<name>.xyz` + `<name>.normals` per list entry."""
    from . import io
    from .knn import KDTree

    clouds = []
    for lf in list_files:
        lp = Path(lf) if Path(lf).exists() else Path(data_dir) / lf
        names = [ln.strip() for ln in lp.read_text().splitlines() if ln.strip()]
        for name in names:
            pts = io.read_xyz(Path(data_dir) / f"{name}.xyz")
            nrm = io.read_normals(Path(data_dir) / f"{name}.normals")
            if len(pts) != len(nrm):
                raise ValueError(f"{name}: {len(pts)} points but {len(nrm)} normals")
            clouds.append(TrainingCloud(name, lp.stem, pts, nrm, KDTree(pts)))
    if not clouds:
        raise ValueError(f"--data {data_dir}: the list files name no shapes")
    return clouds


def make_batch(cloud: TrainingCloud, centers: np.ndarray, mcfg: ModelConfig, center_weight: float, workers: int,
               rng: np.random.Generator | None = None):
    """One training batch: (local (B,P,3), graph (B,P,k), target (B,P,3), weight (B,P) | None).

    With `rng`, each patch's local axes get random sign flips: the PCA frame's
    sign convention is arbitrary where the patch is near-symmetric, so the model
    must not depend on it. (Reflections keep unoriented normals exact.)
    """
    from . import patches

    p = patches.extract(cloud.points, cloud.points[centers], patch_size=mcfg.patch_size,
                        tree=cloud.tree, workers=workers)
    target = patches.to_local(cloud.normals[p.indices], p.rotations)
    local = p.local
    if rng is not None:
        flips = rng.choice(np.array([-1.0, 1.0], np.float32), size=(len(centers), 1, 3))
        local = np.ascontiguousarray(local * flips)
        target = target * flips
    g = patches.graph(local, k=mcfg.k_graph, workers=workers)
    w = None
    if center_weight > 0:
        d2 = np.square(local).sum(-1)
        w = (1.0 + center_weight * np.exp(-d2 / 0.1)).astype(np.float32)
    return local, g, np.ascontiguousarray(target, np.float32), w


class BatchProducer:
    """Background thread producing the batches `start..n_batches-1` of one epoch into a bounded queue.

    Batch b of epoch e is a pure function of (seed, e, b) and the clouds, so an
    epoch resumed at step b continues with exactly the batches it would have seen.
    """

    def __init__(self, clouds: list[TrainingCloud], mcfg: ModelConfig, tcfg: TrainConfig, n_batches: int, epoch: int,
                 start: int = 0):
        self.q: queue.Queue = queue.Queue(maxsize=4)
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._args = (clouds, mcfg, tcfg, n_batches, epoch, start)
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        clouds, mcfg, tcfg, n_batches, epoch, start = self._args
        try:
            for b in range(start, n_batches):
                if self._stop.is_set():
                    return
                rng = _seed(tcfg.seed, 1, epoch, b)
                c = clouds[rng.integers(len(clouds))]
                centers = rng.integers(0, len(c.points), size=tcfg.batch_size)
                self.q.put(make_batch(c, centers, mcfg, tcfg.center_weight, tcfg.workers,
                                      rng if tcfg.augment_flips else None))
        except BaseException as exc:  # surfaced in the training loop
            self.error = exc
        finally:
            self.q.put(None)

    def __iter__(self):
        while True:
            item = self.q.get()
            if item is None:
                if self.error is not None:
                    raise self.error
                return
            yield item

    def close(self):
        self._stop.set()
        while self.thread.is_alive():
            try:
                self.q.get(timeout=0.1)
            except queue.Empty:
                pass


# --------------------------------------------------------------------------- validation


def validation_queries(clouds: list[TrainingCloud], n_queries: int, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.choice(len(c.points), size=min(n_queries, len(c.points)), replace=False) for c in clouds]


def validate(model, clouds: list[TrainingCloud], queries: list[np.ndarray], device, batch_size=64) -> dict:
    """Per-point protocol on held-out clouds: per-cloud angle RMSE, mean per variant, average.

    Uses the predictor's own per-point mode, so validation scores what users run.
    """
    from . import metrics
    from .predict import predict_normals

    per_variant: dict[str, list[float]] = {}
    for c, qi in zip(clouds, queries):
        pred = predict_normals(c.points, model=model, mode="per-point", query_indices=qi, batch_size=batch_size,
                               device=device)
        per_variant.setdefault(c.variant, []).append(float(metrics.rmse_deg(pred, c.normals[qi])))
    cats = {v: float(np.mean(r)) for v, r in per_variant.items()}
    keys = _average_over(list(cats))
    return {"categories": cats, "average": float(np.mean([cats[k] for k in keys])), "average_over": keys,
            "average_all": float(np.mean(list(cats.values())))}


def _average_over(val_variants: list[str]) -> list[str]:
    """The categories the validation average (and so best.pt) is taken over: the PCPNet ones
    when any are validated, as in `sne eval` (extra categories such as scan are reported apart)."""
    from .data.sampling import VARIANTS

    return [v for v in val_variants if v in VARIANTS] or list(val_variants)


# --------------------------------------------------------------------------- loop


def _git_commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5,
                              cwd=Path(__file__).parent).stdout.strip() or "unknown"
    except Exception:
        return "unknown"


def plot_log(log_rows: list[dict], path: Path) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    from ._atomic import atomic_write

    ep = [r["epoch"] for r in log_rows]
    fig, ax1 = plt.subplots(figsize=(7, 4))
    ax1.plot(ep, [r["train_loss"] for r in log_rows], "b-", label="train sin loss")
    ax1.set_xlabel("epoch")
    ax1.set_ylabel("train sin loss", color="b")
    ax2 = ax1.twinx()
    ax2.plot(ep, [r["val_rmse"] for r in log_rows], "r-o", ms=3, label="val RMSE")
    ax2.set_ylabel("validation RMSE (deg)", color="r")
    fig.tight_layout()
    with atomic_write(path, "wb") as fh:
        fig.savefig(fh, format="png", dpi=100)
    plt.close(fig)


def _warm_start_base(path: str | os.PathLike, mcfg: ModelConfig) -> tuple[dict, dict]:
    """(state_dict, {"path", "train_seconds", "patches"}) of a model to start from; its config must match."""
    from .nn.checkpoint import read_checkpoint

    ckpt = read_checkpoint(path)
    if ckpt["config"] != mcfg.to_dict():
        raise ValueError(f"--init-weights {path}: model config {ckpt['config']} differs from the requested "
                         f"{mcfg.to_dict()}")
    meta = ckpt.get("metadata", {}) or {}
    seconds = meta.get("train_seconds_total", meta.get("train_seconds", 0.0))
    patches = meta.get("patches_seen_total")
    if patches is None:  # older checkpoints: optimizer steps x batch size
        tc = meta.get("train_config") or {}
        patches = int(meta.get("step", 0)) * int(tc.get("batch_size", 0) if isinstance(tc, dict) else 0)
    return ckpt["state_dict"], {"path": str(path), "train_seconds": float(seconds or 0.0), "patches": int(patches)}


def _schedulers(opt, tcfg: TrainConfig) -> dict:
    """LR schedule: linear warm-up over `warmup_steps` optimizer steps (stepped per step), times
    `lr_decay` per epoch (stepped per epoch). Both are chainable, so their factors multiply."""
    import torch

    scheds = {}
    if tcfg.warmup_steps:
        scheds["warmup"] = torch.optim.lr_scheduler.LinearLR(opt, start_factor=1.0 / tcfg.warmup_steps,
                                                             end_factor=1.0, total_iters=tcfg.warmup_steps)
    scheds["decay"] = torch.optim.lr_scheduler.ExponentialLR(opt, gamma=tcfg.lr_decay)
    return scheds


def _generation(epoch: int, resample_every: int) -> int:
    """Which set of training clouds epoch `epoch` uses (new noise and samples every `resample_every` epochs)."""
    return epoch // resample_every if resample_every else 0


def train(mcfg: ModelConfig, tcfg: TrainConfig, out_dir: str | os.PathLike, *, meshes: str | None = None,
          data: str | None = None, lists: list[str] | None = None, resume: bool | str | os.PathLike = False,
          init_weights: str | os.PathLike | None = None, device: str = "cpu", threads: int | None = None,
          quiet: bool = False, config_path: str | None = None, max_steps: int | None = None) -> dict:
    """Train (or resume) a model; returns the final metadata. Checkpoints go to out_dir.

    resume: True resumes from OUT/last.pt, a path from that checkpoint. A resumed run
    equals the uninterrupted one (same batches, same weights to float tolerance), also
    when it stopped mid-epoch. The data recipe (variants, val_variants) is read from the
    current config, so it may change between stretches; the optimisation state does not.
    init_weights: start from this model's weights (config must match); its training time
    and patches are carried into the cumulative totals.
    max_steps: stop cleanly (mid-epoch checkpoint) once this many optimizer steps are done.
    """
    import torch
    from tqdm import tqdm

    from .nn.checkpoint import load_model, read_checkpoint, save_checkpoint
    from .nn.model import SNETransformer, sin_loss

    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError("--device cuda requested but no CUDA device is available")
    if resume and init_weights:
        raise ValueError("--init-weights starts a new run; it cannot be combined with --resume")
    if threads:
        torch.set_num_threads(threads)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    last = out / "last.pt"
    resume_path = (last if resume is True or resume == "" else Path(resume)) if resume else None
    ckpt = read_checkpoint(resume_path) if resume_path else None  # fail before building any data
    torch.manual_seed(tcfg.seed)

    # Data.
    val_variants = list(tcfg.val_variants or tcfg.variants)
    if data:
        if not lists:
            raise ValueError("--data needs at least one --list FILE")
        fixed_clouds = load_pcpnet_clouds(data, lists)
        val_clouds: list[TrainingCloud] = []
        sources = None
        recipe = {"data": str(data), "lists": list(lists)}
    else:
        splits = discover_shapes(meshes, tcfg.analytic, tcfg.split_seed)
        sources = splits["train"]
        if not sources:
            raise ValueError("no training shapes: give --meshes DIR and/or enable analytic shapes")
        val_clouds = build_clouds(splits["val"], val_variants, tcfg.val_points, 12345, 0)
        recipe = {"meshes": str(meshes) if meshes else None, "analytic": tcfg.analytic,
                  "train_shapes": [s.name for s in splits["train"]], "val_shapes": [s.name for s in splits["val"]],
                  "test_shapes": [s.name for s in splits["test"]], "variants": tcfg.variants,
                  "val_variants": val_variants, "split_seed": tcfg.split_seed}
    val_q = validation_queries(val_clouds, tcfg.val_queries, seed=1)

    model = SNETransformer(mcfg).to(device)
    state = {"epoch": 0, "step": 0, "epoch_step": 0, "epoch_loss_sum": 0.0, "data_crc": 0, "elapsed": 0.0,
             "patches": 0, "best_val": math.inf, "log": [], "base": {"path": None, "train_seconds": 0.0, "patches": 0}}
    if init_weights:
        sd, state["base"] = _warm_start_base(init_weights, mcfg)
        model.load_state_dict(sd)
    opt = torch.optim.Adam(model.parameters(), lr=tcfg.lr, weight_decay=tcfg.weight_decay)
    scheds = _schedulers(opt, tcfg)
    if ckpt is not None:
        if ckpt["config"] != mcfg.to_dict():
            raise ValueError(f"{resume_path}: checkpoint model config differs from the requested config")
        if "train_state" not in ckpt:
            raise ValueError(f"{resume_path}: a model-only checkpoint cannot be resumed (use --init-weights)")
        state = json.loads(ckpt["train_state"])
        old = (ckpt.get("metadata") or {}).get("train_config") or {}
        for key in ("batch_size", "seed", "warmup_steps", "lr", "lr_decay") + (
                ("patches_per_epoch",) if state["epoch_step"] else ()):
            if key in old and old[key] != getattr(tcfg, key):
                raise ValueError(f"{resume_path}: [train] {key} = {getattr(tcfg, key)!r} differs from the "
                                 f"checkpoint's {old[key]!r}; resuming needs the same optimisation recipe")
        model.load_state_dict(ckpt["state_dict"])
        opt.load_state_dict(ckpt["optimizer"])
        for name, sched in scheds.items():
            sched.load_state_dict(ckpt["scheduler"][name])
        torch.set_rng_state(ckpt["torch_rng"])
        if device.startswith("cuda") and ckpt.get("cuda_rng") is not None:
            torch.cuda.set_rng_state_all(ckpt["cuda_rng"])
        if not quiet:
            print(f"resumed from {resume_path} at epoch {state['epoch']} step {state['epoch_step']}", file=sys.stderr)

    n_batches = max(1, tcfg.patches_per_epoch // tcfg.batch_size)
    meta_base = {"model_config": mcfg.to_dict(), "train_config": dataclasses.asdict(tcfg), "data_recipe": recipe,
                 "seed": tcfg.seed, "commit": _git_commit(), "config_file": config_path,
                 "torch": str(torch.__version__), "device": device}

    def totals() -> dict:
        return {"train_seconds": state["elapsed"], "patches_seen": state["patches"],
                "train_seconds_total": state["base"]["train_seconds"] + state["elapsed"],
                "patches_seen_total": state["base"]["patches"] + state["patches"], "init_weights": state["base"]}

    def checkpoint(path: Path, extra_meta: dict | None = None, model_only: bool = False):
        meta = {**meta_base, "epoch": state["epoch"], "step": state["step"], **totals(), **(extra_meta or {})}
        if model_only:
            save_checkpoint(path, model, meta)
            return
        save_checkpoint(path, model, meta, optimizer=opt.state_dict(),
                        scheduler={k: v.state_dict() for k, v in scheds.items()}, train_state=json.dumps(state),
                        torch_rng=torch.get_rng_state(),
                        cuda_rng=torch.cuda.get_rng_state_all() if device.startswith("cuda") else None)

    t_mark = time.time()  # wall time up to here is already in state["elapsed"]

    def tick():
        nonlocal t_mark
        now = time.time()
        state["elapsed"] += now - t_mark
        t_mark = now

    protocol = {"average_over": _average_over(val_variants), "val_queries": tcfg.val_queries,
                "val_points": tcfg.val_points}
    if ckpt is not None:
        old_train = (ckpt.get("metadata") or {}).get("train_config") or {}
        old_protocol = state.get("val_protocol") or {
            "average_over": _average_over(state.get("val_variants", val_variants)),
            "val_queries": old_train.get("val_queries", tcfg.val_queries),
            "val_points": old_train.get("val_points", tcfg.val_points)}
        if old_protocol != protocol:
            # Validation averages under another protocol do not compare: score the best model
            # so far under the new one, so that best.pt is only replaced by a better model.
            changed = ", ".join(f"{k} {old_protocol.get(k)!r} -> {v!r}" for k, v in protocol.items()
                                if old_protocol.get(k) != v)
            state["best_val"] = math.inf
            if (out / "best.pt").exists() and val_clouds:
                best_model, _ = load_model(out / "best.pt", device)
                state["best_val"] = validate(best_model, val_clouds, val_q, device)["average"]
                del best_model
            if not quiet:
                print(f"validation protocol changed ({changed}): best so far re-scored as "
                      f"{state['best_val']:.3f}", file=sys.stderr)
    state["val_variants"] = val_variants
    state["val_protocol"] = protocol
    if init_weights and val_clouds:
        # the starting point's own validation: the campaign's best.pt must beat it
        val = validate(model, val_clouds, val_q, device)
        state["best_val"] = val["average"]
        tick()
        state["log"].append({"epoch": 0, "step": 0, "train_loss": float("nan"), "val_rmse": val["average"],
                             **{f"val_{k}": v for k, v in val["categories"].items()},
                             "lr": opt.param_groups[0]["lr"], "elapsed": state["elapsed"],
                             "train_hours_total": totals()["train_seconds_total"] / 3600,
                             "patches_total": totals()["patches_seen_total"], "variants": "+".join(tcfg.variants)})
        _write_log(out, state["log"])
        print(f"start ({init_weights}): val RMSE {val['average']:.2f} deg", file=sys.stderr, flush=True)

    terminated = threading.Event()  # SIGTERM: checkpoint at the next step and stop (a stretch's clean end)
    try:
        old_term = signal.signal(signal.SIGTERM, lambda *_: terminated.set())
    except ValueError:  # not the main thread: no handler
        old_term = None
    t_session = time.time()
    last_ckpt = time.time()
    cloud_key = None
    train_clouds: list[TrainingCloud] = []
    stop = False
    while state["epoch"] < tcfg.epochs and not stop:
        epoch = state["epoch"]
        if sources is None:
            train_clouds = fixed_clouds
        elif cloud_key != (gen := _generation(epoch, tcfg.resample_every), tuple(tcfg.variants)):
            cloud_key = (gen, tuple(tcfg.variants))
            train_clouds = build_clouds(sources, tcfg.variants, tcfg.points_per_cloud, tcfg.seed, gen)
        producer = BatchProducer(train_clouds, mcfg, tcfg, n_batches, epoch, start=state["epoch_step"])
        model.train()
        t0, steps0 = time.time(), state["epoch_step"]
        bar = tqdm(total=n_batches, initial=steps0, desc=f"epoch {epoch + 1}/{tcfg.epochs}", disable=quiet,
                   file=sys.stderr, dynamic_ncols=True)
        recent: list[float] = []
        try:
            for local, g, target, w in producer:
                state["data_crc"] = zlib.crc32(local.tobytes(), state["data_crc"])
                local_t = torch.from_numpy(local).to(device)
                pred = model(local_t, torch.from_numpy(g).to(device))
                loss = sin_loss(pred, torch.from_numpy(target).to(device),
                                None if w is None else torch.from_numpy(w).to(device))
                opt.zero_grad(set_to_none=True)
                loss.backward()
                if tcfg.grad_clip:
                    torch.nn.utils.clip_grad_norm_(model.parameters(), tcfg.grad_clip)
                opt.step()
                if "warmup" in scheds and state["step"] < tcfg.warmup_steps:
                    scheds["warmup"].step()
                state["step"] += 1
                state["epoch_step"] += 1
                state["patches"] += tcfg.batch_size
                lv = loss.item()
                state["epoch_loss_sum"] += lv
                recent = (recent + [lv])[-50:]
                done = (state["epoch_step"] - steps0) * tcfg.batch_size
                bar.set_postfix(loss=f"{np.mean(recent):.4f}", pps=f"{done / (time.time() - t0):.0f}")
                bar.update(1)
                limit_hit = (tcfg.time_limit_minutes and time.time() - t_session > 60 * tcfg.time_limit_minutes) \
                    or (max_steps is not None and state["step"] >= max_steps) or terminated.is_set()
                if state["epoch_step"] < n_batches and (
                        limit_hit or time.time() - last_ckpt > 60 * tcfg.checkpoint_minutes):
                    tick()
                    checkpoint(last)  # mid-epoch: a resume continues at this step
                    last_ckpt = time.time()
                if limit_hit:
                    stop = True
                    break
        finally:
            producer.close()
            bar.close()
        if state["epoch_step"] < n_batches:
            break  # stopped mid-epoch; last.pt holds the exact position
        epoch_seconds = time.time() - t0
        val = validate(model, val_clouds, val_q, device) if val_clouds else None
        state["epoch"] += 1
        scheds["decay"].step()
        tick()
        tot = totals()
        row = {"epoch": state["epoch"], "step": state["step"], "train_loss": state["epoch_loss_sum"] / n_batches,
               "val_rmse": val["average"] if val else float("nan"),
               **({f"val_{k}": v for k, v in val["categories"].items()} if val else {}),
               "lr": opt.param_groups[0]["lr"], "epoch_seconds": epoch_seconds,
               "patches_per_second": (n_batches - steps0) * tcfg.batch_size / epoch_seconds,
               "elapsed": state["elapsed"], "train_hours_total": tot["train_seconds_total"] / 3600,
               "patches_total": tot["patches_seen_total"], "variants": "+".join(tcfg.variants),
               "data_crc": f"{state['data_crc']:08x}"}
        state["epoch_step"], state["epoch_loss_sum"], state["data_crc"] = 0, 0.0, 0
        state["log"].append(row)
        _write_log(out, state["log"])
        plot_log(state["log"], out / "training.png")
        # one line per epoch even with --quiet (which only drops the progress bar)
        print(f"epoch {state['epoch']}: loss {row['train_loss']:.4f} val RMSE {row['val_rmse']:.2f} deg "
              f"({row['patches_per_second']:.0f} patches/s, {row['train_hours_total']:.2f} h and "
              f"{row['patches_total']} patches in total)", file=sys.stderr, flush=True)
        val_meta = {"validation": val}
        improved = val is not None and val["average"] < state["best_val"]
        if improved:
            state["best_val"] = val["average"]
        checkpoint(last, val_meta)
        last_ckpt = time.time()
        if improved or not val_clouds:
            checkpoint(out / "best.pt", val_meta, model_only=True)  # small: weights + metadata only
        if tcfg.time_limit_minutes and time.time() - t_session > 60 * tcfg.time_limit_minutes:
            stop = True
        if (max_steps is not None and state["step"] >= max_steps) or terminated.is_set():
            stop = True
    if old_term is not None:
        signal.signal(signal.SIGTERM, old_term)
    if terminated.is_set():
        print(f"stopped by SIGTERM at epoch {state['epoch']} step {state['epoch_step']}; resume from {last}",
              file=sys.stderr, flush=True)
    if (out / "best.pt").exists():
        from .nn.checkpoint import export_model

        export_model(out / "best.pt", out / "model.pt")  # model-only copy, ready to ship or pass as --weights
    return {**meta_base, **totals(), "log": state["log"], "best_val": state["best_val"], "epoch": state["epoch"],
            "epoch_step": state["epoch_step"], "step": state["step"]}


def _write_log(out: Path, rows: list[dict]) -> None:
    from ._atomic import atomic_write

    keys = list(dict.fromkeys(k for r in rows for k in r))
    with atomic_write(out / "log.csv", "w") as fh:
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    with atomic_write(out / "log.json", "w") as fh:
        json.dump(rows, fh, indent=1)
