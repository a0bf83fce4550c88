"""`sne train`: the SNEtransformer training pipeline.

Data: clouds sampled on the fly from meshes (`--meshes DIR`, ground truth the
face normal) and/or the package's analytic shapes, in the six PCPNet variants
(clean, three Gaussian noise levels, striped and gradient density), made by the
benchmark generator's own code (`sne.sampling`); or PCPNet-layout folders
(`--data DIR --list FILE`). Shapes are split into train / validation by
`sne.sampling.split_shapes`, so the benchmark's test shapes never reach training.

Patches come from the C++ core in a background thread, so patch extraction
overlaps the model's forward and backward passes.
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import os
import queue
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .config import dataclass_from_dict

# torch (via .model) is imported inside functions, so `sne --help` stays fast.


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
    analytic: bool = True  # add the package's analytic shapes to the training shapes
    split_seed: int = 0  # seed of sne.sampling.split_shapes: must match the benchmark's
    augment_flips: bool = True  # random sign flips of the local axes
    resample_every: int = 1  # regenerate the clouds (new noise, new samples) every N epochs
    val_queries: int = 200  # query points per validation cloud (per-point protocol)
    val_points: int = 100_000
    checkpoint_minutes: float = 5.0
    time_limit_minutes: float = 0.0  # stop cleanly after this wall time (0 = no limit)
    workers: int = -1

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        return dataclass_from_dict(cls, d, "[train]")


def load_config(path: str | os.PathLike) -> tuple["ModelConfig", TrainConfig]:
    """Read a TOML config with `[model]` and `[train]` tables."""
    import tomllib

    from .model import ModelConfig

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
class Cloud:
    name: str
    variant: str
    points: np.ndarray  # (N, 3) float32
    normals: np.ndarray  # (N, 3) float32
    tree: object = None


class ShapeSource:
    """One shape that can be (re)sampled into any PCPNet variant.

    source: a mesh path or an analytic shape name, as in `sne.sampling.shape_catalog`.
    """

    def __init__(self, name: str, source):
        self.name, self.source = name, source
        self._mesh = None

    def make(self, variant: str, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        from . import sampling

        if isinstance(self.source, str):
            return sampling.make_variant(self.source, variant, n, rng)
        if self._mesh is None:
            self._mesh = sampling.load_mesh(self.source)
        return sampling.make_variant(self._mesh, variant, n, rng)


def discover_shapes(meshes: str | None, analytic: bool, split_seed: int) -> dict[str, list[ShapeSource]]:
    """Train / val / test shape sources: exactly the benchmark generator's split."""
    from . import sampling

    catalog = sampling.shape_catalog(meshes, analytic=analytic, seed=split_seed)
    if meshes and not any(not isinstance(src, str) for items in catalog.values() for _, src in items):
        raise ValueError(f"--meshes {meshes}: no mesh files found")
    return {split: [ShapeSource(name, src) for name, src in items] for split, items in catalog.items()}


def build_clouds(sources, variants, n, rng) -> list[Cloud]:
    from .knn import KDTree

    clouds = []
    for src in sources:
        for v in variants:
            pts, nrm = src.make(v, n, rng)
            clouds.append(Cloud(src.name, v, np.ascontiguousarray(pts, np.float32),
                                np.ascontiguousarray(nrm, np.float32), KDTree(pts)))
    return clouds


def load_pcpnet_clouds(data_dir: str, list_files: list[str]) -> list[Cloud]:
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
            clouds.append(Cloud(name, lp.stem, pts, nrm, KDTree(pts)))
    if not clouds:
        raise ValueError(f"--data {data_dir}: the list files name no shapes")
    return clouds


def make_batch(cloud: Cloud, centers: np.ndarray, mcfg: "ModelConfig", center_weight: float, workers: int,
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
    """Background thread producing training batches into a bounded queue."""

    def __init__(self, clouds: list[Cloud], mcfg: "ModelConfig", tcfg: TrainConfig, n_batches: int, seed: int):
        self.q: queue.Queue = queue.Queue(maxsize=4)
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._args = (clouds, mcfg, tcfg, n_batches, seed)
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        clouds, mcfg, tcfg, n_batches, seed = self._args
        rng = np.random.default_rng(seed)
        try:
            for _ in range(n_batches):
                if self._stop.is_set():
                    return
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


def validation_queries(clouds: list[Cloud], n_queries: int, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.choice(len(c.points), size=min(n_queries, len(c.points)), replace=False) for c in clouds]


def validate(model, clouds: list[Cloud], queries: list[np.ndarray], device, batch_size=64) -> dict:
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
    return {"categories": cats, "average": float(np.mean(list(cats.values())))}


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
    from .io import atomic_write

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


def train(mcfg: "ModelConfig", tcfg: TrainConfig, out_dir: str | os.PathLike, *, meshes: str | None = None,
          data: str | None = None, lists: list[str] | None = None, resume: bool = False, device: str = "cpu",
          threads: int | None = None, quiet: bool = False, config_path: str | None = None) -> dict:
    """Train (or resume) a model; returns the final metadata. Checkpoints go to out_dir."""
    import torch
    from tqdm import tqdm

    from .checkpoint import read_checkpoint, save_checkpoint
    from .model import SNETransformer, sin_loss

    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError("--device cuda requested but no CUDA device is available")
    if threads:
        torch.set_num_threads(threads)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(tcfg.seed)
    rng = np.random.default_rng(tcfg.seed)

    # Data.
    if data:
        if not lists:
            raise ValueError("--data needs at least one --list FILE")
        train_clouds = load_pcpnet_clouds(data, lists)
        val_clouds: list[Cloud] = []
        sources = None
        recipe = {"data": str(data), "lists": list(lists)}
    else:
        splits = discover_shapes(meshes, tcfg.analytic, tcfg.split_seed)
        sources = splits["train"]
        if not sources:
            raise ValueError("no training shapes: give --meshes DIR and/or enable analytic shapes")
        train_clouds = build_clouds(sources, tcfg.variants, tcfg.points_per_cloud, rng)
        val_clouds = build_clouds(splits["val"], tcfg.variants, tcfg.val_points, np.random.default_rng(12345))
        recipe = {"meshes": str(meshes) if meshes else None, "analytic": tcfg.analytic,
                  "train_shapes": [s.name for s in splits["train"]], "val_shapes": [s.name for s in splits["val"]],
                  "test_shapes": [s.name for s in splits["test"]], "variants": tcfg.variants,
                  "split_seed": tcfg.split_seed}
    val_q = validation_queries(val_clouds, tcfg.val_queries, seed=1)

    model = SNETransformer(mcfg).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=tcfg.lr, weight_decay=tcfg.weight_decay)
    sched = torch.optim.lr_scheduler.ExponentialLR(opt, gamma=tcfg.lr_decay)
    state = {"epoch": 0, "step": 0, "elapsed": 0.0, "best_val": math.inf, "log": []}
    last = out / "last.pt"
    if resume:
        ckpt = read_checkpoint(last)
        if ckpt["config"] != mcfg.to_dict():
            raise ValueError(f"{last}: checkpoint model config differs from the requested config")
        model.load_state_dict(ckpt["state_dict"])
        opt.load_state_dict(ckpt["optimizer"])
        sched.load_state_dict(ckpt["scheduler"])
        state = json.loads(ckpt["train_state"])
        torch.set_rng_state(ckpt["torch_rng"])
        rng = np.random.default_rng(tcfg.seed + 1000 * state["epoch"])
        if not quiet:
            print(f"resumed from {last} at epoch {state['epoch']}", file=sys.stderr)

    n_batches = max(1, tcfg.patches_per_epoch // tcfg.batch_size)
    meta_base = {"model_config": mcfg.to_dict(), "train_config": dataclasses.asdict(tcfg), "data_recipe": recipe,
                 "seed": tcfg.seed, "commit": _git_commit(), "config_file": config_path,
                 "torch": str(torch.__version__), "device": device}

    def checkpoint(path: Path, extra_meta: dict | None = None):
        meta = {**meta_base, "epoch": state["epoch"], "step": state["step"], "train_seconds": state["elapsed"],
                **(extra_meta or {})}
        save_checkpoint(path, model, meta, optimizer=opt.state_dict(), scheduler=sched.state_dict(),
                        train_state=json.dumps(state), torch_rng=torch.get_rng_state())

    t_session = time.time()
    stop = False
    while state["epoch"] < tcfg.epochs and not stop:
        epoch = state["epoch"]
        if sources is not None and epoch > 0 and tcfg.resample_every and epoch % tcfg.resample_every == 0:
            train_clouds = build_clouds(sources, tcfg.variants, tcfg.points_per_cloud,
                                        np.random.default_rng(tcfg.seed + 7919 * epoch))
        producer = BatchProducer(train_clouds, mcfg, tcfg, n_batches, seed=tcfg.seed * 100003 + epoch)
        model.train()
        losses = []
        t0 = time.time()
        last_ckpt = time.time()
        bar = tqdm(total=n_batches, desc=f"epoch {epoch + 1}/{tcfg.epochs}", disable=quiet, file=sys.stderr,
                   dynamic_ncols=True)
        try:
            for local, g, target, w in producer:
                if tcfg.warmup_steps and state["step"] < tcfg.warmup_steps:
                    for pg in opt.param_groups:
                        pg["lr"] = sched.get_last_lr()[0] * (state["step"] + 1) / tcfg.warmup_steps
                local_t = torch.from_numpy(local).to(device)
                pred = model(local_t, torch.from_numpy(g).to(device))
                loss = sin_loss(pred, torch.from_numpy(target).to(device),
                                None if w is None else torch.from_numpy(w).to(device))
                opt.zero_grad(set_to_none=True)
                loss.backward()
                if tcfg.grad_clip:
                    torch.nn.utils.clip_grad_norm_(model.parameters(), tcfg.grad_clip)
                opt.step()
                state["step"] += 1
                losses.append(loss.item())
                done = len(losses) * tcfg.batch_size
                bar.set_postfix(loss=f"{np.mean(losses[-50:]):.4f}", pps=f"{done / (time.time() - t0):.0f}")
                bar.update(1)
                if time.time() - last_ckpt > 60 * tcfg.checkpoint_minutes:
                    state["elapsed"] += time.time() - last_ckpt
                    last_ckpt = time.time()
                    checkpoint(last)  # mid-epoch safety copy; the epoch restarts on resume
                if tcfg.time_limit_minutes and time.time() - t_session > 60 * tcfg.time_limit_minutes:
                    stop = True
                    break
        finally:
            producer.close()
            bar.close()
        state["elapsed"] += time.time() - last_ckpt
        epoch_seconds = time.time() - t0
        val = validate(model, val_clouds, val_q, device) if val_clouds else None
        state["epoch"] += 1
        sched.step()
        row = {"epoch": state["epoch"], "step": state["step"], "train_loss": float(np.mean(losses)),
               "val_rmse": val["average"] if val else float("nan"),
               **({f"val_{k}": v for k, v in val["categories"].items()} if val else {}),
               "lr": opt.param_groups[0]["lr"], "epoch_seconds": epoch_seconds,
               "patches_per_second": len(losses) * tcfg.batch_size / epoch_seconds, "elapsed": state["elapsed"]}
        state["log"].append(row)
        _write_log(out, state["log"])
        plot_log(state["log"], out / "training.png")
        if not quiet:
            print(f"epoch {state['epoch']}: loss {row['train_loss']:.4f} val RMSE {row['val_rmse']:.2f} deg "
                  f"({row['patches_per_second']:.0f} patches/s)", file=sys.stderr)
        val_meta = {"validation": val}
        checkpoint(last, val_meta)
        if val and val["average"] < state["best_val"]:
            state["best_val"] = val["average"]
            checkpoint(out / "best.pt", val_meta)
        elif not val_clouds:
            checkpoint(out / "best.pt", val_meta)
    if (out / "best.pt").exists():
        from .checkpoint import export_model

        export_model(out / "best.pt", out / "model.pt")  # model-only copy, ready to ship or pass as --weights
    return {**meta_base, "log": state["log"], "best_val": state["best_val"]}


def _write_log(out: Path, rows: list[dict]) -> None:
    from .io import atomic_write

    keys = list(dict.fromkeys(k for r in rows for k in r))
    with atomic_write(out / "log.csv", "w") as fh:
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    with atomic_write(out / "log.json", "w") as fh:
        json.dump(rows, fh, indent=1)


# --------------------------------------------------------------------------- CLI


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", help="TOML config with [model] and [train] tables (e.g. configs/cpu-default.toml)")
    p.add_argument("--out", required=True,
                   help="run folder: checkpoints last.pt/best.pt, model-only model.pt, log.csv, log.json, training.png")
    p.add_argument("--meshes", help="folder of meshes to sample training clouds from (split by shape)")
    p.add_argument("--no-analytic", action="store_true", help="do not add the built-in analytic shapes")
    p.add_argument("--data", help="PCPNet-layout folder to train on instead of meshes")
    p.add_argument("--list", action="append", dest="lists", help="list file of --data shapes (repeatable)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    p.add_argument("--device", default="cpu", help="cpu or cuda (default cpu)")
    p.add_argument("--threads", type=int, help="torch threads (default: torch's choice)")
    p.add_argument("--epochs", type=int, help="override [train] epochs")
    p.add_argument("--patches-per-epoch", type=int, help="override [train] patches_per_epoch")
    p.add_argument("--time-limit", type=float, help="stop cleanly after this many minutes")
    p.add_argument("--seed", type=int, help="override [train] seed")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def main(args) -> int:
    from .model import ModelConfig

    mcfg, tcfg = load_config(args.config) if args.config else (ModelConfig(), TrainConfig())
    for attr, key in (("epochs", "epochs"), ("patches_per_epoch", "patches_per_epoch"),
                      ("time_limit", "time_limit_minutes"), ("seed", "seed")):
        if getattr(args, attr) is not None:
            setattr(tcfg, key, getattr(args, attr))
    if args.no_analytic:
        tcfg.analytic = False
    result = train(mcfg, tcfg, args.out, meshes=args.meshes, data=args.data, lists=args.lists,
                   resume=args.resume, device=args.device, threads=args.threads, quiet=args.quiet,
                   config_path=args.config)
    print(json.dumps({"best_val_rmse": result["best_val"], "epochs": len(result["log"])}))
    return 0
