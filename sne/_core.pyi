# Type stub of the compiled core, generated with pybind11-stubgen (pip install pybind11-stubgen;
# PYTHONPATH=. pybind11-stubgen sne._core -o /tmp/stubs). tests/test_core_stub.py checks it names every binding.
"""
sne compiled core (private): kd-tree kNN, patches, graphs, edge op, classical normals, attention, pointwise layer ops, merge, ray casting, orientation, dipole interactions, model inference engine
"""
from __future__ import annotations
import collections.abc
import numpy
import numpy.typing
import typing
__all__: list[str] = ['KDTree', 'ModelEngine', 'TriangleBVH', 'attention_f32', 'attention_kernel', 'bias_gelu_f32', 'build_info', 'classical_normals', 'dipole_polish', 'dipole_segment_matrix', 'edge_gather_backward_f32', 'edge_gather_backward_f64', 'edge_gather_f32', 'edge_gather_f64', 'eig_sym3', 'extract_patches', 'gather_max_backward_f32', 'gather_max_backward_f64', 'gather_max_f32', 'gather_max_f64', 'knn_self', 'layer_norm_f32', 'merge_add', 'merge_finish', 'morton_order', 'orient_graph', 'orient_mst', 'orient_outward_votes', 'orient_wall_bimodality', 'orient_wall_min_share', 'orient_wall_z', 'orient_walls', 'patch_graph', 'segment_labels']
class KDTree:
    """
    kd-tree over (N, 3) float32 points (own copy). Private: use sne.KDTree.
    """
    def __init__(self, points: typing.Annotated[numpy.typing.ArrayLike, numpy.float32], leaf_size: typing.SupportsInt | typing.SupportsIndex) -> None:
        ...
    def query(self, queries: typing.Annotated[numpy.typing.ArrayLike, numpy.float32], k: typing.SupportsInt | typing.SupportsIndex, workers: typing.SupportsInt | typing.SupportsIndex, zorder: bool = True) -> tuple:
        """
        (M,3) -> (dist (M,k) float32, idx (M,k) int64), ascending
        """
    def query_hybrid(self, queries: typing.Annotated[numpy.typing.ArrayLike, numpy.float32], r: typing.SupportsFloat | typing.SupportsIndex, max_nn: typing.SupportsInt | typing.SupportsIndex, workers: typing.SupportsInt | typing.SupportsIndex) -> tuple:
        """
        (M,3) -> (dist (M,max_nn), idx (M,max_nn), count (M,)): up to max_nn nearest within r, padded with inf / -1
        """
    @property
    def data(self) -> numpy.typing.NDArray[numpy.float32]:
        """
        (N, 3) float32 read-only view of the tree's points (original order)
        """
    @property
    def leaf_size(self) -> int:
        ...
    @property
    def n(self) -> int:
        ...
class TriangleBVH:
    """
    BVH over (F,3) triangles of (V,3) float64 vertices (own copy). Private: use sne.scanner.RayMesh.
    """
    def __init__(self, vertices: typing.Annotated[numpy.typing.ArrayLike, numpy.float64], faces: typing.Annotated[numpy.typing.ArrayLike, numpy.int64], leaf_size: typing.SupportsInt | typing.SupportsIndex = 4) -> None:
        ...
    def intersect(self, origins: typing.Annotated[numpy.typing.ArrayLike, numpy.float64], directions: typing.Annotated[numpy.typing.ArrayLike, numpy.float64], t_min: typing.SupportsFloat | typing.SupportsIndex, t_max: typing.SupportsFloat | typing.SupportsIndex, workers: typing.SupportsInt | typing.SupportsIndex) -> tuple:
        """
        (R,3) origins, (R,3) directions -> (t (R,) f64, tri (R,) i64, bary (R,2) f64); closest hit in (t_min, t_max], misses t=inf, tri=-1
        """
    @property
    def depth(self) -> int:
        ...
    @property
    def leaf_size(self) -> int:
        ...
    @property
    def n_nodes(self) -> int:
        ...
    @property
    def n_triangles(self) -> int:
        ...
class ModelEngine:
    """
    SNEtransformer inference on the CPU, one patch per thread at a time (AVX2+FMA); weights packed at construction (see sne.nn.engine)
    """
    @staticmethod
    def supported(dim: typing.SupportsInt | typing.SupportsIndex, heads: typing.SupportsInt | typing.SupportsIndex, hidden: typing.SupportsInt | typing.SupportsIndex) -> bool:
        """
        True when this CPU and these sizes can run the engine
        """
    def __init__(self, dim: typing.SupportsInt | typing.SupportsIndex, heads: typing.SupportsInt | typing.SupportsIndex, hidden: typing.SupportsInt | typing.SupportsIndex, layers: list, head: dict) -> None:
        ...
    def forward(self, local: typing.Annotated[numpy.typing.ArrayLike, numpy.float32], graph: typing.Annotated[numpy.typing.ArrayLike, numpy.int64], workers: typing.SupportsInt | typing.SupportsIndex = -1) -> numpy.typing.NDArray[numpy.float32]:
        """
        normals (B,P,3) float32 from local (B,P,3) float32 and graph (B,P,k) int64 in-patch kNN indices
        """
    @property
    def dim(self) -> int:
        ...
    @property
    def heads(self) -> int:
        ...
    @property
    def hidden(self) -> int:
        ...
    @property
    def layers(self) -> int:
        ...
def attention_f32(qkv: typing.Annotated[numpy.typing.ArrayLike, numpy.float32], scale: typing.SupportsFloat | typing.SupportsIndex, workers: typing.SupportsInt | typing.SupportsIndex = -1, portable: bool = False, bias: typing.Annotated[numpy.typing.ArrayLike, numpy.float32] | None = None) -> numpy.typing.NDArray[numpy.float32]:
    """
    out (B,P,H,D) = softmax(scale q k^T) v per (batch, head), from qkv (B,P,3,H,D) float32; bias (3*H*D,), if given, is added to q, k and v as they are read
    """
def attention_kernel(D: typing.SupportsInt | typing.SupportsIndex, portable: bool = False) -> str:
    """
    which attention kernel runs for head dim D: 'avx2' or 'portable'
    """
def bias_gelu_f32(x: numpy.ndarray, bias: typing.Annotated[numpy.typing.ArrayLike, numpy.float32] | None = None, workers: typing.SupportsInt | typing.SupportsIndex = -1, portable: bool = False) -> None:
    """
    x = gelu(x + bias), exact (erf) form, in place; x: writeable C-contiguous float32 (..., C)
    """
def classical_normals(points: typing.Annotated[numpy.typing.ArrayLike, numpy.float32], method: typing.SupportsInt | typing.SupportsIndex, k: typing.SupportsInt | typing.SupportsIndex, radius: typing.SupportsFloat | typing.SupportsIndex, order: typing.SupportsInt | typing.SupportsIndex, workers: typing.SupportsInt | typing.SupportsIndex) -> tuple:
    """
    PCA / n-jet normals. points (N, 3) float32; method 0 = pca, 1 = jet; k neighbour cap (0 = radius only); radius <= 0 = pure kNN. Returns (normals (N, 3) float32 unit, status (N,) uint8: 0 ok, 1 jet fell back to PCA, 2 collinear, 3 identical; neighbour counts (N,) int32; reach (N,) float32, min(k-th neighbour distance, radius)).
    """
def dipole_polish(matrix: typing.Annotated[numpy.typing.ArrayLike, numpy.float64], signs: typing.Annotated[numpy.typing.ArrayLike, numpy.float64], field: typing.Annotated[numpy.typing.ArrayLike, numpy.float64], frozen: typing.Annotated[numpy.typing.ArrayLike, numpy.bool]) -> tuple:
    """
    (S,S) symmetric zero-diagonal float64, signs (S,) +-1, field = matrix @ signs (S,), frozen (S,) bool -> (signs (S,), energy): greedy single flips (largest decrease of s^T M s first) until none lowers it
    """
def dipole_segment_matrix(points: typing.Annotated[numpy.typing.ArrayLike, numpy.float32], moments: typing.Annotated[numpy.typing.ArrayLike, numpy.float32], starts: typing.Annotated[numpy.typing.ArrayLike, numpy.int64], first_coupled: typing.SupportsInt | typing.SupportsIndex, h: typing.SupportsFloat | typing.SupportsIndex, workers: typing.SupportsInt | typing.SupportsIndex = -1, portable: bool = False) -> numpy.typing.NDArray[numpy.float64]:
    """
    points (D,3), moments (D,3) float32 sorted by segment, starts (S+1,) int64, F = first_coupled -> (S, S-F) float64: M[s, t-F] = sum over i in segment s, j in segment t >= F (t != s) of the dipole pair kernel (3 (m_i.d)(m_j.d) - (m_i.m_j)|d|^2) / (|d|^2 + h^2)^2.5, d = x_j - x_i; zero where t == s (pairs between two segments before F are not computed); portable: the scalar loop, not AVX2
    """
def edge_gather_backward_f32(grad: typing.Annotated[numpy.typing.ArrayLike, numpy.float32], graph: typing.Annotated[numpy.typing.ArrayLike, numpy.int64], F: typing.SupportsInt | typing.SupportsIndex, workers: typing.SupportsInt | typing.SupportsIndex = -1) -> tuple:
    """
    (dx (B,P,3), df (B,P,F)) from dE (B,P,k,9+2F)
    """
def edge_gather_backward_f64(grad: typing.Annotated[numpy.typing.ArrayLike, numpy.float64], graph: typing.Annotated[numpy.typing.ArrayLike, numpy.int64], F: typing.SupportsInt | typing.SupportsIndex, workers: typing.SupportsInt | typing.SupportsIndex = -1) -> tuple:
    """
    (dx (B,P,3), df (B,P,F)) from dE (B,P,k,9+2F)
    """
def edge_gather_f32(x: typing.Annotated[numpy.typing.ArrayLike, numpy.float32], f: typing.Annotated[numpy.typing.ArrayLike, numpy.float32], graph: typing.Annotated[numpy.typing.ArrayLike, numpy.int64], workers: typing.SupportsInt | typing.SupportsIndex = -1) -> numpy.typing.NDArray[numpy.float32]:
    """
    E (B,P,k,9+2F) = [x_j-x_c, x_c, x_j, f_j, f_j-f_c] for j = graph[b,c,:]
    """
def edge_gather_f64(x: typing.Annotated[numpy.typing.ArrayLike, numpy.float64], f: typing.Annotated[numpy.typing.ArrayLike, numpy.float64], graph: typing.Annotated[numpy.typing.ArrayLike, numpy.int64], workers: typing.SupportsInt | typing.SupportsIndex = -1) -> numpy.typing.NDArray[numpy.float64]:
    """
    E (B,P,k,9+2F) = [x_j-x_c, x_c, x_j, f_j, f_j-f_c] for j = graph[b,c,:]
    """
def eig_sym3(A: typing.Annotated[numpy.typing.ArrayLike, numpy.float64]) -> numpy.typing.NDArray[numpy.float64]:
    """
    symmetric 3x3 -> (4,3): row 0 eigenvalues (descending), rows 1..3 eigenvectors as columns
    """
def extract_patches(tree: KDTree, centers: typing.Annotated[numpy.typing.ArrayLike, numpy.float32], patch_size: typing.SupportsInt | typing.SupportsIndex, workers: typing.SupportsInt | typing.SupportsIndex) -> tuple:
    """
    (tree, centers (B,3), P, workers) -> (indices (B,P) int64, local (B,P,3) f32, rotations (B,3,3) f32, radii (B,) f32)
    """
def gather_max_backward_f32(grad: typing.Annotated[numpy.typing.ArrayLike, numpy.float32], out: typing.Annotated[numpy.typing.ArrayLike, numpy.float32], argmax: typing.Annotated[numpy.typing.ArrayLike, numpy.int32], negative_slope: typing.SupportsFloat | typing.SupportsIndex = 1.0, workers: typing.SupportsInt | typing.SupportsIndex = -1) -> numpy.typing.NDArray[numpy.float32]:
    """
    d ac (B,P,2C) from d out (B,P,C)
    """
def gather_max_backward_f64(grad: typing.Annotated[numpy.typing.ArrayLike, numpy.float64], out: typing.Annotated[numpy.typing.ArrayLike, numpy.float64], argmax: typing.Annotated[numpy.typing.ArrayLike, numpy.int32], negative_slope: typing.SupportsFloat | typing.SupportsIndex = 1.0, workers: typing.SupportsInt | typing.SupportsIndex = -1) -> numpy.typing.NDArray[numpy.float64]:
    """
    d ac (B,P,2C) from d out (B,P,C)
    """
def gather_max_f32(ac: typing.Annotated[numpy.typing.ArrayLike, numpy.float32], graph: typing.Annotated[numpy.typing.ArrayLike, numpy.int64], negative_slope: typing.SupportsFloat | typing.SupportsIndex = 1.0, workers: typing.SupportsInt | typing.SupportsIndex = -1, with_argmax: bool = True) -> tuple:
    """
    (out, argmax): out (B,P,C) = leaky_relu(ac[...,C:] + max_s ac[graph[b,c,s], :C]), argmax (B,P,C) int32 point indices (shape (0,0,0) when with_argmax is false)
    """
def gather_max_f64(ac: typing.Annotated[numpy.typing.ArrayLike, numpy.float64], graph: typing.Annotated[numpy.typing.ArrayLike, numpy.int64], negative_slope: typing.SupportsFloat | typing.SupportsIndex = 1.0, workers: typing.SupportsInt | typing.SupportsIndex = -1, with_argmax: bool = True) -> tuple:
    """
    (out, argmax): out (B,P,C) = leaky_relu(ac[...,C:] + max_s ac[graph[b,c,s], :C]), argmax (B,P,C) int32 point indices (shape (0,0,0) when with_argmax is false)
    """
def knn_self(points: typing.Annotated[numpy.typing.ArrayLike, numpy.float32], k: typing.SupportsInt | typing.SupportsIndex, workers: typing.SupportsInt | typing.SupportsIndex) -> tuple:
    """
    (N,3) f32 -> (sqdist (N,k) f32, idx (N,k) int64): each point's k nearest points of the same cloud (itself included), ascending by (squared distance, row); exact, independent of workers
    """
def layer_norm_f32(x: numpy.ndarray, gamma: typing.Annotated[numpy.typing.ArrayLike, numpy.float32], beta: typing.Annotated[numpy.typing.ArrayLike, numpy.float32], eps: typing.SupportsFloat | typing.SupportsIndex = 1e-05, bias: typing.Annotated[numpy.typing.ArrayLike, numpy.float32] | None = None, carry: typing.Annotated[numpy.typing.ArrayLike, numpy.float32] | None = None, workers: typing.SupportsInt | typing.SupportsIndex = -1, portable: bool = False) -> numpy.typing.NDArray[numpy.float32]:
    """
    y (..., C) = LayerNorm over the last axis of (x + bias), times gamma plus beta; with bias or carry (C,), x becomes x + bias + carry in place (x must then be a writeable C-contiguous float32 array)
    """
def merge_add(acc: numpy.typing.NDArray[numpy.float64], best_w: numpy.typing.NDArray[numpy.float64], best_n: numpy.typing.NDArray[numpy.float64], indices: typing.Annotated[numpy.typing.ArrayLike, numpy.int64], normals: typing.Annotated[numpy.typing.ArrayLike, numpy.float32], weights: typing.Annotated[numpy.typing.ArrayLike, numpy.float64]) -> None:
    """
    in place: acc[i] += w n n^T (xx xy xz yy yz zz), best_* keep the largest-weight contribution
    """
def merge_finish(acc: typing.Annotated[numpy.typing.ArrayLike, numpy.float64], best_w: typing.Annotated[numpy.typing.ArrayLike, numpy.float64], best_n: typing.Annotated[numpy.typing.ArrayLike, numpy.float64], workers: typing.SupportsInt | typing.SupportsIndex = -1) -> numpy.typing.NDArray[numpy.float32]:
    """
    (N,3) f32: principal eigenvector of acc per point, signed like best_n; NaN where best_w <= 0
    """
def morton_order(points: typing.Annotated[numpy.typing.ArrayLike, numpy.float32]) -> numpy.typing.NDArray[numpy.int64]:
    """
    (N,3) f32 -> (N,) int64: the points' order along a Z-order curve (ties by index)
    """
def orient_graph(points: typing.Annotated[numpy.typing.ArrayLike, numpy.float32], normals: typing.Annotated[numpy.typing.ArrayLike, numpy.float32], k: typing.SupportsInt | typing.SupportsIndex, distance_weight: typing.SupportsFloat | typing.SupportsIndex, workers: typing.SupportsInt | typing.SupportsIndex) -> tuple:
    """
    (N,3), (N,3) -> (edges (E,2) int64, cost (E,) float32): the symmetrised k-NN graph, each undirected edge once, cost 1 - |n_i.n_j| + distance_weight * d / mean(d)
    """
def orient_mst(points: typing.Annotated[numpy.typing.ArrayLike, numpy.float32], normals: typing.Annotated[numpy.typing.ArrayLike, numpy.float32], k: typing.SupportsInt | typing.SupportsIndex, distance_weights: collections.abc.Sequence[typing.SupportsFloat | typing.SupportsIndex], workers: typing.SupportsInt | typing.SupportsIndex, thin_walls: bool = False, wall_hint: typing.Annotated[numpy.typing.ArrayLike, numpy.float32] | None = None, wall_z: typing.SupportsFloat | typing.SupportsIndex = 6.0) -> tuple:
    """
    (N,3), (N,3) unit -> (oriented (N,3) float32, confidence (N,) float32, component (N,) int64, parent (N,) int64 (-1 at seeds), info dict (knn_sq_radius: (N,) squared k-th neighbour distances; median_chord: the median over ~20k graph edges of max(|n_a.d|, |n_b.d|) / |d|, d the chord)): Hoppe MST sign propagation per component, one forest per distance weight (edge cost 1 - |n_i.n_j| + w * d / mean(d)), each component keeping the orientation that contradicts the fewest of its graph edges (info distance_weight_choice (C,) int64: the index of the weight kept; disagreement (W, C) float64: per weight and component, sum of |o_a.o_b| over edges with o_a.o_b < 0); thin_walls: wall points seed their components and wall-crossing edges flip the sign; wall_hint (N,) float32: wall thresholds found elsewhere (NaN: none), used where this test finds none (info wall_source (N,) uint8: 0 no wall point, 1 found by this test, 2 from wall_hint; bimodality_rows (M,) int64, bimodality (M,) float64: orient_wall_bimodality's probes, ~150 leaves at k=48, on the graph's own kd-tree; wall_first_oriented (N,3) float32: the first weight's orientation, present where a walled component kept another weight's); wall_z: the wall test's separation in pooled deviations (default 6; lower finds walls blurred by noise)
    """
def orient_outward_votes(points: typing.Annotated[numpy.typing.ArrayLike, numpy.float32], normals: typing.Annotated[numpy.typing.ArrayLike, numpy.float32], labels: typing.Annotated[numpy.typing.ArrayLike, numpy.int64], n_components: typing.SupportsInt | typing.SupportsIndex, cell: typing.SupportsFloat | typing.SupportsIndex, dilate: typing.SupportsInt | typing.SupportsIndex, max_steps: typing.SupportsInt | typing.SupportsIndex, workers: typing.SupportsInt | typing.SupportsIndex) -> tuple:
    """
    -> (votes (C, 2) int64, point votes (N,) int8): per component, points whose normal points outward / inward by a voxel flood-fill parity test, and each point's vote (+1 out, -1 in, 0 none)
    """
def orient_wall_bimodality(points: typing.Annotated[numpy.typing.ArrayLike, numpy.float32], normals: typing.Annotated[numpy.typing.ArrayLike, numpy.float32], probes: typing.SupportsInt | typing.SupportsIndex = 150, k: typing.SupportsInt | typing.SupportsIndex = 48, min_separation: typing.SupportsFloat | typing.SupportsIndex = 0.15, workers: typing.SupportsInt | typing.SupportsIndex = -1) -> tuple:
    """
    (N,3), (N,3) unit -> (rows (M,) int64, score (M,) float64), M = min(probes, leaves): for one point of each of `probes` kd-tree leaves spread over the cloud, the 2-means separation (pooled deviations) of the residuals of its k nearest and itself off a quadric fit to their offsets along its normal; 0 where the groups are closer than min_separation x the k-th neighbour distance or the far group is not mostly parallel; the defaults are orient_mst's probes. Module attributes orient_wall_z (the wall test's default separation, pooled deviations) and orient_wall_min_share (the share of a component's points that must be wall points for the wall rules)
    """
def orient_walls(points: typing.Annotated[numpy.typing.ArrayLike, numpy.float32], normals: typing.Annotated[numpy.typing.ArrayLike, numpy.float32], workers: typing.SupportsInt | typing.SupportsIndex, wall_z: typing.SupportsFloat | typing.SupportsIndex = 6.0) -> numpy.typing.NDArray[numpy.float32]:
    """
    (N,3), (N,3) unit -> (N,) float32: per point, the offset along its normal that separates its side of a thin wall from the other (the far side has its sign), NaN where the point is no wall point; the test orient_mst(thin_walls=True) runs (16, then 24 neighbours), at wall_z pooled deviations
    """
def patch_graph(local: typing.Annotated[numpy.typing.ArrayLike, numpy.float32], k: typing.SupportsInt | typing.SupportsIndex, workers: typing.SupportsInt | typing.SupportsIndex, method: typing.SupportsInt | typing.SupportsIndex = 0) -> numpy.typing.NDArray[numpy.int64]:
    """
    method: 0 auto (3 with AVX2, else 2 above P = 96, else 1), 1 brute force, 2 per-patch kd-tree, 3 AVX2 threshold select (as auto without AVX2); 1 and 3 agree bit for bit, 2 may order exact distance ties differently. local (B,P,3) f32 -> (B,P,k) int64: self first, then k-1 nearest in the patch
    """
def segment_labels(n: typing.SupportsInt | typing.SupportsIndex, edges: typing.Annotated[numpy.typing.ArrayLike, numpy.int64]) -> numpy.typing.NDArray[numpy.int64]:
    """
    n, edges (E,2) int64 -> (n,) int64: connected component of each vertex, numbered 0..C-1 in order of the components' smallest vertices
    """
build_info: dict = {'nanoflann_version': '1.4.2', 'nanoflann_version_macro': 322, 'threads': 'openmp', 'hardware_concurrency': 2, 'native_build': False, 'compiler': '12.2.0'}
orient_wall_min_share: float  # kWallMinShare
orient_wall_z: float  # kWallMinZ
