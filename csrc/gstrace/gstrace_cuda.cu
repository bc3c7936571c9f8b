// CUDA 2DGRT: LBVH build (per-item header functions in parallel; the sort happens in the glue via
// torch) and the forward and backward passes of gstrace_ray.h, one thread per ray or persistent
// threads that take rays from a counter (GSTRACE_KBUF_PERSISTENT).
#include <cuda_runtime.h>

#include "gstrace.h"
#include "gstrace_ray.h"

namespace irgspp {

namespace {

constexpr int kBuildBlock = 256;
// Tracing threads hold a k-buffer in local memory; 128 threads per block keeps occupancy up.
constexpr int kTraceBlock = 128;

unsigned grid_for(int64_t n, int block) { return static_cast<unsigned>((n + block - 1) / block); }

__global__ void prepare_kernel(const float* __restrict__ means, const float* __restrict__ quats,
                               const float* __restrict__ scales, const float* __restrict__ opacity, int64_t n,
                               float* __restrict__ splats, float* __restrict__ boxes) {
  const int64_t i = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (i >= n) return;
  raysplat_prepare(means + 3 * i, quats + 4 * i, scales + 2 * i, opacity[i], splats + RAYSPLAT_STRIDE * i,
                   boxes + 6 * i);
}

__global__ void keys_kernel(const float* __restrict__ boxes, int64_t n, const float* __restrict__ scene,
                            int64_t* __restrict__ keys) {
  const int64_t i = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (i >= n) return;
  keys[i] = static_cast<int64_t>(gsbvh_key(boxes + 6 * i, scene, scene + 3, static_cast<int32_t>(i)));
}

__global__ void karras_kernel(const uint64_t* __restrict__ keys, int64_t n, float* __restrict__ nodes,
                              int32_t* __restrict__ parents) {
  const int64_t i = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (n == 1) {
    if (i == 0) gsbvh_single_node(keys, nodes, parents);
    return;
  }
  if (i >= n - 1) return;
  if (i == 0) parents[0] = -1;
  gsbvh_karras_node(keys, n, i, nodes, parents);
}

__global__ void refit_kernel(float* nodes, const int32_t* __restrict__ parents, const int32_t* __restrict__ leaf_prim,
                             const float* __restrict__ boxes, int32_t* counters, int64_t n) {
  const int64_t j = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (j >= n) return;
  if (n == 1) {
    gsbvh_write_child_box(nodes, 0, ~leaf_prim[0], boxes + 6 * static_cast<int64_t>(leaf_prim[0]));
    return;
  }
  gsbvh_refit_leaf(nodes, parents, leaf_prim, boxes, counters, n, j);
}

template <int KCAP, bool kRegs, bool kDedup, bool kWide>
__global__ void __launch_bounds__(kTraceBlock) forward_kernel(const GsTraceFwdArgs a) {
  const int64_t i = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (i >= a.r) return;
  gstrace_forward_ray<KCAP, kRegs, kDedup, kWide>(a.scene, a, i);
}

template <int KCAP, bool kRegs, bool kDedup, bool kWide>
__global__ void __launch_bounds__(kTraceBlock) backward_kernel(const GsTraceBwdArgs a) {
  const int64_t i = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (i >= a.r) return;
  gstrace_backward_ray<KCAP, kRegs, kDedup, kWide>(a.scene, a, i);
}

// Persistent schedule (GSTRACE_KBUF_PERSISTENT): as many blocks as stay resident, each thread
// taking the next ray from a.next_ray until none is left.
template <int KCAP, bool kRegs, bool kDedup, bool kWide>
__global__ void __launch_bounds__(kTraceBlock) forward_persistent_kernel(const GsTraceFwdArgs a) {
  while (true) {
    const int64_t i = static_cast<int64_t>(atomicAdd(a.next_ray, 1ull));
    if (i >= a.r) return;
    gstrace_forward_ray<KCAP, kRegs, kDedup, kWide>(a.scene, a, i);
  }
}

template <int KCAP, bool kRegs, bool kDedup, bool kWide>
__global__ void __launch_bounds__(kTraceBlock) backward_persistent_kernel(const GsTraceBwdArgs a) {
  while (true) {
    const int64_t i = static_cast<int64_t>(atomicAdd(a.next_ray, 1ull));
    if (i >= a.r) return;
    gstrace_backward_ray<KCAP, kRegs, kDedup, kWide>(a.scene, a, i);
  }
}

// Blocks of a persistent launch: the resident blocks of the kernel on every SM (at most the blocks
// one thread per ray would need).
template <class Kernel>
unsigned persistent_grid(Kernel kernel, int64_t r) {
  int dev = 0, sms = 1, per_sm = 1;
  cudaGetDevice(&dev);
  cudaDeviceGetAttribute(&sms, cudaDevAttrMultiProcessorCount, dev);
  cudaOccupancyMaxActiveBlocksPerMultiprocessor(&per_sm, kernel, kTraceBlock, 0);
  const int64_t g = static_cast<int64_t>(sms) * (per_sm > 0 ? per_sm : 1);
  const int64_t need = static_cast<int64_t>(grid_for(r, kTraceBlock));
  return static_cast<unsigned>(g < need ? g : need);
}

// Host-side functors for gstrace_dispatch_k (nvcc host code: no templated lambdas needed).
// WidthSplit picks the kernel of the scene's tree width; a four-wide tree is traced with the local
// k-buffer layout (the same results).
template <class Launch>
struct WidthSplit {
  const Launch& l;
  int width;
  template <int KCAP, bool kRegs, bool kDedup>
  void operator()() const {
    if (width == 4)
      l.template launch<gstrace_wide_kcap(KCAP), false, kDedup, true>();
    else
      l.template launch<KCAP, kRegs, kDedup, false>();
  }
};
struct ForwardLaunch {
  const GsTraceFwdArgs& a;
  cudaStream_t s;
  template <int KCAP, bool kRegs, bool kDedup, bool kWide>
  void launch() const {
    if (a.next_ray != nullptr) {
      auto kern = forward_persistent_kernel<KCAP, kRegs, kDedup, kWide>;
      kern<<<persistent_grid(kern, a.r), kTraceBlock, 0, s>>>(a);
    } else {
      forward_kernel<KCAP, kRegs, kDedup, kWide><<<grid_for(a.r, kTraceBlock), kTraceBlock, 0, s>>>(a);
    }
  }
};
struct BackwardLaunch {
  const GsTraceBwdArgs& a;
  cudaStream_t s;
  template <int KCAP, bool kRegs, bool kDedup, bool kWide>
  void launch() const {
    if (a.next_ray != nullptr) {
      auto kern = backward_persistent_kernel<KCAP, kRegs, kDedup, kWide>;
      kern<<<persistent_grid(kern, a.r), kTraceBlock, 0, s>>>(a);
    } else {
      backward_kernel<KCAP, kRegs, kDedup, kWide><<<grid_for(a.r, kTraceBlock), kTraceBlock, 0, s>>>(a);
    }
  }
};

}  // namespace

void gstrace_prepare_cuda(const float* means, const float* quats, const float* scales, const float* opacity,
                          int64_t n, float* splats, float* boxes, void* stream) {
  if (n == 0) return;
  prepare_kernel<<<grid_for(n, kBuildBlock), kBuildBlock, 0, static_cast<cudaStream_t>(stream)>>>(
      means, quats, scales, opacity, n, splats, boxes);
}

void gstrace_keys_cuda(const float* boxes, int64_t n, const float* scene, int64_t* keys, void* stream) {
  if (n == 0) return;
  keys_kernel<<<grid_for(n, kBuildBlock), kBuildBlock, 0, static_cast<cudaStream_t>(stream)>>>(boxes, n, scene,
                                                                                                keys);
}

void gstrace_karras_cuda(const int64_t* keys, int64_t n, float* nodes, int32_t* parents, void* stream) {
  if (n == 0) return;
  const int64_t items = n > 1 ? n - 1 : 1;
  karras_kernel<<<grid_for(items, kBuildBlock), kBuildBlock, 0, static_cast<cudaStream_t>(stream)>>>(
      reinterpret_cast<const uint64_t*>(keys), n, nodes, parents);
}

void gstrace_refit_cuda(float* nodes, const int32_t* parents, const int32_t* leaf_prim, const float* boxes,
                        int32_t* counters, int64_t n, void* stream) {
  if (n == 0) return;
  refit_kernel<<<grid_for(n, kBuildBlock), kBuildBlock, 0, static_cast<cudaStream_t>(stream)>>>(
      nodes, parents, leaf_prim, boxes, counters, n);
}

void gstrace_forward_cuda(const GsTraceFwdArgs& a, void* stream) {
  if (a.r == 0) return;
  const ForwardLaunch launch{a, static_cast<cudaStream_t>(stream)};
  gstrace_dispatch_k(a.k, a.kbuf, WidthSplit<ForwardLaunch>{launch, a.scene.width});
}

void gstrace_backward_cuda(const GsTraceBwdArgs& a, void* stream) {
  if (a.r == 0) return;
  const BackwardLaunch launch{a, static_cast<cudaStream_t>(stream)};
  gstrace_dispatch_k(a.k, a.kbuf, WidthSplit<BackwardLaunch>{launch, a.scene.width});
}

}  // namespace irgspp
