// Traversal of a wide mesh BVH (up to W children per node), written once for host and device: the
// four-wide tree of bvh4.h and the compressed eight-wide tree of bvh8q.h share the leaf tests and
// differ in how a node is loaded and its child boxes tested (the Loaders) and in how children are
// ordered (below).
//
// Per visited node: every child box in reach is tested; leaf children are tested first (a hit
// there lowers tbest, which can cull the internal children), then the internal children still in
// reach are ordered nearest first by a sorting network on (distance, ref) keys (it stays in
// registers on the GPU, where an insertion sort's run-time indices put its arrays in local
// memory), the nearest is visited next and the others pushed (bvh_wide_traverse, the four-wide
// tree's). The eight-wide tree orders its children by the ray's octant instead and pushes one
// entry per visit (bvh_wide8_octant_traverse, below).
// Every box of a wide tree contains the binary tree's box of the same subtree, so a ray visits the
// leaves the binary traversal needs (and maybe more): the closest hit has the same t (face ids may
// differ only between triangles hit at exactly equal t).
#pragma once

#include <cstdint>

#include "irgspp/bvh.h"

namespace irgspp {

// Child slots of one wide node after its box tests: count -1 empty (or missed), 0 internal node
// `ref`, >= 1 leaf of triangles [ref, ref + count); tn the box entry distance of a hit child.
template <int W>
struct WideChildren {
  float tn[W];
  int32_t ref[W];
  int32_t count[W];
};

// Sort key of a child in reach: its box entry distance as an order-preserving uint32 (the float's
// bits with the sign handled) above its ref, so that ascending keys are nearest first (ties by ref);
// ~0 for a slot not to visit.
IRGS_HD uint64_t bvh_wide_key(float tn, int32_t ref) {
  uint32_t u = static_cast<uint32_t>(bvh_f2i(tn));
  u = (u & 0x80000000u) ? ~u : (u | 0x80000000u);
  return (static_cast<uint64_t>(u) << 32) | static_cast<uint32_t>(ref);
}

IRGS_HD void bvh_cswap(uint64_t& a, uint64_t& b) {
  const uint64_t lo = a < b ? a : b, hi = a < b ? b : a;
  a = lo;
  b = hi;
}

// Optimal sorting network of four keys (5 compare-exchanges), fixed positions as below.
IRGS_HD void bvh_sort4(uint64_t k[4]) {
  bvh_cswap(k[0], k[1]), bvh_cswap(k[2], k[3]);
  bvh_cswap(k[0], k[2]), bvh_cswap(k[1], k[3]);
  bvh_cswap(k[1], k[2]);
}

// Tests the leaf slots of a loaded node (count >= 1, in reach), lowering *tbest; *found once a
// triangle is hit. True when an any-hit query can stop. Unrolled, so that the slots' fields keep
// fixed register indices on the GPU.
template <bool kAnyHit, int W>
IRGS_HD bool bvh_wide_leaves(const BvhF4* tris, const WatertightRay& wr, const WideChildren<W>& ch, float tmin,
                             float* tbest, MeshHit* hit, bool* found) {
#if defined(__CUDA_ARCH__)
#pragma unroll
#endif
  for (int c = 0; c < W; ++c) {
    if (ch.count[c] <= 0) continue;
    if (bvh_leaf<kAnyHit>(tris, wr, ch.ref[c], ch.count[c], tmin, tbest, hit)) {
      *found = true;
      if (kAnyHit) return true;
    }
  }
  return false;
}

// Closest hit (kAnyHit = false) or any hit (true) with t in [tmin, tmax]; as meshbvh_traverse.
// load(node, o, inv, tmin, tbest, &children) tests node's child boxes against [tmin, tbest] and
// marks missed or empty slots with count -1. kStack bounds the stack (the formats' headers say why
// it suffices; the guard never fires).
template <bool kAnyHit, int W, int kStack, class Loader>
IRGS_HD bool bvh_wide_traverse(const BvhF4* tris, int32_t num_prims, const Loader& load, Vec3 o, Vec3 d,
                               float tmin, float tmax, MeshHit* hit) {
  WatertightRay wr;
  Vec3 inv;
  if (!bvh_begin_ray(num_prims, o, d, tmin, tmax, hit, &wr, &inv)) return false;
  int32_t stack[kStack];
  int sp = 0;
  int32_t node = 0;
  float tbest = tmax;
  bool found = false;
  while (true) {
    WideChildren<W> ch;
    load(node, o, inv, tmin, tbest, &ch);
    // Leaves first: a hit there lowers tbest, which can cull the internal children below.
    if (bvh_wide_leaves<kAnyHit, W>(tris, wr, ch, tmin, &tbest, hit, &found)) return true;
    // Internal children still in reach, nearest first: a sorting network on (distance, ref)
    // keys, every index fixed at compile time.
    static_assert(W == 4, "bvh_wide_traverse: four-wide nodes (eight-wide: bvh_wide8_octant_traverse)");
    uint64_t k[W];
#if defined(__CUDA_ARCH__)
#pragma unroll
#endif
    for (int c = 0; c < W; ++c)
      k[c] = (ch.count[c] == 0 && ch.tn[c] <= tbest) ? bvh_wide_key(ch.tn[c], ch.ref[c]) : ~uint64_t(0);
    bvh_sort4(k);
    if (k[0] == ~uint64_t(0)) {
      if (sp == 0) break;
      node = stack[--sp];
      continue;
    }
    // The rest farthest first, so the nearest is on top (the guard never fires: kStack above).
#if defined(__CUDA_ARCH__)
#pragma unroll
#endif
    for (int j = W - 1; j >= 1; --j)
      if (k[j] != ~uint64_t(0) && sp < kStack) stack[sp++] = static_cast<int32_t>(static_cast<uint32_t>(k[j]));
    node = static_cast<int32_t>(static_cast<uint32_t>(k[0]));
  }
  return found;
}

// One ray's walk of a wide tree for the persistent schedule: bvh.h's MeshBvhWalk (which says why a
// resumable state, why the stack is the caller's array, and why bvh_wide_traverse above stays a
// plain loop), begun by mesh_walk_begin, then one iteration of bvh_wide_traverse's loop per step
// until the ray is done.
// Visits w->node: load(node, o, inv, tmin, tbest, &children) tests its child boxes against
// [tmin, tbest] and marks missed or empty slots with count -1. True when the walk has ended.
// kStack bounds the stack (the formats' headers say why it suffices; the guard never fires).
template <bool kAnyHit, int W, int kStack, class Loader>
IRGS_HD bool bvh_wide_walk_step(const BvhF4* tris, const Loader& load, MeshBvhWalk* w, int32_t* stack) {
  WideChildren<W> ch;
  load(w->node, w->o, w->inv, w->tmin, w->tbest, &ch);
  // Leaves first: a hit there lowers tbest, which can cull the internal children below.
  if (bvh_wide_leaves<kAnyHit, W>(tris, w->wr, ch, w->tmin, &w->tbest, &w->hit, &w->found)) return true;
  // Internal children still in reach, nearest first: a sorting network on (distance, ref)
  // keys, every index fixed at compile time.
  static_assert(W == 4, "bvh_wide_walk_step: four-wide nodes (eight-wide: bvh_wide8_octant_traverse)");
  uint64_t k[W];
#if defined(__CUDA_ARCH__)
#pragma unroll
#endif
  for (int c = 0; c < W; ++c)
    k[c] = (ch.count[c] == 0 && ch.tn[c] <= w->tbest) ? bvh_wide_key(ch.tn[c], ch.ref[c]) : ~uint64_t(0);
  bvh_sort4(k);
  if (k[0] == ~uint64_t(0)) {
    if (w->sp == 0) return true;
    w->node = stack[--w->sp];
    return false;
  }
  // The rest farthest first, so the nearest is on top (the guard never fires: kStack above).
#if defined(__CUDA_ARCH__)
#pragma unroll
#endif
  for (int j = W - 1; j >= 1; --j)
    if (k[j] != ~uint64_t(0) && w->sp < kStack) stack[w->sp++] = static_cast<int32_t>(static_cast<uint32_t>(k[j]));
  w->node = static_cast<int32_t>(static_cast<uint32_t>(k[0]));
  return false;
}

// Ray octant: bit 2 set for a negative x direction, bit 1 for y, bit 0 for z.
IRGS_HD int bvh_ray_octant(Vec3 d) { return (d.x < 0.0f ? 4 : 0) | (d.y < 0.0f ? 2 : 0) | (d.z < 0.0f ? 1 : 0); }

// Index of the lowest set bit of a nonzero mask.
IRGS_HD int bvh_lowest_bit(uint32_t m) {
#if defined(__CUDA_ARCH__)
  return __ffs(static_cast<int>(m)) - 1;
#else
  return __builtin_ctz(m);
#endif
}

// Eight-wide traversal without sorting, after Ylitie, Karras and Laine 2017: the collapse puts the
// child most along direction u_s = (s & 4 ? +1 : -1, s & 2 ? +1 : -1, s & 1 ? +1 : -1) from the
// node's centre into slot s, so a ray of octant o (bvh_ray_octant) meets slot i ^ o roughly
// before slot (i + 1) ^ o: it visits its internal children in that order, the first at once, and
// keeps the rest as ONE stack entry (node << 8 | mask over i of the children still to visit), so a
// visit pushes at most one entry and the stack holds at most one per node of the current path
// (kStack >= the path bound). child_ref(node, slot) reads a child's node id from the tree when an
// entry is popped. Leaves are tested first, as bvh_wide_traverse does. Same boxes and culling by
// tbest, so the closest hit has the same t as bvh_wide_traverse's (the order differs only among
// siblings; face ids may differ only between triangles hit at exactly equal t).
template <bool kAnyHit, int kStack, class Loader, class ChildRef>
IRGS_HD bool bvh_wide8_octant_traverse(const BvhF4* tris, int32_t num_prims, const Loader& load,
                                       const ChildRef& child_ref, Vec3 o, Vec3 d, float tmin, float tmax,
                                       MeshHit* hit) {
  WatertightRay wr;
  Vec3 inv;
  if (!bvh_begin_ray(num_prims, o, d, tmin, tmax, hit, &wr, &inv)) return false;
  const int oct = bvh_ray_octant(d);
  uint64_t stack[kStack];
  int sp = 0;
  int32_t node = 0;
  float tbest = tmax;
  bool found = false;
  while (true) {
    WideChildren<8> ch;
    load(node, o, inv, tmin, tbest, &ch);
    if (bvh_wide_leaves<kAnyHit, 8>(tris, wr, ch, tmin, &tbest, hit, &found)) return true;
    uint32_t mask = 0;
#if defined(__CUDA_ARCH__)
#pragma unroll
#endif
    for (int c = 0; c < 8; ++c)
      if (ch.count[c] == 0 && ch.tn[c] <= tbest) mask |= 1u << (c ^ oct);
    if (mask != 0) {
      const int first = bvh_lowest_bit(mask) ^ oct;
      mask &= mask - 1;
      int32_t next = 0;
      // A select per slot, so that ch.ref keeps compile-time indices (registers) on the GPU.
#if defined(__CUDA_ARCH__)
#pragma unroll
#endif
      for (int c = 0; c < 8; ++c)
        if (c == first) next = ch.ref[c];
      if (mask != 0 && sp < kStack) stack[sp++] = (static_cast<uint64_t>(static_cast<uint32_t>(node)) << 8) | mask;
      node = next;
      continue;
    }
    if (sp == 0) break;
    const uint64_t top = stack[sp - 1];
    uint32_t m = static_cast<uint32_t>(top & 0xffu);
    const int32_t parent = static_cast<int32_t>(top >> 8);
    const int slot = bvh_lowest_bit(m) ^ oct;
    m &= m - 1;
    if (m != 0) {
      stack[sp - 1] = (top & ~uint64_t(0xff)) | m;
    } else {
      --sp;
    }
    node = child_ref(parent, slot);
  }
  return found;
}

}  // namespace irgspp
