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
#include "irgspp/bvh_wide.h"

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

// Loads node `node` and tests its four child boxes (bvh_wide.h's Loader).
struct MeshBvh4Loader {
  const BvhF4* nodes;
  IRGS_HD void operator()(int32_t node, Vec3 o, Vec3 inv, float tmin, float tbest, WideChildren<4>* ch) const {
    const BvhF4* np = nodes + MESHBVH4_NODE_F4 * static_cast<int64_t>(node);
    const BvhF4 lx = bvh_ldg(np), hx = bvh_ldg(np + 1), ly = bvh_ldg(np + 2), hy = bvh_ldg(np + 3);
    const BvhF4 lz = bvh_ldg(np + 4), hz = bvh_ldg(np + 5), rf = bvh_ldg(np + 6), ct = bvh_ldg(np + 7);
#if defined(__CUDA_ARCH__)
#pragma unroll
#endif
    for (int c = 0; c < 4; ++c) {
      const int32_t count = bvh_f2i(bvh_f4_get(ct, c));
      bool hit;
      ch->tn[c] = bvh_slab(bvh_f4_get(lx, c), bvh_f4_get(hx, c), bvh_f4_get(ly, c), bvh_f4_get(hy, c),
                           bvh_f4_get(lz, c), bvh_f4_get(hz, c), o, inv, tmin, tbest, &hit);
      ch->count[c] = hit ? count : MESHBVH4_EMPTY;
      ch->ref[c] = bvh_f2i(bvh_f4_get(rf, c));
    }
  }
};

// Closest hit (kAnyHit = false) or any hit (true) with t in [tmin, tmax]; as meshbvh_traverse.
template <bool kAnyHit>
IRGS_HD bool meshbvh4_traverse(const MeshBvh4View& bvh, Vec3 o, Vec3 d, float tmin, float tmax, MeshHit* hit) {
  return bvh_wide_traverse<kAnyHit, 4, MESHBVH4_STACK_SIZE>(bvh.tris, bvh.num_prims, MeshBvh4Loader{bvh.nodes}, o,
                                                            d, tmin, tmax, hit);
}

// The four-wide walk's step (bvh.h's walk_step, for meshbvh_lane_loop) and stack size.
template <bool kAnyHit>
IRGS_HD bool walk_step(const MeshBvh4View& bvh, MeshBvhWalk* w, int32_t* stack) {
  return bvh_wide_walk_step<kAnyHit, 4, MESHBVH4_STACK_SIZE>(bvh.tris, MeshBvh4Loader{bvh.nodes}, w, stack);
}
template <>
struct MeshWalkStack<MeshBvh4View> {
  static constexpr int value = MESHBVH4_STACK_SIZE;
};

IRGS_HD bool closest_hit(const MeshBvh4View& bvh, Vec3 o, Vec3 d, float tmin, float tmax, MeshHit* hit) {
  return meshbvh4_traverse<false>(bvh, o, d, tmin, tmax, hit);
}

IRGS_HD bool any_hit(const MeshBvh4View& bvh, Vec3 o, Vec3 d, float tmin, float tmax) {
  MeshHit h;
  return meshbvh4_traverse<true>(bvh, o, d, tmin, tmax, &h);
}

}  // namespace irgspp
