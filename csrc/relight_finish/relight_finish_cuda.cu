#include <cuda_runtime.h>

#include "relight_finish.h"

namespace irgspp {

namespace {
constexpr int kBlock = 256;

__global__ void pack_kernel(const RelightFinishIn in, float* packed) {
  const int64_t p = blockIdx.x * static_cast<int64_t>(kBlock) + threadIdx.x;
  if (p < in.P) relight_finish_pack_pixel(in, p, packed);
}

__global__ void unpack_kernel(const RelightFinishIn in, const RelightFinishOut o) {
  const int64_t p = blockIdx.x * static_cast<int64_t>(kBlock) + threadIdx.x;
  if (p < in.P) relight_finish_unpack_pixel(in, o, p);
}

unsigned grid_for(int64_t n) { return static_cast<unsigned>((n + kBlock - 1) / kBlock); }
}  // namespace

void relight_finish_pack_cuda(const RelightFinishIn& in, float* packed, void* stream) {
  if (in.P <= 0) return;
  pack_kernel<<<grid_for(in.P), kBlock, 0, static_cast<cudaStream_t>(stream)>>>(in, packed);
}

void relight_finish_unpack_cuda(const RelightFinishIn& in, const RelightFinishOut& o, void* stream) {
  if (in.P <= 0) return;
  unpack_kernel<<<grid_for(in.P), kBlock, 0, static_cast<cudaStream_t>(stream)>>>(in, o);
}

}  // namespace irgspp
