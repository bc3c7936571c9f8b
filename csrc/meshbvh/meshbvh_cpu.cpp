// CPU kernels of the mesh BVH: the same per-element functions as the CUDA path (irgspp/bvh.h),
// looped with OpenMP; the bottom-up pass runs its leaves sequentially (same arrival rule).
#include "irgspp/bvh.h"
#include "irgspp/bvh4.h"
#include "irgspp/bvh8q.h"
#include "irgspp/bvh_lanes.h"
#include "meshbvh.h"

namespace irgspp {

namespace {
Vec3 load3(const float* p) { return make_vec3(p[0], p[1], p[2]); }
float inv_extent(float lo, float hi) { return hi > lo ? 1.0f / (hi - lo) : 0.0f; }
}  // namespace

void meshbvh_morton_cpu(const float* verts, const int32_t* faces, const float* bounds, int64_t n, int64_t* keys) {
  const Vec3 lo = load3(bounds);
  const Vec3 inv =
      make_vec3(inv_extent(bounds[0], bounds[3]), inv_extent(bounds[1], bounds[4]), inv_extent(bounds[2], bounds[5]));
#pragma omp parallel for schedule(static)
  for (int64_t i = 0; i < n; ++i) {
    keys[i] = meshbvh_morton_key(meshbvh_centroid(verts, faces, i), lo, inv, static_cast<uint32_t>(i));
  }
}

void meshbvh_topology_cpu(const int64_t* sorted_keys, int64_t n, int32_t* children, int32_t* parents) {
#pragma omp parallel for schedule(static)
  for (int64_t i = 0; i < n - 1; ++i) meshbvh_topology_node(sorted_keys, n, i, children, parents);
}

void meshbvh_refit_cpu(const float* verts, const int32_t* faces, const int32_t* order, const int32_t* children,
                       const int32_t* parents, int64_t n, int32_t max_leaf, float* nodes, float* tris, float* boxes,
                       int32_t* flags) {
  BvhF4* tris4 = reinterpret_cast<BvhF4*>(tris);
#pragma omp parallel for schedule(static)
  for (int64_t k = 0; k < n; ++k) meshbvh_write_triangle(verts, faces, order[k], tris4 + 3 * k);
  BvhF4* nodes4 = reinterpret_cast<BvhF4*>(nodes);
  for (int64_t k = 0; k < n; ++k) meshbvh_bottom_up(children, parents, n, max_leaf, tris4, boxes, flags, nodes4, k);
}

namespace {
// Launch index i traces ray order[i] (order nullptr: ray i), as MeshRayIO does on the GPU.
template <typename View, typename Fn>
void rays_loop(const View& bvh, const float* origins, const float* dirs, const float* tmin, int64_t tmin_stride,
               const float* tmax, int64_t tmax_stride, int64_t R, const int64_t* order, Fn fn) {
#pragma omp parallel for schedule(dynamic, 256)
  for (int64_t i = 0; i < R; ++i) {
    const int64_t r = order ? order[i] : i;
    fn(bvh, r, load3(origins + 3 * r), load3(dirs + 3 * r), tmin[r * tmin_stride], tmax[r * tmax_stride]);
  }
}

// fn(view, r, o, d, tmin, tmax) for every ray, with the binary (width 2), four-wide or compressed
// eight-wide (width 8) view.
template <typename Fn>
void for_each_ray(const float* nodes, const float* tris, int32_t num_nodes, int32_t num_prims, const float* origins,
                  const float* dirs, const float* tmin, int64_t tmin_stride, const float* tmax, int64_t tmax_stride,
                  int64_t R, int width, const int64_t* order, Fn fn) {
  const auto* n4 = reinterpret_cast<const BvhF4*>(nodes);
  const auto* t4 = reinterpret_cast<const BvhF4*>(tris);
  if (width == 4) {
    rays_loop(MeshBvh4View{n4, t4, num_nodes, num_prims}, origins, dirs, tmin, tmin_stride, tmax, tmax_stride, R, order, fn);
  } else if (width == 8) {
    rays_loop(MeshBvh8qView{n4, t4, num_nodes, num_prims}, origins, dirs, tmin, tmin_stride, tmax, tmax_stride, R,
              order, fn);
  } else {
    rays_loop(MeshBvhView{n4, t4, num_nodes, num_prims}, origins, dirs, tmin, tmin_stride, tmax, tmax_stride, R, order, fn);
  }
}
}  // namespace

namespace {
// Lanes of the CPU's persistent schedule: enough work items for every core, each a strided share of
// the rays as a GPU lane would take them (the same loop, irgspp/bvh_lanes.h).
constexpr int64_t kCpuLanes = 1024;

template <bool kAnyHit, bool kBatch>
void lanes_cpu(const float* nodes, const float* tris, int32_t num_nodes, int32_t num_prims, const MeshRayIO& io,
               int width) {
  const auto* n4 = reinterpret_cast<const BvhF4*>(nodes);
  const auto* t4 = reinterpret_cast<const BvhF4*>(tris);
  const int64_t lanes = io.R < kCpuLanes ? io.R : kCpuLanes;
  const MeshBvh4View v4{n4, t4, num_nodes, num_prims};
  const MeshBvhView v2{n4, t4, num_nodes, num_prims};
#pragma omp parallel for schedule(dynamic, 4)
  for (int64_t lane = 0; lane < lanes; ++lane) {
    if (width == 4) {
      meshbvh_lane_loop<kAnyHit, kBatch>(v4, io, lane, lanes);
    } else {
      meshbvh_lane_loop<kAnyHit, kBatch>(v2, io, lane, lanes);
    }
  }
}
}  // namespace

void meshbvh_intersect_cpu(const float* nodes, const float* tris, int32_t num_nodes, int32_t num_prims,
                           const float* origins, const float* dirs, const float* tmin, int64_t tmin_stride,
                           const float* tmax, int64_t tmax_stride, int64_t R, float* t_out, int64_t* face_out,
                           float* bary_out, int width, int schedule, const int64_t* order) {
  if (schedule != 0) {  // 2: batched starts, which on one CPU lane at a time are immediate (bvh_lanes.h)
    const MeshRayIO io{origins, dirs, tmin, tmin_stride, tmax, tmax_stride, R, t_out, face_out, bary_out, nullptr, order};
    if (schedule == 2) {
      lanes_cpu<false, true>(nodes, tris, num_nodes, num_prims, io, width);
    } else {
      lanes_cpu<false, false>(nodes, tris, num_nodes, num_prims, io, width);
    }
    return;
  }
  for_each_ray(nodes, tris, num_nodes, num_prims, origins, dirs, tmin, tmin_stride, tmax, tmax_stride, R, width, order,
               [&](const auto& bvh, int64_t r, Vec3 o, Vec3 d, float t0, float t1) {
                 MeshHit h;
                 closest_hit(bvh, o, d, t0, t1, &h);
                 t_out[r] = h.t;
                 face_out[r] = h.face;
                 bary_out[2 * r] = h.b1;
                 bary_out[2 * r + 1] = h.b2;
               });
}

void meshbvh_occluded_cpu(const float* nodes, const float* tris, int32_t num_nodes, int32_t num_prims,
                          const float* origins, const float* dirs, const float* tmin, int64_t tmin_stride,
                          const float* tmax, int64_t tmax_stride, int64_t R, bool* out, int width, int schedule,
                          const int64_t* order) {
  if (schedule != 0) {
    const MeshRayIO io{origins, dirs, tmin, tmin_stride, tmax, tmax_stride, R, nullptr, nullptr, nullptr, out, order};
    if (schedule == 2) {
      lanes_cpu<true, true>(nodes, tris, num_nodes, num_prims, io, width);
    } else {
      lanes_cpu<true, false>(nodes, tris, num_nodes, num_prims, io, width);
    }
    return;
  }
  for_each_ray(nodes, tris, num_nodes, num_prims, origins, dirs, tmin, tmin_stride, tmax, tmax_stride, R, width, order,
               [&](const auto& bvh, int64_t r, Vec3 o, Vec3 d, float t0, float t1) {
                 out[r] = any_hit(bvh, o, d, t0, t1);
               });
}

void meshbvh_ray_keys_cpu(const float* origins, const float* dirs, const float* tmin, int64_t tmin_stride,
                          const float* tmax, int64_t tmax_stride, int64_t R, const float* bounds, int32_t* keys) {
  const Vec3 lo = load3(bounds);
  const Vec3 inv =
      make_vec3(inv_extent(bounds[0], bounds[3]), inv_extent(bounds[1], bounds[4]), inv_extent(bounds[2], bounds[5]));
#pragma omp parallel for schedule(static)
  for (int64_t r = 0; r < R; ++r) {
    keys[r] = meshbvh_ray_key(load3(origins + 3 * r), load3(dirs + 3 * r), tmin[r * tmin_stride],
                              tmax[r * tmax_stride], lo, inv);
  }
}

}  // namespace irgspp
