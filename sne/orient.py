"""`sne.orient_normals`: consistent (and, for closed shapes, outward) normal orientation.

Stage: after normal estimation. In: a cloud `(N, 3)` and unoriented normals `(N, 3)`
(NumPy, torch, or an `open3d.geometry.PointCloud` holding both). Out: the same normals
with their signs chosen, `(N, 3)` float32, and on request a per-point confidence `(N,)`.

Methods
    mst (Hoppe et al. 1992)
        The symmetrised k-NN graph with edge cost ``1 - |n_i . n_j|`` (plus a distance
        weight x the edge length over the mean edge length), its minimum
        spanning forest (Kruskal: radix-sorted costs and union-find, O(E) after the
        kd-tree; no dense structure, so large flat faces cost what a sphere does), then
        signs propagated breadth-first over each tree. Every connected component of the
        graph is oriented on its own, from a seed whose sign is known: of the
        component's six axis-extreme points, the one whose normal is most aligned with
        its axis is made to point away from the component along that axis; then the
        component's overall sign is set by a vote of its 2 % most extreme points along
        each axis direction (so a few outliers at the extremes cannot flip it).
        Confidence: ``|n_i . n_parent|`` over the tree edge that set the sign (the
        seed's: ``|n . axis|``); low values mark the points a wrong flip is likeliest at.
        With several distance weights (`distance_weight`, default 0 and 0.1), one forest
        per weight over the same graph, and each component keeps the orientation that
        contradicts the fewest of its graph edges: the least sum of ``|n_i . n_j|`` over
        the edges whose oriented normals point apart. Normal agreement alone wins on noisy
        shapes, where short edges would cut across thin parts; short edges win where the
        normals turn slowly across a gap, as where a scan's views meet at grazing angles or
        over a thin part's rim (100k points: a chair scan 82.0 -> 96.2 %, box.STL scan 96.2
        -> 97.8 %; bench/RESULTS.md, Orientation). Info `distance_weight`: per component,
        the weight it kept.
    viewpoint
        Each normal is flipped towards the sensor: a position `(3,)`, or one per point
        `(N, 3)` for merged scans. Confidence: ``|cos|`` of the angle between the normal
        and the direction to the sensor (grazing views are the uncertain ones).
    auto (default)
        The viewpoint when one is given; otherwise mst, then a global outward check per
        component for closed shapes: the points are voxelised (cell ~ the sampling
        scale, occupancy dilated once to close sampling gaps), the empty space reachable
        from outside is flood-filled, and every point marches along +n and -n to the
        first empty voxel. A component whose normals mostly find enclosed space on
        their + side is flipped. Open or leaky surfaces abstain (exterior on both
        sides); components that abstain are retried on grids twice as coarse (sparse
        regions leak at the fine scale), down to ~12 voxels across, and otherwise
        keep the mst seed's sign. Nested shells (a cavity inside a solid)
        are each made to point away from their own enclosed space. The grid spans the
        points that are not isolated (k-th neighbour within 10 median radii; the info's
        `inlier_box`, internal units) widened by a quarter of its extent: stray returns
        far off the surface take no part, so they cannot coarsen the grid.
        Between the two, the dipole refinement (`dipole=True`, the default; `sne.dipole`):
        the tree is cut at its weak edges (``|n_i . n_parent| < 0.95``) and where an edge's
        chord leaves the tangent planes (creases, thin-wall crossings), and the signs of
        the pieces are chosen to minimise a global dipole-field energy (each normal should
        point against the winding-number field of all the others), each component's
        largest piece and the walled components keeping theirs. This repairs regions the
        tree flipped as a whole where the normals are noisy or turn fast (thin limbs, noisy
        CAD parts): horse_quad med noise 95.2 -> 99.1 %, a CAD pocket 83.5 -> 97.6 %
        (bench/RESULTS.md, Orientation).
        The outward decision is then recounted with the new signs.
        Last, components the grid left undecided because their parts voted against each
        other (at least 20 % of the points each way: two closed objects a spacing apart,
        joined in one graph component, where the tree turned the second one inward; not
        walled components, whose hollow parts vote that way by design) are
        cut into the tree's pieces, and each piece of 20 points or more whose own points
        vote inward decisively is turned (info `n_split_flips`). The dipole energy cannot
        do it: a closed object's sign does not change its own energy.
        Then each component the grid still left undecided and no wall rule oriented, if it
        is closed by its vector area (|sum a_i n_i| at most 0.1 of sum a_i, areas a_i from
        the k-th neighbour distances), takes the sign that makes its enclosed volume
        positive: sum a_i n_i . (p_i - c) about its centroid c, by the divergence theorem,
        where that sum is at least 0.1 of sum |a_i n_i . (p_i - c)| (a thin plate at 1.2 %
        noise, which the grid leaks through: 12.2 -> 87.8 % outward). Info `volume_share`
        (per component, NaN where not judged), `volume_flipped_components`.
        Last, on a cloud of more than 2 x `COARSE_SAMPLE` points whose normals are noisy at
        its own scale (the median chord of its graph's edges, orient_mst's info
        `median_chord`, at least 0.5 of the way out of the tangent planes: PCA k=30 normals
        of 100k points at 0.6 % noise and more), a random sample of `COARSE_SAMPLE` points
        with its own PCA k=30 normals (wider neighbourhoods, less noisy for the sample's
        spacing) is oriented whole, and each point its nearest sample points vote against
        by nearly all their weight (`sne.orient_vote`, the votes taken relative to the
        component's own sign) is turned; not in walled components, nor in pieces of a cloud
        (`clipped_xy`, whose caller votes: `sne.orient_tiles`). 100k points: ballA high noise
        93.2 -> 96.9 %. Info `coarse_vote_flips`.

Thin walls (mst and auto, `thin_walls=True`, the default)
    Where a part is thinner than a k-neighbourhood (sheet metal, a shell, a thin plate),
    both of its sides share neighbours with parallel normals, ``1 - |n_i . n_j|`` is ~0
    across the wall, and the tree joins the sides as if they were one surface: whole
    regions come out flipped (a box of thin plates orients at ~52 %, a coin toss, for
    Hoppe's tree and for Open3D alike; a plate 2-3 sample spacings thick is out of the
    graph's reach but its rim turns too tightly for the tree). A point is a wall point
    when the offsets of its 16 nearest neighbours along its normal (where that finds no
    wall, its 24 nearest) split into two tight, well separated groups (its own side at
    ~0, the other side one-signed; a 2-means split scored by the pooled deviation and
    the separation against the neighbourhood radius, against curvature and noise), the
    far group's normals mostly parallel to its own (a crease's other face is not), and
    enough of its neighbours are wall points too. A wall point knows its outward side
    (away from the other side, i.e. from the material) and which of its edges cross the
    wall. In a component where at least 10 % of the points are wall points, these seed
    the tree with their signs, crossing edges propagate the sign flipped, and edges no
    wall point vouches for are taken last, so such a component comes out pointing away
    from its walls' material. The outward grid check still runs on it, for a thin air gap
    between two objects (stacked boxes) passes the wall test too and the rules turn both
    objects inward; on a closed hollow part the outer and inner sides vote against each
    other and the grid abstains. Other components are oriented exactly as without the
    option. Walls thinner than about 2-3 noise
    deviations are not told apart (measured in bench/RESULTS.md, Orientation).
    Noisy walls: with noise a third of the wall's thickness, the sides' offsets blur
    together over 16-24 neighbours and the test (6 pooled deviations) finds few wall
    points, but over 48 neighbours the residuals of the offsets off a fitted quadric are
    still two groups (`_core.orient_wall_bimodality`, ~1800 probes on the graph's kd-tree).
    A component whose probes' median separation reaches 3.3 deviations (one noisy sheet:
    ~2.8) is oriented again with the wall test at 3.5 and keeps that result if it is walled
    there and its seam rate (below) is under 5 %, 2 % for a component the first seam check
    took for a double surface (round.stl at 10k points, low noise: 53.5 -> 95.8 %; walled
    components found at 6 gain too, box.STL 93.8 -> 95.2 %). Info:
    `wall_bimodality` (per component, NaN where not judged), `noisy_wall_components`.
    A cloud with a wall sample (below) also runs the probes on the sample; where they reach
    the gate, the sample's walls found at 3.5 go to every component they reach on 10 % of
    its points, the cloud's own test staying at 6 (round.stl at 100k points, low noise: 53.4
    -> 93.1 %).
    After the tree, where a walled component's walls are thinner than a 10-neighbourhood
    (the median wall threshold, about half the wall's thickness, under the distance to
    the 10th neighbour), its points that are not wall points but whose neighbourhood
    centroid lies more than 0.15 of that distance off their tangent plane point away from
    the centroid: such a neighbourhood spans the part, so its centroid is inside the
    material. These are the rims and the parts thin in two directions, where the PCA
    normals are too poor for the wall test (box.STL at 10k points: 90.8 -> 94.8 %).
    Info: `n_centroid_components`, `n_centroid_flips`.
    Double surfaces: two scans of one surface registered a spacing or two apart look like
    a thin wall to the test, and the rules would turn one sheet inward; where the sheets
    cross (along a shift or a rotation the gap shrinks to nothing) that sheet changes
    sides, so coplanar neighbours with parallel normals come out opposite. A walled
    component where more than 2 % of those edges (|n_i . n_j| >= 0.9, chord within 0.2 of
    both tangent planes) are such seams is oriented as without the wall rules (thin walls
    measured 0.05-1.6 %, double surfaces 2-12 %). Info: `wall_seam_rate` per walled
    component, `double_surface_components`. Two sheets that never cross (a scan scaled
    about the centre of a ball) stay indistinguishable from a hollow shell and keep the
    wall rules.
    Wall rules that contradict themselves: the outermost points of a shape seen from
    outside all face out (or, under a wrong global sign, all in). A walled component of
    500 points or more whose 2 % most extreme points along one axis direction vote out by
    at least 0.5 (sum v |v| / sum v^2, v = n . direction) and along another in by as much,
    where the orientation without the wall rules does not, is oriented without them: the
    wall points were right, but the tree reached the rest from them across crossings the
    wall test missed (box.STL scanned at 100k points: 55 -> 89 % consistent). Info:
    `inconsistent_wall_components`. Tiles (`clipped_xy`) look along z only.
    A cloud of more than 2 x `WALL_SAMPLE` points is also tested on a random sample of
    `WALL_SAMPLE` points with their own PCA normals: a wall a few of the cloud's spacings
    thick is 1-2 of the sample's, where the test sees it and its other side, and each
    cloud point takes the wall side of its nearest sample point (when their normals are
    parallel and it lies on that point's side), where the cloud's own test found none.

Guide (mst and auto, `guide=`)
    A sharp estimate (the learned model's, which keeps creases crisp) is a poor field to
    propagate signs over: across a crease ``|n_i . n_j|`` is ~0 and the tree edge's sign
    is a coin toss, and thin noisy parts give a patchier field than a wide PCA fit. With
    `guide` (unoriented normals of the same points, e.g. PCA k=30, which turns gradually
    across creases) the tree and the outward check run on the guide; each normal then takes
    the sign that agrees with its oriented guide normal, and where the two differ by more
    than ~37 deg (``|n . g| < 0.8``, the transfer is unsure) a vote of its graph neighbours'
    oriented normals decides (three passes), over the edges whose chord stays near both
    tangent planes (within ~30 deg, `sne.dipole.CHORD`, or twice the cloud's median chord
    angle where noise makes that larger): not across thin walls. Measured in bench/RESULTS.md (Orientation).

The C++ work (`sne._core.orient_mst`, `orient_outward_votes`) runs threaded, with the
GIL released. Points cross the boundary once (`sne._validate.as_cloud`).
"""
from __future__ import annotations

import numpy as np

from ._validate import _real_array, as_cloud, check_int, column_bounds, finite_rows, resolve_workers
from .dipole import CHORD, chord_ratio, refine_signs, tree_segments

__all__ = ["BYTES_PER_POINT", "DEFAULT_DISTANCE_WEIGHTS", "DEFAULT_K", "GUIDE_K", "METHODS", "orient_normals"]

METHODS = ("auto", "mst", "viewpoint")
DEFAULT_K = 10
#: Neighbours of the PCA normals of guide="pca".
GUIDE_K = 30
#: Weights of the edge length (over the mean edge length) added to 1 - |n_i . n_j|: one
#: tree per weight, and each component keeps the orientation that contradicts the fewest
#: of its graph edges (see the module doc).
DEFAULT_DISTANCE_WEIGHTS = (0.0, 0.1)
#: At most this many weights (each is a spanning forest and a propagation).
MAX_DISTANCE_WEIGHTS = 8
#: Peak memory of `orient_normals` (method auto, the default two weights) per point, beyond
#: its inputs: the most measured (ru_maxrss, bench/bench_orient.py --memory) plus 5 %, 495 B
#: on a 1M-point thin plate (walled: the wall rules' edge arrays and the seam check); spheres
#: and boxes of 1M-2M points take 313-381 B. `sne estimate --orient` and `sne reconstruct`
#: check a cloud against their memory budget with it.
BYTES_PER_POINT = 520
# Outward check: voxel = this x the median k-th-neighbour distance (at least 1/160 of
# the cloud's extent, so the grid stays small), doubled while components abstain; a
# component decides only when at least this fraction of its points (and 8) voted, by at
# least this majority. A closed, well-sampled surface votes ~100 % at one level; a
# 10k-point torus scan with outliers had 19 % voting 4:1 the wrong way (pockets closed
# off by outliers on a coarse grid), so a minority turnout is not trusted.
_CELL_FACTOR = 1.5
_MAX_CELLS_PER_AXIS = 160
_MIN_CELLS_PER_AXIS = 12
_MIN_VOTE_FRACTION = 0.3
_MIN_MAJORITY = 2.0
_DILATE = 1
_BOX_MARGIN = 0.25  # the outward grid spans the inlier box widened by this fraction of its extent
_MAX_MARCH_CELLS = 8
# Guide transfer: below this |n . g| the guide's sign is not trusted and neighbours vote.
_GUIDE_SURE = 0.8
# Thin walls of a cloud larger than twice this are also looked for on a random sample of this
# many points: a wall a few spacings thick at 100k points is 1-2 spacings thick there, where the
# wall test sees it (box.STL low noise at 100k: 4.5 % wall points on the cloud, too few to seed).
WALL_SAMPLE = 10_000
_WALL_SAME_SIDE = 0.5  # a point takes its nearest sample wall point's side within this share of the wall
_GUIDE_VOTE_PASSES = 3
_CHORD_SAMPLE = 200_000  # edges for the guide vote's median chord
# Double surfaces (two scans of one surface, registered a spacing or two apart): the wall
# test takes the pair of sheets for a thin wall and turns one sheet inward, and where the
# sheets cross (the gap shrinks to nothing along a shift) the one sheet changes sides, so
# coplanar, parallel neighbours end up opposite ("seams"). A walled component whose
# seam rate exceeds _SEAM_MAX is oriented as without the wall rules (bench/RESULTS.md,
# Orientation, "Double surfaces"): thin walls measured 0.05-1.6 %, double surfaces 2-12 %.
_SEAM_PARALLEL = 0.9  # |n_i . n_j| of an edge whose ends lie on one smooth sheet
_SEAM_CHORD = 0.2  # and whose chord stays this close to both tangent planes (sne.dipole.chord_ratio)
_SEAM_MAX = 0.02
_SEAM_MIN_EDGES = 200  # fewer coplanar edges: no verdict, the walls stand
_SEAM_CHUNK = 1 << 19  # graph edges per step of the seam count
# Noisy thin walls: where the noise is a third of the wall's thickness (round.stl at 10k
# points and 0.12 % noise: 0.005 thick, the sides' offsets 3.3 deviations apart), the 2-means
# split of 16-24 offsets falls short of the wall test's 6 deviations and no wall is found
# (53 % consistent). Over 48 neighbours the residuals of the offsets off a quadric are still
# bimodal (orient_mst's `bimodality` probes: 0 where the groups are closer than 0.15 x the
# neighbourhood radius or the far group is not mostly parallel, as at a crease). Their median
# per component, at 10k points over the 336 test/val/train clouds of bench/RESULTS.md
# ("Noisy thin walls"): 3.62 on that cloud, 4.2-9.5 on the clouds walled already, at most
# 2.83 on every other cloud but chair_model's (a soup of 12,747 bodies, 3.06-3.34), the null
# of one Gaussian sheet ~2.78. A component at _NOISY_GATE or more is oriented again with the
# wall test at _NOISY_WALL_Z, and keeps that if walled there with a seam rate under
# _SEAM_MAX_NOISY (noise adds seams: 3.0 % on that cloud), or under _SEAM_MAX where the first
# seam check took it for a double surface: at 5 % two gap-2 double balls were walled again
# (100 -> 51 %), at 2 % none of the 159 double surfaces, while the tray's blurred walls,
# rejected at 6 (12.5 % seams), pass at 3.5 (1.2 %: 51 -> 98 %).
_NOISY_MIN_PROBES = 100  # of the ~1800 probes: a component of ~6 % of the cloud
_NOISY_GATE = 3.3
_NOISY_WALL_Z = 3.5
_SEAM_MAX_NOISY = 0.05
# Wall rules that contradict themselves (_inconsistent_walls): a scan of box.STL at 100k points
# had its wall points right (the sample's, 100 %) and two thirds of the rest wrong, where the
# tree reached the outer faces from the walls across edges no wall test flagged (55 %
# consistent, 89 % without the rules). Its extreme points' votes per axis direction were
# 0.13, -0.22, 1.0, -1.0, -0.96, 0.4; every other walled component of the 10k and 100k
# benchmark clouds had none below -0.25 (bench/RESULTS.md, "Wall rules that contradict
# themselves").
_EXTREME_SHARE = 0.02
_EXTREME_MIXED = 0.5
_EXTREME_MIN_POINTS = 500
# Coarse vote (_coarse_vote): where noise dominates the cloud's normals at its own scale (the
# median chord of its graph's edges, orient_mst's info `median_chord`, at least _COARSE_NOISY:
# PCA k=30 normals of 100k-point clouds measured 0.57-0.64 at 0.6 and 1.2 % noise, at most 0.42
# without noise or at 0.12 %, on the 56 test clouds of bench/RESULTS.md, "A coarse sample's
# vote"), a sample of COARSE_SAMPLE points with its own PCA normals, wider and so less noisy
# for its spacing, is oriented whole, and each point it all but unanimously votes against
# (`sne.orient_vote.POINT_AGAINST`) is turned: 100k points, ballA high noise 93.2 -> 96.9 %.
COARSE_SAMPLE = 10_000
_COARSE_NOISY = 0.5
# Components whose outward vote splits: two objects a spacing apart (see _segment_flips)
_SPLIT_SHARE = 0.2
_SPLIT_MIN_PIECE = 20  # smaller tree pieces do not decide on their own votes
_SPLIT_VOTE_PASSES = 3  # the undecided pieces' neighbour vote
# Signed volume (_volume_flips): a closed surface oriented outward encloses a positive volume,
# 1/3 sum_i a_i n_i . (p_i - c) by the divergence theorem, whatever c, for then sum_i a_i n_i ~ 0.
# Over the 336 10k clouds and 56 100k clouds of bench/RESULTS.md ("Signed volume"), the
# components the grid left undecided (thin plates, sparse or noisy shells) and not walled, with
# |sum a n| / sum a under _VOLUME_MAX_OPEN: the volume's sign was the ground truth's on every
# one with a reliable ground truth; open sheets and one-sided scans measured 0.13-0.70, where
# the sign is the reference point's, not the shape's. _VOLUME_MIN_SHARE: the least net share of
# sum |a n . (p - c)| (a coin-toss orientation nets ~0).
_VOLUME_MAX_OPEN = 0.1
_VOLUME_MIN_SHARE = 0.1
_VOLUME_MIN_POINTS = 100


def _is_open3d(obj) -> bool:
    return type(obj).__module__.startswith("open3d")


def _check_normals(normals, n: int, name: str = "normals") -> np.ndarray:
    """`(n, 3)` float64 copy of the normals; raises on a wrong shape or dtype."""
    arr = _real_array(normals, name)
    if arr.ndim != 2 or arr.shape[1] != 3 or arr.shape[0] != n:
        raise ValueError(f"{name}: expected shape ({n}, 3) (one per point), got {arr.shape}")
    with np.errstate(over="ignore", invalid="ignore"):
        return np.array(arr, dtype=np.float64)


def _bad_rows(bad: np.ndarray, what: str, name: str, hint: str) -> None:
    count = int(np.count_nonzero(bad))
    if count:
        raise ValueError(f"{name} has {count} row(s) {what} (first at row {int(np.argmax(bad))}); {hint}")


def _check_distance_weights(distance_weight) -> list[float]:
    """One weight or a sequence of them -> a list of finite floats >= 0."""
    def number(x):
        return not isinstance(x, (bool, np.bool_)) and isinstance(x, (int, float, np.floating, np.integer))

    values = [distance_weight] if number(distance_weight) else distance_weight
    try:
        values = list(values)
    except TypeError:
        values = None
    if not values or len(values) > MAX_DISTANCE_WEIGHTS or not all(number(v) and np.isfinite(v) and v >= 0
                                                                     for v in values):
        raise ValueError(f"distance_weight: expected a finite number >= 0 or a sequence of 1 to "
                         f"{MAX_DISTANCE_WEIGHTS} of them, got {distance_weight!r}")
    return [float(v) for v in values]


def _check_viewpoint(viewpoint, n: int) -> np.ndarray:
    """`(3,)` or `(n, 3)` finite float64 sensor position(s)."""
    arr = _real_array(viewpoint, "viewpoint")
    if not (arr.shape == (3,) or arr.shape == (n, 3)):
        raise ValueError(f"viewpoint: expected shape (3,) or ({n}, 3) (one sensor position per point), "
                         f"got {arr.shape}")
    arr = np.asarray(arr, dtype=np.float64)
    if not np.isfinite(arr).all():
        raise ValueError("viewpoint: contains NaN or inf")
    return arr


def _towards_viewpoint(points_user: np.ndarray, unit: np.ndarray, viewpoint: np.ndarray):
    """Signs (+1/-1, `(M,)`) that turn each unit normal towards its sensor, and |cos| `(M,)`."""
    to_sensor = viewpoint - points_user
    dist = np.linalg.norm(to_sensor, axis=1)
    dot = np.einsum("ij,ij->i", unit, to_sensor)
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = np.where(dist > 0, np.abs(dot) / dist, 0.0)
    return np.where(dot < 0, -1.0, 1.0), cos


def _outward_flips(core, pts: np.ndarray, oriented: np.ndarray, labels: np.ndarray, n_comp: int,
                   radius: float, workers: int, inlier_box=None):
    """Per component: -1 to flip, +1 to keep (`(C,)`), the deciding votes `(C, 2)`
    (outward, inward; zeros where no grid decided), and each point's vote on the grid that
    decided its component `(N,)` int8 (+1 out, -1 in, 0 none or undecided). `inlier_box`:
    `(lo, hi)` of the points that are not isolated (orient_mst's info): the grid spans it
    plus a margin, and points beyond (stray scanner returns far off the surface) take no
    part. Without that, a few outliers stretched a 10k-point scan's grid to 3M voxels, 8x
    the median time a point. Last, every point's vote `(N,)` int8 on the finest grid,
    whether or not it decided its component."""
    n_all = len(pts)
    inside = None
    if inlier_box is not None:
        lo, hi = np.asarray(inlier_box[0], dtype=np.float64), np.asarray(inlier_box[1], dtype=np.float64)
        margin = _BOX_MARGIN * float(np.max(hi - lo)) + 4.0 * _CELL_FACTOR * radius
        inside = np.ones(len(pts), dtype=bool)
        for d in range(3):  # a column at a time: fast on (N, 3) float32
            col = pts[:, d]
            inside &= (col >= np.float32(lo[d] - margin)) & (col <= np.float32(hi[d] + margin))
        if inside.all():
            inside = None
        else:
            pts, oriented, labels = pts[inside], oriented[inside], labels[inside]
    if len(pts):
        lo_all, hi_all = column_bounds(pts)
        extent = float(np.max(hi_all - lo_all))
    else:
        extent = 0.0
    cell = max(_CELL_FACTOR * radius, extent / _MAX_CELLS_PER_AXIS)
    flip = np.ones(n_comp)
    final = np.zeros((n_comp, 2), dtype=np.int64)
    if not cell > 0:  # a single location: nothing to decide
        none = np.zeros(n_all, dtype=np.int8)
        return flip, final, none, none
    decided_votes = np.zeros(len(pts), dtype=np.int8)
    sizes = np.bincount(labels, minlength=n_comp)
    undecided = np.ones(n_comp, dtype=bool)
    fine = None
    # Sparse regions leak (the flood fill gets inside and everything abstains): retry
    # the undecided components on coarser grids, down to ~12 cells across.
    while undecided.any():
        votes, level_votes = core.orient_outward_votes(pts, oriented, labels, n_comp, cell, _DILATE,
                                                       _MAX_MARCH_CELLS, workers)
        if fine is None:
            fine = level_votes
        decided = undecided & _decisive(votes, sizes)
        flip[decided & (votes[:, 1] > votes[:, 0])] = -1.0
        final[decided] = votes[decided]
        now = decided[labels]
        decided_votes[now] = level_votes[now]
        undecided &= ~decided
        cell *= 2.0
        if cell > extent / _MIN_CELLS_PER_AXIS:
            break
    if inside is not None:  # the strays outside the grid do not vote
        decided_votes, fine = (_scatter_votes(v, inside) for v in (decided_votes, fine))
    return flip, final, decided_votes, fine


def _scatter_votes(votes: np.ndarray, inside: np.ndarray) -> np.ndarray:
    out = np.zeros(len(inside), dtype=np.int8)
    out[inside] = votes
    return out


def _split_components(labels: np.ndarray, n_comp: int, votes: np.ndarray, fine: np.ndarray, walled) -> np.ndarray:
    """`(C,)` bool: the components the outward check left undecided (`votes` `(C, 2)` zeros)
    because their parts voted against each other, at least `_SPLIT_SHARE` of the points each
    way on the finest grid (`fine` `(N,)`). Two closed objects a spacing apart join into one
    graph component, the tree crosses between them with Hoppe's rule and turns the second
    one inward, and the vote splits ~50/50. Walled components are left out: a hollow part's
    outer and inner sides are meant to vote against each other."""
    sizes = np.bincount(labels, minlength=n_comp)
    out_c = np.bincount(labels, weights=fine > 0, minlength=n_comp)
    in_c = np.bincount(labels, weights=fine < 0, minlength=n_comp)
    split = (votes.sum(axis=1) == 0) & (out_c >= _SPLIT_SHARE * sizes) & (in_c >= _SPLIT_SHARE * sizes)
    if walled is not None and len(walled):
        split[np.asarray(walled, dtype=np.int64)] = False
    return split


def _segment_flips(core, pts: np.ndarray, unit: np.ndarray, parent: np.ndarray, conf: np.ndarray,
                   labels: np.ndarray, split: np.ndarray, fine: np.ndarray, current: np.ndarray,
                   k: int, workers: int) -> np.ndarray:
    """Signs `(M,)` (+1 keep, -1 flip) for the pieces of the `split` components
    (`_split_components`): each is cut into the tree's pieces (`sne.dipole.tree_segments`),
    and a piece of at least `_SPLIT_MIN_PIECE` points whose own points vote inward by the
    usual turnout and majority (`_decisive`) is flipped. The pieces whose own votes decide
    nothing (the small ones near the contact) then take the side their neighbours across
    smooth edges (parallel normals, the chord within `CHORD` of both planes) agree with,
    over three passes. All arrays in one (Morton) order: `fine` `(M,)` the finest grid's
    point votes, `current` `(M,)` each point's sign on `unit` so far."""
    seg = tree_segments(core, parent, conf, pts, unit)
    n_seg = int(seg.max()) + 1
    comp = np.zeros(n_seg, dtype=np.int64)
    comp[seg] = labels
    size = np.bincount(seg, minlength=n_seg)
    seg_votes = np.stack([np.bincount(seg, weights=fine > 0, minlength=n_seg),
                          np.bincount(seg, weights=fine < 0, minlength=n_seg)], axis=1)
    decided = split[comp] & (size >= _SPLIT_MIN_PIECE) & _decisive(seg_votes, size)
    piece_sign = np.where(decided & (seg_votes[:, 1] > seg_votes[:, 0]), -1.0, 1.0)
    open_piece = split[comp] & ~decided
    if open_piece.any():
        edges, _ = core.orient_graph(pts, unit, k, 0.0, workers)
        a, b = edges[:, 0], edges[:, 1]
        keep = split[labels[a]] & (seg[a] != seg[b]) & (open_piece[seg[a]] | open_piece[seg[b]])
        a, b, cos = _coplanar_edges(pts, unit, a[keep], b[keep], CHORD)
        base = np.sign(cos) * current[a] * current[b]  # > 0: the two agree under the current signs
        sa, sb = seg[a], seg[b]
        for _ in range(_SPLIT_VOTE_PASSES):
            rel = base * piece_sign[sa] * piece_sign[sb]
            agree = np.bincount(sa, weights=rel, minlength=n_seg) + np.bincount(sb, weights=rel, minlength=n_seg)
            turn_now = open_piece & (agree < 0)
            if not turn_now.any():
                break
            piece_sign[turn_now] *= -1.0
    return piece_sign[seg]


def _pca_sample(pts: np.ndarray, normals: np.ndarray, size: int, nthreads: int):
    """A random sample of `size` of the points `(M, 3)` (seeded: the same rows every run) with
    its own PCA k=`GUIDE_K` normals, over the sample's wider neighbourhoods: `(indices (size,)
    int64 sorted, points (size, 3), normals (size, 3) float32)`; where a neighbourhood has no
    plane, the point keeps its row of `normals` `(M, 3)`."""
    from .classical import classical_normals

    pick = np.sort(np.random.default_rng(0).choice(len(pts), size, replace=False))
    sp = np.ascontiguousarray(pts[pick])
    sn, sinfo = classical_normals(sp, "pca", k=GUIDE_K, workers=nthreads, return_info=True)
    sn = np.ascontiguousarray(np.where((sinfo["status"] == 0)[:, None], sn, normals[pick]).astype(np.float32))
    return pick, sp, sn


def _sample_wall_hint(core, pts: np.ndarray, normals: np.ndarray, nthreads: int, size: int = WALL_SAMPLE):
    """`(hint, sample, noisy_hint)`: hint (N,) float32 wall thresholds (NaN off walls, see `_core.orient_walls`) found on
    a random `size`-point sample with its own PCA normals, passed to every cloud point whose nearest sample point
    is a wall point with a parallel normal (|cos| >= 0.8) on the point's own side of the wall; the threshold
    moves by the point's offset and turns with its normal's sign; sample: `(indices
    (size,) int64 sorted, their normals (size, 3) float32)`; noisy_hint: the same from the wall test at
    `_NOISY_WALL_Z` where the sample's bimodality probes reach `_NOISY_GATE` (noisy walls, see the constants), else
    None. `(None, None, None)` when the sample has no walls at either test."""
    m = pts.shape[0]
    # The sample's own PCA normals: fitted over the sample's wider neighbourhoods they are as
    # smooth as the wall test expects at that spacing (with the cloud's k=30 normals of 100k
    # points it found 432 wall points on box.STL low noise, with these 4851).
    pick, sp, sn = _pca_sample(pts, normals, size, nthreads)
    _, score = core.orient_wall_bimodality(sp, sn, workers=nthreads)  # orient_mst's probes
    noisy = len(score) >= _NOISY_MIN_PROBES and float(np.median(score)) >= _NOISY_GATE
    tests = [core.orient_walls(sp, sn, nthreads)] + ([core.orient_walls(sp, sn, nthreads, _NOISY_WALL_Z)] if noisy else [])
    if not any(np.isfinite(th).any() for th in tests):
        return None, None, None
    _, near = core.KDTree(sp, 16).query(pts, 1, nthreads)
    near = np.asarray(near, dtype=np.int64).reshape(-1)
    ns = sn[near].astype(np.float64)
    cos = np.einsum("ij,ij->i", normals.astype(np.float64), ns)
    off = np.einsum("ij,ij->i", pts.astype(np.float64) - pts[pick][near], ns)
    hints = []
    for th in tests:
        t = th[near].astype(np.float64)
        ok = np.isfinite(t) & (np.abs(cos) >= 0.8) & (off * np.sign(t) < _WALL_SAME_SIDE * np.abs(t))
        hint = np.full(m, np.nan, dtype=np.float32)
        hint[ok] = (np.sign(cos[ok]) * (t[ok] - off[ok])).astype(np.float32)
        hints.append(hint)
    return hints[0], (pick, sn), (hints[1] if noisy else None)


def _volume_flips(pts: np.ndarray, normals: np.ndarray, sign: np.ndarray, area: np.ndarray, area_row: np.ndarray,
                  labels: np.ndarray, eligible: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The signed-volume check of the `eligible` `(C,)` bool components (labels `(M,)`) over
    points `(M, 3)` and oriented normals ``normals * sign`` (`(M, 3)`, `(M,)`), point i's area
    (any common scale) being ``area[area_row[i]]`` (orient_mst's `knn_sq_radius` in Morton
    order, and the rows' Morton positions): `(flip (C,) float64 -1 where a closed component
    encloses a negative volume, else +1, share (C,) float64)`, share = sum a n . (p - c) /
    sum |a n . (p - c)| about the component's area-weighted centroid c (NaN where not judged).
    A component is judged when it is eligible, has `_VOLUME_MIN_POINTS`, and is closed by its
    vector area (|sum a n| / sum a <= `_VOLUME_MAX_OPEN`); it flips when share <=
    -`_VOLUME_MIN_SHARE`. Only the judged components' rows are read."""
    n_comp = len(eligible)
    flip = np.ones(n_comp)
    share = np.full(n_comp, np.nan)
    if not eligible.any():
        return flip, share
    sizes = np.bincount(labels, minlength=n_comp)
    judged = eligible & (sizes >= _VOLUME_MIN_POINTS)
    cand = np.flatnonzero(judged)
    if not len(cand):
        return flip, share
    if len(cand) == 1 and sizes[cand[0]] == len(labels):
        groups = [(cand[0], slice(None))]
    else:  # the candidates' rows grouped by label: one sort, however many components
        rows = np.flatnonzero(judged[labels])
        rows = rows[np.argsort(labels[rows], kind="stable")]
        groups = zip(cand, np.split(rows, np.cumsum(sizes[cand])[:-1]))
    # a component at a time, whole-array sums: 9 weighted bincounts took 110 ms on a
    # 1M-point component, these 40 ms
    for c, rows in groups:
        a = np.take(area, area_row[rows]).astype(np.float64)
        total = float(a.sum())
        if not total > 0:
            continue
        p = pts[rows].astype(np.float64)
        nrm = normals[rows].astype(np.float64) * sign[rows, None]
        if np.linalg.norm(a @ nrm) > _VOLUME_MAX_OPEN * total:
            continue  # open: the sum depends on the reference point, not on the shape
        flux = a * np.einsum("ij,ij->i", nrm, p - (a @ p) / total)
        gross = float(np.abs(flux).sum())
        if gross > 0:
            share[c] = float(flux.sum()) / gross
            if share[c] <= -_VOLUME_MIN_SHARE:
                flip[c] = -1.0
    return flip, share


def _decisive(votes: np.ndarray, sizes: np.ndarray) -> np.ndarray:
    """`(C,)` bool: enough of a component voted (`_MIN_VOTE_FRACTION` of its points, and 8),
    by at least `_MIN_MAJORITY` to one."""
    return (votes.sum(axis=1) >= np.maximum(8, _MIN_VOTE_FRACTION * sizes)) \
        & (votes.max(axis=1) >= _MIN_MAJORITY * votes.min(axis=1))


def _outward_after_flips(flip: np.ndarray, votes: np.ndarray, point_votes: np.ndarray, dsign: np.ndarray,
                         labels: np.ndarray, rerun):
    """The outward decision again after the dipole flips `dsign` `(M,)`: a component's largest
    segment (which kept its sign) need not be its majority. A flip negates a point's vote on
    the same grid, so the decided components are recounted from `point_votes` (relative to
    the tree's signs, as the first decision was); if one is no longer decisive, `rerun()`
    runs the whole check on the flipped normals. Where the grid decides nothing (open or
    leaky surfaces, thin plates), the tree's global sign (from its seed) stays the
    majority's: a component whose points the flips turned for the most part is turned back
    as a whole. Returns the new `(flip (C,), votes (C, 2))`."""
    n_comp = len(flip)
    sizes = np.bincount(labels, minlength=n_comp)
    pv = point_votes * dsign
    recount = np.stack([np.bincount(labels, weights=pv > 0, minlength=n_comp),
                        np.bincount(labels, weights=pv < 0, minlength=n_comp)], axis=1).astype(np.int64)
    was = votes.sum(axis=1) > 0
    if np.all(_decisive(recount, sizes)[was]):
        flip = np.where(was, np.where(recount[:, 1] > recount[:, 0], -1.0, 1.0), flip)
        votes = np.where(was[:, None], recount, votes)
    else:
        flip2, votes, _, _ = rerun()
        flip = flip * flip2
    undecided = votes.sum(axis=1) == 0
    turned = np.bincount(labels, weights=dsign < 0, minlength=n_comp)
    flip[undecided & (turned > 0.5 * sizes)] *= -1.0  # flip is a new array on both branches
    return flip, votes


def _coplanar_edges(pts: np.ndarray, unit: np.ndarray, a: np.ndarray, b: np.ndarray, chord: float):
    """The edges (a, b) `(E,)` whose ends lie on one smooth sheet: parallel normals
    (|n_a . n_b| >= `_SEAM_PARALLEL`) and a chord within `chord` of both tangent planes
    (`sne.dipole.chord_ratio`). Returns the kept `(a, b, n_a . n_b)`."""
    cos = np.einsum("ij,ij->i", np.take(unit, a, axis=0), np.take(unit, b, axis=0))
    # the cheap test first, then the chords of the parallel edges only
    keep = np.abs(cos) >= _SEAM_PARALLEL
    a, b, cos = a[keep], b[keep], cos[keep]
    keep = chord_ratio(pts, unit, a, b) <= chord
    return a[keep], b[keep], cos[keep]


def _wall_seams(core, pts: np.ndarray, unit: np.ndarray, oriented: np.ndarray, labels: np.ndarray,
                walled: np.ndarray, n_comp: int, k: int, workers: int,
                limit: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per walled component (`walled` `(W,)` int64 labels): the seam rate `(W,)` float64, the
    share of its coplanar, parallel k-NN edges whose oriented normals are opposite, and the
    bool mask `(W,)` of the components whose rate marks a double surface, not a wall."""
    edges, _ = core.orient_graph(pts, unit, k, 0.0, workers)
    in_wall = np.zeros(n_comp, dtype=bool)
    in_wall[walled] = True
    some = not in_wall[labels].all()
    count = np.zeros(n_comp)
    seams = np.zeros(n_comp)
    # The edges a chunk at a time: their (E, 3) float64 chords and gathers over a whole 1M-point
    # graph doubled the peak memory of orient_normals on thin-walled clouds (454 -> 857 B a point).
    for lo in range(0, len(edges), _SEAM_CHUNK):
        chunk = edges[lo:lo + _SEAM_CHUNK]
        if some:
            chunk = chunk[in_wall[np.take(labels, chunk[:, 0])]]
        a, b, _ = _coplanar_edges(pts, unit, chunk[:, 0], chunk[:, 1], _SEAM_CHORD)
        seam = np.einsum("ij,ij->i", np.take(oriented, a, axis=0), np.take(oriented, b, axis=0)) < 0
        lab = np.take(labels, a)
        count += np.bincount(lab, minlength=n_comp)
        seams += np.bincount(lab, weights=seam, minlength=n_comp)
    count, seams = count[walled], seams[walled]
    rate = seams / np.maximum(count, 1)
    return rate, (count >= _SEAM_MIN_EDGES) & (rate > (_SEAM_MAX if limit is None else limit))


def _double_surfaces(core, pts: np.ndarray, unit: np.ndarray, oriented: np.ndarray, labels: np.ndarray,
                     walled: np.ndarray, n_comp: int, source: np.ndarray, sample,
                     k: int, workers: int, limit: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """`_wall_seams` at the scale the walls were found at. A component whose wall points came
    mostly from the sample (`source` 2: walls a few of the cloud's spacings thick) is judged on
    the sample (`_sample_wall_hint`'s `(indices, normals)` or None), with its own normals signed by the
    cloud's orientation there: the 10k-point spacing and the smoother normals the seam limit
    was measured with. The seams of two scans that cross are a line, so over the cloud's
    denser graph their share falls with the density (a 300k-point double ball with an
    8-spacing gap: 1.2 %, 6.9 % on the sample). `limit`: the largest seam rate of a wall (default
    `_SEAM_MAX`)."""
    rate = np.zeros(len(walled))
    double = np.zeros(len(walled), dtype=bool)
    by_sample = np.zeros(len(walled), dtype=bool)
    if sample is not None:
        own = np.bincount(labels, weights=source == 1, minlength=n_comp)[walled]
        by_sample = np.bincount(labels, weights=source == 2, minlength=n_comp)[walled] > own
    if by_sample.any():
        pick, sample_normals = sample
        along = np.einsum("ij,ij->i", oriented[pick], sample_normals)
        sure = np.abs(along) >= _GUIDE_SURE  # where the two normals agree, the sign carries over
        pick, sn = pick[sure], sample_normals[sure]
        signed = (sn * np.where(along[sure] < 0, -1.0, 1.0)[:, None]).astype(np.float32)
        r, d = _wall_seams(core, np.ascontiguousarray(pts[pick]), np.ascontiguousarray(sn), signed, labels[pick],
                           walled, n_comp, k, workers, limit)
        rate[by_sample], double[by_sample] = r[by_sample], d[by_sample]
    if not by_sample.all():
        r, d = _wall_seams(core, pts, unit, oriented, labels, walled, n_comp, k, workers, limit)
        rate[~by_sample], double[~by_sample] = r[~by_sample], d[~by_sample]
    return rate, double


def _extreme_votes(pts: np.ndarray, oriented: np.ndarray, rows: np.ndarray, axes) -> np.ndarray:
    """`(2 len(axes),)` float64 in [-1, 1]: per direction -d, +d of each axis d in `axes`, how
    the oriented normals `(M, 3)` of the component's `rows` `(R,)` most extreme along it
    (`_EXTREME_SHARE` of them, as orient_mst's own sign vote) point: sum v |v| / sum v^2 of
    v = n . direction, +1 when all point outward along it, -1 when all point inward."""
    r = len(rows)
    m = max(1, int(_EXTREME_SHARE * r))
    votes = []
    for d in axes:
        part = np.argpartition(pts[rows, d], (m - 1, r - m) if r > m else m - 1)  # both ends in one pass
        for s, ends in ((-1.0, part[:m]), (1.0, part[r - m:])):
            v = s * oriented[rows[ends], d].astype(np.float64)
            weight = float(np.sum(v * v))
            votes.append(float(np.sum(v * np.abs(v))) / weight if weight > 0 else 0.0)
    return np.asarray(votes)


def _inconsistent_walls(pts: np.ndarray, walled_oriented: np.ndarray, labels: np.ndarray, walled: np.ndarray,
                        plain_run, axes) -> tuple[np.ndarray, np.ndarray]:
    """The walled components (labels `(W,)`) whose wall rules contradict themselves at the
    extremes: the outermost points along one direction point out and along another in
    (`_extreme_votes` of `walled_oriented` `(M, 3)` reach +`_EXTREME_MIXED` and
    -`_EXTREME_MIXED`), where the orientation without the rules (`plain_run()`, orient_mst's
    5-tuple, called only if some component is mixed) does not. Whatever a consistent
    orientation's global sign, the outermost points of a shape seen from outside all face
    the same way, out or in. Returns those components `(T,)` int64 and the plain run (None
    if it did not run)."""
    def mixed(votes):
        return votes.max() >= _EXTREME_MIXED and votes.min() <= -_EXTREME_MIXED

    rows_of = {int(c): np.flatnonzero(labels == c) for c in walled}
    suspects = [c for c, rows in rows_of.items()
                if len(rows) >= _EXTREME_MIN_POINTS and mixed(_extreme_votes(pts, walled_oriented, rows, axes))]
    if not suspects:
        return np.zeros(0, dtype=np.int64), None
    run = plain_run()
    take = [c for c in suspects if not mixed(_extreme_votes(pts, run[0], rows_of[c], axes))]
    return np.asarray(take, dtype=np.int64), run


def _coarse_vote(pts: np.ndarray, oriented: np.ndarray, labels: np.ndarray, settled: np.ndarray,
                 nthreads: int) -> np.ndarray:
    """Signs `(M,)` float64 (+1 keep, -1 turn) for the oriented normals `(M, 3)` of the points
    `(M, 3)` (labels `(M,)`) from a `COARSE_SAMPLE`-point random sample's orientation (auto,
    its own PCA k=`GUIDE_K` normals; see the constants): per component, the sample's votes
    (`sne.orient_vote.sample_votes`) are taken relative to the component's own global sign
    (their sum's sign), and a point they are against by `POINT_AGAINST` of their weight is
    turned, unless its component is in `settled` (walled: the votes would cross its walls)."""
    from .orient_vote import POINT_AGAINST, sample_votes

    _, sp, sn = _pca_sample(pts, oriented, COARSE_SAMPLE, nthreads)
    s_oriented = orient_normals(sp, sn, method="auto", workers=nthreads)  # COARSE_SAMPLE points: no vote of its own
    vote, weight = sample_votes(pts, oriented, sp, s_oriented, nthreads)
    n_comp = int(labels.max()) + 1
    vote *= np.where(np.bincount(labels, weights=vote, minlength=n_comp) < 0, -1.0, 1.0)[labels]
    turn = (vote < -POINT_AGAINST * weight) & ~np.isin(labels, settled)
    return np.where(turn, -1.0, 1.0)


def _take_components(run, labels: np.ndarray, components: np.ndarray, oriented: np.ndarray, conf: np.ndarray,
                     parent: np.ndarray, info: dict) -> None:
    """Overwrite the rows of `components` (labels `(M,)`) in `oriented` `(M, 3)`, `conf` and
    `parent` `(M,)`, and their columns of info's per-component choices, with another
    `orient_mst` `run` over the same graph (its 5-tuple)."""
    o2, c2, l2, p2, info2 = run
    if not np.array_equal(l2, labels):  # pragma: no cover - the graph is the same
        raise RuntimeError("orient_mst: components differ between runs over one graph")
    redo = np.isin(labels, components)
    oriented[redo], conf[redo], parent[redo] = o2[redo], c2[redo], p2[redo]
    for key in ("distance_weight_choice", "disagreement"):
        info[key][..., components] = info2[key][..., components]


def _noisy_wall_components(labels: np.ndarray, n_comp: int, probe_rows: np.ndarray,
                           probe_score: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The components (labels `(M,)`, `n_comp` of them) whose bimodality probes (orient_mst's
    info `bimodality_rows` `(P,)` int64 and `bimodality` `(P,)` float64, see
    `_core.orient_wall_bimodality`) have a median of at least `_NOISY_GATE`, over at least
    `_NOISY_MIN_PROBES` probes; and every component's median `(C,)` (NaN: too few probes)."""
    at = labels[probe_rows]
    medians = np.full(n_comp, np.nan)
    # at most len(probes) / _NOISY_MIN_PROBES components qualify: a soup of many bodies has no
    # loop over all of them
    for c in np.flatnonzero(np.bincount(at, minlength=n_comp) >= _NOISY_MIN_PROBES):
        medians[c] = float(np.median(probe_score[at == c]))
    return np.flatnonzero(medians >= _NOISY_GATE), medians


def _noisy_walls(core, pts: np.ndarray, unit: np.ndarray, k: int, weights, workers: int, hint, noisy_hint, sample,
                 labels: np.ndarray, n_comp: int, probe_rows: np.ndarray, probe_score: np.ndarray,
                 doubles: np.ndarray):
    """The second wall test (see the constants above), over the points `pts` `(M, 3)` and
    normals `unit` `(M, 3)` orient_mst ran on, with its `labels` `(M,)`. Candidates: the
    components whose bimodality probes (`probe_rows` `(P,)`, `probe_score` `(P,)`) reach
    `_NOISY_GATE`, or that `noisy_hint` (`_sample_wall_hint`'s, None: no noisy walls on the
    sample) reaches on the wall rules' share of their points
    (`_core.orient_wall_min_share`). They are oriented again (the wall test
    at `_NOISY_WALL_Z` where the cloud's probes decided, else at the default with the
    sample's noisy walls) and kept where walled with a seam rate under `_SEAM_MAX_NOISY`, or
    under `_SEAM_MAX` for those the first check took for double surfaces (`doubles`
    `(D,)`). Returns the probes' median per
    component `(C,)` (NaN where not judged), the kept components `(T,)` int64, and the
    second `orient_mst` run's result (None if it did not run)."""
    noisy, per_component = _noisy_wall_components(labels, n_comp, probe_rows, probe_score)
    # Where the sample found noisy walls, it carries them and the cloud's own test keeps its
    # threshold: at the cloud's finer spacing the looser test turned density variants'
    # regions (100k points, round.stl gradient 99.4 -> 97.9 %, box.STL 93.2 -> 92.5 %).
    if noisy_hint is None:
        wall_z = _NOISY_WALL_Z
    else:  # and the components the sample's noisy walls reach
        wall_z, hint = core.orient_wall_z, noisy_hint
        hinted = np.bincount(labels, weights=np.isfinite(noisy_hint), minlength=n_comp)
        noisy = np.union1d(noisy, np.flatnonzero(hinted >= core.orient_wall_min_share * np.bincount(labels)))
    if not len(noisy):
        return per_component, np.zeros(0, dtype=np.int64), None
    run = core.orient_mst(pts, unit, k, weights, workers, True, hint, wall_z)
    info2 = run[4]
    take = np.intersect1d(noisy, info2["wall_components"])
    if len(take):
        rate, double = _double_surfaces(core, pts, unit, info2.get("wall_first_oriented", run[0]), labels, take,
                                        n_comp, info2["wall_source"], sample, k, workers, _SEAM_MAX_NOISY)
        # a component the first check took for a double surface needs the ordinary limit
        double |= np.isin(take, doubles) & (rate > _SEAM_MAX)
        take = take[~double]
    return per_component, take.astype(np.int64), run


def _transfer_signs(core, pts: np.ndarray, unit: np.ndarray, guide_oriented: np.ndarray, guide_conf: np.ndarray,
                    k: int, workers: int):
    """Signs `(M,)` for `unit` from the oriented guide, confidence `(M,)`, and the count of
    unsure points (``|n . g| < _GUIDE_SURE``), whose signs come from a neighbour vote."""
    dot = np.einsum("ij,ij->i", unit, guide_oriented)
    sign = np.where(dot < 0, -1.0, 1.0)
    conf = np.minimum(guide_conf, np.abs(dot))
    unsure = np.abs(dot) < _GUIDE_SURE
    n_unsure = int(np.count_nonzero(unsure))
    if n_unsure and len(pts) > 1:
        edges, _ = core.orient_graph(np.ascontiguousarray(pts), np.ascontiguousarray(unit, dtype=np.float32),
                                     k, 0.0, workers)
        # Neighbours whose chord leaves the tangent planes do not vote: across a thin wall the
        # other face's normals are opposite. "Leaves" is relative to the cloud's own chords,
        # here the larger of ~30 deg (sne.dipole.CHORD) and twice their median: at high
        # noise most chords leave the planes (median |n . d| / |d| ~0.55), and a fixed limit
        # left too few voters (100k points: horse high noise 95.1 -> 93.1 %).
        # The median from at most ~_CHORD_SAMPLE edges (1M points have ~6M); the vote only needs
        # the edges of unsure points (the others' signs never change).
        sample = edges[:: max(1, len(edges) // _CHORD_SAMPLE)]
        limit = max(CHORD, 2.0 * float(np.median(chord_ratio(pts, unit, sample[:, 0], sample[:, 1]))))
        edges = edges[unsure[edges[:, 0]] | unsure[edges[:, 1]]]
        a, b = edges[:, 0], edges[:, 1]
        keep = chord_ratio(pts, unit, a, b) <= limit
        a, b = a[keep], b[keep]
        cross = np.einsum("ij,ij->i", unit[a], unit[b])  # > 0: same side when the signs agree
        for _ in range(_GUIDE_VOTE_PASSES):
            rel = cross * sign[a] * sign[b]  # agreement of each edge under the current signs
            vote = np.bincount(a, weights=rel, minlength=len(pts)) + np.bincount(b, weights=rel, minlength=len(pts))
            flip = unsure & (vote < 0)
            if not flip.any():
                break
            sign[flip] = -sign[flip]
        conf = np.where(unsure, np.abs(dot), conf)
    return sign, conf, n_unsure


def orient_normals(
    points,
    normals=None,
    method: str = "auto",
    k: int | None = None,
    viewpoint=None,
    *,
    distance_weight=DEFAULT_DISTANCE_WEIGHTS,
    guide=None,
    thin_walls: bool = True,
    dipole: bool = True,
    wall_sample: int | None = None,
    clipped_xy: bool = False,
    return_confidence: bool = False,
    return_info: bool = False,
    drop_invalid: bool = False,
    workers: int = -1,
):
    """Orient normals consistently (and outward on closed shapes); see the module doc.

    points: `(N, 3)` array-like (NumPy of any real dtype, torch tensor) or an
        `open3d.geometry.PointCloud`; for a cloud, `normals=None` takes the cloud's own
        normals, and the cloud's normals are replaced by the oriented ones.
    normals: `(N, 3)` finite, non-zero vectors (any length; only their signs change).
    method: "auto" (default), "mst" or "viewpoint".
    k: neighbours per point in the mst graph (default 10; capped at N - 1).
    viewpoint: sensor position `(3,)`, or `(N, 3)` one per point, in the points'
        coordinates. Required by "viewpoint", used by "auto", refused by "mst".
    distance_weight: mst edge cost ``1 - |n_i . n_j| + w * d_ij / mean(d)``, for one weight
        w >= 0 or a sequence of them (default (0, 0.1)): with several, a tree per weight, and
        each component keeps the orientation whose signs contradict the fewest of its graph
        edges (info `distance_weight`: the weight each component kept).
    guide: `(N, 3)` unoriented normals to propagate over instead (mst/auto; see the module
        doc), or "pca" for PCA normals (k=30) of the points, computed here: meant for the
        model's and jet's sharp normals. Not used with a viewpoint.
    thin_walls: mst/auto: where both sides of a thin plate share k-neighbourhoods, orient
        its points away from the plate's other side and flip signs across it (see the
        module doc); False gives the plain Hoppe tree.
    dipole: auto: after the outward check, choose the signs of the tree's segments by a
        global dipole-field energy (`sne.dipole`; see the module doc); False skips it.
    wall_sample: thin walls: the size of the sample a cloud of more than twice as many points
        is also tested for walls on (default `WALL_SAMPLE`, 10k; see the module doc). A part of
        a larger cloud passes its share of the whole cloud's, so that every part looks for
        walls at the density the whole cloud would (`sne.orient_tiles` does).
    clipped_xy: the points are a piece cut from a larger cloud along x and y (a tile, as
        `sne.orient_tiles` orients them): the wall rules' consistency check looks at the
        extremes along z only, for along x and y they are the cut, not the shape's outside.
    return_confidence: also return the per-point confidence `(N,)` float32 in [0, 1].
    return_info: also return a dict (method used, components, graph size, votes, ...;
        mst/auto: `tree_parent` `(N,)` int64, each point's parent row in the spanning forest
        the signs were propagated over, -1 at the seeds and at rows left out).
    drop_invalid: rows with NaN/inf coordinates or NaN/inf/zero normals raise
        ValueError by default; with True they are left out and get NaN output rows
        (confidence 0).
    workers: threads (-1: the CPUs available).
    Returns `(N, 3)` float32 oriented normals, or a tuple
    `(normals[, confidence][, info])`.
    Memory: mst/auto hold the k-NN graph and a spanning forest per distance weight, about
    `BYTES_PER_POINT` (520) bytes a point at the defaults beyond the inputs (~380 without thin walls); "viewpoint" needs
    a few arrays of N.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    if method == "viewpoint" and viewpoint is None:
        raise ValueError("method 'viewpoint' needs viewpoint= (the sensor position, (3,) or (N, 3))")
    if method == "mst" and viewpoint is not None:
        raise ValueError("viewpoint is not used by method 'mst' (use method='viewpoint' or 'auto')")
    weights = _check_distance_weights(distance_weight)
    for flag, value in (("thin_walls", thin_walls), ("dipole", dipole)):
        if not isinstance(value, (bool, np.bool_)):
            raise TypeError(f"{flag}: expected True or False, got {value!r}")
    k = check_int(DEFAULT_K if k is None else k, "k")
    n_wall_sample = check_int(WALL_SAMPLE if wall_sample is None else wall_sample, "wall_sample")
    nthreads = resolve_workers(workers)

    o3d_cloud = points if _is_open3d(points) else None
    if normals is None:
        if o3d_cloud is None:
            raise ValueError("normals: expected (N, 3) normals to orient, got None")
        if not o3d_cloud.has_normals():
            raise ValueError("normals: the open3d cloud has no normals; estimate them first "
                             "(sne.estimate_normals fills them in)")
        normals = np.asarray(o3d_cloud.normals)
    cloud = as_cloud(points, "points", allow_invalid=drop_invalid, min_points=1)
    n_input = cloud.n_input
    given = _check_normals(normals, n_input)
    vp = _check_viewpoint(viewpoint, n_input) if viewpoint is not None else None
    if isinstance(guide, str) and guide != "pca":
        raise ValueError(f"guide: expected (N, 3) normals or 'pca', got {guide!r}")
    guide_arr = _check_normals(guide, n_input, "guide") if guide is not None and not isinstance(guide, str) else None

    length = np.linalg.norm(given, axis=1)
    finite_n = finite_rows(given)
    hint = "remove those rows or pass drop_invalid=True (CLI: --drop-invalid)"
    if not drop_invalid:
        _bad_rows(~finite_n, "with NaN or inf", "normals", hint)
        _bad_rows(~(length > 0), "of zero length", "normals", "every point needs a direction to orient")
    point_ok = cloud.valid if cloud.valid is not None else np.ones(n_input, dtype=bool)
    keep = point_ok & finite_n & (length > 0) & np.isfinite(length)
    if guide_arr is not None:
        g_length = np.linalg.norm(guide_arr, axis=1)
        g_ok = finite_rows(guide_arr) & (g_length > 0) & np.isfinite(g_length)
        if not drop_invalid:
            _bad_rows(~g_ok & keep, "with NaN, inf or zero length", "guide", hint)
        keep &= g_ok
    if not keep.any():
        raise ValueError("no point has both finite coordinates and a finite non-zero normal")
    # Rows kept among the cloud's valid points (as_cloud already dropped invalid points).
    if keep.all():  # the common case: no masked copies of 1M-row arrays
        pts = np.ascontiguousarray(cloud.points)
        unit = given / length[:, None]
    else:
        sub = keep[point_ok]
        pts = np.ascontiguousarray(cloud.points[sub])
        unit = given[keep] / length[keep, None]
    m = pts.shape[0]
    info: dict = {"n_points": n_input, "n_oriented": m}

    if vp is not None and method in ("viewpoint", "auto"):
        p_user = cloud.frame.to_user(pts)
        sensor = vp if vp.ndim == 1 else vp[keep]
        sign, conf = _towards_viewpoint(p_user, unit, sensor)
        info.update(method="viewpoint", n_flipped=int(np.count_nonzero(sign < 0)))
    else:
        from . import _core

        kk = min(k, m - 1) if m > 1 else 1
        field = unit if guide_arr is None else guide_arr[keep] / g_length[keep, None]
        if isinstance(guide, str) and m > 3:
            from .classical import classical_normals

            pca, pinfo = classical_normals(pts, "pca", k=min(GUIDE_K, m), workers=nthreads, return_info=True)
            # a degenerate neighbourhood (duplicates, a line) has no plane: keep the normal there
            field = np.where((pinfo["status"] == 0)[:, None], pca.astype(np.float64), unit)
            guide_arr = field
        # Graph, tree and propagation run over the points renumbered along a Morton curve:
        # neighbours then sit near each other in memory (input order made the passes over
        # 1M points and ~6M edges cache-bound), and the results are mapped back.
        # np.take, not fancy indexing: 3-4x faster on (1M, 3) rows in random order.
        order = _core.morton_order(pts)
        inverse = np.empty_like(order)
        inverse[order] = np.arange(m, dtype=order.dtype)
        unit32 = np.take(field.astype(np.float32), order, axis=0)
        pts_m = np.take(pts, order, axis=0)
        hint, sample, noisy_hint = (_sample_wall_hint(_core, pts_m, unit32, nthreads, n_wall_sample)
                                    if thin_walls and m > 2 * n_wall_sample else (None, None, None))
        oriented_m, conf_m, labels_m, parent_m, mst_info = _core.orient_mst(
            pts_m, unit32, kk, weights, nthreads, bool(thin_walls), hint)
        walled = mst_info.get("wall_components")
        source = mst_info.pop("wall_source", None)
        plain_runs = []

        def plain_run():  # the same graph without the wall rules, run at most once
            if not plain_runs:
                plain_runs.append(_core.orient_mst(pts_m, unit32, kk, weights, nthreads, False, None))
            return plain_runs[0]

        # The seam limit was measured on the plain-cost wall trees; a distance term hides seams.
        seam_oriented = mst_info.pop("wall_first_oriented", oriented_m)
        if walled is not None:
            info.update(wall_seam_rate=np.zeros(0), double_surface_components=np.zeros(0, dtype=np.int64))
        if walled is not None and len(walled):
            rate, double = _double_surfaces(_core, pts_m, unit32, seam_oriented, labels_m, walled,
                                            int(mst_info["n_components"]), source, sample, kk, nthreads)
            info.update(wall_seam_rate=rate, double_surface_components=walled[double])
            if double.any():  # those components again without the wall rules (same graph, same labels)
                _take_components(plain_run(), labels_m, walled[double], oriented_m, conf_m, parent_m, mst_info)
                walled = walled[~double]
                mst_info["wall_components"] = walled
        probe_rows, probe_score = mst_info.pop("bimodality_rows", None), mst_info.pop("bimodality", None)
        if walled is not None:
            medians, take, rerun = _noisy_walls(_core, pts_m, unit32, kk, weights, nthreads, hint, noisy_hint,
                                                sample, labels_m, int(mst_info["n_components"]), probe_rows,
                                                probe_score, info["double_surface_components"])
            info.update(wall_bimodality=medians, noisy_wall_components=take)
            if len(take):  # those components as the looser wall test oriented them
                _take_components(rerun, labels_m, take, oriented_m, conf_m, parent_m, mst_info)
                walled = np.union1d(walled, take)
                mst_info["wall_components"] = walled
                info["double_surface_components"] = np.setdiff1d(info["double_surface_components"], take)
            info["inconsistent_wall_components"] = np.zeros(0, dtype=np.int64)
            if len(walled):
                bad, plain = _inconsistent_walls(pts_m, oriented_m, labels_m, walled, plain_run,
                                                 (2,) if clipped_xy else (0, 1, 2))
                if len(bad):  # those components as without the wall rules
                    _take_components(plain, labels_m, bad, oriented_m, conf_m, parent_m, mst_info)
                    walled = np.setdiff1d(walled, bad)
                    mst_info["wall_components"] = walled
                    info["inconsistent_wall_components"] = bad
        oriented = np.take(oriented_m, inverse, axis=0)
        conf = np.take(conf_m, inverse)
        labels = np.take(labels_m, inverse)
        parent = np.take(parent_m, inverse)  # Morton positions of the parents -> rows
        parent = np.where(parent >= 0, np.take(order, np.maximum(parent, 0)), -1)
        sign = np.where(np.einsum("ij,ij->i", oriented.astype(np.float64), field) < 0, -1.0, 1.0)
        knn_sq_m = mst_info.pop("knn_sq_radius")  # Morton order, for the dipole areas
        mst_info["distance_weight"] = np.asarray(weights, dtype=np.float64)[mst_info.pop("distance_weight_choice")]
        info.update(method="mst", k=kk, components=labels, tree_parent=parent, **mst_info)
        if method == "auto":
            # Walled components too: a thin air gap between two objects (stacked boxes) passes
            # the wall test as well, and the rules turn both objects inward; a closed hollow
            # part's outer and inner sides vote against each other, so the grid abstains there.
            def outward_check(normals_now):
                return _outward_flips(_core, pts, normals_now, labels, int(mst_info["n_components"]),
                                      float(mst_info["median_knn_radius"]), nthreads, mst_info.get("inlier_box"))

            flip, votes, point_votes, fine = outward_check(oriented)
            if dipole:
                # In Morton order, where the tree lives.
                oriented_m *= np.take(flip[labels], order).astype(np.float32)[:, None]
                dsign_m, dinfo = refine_signs(_core, pts_m, oriented_m, parent_m, conf_m, labels_m, walled, nthreads,
                                              knn_sq_m)
                info.update(dinfo)
                if dinfo["dipole_flipped_points"]:
                    dsign = np.take(dsign_m, inverse)
                    sign = sign * dsign
                    flip, votes = _outward_after_flips(flip, votes, point_votes, dsign, labels,
                                                       lambda: outward_check(oriented * (flip[labels] * dsign)
                                                                             .astype(np.float32)[:, None]))
                    fine = fine * dsign.astype(np.int8)  # the votes of the points it turned turn too
            sign = sign * flip[labels]
            # After the dipole step, whose energy cannot see a closed object's sign and near a
            # contact prefers the two sides aligned: it turned such flips back.
            fine = fine * flip[labels].astype(np.int8)
            split = _split_components(labels, int(mst_info["n_components"]), votes, fine, walled)
            info["n_split_flips"] = 0
            if split.any():
                turn = _segment_flips(_core, pts_m, unit32, parent_m, conf_m, labels_m, split, np.take(fine, order),
                                      np.take(sign, order), kk, nthreads)
                info["n_split_flips"] = int(np.count_nonzero(turn < 0))
                sign = sign * np.take(turn, inverse)
            # Last, the closed components the grid could not judge (thin plates and shells it
            # leaks through, noisy ones) and no wall rule oriented: by their enclosed volume.
            eligible = votes.sum(axis=1) == 0
            if walled is not None:
                eligible[walled] = False
            vflip, share = _volume_flips(pts, field, sign, knn_sq_m, inverse, labels, eligible)
            sign = sign * vflip[labels]
            info.update(volume_share=share, volume_flipped_components=np.flatnonzero(vflip < 0))
            info["coarse_vote_flips"] = 0
            if not clipped_xy and m > 2 * COARSE_SAMPLE and mst_info["median_chord"] >= _COARSE_NOISY:
                turn = _coarse_vote(pts, field * sign[:, None], labels,
                                    walled if walled is not None else np.zeros(0, dtype=np.int64), nthreads)
                sign = sign * turn
                info["coarse_vote_flips"] = int(np.count_nonzero(turn < 0))
            info.update(method="auto", outward_votes=votes, flipped_components=np.flatnonzero(flip < 0))
        if guide_arr is not None:  # signs found on the guide: transfer them to the normals
            sign, conf, n_unsure = _transfer_signs(_core, pts, unit, field * sign[:, None], conf, kk, nthreads)
            info.update(guided=True, n_guide_unsure=n_unsure)
        info["n_flipped"] = int(np.count_nonzero(sign < 0))

    if m == n_input:
        out = (given * sign[:, None]).astype(np.float32)
        confidence = np.clip(conf, 0.0, 1.0).astype(np.float32)
    else:
        out = np.full((n_input, 3), np.nan, dtype=np.float32)
        out[keep] = (given[keep] * sign[:, None]).astype(np.float32)
        confidence = np.zeros(n_input, dtype=np.float32)
        confidence[keep] = np.clip(conf, 0.0, 1.0)
    if "components" in info and m < n_input:
        comp = np.full(n_input, -1, dtype=np.int64)
        comp[keep] = info["components"]
        info["components"] = comp
        kept_rows = np.flatnonzero(keep)
        tree = np.full(n_input, -1, dtype=np.int64)
        tree[keep] = np.where(info["tree_parent"] >= 0, kept_rows[np.maximum(info["tree_parent"], 0)], -1)
        info["tree_parent"] = tree
    if o3d_cloud is not None:
        import open3d as o3d

        o3d_cloud.normals = o3d.utility.Vector3dVector(np.asarray(out, dtype=np.float64))
    result = [out]
    if return_confidence:
        result.append(confidence)
    if return_info:
        result.append(info)
    return out if len(result) == 1 else tuple(result)
