// CUDA fused split-sum shading: one thread per pixel, the per-pixel header code; texel gradients
// with atomicAdd.
#include <cuda_runtime.h>

#include "splitsum_px.h"

namespace irgspp {

namespace {

constexpr int kThreads = 256;

struct AtomicAdd {
  __device__ void operator()(float* p, float v) const { atomicAdd(p, v); }
};

__global__ void splitsum_fwd_kernel(const SplitSumShadeArgs a, float* __restrict__ out) {
  const int64_t i = static_cast<int64_t>(blockIdx.x) * kThreads + threadIdx.x;
  if (i < a.P) splitsum_px_fwd(a, i, out);
}

__global__ void splitsum_bwd_kernel(const SplitSumShadeArgs a, const SplitSumShadeGrads g) {
  const int64_t i = static_cast<int64_t>(blockIdx.x) * kThreads + threadIdx.x;
  if (i < a.P) splitsum_px_bwd(a, g, i, AtomicAdd{});
}

unsigned blocks_of(int64_t P) { return static_cast<unsigned>((P + kThreads - 1) / kThreads); }

}  // namespace

void splitsum_shade_fwd_cuda(const SplitSumShadeArgs& a, float* out, void* stream) {
  if (a.P == 0) return;
  splitsum_fwd_kernel<<<blocks_of(a.P), kThreads, 0, static_cast<cudaStream_t>(stream)>>>(a, out);
}

void splitsum_shade_bwd_cuda(const SplitSumShadeArgs& a, const SplitSumShadeGrads& g, void* stream) {
  if (a.P == 0) return;
  splitsum_bwd_kernel<<<blocks_of(a.P), kThreads, 0, static_cast<cudaStream_t>(stream)>>>(a, g);
}

}  // namespace irgspp
