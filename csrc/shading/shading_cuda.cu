#include <cuda_runtime.h>

#include "shading.h"

namespace irgspp {

namespace {
constexpr int kBlock = 128;

// Args are passed by value (a few hundred bytes of kernel parameters).
__global__ void shade_env_mis_kernel(const ShadeEnvArgs a, float* __restrict__ out) {
  const int64_t p = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (p >= a.P) return;
  shade_env_mis_pixel(a, p, out);
}

__global__ void shade_env_stratified_kernel(const ShadeEnvArgs a, const StratifiedParams st, float* __restrict__ out) {
  const int64_t p = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (p >= a.P) return;
  shade_env_stratified_pixel(a, st, p, out);
}

__global__ void mis_sample_debug_kernel(const ShadeEnvArgs a, const MisDebugOut o) {
  const int64_t p = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (p >= a.P) return;
  mis_debug_pixel(a, p, o);
}

__global__ void mis_directions_kernel(const ShadeEnvArgs a, const MisDirsOut o) {
  const int64_t p = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (p >= a.P) return;
  mis_directions_pixel(a, p, o);
}

unsigned grid_for(int64_t n) { return static_cast<unsigned>((n + kBlock - 1) / kBlock); }
}  // namespace

void shade_env_mis_cuda(const ShadeEnvArgs& a, float* out, void* stream) {
  if (a.P == 0) return;
  shade_env_mis_kernel<<<grid_for(a.P), kBlock, 0, static_cast<cudaStream_t>(stream)>>>(a, out);
}

void shade_env_stratified_cuda(const ShadeEnvArgs& a, const StratifiedParams& st, float* out, void* stream) {
  if (a.P == 0) return;
  shade_env_stratified_kernel<<<grid_for(a.P), kBlock, 0, static_cast<cudaStream_t>(stream)>>>(a, st, out);
}

void mis_sample_debug_cuda(const ShadeEnvArgs& a, const MisDebugOut& o, void* stream) {
  if (a.P == 0) return;
  mis_sample_debug_kernel<<<grid_for(a.P), kBlock, 0, static_cast<cudaStream_t>(stream)>>>(a, o);
}

void mis_directions_cuda(const ShadeEnvArgs& a, const MisDirsOut& o, void* stream) {
  if (a.P == 0) return;
  mis_directions_kernel<<<grid_for(a.P), kBlock, 0, static_cast<cudaStream_t>(stream)>>>(a, o);
}

}  // namespace irgspp
