// Triangle-mesh BVH: node layout, LBVH build steps and traversal, written once for host and device.
//
// The C++ CPU path (csrc/meshbvh/meshbvh_cpu.cpp) and the CUDA path (meshbvh_cuda.cu) call the
// same functions below, so the CPU tests validate the CUDA logic; only the loops around them
// (OpenMP vs one thread per element, sequential vs atomic bottom-up pass) differ.
//
// Build (the Karras 2012 LBVH steps of lbvh.h): triangles are sorted by the 64-bit key (30-bit
// Morton code of the centroid << 32 | triangle index); internal node i of the binary radix tree
// over the sorted keys is found independently of the others (meshbvh_topology_node); boxes are
// filled bottom-up, a node being written by whichever child arrives second (meshbvh_bottom_up).
// Subtrees covering at most `max_leaf` triangles become leaves (their triangles are contiguous in
// sorted order).
//
// Layout (Aila & Laine 2009 style, one 64-byte node holding both children's boxes):
//   node i = 4 x float4
//     n0 = (L.lo.x, L.hi.x, L.lo.y, L.hi.y)
//     n1 = (R.lo.x, R.hi.x, R.lo.y, R.hi.y)
//     n2 = (L.lo.z, L.hi.z, R.lo.z, R.hi.z)
//     n3 = int bits (refL, refR, countL, countR)
//   count == 0: ref is an internal node index; count >= 1: a leaf of triangles [ref, ref+count).
//   The root is node 0.
//   triangle k (sorted order) = 3 x float4: (p0.xyz, face id as int bits), (p1.xyz, 0), (p2.xyz, 0)
// so a leaf is tested with contiguous loads.
//
// Stack depth: every level of the radix tree splits on one more key bit. Keys have at most
// 30 + 32 = 62 bits that vary, so no path is longer than 62 and MESHBVH_STACK_SIZE = 64 always
// suffices (the guard in the traversal can never fire).
#pragma once

#include <cstdint>

#include "irgspp/common.h"
#include "irgspp/lbvh.h"
#include "irgspp/raytri.h"
#include "irgspp/vec.h"

namespace irgspp {

// Traversal stack entries per ray (see the depth argument above).
constexpr int MESHBVH_STACK_SIZE = 64;
// Upper bound of the leaf-size parameter: larger leaves cost more triangle tests than they save.
constexpr int MESHBVH_MAX_LEAF_LIMIT = 8;
// Slab distances (lo - o) * (1/d) carry a relative error of at most 3 float32 roundings
// (gamma_3 = 3u / (1 - 3u), u = 2^-24); widening each box interval by 2 gamma_3 keeps the box test
// conservative (pbrt-v3 section 3.9.2), which watertightness needs for boxes of zero thickness.
constexpr float MESHBVH_BOX_PAD = 2.0f * (3.0f * 5.9604645e-8f) / (1.0f - 3.0f * 5.9604645e-8f);
// |d| components below this are replaced by +-this before 1/d, so 0 * (1/d) is never NaN.
constexpr float MESHBVH_MIN_DIR = 1e-30f;

struct alignas(16) BvhF4 {
  float x, y, z, w;
};

struct BvhBox {
  Vec3 lo, hi;
};

// What a fused kernel needs to trace: the two arrays of a built BVH (raw device or host pointers).
struct MeshBvhView {
  const BvhF4* nodes;  // [num_nodes * 4]
  const BvhF4* tris;   // [num_prims * 3]
  int32_t num_nodes;
  int32_t num_prims;
};

struct MeshHit {
  float t;       // ray parameter of the hit (origin + t * dir), +inf on a miss
  int32_t face;  // index into the original faces array, -1 on a miss
  float b1, b2;  // barycentric weights of the face's 2nd and 3rd vertex (Embree's u, v)
};

// Component c (0..3: x, y, z, w) of a node float4; c is a compile-time constant in unrolled loops.
IRGS_HD float bvh_f4_get(const BvhF4& q, int c) { return c == 0 ? q.x : c == 1 ? q.y : c == 2 ? q.z : q.w; }

// Read-only load (texture path on the device) of a node / triangle float4.
IRGS_HD BvhF4 bvh_ldg(const BvhF4* p) {
#if defined(__CUDA_ARCH__)
  const float4 v = __ldg(reinterpret_cast<const float4*>(p));
  return BvhF4{v.x, v.y, v.z, v.w};
#else
  return *p;
#endif
}

// ---------------------------------------------------------------------------------------------
// build steps

// Cell of a coordinate x in [0, 1] (mesh BVH quantisation: floor(x * 1024) clamped to [0, 1023]).
IRGS_HD uint32_t morton_quantize10(float x) {
  const float s = rt_mul(x, 1024.0f);
  // NaN and negatives -> 0, >= 1 -> 1023.
  if (!(s > 0.0f)) return 0u;
  if (s >= 1023.0f) return 1023u;
  return static_cast<uint32_t>(s);
}

// Centroid of face i, in rounding-exact operations so CPU and CUDA builds get the same keys.
IRGS_HD Vec3 meshbvh_centroid(const float* verts, const int32_t* faces, int64_t i) {
  const int64_t a = faces[3 * i], b = faces[3 * i + 1], c = faces[3 * i + 2];
  constexpr float kThird = 1.0f / 3.0f;
  return make_vec3(rt_mul(rt_add(rt_add(verts[3 * a], verts[3 * b]), verts[3 * c]), kThird),
                   rt_mul(rt_add(rt_add(verts[3 * a + 1], verts[3 * b + 1]), verts[3 * c + 1]), kThird),
                   rt_mul(rt_add(rt_add(verts[3 * a + 2], verts[3 * b + 2]), verts[3 * c + 2]), kThird));
}

// Sort key of triangle `index` with centroid c inside the box [lo, lo + 1/inv_extent].
// Unique per triangle (the index fills the low 32 bits); non-negative as an int64.
IRGS_HD int64_t meshbvh_morton_key(Vec3 c, Vec3 lo, Vec3 inv_extent, uint32_t index) {
  const uint32_t x = morton_quantize10(rt_mul(rt_sub(c.x, lo.x), inv_extent.x));
  const uint32_t y = morton_quantize10(rt_mul(rt_sub(c.y, lo.y), inv_extent.y));
  const uint32_t z = morton_quantize10(rt_mul(rt_sub(c.z, lo.z), inv_extent.z));
  return static_cast<int64_t>(lbvh_morton_key(x, y, z, index));
}

// Sort key of a ray (meshbvh_ray_order): its direction octant (3 bits: the signs of d), then the
// 27-bit Morton code of its origin quantised to 2^9 cells per axis of the box [lo, lo + 1/inv);
// rays that trace nothing (an empty or NaN t range, non-finite origin or direction) get
// MESHBVH_RAY_KEY_IDLE and so sort last, where whole warps of them end at once. Rays with equal
// keys start in the same cell and point into the same octant: their walks share most nodes.
constexpr int32_t MESHBVH_RAY_KEY_IDLE = int32_t(1) << 30;

IRGS_HD int32_t meshbvh_ray_key(Vec3 o, Vec3 d, float tmin, float tmax, Vec3 lo, Vec3 inv) {
  const bool finite = rt_finite(o.x) && rt_finite(o.y) && rt_finite(o.z) && rt_finite(d.x) && rt_finite(d.y) &&
                      rt_finite(d.z);
  if (!(tmin <= tmax) || !finite) return MESHBVH_RAY_KEY_IDLE;
  // morton_quantize10 maps [0, 1) to 0..1023 (NaN and negatives to 0); >> 1 keeps 9 bits.
  const uint32_t x = morton_quantize10(rt_mul(rt_sub(o.x, lo.x), inv.x)) >> 1;
  const uint32_t y = morton_quantize10(rt_mul(rt_sub(o.y, lo.y), inv.y)) >> 1;
  const uint32_t z = morton_quantize10(rt_mul(rt_sub(o.z, lo.z), inv.z)) >> 1;
  const uint32_t code = (lbvh_expand_bits10(x) << 2) | (lbvh_expand_bits10(y) << 1) | lbvh_expand_bits10(z);
  const uint32_t octant = (d.x < 0.0f ? 4u : 0u) | (d.y < 0.0f ? 2u : 0u) | (d.z < 0.0f ? 1u : 0u);
  return static_cast<int32_t>((octant << 27) | code);
}

// Internal node i (0 <= i < n-1) of the radix tree over the n sorted keys: children[4i..4i+3] =
// (left, right, first, last) with child references >= 0 internal node, < 0 leaf ~k (sorted
// position k) and [first, last] the sorted triangles below it; parents[k] is set for a leaf child
// at sorted position k, parents[n + c] for an internal child c.
IRGS_HD void meshbvh_topology_node(const int64_t* keys, int64_t n, int64_t i, int32_t* children, int32_t* parents) {
  const LbvhRange r = lbvh_node_range(keys, n, i);
  const int32_t split = static_cast<int32_t>(r.split);
  children[4 * i] = lbvh_left_is_leaf(r) ? ~split : split;
  children[4 * i + 1] = lbvh_right_is_leaf(r) ? ~(split + 1) : split + 1;
  children[4 * i + 2] = static_cast<int32_t>(r.first);
  children[4 * i + 3] = static_cast<int32_t>(r.last);
  lbvh_link_parents(r, i, parents, parents + n);
}

// Triangle k of the sorted order, copied from the mesh (face = order[k]).
IRGS_HD void meshbvh_write_triangle(const float* verts, const int32_t* faces, int32_t face, BvhF4* tri3) {
  for (int c = 0; c < 3; ++c) {
    const int64_t v = faces[3 * static_cast<int64_t>(face) + c];
    tri3[c] = BvhF4{verts[3 * v], verts[3 * v + 1], verts[3 * v + 2], c == 0 ? bvh_i2f(face) : 0.0f};
  }
}

IRGS_HD BvhBox bvh_tri_box(const BvhF4* tris, int64_t k) {
  const BvhF4 a = tris[3 * k], b = tris[3 * k + 1], c = tris[3 * k + 2];
  BvhBox box;
  box.lo = make_vec3(fminf(a.x, fminf(b.x, c.x)), fminf(a.y, fminf(b.y, c.y)), fminf(a.z, fminf(b.z, c.z)));
  box.hi = make_vec3(fmaxf(a.x, fmaxf(b.x, c.x)), fmaxf(a.y, fmaxf(b.y, c.y)), fmaxf(a.z, fmaxf(b.z, c.z)));
  return box;
}

IRGS_HD BvhBox bvh_load_box(const float* boxes, int64_t i) {
  const float* p = boxes + 6 * i;
  BvhBox b;
  b.lo = make_vec3(bvh_ld_coherent(p), bvh_ld_coherent(p + 1), bvh_ld_coherent(p + 2));
  b.hi = make_vec3(bvh_ld_coherent(p + 3), bvh_ld_coherent(p + 4), bvh_ld_coherent(p + 5));
  return b;
}

// Box of a child reference and its node-layout (ref, count), collapsing small subtrees to leaves.
IRGS_HD BvhBox meshbvh_child(const int32_t* children, const BvhF4* tris, const float* boxes, int32_t ref,
                             int32_t max_leaf, int32_t* ref_out, int32_t* count_out) {
  if (ref < 0) {
    *ref_out = ~ref;
    *count_out = 1;
    return bvh_tri_box(tris, ~ref);
  }
  const int32_t first = children[4 * static_cast<int64_t>(ref) + 2];
  const int32_t last = children[4 * static_cast<int64_t>(ref) + 3];
  if (last - first + 1 <= max_leaf) {
    *ref_out = first;
    *count_out = last - first + 1;
  } else {
    *ref_out = ref;
    *count_out = 0;
  }
  return bvh_load_box(boxes, ref);
}

// The neighbouring float below / above x (x finite). Child boxes are stored widened by one ulp:
// a ray parallel to a box face (d = 0 on that axis, 1/d clamped to 1e30) whose origin lies
// exactly on the face would otherwise get a slab interval [-1e30, 0] and skip geometry on the
// face; with the widened box (hi' - o) > 0 and the interval is (-1e30, +1e30 * ulp), while a
// ray exactly on a widened face cannot hit anything inside.
IRGS_HD float bvh_next_down(float x) {
  if (x == 0.0f) return -bvh_i2f(1);  // smallest denormal
  const int32_t i = bvh_f2i(x);
  return bvh_i2f(x > 0.0f ? i - 1 : i + 1);
}
IRGS_HD float bvh_next_up(float x) {
  if (x == 0.0f) return bvh_i2f(1);
  const int32_t i = bvh_f2i(x);
  return bvh_i2f(x > 0.0f ? i + 1 : i - 1);
}

// Writes node p (both children done) and its own box boxes[p].
IRGS_HD void meshbvh_emit_node(const int32_t* children, const BvhF4* tris, float* boxes, int64_t p,
                               int32_t max_leaf, BvhF4* nodes) {
  int32_t rl, rr, cl, cr;
  const BvhBox L = meshbvh_child(children, tris, boxes, children[4 * p], max_leaf, &rl, &cl);
  const BvhBox R = meshbvh_child(children, tris, boxes, children[4 * p + 1], max_leaf, &rr, &cr);
  BvhF4* n = nodes + 4 * p;
  n[0] = BvhF4{bvh_next_down(L.lo.x), bvh_next_up(L.hi.x), bvh_next_down(L.lo.y), bvh_next_up(L.hi.y)};
  n[1] = BvhF4{bvh_next_down(R.lo.x), bvh_next_up(R.hi.x), bvh_next_down(R.lo.y), bvh_next_up(R.hi.y)};
  n[2] = BvhF4{bvh_next_down(L.lo.z), bvh_next_up(L.hi.z), bvh_next_down(R.lo.z), bvh_next_up(R.hi.z)};
  n[3] = BvhF4{bvh_i2f(rl), bvh_i2f(rr), bvh_i2f(cl), bvh_i2f(cr)};
  float* b = boxes + 6 * p;
  b[0] = fminf(L.lo.x, R.lo.x);
  b[1] = fminf(L.lo.y, R.lo.y);
  b[2] = fminf(L.lo.z, R.lo.z);
  b[3] = fmaxf(L.hi.x, R.hi.x);
  b[4] = fmaxf(L.hi.y, R.hi.y);
  b[5] = fmaxf(L.hi.z, R.hi.z);
}

// Bottom-up pass from the leaf at sorted position k (its triangle written): climbs towards the
// root, the second child to arrive at a node writes it (flags[n-1] start at 0).
IRGS_HD void meshbvh_bottom_up(const int32_t* children, const int32_t* parents, int64_t n, int32_t max_leaf,
                               const BvhF4* tris, float* boxes, int32_t* flags, BvhF4* nodes, int64_t k) {
  lbvh_climb(flags, parents + n, parents[k],
             [&](int64_t p) { meshbvh_emit_node(children, tris, boxes, p, max_leaf, nodes); });
}

// ---------------------------------------------------------------------------------------------
// traversal

IRGS_HD float bvh_safe_inv(float d) {
  const float a = fabsf(d) < MESHBVH_MIN_DIR ? (d < 0.0f ? -MESHBVH_MIN_DIR : MESHBVH_MIN_DIR) : d;
  return 1.0f / a;
}

// Slab test of one box against [tmin, tmax]: *hit says whether the padded interval overlaps it;
// returns the entry distance (used to order children).
IRGS_HD float bvh_slab(float lox, float hix, float loy, float hiy, float loz, float hiz, Vec3 o, Vec3 inv,
                       float tmin, float tmax, bool* hit) {
  const float x0 = rt_mul(rt_sub(lox, o.x), inv.x), x1 = rt_mul(rt_sub(hix, o.x), inv.x);
  const float y0 = rt_mul(rt_sub(loy, o.y), inv.y), y1 = rt_mul(rt_sub(hiy, o.y), inv.y);
  const float z0 = rt_mul(rt_sub(loz, o.z), inv.z), z1 = rt_mul(rt_sub(hiz, o.z), inv.z);
  float tn = fmaxf(fmaxf(fminf(x0, x1), fminf(y0, y1)), fminf(z0, z1));
  float tf = fminf(fminf(fmaxf(x0, x1), fmaxf(y0, y1)), fmaxf(z0, z1));
  // rt_* so the device never contracts these into FMAs: CPU and CUDA visit the same boxes.
  tn = rt_sub(tn, rt_mul(fabsf(tn), MESHBVH_BOX_PAD));
  tf = rt_add(tf, rt_mul(fabsf(tf), MESHBVH_BOX_PAD));
  tn = fmaxf(tn, tmin);
  tf = fminf(tf, tmax);
  *hit = tn <= tf;
  return tn;
}

// Clears *hit; false when the ray can hit nothing (empty tree, empty t range, degenerate ray),
// else the sheared ray of the watertight test and the clamped reciprocal direction.
IRGS_HD bool bvh_begin_ray(int32_t num_prims, Vec3 o, Vec3 d, float tmin, float tmax, MeshHit* hit,
                           WatertightRay* wr, Vec3* inv) {
  hit->t = INFINITY;
  hit->face = -1;
  hit->b1 = 0.0f;
  hit->b2 = 0.0f;
  if (num_prims <= 0 || !(tmin <= tmax)) return false;
  *wr = make_watertight_ray(o, d);
  if (!wr->valid) return false;
  *inv = make_vec3(bvh_safe_inv(d.x), bvh_safe_inv(d.y), bvh_safe_inv(d.z));
  return true;
}

// Tests the leaf's triangles [first, first + count) with t in [tmin, *tbest]; each hit lowers
// *tbest and is written to *hit. Returns whether one was found (any-hit: stops at the first).
template <bool kAnyHit>
IRGS_HD bool bvh_leaf(const BvhF4* tris, const WatertightRay& wr, int32_t first, int32_t count, float tmin,
                      float* tbest, MeshHit* hit) {
  bool found = false;
  for (int32_t k = first; k < first + count; ++k) {
    const BvhF4* tp = tris + 3 * static_cast<int64_t>(k);
    const BvhF4 a = bvh_ldg(tp), b = bvh_ldg(tp + 1), e = bvh_ldg(tp + 2);
    float t, b1, b2;
    if (intersect_triangle_watertight(wr, make_vec3(a.x, a.y, a.z), make_vec3(b.x, b.y, b.z),
                                      make_vec3(e.x, e.y, e.z), tmin, *tbest, &t, &b1, &b2)) {
      found = true;
      *tbest = t;
      hit->t = t;
      hit->face = bvh_f2i(a.w);
      hit->b1 = b1;
      hit->b2 = b2;
      if (kAnyHit) return true;
    }
  }
  return found;
}

// Closest hit (kAnyHit = false) or any hit (true) with t in [tmin, tmax]. Returns whether a hit
// was found; fills *hit (closest: the nearest one; any-hit: the first one found).
template <bool kAnyHit>
IRGS_HD bool meshbvh_traverse(const MeshBvhView& bvh, Vec3 o, Vec3 d, float tmin, float tmax, MeshHit* hit) {
  WatertightRay wr;
  Vec3 inv;
  if (!bvh_begin_ray(bvh.num_prims, o, d, tmin, tmax, hit, &wr, &inv)) return false;
  int32_t stack[MESHBVH_STACK_SIZE];
  int sp = 0;
  int32_t node = 0;
  float tbest = tmax;
  bool found = false;
  while (true) {
    const BvhF4* np = bvh.nodes + 4 * static_cast<int64_t>(node);
    const BvhF4 n0 = bvh_ldg(np), n1 = bvh_ldg(np + 1), n2 = bvh_ldg(np + 2), n3 = bvh_ldg(np + 3);
    bool hitL, hitR;
    const float nearL = bvh_slab(n0.x, n0.y, n0.z, n0.w, n2.x, n2.y, o, inv, tmin, tbest, &hitL);
    const float nearR = bvh_slab(n1.x, n1.y, n1.z, n1.w, n2.z, n2.w, o, inv, tmin, tbest, &hitR);
    const int32_t refs[2] = {bvh_f2i(n3.x), bvh_f2i(n3.y)};
    const int32_t counts[2] = {bvh_f2i(n3.z), bvh_f2i(n3.w)};
    bool trav[2] = {false, false};
    const bool hits[2] = {hitL, hitR};
#if defined(__CUDA_ARCH__)
#pragma unroll
#endif
    for (int c = 0; c < 2; ++c) {
      if (!hits[c]) continue;
      if (counts[c] == 0) {
        trav[c] = true;
        continue;
      }
      if (bvh_leaf<kAnyHit>(bvh.tris, wr, refs[c], counts[c], tmin, &tbest, hit)) {
        found = true;
        if (kAnyHit) return true;
      }
    }
    // A leaf hit may have moved tbest closer than an internal child's box.
    const bool goL = trav[0] && nearL <= tbest;
    const bool goR = trav[1] && nearR <= tbest;
    if (goL && goR) {
      const bool left_first = nearL <= nearR;
      if (sp < MESHBVH_STACK_SIZE) stack[sp++] = left_first ? refs[1] : refs[0];
      node = left_first ? refs[0] : refs[1];
    } else if (goL) {
      node = refs[0];
    } else if (goR) {
      node = refs[1];
    } else {
      if (sp == 0) break;
      node = stack[--sp];
    }
  }
  return found;
}

// One ray's traversal as a resumable state (a "walk") for the persistent schedule
// (irgspp/bvh_lanes.h): mesh_walk_begin sets it up, walk_step makes one iteration of
// meshbvh_traverse's loop above (one node visit, its leaf children tested) and says when the ray
// is done, so that a lane can start its next ray in the same loop. The steps are meshbvh_traverse's
// loop body: a ray visits the same nodes in the same order and gets the same result bit for bit
// (tests/test_mesh_tracer.py compares the schedules). meshbvh_traverse itself stays a plain loop:
// written over the walk, the relighting kernel that inlines it went from 80 registers with 556
// bytes of spill stores to 128 registers (ptxas -v, sm_90), a change its timings have not seen. The traversal
// stack is the caller's array (MESHBVH_STACK_SIZE entries), not a member: a struct holding only
// scalars stays in registers on the GPU, where an array member would take the whole struct to
// local memory.
struct MeshBvhWalk {
  WatertightRay wr;
  Vec3 o, inv;
  float tmin, tbest;
  int32_t node;
  int sp;
  bool found;
  MeshHit hit;  // the nearest hit so far (any-hit: the first one found)
};

// False when the ray can hit nothing (w->hit then holds the miss and there is nothing to step).
// Shared by the binary and the wide walks (bvh_wide.h).
IRGS_HD bool mesh_walk_begin(int32_t num_prims, MeshBvhWalk* w, Vec3 o, Vec3 d, float tmin, float tmax) {
  w->found = false;
  if (!bvh_begin_ray(num_prims, o, d, tmin, tmax, &w->hit, &w->wr, &w->inv)) return false;
  w->o = o;
  w->tmin = tmin;
  w->tbest = tmax;
  w->node = 0;
  w->sp = 0;
  return true;
}

// Visits node w->node; true when the traversal has ended (w->found, w->hit: the result).
template <bool kAnyHit>
IRGS_HD bool walk_step(const MeshBvhView& bvh, MeshBvhWalk* w, int32_t* stack) {
  const BvhF4* np = bvh.nodes + 4 * static_cast<int64_t>(w->node);
  const BvhF4 n0 = bvh_ldg(np), n1 = bvh_ldg(np + 1), n2 = bvh_ldg(np + 2), n3 = bvh_ldg(np + 3);
  bool hitL, hitR;
  const float nearL = bvh_slab(n0.x, n0.y, n0.z, n0.w, n2.x, n2.y, w->o, w->inv, w->tmin, w->tbest, &hitL);
  const float nearR = bvh_slab(n1.x, n1.y, n1.z, n1.w, n2.z, n2.w, w->o, w->inv, w->tmin, w->tbest, &hitR);
  const int32_t refs[2] = {bvh_f2i(n3.x), bvh_f2i(n3.y)};
  const int32_t counts[2] = {bvh_f2i(n3.z), bvh_f2i(n3.w)};
  bool trav[2] = {false, false};
  const bool hits[2] = {hitL, hitR};
#if defined(__CUDA_ARCH__)
#pragma unroll
#endif
  for (int c = 0; c < 2; ++c) {
    if (!hits[c]) continue;
    if (counts[c] == 0) {
      trav[c] = true;
      continue;
    }
    if (bvh_leaf<kAnyHit>(bvh.tris, w->wr, refs[c], counts[c], w->tmin, &w->tbest, &w->hit)) {
      w->found = true;
      if (kAnyHit) return true;
    }
  }
  // A leaf hit may have moved tbest closer than an internal child's box.
  const bool goL = trav[0] && nearL <= w->tbest;
  const bool goR = trav[1] && nearR <= w->tbest;
  if (goL && goR) {
    const bool left_first = nearL <= nearR;
    if (w->sp < MESHBVH_STACK_SIZE) stack[w->sp++] = left_first ? refs[1] : refs[0];
    w->node = left_first ? refs[0] : refs[1];
  } else if (goL) {
    w->node = refs[0];
  } else if (goR) {
    w->node = refs[1];
  } else {
    if (w->sp == 0) return true;
    w->node = stack[--w->sp];
  }
  return false;
}

// Traversal stack entries a walk of the view needs (bvh4.h adds the four-wide tree's).
template <class View>
struct MeshWalkStack;
template <>
struct MeshWalkStack<MeshBvhView> {
  static constexpr int value = MESHBVH_STACK_SIZE;
};

IRGS_HD bool closest_hit(const MeshBvhView& bvh, Vec3 o, Vec3 d, float tmin, float tmax, MeshHit* hit) {
  return meshbvh_traverse<false>(bvh, o, d, tmin, tmax, hit);
}

IRGS_HD bool any_hit(const MeshBvhView& bvh, Vec3 o, Vec3 d, float tmin, float tmax) {
  MeshHit h;
  return meshbvh_traverse<true>(bvh, o, d, tmin, tmax, &h);
}

}  // namespace irgspp
