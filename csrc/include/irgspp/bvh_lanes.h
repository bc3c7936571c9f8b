// Persistent schedule of the mesh ray queries, written once for host and device: each lane (a
// thread of a launch sized to the resident threads on the GPU, an OpenMP work item on the CPU)
// takes rays lane, lane + lanes, lane + 2 lanes, ... and runs them through ONE loop whose every
// iteration is either "start the next ray" or "one node visit of the current ray" (bvh.h's walks).
//
// Why: with one thread per ray (the grid launch), a warp of 32 incoherent rays runs until its
// slowest ray ends, the finished lanes idle. Nsight Compute on the 1M-triangle benchmark (H100,
// benchmarks/results/logs/h100_2026-12-25_s26_ncu_mesh_trace.txt) counts 4.3 active threads per
// warp instruction of 32 on the binary tree (6.5 on the four-wide one) while the kernel is
// issue-bound: idle lanes are most of the cost. Here a lane whose ray ended starts its next ray
// in the next iteration of the same loop, so the warp keeps its lanes busy until the lanes run out
// of rays (each lane's total work is a sum over ~R / lanes rays, which evens out across lanes).
// A ray's own walk is the same as in the grid launch, so the results are identical bit for bit.
#pragma once

#include <cstdint>
#include <type_traits>

#include "irgspp/bvh.h"
#include "irgspp/bvh4.h"
#include "irgspp/lanes.h"

namespace irgspp {

// Rays in and results out of the mesh queries (the ops' raw arrays; tmin / tmax stride 0 or 1).
struct MeshRayIO {
  const float* origins;  // [R,3]
  const float* dirs;     // [R,3]
  const float* tmin;
  int64_t tmin_stride;
  const float* tmax;
  int64_t tmax_stride;
  int64_t R;
  float* t_out;        // closest hit: [R]
  int64_t* face_out;   // [R]
  float* bary_out;     // [R,2]
  bool* occluded_out;  // any hit: [R]

  IRGS_HD float ld(const float* p) const {
#if defined(__CUDA_ARCH__)
    return __ldg(p);
#else
    return *p;
#endif
  }
  IRGS_HD void load(int64_t r, Vec3* o, Vec3* d, float* t0, float* t1) const {
    *o = make_vec3(ld(origins + 3 * r), ld(origins + 3 * r + 1), ld(origins + 3 * r + 2));
    *d = make_vec3(ld(dirs + 3 * r), ld(dirs + 3 * r + 1), ld(dirs + 3 * r + 2));
    *t0 = ld(tmin + r * tmin_stride);
    *t1 = ld(tmax + r * tmax_stride);
  }
  template <bool kAnyHit>
  IRGS_HD void emit(int64_t r, bool found, const MeshHit& h) const {
    if constexpr (kAnyHit) {
      occluded_out[r] = found;
    } else {
      t_out[r] = h.t;
      face_out[r] = h.face;
      bary_out[2 * r] = h.b1;
      bary_out[2 * r + 1] = h.b2;
    }
  }
};

// Leaf children a deferring walk (kDefer below) has met but not tested yet.
struct MeshPendingLeaves {
  int32_t first[2], count[2];
  int n;
};

// The binary walk's step with its leaves deferred: a leaf child whose box the ray crosses is queued
// (tested at once only when two are already queued), so that the triangle tests, the long divergent
// part of a visit, can run for many lanes of a warp together (meshbvh_lane_loop's kDefer). The
// boxes meanwhile are culled against the closest hit found so far, which a queued leaf may still
// lower: a conservative bound, so the walk may visit more nodes but finds the same closest t. Which
// of several triangles hit at exactly the same t is reported may differ from the grid launch's
// (it is the first one tested). Closest hit only.
IRGS_HD bool walk_step_deferred(const MeshBvhView& bvh, MeshBvhWalk* w, int32_t* stack, MeshPendingLeaves* pend) {
  return walk_step<false>(bvh, w, stack, [&](int32_t first, int32_t count) {
    if (pend->n < 2) {
      pend->first[pend->n] = first;
      pend->count[pend->n] = count;
      ++pend->n;
    } else {
      walk_leaf<false>(bvh.tris, w, first, count);
    }
    return false;
  });
}

// Tests the queued leaves in the order they were met.
IRGS_HD void walk_flush_leaves(const MeshBvhView& bvh, MeshBvhWalk* w, MeshPendingLeaves* pend) {
  for (int j = 0; j < pend->n; ++j) walk_leaf<false>(bvh.tris, w, pend->first[j], pend->count[j]);
  pend->n = 0;
}

// One lane of the persistent schedule (see the top of this file): rays lane, lane + lanes, ...
// kBatch: idle lanes start their next rays only together (lanes_batch_ready), so that the ray set-up
// (loads, the watertight shear, three divisions) runs for many lanes at once; the lanes that wait
// idle meanwhile. Which costs less is a GPU measurement (schedule "persistent-batch").
// kDefer (binary tree, closest hit; schedule "persistent-defer"): the walk queues its leaves
// (walk_step_deferred) and a lane tests them when half of the warp's live lanes have some queued
// (lanes_batch_ready), or when it has nothing else to visit; the ray's result is final once both
// its nodes and its queue are done.
template <bool kAnyHit, bool kBatch = false, bool kDefer = false, class View>
IRGS_HD void meshbvh_lane_loop(const View& bvh, const MeshRayIO& io, int64_t lane, int64_t lanes) {
  static_assert(!kDefer || (!kAnyHit && std::is_same<View, MeshBvhView>::value),
                "deferred leaves: closest hit on the binary tree only");
  MeshBvhWalk w;
  int32_t stack[MeshWalkStack<View>::value];
  w.hit = MeshHit{INFINITY, -1, 0.0f, 0.0f};  // every mesh_walk_begin sets it again; for the compilers' sake
  MeshPendingLeaves pend;
  pend.n = 0;
  bool walking = false;  // kDefer: nodes left to visit
  int64_t r = lane;
  bool active = false;
  while (true) {
    const bool start = kBatch ? lanes_batch_ready(!active) : !active;
    if (!active) {
      if (!start) continue;
      if (r >= io.R) break;
      Vec3 o, d;
      float t0, t1;
      io.load(r, &o, &d, &t0, &t1);
      if (!mesh_walk_begin(bvh.num_prims, &w, o, d, t0, t1)) {
        io.emit<kAnyHit>(r, false, w.hit);
        r += lanes;
        continue;
      }
      active = true;
      if constexpr (kDefer) {
        walking = true;
        pend.n = 0;
      }
    }
    if constexpr (kDefer) {
#if defined(__CUDA_ARCH__)
      const bool flush = lanes_batch_ready(pend.n > 0);
#else
      // The CPU has no warp to wait for; it flushes mid-walk only sometimes (a full queue at an odd
      // stack depth), so that its tests cover what a GPU lane may do: leaves tested several visits
      // late, at the walk's end, and inline past a full queue.
      const bool flush = pend.n == 2 && (w.sp & 1) != 0;
#endif
      if (pend.n > 0 && (flush || !walking)) walk_flush_leaves(bvh, &w, &pend);
      if (walking && walk_step_deferred(bvh, &w, stack, &pend)) walking = false;
      if (!walking && pend.n == 0) {
        io.emit<kAnyHit>(r, w.found, w.hit);
        active = false;
        r += lanes;
      }
    } else if (walk_step<kAnyHit>(bvh, &w, stack)) {
      io.emit<kAnyHit>(r, w.found, w.hit);
      active = false;
      r += lanes;
    }
  }
}

}  // namespace irgspp
