"""Synthetic clouds shared by several test modules (not a test module itself)."""
from __future__ import annotations

import numpy as np


def thin_slab(n, rng, half=(0.5, 0.4, 0.005), dtype=np.float32):
    """Area-uniform sample of a closed 1 x 0.8 x 0.01 plate with outward normals: at n = 20k
    its two large faces are ~1.1 sample spacings apart, inside each other's k-neighbourhoods.
    Returns points and normals `(n, 3)` of `dtype`."""
    rng = np.random.default_rng(rng)
    ext = np.asarray(half)
    faces = [(axis, sign) for axis in range(3) for sign in (-1.0, 1.0)]
    areas = np.array([4 * np.prod(np.delete(ext, axis)) for axis, _ in faces])
    counts = rng.multinomial(n, areas / areas.sum())
    pts, nrm = [], []
    for (axis, sign), m in zip(faces, counts):
        q = rng.uniform(-ext, ext, (m, 3))
        q[:, axis] = sign * ext[axis]
        nr = np.zeros((m, 3))
        nr[:, axis] = sign
        pts.append(q)
        nrm.append(nr)
    return np.vstack(pts).astype(dtype), np.vstack(nrm).astype(dtype)


def noisy_slab(n=10000, half=0.006, noise=0.003, seed=7):
    """`thin_slab` with Gaussian noise of `noise` per axis, 2 * `half` thick: at the defaults
    its two faces are ~1 sample spacing and 4 noise deviations apart, too blurred for the
    ordinary wall test (6 deviations over 16-24 neighbours). float32 points and normals."""
    rng = np.random.default_rng(seed)
    p, truth = thin_slab(n, rng=seed, half=(0.5, 0.4, half), dtype=np.float64)
    return (p + rng.normal(0, noise, p.shape)).astype(np.float32), truth.astype(np.float32)
