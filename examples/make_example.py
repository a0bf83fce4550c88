"""Regenerate examples/steps.xyz: 25,000 points of the analytic `steps` shape
(a three-step staircase extrusion with convex and concave creases, bounding-box
diagonal 1) with 0.2% Gaussian noise, seed 0.

    python examples/make_example.py
    sne estimate examples/steps.xyz -o steps_normals.ply
"""
from pathlib import Path

import numpy as np

from sne.data.shapes import sample_analytic

rng = np.random.default_rng(0)
points, _ = sample_analytic("steps", 25_000, rng)
points = points + 0.002 * rng.standard_normal(points.shape)
np.savetxt(Path(__file__).with_name("steps.xyz"), points, fmt="%.5f")
