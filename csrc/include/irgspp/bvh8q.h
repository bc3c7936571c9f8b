// Compressed eight-wide mesh BVH: the binary tree of bvh.h collapsed to up to eight children per
// node, the child boxes quantised to 8 bits per bound relative to the node (after Ylitie, Karras
// and Laine 2017, "Efficient incoherent ray traversal on GPUs through compressed wide BVHs"; our own
// layout and traversal).
//
// Why: incoherent rays are bound by node fetches. A four-wide node is 128 bytes for four boxes;
// this node is 96 bytes for eight, so the tree is ~3x smaller (more of it stays in L2) and a
// visit tests eight boxes from six independent 16-byte loads.
//
// Collapse (host, meshbvh_collapse8q): as bvh4.h's, to eight entries. Nodes in depth-first
// preorder, root 0. Quantisation (per node and axis a): origin p_a = the smallest child lo, scale
// s_a = 2^e_a the smallest power of two with p_a + 255 s_a >= the largest child hi (in float);
// child bounds qlo = the largest q with p + q s <= lo, qhi = the smallest q with p + q s >= hi, both
// checked in float32 with the decode below. q s is exact (8-bit integer times a power of two), so
// host and device decode p + q s to the same float; the decoded box contains the binary tree's
// (already one-ulp widened) box, and the slab test is monotone in the box, so every ray that
// reaches a binary node reaches the wide node holding it: same closest-hit t as the binary tree.
//
// Layout: node i = 24 int32 = 6 x float4
//   w0..2  p.x, p.y, p.z (float bits)      w3  e_x + 127 | (e_y + 127) << 8 | (e_z + 127) << 16
//   w4..5  qlo.x of children 0..7 (byte c % 4 of word 4 + c / 4)   w6..7  qhi.x
//   w8..9  qlo.y   w10..11 qhi.y   w12..13 qlo.z   w14..15 qhi.z
//   w16..23 child c: -1 empty; else ref << 4 | count with count 0 an internal node `ref`, count 1..8
//           a leaf of triangles [ref, ref + count) of the binary tree's triangle array (shared).
//   ref < 2^27 (checked by the collapse).
//
// Child slots (collapse): the child most along u_s = (s & 4 ? +1 : -1, s & 2 ? +1 : -1,
// s & 1 ? +1 : -1) from the node box's centre goes to slot s (greedy over child-slot pairs, largest
// dot((child box centre - node centre), u_s) first; ties to the lower child, then the lower slot),
// so the traversal (bvh_wide.h, bvh_wide8_octant_traverse) orders children by the ray's octant
// instead of sorting their distances. Empty slots may lie anywhere.
//
// Stack bound: every eight-wide node on a path contains at least its own binary node, so no path
// has more than 62 of them (bvh.h); the traversal keeps at most one entry per node of the current
// path: 64 entries suffice.
#pragma once

#include <cstdint>

#include "irgspp/bvh.h"
#include "irgspp/bvh_wide.h"

namespace irgspp {

constexpr int MESHBVH8Q_NODE_WORDS = 24;
constexpr int MESHBVH8Q_NODE_F4 = 6;
constexpr int MESHBVH8Q_STACK_SIZE = 64;
constexpr int32_t MESHBVH8Q_EMPTY = -1;
constexpr int32_t MESHBVH8Q_MAX_REF = (1 << 27) - 1;

struct MeshBvh8qView {
  const BvhF4* nodes;  // [num_nodes * 6]
  const BvhF4* tris;   // [num_prims * 3], the binary tree's triangles
  int32_t num_nodes;
  int32_t num_prims;
};

// 2^(eb - 127) for a biased exponent eb in [1, 254] (a normal float).
IRGS_HD float bvh8q_scale(uint32_t eb) { return bvh_i2f(static_cast<int32_t>(eb << 23)); }

// Decoded bound p + q s (q s exact; rt_add so neither side contracts it differently).
IRGS_HD float bvh8q_decode(float p, float s, uint32_t q) { return rt_add(p, rt_mul(static_cast<float>(q), s)); }

IRGS_HD uint32_t bvh8q_byte(float w0, float w1, int c) {
  const uint32_t w = static_cast<uint32_t>(bvh_f2i(c < 4 ? w0 : w1));
  return (w >> (8 * (c & 3))) & 0xffu;
}

IRGS_HD int32_t bvh8q_word(const BvhF4& a, const BvhF4& b, int c) { return bvh_f2i(bvh_f4_get(c < 4 ? a : b, c & 3)); }

// Loads node `node` and tests its eight child boxes (bvh_wide.h's Loader).
struct MeshBvh8qLoader {
  const BvhF4* nodes;
  IRGS_HD void operator()(int32_t node, Vec3 o, Vec3 inv, float tmin, float tbest, WideChildren<8>* ch) const {
    const BvhF4* np = nodes + MESHBVH8Q_NODE_F4 * static_cast<int64_t>(node);
    const BvhF4 h = bvh_ldg(np), qx = bvh_ldg(np + 1), qy = bvh_ldg(np + 2), qz = bvh_ldg(np + 3);
    const BvhF4 c0 = bvh_ldg(np + 4), c1 = bvh_ldg(np + 5);
    const uint32_t eb = static_cast<uint32_t>(bvh_f2i(h.w));
    const float sx = bvh8q_scale(eb & 0xffu), sy = bvh8q_scale((eb >> 8) & 0xffu), sz = bvh8q_scale((eb >> 16) & 0xffu);
#if defined(__CUDA_ARCH__)
#pragma unroll
#endif
    for (int c = 0; c < 8; ++c) {
      const int32_t e = bvh8q_word(c0, c1, c);
      ch->count[c] = MESHBVH8Q_EMPTY;
      ch->ref[c] = e >> 4;
      ch->tn[c] = 0.0f;
      if (e == MESHBVH8Q_EMPTY) continue;
      bool hit;
      ch->tn[c] = bvh_slab(bvh8q_decode(h.x, sx, bvh8q_byte(qx.x, qx.y, c)),
                           bvh8q_decode(h.x, sx, bvh8q_byte(qx.z, qx.w, c)),
                           bvh8q_decode(h.y, sy, bvh8q_byte(qy.x, qy.y, c)),
                           bvh8q_decode(h.y, sy, bvh8q_byte(qy.z, qy.w, c)),
                           bvh8q_decode(h.z, sz, bvh8q_byte(qz.x, qz.y, c)),
                           bvh8q_decode(h.z, sz, bvh8q_byte(qz.z, qz.w, c)), o, inv, tmin, tbest, &hit);
      if (hit) ch->count[c] = e & 15;
    }
  }
};

// Node id of internal child `slot` of node `node` (word 16 + slot holds ref << 4 | 0).
struct MeshBvh8qChildRef {
  const BvhF4* nodes;
  IRGS_HD int32_t operator()(int32_t node, int slot) const {
    const BvhF4 c = bvh_ldg(nodes + MESHBVH8Q_NODE_F4 * static_cast<int64_t>(node) + 4 + (slot >> 2));
    return bvh_f2i(bvh_f4_get(c, slot & 3)) >> 4;
  }
};

template <bool kAnyHit>
IRGS_HD bool meshbvh8q_traverse(const MeshBvh8qView& bvh, Vec3 o, Vec3 d, float tmin, float tmax, MeshHit* hit) {
  return bvh_wide8_octant_traverse<kAnyHit, MESHBVH8Q_STACK_SIZE>(
      bvh.tris, bvh.num_prims, MeshBvh8qLoader{bvh.nodes}, MeshBvh8qChildRef{bvh.nodes}, o, d, tmin, tmax, hit);
}

IRGS_HD bool closest_hit(const MeshBvh8qView& bvh, Vec3 o, Vec3 d, float tmin, float tmax, MeshHit* hit) {
  return meshbvh8q_traverse<false>(bvh, o, d, tmin, tmax, hit);
}

IRGS_HD bool any_hit(const MeshBvh8qView& bvh, Vec3 o, Vec3 d, float tmin, float tmax) {
  MeshHit h;
  return meshbvh8q_traverse<true>(bvh, o, d, tmin, tmax, &h);
}

}  // namespace irgspp
