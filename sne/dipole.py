"""Dipole refinement: segment signs chosen by a global dipole-field energy (a stage of
`sne.orient_normals`, method "auto", after the mst tree and the outward check).

In: points `(M, 3)` float32 (the internal frame), their consistently oriented unit normals
`(M, 3)`, the mst tree's parent `(M,)` int64 (-1 at seeds) and edge confidence `(M,)`
(``|n_i . n_parent|``), component labels `(M,)` int64, and the components whose signs are
settled already (walled ones). Out: a sign per point `(M,)` (+1 keep, -1 flip) and an info dict.

Why: the tree decides each sign from one edge. Where the normals turn fast or are noisy
(thin limbs, noisy CAD parts), a run of weak edges can flip a whole region, and local
evidence (summed edge agreement, chords) is as ambiguous there as the tree edge was
(bench/RESULTS.md, Orientation). A global view helps: an outward-consistent closed surface,
seen as dipoles of moment ``a_i n_i`` (a_i an area), has a winding-number field that is 1
inside and 0 outside, so each normal points against the field of all the others.

How:
1. Segments: the tree is cut where the confidence is below `TAU` (0.95), and where an edge's
   chord leaves the tangent plane of either end by more than ~30 deg (`CHORD`: creases and
   thin-wall crossings, where parallel normals say nothing about the signs); each subtree
   keeps one sign. A settled component is one segment.
2. Dipoles: every point up to `MAX_DIPOLES` (10k); beyond, a random sample of that many,
   each carrying the area-weighted sum of the oriented normals of the cloud points nearest
   to it (a denoised normal), segmented over its own k-NN graph (the components of the
   edges whose normals agree by ``n_i . n_j >= TAU``; no chord cut, which split a sample of a
   noisy 100k cloud too finely). Area ``a_i``: the squared distance to the k-th neighbour
   (the tree's, or the sample's 10th); smoothing h: the median of that distance.
3. ``E(s) = s^T M s``, ``M[S, T] = sum_{i in S, j in T} K_ij`` (`sne._core.dipole_segment_matrix`,
   O(D^2) pairs, threaded; K is ``m_i . grad w_j(x_i)`` with only the denominator smoothed:
   smoothing the numerator as well makes both sides of a plate thinner than h prefer parallel
   normals, and cost octagonal_pocket's low-noise cloud 83.5 -> 75.8 %).
4. Signs of the coupled segments (more than `_SMALL` points, or frozen): single flips (largest
   gain first) from the tree's signs, and from the signs of the three lowest eigenvectors of
   ``D^-1/2 M D^-1/2`` (D: the row sums of |M|; Lanczos), each polished by single flips; the
   lowest energy wins. Each component's largest segment and every settled component keep their
   signs (the outward check is recounted afterwards). Single flips alone barely help: a wrongly
   signed region falls into many small segments that are all wrong together, and only the
   spectral starts move them at once.
5. The small segments (~80-90 % of a noisy cloud's) then take the sign the coupled ones' field
   asks for; they never pull each other.
6. With a sample, a segment of the cloud's own tree (cut at `TAU` only) takes the majority of
   its points' nearest dipoles' flips.

Measured in bench/RESULTS.md (Orientation, "Dipole refinement").
"""
from __future__ import annotations

import numpy as np

__all__ = ["CHORD", "MAX_DIPOLES", "TAU", "refine_signs"]

#: Tree edges below this confidence separate segments.
TAU = 0.95
#: So do edges whose chord leaves the tangent plane of either end by more than ~30 deg
#: (|cos| to the normal above this): creases and crossings of thin walls, where the sign
#: relation across the edge is a guess even when the two normals are parallel.
CHORD = 0.5
#: Dipoles in the energy (all points up to this many, else a random subsample).
MAX_DIPOLES = 10_000
#: At most this many coupled segments (larger than _SMALL points): the (B, B) eigenvectors
#: and flips cost O(B^2) per step. Beyond, fewer dipoles are drawn (at least _MIN_DIPOLES),
#: and if that does not help either, the step is skipped.
MAX_SEGMENTS = 1_500
#: At most this many segments in all (the (S, B) matrix, and S rows for the kernel).
MAX_MATRIX_SEGMENTS = 6_000
_MIN_DIPOLES = 1_000
#: Segments of at most this many points (not frozen) take their signs from the field of the
#: others, after those are solved: ~90 % of the segments of a noisy cloud, so the (B, B)
#: problem is small.
_SMALL = 2
# A sample's own graph cuts more edges per point than the full cloud's tree (its neighbours
# are farther apart), so the count shrinks by more than the segment excess.
_SHRINK = 0.8
_AREA_K = 10
_GRAPH_K = 10
_SPECTRAL_STARTS = 3
_DENSE_EIGH = 64
_LANCZOS_STEPS = 40


def chord_ratio(pts: np.ndarray, normals: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """`(E,)` ``max(|n_a . d|, |n_b . d|) / |d|`` of the edges (a, b), d their chord: how far it
    leaves the two ends' tangent planes, as |cos| to the normal (0 for coincident ends)."""
    # np.take, not fancy indexing: 3-4x faster on random rows of large clouds
    d = np.take(pts, b, axis=0).astype(np.float64) - np.take(pts, a, axis=0)
    length = np.linalg.norm(d, axis=1)
    off = np.maximum(np.abs(np.einsum("ij,ij->i", np.take(normals, a, axis=0), d)),
                     np.abs(np.einsum("ij,ij->i", np.take(normals, b, axis=0), d)))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(length > 0, off / length, 0.0)


def _chord_ok(pts: np.ndarray, normals: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """`(E,)` bool: the chord of each edge (a, b) lies within `CHORD` of both ends' tangent planes."""
    return chord_ratio(pts, normals, a, b) <= CHORD


def tree_segments(core, parent: np.ndarray, confidence: np.ndarray, pts: np.ndarray | None = None,
                  normals: np.ndarray | None = None, tau: float = TAU) -> np.ndarray:
    """Segment `(M,)` int64 of each point: the subtrees left when the tree edges of
    confidence below `tau` are cut, and with `pts` and `normals` also those whose chord
    leaves an end's tangent plane (`CHORD`)."""
    m = len(parent)
    child = np.flatnonzero((parent >= 0) & (confidence >= tau))
    if pts is not None:
        child = child[_chord_ok(pts, normals, child, parent[child])]
    edges = np.stack([child, parent[child]], axis=1).astype(np.int64)
    return core.segment_labels(m, edges)


def _graph_segments(core, pts: np.ndarray, normals: np.ndarray, tau: float, workers: int) -> np.ndarray:
    """Segments `(D,)` of a subsample: components of its k-NN graph's agreeing edges."""
    edges, _ = core.orient_graph(pts, normals, min(_GRAPH_K, len(pts) - 1), 0.0, workers)
    a, b = edges[:, 0], edges[:, 1]
    # No chord cut here: on a sample of a larger cloud it split the noisy clouds into too
    # many segments (100k points: 4 of 14 clouds worse than without the step, bench/RESULTS.md)
    agree = np.einsum("ij,ij->i", normals[a], normals[b]) >= tau
    return core.segment_labels(len(pts), np.ascontiguousarray(edges[agree]))


def _lowest_eigenvectors(A: np.ndarray, count: int) -> np.ndarray:
    """`(S, count)` approximate eigenvectors of the symmetric `A` for its lowest eigenvalues:
    dense eigh for small S, else Lanczos with full reorthogonalisation (the signs are
    polished afterwards, so a few digits suffice)."""
    S = len(A)
    if S <= _DENSE_EIGH:
        return np.linalg.eigh(A)[1][:, :count]
    steps = min(S, _LANCZOS_STEPS)
    Q = np.zeros((steps, S), dtype=A.dtype)
    alpha = np.zeros(steps)
    beta = np.zeros(steps)
    q = np.random.default_rng(0).standard_normal(S).astype(A.dtype)
    q /= np.linalg.norm(q)
    used = steps
    for t in range(steps):
        Q[t] = q
        w = A @ q
        alpha[t] = q @ w
        w -= Q[: t + 1].T @ (Q[: t + 1] @ w)  # full reorthogonalisation, twice for safety
        w -= Q[: t + 1].T @ (Q[: t + 1] @ w)
        b = np.linalg.norm(w)
        if t + 1 < steps:
            if b < 100 * np.finfo(A.dtype).eps:  # an invariant subspace: its Ritz vectors are exact
                used = t + 1
                break
            beta[t] = b
            q = w / b
    T = np.diag(alpha[:used]) + np.diag(beta[: used - 1], 1) + np.diag(beta[: used - 1], -1)
    _, U = np.linalg.eigh(T)
    return Q[:used].T @ U[:, :count]


def _minimise(core, M: np.ndarray, frozen: np.ndarray, comp_of_seg: np.ndarray) -> tuple[np.ndarray, float]:
    """Segment signs `(S,)` lowering ``s^T M s`` and that energy (see the module doc); frozen
    segments stay +1."""
    S = len(M)
    ones = np.ones(S)
    best, best_e = core.dipole_polish(M, ones, M @ ones, frozen)
    if S > 2:
        # float32 for the eigenvectors: the Lanczos steps are bound by reading A, and only
        # the signs of the result are used (then polished against the float64 M)
        A = M.astype(np.float32)
        d = np.sqrt(np.abs(A).sum(axis=1, dtype=np.float64))
        inv = np.divide(1.0, d, out=np.zeros_like(d), where=d > 1e-30).astype(np.float32)  # a row of zeros stays 0
        A *= inv[:, None]
        A *= inv[None, :]
        V = _lowest_eigenvectors(A, min(_SPECTRAL_STARTS, S))
        del A
        first_frozen = np.full(int(comp_of_seg.max()) + 1, -1)
        fz = np.flatnonzero(frozen)
        first_frozen[comp_of_seg[fz[::-1]]] = fz[::-1]  # any frozen segment of each component
        anchor = first_frozen[comp_of_seg]
        for col in range(V.shape[1]):
            v = np.where(V[:, col] * inv < 0, -1.0, 1.0)
            v *= np.where(anchor >= 0, v[np.maximum(anchor, 0)], 1.0)  # frozen segments at +1
            v[frozen] = 1.0
            v, e = core.dipole_polish(M, v, M @ v, frozen)
            if e < best_e:
                best, best_e = v, e
    return best, float(best_e)


def refine_signs(core, pts: np.ndarray, normals: np.ndarray, parent: np.ndarray, confidence: np.ndarray,
                 labels: np.ndarray, settled, workers: int, knn_sq=None) -> tuple[np.ndarray, dict]:
    """Signs `(M,)` float64 (+1/-1) for the oriented `normals` `(M, 3)` and an info dict
    (see the module doc; `settled`: component indices that keep their signs; `knn_sq`:
    `(M,)` squared distances to the k-th neighbour, the tree's, reused as the areas when
    every point is a dipole)."""
    m = len(pts)
    sign = np.ones(m)
    info = {"dipole_segments": 0, "dipole_flipped_points": 0}
    if m < 3:
        return sign, info
    # The chord cut where every point is a dipole; a sampled cloud's segments only carry the
    # flips over, and finer ones did that worse (100k: decimated-max high noise 88.0 -> 86.6 %).
    seg_full = tree_segments(core, parent, confidence, *((pts, normals) if m <= MAX_DIPOLES else ()))
    settled = np.asarray(settled if settled is not None else [], dtype=np.int64)
    in_settled = np.isin(labels, settled) if len(settled) else np.zeros(m, dtype=bool)
    # Every point up to MAX_DIPOLES, else a sample; fewer where that leaves more than
    # MAX_SEGMENTS coupled (or MAX_MATRIX_SEGMENTS in all) segments, so that the O(B^2) and
    # O(S B) work stays within a few times the tree's cost.
    count = min(m, MAX_DIPOLES)
    for _ in range(4):
        if count == m:
            idx = None
            P, N, seg, lab = pts, normals, seg_full, labels
        else:
            idx = np.sort(np.random.default_rng(0).choice(m, count, replace=False))
            P = np.ascontiguousarray(pts[idx])
            # Each dipole carries the cloud points nearest to it: their oriented normals summed,
            # weighted by area (a denoised normal; the sample's own normals made the step a wash
            # at 100k points, 9 better / 16 worse, bench/RESULTS.md).
            _, near = core.KDTree(P, 16).query(pts, 1, workers)
            near = near.ravel()
            weight = np.ones(m) if knn_sq is None else np.asarray(knn_sq, dtype=np.float64)
            total = np.stack([np.bincount(near, weights=weight * normals[:, c], minlength=count) for c in range(3)],
                             axis=1)
            length = np.linalg.norm(total, axis=1, keepdims=True)
            N = np.where(length > 0, total / np.where(length > 0, length, 1.0), normals[idx])
            N = np.ascontiguousarray(N, dtype=np.float32)
            seg = _graph_segments(core, P, N, TAU, workers)
            lab = labels[idx]
        sub_settled = in_settled if idx is None else in_settled[idx]
        if sub_settled.any():  # each settled component is one segment
            seg = np.where(sub_settled, int(seg.max()) + 1 + lab, seg)
        _, seg, sizes = np.unique(seg, return_inverse=True, return_counts=True)
        nseg = len(sizes)
        excess = max(np.count_nonzero(sizes > _SMALL) / MAX_SEGMENTS, nseg / MAX_MATRIX_SEGMENTS)
        if excess <= 1.0 or count <= _MIN_DIPOLES:
            break
        count = max(_MIN_DIPOLES, int(count * _SHRINK / excess))
    info.update(dipole_segments=nseg, dipole_points=len(P))
    if nseg < 2 or excess > 1.0:
        info["dipole_skipped"] = "one segment" if nseg < 2 else f"{nseg} segments: too many"
        return sign, info
    comp_of_seg = np.zeros(nseg, dtype=np.int64)
    comp_of_seg[seg] = lab
    frozen = np.zeros(nseg, dtype=bool)
    frozen[np.unique(seg[sub_settled])] = True
    # each component's largest segment keeps its sign (lexsort: by component, then size)
    by = np.lexsort((-sizes, comp_of_seg))
    first = np.ones(nseg, dtype=bool)
    first[1:] = comp_of_seg[by[1:]] != comp_of_seg[by[:-1]]
    frozen[by[first]] = True
    small = (sizes <= _SMALL) & ~frozen
    # Renumbered: the small segments first, then the others by ascending size (the matrix
    # kernel pairs each with the later ones, so a dominant segment's pairs are spread
    # over the many smaller segments' tasks).
    perm = np.lexsort((sizes, ~small))
    rank = np.empty(nseg, dtype=np.int64)
    rank[perm] = np.arange(nseg)
    seg, sizes, frozen, comp_of_seg, small = rank[seg], sizes[perm], frozen[perm], comp_of_seg[perm], small[perm]
    F = int(np.count_nonzero(small))
    D = len(P)
    if idx is None and knn_sq is not None:
        area = np.asarray(knn_sq, dtype=np.float64)
    else:
        sq, _ = core.knn_self(P, min(_AREA_K + 1, D), workers)
        area = sq[:, -1].astype(np.float64)
    h = float(np.sqrt(np.median(area)))
    if not h > 0:
        info["dipole_skipped"] = "coincident points"
        return sign, info
    # In units of h the kernel is scale-free and float32 cannot overflow.
    order = np.argsort(seg, kind="stable")
    starts = np.searchsorted(seg[order], np.arange(nseg + 1)).astype(np.int64)
    moments = (N * (area / (h * h))[:, None]).astype(np.float32)
    M = core.dipole_segment_matrix(np.ascontiguousarray(P[order] / np.float32(h)), np.ascontiguousarray(moments[order]),
                                   starts, F, 1.0, workers)
    # The coupled segments' signs minimise the energy among themselves; each small one
    # then takes the sign its field asks for (against their normals' field, like a
    # single flip, but without the mutual pull of a wrong cluster of small segments).
    s = np.ones(nseg)
    s[F:], energy = _minimise(core, np.ascontiguousarray(M[F:]), frozen[F:], comp_of_seg[F:])
    if F:
        s[:F] = np.where(M[:F] @ s[F:] > 0, -1.0, 1.0)
    info.update(dipole_energy=(float(M[F:].sum()), energy), dipole_flipped_segments=int(np.sum(s < 0)),
                dipole_small_segments=F)
    flip = s[seg]
    if idx is None:
        sign = flip
    else:  # each cloud segment takes the majority of its points' nearest dipoles' flips
        vote = np.bincount(seg_full, weights=flip[near], minlength=int(seg_full.max()) + 1)
        sign = np.where(vote[seg_full] < 0, -1.0, 1.0)
    sign[in_settled] = 1.0
    info["dipole_flipped_points"] = int(np.count_nonzero(sign < 0))
    return sign, info
