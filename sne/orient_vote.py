"""Sign votes of a coarse, oriented sample for the points of a denser cloud.

Stage: inside orientation (`sne.orient.orient_normals` on noisy clouds, `sne.orient_tiles` for
every tile). In: the dense points `(M, 3)` with their oriented normals `(M, 3)`, and a sample's
points `(S, 3)` with its oriented normals `(S, 3)`. Out: each point's vote for its current sign
`(M,)` and the votes' total weight `(M,)`.

A point's vote is ``sum_j w_j (n_i . m_j)`` over its `VOTE_K` nearest sample points j (oriented
normals m_j), where ``w_j`` falls from 1 to 0 as the chord p_i - p_j leaves j's tangent plane
(sine 0 -> `SIDE_LIMIT`): across a thin wall, the other face's sample points, whose normals are
opposite, weigh little or nothing. A vote against a point by at least `POINT_AGAINST` of its
weight is all but unanimous.
"""
from __future__ import annotations

import numpy as np

__all__ = ["POINT_AGAINST", "SIDE_LIMIT", "VOTE_K", "sample_votes"]

VOTE_K = 4  # nearest sample points voting for a point's sign
SIDE_LIMIT = 0.5  # sine of a chord out of a sample point's tangent plane at which its vote falls to 0
# A single point is turned where its own vote is against it by this share of its weight (the
# tiles' last step and orient_normals' coarse vote): at high noise a forest is wrong in pieces
# too small or split to be segments, which the sample, less noisy for its spacing, gets right
# (300k points, 30k sample: decimated-max high noise 66.51 -> 77.34 %, whole-cloud run 77.60;
# torus high 76.27 -> 80.53; box.STL low 92.97 -> 95.90); it costs 1-2 points at med noise on
# tiles (ballA 94.79 -> 93.37), less than at 0.5.
POINT_AGAINST = 0.9
_QUERY_CHUNK = 1 << 18  # points per query (bounds the (chunk, VOTE_K, 3) buffers)


def sample_votes(xyz: np.ndarray, oriented: np.ndarray, s_xyz: np.ndarray, s_nrm: np.ndarray,
                 workers: int) -> tuple[np.ndarray, np.ndarray]:
    """Each point's vote for its current sign `(M,)` float64 (see the module doc), and the
    votes' total weight ``sum_j w_j |n_i . m_j|`` `(M,)` (a unanimous vote: +-weight), for
    points `xyz` `(M, 3)` with oriented normals `(M, 3)` and a sample `s_xyz` `(S, 3)` with
    oriented normals `s_nrm` `(S, 3)`, S >= 1."""
    from .knn import KDTree

    tree = KDTree(s_xyz)
    kk = min(VOTE_K, len(s_xyz))
    out, total = np.zeros(len(xyz)), np.zeros(len(xyz))
    for a in range(0, len(xyz), _QUERY_CHUNK):
        p, n = xyz[a:a + _QUERY_CHUNK].astype(np.float64), oriented[a:a + _QUERY_CHUNK].astype(np.float64)
        d, j = tree.query(p, k=kk, workers=workers)
        m = s_nrm[j].astype(np.float64)  # (c, K, 3)
        chord = p[:, None, :] - s_xyz[j].astype(np.float64)
        sine = np.abs(np.einsum("ckd,ckd->ck", chord, m)) / np.maximum(d, 1e-30)
        w = np.clip(1.0 - sine / SIDE_LIMIT, 0.0, 1.0)
        c = np.einsum("cd,ckd->ck", n, m)
        out[a:a + _QUERY_CHUNK] = np.einsum("ck,ck->c", w, c)
        total[a:a + _QUERY_CHUNK] = np.einsum("ck,ck->c", w, np.abs(c))
    return out, total
