"""Profile one training step of the shipped architecture (P=256, dim 64, 4 layers, B=32).

Times, on one 100k-point analytic cloud: the data pipeline (patch extraction + graph for one
batch, C++ workers 1 and 2), the model step (forward, backward, Adam) at torch threads 1 and 2,
a torch.profiler split of the step (attention vs edge op vs the rest), and the whole pipeline
as `sne train` runs it (background producer + step). Checks that the producer's batches are
finite and the loss decreases over the measured steps is not asserted (too few steps).

    python bench/bench_train_step.py [--steps 12] [--threads 1 2]
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from sne.data import sampling
from sne.knn import KDTree
from sne.nn.model import ModelConfig, SNETransformer, sin_loss
from sne.train import BatchProducer, TrainConfig, TrainingCloud, make_batch


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    args = ap.parse_args()
    mcfg = ModelConfig(patch_size=256, k_graph=16, dim=64, layers=4, heads=4, ffn_ratio=2.0)
    pts, nrm = sampling.make_variant("torus", "med_noise", 100_000, 0)
    cloud = TrainingCloud("torus", "med_noise", pts, nrm, KDTree(pts))
    rng = np.random.default_rng(0)
    B = 32
    res = {}
    for workers in (1, 2):
        make_batch(cloud, rng.integers(0, len(pts), B), mcfg, 0.0, workers, rng)
        t = time.perf_counter()
        for _ in range(args.steps):
            local, _g, target, _w = make_batch(cloud, rng.integers(0, len(pts), B), mcfg, 0.0, workers, rng)
        dt = (time.perf_counter() - t) / args.steps
        assert np.isfinite(local).all() and np.isfinite(target).all()
        res[f"producer_workers{workers}"] = B / dt
        print(f"producer, workers={workers}: {dt * 1e3:.1f} ms/batch = {B / dt:.0f} patches/s", flush=True)
    batches = [make_batch(cloud, rng.integers(0, len(pts), B), mcfg, 0.0, 2, rng) for _ in range(4)]
    for th in args.threads:
        torch.set_num_threads(th)
        torch.manual_seed(0)
        model = SNETransformer(mcfg).train()
        opt = torch.optim.Adam(model.parameters(), lr=1e-4)

        def step(b, model=model, opt=opt):
            local, g, target, _w = b
            pred = model(torch.from_numpy(local), torch.from_numpy(g))
            loss = sin_loss(pred, torch.from_numpy(target))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            opt.step()
            return loss.item()

        step(batches[0])
        t = time.perf_counter()
        for i in range(args.steps):
            step(batches[i % 4])
        dt = (time.perf_counter() - t) / args.steps
        res[f"step_threads{th}"] = B / dt
        print(f"model step, torch threads={th}: {dt * 1e3:.0f} ms/step = {B / dt:.0f} patches/s", flush=True)
        if th == max(args.threads):
            from torch.profiler import ProfilerActivity, profile

            with profile(activities=[ProfilerActivity.CPU]) as prof:
                for i in range(3):
                    step(batches[i % 4])
            print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=14), flush=True)
            # whole pipeline, as sne train runs it
            tcfg = TrainConfig(batch_size=B, workers=-1)
            prod = BatchProducer([cloud], mcfg, tcfg, args.steps + 1, epoch=0)
            it = iter(prod)
            step(next(it))
            t = time.perf_counter()
            n = 0
            for b in it:
                step(b)
                n += 1
            dt = (time.perf_counter() - t) / n
            prod.close()
            res[f"pipeline_threads{th}"] = B / dt
            print(f"pipeline (producer thread + step), torch threads={th}: {B / dt:.0f} patches/s", flush=True)
    print(res)


if __name__ == "__main__":
    main()
