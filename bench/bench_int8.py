"""Int8 linears, the trial of issue 12 (not kept): whole-cloud predict with the shipped model
in fp32 against torch's dynamic int8 quantisation of the Transformer and head linears
(the edge-op linear feeds the fused C++ path as a weight matrix and stays fp32).

    python bench/bench_int8.py      # 2 threads; pause background jobs first

Timings alternate fp32 / int8 twice per cloud (best of 2); accuracy is the RMSE against
the exact normals of the analytic shape.
"""
from __future__ import annotations

import copy
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sne.data.shapes import sample_analytic  # noqa: E402
from sne.predict import _check_device, _resolve_model, predict_normals  # noqa: E402


def main() -> None:
    model = _resolve_model(None, None, _check_device("cpu")).eval()
    names = {n for n, m in model.named_modules() if isinstance(m, torch.nn.Linear) and not n.startswith("convs")}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # torch 2.13 deprecates the quantised tensor API
        q = torch.ao.quantization.quantize_dynamic(copy.deepcopy(model), names, dtype=torch.qint8)
    rng = np.random.default_rng(0)
    for shape, noise in (("torus", 0.003), ("box", 0.003), ("sine_sheet", 0.006)):
        p, n = sample_analytic(shape, 100_000, rng)
        p = p + rng.normal(0, noise, p.shape)
        best, rmse = {}, {}
        for name, m in (("fp32", model), ("int8", q), ("fp32", model), ("int8", q)):
            t = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                est = predict_normals(p, model=m, threads=2)
            best[name] = min(best.get(name, np.inf), time.perf_counter() - t)
            ang = np.degrees(np.arccos(np.clip(np.abs((est * n).sum(1)), 0, 1)))
            rmse[name] = float(np.sqrt(np.mean(ang**2)))
        print(f"{shape:10s} fp32 {best['fp32']:.2f} s RMSE {rmse['fp32']:.3f} | int8 {best['int8']:.2f} s "
              f"RMSE {rmse['int8']:.3f} | speed-up x{best['fp32'] / best['int8']:.3f}", flush=True)


if __name__ == "__main__":
    main()
