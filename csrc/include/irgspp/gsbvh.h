// Binary BVH over axis-aligned boxes (used for 2D Gaussian splats): node layout, the LBVH build
// steps (Morton codes, Karras 2012 radix tree, bottom-up refit: the shared steps of lbvh.h) and
// stack traversal. Written once for host and device: the CPU build runs the same per-item
// functions in loops.
//
// Layout. N primitives -> max(N-1, 1) internal nodes, root = node 0, 16 floats each:
//   [0..5] left child box (lo.xyz, hi.xyz), [6..11] right child box,
//   [12] left child, [13] right child (int32 bit patterns), [14..15] unused.
// A child c >= 0 is internal node c; c < 0 is primitive ~c (a leaf); GSBVH_EMPTY is no child
// (only the right child of the root of a one-primitive tree). Children's boxes live in the
// parent so one 64-byte load serves both slab tests.
// parents[2N-1]: parents[i] is the parent of internal node i (-1 for the root), parents[N-1+j]
// the parent of the leaf at sorted position j; leaf_prim[j] is its primitive.
#pragma once

#include <cmath>
#include <cstdint>

#include "irgspp/common.h"
#include "irgspp/lbvh.h"
#include "irgspp/vec.h"

namespace irgspp {

constexpr int GSBVH_NODE_STRIDE = 16;
constexpr int32_t GSBVH_EMPTY = 0x7fffffff;
// Keys are (30-bit Morton code << 32 | primitive index): unique, so the tree depth is <= 63 and a
// stack of 64 entries always suffices (only one child is pushed per level).
constexpr int GSBVH_STACK = 64;
constexpr int GSBVH_MORTON_BITS = LBVH_MORTON_BITS;  // per axis

struct GsF4 {
  float x, y, z, w;
};
IRGS_HD GsF4 gsbvh_load4(const float* p) {
#if defined(__CUDA_ARCH__)
  const float4 v = __ldg(reinterpret_cast<const float4*>(p));
  return {v.x, v.y, v.z, v.w};
#else
  return {p[0], p[1], p[2], p[3]};
#endif
}

// ---- build -------------------------------------------------------------------------------------

// Sort key of a box centre c inside the scene box [lo, lo + 1/inv_ext): Morton code of the
// quantised centre in the high word, the primitive index in the low word. (This quantisation,
// clamp to [0, 1] then * 1023, differs from the mesh BVH's; each keeps its own.)
IRGS_HD uint64_t gsbvh_key(const float* box, const float* scene_lo, const float* scene_inv_ext, int32_t prim) {
  uint32_t q[3];
  for (int a = 0; a < 3; ++a) {
    const float c = 0.5f * (box[a] + box[3 + a]);
    float f = (c - scene_lo[a]) * scene_inv_ext[a];
    f = fminf(fmaxf(f, 0.0f), 1.0f) * float((1 << GSBVH_MORTON_BITS) - 1);
    q[a] = static_cast<uint32_t>(f);
  }
  return lbvh_morton_key(q[0], q[1], q[2], static_cast<uint32_t>(prim));
}

// Primitive index stored in the low word of a sort key.
IRGS_HD int32_t gsbvh_key_prim(uint64_t key) { return static_cast<int32_t>(key & 0xffffffffu); }

// Karras 2012: children of internal node i (0 <= i < n-1) of the radix tree over n sorted
// unique keys, written into nodes[i] (slots 12, 13). A leaf child is stored as ~prim; parents are
// written for both children (a leaf at sorted position j has its parent at parents[n-1+j]).
IRGS_HD void gsbvh_karras_node(const uint64_t* keys, int64_t n, int64_t i, float* nodes, int32_t* parents) {
  const LbvhRange r = lbvh_node_range(keys, n, i);
  const int32_t left = lbvh_left_is_leaf(r) ? ~gsbvh_key_prim(keys[r.split]) : static_cast<int32_t>(r.split);
  const int32_t right =
      lbvh_right_is_leaf(r) ? ~gsbvh_key_prim(keys[r.split + 1]) : static_cast<int32_t>(r.split + 1);
  lbvh_link_parents(r, i, parents + (n - 1), parents);
  nodes[GSBVH_NODE_STRIDE * i + 12] = bvh_i2f(left);
  nodes[GSBVH_NODE_STRIDE * i + 13] = bvh_i2f(right);
}

// A one-primitive tree: root with the leaf on the left and no right child.
IRGS_HD void gsbvh_single_node(const uint64_t* keys, float* nodes, int32_t* parents) {
  nodes[12] = bvh_i2f(~gsbvh_key_prim(keys[0]));
  nodes[13] = bvh_i2f(GSBVH_EMPTY);
  parents[0] = -1;
}

// Write `box` into the slot of node `parent` whose child id is `child`.
IRGS_HD void gsbvh_write_child_box(float* nodes, int32_t parent, int32_t child, const float* box) {
  float* nd = nodes + static_cast<int64_t>(parent) * GSBVH_NODE_STRIDE;
  const int off = bvh_f2i(nd[12]) == child ? 0 : 6;
  for (int a = 0; a < 6; ++a) nd[off + a] = box[a];
}

// Union of the two child boxes of node i (the right one is ignored when it is GSBVH_EMPTY).
IRGS_HD void gsbvh_node_box(const float* nodes, int32_t i, float* box) {
  const float* nd = nodes + static_cast<int64_t>(i) * GSBVH_NODE_STRIDE;
  float v[14];
  for (int a = 0; a < 14; ++a) v[a] = bvh_ld_coherent(nd + a);
  const bool has_right = bvh_f2i(v[13]) != GSBVH_EMPTY;
  for (int a = 0; a < 3; ++a) {
    box[a] = has_right ? fminf(v[a], v[6 + a]) : v[a];
    box[3 + a] = has_right ? fmaxf(v[3 + a], v[9 + a]) : v[3 + a];
  }
}

// Bottom-up refit from the leaf at sorted position j (n >= 2): writes the leaf's box into its
// parent, then climbs; at each node the first of its two children to arrive stops and the second
// (which then sees both boxes) writes the union into the grandparent. counters[n-1] start at 0.
// The same pass builds a fresh tree's boxes and refits moved splats.
IRGS_HD void gsbvh_refit_leaf(float* nodes, const int32_t* parents, const int32_t* leaf_prim, const float* boxes,
                              int32_t* counters, int64_t n, int64_t j) {
  const int32_t prim = leaf_prim[j];
  int32_t p = parents[n - 1 + j];
  gsbvh_write_child_box(nodes, p, ~prim, boxes + 6 * static_cast<int64_t>(prim));
  lbvh_climb(counters, parents, p, [&](int64_t q) {
    const int32_t gp = parents[q];
    if (gp < 0) return;  // the root: its box is in no parent
    float box[6];
    gsbvh_node_box(nodes, static_cast<int32_t>(q), box);
    gsbvh_write_child_box(nodes, gp, static_cast<int32_t>(q), box);
  });
}

// ---- traversal ---------------------------------------------------------------------------------

// Slab test of box (lo at b[0..2], hi at b[3..5]) against o + t d, t in [t_lo, t_hi] (inclusive);
// *t_enter gets the entry distance (for near-first ordering).
IRGS_HD bool gsbvh_slab(const float* b, Vec3 o, Vec3 inv_d, float t_lo, float t_hi, float* t_enter) {
  const float tx0 = (b[0] - o.x) * inv_d.x, tx1 = (b[3] - o.x) * inv_d.x;
  const float ty0 = (b[1] - o.y) * inv_d.y, ty1 = (b[4] - o.y) * inv_d.y;
  const float tz0 = (b[2] - o.z) * inv_d.z, tz1 = (b[5] - o.z) * inv_d.z;
  const float tn = fmaxf(fmaxf(fminf(tx0, tx1), fminf(ty0, ty1)), fmaxf(fminf(tz0, tz1), t_lo));
  const float tf = fminf(fminf(fmaxf(tx0, tx1), fmaxf(ty0, ty1)), fminf(fmaxf(tz0, tz1), t_hi));
  *t_enter = tn;
  return tn <= tf;
}

// One node visit of a binary tree's stack traversal (the body of gsbvh_traverse's loop, which
// calls it until it returns true): tests the children of `node`, calls leaf(prim) for the
// primitives hit (which may lower t_hi, a reference the caller's leaf also writes), then moves
// `node` to the nearer internal child hit (the other deferred on the stack) or pops a deferred one.
// Returns true when the traversal is over.
template <class Leaf>
IRGS_HD bool gsbvh_visit(const float* nodes, Vec3 o, Vec3 inv_d, float t_lo, float& t_hi, int32_t& node, int& sp,
                         int32_t* stack, float* stack_t, Leaf&& leaf, bool pop_cull) {
  const float* nd = nodes + static_cast<int64_t>(node) * GSBVH_NODE_STRIDE;
  const GsF4 a = gsbvh_load4(nd), b = gsbvh_load4(nd + 4), c = gsbvh_load4(nd + 8), e = gsbvh_load4(nd + 12);
  const float bl[6] = {a.x, a.y, a.z, a.w, b.x, b.y};
  const float br[6] = {b.z, b.w, c.x, c.y, c.z, c.w};
  const int32_t cl = bvh_f2i(e.x), cr = bvh_f2i(e.y);
  float tl = 0.0f, trt = 0.0f;
  const bool hl = gsbvh_slab(bl, o, inv_d, t_lo, t_hi, &tl);
  const bool hr = cr != GSBVH_EMPTY && gsbvh_slab(br, o, inv_d, t_lo, t_hi, &trt);
  int32_t next = -1, other = -1;
  float t_other = 0.0f;
  if (hl) {
    if (cl < 0)
      leaf(~cl);
    else
      next = cl;
  }
  if (hr) {
    if (cr < 0) {
      leaf(~cr);
    } else if (next < 0) {
      next = cr;
    } else if (trt < tl) {  // nearer child first: a full k-buffer then culls more
      other = next, t_other = tl;
      next = cr;
    } else {
      other = cr, t_other = trt;
    }
  }
  if (other >= 0 && sp < GSBVH_STACK) {
    stack[sp] = other;
    if (pop_cull) stack_t[sp] = t_other;
    ++sp;
  }
  if (next >= 0) {
    node = next;
    return false;
  }
  if (pop_cull)
    while (sp > 0 && stack_t[sp - 1] > t_hi) --sp;
  if (sp == 0) return true;
  node = stack[--sp];
  return false;
}

// Visit every primitive whose box the ray crosses within [t_lo, t_hi]; leaf(prim) may lower
// t_hi (passed by reference) to cull farther boxes. num_nodes == 0: empty tree, nothing visited.
// pop_cull: a deferred child whose box the ray enters beyond the current t_hi is skipped when
// popped, without loading it (the same primitives are visited: its boxes lie inside that box).
template <class Leaf>
IRGS_HD void gsbvh_traverse(const float* nodes, int64_t num_nodes, Vec3 o, Vec3 d, float t_lo, float& t_hi,
                            Leaf&& leaf, bool pop_cull = false) {
  if (num_nodes <= 0) return;
  const Vec3 inv_d = make_vec3(1.0f / d.x, 1.0f / d.y, 1.0f / d.z);
  // Deferred children and (pop_cull) the distance at which the ray enters their box.
  int32_t stack[GSBVH_STACK];
  float stack_t[GSBVH_STACK];
  int sp = 0;
  int32_t node = 0;
  while (!gsbvh_visit(nodes, o, inv_d, t_lo, t_hi, node, sp, stack, stack_t, leaf, pop_cull)) {
  }
}

}  // namespace irgspp
