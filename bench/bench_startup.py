"""Start-up time of the command line: `sne --help` and `sne estimate` (PCA, and the model with and without torch) on a small file.

Runs each command `--runs` times in a fresh interpreter (the checkout's `sne/`, as
`python -m sne` from the repository root) and prints the median and range of the wall
times. It also checks what it times: `--help` must exit 0 and print the usage, and each
estimate run must write one unit normal per input point. The model runs twice: as shipped
(the C++ engine, no torch import: `sne.inference`) and with `SNE_MODEL_ENGINE=0` (torch,
op by op: the path before the engine).

    python bench/bench_startup.py --runs 9
"""
from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _time(cmd: list[str], runs: int, env: dict | None = None) -> list[float]:
    out = []
    for _ in range(runs):
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, check=False,
                              env=None if env is None else {**os.environ, **env})
        out.append(time.perf_counter() - t0)
        if proc.returncode != 0:
            raise SystemExit(f"{' '.join(cmd)} failed ({proc.returncode}): {proc.stderr.strip()}")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=9)
    ap.add_argument("--points", type=int, default=2000, help="points in the small test cloud")
    args = ap.parse_args()
    py = sys.executable
    with tempfile.TemporaryDirectory() as tmp:
        rng = np.random.default_rng(0)
        xy = rng.uniform(-1, 1, size=(args.points, 2))
        pts = np.column_stack([xy, 0.1 * np.sin(3 * xy[:, 0])])
        inp, out = Path(tmp) / "small.xyz", Path(tmp) / "small.normals"
        np.savetxt(inp, pts, fmt="%.6f")
        cases = {
            "python -m sne --help": [py, "-m", "sne", "--help"],
            f"python -m sne estimate small.xyz ({args.points} pts) -o small.normals --method pca -q":
                [py, "-m", "sne", "estimate", str(inp), "-o", str(out), "--method", "pca", "-q"],
            "python -c 'import sne'": [py, "-c", "import sne"],
            f"python -m sne estimate small.xyz ({args.points} pts) -o small.normals -q (model, engine)":
                [py, "-m", "sne", "estimate", str(inp), "-o", str(out), "-q"],
            f"SNE_MODEL_ENGINE=0 python -m sne estimate small.xyz ({args.points} pts) -o small.normals -q (model, torch)":
                [py, "-m", "sne", "estimate", str(inp), "-o", str(out), "-q"],
        }
        help_text = subprocess.run(cases["python -m sne --help"], cwd=ROOT, capture_output=True, text=True, check=False).stdout
        assert "usage: sne" in help_text, help_text
        for name, cmd in cases.items():
            times = _time(cmd, args.runs, {"SNE_MODEL_ENGINE": "0"} if name.startswith("SNE_MODEL_ENGINE=0") else None)
            if "estimate" in name:
                normals = np.loadtxt(out)
                assert normals.shape == (args.points, 3), normals.shape
                assert np.allclose(np.linalg.norm(normals, axis=1), 1, atol=1e-4)
            print(f"{name}: median {statistics.median(times):.3f} s "
                  f"(min {min(times):.3f}, max {max(times):.3f}, {args.runs} runs)")


if __name__ == "__main__":
    main()
