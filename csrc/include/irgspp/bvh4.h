// Four-wide mesh BVH: the binary tree of bvh.h collapsed so that one node holds up to four
// children, and its traversal, written once for host and device.
//
// Why: a binary node costs one 64-byte load, two slab tests and (when both children are hit) one
// stack push per level. Pulling grandchildren up into their grandparent halves the number of
// levels a ray walks, tests four boxes from one 128-byte load (independent work for the memory
// pipeline), and pushes only the children a ray actually enters. The boxes are the binary tree's
// own (already widened by one ulp, bvh.h), copied unchanged, so a ray visits a subset-ordered set of
// the same boxes and the same triangles: results equal the binary traversal's (closest hit: same
// t; face ids may differ only between triangles hit at exactly equal t).
//
// Collapse (host, meshbvh4_collapse): from each binary node, the child list starts with its two
// children; the internal entry of largest surface area is replaced by its two children until four
// entries or only leaves remain. Nodes are numbered in depth-first preorder, root 0.
//
// Layout: node i = 8 x float4 (structure of arrays over the four child slots c = 0..3)
//   q0 lo.x[c]  q1 hi.x[c]  q2 lo.y[c]  q3 hi.y[c]  q4 lo.z[c]  q5 hi.z[c]
//   q6 int bits ref[c]      q7 int bits count[c]
//   count == 0: ref is an internal node; count >= 1: a leaf of triangles [ref, ref+count) of the
//   binary tree's triangle array (shared, unchanged); count == -1: empty slot.
//
// Stack bound: every four-wide node contains at least its own binary node on each path through
// it, so no path has more than 62 of them (bvh.h); a visit pushes at most 3 entries and the stack
// only holds siblings of the current path, so 3 * 61 + 3 entries suffice.
#pragma once

#include <cstdint>

#include "irgspp/bvh.h"

namespace irgspp {

constexpr int MESHBVH4_NODE_F4 = 8;
constexpr int MESHBVH4_STACK_SIZE = 3 * 62;
constexpr int32_t MESHBVH4_EMPTY = -1;

struct MeshBvh4View {
  const BvhF4* nodes;  // [num_nodes * 8]
  const BvhF4* tris;   // [num_prims * 3], the binary tree's triangles
  int32_t num_nodes;
  int32_t num_prims;
};

IRGS_HD float bvh4_get(const BvhF4& q, int c) { return c == 0 ? q.x : c == 1 ? q.y : c == 2 ? q.z : q.w; }

// Closest hit (kAnyHit = false) or any hit (true) with t in [tmin, tmax]; as meshbvh_traverse.
template <bool kAnyHit>
IRGS_HD bool meshbvh4_traverse(const MeshBvh4View& bvh, Vec3 o, Vec3 d, float tmin, float tmax, MeshHit* hit) {
  WatertightRay wr;
  Vec3 inv;
  if (!bvh_begin_ray(bvh.num_prims, o, d, tmin, tmax, hit, &wr, &inv)) return false;
  int32_t stack[MESHBVH4_STACK_SIZE];
  int sp = 0;
  int32_t node = 0;
  float tbest = tmax;
  bool found = false;
  while (true) {
    const BvhF4* np = bvh.nodes + MESHBVH4_NODE_F4 * static_cast<int64_t>(node);
    const BvhF4 lx = bvh_ldg(np), hx = bvh_ldg(np + 1), ly = bvh_ldg(np + 2), hy = bvh_ldg(np + 3);
    const BvhF4 lz = bvh_ldg(np + 4), hz = bvh_ldg(np + 5), rf = bvh_ldg(np + 6), ct = bvh_ldg(np + 7);
    float tn[4];
    bool hits[4];
#if defined(__CUDA_ARCH__)
#pragma unroll
#endif
    for (int c = 0; c < 4; ++c) {
      const int32_t count = bvh_f2i(bvh4_get(ct, c));
      tn[c] = bvh_slab(bvh4_get(lx, c), bvh4_get(hx, c), bvh4_get(ly, c), bvh4_get(hy, c), bvh4_get(lz, c),
                       bvh4_get(hz, c), o, inv, tmin, tbest, &hits[c]);
      hits[c] = hits[c] && count != MESHBVH4_EMPTY;
    }
    // Leaves first: a hit there lowers tbest, which can cull the internal children below.
    for (int c = 0; c < 4; ++c) {
      const int32_t count = bvh_f2i(bvh4_get(ct, c));
      if (!hits[c] || count <= 0) continue;
      if (bvh_leaf<kAnyHit>(bvh.tris, wr, bvh_f2i(bvh4_get(rf, c)), count, tmin, &tbest, hit)) {
        found = true;
        if (kAnyHit) return true;
      }
    }
    // Internal children still in reach, nearest first (insertion into at most four slots).
    int32_t ids[4];
    float ds[4];
    int n_in = 0;
    for (int c = 0; c < 4; ++c) {
      if (!hits[c] || bvh_f2i(bvh4_get(ct, c)) != 0 || !(tn[c] <= tbest)) continue;
      int pos = n_in++;
      while (pos > 0 && ds[pos - 1] > tn[c]) {
        ds[pos] = ds[pos - 1];
        ids[pos] = ids[pos - 1];
        --pos;
      }
      ds[pos] = tn[c];
      ids[pos] = bvh_f2i(bvh4_get(rf, c));
    }
    if (n_in == 0) {
      if (sp == 0) break;
      node = stack[--sp];
      continue;
    }
    for (int j = n_in - 1; j >= 1; --j)
      if (sp < MESHBVH4_STACK_SIZE) stack[sp++] = ids[j];  // guard never fires (header comment)
    node = ids[0];
  }
  return found;
}

IRGS_HD bool closest_hit(const MeshBvh4View& bvh, Vec3 o, Vec3 d, float tmin, float tmax, MeshHit* hit) {
  return meshbvh4_traverse<false>(bvh, o, d, tmin, tmax, hit);
}

IRGS_HD bool any_hit(const MeshBvh4View& bvh, Vec3 o, Vec3 d, float tmin, float tmax) {
  MeshHit h;
  return meshbvh4_traverse<true>(bvh, o, d, tmin, tmax, &h);
}

}  // namespace irgspp
