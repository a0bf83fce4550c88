"""Issue 10 trial (not kept): does blending the model's normal with a wide PCA normal help
where the noise is high? Collects, on the validation clouds exactly as `sne train` builds
them, per query point: the shipped model's whole-cloud cover normal, PCA at k = 64 / 128 /
256 / 500, the surface variation at k = 64 and 256 (noise indicator), truth, category.

    python bench/blend_pca_trial.py [val]      # -> data/blend_val.npz (~8 min on 2 cores)

bench/RESULTS.md ("Issue 10: blending with wide PCA") has the analysis: a blend
`eig(n_m n_m^T + alpha n_p n_p^T)` with alpha per surface-variation sextile, fitted on this
same data, moves the validation average by 0.01 deg at most.
"""
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from sne.classical import classical_normals  # noqa: E402
from sne.knn import KDTree  # noqa: E402
from sne.predict import predict_normals  # noqa: E402
from sne.train import build_clouds, discover_shapes, load_config, validation_queries  # noqa: E402

split = sys.argv[1] if len(sys.argv) > 1 else "val"
_, tcfg = load_config(ROOT / "configs" / "campaign.toml")
splits = discover_shapes(str(ROOT.parent / "shared" / "data" / "meshes"), tcfg.analytic, tcfg.split_seed)
variants = list(tcfg.val_variants)
clouds = build_clouds(splits[split], variants, 100000, 12345, 0)
queries = validation_queries(clouds, 1000, seed=7)
out = {k: [] for k in ("model", "pca64", "pca128", "pca256", "pca500", "sv64", "sv256", "truth", "cat", "cloud")}
for ci, (c, q) in enumerate(zip(clouds, queries)):
    t = time.perf_counter()
    m = predict_normals(c.points, threads=2)[q]
    out["model"].append(m)
    for k in (64, 128, 256, 500):
        out[f"pca{k}"].append(classical_normals(c.points, "pca", k=k)[q])
    tree = KDTree(c.points)
    for k in (64, 256):
        _, idx = tree.query(c.points[q], k=k)
        nb = c.points[np.asarray(idx)].astype(np.float64)
        nb -= nb.mean(axis=1, keepdims=True)
        cov = np.einsum("qki,qkj->qij", nb, nb)
        ev = np.linalg.eigvalsh(cov)
        out[f"sv{k}"].append(ev[:, 0] / ev.sum(axis=1))
    out["truth"].append(c.normals[q])
    out["cat"].append(np.array([c.variant] * len(q)))
    out["cloud"].append(np.full(len(q), ci))
    print(ci, c.name, c.variant, "%.1f s" % (time.perf_counter() - t), flush=True)
np.savez(ROOT / "data" / f"blend_{split}.npz", **{k: np.concatenate(v) for k, v in out.items()})
