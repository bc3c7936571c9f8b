// CUDA kernels of the mesh BVH: one thread per triangle / internal node / ray around the shared
// functions of irgspp/bvh.h. The sort between the Morton and topology steps is done by the glue.
#include <cuda_runtime.h>

#include "irgspp/bvh.h"
#include "irgspp/bvh4.h"
#include "irgspp/bvh8q.h"
#include "irgspp/bvh_lanes.h"
#include "meshbvh.h"

namespace irgspp {

namespace {

constexpr int kBuildBlock = 256;
// Traversal keeps a 64-entry stack in local memory; 128 threads per block keeps occupancy high
// without spilling the live registers of the loop.
constexpr int kTraceBlock = 128;

unsigned grid_for(int64_t n, int block) { return static_cast<unsigned>((n + block - 1) / block); }

__device__ __forceinline__ Vec3 load3(const float* p) { return make_vec3(p[0], p[1], p[2]); }
__device__ __forceinline__ float inv_extent(float lo, float hi) { return hi > lo ? 1.0f / (hi - lo) : 0.0f; }

__global__ void morton_kernel(const float* __restrict__ verts, const int32_t* __restrict__ faces,
                              const float* __restrict__ bounds, int64_t n, int64_t* __restrict__ keys) {
  const int64_t i = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (i >= n) return;
  const Vec3 lo = load3(bounds);
  const Vec3 inv =
      make_vec3(inv_extent(bounds[0], bounds[3]), inv_extent(bounds[1], bounds[4]), inv_extent(bounds[2], bounds[5]));
  keys[i] = meshbvh_morton_key(meshbvh_centroid(verts, faces, i), lo, inv, static_cast<uint32_t>(i));
}

__global__ void topology_kernel(const int64_t* __restrict__ keys, int64_t n, int32_t* __restrict__ children,
                                int32_t* __restrict__ parents) {
  const int64_t i = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (i >= n - 1) return;
  meshbvh_topology_node(keys, n, i, children, parents);
}

__global__ void triangles_kernel(const float* __restrict__ verts, const int32_t* __restrict__ faces,
                                 const int32_t* __restrict__ order, int64_t n, BvhF4* __restrict__ tris) {
  const int64_t k = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (k >= n) return;
  meshbvh_write_triangle(verts, faces, order[k], tris + 3 * k);
}

// Bottom-up boxes: each leaf walks towards the root; at every node the first child to arrive
// stops (atomic counter), the second sees both children finished and writes the node.
__global__ void bottom_up_kernel(const int32_t* __restrict__ children, const int32_t* __restrict__ parents,
                                 int64_t n, int32_t max_leaf, const BvhF4* tris, float* boxes, int32_t* flags,
                                 BvhF4* nodes) {
  const int64_t k = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (k >= n) return;
  meshbvh_bottom_up(children, parents, n, max_leaf, tris, boxes, flags, nodes, k);
}

__global__ void ray_keys_kernel(const float* __restrict__ origins, const float* __restrict__ dirs,
                                const float* __restrict__ tmin, int64_t tmin_stride, const float* __restrict__ tmax,
                                int64_t tmax_stride, int64_t R, const float* __restrict__ bounds,
                                int32_t* __restrict__ keys) {
  const int64_t r = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (r >= R) return;
  const Vec3 lo = load3(bounds);
  const Vec3 inv =
      make_vec3(inv_extent(bounds[0], bounds[3]), inv_extent(bounds[1], bounds[4]), inv_extent(bounds[2], bounds[5]));
  keys[r] = meshbvh_ray_key(load3(origins + 3 * r), load3(dirs + 3 * r), tmin[r * tmin_stride], tmax[r * tmax_stride],
                            lo, inv);
}

template <bool kAnyHit, class View>
__global__ void __launch_bounds__(kTraceBlock) trace_kernel(View bvh, MeshRayIO io) {
  const int64_t r = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (r >= io.R) return;
  Vec3 o, d;
  float t0, t1;
  io.load(r, &o, &d, &t0, &t1);
  MeshHit h;
  bool found;
  if constexpr (kAnyHit) {
    found = any_hit(bvh, o, d, t0, t1);
  } else {
    found = closest_hit(bvh, o, d, t0, t1, &h);
  }
  io.emit<kAnyHit>(r, found, h);
}

// The persistent schedule (irgspp/bvh_lanes.h): one lane per thread, as many threads as stay resident.
template <bool kAnyHit, bool kBatch, class View>
__global__ void __launch_bounds__(kTraceBlock) trace_lanes_kernel(View bvh, MeshRayIO io, int64_t lanes) {
  const int64_t lane = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (lane >= lanes) return;
  meshbvh_lane_loop<kAnyHit, kBatch>(bvh, io, lane, lanes);
}

// Threads of a persistent launch of `kernel`: its resident blocks on every SM, at most one per ray.
template <class Kernel>
int64_t resident_lanes(Kernel kernel, int64_t R) {
  int dev = 0, sms = 1, per_sm = 1;
  cudaGetDevice(&dev);
  cudaDeviceGetAttribute(&sms, cudaDevAttrMultiProcessorCount, dev);
  cudaOccupancyMaxActiveBlocksPerMultiprocessor(&per_sm, kernel, kTraceBlock, 0);
  const int64_t lanes = static_cast<int64_t>(sms) * (per_sm > 0 ? per_sm : 1) * kTraceBlock;
  return lanes < R ? lanes : R;
}

template <bool kAnyHit, bool kBatch, class View>
void launch_lanes(const View& bvh, const MeshRayIO& io, cudaStream_t s) {
  auto kern = trace_lanes_kernel<kAnyHit, kBatch, View>;
  const int64_t lanes = resident_lanes(kern, io.R);
  kern<<<grid_for(lanes, kTraceBlock), kTraceBlock, 0, s>>>(bvh, io, lanes);
}

}  // namespace

void meshbvh_morton_cuda(const float* verts, const int32_t* faces, const float* bounds, int64_t n, int64_t* keys,
                         void* stream) {
  if (n <= 0) return;
  morton_kernel<<<grid_for(n, kBuildBlock), kBuildBlock, 0, static_cast<cudaStream_t>(stream)>>>(verts, faces,
                                                                                                   bounds, n, keys);
}

void meshbvh_topology_cuda(const int64_t* sorted_keys, int64_t n, int32_t* children, int32_t* parents,
                           void* stream) {
  if (n <= 1) return;
  topology_kernel<<<grid_for(n - 1, kBuildBlock), kBuildBlock, 0, static_cast<cudaStream_t>(stream)>>>(
      sorted_keys, n, children, parents);
}

void meshbvh_ray_keys_cuda(const float* origins, const float* dirs, const float* tmin, int64_t tmin_stride,
                           const float* tmax, int64_t tmax_stride, int64_t R, const float* bounds, int32_t* keys,
                           void* stream) {
  if (R <= 0) return;
  ray_keys_kernel<<<grid_for(R, kBuildBlock), kBuildBlock, 0, static_cast<cudaStream_t>(stream)>>>(
      origins, dirs, tmin, tmin_stride, tmax, tmax_stride, R, bounds, keys);
}

void meshbvh_refit_cuda(const float* verts, const int32_t* faces, const int32_t* order, const int32_t* children,
                        const int32_t* parents, int64_t n, int32_t max_leaf, float* nodes, float* tris,
                        float* boxes, int32_t* flags, void* stream) {
  if (n <= 0) return;
  const cudaStream_t s = static_cast<cudaStream_t>(stream);
  BvhF4* tris4 = reinterpret_cast<BvhF4*>(tris);
  triangles_kernel<<<grid_for(n, kBuildBlock), kBuildBlock, 0, s>>>(verts, faces, order, n, tris4);
  bottom_up_kernel<<<grid_for(n, kBuildBlock), kBuildBlock, 0, s>>>(children, parents, n, max_leaf, tris4, boxes,
                                                                     flags, reinterpret_cast<BvhF4*>(nodes));
}

namespace {
// One launch of trace_kernel over the binary (width 2), four-wide (4) or compressed eight-wide (8) nodes.
template <bool kAnyHit>
void launch_trace(const float* nodes, const float* tris, int32_t num_nodes, int32_t num_prims,
                  const float* origins, const float* dirs, const float* tmin, int64_t tmin_stride,
                  const float* tmax, int64_t tmax_stride, int64_t R, float* t_out, int64_t* face_out,
                  float* bary_out, bool* occluded_out, void* stream, int width, int schedule,
                  const int64_t* order) {
  if (R <= 0) return;
  const auto* n4 = reinterpret_cast<const BvhF4*>(nodes);
  const auto* t4 = reinterpret_cast<const BvhF4*>(tris);
  const dim3 grid(grid_for(R, kTraceBlock));
  const auto s = static_cast<cudaStream_t>(stream);
  const MeshRayIO io{origins, dirs, tmin, tmin_stride, tmax, tmax_stride, R, t_out, face_out, bary_out, occluded_out,
                     order};
  if (schedule != 0) {  // widths 2 and 4 (the op checks); 2: batched starts
    const MeshBvh4View v4{n4, t4, num_nodes, num_prims};
    const MeshBvhView v2{n4, t4, num_nodes, num_prims};
    if (width == 4) {
      schedule == 2 ? launch_lanes<kAnyHit, true>(v4, io, s) : launch_lanes<kAnyHit, false>(v4, io, s);
    } else {
      schedule == 2 ? launch_lanes<kAnyHit, true>(v2, io, s) : launch_lanes<kAnyHit, false>(v2, io, s);
    }
  } else if (width == 4) {
    trace_kernel<kAnyHit><<<grid, kTraceBlock, 0, s>>>(MeshBvh4View{n4, t4, num_nodes, num_prims}, io);
  } else if (width == 8) {
    trace_kernel<kAnyHit><<<grid, kTraceBlock, 0, s>>>(MeshBvh8qView{n4, t4, num_nodes, num_prims}, io);
  } else {
    trace_kernel<kAnyHit><<<grid, kTraceBlock, 0, s>>>(MeshBvhView{n4, t4, num_nodes, num_prims}, io);
  }
}
}  // namespace

void meshbvh_intersect_cuda(const float* nodes, const float* tris, int32_t num_nodes, int32_t num_prims,
                            const float* origins, const float* dirs, const float* tmin, int64_t tmin_stride,
                            const float* tmax, int64_t tmax_stride, int64_t R, float* t_out, int64_t* face_out,
                            float* bary_out, void* stream, int width, int schedule, const int64_t* order) {
  launch_trace<false>(nodes, tris, num_nodes, num_prims, origins, dirs, tmin, tmin_stride, tmax, tmax_stride, R,
                      t_out, face_out, bary_out, nullptr, stream, width, schedule, order);
}

void meshbvh_occluded_cuda(const float* nodes, const float* tris, int32_t num_nodes, int32_t num_prims,
                           const float* origins, const float* dirs, const float* tmin, int64_t tmin_stride,
                           const float* tmax, int64_t tmax_stride, int64_t R, bool* out, void* stream,
                           int width, int schedule, const int64_t* order) {
  launch_trace<true>(nodes, tris, num_nodes, num_prims, origins, dirs, tmin, tmin_stride, tmax, tmax_stride, R,
                     nullptr, nullptr, nullptr, out, stream, width, schedule, order);
}

}  // namespace irgspp
