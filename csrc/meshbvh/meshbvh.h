// Mesh BVH op: LBVH build / refit and closest-hit / any-hit ray queries (csrc/include/irgspp/bvh.h
// has the algorithm and the layout). Launchers take raw pointers; `stream` is a cudaStream_t as
// void* so this header needs no CUDA include.
//
// Sizes: n triangles, m = max(n - 1, 1) internal nodes, R rays.
//   verts [V,3] f32, faces [n,3] i32, bounds [6] f32 (box of the used vertices: lo.xyz, hi.xyz),
//   keys [n] i64
//   children [m,4] i32 (left ref, right ref, first, last), parents [n + m] i32 (leaf k at k,
//   internal i at n + i, root -1), order [n] i32 (sorted position -> face)
//   nodes [m,16] (4 float4 each), tris [n,12] (3 float4 each), boxes scratch [m,6] f32,
//   flags scratch [m] i32 (zero, except 1 when n == 1)
//   tmin / tmax: [R] with stride 1, or one value with stride 0
//   width: 2 (nodes in the binary layout of bvh.h), 4 (the four-wide layout of bvh4.h) or 8 (bvh8q.h)
//   schedule: 0 one thread per ray, 1 persistent lanes, 2 the same with batched ray starts
//   (irgspp/bvh_lanes.h; widths 2 and 4)
//   order: nullptr, or a permutation [R] i64: launch index i traces ray order[i] (meshbvh_ray_order)
//   ray_keys: [R] i32 sort keys of rays (meshbvh_ray_key in bvh.h), bounds [6] as above
#pragma once

#include <cstdint>

namespace irgspp {

void meshbvh_morton_cpu(const float* verts, const int32_t* faces, const float* bounds, int64_t n, int64_t* keys);
void meshbvh_topology_cpu(const int64_t* sorted_keys, int64_t n, int32_t* children, int32_t* parents);
void meshbvh_refit_cpu(const float* verts, const int32_t* faces, const int32_t* order, const int32_t* children,
                       const int32_t* parents, int64_t n, int32_t max_leaf, float* nodes, float* tris, float* boxes,
                       int32_t* flags);
void meshbvh_intersect_cpu(const float* nodes, const float* tris, int32_t num_nodes, int32_t num_prims,
                           const float* origins, const float* dirs, const float* tmin, int64_t tmin_stride,
                           const float* tmax, int64_t tmax_stride, int64_t R, float* t_out, int64_t* face_out,
                           float* bary_out, int width, int schedule, const int64_t* order);
void meshbvh_occluded_cpu(const float* nodes, const float* tris, int32_t num_nodes, int32_t num_prims,
                          const float* origins, const float* dirs, const float* tmin, int64_t tmin_stride,
                          const float* tmax, int64_t tmax_stride, int64_t R, bool* out, int width, int schedule,
                          const int64_t* order);
void meshbvh_ray_keys_cpu(const float* origins, const float* dirs, const float* tmin, int64_t tmin_stride,
                          const float* tmax, int64_t tmax_stride, int64_t R, const float* bounds, int32_t* keys);

#ifdef IRGSPP_WITH_CUDA
void meshbvh_morton_cuda(const float* verts, const int32_t* faces, const float* bounds, int64_t n, int64_t* keys,
                         void* stream);
void meshbvh_topology_cuda(const int64_t* sorted_keys, int64_t n, int32_t* children, int32_t* parents,
                           void* stream);
void meshbvh_refit_cuda(const float* verts, const int32_t* faces, const int32_t* order, const int32_t* children,
                        const int32_t* parents, int64_t n, int32_t max_leaf, float* nodes, float* tris,
                        float* boxes, int32_t* flags, void* stream);
void meshbvh_intersect_cuda(const float* nodes, const float* tris, int32_t num_nodes, int32_t num_prims,
                            const float* origins, const float* dirs, const float* tmin, int64_t tmin_stride,
                            const float* tmax, int64_t tmax_stride, int64_t R, float* t_out, int64_t* face_out,
                            float* bary_out, void* stream, int width, int schedule, const int64_t* order);
void meshbvh_occluded_cuda(const float* nodes, const float* tris, int32_t num_nodes, int32_t num_prims,
                           const float* origins, const float* dirs, const float* tmin, int64_t tmin_stride,
                           const float* tmax, int64_t tmax_stride, int64_t R, bool* out, void* stream, int width,
                           int schedule, const int64_t* order);
void meshbvh_ray_keys_cuda(const float* origins, const float* dirs, const float* tmin, int64_t tmin_stride,
                           const float* tmax, int64_t tmax_stride, int64_t R, const float* bounds, int32_t* keys,
                           void* stream);
#endif

}  // namespace irgspp
