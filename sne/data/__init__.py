"""Data generation for training and benchmarks.

`shapes` (analytic shapes with exact normals), `sampling` (meshes, the PCPNet variants,
the train/val/test split by shape), `scanner` (virtual range scans with occlusion and
sensor noise) and `benchmark` (PCPNet-layout benchmark folders).
"""
