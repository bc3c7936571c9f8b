// Karras-style LBVH construction steps shared by the mesh BVH (bvh.h) and the Gaussian BVH
// (gsbvh.h), written once for host and device.
//
// Karras, "Maximizing Parallelism in the Construction of BVHs, Octrees, and k-d Trees", HPG 2012:
//   1. every primitive gets a 64-bit key (30-bit Morton code of a quantised point << 32 | index),
//      so keys are unique; the keys are sorted (by the caller);
//   2. internal node i (0 <= i < n-1) of the binary radix tree over the n sorted keys is found
//      independently of the others (lbvh_node_range): the range [first, last] of sorted
//      positions below it and the split, its left child covering [first, split] and its right
//      child [split+1, last]; a child covering one position is a leaf;
//   3. bounds are filled bottom-up (lbvh_climb): each leaf walks towards the root and at every
//      node the first of its two children to arrive stops, the second (which then sees both
//      children finished) does the node's work.
// What a BVH stores per node and how it quantises points into Morton cells is its own (the two
// BVHs differ there); parent links are written into two arrays the caller lays out
// (lbvh_link_parents).
//
// Keys differ in at most 30 + 32 = 62 bits, so no root-to-leaf path is longer than 62 nodes.
#pragma once

#include <cstdint>
#include <cstring>

#include "irgspp/common.h"

namespace irgspp {

// ---- bit utilities -----------------------------------------------------------------------------

IRGS_HD int32_t bvh_f2i(float f) {
#if defined(__CUDA_ARCH__)
  return __float_as_int(f);
#else
  int32_t i;
  std::memcpy(&i, &f, sizeof(i));
  return i;
#endif
}
IRGS_HD float bvh_i2f(int32_t i) {
#if defined(__CUDA_ARCH__)
  return __int_as_float(i);
#else
  float f;
  std::memcpy(&f, &i, sizeof(f));
  return f;
#endif
}

// Load of a value another thread of the same kernel may have written (bypasses the non-coherent
// L1 on the device); used by the bottom-up pass.
IRGS_HD float bvh_ld_coherent(const float* p) {
#if defined(__CUDA_ARCH__)
  return __ldcg(p);
#else
  return *p;
#endif
}

IRGS_HD int bvh_clz64(uint64_t x) {
#if defined(__CUDA_ARCH__)
  return __clzll(static_cast<long long>(x));
#else
  return x == 0 ? 64 : __builtin_clzll(x);
#endif
}

// ---- 1. keys -----------------------------------------------------------------------------------

// Bits of a quantised coordinate per axis.
constexpr int LBVH_MORTON_BITS = 10;

// 10-bit integer -> its bits spread to every third position.
IRGS_HD uint32_t lbvh_expand_bits10(uint32_t v) {
  v &= 0x3FFu;
  v = (v | (v << 16)) & 0x030000FFu;
  v = (v | (v << 8)) & 0x0300F00Fu;
  v = (v | (v << 4)) & 0x030C30C3u;
  v = (v | (v << 2)) & 0x09249249u;
  return v;
}

// Sort key of primitive `index` whose point quantises to the cell (qx, qy, qz) (10 bits each):
// the Morton code (x bits highest) in the high word, the index in the low word. Unique per
// primitive and < 2^62, so it is also non-negative as an int64.
IRGS_HD uint64_t lbvh_morton_key(uint32_t qx, uint32_t qy, uint32_t qz, uint32_t index) {
  const uint32_t m = (lbvh_expand_bits10(qx) << 2) | (lbvh_expand_bits10(qy) << 1) | lbvh_expand_bits10(qz);
  return (static_cast<uint64_t>(m) << 32) | index;
}

// ---- 2. radix tree -----------------------------------------------------------------------------

// Length of the common prefix of sorted keys i and j; -1 when j is outside [0, n).
// Key is int64_t or uint64_t (the bits are compared as unsigned).
template <typename Key>
IRGS_HD int lbvh_delta(const Key* keys, int64_t n, int64_t i, int64_t j) {
  if (j < 0 || j >= n) return -1;
  return bvh_clz64(static_cast<uint64_t>(keys[i]) ^ static_cast<uint64_t>(keys[j]));
}

// Internal node i of the radix tree: sorted positions [first, last] below it; its left child
// covers [first, split], its right child [split+1, last].
struct LbvhRange {
  int64_t first, last, split;
};
// Whether a child covers one sorted position (is a leaf).
IRGS_HD bool lbvh_left_is_leaf(const LbvhRange& r) { return r.first == r.split; }
IRGS_HD bool lbvh_right_is_leaf(const LbvhRange& r) { return r.last == r.split + 1; }

// Range and split of internal node i (0 <= i < n-1, n >= 2) over n sorted unique keys.
template <typename Key>
IRGS_HD LbvhRange lbvh_node_range(const Key* keys, int64_t n, int64_t i) {
  // Direction of the range: towards the neighbour sharing the longer prefix.
  const int d = lbvh_delta(keys, n, i, i + 1) > lbvh_delta(keys, n, i, i - 1) ? 1 : -1;
  const int dmin = lbvh_delta(keys, n, i, i - d);
  // Other end j: exponential then binary search for the farthest key sharing more than dmin bits.
  int64_t lmax = 2;
  while (lbvh_delta(keys, n, i, i + lmax * d) > dmin) lmax *= 2;
  int64_t l = 0;
  for (int64_t t = lmax / 2; t >= 1; t /= 2) {
    if (lbvh_delta(keys, n, i, i + (l + t) * d) > dmin) l += t;
  }
  const int64_t j = i + l * d;
  // Split: binary search for the last key sharing more than the node's prefix with key i.
  const int dnode = lbvh_delta(keys, n, i, j);
  int64_t s = 0;
  int64_t t = l;
  do {
    t = (t + 1) >> 1;
    if (lbvh_delta(keys, n, i, i + (s + t) * d) > dnode) s += t;
  } while (t > 1);
  LbvhRange r;
  r.split = i + s * d + (d < 0 ? -1 : 0);
  r.first = i < j ? i : j;
  r.last = i < j ? j : i;
  return r;
}

// Parent links of internal node i's two children: leaf_parents[k] is the parent of the leaf at
// sorted position k, node_parents[c] the parent of internal node c (two views of one array in
// both BVHs, laid out differently).
IRGS_HD void lbvh_link_parents(const LbvhRange& r, int64_t i, int32_t* leaf_parents, int32_t* node_parents) {
  (lbvh_left_is_leaf(r) ? leaf_parents : node_parents)[r.split] = static_cast<int32_t>(i);
  (lbvh_right_is_leaf(r) ? leaf_parents : node_parents)[r.split + 1] = static_cast<int32_t>(i);
}

// ---- 3. bottom-up pass -------------------------------------------------------------------------

// Counts an arrival at a node (counter starts at 0); true for the second of its two children.
// On the device this thread's earlier stores are published before the increment, and the second
// arriver sees the first one's stores afterwards (read them with bvh_ld_coherent).
IRGS_HD bool lbvh_second_arrival(int32_t* counter) {
#if defined(__CUDA_ARCH__)
  __threadfence();
  if (atomicAdd(counter, 1) == 0) return false;
  __threadfence();
  return true;
#else
  return __atomic_fetch_add(counter, 1, __ATOMIC_ACQ_REL) != 0;
#endif
}

// Climbs from internal node p (the parent of a finished leaf; < 0: nothing to do) towards the root,
// calling emit(node) at every node this walk reaches second; node_parents[c] is the parent of
// internal node c (< 0 for the root), counters[c] its arrival count.
template <class Emit>
IRGS_HD void lbvh_climb(int32_t* counters, const int32_t* node_parents, int64_t p, Emit&& emit) {
  while (p >= 0) {
    if (!lbvh_second_arrival(counters + p)) return;
    emit(p);
    p = node_parents[p];
  }
}

}  // namespace irgspp
