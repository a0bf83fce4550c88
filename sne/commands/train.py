"""`sne train`: train an SNEtransformer model (the pipeline is `sne.train`).

Imports torch only when it runs, so `sne --help` stays fast.
"""
from __future__ import annotations

import argparse
import json


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", help="TOML config with [model] and [train] tables (e.g. configs/cpu-default.toml)")
    p.add_argument("--out", required=True,
                   help="run folder: checkpoints last.pt/best.pt, model-only model.pt, log.csv, log.json, training.png")
    p.add_argument("--meshes", help="folder of meshes to sample training clouds from (split by shape)")
    p.add_argument("--no-analytic", action="store_true", help="do not add the built-in analytic shapes")
    p.add_argument("--data", help="PCPNet-layout folder to train on instead of meshes")
    p.add_argument("--list", action="append", dest="lists", help="list file of --data shapes (repeatable)")
    p.add_argument("--resume", nargs="?", const=True, default=False, metavar="CKPT",
                   help="continue exactly from a resumable checkpoint (default OUT/last.pt); the config's "
                        "variants may change, the optimisation recipe may not")
    p.add_argument("--init-weights", metavar="PATH",
                   help="start from this model's weights (same model config), e.g. sne/weights/default.pt")
    p.add_argument("--max-steps", type=int, help="stop cleanly after this many optimizer steps in total")
    p.add_argument("--device", default="cpu", help="cpu or cuda (default cpu)")
    p.add_argument("--threads", type=int, help="torch threads (default: torch's choice)")
    p.add_argument("--epochs", type=int, help="override [train] epochs")
    p.add_argument("--patches-per-epoch", type=int, help="override [train] patches_per_epoch")
    p.add_argument("--time-limit", type=float, help="stop cleanly after this many minutes")
    p.add_argument("--seed", type=int, help="override [train] seed")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def main(args) -> int:
    from ..nn.model import ModelConfig
    from ..train import TrainConfig, load_config, train

    mcfg, tcfg = load_config(args.config) if args.config else (ModelConfig(), TrainConfig())
    for attr, key in (("epochs", "epochs"), ("patches_per_epoch", "patches_per_epoch"),
                      ("time_limit", "time_limit_minutes"), ("seed", "seed")):
        if getattr(args, attr) is not None:
            setattr(tcfg, key, getattr(args, attr))
    if args.no_analytic:
        tcfg.analytic = False
    result = train(mcfg, tcfg, args.out, meshes=args.meshes, data=args.data, lists=args.lists,
                   resume=args.resume, init_weights=args.init_weights, device=args.device, threads=args.threads,
                   quiet=args.quiet, config_path=args.config, max_steps=args.max_steps)
    print(json.dumps({"best_val_rmse": result["best_val"], "epochs": len(result["log"]), "epoch": result["epoch"],
                      "epoch_step": result["epoch_step"], "train_seconds_total": result["train_seconds_total"],
                      "patches_seen_total": result["patches_seen_total"]}))
    return 0
