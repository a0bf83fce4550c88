// Normal orientation (policy in sne/orient.py):
//  * orient_graph: the symmetrised k-NN graph over the points (each undirected
//    edge once), with edge cost 1 - |n_i . n_j| + distance_weight * d_ij / mean(d).
//  * orient_mst (Hoppe et al. 1992): minimum spanning forest of that graph by
//    Kruskal (LSD radix sort of the float costs, O(E); union-find with union by
//    size and path halving), then signs propagated breadth-first over each tree
//    from a seed whose sign is known: of the component's six axis-extreme points,
//    the one whose normal is most aligned with its axis (a closed surface's
//    normal at its +x extreme points along +x). No dense structure anywhere, so
//    large flat faces (all costs ~0, ties everywhere) cost the same as a sphere.
//    Given several distance weights, one forest per weight over the same graph;
//    each component keeps the orientation that contradicts the fewest graph edges
//    (the sum of |o_a . o_b| over its edges whose oriented normals point apart).
//  * thin walls (orient_mst with thin_walls): where a plate is thinner than the
//    k-neighbourhood, both of its sides share neighbours with parallel normals,
//    1 - |n_i . n_j| is ~0 across the wall and the tree joins the sides with the
//    wrong relation (a box of thin plates orients at ~52 %, a coin toss). A point
//    whose neighbours' offsets along its normal split into two tight groups (its
//    own side at ~0, the other side one-signed and well apart; 2-means on the
//    offsets of 16, then 24 neighbours) is a wall point: it knows its outward
//    side (away from the material, i.e. from the other side) and which of its
//    edges cross the wall.
//    In components with enough wall points, those are seeds of known sign (edges
//    to a virtual root below every cost), crossing edges propagate with a flip,
//    and edges no wall point vouches for cost 1 more, so the tree prefers them last.
//    Their other points whose 10-neighbourhood centroid lies well off the tangent
//    plane (rims, parts thin in two directions, where the normals are too poor for
//    the wall test) then point away from that centroid, which a thin part's
//    neighbourhood puts inside the material.
//  * orient_outward_votes: a coarse ray-parity test for closed shapes. Points are
//    voxelised, the occupancy dilated, and the empty space reachable from the grid
//    border flood-filled as "exterior". From each point one marches along +n and
//    -n to the first empty voxel: a normal pointing outward finds exterior on its
//    + side and enclosed space on its - side. Votes are counted per component;
//    open or leaky surfaces give exterior on both sides and abstain.
#include <pybind11/stl.h>

#include <algorithm>
#include <array>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <mutex>
#include <optional>
#include <vector>

#include "common.h"
#include "leaftree.h"
#include "parallel.h"
#include "unionfind.h"

namespace sne {
namespace {

struct Graph {
  std::vector<uint32_t> a, b;  // edge endpoints, a < b not implied
  std::vector<float> cost;      // 1 - |n_a . n_b|
  std::vector<float> length;    // |p_a - p_b|
  double mean_length = 0;
  float median_knn_radius = 0;  // median distance to the k-th neighbour (a sampling scale)
  std::vector<float> knn_sq;    // per point, the squared distance to its k-th neighbour
  // Bounding box of the points whose k-th neighbour lies within kInlierReach median radii:
  // isolated outliers (scanner noise far off the surface) left out, for the outward grid.
  float inlier_lo[3] = {0, 0, 0}, inlier_hi[3] = {0, 0, 0};
  // Thin walls (only when asked): per point, the offset along its normal that splits
  // its own side from the wall's other side (the far side has this sign); NaN if the
  // point is not a wall point.
  std::vector<float> wall;
  // Thin walls: per point, (p - c) . n / d, c the centroid of the point and its
  // kCentroidK nearest, d the distance to the last of them (0 where undefined), and d.
  std::vector<float> centroid_side, centroid_radius;
  // Thin walls: the bimodality probes (wall_bimodality), rows and scores.
  std::vector<int64_t> probe_rows;
  std::vector<double> probe_score;
};

constexpr float kInlierReach = 10.0f;
// Wall points: the 2-means split of the offsets (self included) of a point and its
// kWallNear nearest (where that fails, its kWallFar nearest: walls 2-3 spacings thick)
// must leave at least kWallMinGroup on each side, separate the groups' means by
// kWallMinZ pooled standard deviations and by kWallMinSeparation x the last
// neighbour's distance (curved and noisy surfaces give clumpy offsets of a small
// fraction of it), with at least half of the far group's normals parallel to its own
// (within kWallParallel), and a wall point needs kWallMinCluster of its kWallNear
// nearest to be wall points too (walls are regions; the strays of noise are not). A
// component takes the wall rules when at least kWallMinShare of its points, and
// kWallMinPoints, are wall points (without the share, a few dozen stray wall points
// seeded whole regions of ordinary shapes wrongly).
constexpr size_t kWallNear = 16;
constexpr size_t kWallFar = 24;
constexpr size_t kWallMinGroup = 3;
constexpr double kWallMinZ = 6.0;  // the default; orient_mst(wall_z=) for noisy walls
constexpr double kWallMinSeparation = 0.2;
constexpr double kWallMinCluster = 0.2;
constexpr float kWallParallel = 0.8;  // |n_i . n_j| of the far group's points, >= (37 deg)
constexpr double kWallMinShare = 0.1;
constexpr size_t kWallMinPoints = 8;
// In walled components, a point that is not a wall point takes the sign that points away
// from its kCentroidK-neighbourhood centroid when that lies more than kCentroidSide x the
// neighbourhood radius off its tangent plane. A thin part's neighbourhood spans it, so its
// centroid is inside the material (box.STL at 10k points: its rims and bars, whose PCA
// normals are off by a median 37 deg, 90.8 -> 94.8 % consistent; bench/RESULTS.md). Only
// in components whose walls are thin at that scale: the median over their wall points of
// the wall threshold (about half the wall's thickness) over d is below kCentroidThin, so a
// neighbourhood reaches the other side. It is 0.26-0.34 on the 10k-point box.STL and
// round.stl clouds, 0.6-0.9 at 100k points (walls found on a sample), where a
// neighbourhood sees one side only and its centroid is off by curvature instead (the rule
// there: 2 of 8 walled clouds better, 6 worse).
constexpr size_t kCentroidK = 10;
constexpr float kCentroidSide = 0.15f;
constexpr float kCentroidThin = 0.5f;

// Whether an offset along a wall point's normal lies on the wall's other side of its
// threshold (the far side has the threshold's sign).
inline bool beyond(double offset, double threshold) {
  return threshold > 0 ? offset > threshold : offset < threshold;
}

void check_cloud(const farray& pts, const farray& nrm) {
  require_shape(pts, "points", {-1, 3});
  require_shape(nrm, "normals", {pts.shape(0), 3});
  if (pts.shape(0) < 1) throw std::invalid_argument("points: empty");
}

// k nearest other points of every point (self dropped), (n, k) row-major. The
// LeafTree (leaftree.h) builds in parallel and searches a leaf's points together;
// the nanoflann tree's single-threaded build and one-query-at-a-time search made
// this kNN the part of orient_mst that grew fastest with n (14x from 100k to 1M).
std::vector<uint32_t> knn_rows(const LeafTree& tree, size_t n, size_t k, int nw) {
  std::vector<uint32_t> nb(n * k);
  const size_t kq = k + 1;
  const uint32_t* id = tree.ids();
  parallel_for(tree.leaves(), nw, 16, [&](size_t lb, size_t le) {
    LeafTree::Batch b;
    for (size_t j = lb; j < le; ++j) {
      tree.search_leaf(j, kq, b);
      const uint32_t q0 = tree.leaf_begin(j);
      for (size_t l = 0; l < b.m; ++l) {
        const size_t i = id[q0 + l];
        const uint32_t* pos = b.pos(l);
        // Drop i itself (usually first; with duplicates, anywhere among the ties).
        size_t t = 0;
        bool dropped = false;
        for (size_t r = 0; r < kq && t < k; ++r) {
          const uint32_t q = id[pos[r]];
          if (!dropped && q == i) {
            dropped = true;
            continue;
          }
          nb[i * k + t++] = q;
        }
      }
    }
  });
  return nb;
}

std::vector<uint32_t> knn_rows(const float* p, size_t n, size_t k, int nw) {
  return knn_rows(LeafTree(p, n, nw), n, k, nw);
}

// Wall thresholds (Graph::wall) from k-NN rows of width kr (kr >= kWallFar, or all the
// cloud has): the wall test at kWallNear neighbours, and where it fails at kWallFar
// (a wall 2-3 spacings thick has its other side beyond the 16 nearest); see the
// constants above.
std::vector<float> wall_thresholds(const float* p, const float* nr, size_t n, size_t kr,
                                   const std::vector<uint32_t>& nb, int nw, double min_z = kWallMinZ) {
  const float nan = std::numeric_limits<float>::quiet_NaN();
  std::vector<float> thr(n, nan);
  const size_t k_near = std::min(kWallNear, kr), k_far = std::min(kWallFar, kr);
  if (k_near + 1 < 2 * kWallMinGroup) return thr;
  parallel_for(n, nw, 1024, [&](size_t lo, size_t hi) {
    std::vector<double> o(k_far + 1), ou(k_far), c1(k_far + 2), c2(k_far + 2);
    // The 2-means split of the offsets of i and its kk nearest: the threshold, or NaN.
    auto test = [&](size_t i, size_t kk) -> float {
      const size_t K = kk + 1;
      const float* pi = p + 3 * i;
      const float* ni = nr + 3 * i;
      const float* pk = p + 3 * size_t(nb[i * kr + kk - 1]);
      const double dk = std::sqrt(double(pk[0] - pi[0]) * (pk[0] - pi[0]) + double(pk[1] - pi[1]) * (pk[1] - pi[1]) +
                                  double(pk[2] - pi[2]) * (pk[2] - pi[2]));
      o[0] = 0.0;
      double reach = 0;
      for (size_t t = 0; t < kk; ++t) {
        const float* pj = p + 3 * size_t(nb[i * kr + t]);
        o[t + 1] = double(ni[0]) * (pj[0] - pi[0]) + double(ni[1]) * (pj[1] - pi[1]) + double(ni[2]) * (pj[2] - pi[2]);
        ou[t] = o[t + 1];
        reach = std::max(reach, std::fabs(o[t + 1]));
      }
      // The groups' means are at most 2 * reach apart: most points (smooth surfaces,
      // low noise) fail the separation test before the sort.
      if (!(2.0 * reach > kWallMinSeparation * dk)) return nan;
      std::sort(o.begin(), o.begin() + K);
      const double scale = std::max(std::fabs(o[0]), std::fabs(o[K - 1]));
      if (!(scale > 0)) return nan;
      c1[0] = c2[0] = 0;
      for (size_t t = 0; t < K; ++t) {
        c1[t + 1] = c1[t] + o[t];
        c2[t + 1] = c2[t] + o[t] * o[t];
      }
      double best = -1, best_sep = 0;
      size_t best_s = 0;
      const double floor2 = (1e-6 * scale) * (1e-6 * scale);
      for (size_t sl = kWallMinGroup; sl + kWallMinGroup <= K; ++sl) {
        const double nl = double(sl), nrr = double(K - sl);
        const double ml = c1[sl] / nl, mr = (c1[K] - c1[sl]) / nrr;
        const double ssw = (c2[sl] - nl * ml * ml) + (c2[K] - c2[sl] - nrr * mr * mr);
        const double z = (mr - ml) / std::sqrt(std::max(ssw / double(K - 2), 0.0) + floor2);
        if (z > best) {
          best = z;
          best_s = sl;
          best_sep = mr - ml;
        }
      }
      if (!(best > min_z && best_sep > kWallMinSeparation * dk)) return nan;
      const double split = 0.5 * (o[best_s - 1] + o[best_s]);
      // The other side of a wall is parallel; a crease's other face is not (sharp
      // normals turn there, and its offsets can pass for a second group).
      size_t far = 0, parallel = 0;
      for (size_t t = 0; t < kk; ++t) {
        if (!beyond(ou[t], split)) continue;
        const float* nj = nr + 3 * size_t(nb[i * kr + t]);
        ++far;
        parallel += std::fabs(ni[0] * nj[0] + ni[1] * nj[1] + ni[2] * nj[2]) >= kWallParallel;
      }
      if (2 * parallel < far) return nan;
      const float t = static_cast<float>(split);
      return t != 0 ? t : nan;
    };
    for (size_t i = lo; i < hi; ++i) {
      float t = test(i, k_near);
      if (std::isnan(t) && k_far > k_near && k_far + 1 >= 2 * kWallMinGroup) t = test(i, k_far);
      thr[i] = t;
    }
  });
  // Keep the wall points with enough wall points among their kWallNear nearest.
  std::vector<float> out(n, nan);
  const size_t need = static_cast<size_t>(std::ceil(kWallMinCluster * double(k_near) - 1e-9));
  parallel_for(n, nw, 2048, [&](size_t lo, size_t hi) {
    for (size_t i = lo; i < hi; ++i) {
      if (std::isnan(thr[i])) continue;
      size_t c = 0;
      for (size_t t = 0; t < k_near; ++t) c += !std::isnan(thr[nb[i * kr + t]]);
      if (c >= need) out[i] = thr[i];
    }
  });
  return out;
}

// Graph::centroid_side from k-NN rows of width kr: (p - c) . n / d over each point and its
// min(kCentroidK, kr) nearest.
std::vector<float> centroid_sides(const float* p, const float* nr, size_t n, size_t kr,
                                  const std::vector<uint32_t>& nb, int nw, std::vector<float>& radius) {
  std::vector<float> side(n, 0.0f);
  radius.assign(n, 0.0f);
  const size_t kc = std::min(kCentroidK, kr);
  if (kc == 0) return side;
  parallel_for(n, nw, 2048, [&](size_t lo, size_t hi) {
    for (size_t i = lo; i < hi; ++i) {
      const float* pi = p + 3 * i;
      double c[3] = {0, 0, 0};  // relative to p_i, for precision
      for (size_t t = 0; t < kc; ++t) {
        const float* pj = p + 3 * size_t(nb[i * kr + t]);
        for (int d = 0; d < 3; ++d) c[d] += double(pj[d]) - pi[d];
      }
      const float* pl = p + 3 * size_t(nb[i * kr + kc - 1]);
      const double r = std::sqrt(double(pl[0] - pi[0]) * (pl[0] - pi[0]) + double(pl[1] - pi[1]) * (pl[1] - pi[1]) +
                                 double(pl[2] - pi[2]) * (pl[2] - pi[2]));
      radius[i] = static_cast<float>(r);
      if (!(r > 0)) continue;
      const float* ni = nr + 3 * i;
      // p - c = -(sum of the offsets) / (kc + 1), the point itself at offset 0
      side[i] = static_cast<float>(-(ni[0] * c[0] + ni[1] * c[1] + ni[2] * c[2]) / (double(kc + 1) * r));
    }
  });
  return side;
}

// Noisy thin walls (policy: sne/orient.py, _noisy_wall_components). Where noise blurs a
// wall's two sides together, the 2-means split of 16-24 raw offsets falls short of the wall
// test, but over more neighbours the residuals of their offsets off a fitted quadric are still
// bimodal (a wall's two sides), where one noisy sheet gives one Gaussian. For each point of
// `probes` leaves of the LeafTree, spread evenly over the cloud (the leaves' order is
// spatially coherent, a leaf 8-16 points): its neighbourhood (itself and its k nearest others), the offsets o along
// its normal, the least-squares quadric o ~ c0 + c1 u + c2 v + c3 u^2 + c4 uv + c5 v^2 in its
// tangent frame (u, v over the distance r to the last neighbour), and the 2-means split of the
// residuals (least within-group sum of squares, groups of >= kWallMinGroup). The result is
// the separation of the two groups' means in pooled deviations, or 0 where they are closer
// than min_separation * r or fewer than half of the far group's normals (the group the point
// is not in) are parallel to its own (|cos| >= kWallParallel; a crease's other face is not).
// rows (M,): the probed points; score (M,): their separations.
void wall_bimodality(const LeafTree& tree, const float* P, const float* N, size_t n, size_t probes, size_t k,
                     double min_separation, int nw, std::vector<int64_t>& rows, std::vector<double>& score) {
  const uint32_t* id = tree.ids();
  const size_t L = tree.leaves();
  const size_t M = std::min(probes, L);
  std::vector<size_t> first(M + 1, 0);  // probe s covers output rows first[s] .. first[s + 1]
  for (size_t s = 0; s < M; ++s) {
    const size_t j = std::min(L - 1, static_cast<size_t>((double(s) + 0.5) * double(L) / double(M)));
    first[s + 1] = first[s] + (j + 1 < L ? tree.leaf_begin(j + 1) : n) - tree.leaf_begin(j);
  }
  rows.resize(first[M]);
  score.assign(first[M], 0.0);
  const size_t K = k + 1, kq = k + 1;
  parallel_for(M, nw, 8, [&](size_t lo, size_t hi) {
    LeafTree::Batch b;
    std::vector<uint32_t> nb(K);
    std::vector<double> o(K), uu(K), vv(K), res(K), sorted(K), c1(K + 1), c2(K + 1);
    std::vector<size_t> order(K);
    for (size_t s = lo; s < hi; ++s) {
      const size_t j = std::min(L - 1, static_cast<size_t>((double(s) + 0.5) * double(L) / double(M)));
      tree.search_leaf(j, kq, b);
      for (size_t lane = 0; lane < b.m; ++lane) {
        const size_t out = first[s] + lane;
        const size_t i = id[tree.leaf_begin(j) + lane];
        rows[out] = static_cast<int64_t>(i);
        const uint32_t* pos = b.pos(lane);
        nb[0] = static_cast<uint32_t>(i);
        size_t t = 1;
        for (size_t r = 0; r < kq && t < K; ++r)
          if (id[pos[r]] != i) nb[t++] = id[pos[r]];
        if (t < K) continue;  // fewer than k others (duplicates of i fill the tree)
        const double nx = N[3 * i], ny = N[3 * i + 1], nz = N[3 * i + 2];
        // tangent frame: u = n x h with h = x (or y where n is near x), v = n x u
        const double hx = std::fabs(nx) < 0.9 ? 1.0 : 0.0, hy = 1.0 - hx;
        double ux = -nz * hy, uy = nz * hx, uz = nx * hy - ny * hx;
        const double ul = std::sqrt(ux * ux + uy * uy + uz * uz);
        ux /= ul, uy /= ul, uz /= ul;
        const double vx = ny * uz - nz * uy, vy = nz * ux - nx * uz, vz = nx * uy - ny * ux;
        const double px = P[3 * i], py = P[3 * i + 1], pz = P[3 * i + 2];
        const float* pl = P + 3 * size_t(nb[K - 1]);
        const double r = std::sqrt((pl[0] - px) * (pl[0] - px) + (pl[1] - py) * (pl[1] - py) + (pl[2] - pz) * (pl[2] - pz));
        const double scale = std::max(r, 1e-30);
        double A[6][6] = {}, rhs[6] = {};
        for (size_t q = 0; q < K; ++q) {
          const float* pj = P + 3 * size_t(nb[q]);
          const double dx = double(pj[0]) - px, dy = double(pj[1]) - py, dz = double(pj[2]) - pz;
          uu[q] = (dx * ux + dy * uy + dz * uz) / scale;
          vv[q] = (dx * vx + dy * vy + dz * vz) / scale;
          o[q] = dx * nx + dy * ny + dz * nz;
          const double f[6] = {1.0, uu[q], vv[q], uu[q] * uu[q], uu[q] * vv[q], vv[q] * vv[q]};
          for (int a = 0; a < 6; ++a) {
            rhs[a] += f[a] * o[q];
            for (int c = 0; c <= a; ++c) A[a][c] += f[a] * f[c];
          }
        }
        // Cholesky of the (regularised) normal equations, then the two triangular solves
        double Lm[6][6] = {};
        bool ok = true;
        for (int a = 0; a < 6 && ok; ++a) {
          for (int c = 0; c <= a; ++c) {
            double sum = A[a][c] + (a == c ? 1e-9 : 0.0);
            for (int e = 0; e < c; ++e) sum -= Lm[a][e] * Lm[c][e];
            if (a == c) {
              if (!(sum > 0)) ok = false;
              else Lm[a][a] = std::sqrt(sum);
            } else {
              Lm[a][c] = sum / Lm[c][c];
            }
          }
        }
        if (!ok) continue;
        double y[6], coef[6];
        for (int a = 0; a < 6; ++a) {
          double sum = rhs[a];
          for (int e = 0; e < a; ++e) sum -= Lm[a][e] * y[e];
          y[a] = sum / Lm[a][a];
        }
        for (int a = 5; a >= 0; --a) {
          double sum = y[a];
          for (int e = a + 1; e < 6; ++e) sum -= Lm[e][a] * coef[e];
          coef[a] = sum / Lm[a][a];
        }
        for (size_t q = 0; q < K; ++q)
          res[q] = o[q] - (coef[0] + coef[1] * uu[q] + coef[2] * vv[q] + coef[3] * uu[q] * uu[q] +
                           coef[4] * uu[q] * vv[q] + coef[5] * vv[q] * vv[q]);
        for (size_t q = 0; q < K; ++q) order[q] = q;
        std::stable_sort(order.begin(), order.end(), [&](size_t a, size_t c) { return res[a] < res[c]; });
        c1[0] = c2[0] = 0;
        size_t self_rank = 0;
        for (size_t q = 0; q < K; ++q) {
          sorted[q] = res[order[q]];
          if (order[q] == 0) self_rank = q;
          c1[q + 1] = c1[q] + sorted[q];
          c2[q + 1] = c2[q] + sorted[q] * sorted[q];
        }
        double best_ss = std::numeric_limits<double>::infinity(), best_sep = 0;
        size_t cut = 0;
        for (size_t c = kWallMinGroup; c + kWallMinGroup <= K; ++c) {
          const double ml = c1[c] / double(c), mr = (c1[K] - c1[c]) / double(K - c);
          const double ss = (c2[c] - double(c) * ml * ml) + (c2[K] - c2[c] - double(K - c) * mr * mr);
          if (ss < best_ss) {
            best_ss = ss;
            best_sep = mr - ml;
            cut = c;
          }
        }
        if (cut == 0 || !(best_sep >= min_separation * r)) continue;
        const bool self_low = self_rank < cut;
        size_t far = 0, parallel = 0;
        for (size_t q = 0; q < K; ++q) {
          if ((q < cut) == self_low) continue;  // sorted position q in the point's own group
          const float* nj = N + 3 * size_t(nb[order[q]]);
          ++far;
          parallel += std::fabs(nx * nj[0] + ny * nj[1] + nz * nj[2]) >= kWallParallel;
        }
        if (2 * parallel < far) continue;
        score[out] = best_sep / std::sqrt(std::max(best_ss / double(K - 2), 1e-300));
      }
    }
  });
}

// The bimodality probes orient_mst(thin_walls) runs on its graph's tree (info
// "bimodality_rows", "bimodality"): ~150 leaves, about 1800 points, a few ms at any size.
constexpr size_t kProbeLeaves = 150;
constexpr size_t kProbeK = 48;
constexpr double kProbeSeparation = 0.15;

// Symmetrised graph: edge {i, j} for j in knn(i), kept once -- by the smaller
// index when the relation is mutual, else by the point that lists the other.
// Edges come out in a deterministic order (by i, then neighbour rank).
// The median over every stride-th graph edge (about `sample` of them) of how far its chord d
// leaves the two ends' tangent planes, max(|n_a . d|, |n_b . d|) / |d| (sne.dipole.chord_ratio):
// ~0 on clean smooth sheets, ~0.6 where noise dominates the normals at the graph's scale.
constexpr size_t kChordSampleEdges = 20000;
double median_edge_chord(const Graph& g, const float* P, const float* N, size_t sample) {
  const size_t e_all = g.a.size();
  if (e_all == 0) return 0.0;
  const size_t stride = std::max<size_t>(1, e_all / sample);
  std::vector<float> r;
  r.reserve(e_all / stride + 1);
  for (size_t e = 0; e < e_all; e += stride) {
    const float *pa = P + 3 * size_t(g.a[e]), *pb = P + 3 * size_t(g.b[e]);
    const float *na = N + 3 * size_t(g.a[e]), *nb = N + 3 * size_t(g.b[e]);
    const float d[3] = {pb[0] - pa[0], pb[1] - pa[1], pb[2] - pa[2]};
    const float len = std::sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]);
    const float off = std::max(std::fabs(na[0] * d[0] + na[1] * d[1] + na[2] * d[2]),
                               std::fabs(nb[0] * d[0] + nb[1] * d[1] + nb[2] * d[2]));
    r.push_back(len > 0 ? off / len : 0.0f);
  }
  std::nth_element(r.begin(), r.begin() + r.size() / 2, r.end());
  return r[r.size() / 2];
}

Graph build_graph(const float* p, const float* nr, size_t n, size_t k, int nw, bool walls = false,
                  double wall_z = kWallMinZ) {
  std::vector<uint32_t> nb;
  std::vector<float> wall, side, side_radius;
  std::vector<int64_t> probe_rows;
  std::vector<double> probe_score;
  if (walls) {  // the wall test looks at up to kWallFar neighbours (or k, if more); the graph at k
    const size_t kw = std::min(std::max(k, kWallFar), n - 1);
    const LeafTree tree(p, n, nw);
    std::vector<uint32_t> wide = knn_rows(tree, n, kw, nw);
    if (n > kProbeK) wall_bimodality(tree, p, nr, n, kProbeLeaves, kProbeK, kProbeSeparation, nw, probe_rows, probe_score);
    wall = wall_thresholds(p, nr, n, kw, wide, nw, wall_z);
    // Only where the test found walls (the rule runs in walled components only); hints
    // from a sample come later, and their components' walls are too thick for the rule.
    if (std::any_of(wall.begin(), wall.end(), [](float t) { return !std::isnan(t); }))
      side = centroid_sides(p, nr, n, kw, wide, nw, side_radius);
    nb.resize(n * k);
    for (size_t i = 0; i < n; ++i) std::copy_n(&wide[i * kw], k, &nb[i * k]);
  } else {
    nb = knn_rows(p, n, k, nw);
  }
  std::vector<uint8_t> keep(n * k);
  std::vector<size_t> count(n + 1, 0);
  parallel_for(n, nw, 2048, [&](size_t lo, size_t hi) {
    for (size_t i = lo; i < hi; ++i) {
      size_t c = 0;
      for (size_t t = 0; t < k; ++t) {
        const uint32_t j = nb[i * k + t];
        bool kept = true;
        if (j < i) {  // mutual edges are kept by the smaller index
          const uint32_t* row = &nb[static_cast<size_t>(j) * k];
          for (size_t s = 0; s < k; ++s)
            if (row[s] == i) {
              kept = false;
              break;
            }
        }
        if (j == i) kept = false;  // only when all k+1 nearest are duplicates of i
        keep[i * k + t] = kept;
        c += kept;
      }
      count[i + 1] = c;
    }
  });
  for (size_t i = 0; i < n; ++i) count[i + 1] += count[i];
  const size_t E = count[n];
  Graph g;
  {
    std::vector<float> rk(n);
    for (size_t i = 0; i < n; ++i) {
      const size_t j = nb[i * k + k - 1];
      const float dx = p[3 * i] - p[3 * j], dy = p[3 * i + 1] - p[3 * j + 1], dz = p[3 * i + 2] - p[3 * j + 2];
      rk[i] = dx * dx + dy * dy + dz * dz;
    }
    std::vector<float> sorted(rk);
    std::nth_element(sorted.begin(), sorted.begin() + n / 2, sorted.end());
    g.median_knn_radius = std::sqrt(sorted[n / 2]);
    const float reach2 = kInlierReach * kInlierReach * sorted[n / 2];
    bool any = false;
    for (size_t i = 0; i < n; ++i) {
      if (!(rk[i] <= reach2)) continue;
      for (int d = 0; d < 3; ++d) {
        const float v = p[3 * i + d];
        if (!any || v < g.inlier_lo[d]) g.inlier_lo[d] = v;
        if (!any || v > g.inlier_hi[d]) g.inlier_hi[d] = v;
      }
      any = true;
    }
    g.knn_sq = std::move(rk);
  }
  g.wall = std::move(wall);
  g.centroid_side = std::move(side);
  g.centroid_radius = std::move(side_radius);
  g.probe_rows = std::move(probe_rows);
  g.probe_score = std::move(probe_score);
  g.a.resize(E);
  g.b.resize(E);
  g.cost.resize(E);
  g.length.resize(E);
  parallel_for(n, nw, 2048, [&](size_t lo, size_t hi) {
    for (size_t i = lo; i < hi; ++i) {
      size_t e = count[i];
      for (size_t t = 0; t < k; ++t) {
        if (!keep[i * k + t]) continue;
        const uint32_t j = nb[i * k + t];
        const float* ni = nr + 3 * i;
        const float* nj = nr + 3 * static_cast<size_t>(j);
        const float dot = ni[0] * nj[0] + ni[1] * nj[1] + ni[2] * nj[2];
        const float dx = p[3 * i] - p[3 * j], dy = p[3 * i + 1] - p[3 * j + 1], dz = p[3 * i + 2] - p[3 * j + 2];
        g.a[e] = static_cast<uint32_t>(i);
        g.b[e] = j;
        g.cost[e] = std::max(0.0f, 1.0f - std::fabs(dot));
        g.length[e] = std::sqrt(dx * dx + dy * dy + dz * dz);
        ++e;
      }
    }
  });
  double sum = 0;
  for (float d : g.length) sum += d;
  g.mean_length = E > 0 ? sum / static_cast<double>(E) : 0.0;
  return g;
}

// The edge costs 1 - |n_a . n_b| + distance_weight * length / mean(length).
std::vector<float> blended_costs(const Graph& g, float distance_weight) {
  std::vector<float> cost(g.cost);
  if (distance_weight > 0 && g.mean_length > 0) {
    const float f = static_cast<float>(distance_weight / g.mean_length);
    for (size_t e = 0; e < cost.size(); ++e) cost[e] += f * g.length[e];
  }
  return cost;
}

// Edge indices sorted by cost ascending, ties by edge index: LSD radix sort on
// the float bit patterns (costs are >= 0, so their bits order like the values), 8 bits a
// pass. With nw > 1 threads each pass is split into nw contiguous blocks, each counted and
// scattered by one thread at offsets from a (digit, block) prefix: the same stable order.
std::vector<uint32_t> sort_edges(const std::vector<float>& cost, int nw) {
  const size_t E = cost.size();
  const size_t T = nw > 1 && E >= (size_t(1) << 16) ? size_t(nw) : 1;
  auto first = [&](size_t b) { return b * E / T; };
  std::vector<uint32_t> key(E), idx(E), key2(E), idx2(E);
  parallel_for(T, nw, 1, [&](size_t lo, size_t hi) {
    for (size_t b = lo; b < hi; ++b)
      for (size_t e = first(b); e < first(b + 1); ++e) {
        std::memcpy(&key[e], &cost[e], 4);
        idx[e] = static_cast<uint32_t>(e);
      }
  });
  std::vector<size_t> hist(T * 256);
  for (int pass = 0; pass < 4; ++pass) {
    const int shift = 8 * pass;
    std::fill(hist.begin(), hist.end(), size_t(0));
    parallel_for(T, nw, 1, [&](size_t lo, size_t hi) {
      for (size_t b = lo; b < hi; ++b) {
        size_t* h = &hist[b * 256];
        for (size_t e = first(b); e < first(b + 1); ++e) ++h[(key[e] >> shift) & 0xFF];
      }
    });
    size_t zeros = 0;
    for (size_t b = 0; b < T; ++b) zeros += hist[b * 256];
    if (zeros == E && pass > 0) continue;  // all zero in this byte: order unchanged
    size_t run = 0;
    for (size_t d = 0; d < 256; ++d)
      for (size_t b = 0; b < T; ++b) {
        const size_t c = hist[b * 256 + d];
        hist[b * 256 + d] = run;
        run += c;
      }
    parallel_for(T, nw, 1, [&](size_t lo, size_t hi) {
      for (size_t b = lo; b < hi; ++b) {
        size_t* h = &hist[b * 256];
        for (size_t e = first(b); e < first(b + 1); ++e) {
          const size_t pos = h[(key[e] >> shift) & 0xFF]++;
          key2[pos] = key[e];
          idx2[pos] = idx[e];
        }
      }
    });
    key.swap(key2);
    idx.swap(idx2);
  }
  return idx;
}


// Kruskal's scan over the candidate edges s = 0 .. m-1 (graph edge edge_of(s), cost bits
// key[s]) in `order` (by key, then s: sort_edges), joining `uf` until `limit` have joined (a
// spanning forest needs no more); on_tree(e, a, b) gets each tree edge, in that order.
// Two things keep the cache misses down at 1M points (~6M edges, in cost order, so all over
// memory), where the plain loop took 30-50x its 100k time:
//  * endpoints are gathered a chunk at a time before the union-find loop runs over them
//    (independent loads the CPU overlaps, where inside the loop they queued behind the
//    finds), and the finds' first loads are prefetched a few edges ahead;
//  * once, after the cheaper half (filter-Kruskal's idea), the other half's edges whose ends
//    are joined already are struck in one pass in the graph's own order, where the ends lie
//    near each other in memory; most of them are (a forest keeps ~1 edge of 6), and Kruskal
//    would only have rejected them. The tree, and the order of its edges, are the same.
template <class EdgeOf, class OnTree>
void kruskal_scan(const Graph& g, const std::vector<float>& key, const std::vector<uint32_t>& order, EdgeOf edge_of,
                  UnionFind& uf, size_t limit, OnTree on_tree) {
  constexpr size_t kChunk = 4096, kAhead = 8, kFilterMin = 1 << 16;
  const size_t m = order.size();
  std::vector<uint32_t> ce(kChunk), ca(kChunk), cb(kChunk);
  std::vector<uint8_t> live;  // after the filter: per candidate, not joined by the first half
  size_t joined = 0;
  auto scan = [&](size_t r_begin, size_t r_end) {
    for (size_t r0 = r_begin; r0 < r_end && joined < limit; r0 += kChunk) {
      const size_t len = std::min(kChunk, r_end - r0);
      size_t c = 0;
      for (size_t t = 0; t < len; ++t) {
        const uint32_t s = order[r0 + t];
        if (!live.empty() && !live[s]) continue;
        const uint32_t e = edge_of(s);
        ce[c] = e;
        ca[c] = g.a[e];
        cb[c] = g.b[e];
        ++c;
      }
      for (size_t t = 0; t < c && joined < limit; ++t) {
        if (t + kAhead < c) {
          prefetch(&uf.parent[ca[t + kAhead]]);
          prefetch(&uf.parent[cb[t + kAhead]]);
        }
        if (uf.unite(ca[t], cb[t])) {
          ++joined;
          on_tree(ce[t], ca[t], cb[t]);
        }
      }
    }
  };
  const size_t half = m >= kFilterMin ? m / 2 : m;
  scan(0, half);
  if (half < m && joined < limit) {
    // The second half is every candidate after order[half] in (key, s) order.
    uint32_t kh;
    std::memcpy(&kh, &key[order[half]], 4);
    const uint32_t sh = order[half];
    live.assign(m, 0);
    for (size_t s = 0; s < m; ++s) {
      uint32_t ks;
      std::memcpy(&ks, &key[s], 4);
      if (ks < kh || (ks == kh && s < sh)) continue;  // in the first half: scanned already
      const uint32_t e = edge_of(s);
      live[s] = uf.find(g.a[e]) != uf.find(g.b[e]);
    }
    scan(half, m);
  }
}


py::tuple orient_graph(const farray& pts, const farray& nrm, size_t k, float distance_weight, int workers) {
  check_cloud(pts, nrm);
  const size_t n = static_cast<size_t>(pts.shape(0));
  if (k < 1 || k >= n) throw std::invalid_argument("k must be in [1, n_points - 1], got " + std::to_string(k));
  if (!(distance_weight >= 0)) throw std::invalid_argument("distance_weight must be >= 0");
  require_coordinates(pts.data(), n, "points");
  const int nw = resolve_workers(workers);
  Graph g;
  {
    py::gil_scoped_release release;
    g = build_graph(pts.data(), nrm.data(), n, k, nw);
    g.cost = blended_costs(g, distance_weight);
  }
  const size_t E = g.cost.size();
  py::array_t<int64_t> edges({static_cast<py::ssize_t>(E), py::ssize_t(2)});
  py::array_t<float> cost(static_cast<py::ssize_t>(E));
  int64_t* ep = edges.mutable_data();
  for (size_t e = 0; e < E; ++e) {
    ep[2 * e] = g.a[e];
    ep[2 * e + 1] = g.b[e];
  }
  std::memcpy(cost.mutable_data(), g.cost.data(), E * sizeof(float));
  return py::make_tuple(edges, cost);
}

// Per component, the sum over its graph edges whose oriented normals disagree
// (o_a . o_b < 0) of |o_a . o_b|: how much of the k-NN graph an orientation contradicts.
// A component's global sign does not change it. Edges across a thin wall (`skip`, may be
// empty) are left out: there the two sides' normals should point apart.
void disagreement(const Graph& g, const float* o, const int64_t* label, const std::vector<uint8_t>& skip,
                  double* out, size_t n_components) {
  std::fill(out, out + n_components, 0.0);
  for (size_t e = 0; e < g.a.size(); ++e) {
    if (!skip.empty() && skip[e]) continue;
    const float* oa = o + 3 * size_t(g.a[e]);
    const float* ob = o + 3 * size_t(g.b[e]);
    const float d = oa[0] * ob[0] + oa[1] * ob[1] + oa[2] * ob[2];
    if (d < 0) out[size_t(label[g.a[e]])] -= d;
  }
}

py::tuple orient_mst(const farray& pts, const farray& nrm, size_t k, const std::vector<float>& distance_weights,
                     int workers, bool thin_walls, std::optional<farray> wall_hint, double wall_z) {
  check_cloud(pts, nrm);
  const size_t n = static_cast<size_t>(pts.shape(0));
  if (wall_hint) require_shape(*wall_hint, "wall_hint", {static_cast<py::ssize_t>(n)});
  const float* hint = wall_hint && thin_walls ? wall_hint->data() : nullptr;
  if (k < 1 || (n > 1 && k >= n)) throw std::invalid_argument("k must be in [1, n_points - 1], got " + std::to_string(k));
  if (distance_weights.empty()) throw std::invalid_argument("distance_weights must not be empty");
  if (!(wall_z > 0) || !std::isfinite(wall_z)) throw std::invalid_argument("wall_z must be finite and > 0");
  for (const float w : distance_weights)
    if (!(w >= 0) || !std::isfinite(w)) throw std::invalid_argument("distance_weights must be finite and >= 0");
  const size_t W = distance_weights.size();
  require_coordinates(pts.data(), n, "points");
  const int nw = resolve_workers(workers);
  const float* P = pts.data();
  const float* N = nrm.data();
  py::array_t<float> out({static_cast<py::ssize_t>(n), py::ssize_t(3)});
  py::array_t<float> conf(static_cast<py::ssize_t>(n));
  py::array_t<int64_t> label(static_cast<py::ssize_t>(n));
  py::array_t<int64_t> parent(static_cast<py::ssize_t>(n));
  py::array_t<float> knn_sq(static_cast<py::ssize_t>(n));
  float* op = out.mutable_data();
  float* cp = conf.mutable_data();
  int64_t* lp = label.mutable_data();
  int64_t* pp = parent.mutable_data();
  size_t n_edges = 0, n_components = 0, n_tree = 0, n_wall = 0, n_anchors = 0, n_crossing = 0;
  size_t n_centroid_flips = 0;
  std::vector<int64_t> centroid_components;
  uint64_t find_steps = 0, bfs_visits = 0;
  double tree_cost = 0;
  float median_knn_radius = 0;
  double median_chord = 0;
  float inlier_lo[3] = {P[0], P[1], P[2]}, inlier_hi[3] = {P[0], P[1], P[2]};
  std::vector<int64_t> wall_components;
  std::vector<int64_t> probe_rows;  // thin walls: the bimodality probes (wall_bimodality)
  std::vector<double> probe_score;
  std::vector<int64_t> choice;    // per component, the index of the weight whose tree it kept
  std::vector<double> contradiction;  // (W, C) disagreement() of each weight's orientation
  std::vector<float> first;  // the first weight's orientation, kept where walled components chose another
  // Per point: 0 no wall point, 1 found by this test, 2 taken from wall_hint.
  py::array_t<uint8_t> wall_source(thin_walls ? static_cast<py::ssize_t>(n) : py::ssize_t(0));
  uint8_t* ws = wall_source.mutable_data();
  if (thin_walls) std::fill(ws, ws + n, uint8_t(0));
  {
    py::gil_scoped_release release;
    Graph g;
    if (n > 1) {
      g = build_graph(P, N, n, k, nw, thin_walls, wall_z);
      if (thin_walls) {
        for (size_t i = 0; i < n; ++i) {
          ws[i] = std::isnan(g.wall[i]) ? 0 : 1;
          // wall points found elsewhere (on a sample of a large cloud) where this test found none
          if (hint && !ws[i] && std::isfinite(hint[i]) && hint[i] != 0.0f) {
            g.wall[i] = hint[i];
            ws[i] = 2;
          }
        }
      }
      std::copy(g.inlier_lo, g.inlier_lo + 3, inlier_lo);
      std::copy(g.inlier_hi, g.inlier_hi + 3, inlier_hi);
    }
    n_edges = g.cost.size();
    probe_rows = std::move(g.probe_rows);
    probe_score = std::move(g.probe_score);
    median_knn_radius = g.median_knn_radius;
    median_chord = median_edge_chord(g, P, N, kChordSampleEdges);
    if (n > 1) std::copy(g.knn_sq.begin(), g.knn_sq.end(), knn_sq.mutable_data());
    else if (n == 1) knn_sq.mutable_data()[0] = 0.0f;
    // Components of the graph (each weight's forest spans the same ones), labelled in
    // order of their lowest point index.
    {
      UnionFind uf(n);
      for (size_t e = 0; e < n_edges; ++e) uf.unite(g.a[e], g.b[e]);
      std::vector<int64_t> comp_of_root(n, -1);
      for (size_t i = 0; i < n; ++i) {
        const uint32_t r = uf.find(static_cast<uint32_t>(i));
        if (comp_of_root[r] < 0) comp_of_root[r] = static_cast<int64_t>(n_components++);
        lp[i] = comp_of_root[r];
      }
      find_steps = uf.steps;
    }
    // Wall mode, per component: the rules apply where enough points are wall points.
    std::vector<uint8_t> walled(n_components, 0);
    if (thin_walls && n > 1) {
      std::vector<size_t> csize(n_components, 0), cwall(n_components, 0);
      for (size_t i = 0; i < n; ++i) {
        ++csize[size_t(lp[i])];
        cwall[size_t(lp[i])] += !std::isnan(g.wall[i]);
      }
      for (size_t c = 0; c < n_components; ++c) {
        n_wall += cwall[c];
        if (cwall[c] >= kWallMinPoints && double(cwall[c]) >= kWallMinShare * double(csize[c])) {
          walled[c] = 1;
          wall_components.push_back(static_cast<int64_t>(c));
        }
      }
    }
    // The walled components' trees are built from their own edges: crossing (a wall point
    // sees the other end on its far side) and vouched for (a wall point at either end, the
    // two not contradicting); unvouched edges cost 1 more, contradicted ones 3 more. The
    // other components' trees from theirs, at the plain cost.
    std::vector<uint32_t> sub, plain;  // edges of walled / other components
    std::vector<float> penalty;
    std::vector<uint8_t> across;  // per graph edge: crosses a thin wall (walled components only)
    size_t plain_points = 0, plain_components = 0;
    if (!wall_components.empty()) {
      for (size_t e = 0; e < n_edges; ++e)
        (walled[size_t(lp[g.a[e]])] ? sub : plain).push_back(static_cast<uint32_t>(e));
      penalty.assign(sub.size(), 0.0f);
      across.assign(n_edges, 0);
      const std::vector<float>& Wt = g.wall;
      parallel_for(sub.size(), nw, 4096, [&](size_t lo, size_t hi) {
        for (size_t s = lo; s < hi; ++s) {
          const uint32_t e = sub[s], a = g.a[e], b = g.b[e];
          const float *pa = P + 3 * size_t(a), *pb = P + 3 * size_t(b);
          const float *na = N + 3 * size_t(a), *nb = N + 3 * size_t(b);
          const float d[3] = {pb[0] - pa[0], pb[1] - pa[1], pb[2] - pa[2]};
          const bool wa = !std::isnan(Wt[a]), wb = !std::isnan(Wt[b]);
          // b seen from a, and a seen from b
          const bool far_a = wa && beyond(na[0] * d[0] + na[1] * d[1] + na[2] * d[2], Wt[a]);
          const bool far_b = wb && beyond(-(nb[0] * d[0] + nb[1] * d[1] + nb[2] * d[2]), Wt[b]);
          if (wa && wb && far_a != far_b) penalty[s] = 3.0f;
          else if (!(wa || wb)) penalty[s] = 1.0f;
          else across[e] = far_a || far_b;
        }
      });
      for (uint8_t c : across) n_crossing += c;
      for (size_t i = 0; i < n; ++i)
        if (walled[size_t(lp[i])]) {
          if (!std::isnan(g.wall[i])) ++n_anchors;
        } else {
          ++plain_points;
        }
      for (size_t c = 0; c < n_components; ++c) plain_components += !walled[c];
    } else {
      plain_points = n;
      plain_components = n_components;
    }
    const std::vector<float>& wall = g.wall;
    const std::vector<float>& side = g.centroid_side;
    const std::vector<float>& side_radius = g.centroid_radius;
    // The centroid rule (kCentroidSide), per walled component whose walls are thin at the
    // centroid's scale.
    std::vector<uint8_t> rule(n_components, 0);
    if (n_anchors > 0 && !side.empty()) {
      std::vector<std::vector<float>> thin(n_components);
      for (size_t i = 0; i < n; ++i)
        if (walled[size_t(lp[i])] && !std::isnan(wall[i]) && side_radius[i] > 0)
          thin[size_t(lp[i])].push_back(std::fabs(wall[i]) / side_radius[i]);
      for (size_t c = 0; c < n_components; ++c) {
        auto& v = thin[c];
        if (v.empty()) continue;
        std::nth_element(v.begin(), v.begin() + v.size() / 2, v.end());
        rule[c] = v[v.size() / 2] < kCentroidThin;
        if (rule[c]) centroid_components.push_back(static_cast<int64_t>(c));
      }
    }
    // Seed candidates: per component, argmin/argmax along x, y, z.
    std::vector<std::array<uint32_t, 6>> ext(n_components);
    {
      std::vector<uint8_t> seen(n_components, 0);
      for (size_t i = 0; i < n; ++i) {
        const size_t c = static_cast<size_t>(lp[i]);
        auto& e = ext[c];
        if (!seen[c]) {
          seen[c] = 1;
          e.fill(static_cast<uint32_t>(i));
          continue;
        }
        for (int d = 0; d < 3; ++d) {
          if (P[3 * i + d] < P[3 * size_t(e[2 * d]) + d]) e[2 * d] = static_cast<uint32_t>(i);
          if (P[3 * i + d] > P[3 * size_t(e[2 * d + 1]) + d]) e[2 * d + 1] = static_cast<uint32_t>(i);
        }
      }
    }
    std::vector<size_t> cstart(n_components + 1, 0);
    for (size_t i = 0; i < n; ++i) ++cstart[size_t(lp[i]) + 1];
    for (size_t c = 0; c < n_components; ++c) cstart[c + 1] += cstart[c];
    std::vector<uint32_t> members(n);
    {
      std::vector<size_t> fill(cstart.begin(), cstart.end() - 1);
      for (size_t i = 0; i < n; ++i) members[fill[size_t(lp[i])]++] = static_cast<uint32_t>(i);
    }

    // One weight's forest and its signs, into (o, cf, par); per component, the tree's
    // cost and the centroid rule's flips.
    // Runs for different weights share only read-only state, so they may run concurrently.
    struct RunStats {
      uint64_t find_steps = 0, bfs_visits = 0;
      size_t n_tree = 0;
    };
    // Each weight's costs and Kruskal orders, sorted one weight at a time with every thread
    // before the forests run concurrently: two sorts at once had both sets of radix buffers
    // (16 bytes an edge each) alive together.
    struct Sorted {
      std::vector<float> blended, pc, sc;  // the weight's costs (w > 0); walled: plain / walled edges' keys
      std::vector<uint32_t> plain_order, sub_order;
    };
    auto presort = [&](float weight, Sorted& s) {
      if (weight > 0) s.blended = blended_costs(g, weight);
      const std::vector<float>& cost = weight > 0 ? s.blended : g.cost;
      if (wall_components.empty()) {
        s.plain_order = sort_edges(cost, nw);
        return;
      }
      s.pc.resize(plain.size());
      for (size_t r = 0; r < plain.size(); ++r) s.pc[r] = cost[plain[r]];
      s.plain_order = sort_edges(s.pc, nw);
      s.sc.resize(sub.size());
      for (size_t r = 0; r < sub.size(); ++r) s.sc[r] = cost[sub[r]] + penalty[r];
      s.sub_order = sort_edges(s.sc, nw);
    };
    auto orient_at = [&](float weight, Sorted& sorted, float* o, float* cf, int64_t* par,
                         std::vector<double>& comp_cost, std::vector<size_t>& comp_flips, RunStats& stats) {
      const std::vector<float>& cost = weight > 0 ? sorted.blended : g.cost;
      std::vector<uint32_t> members_run(members);  // the vote's partial sorts reorder it
      std::fill(comp_cost.begin(), comp_cost.end(), 0.0);
      std::fill(comp_flips.begin(), comp_flips.end(), size_t(0));
      // Kruskal: tree edges kept as an adjacency list (CSR built afterwards).
      // Node n is the virtual root of the wall points (wall mode only).
      std::vector<uint32_t> ta, tb;
      std::vector<uint8_t> tflip;  // tree edge crosses a wall: the signs propagate flipped
      ta.reserve(n);
      tb.reserve(n);
      tflip.reserve(n);
      {
        const size_t target = plain_points - plain_components;
        const std::vector<float>& key = wall_components.empty() ? cost : sorted.pc;
        const std::vector<uint32_t>& order = sorted.plain_order;
        UnionFind uf(n);
        kruskal_scan(
            g, key, order, [&](uint32_t s) { return wall_components.empty() ? s : plain[s]; }, uf, target,
            [&](uint32_t e, uint32_t a, uint32_t b) {
              ta.push_back(a);
              tb.push_back(b);
              comp_cost[size_t(lp[a])] += cost[e];
            });
        stats.find_steps += uf.steps;
      }
      tflip.assign(ta.size(), 0);
      if (!wall_components.empty()) {
        UnionFind uf2(n + 1);
        for (size_t i = 0; i < n; ++i)  // the wall points hang from the root first
          if (walled[size_t(lp[i])] && !std::isnan(wall[i])) {
            uf2.unite(static_cast<uint32_t>(n), static_cast<uint32_t>(i));
            ta.push_back(static_cast<uint32_t>(n));
            tb.push_back(static_cast<uint32_t>(i));
            tflip.push_back(0);
          }
        kruskal_scan(
            g, sorted.sc, sorted.sub_order, [&](uint32_t s) { return sub[s]; }, uf2, n,
            [&](uint32_t e, uint32_t a, uint32_t b) {
              ta.push_back(a);
              tb.push_back(b);
              tflip.push_back(across[e]);
              comp_cost[size_t(lp[a])] += cost[e];
            });
        stats.find_steps += uf2.steps;
      }
      const size_t n_tree = ta.size();
      stats.n_tree = n_tree;
      const size_t nodes = n + 1;
      std::vector<uint32_t> start(nodes + 1, 0), adj(2 * n_tree);
      std::vector<uint8_t> aflip(2 * n_tree);
      for (size_t t = 0; t < n_tree; ++t) {
        ++start[ta[t] + 1];
        ++start[tb[t] + 1];
      }
      for (size_t i = 0; i < nodes; ++i) start[i + 1] += start[i];
      {
        std::vector<uint32_t> fill(start.begin(), start.end() - 1);
        for (size_t t = 0; t < n_tree; ++t) {
          aflip[fill[ta[t]]] = tflip[t];
          adj[fill[ta[t]]++] = tb[t];
          aflip[fill[tb[t]]] = tflip[t];
          adj[fill[tb[t]]++] = ta[t];
        }
      }
      std::vector<uint8_t> done(n, 0);
      std::vector<uint32_t> queue;
      queue.reserve(n);
      // Breadth-first from the queue's head; each sign from the parent's (flipped across a wall).
      auto propagate = [&]() {
        for (size_t h = 0; h < queue.size(); ++h) {
          const uint32_t u = queue[h];
          ++stats.bfs_visits;
          const float* nu = o + 3 * size_t(u);
          for (uint32_t t = start[u]; t < start[u + 1]; ++t) {
            const uint32_t v = adj[t];
            if (v >= n || done[v]) continue;
            done[v] = 1;
            const float* nv = N + 3 * size_t(v);
            const float dot = nu[0] * nv[0] + nu[1] * nv[1] + nu[2] * nv[2];
            const float s = (dot < 0) != (aflip[t] != 0) ? -1.0f : 1.0f;
            for (int d = 0; d < 3; ++d) o[3 * size_t(v) + d] = s * nv[d];
            cf[v] = std::fabs(dot);
            par[v] = u;
            queue.push_back(v);
          }
        }
      };
      if (n_anchors > 0) {  // walled components: the wall points' signs are known
        queue.clear();
        for (uint32_t t = start[n]; t < start[n + 1]; ++t) {
          const uint32_t v = adj[t];
          const float s = wall[v] > 0 ? -1.0f : 1.0f;  // outward: away from the wall's other side
          for (int d = 0; d < 3; ++d) o[3 * size_t(v) + d] = s * N[3 * size_t(v) + d];
          cf[v] = 1.0f;
          par[v] = -1;
          done[v] = 1;
          queue.push_back(v);
        }
        propagate();
        // The centroid rule for the other points of those components: the tree's parent
        // stays; the confidence becomes 2 x the centroid's offset ratio.
        for (size_t i = 0; i < n; ++i) {
          if (!rule[size_t(lp[i])] || !std::isnan(wall[i])) continue;
          const float r = side[i];
          if (!(std::fabs(r) > kCentroidSide)) continue;
          const float* ni = N + 3 * i;
          float* oi = o + 3 * i;
          const bool along = oi[0] * ni[0] + oi[1] * ni[1] + oi[2] * ni[2] > 0;
          if (along != (r > 0)) {  // r > 0: away from the centroid is +n
            for (int d = 0; d < 3; ++d) oi[d] = -oi[d];
            ++comp_flips[size_t(lp[i])];
          }
          cf[i] = std::min(1.0f, 2.0f * std::fabs(r));
        }
      }
      for (size_t c = 0; c < n_components; ++c) {
        if (walled[c]) continue;
        uint32_t seed = ext[c][0];
        float best = -1, sign = 1;
        for (int s = 0; s < 6; ++s) {
          const uint32_t i = ext[c][s];
          const float v = N[3 * size_t(i) + s / 2] * ((s & 1) ? 1.0f : -1.0f);  // n . outward axis
          if (std::fabs(v) > best) {
            best = std::fabs(v);
            seed = i;
            sign = v < 0 ? -1.0f : 1.0f;
          }
        }
        for (int d = 0; d < 3; ++d) o[3 * size_t(seed) + d] = sign * N[3 * size_t(seed) + d];
        cf[seed] = best;
        par[seed] = -1;
        done[seed] = 1;
        queue.clear();
        queue.push_back(seed);
        propagate();
      }
      // The component's sign: a vote of its most extreme points (2 % per axis direction,
      // each weighted by |n . axis|) rather than the seed alone, so a few outliers (the
      // extremes of a scan) cannot flip a whole component. Walled components keep the
      // sign their wall points gave.
      for (size_t c = 0; c < n_components; ++c) {
        if (walled[c]) continue;
        uint32_t* b = members_run.data() + cstart[c];
        const size_t nc = cstart[c + 1] - cstart[c];
        const size_t m = std::max<size_t>(1, nc / 50);
        double vote = 0;
        for (int s = 0; s < 6; ++s) {
          const int d = s / 2;
          const float dir = (s & 1) ? 1.0f : -1.0f;
          // the m points with the largest dir * coordinate
          std::nth_element(b, b + (m - 1), b + nc, [&](uint32_t x, uint32_t y) {
            const float px = dir * P[3 * size_t(x) + d], py = dir * P[3 * size_t(y) + d];
            return px > py || (px == py && x < y);
          });
          for (size_t t = 0; t < m; ++t) {
            const float v = dir * o[3 * size_t(b[t]) + d];
            vote += v * std::fabs(v);
          }
        }
        if (vote < 0)
          for (size_t t = 0; t < nc; ++t)
            for (int d = 0; d < 3; ++d) o[3 * size_t(b[t]) + d] = -o[3 * size_t(b[t]) + d];
      }
    };

    // Each weight's forest (concurrently, one thread each); per component, the orientation
    // that contradicts the fewest graph edges (ties: the earlier weight). Normal agreement
    // alone (weight 0) wins on noisy shapes; a scan whose views meet at grazing angles, or a
    // part whose PCA normals turn slowly over thin features, orient better when short edges
    // are preferred, and contradict their graph less there (bench/RESULTS.md, Orientation).
    std::vector<std::vector<double>> comp_cost(W, std::vector<double>(n_components));
    std::vector<std::vector<size_t>> comp_flips(W, std::vector<size_t>(n_components));
    std::vector<RunStats> stats(W);
    choice.assign(n_components, 0);
    contradiction.assign(W * n_components, 0.0);
    const size_t runs = n > 1 ? W : n;  // one point: one trivial tree
    std::vector<std::vector<float>> o_w(runs), c_w(runs);
    std::vector<std::vector<int64_t>> p_w(runs);
    for (size_t w = 1; w < runs; ++w) {
      o_w[w].resize(3 * n);
      c_w[w].resize(n);
      p_w[w].resize(n);
    }
    std::vector<Sorted> sorted(runs);
    for (size_t w = 0; w < runs; ++w) presort(distance_weights[w], sorted[w]);
    parallel_for(runs, nw, 1, [&](size_t lo, size_t hi) {
      for (size_t w = lo; w < hi; ++w) {
        float* o = w == 0 ? op : o_w[w].data();
        orient_at(distance_weights[w], sorted[w], o, w == 0 ? cp : c_w[w].data(), w == 0 ? pp : p_w[w].data(),
                  comp_cost[w], comp_flips[w], stats[w]);
        sorted[w] = Sorted();  // its costs and orders are done with
        disagreement(g, o, lp, across, contradiction.data() + w * n_components, n_components);
      }
    });
    for (const RunStats& r : stats) {
      find_steps += r.find_steps;
      bfs_visits += r.bfs_visits;
      n_tree = r.n_tree;  // the same for every weight: spanning forests of one graph
    }
    if (runs > 1) {
      for (size_t c = 0; c < n_components; ++c)
        for (size_t w = 1; w < runs; ++w)
          if (contradiction[w * n_components + c] < contradiction[size_t(choice[c]) * n_components + c])
            choice[c] = static_cast<int64_t>(w);
      // The double-surface check (sne/orient.py) was calibrated on the first weight's wall
      // trees: a distance term keeps a tree on one sheet longer, and so hides seams.
      if (!wall_components.empty()) first.assign(op, op + 3 * n);
      for (size_t i = 0; i < n; ++i) {
        const size_t w = size_t(choice[size_t(lp[i])]);
        if (w == 0) continue;
        std::copy_n(&o_w[w][3 * i], 3, op + 3 * i);
        cp[i] = c_w[w][i];
        pp[i] = p_w[w][i];
      }
    }
    for (size_t c = 0; c < n_components; ++c) {  // the kept trees'
      tree_cost += comp_cost[size_t(choice[c])][c];
      n_centroid_flips += comp_flips[size_t(choice[c])][c];
    }
  }
  py::dict info;
  info["n_edges"] = n_edges;
  info["n_tree_edges"] = n_tree - n_anchors;
  info["n_components"] = n_components;
  info["find_steps"] = find_steps;
  info["bfs_visits"] = bfs_visits;
  info["tree_cost"] = tree_cost;
  info["median_knn_radius"] = median_knn_radius;
  info["median_chord"] = median_chord;
  info["knn_sq_radius"] = knn_sq;
  info["inlier_box"] = py::make_tuple(py::make_tuple(inlier_lo[0], inlier_lo[1], inlier_lo[2]),
                                      py::make_tuple(inlier_hi[0], inlier_hi[1], inlier_hi[2]));
  py::array_t<int64_t> ch(static_cast<py::ssize_t>(choice.size()));
  if (!choice.empty()) std::memcpy(ch.mutable_data(), choice.data(), choice.size() * sizeof(int64_t));
  info["distance_weight_choice"] = ch;
  py::array_t<double> con({static_cast<py::ssize_t>(W), static_cast<py::ssize_t>(n_components)});
  if (!contradiction.empty()) std::memcpy(con.mutable_data(), contradiction.data(), contradiction.size() * sizeof(double));
  info["disagreement"] = con;
  if (thin_walls) {
    info["n_wall_points"] = n_wall;
    info["n_wall_seeds"] = n_anchors;
    info["n_wall_crossings"] = n_crossing;
    info["n_centroid_flips"] = n_centroid_flips;
    info["n_centroid_components"] = centroid_components.size();
    py::array_t<int64_t> wc(static_cast<py::ssize_t>(wall_components.size()));
    if (!wall_components.empty())
      std::memcpy(wc.mutable_data(), wall_components.data(), wall_components.size() * sizeof(int64_t));
    info["wall_components"] = wc;
    info["wall_source"] = wall_source;
    py::array_t<int64_t> pr(static_cast<py::ssize_t>(probe_rows.size()));
    py::array_t<double> ps(static_cast<py::ssize_t>(probe_score.size()));
    std::copy(probe_rows.begin(), probe_rows.end(), pr.mutable_data());
    std::copy(probe_score.begin(), probe_score.end(), ps.mutable_data());
    info["bimodality_rows"] = pr;
    info["bimodality"] = ps;
    bool other = false;
    for (const int64_t c : wall_components) other = other || choice[size_t(c)] != 0;
    if (other) {
      py::array_t<float> fo({static_cast<py::ssize_t>(n), py::ssize_t(3)});
      std::memcpy(fo.mutable_data(), first.data(), 3 * n * sizeof(float));
      info["wall_first_oriented"] = fo;
    }
  }
  return py::make_tuple(out, conf, label, parent, info);
}

py::tuple orient_wall_bimodality(const farray& pts, const farray& nrm, size_t probes, size_t k,
                                 double min_separation, int workers) {
  check_cloud(pts, nrm);
  const size_t n = static_cast<size_t>(pts.shape(0));
  if (k < 2 * kWallMinGroup || k >= n) throw std::invalid_argument("k must be in [6, n_points - 1], got " + std::to_string(k));
  if (probes < 1) throw std::invalid_argument("probes must be >= 1");
  require_coordinates(pts.data(), n, "points");
  const int nw = resolve_workers(workers);
  std::vector<int64_t> rows;
  std::vector<double> score;
  {
    py::gil_scoped_release release;
    LeafTree tree(pts.data(), n, nw);
    wall_bimodality(tree, pts.data(), nrm.data(), n, probes, k, min_separation, nw, rows, score);
  }
  py::array_t<int64_t> r_out(static_cast<py::ssize_t>(rows.size()));
  py::array_t<double> z_out(static_cast<py::ssize_t>(rows.size()));
  std::copy(rows.begin(), rows.end(), r_out.mutable_data());
  std::copy(score.begin(), score.end(), z_out.mutable_data());
  return py::make_tuple(r_out, z_out);
}

// The wall thresholds alone (for tests and diagnostics): (N,) float32, NaN off walls.
py::array_t<float> orient_walls(const farray& pts, const farray& nrm, int workers, double wall_z) {
  check_cloud(pts, nrm);
  const size_t n = static_cast<size_t>(pts.shape(0));
  if (n < 2) throw std::invalid_argument("points: need at least 2");
  if (!(wall_z > 0) || !std::isfinite(wall_z)) throw std::invalid_argument("wall_z must be finite and > 0");
  const size_t k = std::min(kWallFar, n - 1);
  require_coordinates(pts.data(), n, "points");
  const int nw = resolve_workers(workers);
  py::array_t<float> out(static_cast<py::ssize_t>(n));
  {
    py::gil_scoped_release release;
    const std::vector<uint32_t> nb = knn_rows(pts.data(), n, k, nw);
    const std::vector<float> w = wall_thresholds(pts.data(), nrm.data(), n, k, nb, nw, wall_z);
    std::memcpy(out.mutable_data(), w.data(), n * sizeof(float));
  }
  return out;
}

// Per component c: votes(c, 0) = points whose normal points to exterior space on
// its + side and enclosed space on its - side, votes(c, 1) = the reverse; and each
// point's own vote (+1, -1, 0 for none), which a sign flip of its normal negates.
py::tuple orient_outward_votes(const farray& pts, const farray& nrm, const iarray& labels,
                                          size_t n_components, float cell, int dilate, int max_steps,
                                          int workers) {
  check_cloud(pts, nrm);
  const size_t n = static_cast<size_t>(pts.shape(0));
  require_shape(labels, "labels", {static_cast<py::ssize_t>(n)});
  if (!(cell > 0) || !std::isfinite(cell)) throw std::invalid_argument("cell must be > 0");
  if (dilate < 0 || max_steps < 1) throw std::invalid_argument("dilate must be >= 0 and max_steps >= 1");
  require_coordinates(pts.data(), n, "points");
  const int64_t* L = labels.data();
  for (size_t i = 0; i < n; ++i)
    if (L[i] < 0 || static_cast<size_t>(L[i]) >= n_components)
      throw std::invalid_argument("labels must be in [0, n_components)");
  const int nw = resolve_workers(workers);
  const float* P = pts.data();
  const float* N = nrm.data();
  float lo[3], hi[3];
  for (int d = 0; d < 3; ++d) lo[d] = hi[d] = P[d];
  for (size_t i = 1; i < n; ++i)
    for (int d = 0; d < 3; ++d) {
      lo[d] = std::min(lo[d], P[3 * i + d]);
      hi[d] = std::max(hi[d], P[3 * i + d]);
    }
  const int pad = dilate + 2;
  int64_t dim[3];
  for (int d = 0; d < 3; ++d) dim[d] = static_cast<int64_t>(std::floor((hi[d] - lo[d]) / cell)) + 1 + 2 * pad;
  if (static_cast<double>(dim[0]) * dim[1] * dim[2] > 64e6)
    throw std::invalid_argument("cell too small: the grid would exceed 64M voxels");
  const int64_t sx = 1, sy = dim[0], sz = dim[0] * dim[1], total = sz * dim[2];
  auto cell_of = [&](const float* q, int64_t c[3]) {
    for (int d = 0; d < 3; ++d)
      c[d] = static_cast<int64_t>(std::floor((q[d] - lo[d]) / cell)) + pad;
  };
  std::vector<int64_t> votes(2 * n_components, 0);
  py::array_t<int8_t> point_votes(static_cast<py::ssize_t>(n));
  int8_t* pv = point_votes.mutable_data();
  {
    py::gil_scoped_release release;
    // 0 empty, 1 occupied, 2 exterior
    std::vector<uint8_t> grid(static_cast<size_t>(total), 0);
    for (size_t i = 0; i < n; ++i) {
      int64_t c[3];
      cell_of(P + 3 * i, c);
      grid[c[0] * sx + c[1] * sy + c[2] * sz] = 1;
    }
    for (int it = 0; it < dilate; ++it) {  // 6-neighbour dilation closes sampling gaps
      std::vector<uint8_t> next(grid);
      for (int64_t z = 1; z + 1 < dim[2]; ++z)
        for (int64_t y = 1; y + 1 < dim[1]; ++y)
          for (int64_t x = 1; x + 1 < dim[0]; ++x) {
            const int64_t v = x * sx + y * sy + z * sz;
            if (grid[v]) continue;
            if (grid[v - sx] | grid[v + sx] | grid[v - sy] | grid[v + sy] | grid[v - sz] | grid[v + sz]) next[v] = 1;
          }
      grid.swap(next);
    }
    std::vector<int64_t> queue;
    auto push = [&](int64_t v) {
      if (grid[v] == 0) {
        grid[v] = 2;
        queue.push_back(v);
      }
    };
    for (int64_t z = 0; z < dim[2]; ++z)
      for (int64_t y = 0; y < dim[1]; ++y)
        for (int64_t x = 0; x < dim[0]; ++x)
          if (x == 0 || y == 0 || z == 0 || x == dim[0] - 1 || y == dim[1] - 1 || z == dim[2] - 1)
            push(x * sx + y * sy + z * sz);
    for (size_t h = 0; h < queue.size(); ++h) {
      const int64_t v = queue[h];
      const int64_t x = v % dim[0], y = (v / dim[0]) % dim[1], z = v / sz;
      if (x > 0) push(v - sx);
      if (x + 1 < dim[0]) push(v + sx);
      if (y > 0) push(v - sy);
      if (y + 1 < dim[1]) push(v + sy);
      if (z > 0) push(v - sz);
      if (z + 1 < dim[2]) push(v + sz);
    }
    std::vector<int64_t>().swap(queue);
    // March from each point along +n / -n in half-cell steps to the first empty
    // voxel; returns its state (0 enclosed, 2 exterior) or 1 when none was met.
    auto march = [&](const float* q, const float* d, float s) -> uint8_t {
      float x[3];
      for (int step = 1; step <= 2 * max_steps; ++step) {
        for (int a = 0; a < 3; ++a) x[a] = q[a] + s * d[a] * (0.5f * cell * step);
        int64_t c[3];
        cell_of(x, c);
        if (c[0] < 0 || c[1] < 0 || c[2] < 0 || c[0] >= dim[0] || c[1] >= dim[1] || c[2] >= dim[2]) return 2;
        const uint8_t g = grid[c[0] * sx + c[1] * sy + c[2] * sz];
        if (g != 1) return g;
      }
      return 1;
    };
    std::mutex mu;
    parallel_for(n, nw, 4096, [&](size_t b, size_t e) {
      std::vector<int64_t> local(2 * n_components, 0);
      for (size_t i = b; i < e; ++i) {
        const float* d = N + 3 * i;
        const uint8_t plus = march(P + 3 * i, d, 1.0f), minus = march(P + 3 * i, d, -1.0f);
        pv[i] = 0;
        if (plus == 2 && minus == 0) ++local[2 * size_t(L[i])], pv[i] = 1;
        else if (plus == 0 && minus == 2) ++local[2 * size_t(L[i]) + 1], pv[i] = -1;
      }
      std::lock_guard<std::mutex> lock(mu);
      for (size_t t = 0; t < local.size(); ++t) votes[t] += local[t];
    });
  }
  py::array_t<int64_t> out({static_cast<py::ssize_t>(n_components), py::ssize_t(2)});
  std::memcpy(out.mutable_data(), votes.data(), votes.size() * sizeof(int64_t));
  return py::make_tuple(out, point_votes);
}

}  // namespace

void register_orient(py::module_& m) {
  m.def("orient_graph", &orient_graph, py::arg("points"), py::arg("normals"), py::arg("k"),
        py::arg("distance_weight"), py::arg("workers"),
        "(N,3), (N,3) -> (edges (E,2) int64, cost (E,) float32): the symmetrised k-NN graph, "
        "each undirected edge once, cost 1 - |n_i.n_j| + distance_weight * d / mean(d)");
  m.def("orient_mst", &orient_mst, py::arg("points"), py::arg("normals"), py::arg("k"),
        py::arg("distance_weights"), py::arg("workers"), py::arg("thin_walls") = false,
        py::arg("wall_hint") = py::none(), py::arg("wall_z") = kWallMinZ,
        "(N,3), (N,3) unit -> (oriented (N,3) float32, confidence (N,) float32, component (N,) int64, "
        "parent (N,) int64 (-1 at seeds), info dict (knn_sq_radius: (N,) squared k-th neighbour distances; median_chord: the median over ~20k graph edges of max(|n_a.d|, |n_b.d|) / |d|, d the chord)): "
        "Hoppe MST sign propagation per component, one forest per distance weight (edge cost "
        "1 - |n_i.n_j| + w * d / mean(d)), each component keeping the orientation that contradicts the "
        "fewest of its graph edges (info distance_weight_choice (C,) int64: the index of the weight kept; "
        "disagreement (W, C) float64: per weight and component, sum of |o_a.o_b| over edges with o_a.o_b < 0); "
        "thin_walls: wall points seed their components and wall-crossing edges flip the sign; "
        "wall_hint (N,) float32: wall thresholds found elsewhere (NaN: none), used where this test finds none "
        "(info wall_source (N,) uint8: 0 no wall point, 1 found by this test, 2 from wall_hint; "
        "bimodality_rows (M,) int64, bimodality (M,) float64: orient_wall_bimodality's probes, ~150 leaves "
        "at k=48, on the graph's own kd-tree; "
        "wall_first_oriented (N,3) float32: the first weight's orientation, present where a walled component "
        "kept another weight's); wall_z: the wall test's separation in pooled deviations (default 6; lower "
        "finds walls blurred by noise)");
  m.attr("orient_wall_z") = kWallMinZ;
  m.attr("orient_wall_min_share") = kWallMinShare;
  m.def("orient_wall_bimodality", &orient_wall_bimodality, py::arg("points"), py::arg("normals"),
        py::arg("probes") = kProbeLeaves, py::arg("k") = kProbeK, py::arg("min_separation") = kProbeSeparation,
        py::arg("workers") = -1,
        "(N,3), (N,3) unit -> (rows (M,) int64, score (M,) float64), M = min(probes, leaves): for one point "
        "of each of `probes` kd-tree leaves spread over the cloud, the 2-means separation (pooled deviations) "
        "of the residuals of its k nearest and itself off a quadric fit to their offsets along its normal; 0 "
        "where the groups are closer than min_separation x the k-th neighbour distance or the far group is "
        "not mostly parallel; the defaults are orient_mst's probes. Module attributes orient_wall_z (the wall test's "
        "default separation, pooled deviations) and orient_wall_min_share (the share of a component's points that must "
        "be wall points for the wall rules)");
  m.def("orient_walls", &orient_walls, py::arg("points"), py::arg("normals"), py::arg("workers"),
        py::arg("wall_z") = kWallMinZ,
        "(N,3), (N,3) unit -> (N,) float32: per point, the offset along its normal that separates its "
        "side of a thin wall from the other (the far side has its sign), NaN where the point is no wall "
        "point; the test orient_mst(thin_walls=True) runs (16, then 24 neighbours), at wall_z pooled deviations");
  m.def("orient_outward_votes", &orient_outward_votes, py::arg("points"), py::arg("normals"),
        py::arg("labels"), py::arg("n_components"), py::arg("cell"), py::arg("dilate"),
        py::arg("max_steps"), py::arg("workers"),
        "-> (votes (C, 2) int64, point votes (N,) int8): per component, points whose normal points "
        "outward / inward by a voxel flood-fill parity test, and each point's vote (+1 out, -1 in, 0 none)");
}

}  // namespace sne
