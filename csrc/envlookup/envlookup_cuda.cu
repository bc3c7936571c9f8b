// CUDA env lookup op: one thread per direction; texel gradients with atomicAdd.
#include <cuda_runtime.h>

#include "envlookup.h"
#include "envlookup_px.h"

namespace irgspp {

namespace {

constexpr int kThreads = 256;

struct AtomicAddF {
  __device__ void operator()(float* p, float v) const { atomicAdd(p, v); }
};

__global__ void env_lookup_fwd_kernel(const float* __restrict__ data, int H, int W, const float* __restrict__ dirs,
                                      int64_t N, float* __restrict__ out) {
  const int64_t i = static_cast<int64_t>(blockIdx.x) * kThreads + threadIdx.x;
  if (i < N) env_lookup_one(data, H, W, dirs, i, out);
}

__global__ void env_lookup_bwd_kernel(const float* __restrict__ grad, int H, int W, const float* __restrict__ dirs,
                                      int64_t N, float* grad_data) {
  const int64_t i = static_cast<int64_t>(blockIdx.x) * kThreads + threadIdx.x;
  if (i < N) env_lookup_one_bwd(grad, H, W, dirs, i, grad_data, AtomicAddF{});
}

unsigned blocks_of(int64_t n) { return static_cast<unsigned>((n + kThreads - 1) / kThreads); }

}  // namespace

void env_lookup_fwd_cuda(const float* data, int H, int W, const float* dirs, int64_t N, float* out, void* stream) {
  if (N == 0) return;
  env_lookup_fwd_kernel<<<blocks_of(N), kThreads, 0, static_cast<cudaStream_t>(stream)>>>(data, H, W, dirs, N, out);
}

void env_lookup_bwd_cuda(const float* grad, int H, int W, const float* dirs, int64_t N, float* grad_data,
                         void* stream) {
  if (N == 0) return;
  env_lookup_bwd_kernel<<<blocks_of(N), kThreads, 0, static_cast<cudaStream_t>(stream)>>>(grad, H, W, dirs, N,
                                                                                           grad_data);
}

}  // namespace irgspp
