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
  // Launch index i traces ray order[i] and writes its result there (a permutation of [0, R) from
  // meshbvh_ray_order, so that similar rays share a warp); nullptr: ray i itself.
  const int64_t* order;

  IRGS_HD int64_t ray(int64_t i) const { return order ? order[i] : i; }
  IRGS_HD float ld(const float* p) const {
#if defined(__CUDA_ARCH__)
    return __ldg(p);
#else
    return *p;
#endif
  }
  // Ray of launch index i (its result goes to emit(i, ...)).
  IRGS_HD void load(int64_t i, Vec3* o, Vec3* d, float* t0, float* t1) const {
    const int64_t r = ray(i);
    *o = make_vec3(ld(origins + 3 * r), ld(origins + 3 * r + 1), ld(origins + 3 * r + 2));
    *d = make_vec3(ld(dirs + 3 * r), ld(dirs + 3 * r + 1), ld(dirs + 3 * r + 2));
    *t0 = ld(tmin + r * tmin_stride);
    *t1 = ld(tmax + r * tmax_stride);
  }
  template <bool kAnyHit>
  IRGS_HD void emit(int64_t i, bool found, const MeshHit& h) const {
    const int64_t r = ray(i);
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

// One lane of the persistent schedule (see the top of this file): rays lane, lane + lanes, ...
// kBatch: idle lanes start their next rays only together (lanes_batch_ready), so that the ray set-up
// (loads, the watertight shear, three divisions) runs for many lanes at once; the lanes that wait
// idle meanwhile. Which costs less is a GPU measurement (schedule "persistent-batch").
template <bool kAnyHit, bool kBatch = false, class View>
IRGS_HD void meshbvh_lane_loop(const View& bvh, const MeshRayIO& io, int64_t lane, int64_t lanes) {
  MeshBvhWalk w;
  int32_t stack[MeshWalkStack<View>::value];
  w.hit = MeshHit{INFINITY, -1, 0.0f, 0.0f};  // every mesh_walk_begin sets it again; for the compilers' sake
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
    }
    if (walk_step<kAnyHit>(bvh, &w, stack)) {
      io.emit<kAnyHit>(r, w.found, w.hit);
      active = false;
      r += lanes;
    }
  }
}

}  // namespace irgspp
