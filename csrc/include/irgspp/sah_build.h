// Binned-SAH BVH topology (host only): a binary tree over primitive boxes, split down to single
// primitives, in the same form as the LBVH topology (lbvh.h), so the bottom-up refit that fills
// node boxes and collapses small subtrees into leaves serves both.
//
// The LBVH splits at Morton-code bits, which ignores how large the boxes are and where the
// primitives actually lie; the surface area heuristic (MacDonald & Booth 1990) picks, at every
// node, the plane that minimises n_L·A(L) + n_R·A(R), i.e. the expected number of primitive tests
// of a random ray that enters the node. Binned evaluation (Wald 2007): the centroids of the node's
// primitives are put into SAH_BINS bins per axis and only the bin borders are candidate planes.
//
// Output layout (what meshbvh_build's topology step writes):
//   perm[k]            primitive at sorted position k (leaves cover contiguous positions)
//   children[4i..4i+3] (left ref, right ref, first, last) of internal node i: a ref >= 0 is an
//                      internal node, ref < 0 the leaf ~k (sorted position k); [first, last] are
//                      the positions below node i
//   leaf_parent[k]     parent of the leaf at position k; node_parent[i] parent of internal node i
//                      (-1 for the root, node 0)
// Internal nodes are numbered in depth-first preorder (a node's left child is the next node), which
// is deterministic: a subtree over c positions owns exactly c - 1 consecutive node ids, so no
// counter is shared between threads and the result does not depend on the thread count.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>

namespace irgspp {

// Candidate planes per axis are the borders between SAH_BINS equal bins of the centroid extent.
// Measured on a 1M-triangle torus (MeshTracer.sah_cost, leaf size 4; build on 2 cores):
// 12 / 32 / 64 bins give tree cost 67.6 / 67.1 / 66.8 (LBVH 82.7) in 0.96 / 1.27 / 1.77 s.
constexpr int SAH_BINS = 32;
// Ranges of at least this many primitives build their two subtrees as separate OpenMP tasks.
constexpr int64_t SAH_TASK_MIN = 8192;
// No root-to-leaf path has more than this many internal nodes, as for the LBVH (lbvh.h), so the
// traversal stacks of 64 entries (one push per level) can never overflow. The SAH alone does not
// bound the depth: a split whose larger side could not finish within the bound with halving
// splits is replaced by the median split, which always can (ceil(log2 n) <= 31 at the root).
constexpr int SAH_MAX_DEPTH = 62;

struct SahInput {
  const float* boxes;      // [n,6] lo.xyz, hi.xyz of each primitive
  const float* centroids;  // [n,3] split position of each primitive
  int64_t n;
  int max_depth = SAH_MAX_DEPTH;  // ceil(log2 n) <= max_depth <= SAH_MAX_DEPTH (tests lower it)
};

struct SahOutput {
  int32_t* perm;         // [n]
  int32_t* children;     // [(n-1)*4]
  int32_t* leaf_parent;  // [n]
  int32_t* node_parent;  // [n-1]
};

namespace detail {

struct SahBox {
  float lo[3] = {INFINITY, INFINITY, INFINITY};
  float hi[3] = {-INFINITY, -INFINITY, -INFINITY};
  void grow(const float* b) {
    for (int a = 0; a < 3; ++a) {
      lo[a] = std::min(lo[a], b[a]);
      hi[a] = std::max(hi[a], b[3 + a]);
    }
  }
  void grow(const SahBox& o) {
    for (int a = 0; a < 3; ++a) {
      lo[a] = std::min(lo[a], o.lo[a]);
      hi[a] = std::max(hi[a], o.hi[a]);
    }
  }
  // Half the surface area (the SAH needs only ratios); 0 for an empty box.
  double half_area() const {
    if (!(hi[0] >= lo[0])) return 0.0;
    const double dx = hi[0] - lo[0], dy = hi[1] - lo[1], dz = hi[2] - lo[2];
    return dx * dy + dy * dz + dz * dx;
  }
};

// Smallest b with 2^b >= c.
inline int ceil_log2(int64_t c) {
  int b = 0;
  while ((int64_t{1} << b) < c) ++b;
  return b;
}

// Median split along `axis` (ties by primitive index, so the result is deterministic).
inline int64_t median_split(const SahInput& in, int32_t* perm, int64_t first, int64_t last, int axis) {
  const int64_t mid = first + (last - first + 1) / 2;
  std::nth_element(perm + first, perm + mid, perm + last + 1, [&](int32_t p, int32_t q) {
    const float cp = in.centroids[3 * static_cast<int64_t>(p) + axis];
    const float cq = in.centroids[3 * static_cast<int64_t>(q) + axis];
    return cp < cq || (cp == cq && p < q);
  });
  return mid - 1;
}

// Bin of coordinate c in [lo, lo + SAH_BINS / scale]: clamped to the bins, 0 for a NaN (whose
// int conversion would be undefined).
inline int sah_bin(float c, float lo, float scale) {
  const float x = (c - lo) * scale;
  if (!(x > 0.0f)) return 0;
  return x >= static_cast<float>(SAH_BINS - 1) ? SAH_BINS - 1 : static_cast<int>(x);
}

// Best split of perm[first..last] (at least 2 primitives, the node at `depth`, root 0): returns the
// last position of the left part after partitioning perm in place.
inline int64_t sah_split(const SahInput& in, int32_t* perm, int64_t first, int64_t last, int depth) {
  const int64_t count = last - first + 1;
  float cmin[3] = {INFINITY, INFINITY, INFINITY}, cmax[3] = {-INFINITY, -INFINITY, -INFINITY};
  for (int64_t k = first; k <= last; ++k) {
    const float* c = in.centroids + 3 * static_cast<int64_t>(perm[k]);
    for (int a = 0; a < 3; ++a) {
      cmin[a] = std::min(cmin[a], c[a]);
      cmax[a] = std::max(cmax[a], c[a]);
    }
  }
  float scale[3];
  bool any_axis = false;
  for (int a = 0; a < 3; ++a) {
    const float ext = cmax[a] - cmin[a];
    // (1 - 2^-20) keeps the largest centroid inside the last bin after rounding.
    scale[a] = ext > 0.0f ? static_cast<float>(SAH_BINS) * (1.0f - 9.5367432e-7f) / ext : 0.0f;
    any_axis = any_axis || ext > 0.0f;
  }
  if (!any_axis) return first + count / 2 - 1;  // coincident centroids: split the range in half

  SahBox bins[3][SAH_BINS];
  int64_t counts[3][SAH_BINS] = {};
  for (int64_t k = first; k <= last; ++k) {
    const int64_t p = perm[k];
    const float* c = in.centroids + 3 * p;
    const float* b = in.boxes + 6 * p;
    for (int a = 0; a < 3; ++a) {
      if (scale[a] == 0.0f) continue;
      const int bin = sah_bin(c[a], cmin[a], scale[a]);
      bins[a][bin].grow(b);
      ++counts[a][bin];
    }
  }
  double best = INFINITY;
  int best_axis = -1, best_bin = -1;  // left part: bins 0..best_bin
  for (int a = 0; a < 3; ++a) {
    if (scale[a] == 0.0f) continue;
    double right_cost[SAH_BINS];
    SahBox acc;
    int64_t n_acc = 0;
    for (int i = SAH_BINS - 1; i > 0; --i) {  // right part = bins i..SAH_BINS-1
      acc.grow(bins[a][i]);
      n_acc += counts[a][i];
      right_cost[i] = n_acc > 0 ? static_cast<double>(n_acc) * acc.half_area() : -1.0;
    }
    SahBox left;
    int64_t n_left = 0;
    for (int i = 0; i < SAH_BINS - 1; ++i) {
      left.grow(bins[a][i]);
      n_left += counts[a][i];
      if (n_left == 0 || n_left == count) continue;  // both sides must hold a primitive
      const double cost = static_cast<double>(n_left) * left.half_area() + right_cost[i + 1];
      if (cost < best) {
        best = cost;
        best_axis = a;
        best_bin = i;
      }
    }
  }
  if (best_axis < 0) return first + count / 2 - 1;
  const int a = best_axis;
  int64_t n_left = 0;
  for (int i = 0; i <= best_bin; ++i) n_left += counts[a][i];
  if (depth + 1 + ceil_log2(std::max(n_left, count - n_left)) > in.max_depth) {
    int wide = 0;
    for (int b = 1; b < 3; ++b)
      if (cmax[b] - cmin[b] > cmax[wide] - cmin[wide]) wide = b;
    return median_split(in, perm, first, last, wide);
  }
  int32_t* mid = std::partition(perm + first, perm + last + 1, [&](int32_t p) {
    return sah_bin(in.centroids[3 * static_cast<int64_t>(p) + a], cmin[a], scale[a]) <= best_bin;
  });
  return (mid - perm) - 1;
}

// Builds the subtree over perm[first..last] (>= 2 positions) as internal node `id`.
inline void sah_build_node(const SahInput& in, const SahOutput& out, int64_t first, int64_t last, int32_t id,
                           int32_t parent, int depth) {
  out.node_parent[id] = parent;
  const int64_t split = sah_split(in, out.perm, first, last, depth);
  const int64_t nl = split - first + 1, nr = last - split;
  const int32_t left = nl == 1 ? ~static_cast<int32_t>(first) : id + 1;
  const int32_t right = nr == 1 ? ~static_cast<int32_t>(split + 1) : id + static_cast<int32_t>(nl);
  int32_t* ch = out.children + 4 * static_cast<int64_t>(id);
  ch[0] = left;
  ch[1] = right;
  ch[2] = static_cast<int32_t>(first);
  ch[3] = static_cast<int32_t>(last);
  if (nl == 1) out.leaf_parent[first] = id;
  if (nr == 1) out.leaf_parent[split + 1] = id;
  // Large ranges: both subtrees as OpenMP tasks; small ones recurse directly (a task per node
  // would cost more than its binning).
  if (last - first + 1 >= SAH_TASK_MIN) {
    if (nl > 1) {
#pragma omp task default(shared) firstprivate(first, split, left, id, depth)
      sah_build_node(in, out, first, split, left, id, depth + 1);
    }
    if (nr > 1) {
#pragma omp task default(shared) firstprivate(split, last, right, id, depth)
      sah_build_node(in, out, split + 1, last, right, id, depth + 1);
    }
#pragma omp taskwait
  } else {
    if (nl > 1) sah_build_node(in, out, first, split, left, id, depth + 1);
    if (nr > 1) sah_build_node(in, out, split + 1, last, right, id, depth + 1);
  }
}

}  // namespace detail

// Binary SAH tree over in.n >= 2 primitives (a single primitive needs no internal node: callers
// handle it). perm is initialised here.
inline void sah_build_topology(const SahInput& in, const SahOutput& out) {
  for (int64_t k = 0; k < in.n; ++k) out.perm[k] = static_cast<int32_t>(k);
#pragma omp parallel
#pragma omp single
  detail::sah_build_node(in, out, 0, in.n - 1, 0, -1, 0);
}

}  // namespace irgspp
