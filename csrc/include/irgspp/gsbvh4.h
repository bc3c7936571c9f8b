// Four-wide splat BVH: the binary tree of gsbvh.h collapsed so that one node holds up to four
// children, and its traversal, written once for host and device (the splat tracer's counterpart
// of the mesh's bvh4.h).
//
// Why: on trained splats a secondary ray walks ~200 binary nodes, most of them near its origin,
// one 64-byte load and two slab tests per level. Pulling grandchildren up into their grandparent
// halves the levels walked and tests four boxes from one 128-byte load.
//
// The boxes are the binary tree's own, copied unchanged, and gsbvh4_traverse visits every
// primitive whose box the ray crosses within [t_lo, t_hi] with the same slab test as
// gsbvh_traverse, so with the same leaf callback (which may only lower t_hi) the set of k nearest
// hits, and every result built from it, is the binary traversal's bit for bit; only the order in
// which primitives are offered differs.
//
// Collapse (host, gsbvh4_collapse): from each binary node the child list starts with its two
// children; the internal entry of largest box surface area is replaced by its two children until
// four entries or only leaves remain. Nodes in depth-first preorder, root 0.
//
// Layout: node i = 32 floats, structure of arrays over the four child slots c = 0..3:
//   [0..3] lo.x[c]  [4..7] hi.x[c]  [8..11] lo.y[c]  [12..15] hi.y[c]  [16..19] lo.z[c]
//   [20..23] hi.z[c]  [24..27] ref[c] (int32 bits: >= 0 internal node, < 0 primitive ~ref,
//   GSBVH_EMPTY an empty slot)  [28..31] unused.
//
// Stack: a visit pushes the internal children it does not take next (at most 3), and the stack
// holds only siblings of the current path, so a ray never holds more than the largest sum, over a
// root-to-node path, of (internal children - 1) per node. The collapse computes that bound for the
// tree (*stack_need) and the tracer refuses a tree whose bound exceeds GSBVH4_STACK (a path of
// binary depth 63 could need 3 * 63 in theory; SAH and LBVH trees of millions of pieces need a
// few tens).
#pragma once

#include <cmath>
#include <cstdint>
#include <vector>

#include "irgspp/bvh_wide.h"
#include "irgspp/gsbvh.h"

namespace irgspp {

constexpr int GSBVH4_NODE_STRIDE = 32;
constexpr int GSBVH4_STACK = 96;

// ---- collapse (host) ---------------------------------------------------------------------------

inline float gsbvh4_area(const float* b) {
  const float dx = b[3] - b[0], dy = b[4] - b[1], dz = b[5] - b[2];
  return dx * dy + dy * dz + dz * dx;
}

// Four-wide nodes (num_wide x 32 floats) from a binary tree of num_nodes nodes (gsbvh.h layout);
// *stack_need: the traversal stack entries a ray can need on it (see above).
inline std::vector<float> gsbvh4_collapse(const float* nodes, int64_t num_nodes, int* stack_need) {
  std::vector<float> out;
  *stack_need = 0;
  if (num_nodes <= 0) return out;
  struct Entry {
    float box[6];
    int32_t ref;  // binary child id: >= 0 internal, < 0 leaf
  };
  auto child = [&](int32_t node, int side, Entry* e) {
    const float* nd = nodes + static_cast<int64_t>(node) * GSBVH_NODE_STRIDE;
    for (int a = 0; a < 6; ++a) e->box[a] = nd[6 * side + a];
    e->ref = bvh_f2i(nd[12 + side]);
    return e->ref != GSBVH_EMPTY;
  };
  // (binary node, wide index it becomes, stack entries below it) still to emit; wide indices in
  // preorder.
  struct Todo {
    int32_t bin, wide, below;
  };
  std::vector<Todo> todo = {{0, 0, 0}};
  int32_t next_wide = 1;
  out.resize(GSBVH4_NODE_STRIDE, 0.0f);
  while (!todo.empty()) {
    const Todo cur = todo.back();
    const int32_t bin = cur.bin, wide = cur.wide;
    todo.pop_back();
    Entry ent[4];
    int n = 0;
    for (int side = 0; side < 2; ++side)
      if (child(bin, side, &ent[n])) ++n;
    while (n < 4) {
      int best = -1;
      float best_area = -1.0f;
      for (int j = 0; j < n; ++j)
        if (ent[j].ref >= 0 && gsbvh4_area(ent[j].box) > best_area) best = j, best_area = gsbvh4_area(ent[j].box);
      if (best < 0) break;
      const int32_t b = ent[best].ref;
      Entry l, r;
      const bool hl = child(b, 0, &l), hr = child(b, 1, &r);
      // An internal node always has two children (GSBVH_EMPTY only at a one-primitive root).
      ent[best] = hl ? l : r;
      if (hl && hr) ent[n++] = r;
    }
    // Internal children get their wide indices now; pushed in reverse so the first is next.
    int32_t kid_wide[4] = {0, 0, 0, 0};
    int internal = 0;
    for (int j = 0; j < n; ++j)
      if (ent[j].ref >= 0) kid_wide[j] = next_wide++, ++internal;
    out.resize(static_cast<size_t>(next_wide) * GSBVH4_NODE_STRIDE, 0.0f);
    float* w = out.data() + static_cast<int64_t>(wide) * GSBVH4_NODE_STRIDE;
    for (int c = 0; c < 4; ++c) {
      const bool has = c < n;
      for (int a = 0; a < 3; ++a) {
        w[8 * a + c] = has ? ent[c].box[a] : INFINITY;          // lo (empty: never hit)
        w[8 * a + 4 + c] = has ? ent[c].box[3 + a] : -INFINITY;  // hi
      }
      const int32_t ref = !has ? GSBVH_EMPTY : (ent[c].ref >= 0 ? kid_wide[c] : ent[c].ref);
      w[24 + c] = bvh_i2f(ref);
    }
    const int below = cur.below + (internal > 0 ? internal - 1 : 0);
    if (below > *stack_need) *stack_need = below;
    for (int j = n - 1; j >= 0; --j)
      if (ent[j].ref >= 0) todo.push_back({ent[j].ref, kid_wide[j], below});
  }
  return out;
}

// ---- traversal ---------------------------------------------------------------------------------

// The entry distance held in a bvh_wide_key (its inverse on the upper 32 bits).
IRGS_HD float gsbvh4_key_t(uint64_t key) {
  uint32_t u = static_cast<uint32_t>(key >> 32);
  u = (u & 0x80000000u) ? (u & 0x7fffffffu) : ~u;
  return bvh_i2f(static_cast<int32_t>(u));
}

// One node visit of gsbvh4_traverse (its loop's body; see gsbvh_visit): returns true when the
// traversal is over.
template <class Leaf>
IRGS_HD bool gsbvh4_visit(const float* nodes, Vec3 o, Vec3 inv_d, float t_lo, float& t_hi, int32_t& node, int& sp,
                          int32_t* stack, float* stack_t, Leaf&& leaf, bool pop_cull) {
  const float* nd = nodes + static_cast<int64_t>(node) * GSBVH4_NODE_STRIDE;
  const GsF4 lx = gsbvh_load4(nd), hx = gsbvh_load4(nd + 4), ly = gsbvh_load4(nd + 8);
  const GsF4 hy = gsbvh_load4(nd + 12), lz = gsbvh_load4(nd + 16), hz = gsbvh_load4(nd + 20);
  const GsF4 rf = gsbvh_load4(nd + 24);
  const float lxs[4] = {lx.x, lx.y, lx.z, lx.w}, hxs[4] = {hx.x, hx.y, hx.z, hx.w};
  const float lys[4] = {ly.x, ly.y, ly.z, ly.w}, hys[4] = {hy.x, hy.y, hy.z, hy.w};
  const float lzs[4] = {lz.x, lz.y, lz.z, lz.w}, hzs[4] = {hz.x, hz.y, hz.z, hz.w};
  const int32_t refs[4] = {bvh_f2i(rf.x), bvh_f2i(rf.y), bvh_f2i(rf.z), bvh_f2i(rf.w)};
  // Internal children hit, as (entry t, node) keys (bvh_wide_key) sorted nearest first by a
  // sorting network, every index fixed at compile time (registers on the GPU).
  uint64_t key[4];
  float tns[4];
#if defined(__CUDA_ARCH__)
#pragma unroll
#endif
  for (int c = 0; c < 4; ++c) {
    key[c] = ~uint64_t(0);
    tns[c] = 0.0f;
    if (refs[c] == GSBVH_EMPTY) continue;
    const float box[6] = {lxs[c], lys[c], lzs[c], hxs[c], hys[c], hzs[c]};
    if (!gsbvh_slab(box, o, inv_d, t_lo, t_hi, &tns[c])) continue;
    if (refs[c] < 0)
      leaf(~refs[c]);
    else
      key[c] = bvh_wide_key(tns[c], refs[c]);
  }
  // Children entered beyond a t_hi lowered by this node's leaves are not taken.
#if defined(__CUDA_ARCH__)
#pragma unroll
#endif
  for (int c = 0; c < 4; ++c)
    if (key[c] != ~uint64_t(0) && tns[c] > t_hi) key[c] = ~uint64_t(0);
  bvh_sort4(key);
  if (key[0] != ~uint64_t(0)) {
    // The rest farthest first, so the nearest is on top (the guard never fires: GSBVH4_STACK).
#if defined(__CUDA_ARCH__)
#pragma unroll
#endif
    for (int j = 3; j >= 1; --j) {
      if (key[j] == ~uint64_t(0) || sp >= GSBVH4_STACK) continue;
      stack[sp] = static_cast<int32_t>(static_cast<uint32_t>(key[j]));
      if (pop_cull) stack_t[sp] = gsbvh4_key_t(key[j]);
      ++sp;
    }
    node = static_cast<int32_t>(static_cast<uint32_t>(key[0]));
    return false;
  }
  if (pop_cull)
    while (sp > 0 && stack_t[sp - 1] > t_hi) --sp;
  if (sp == 0) return true;
  node = stack[--sp];
  return false;
}

// As gsbvh_traverse (same contract: every primitive whose box the ray crosses within
// [t_lo, t_hi], leaf(prim) may lower t_hi; pop_cull skips popped children entered beyond t_hi),
// over four-wide nodes: a visit tests its four boxes in slot order, calling leaf() for each
// primitive hit (so a later slot is tested against the t_hi its leaves lowered), then goes on to
// the nearest internal child hit and pushes the others farthest first.
template <class Leaf>
IRGS_HD void gsbvh4_traverse(const float* nodes, int64_t num_nodes, Vec3 o, Vec3 d, float t_lo, float& t_hi,
                             Leaf&& leaf, bool pop_cull = false) {
  if (num_nodes <= 0) return;
  const Vec3 inv_d = make_vec3(1.0f / d.x, 1.0f / d.y, 1.0f / d.z);
  int32_t stack[GSBVH4_STACK];
  float stack_t[GSBVH4_STACK];
  int sp = 0;
  int32_t node = 0;
  while (!gsbvh4_visit(nodes, o, inv_d, t_lo, t_hi, node, sp, stack, stack_t, leaf, pop_cull)) {
  }
}

}  // namespace irgspp
