#include <cuda_runtime.h>

#include "irgspp/numerics.h"
#include "smoke.h"

namespace irgspp {

namespace {
__global__ void smoke_normalize_kernel(const float* __restrict__ v, float* __restrict__ out, int64_t n) {
  const int64_t i = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (i >= n) return;
  const Vec3 r = safe_normalize(make_vec3(v[3 * i], v[3 * i + 1], v[3 * i + 2]));
  out[3 * i] = r.x;
  out[3 * i + 1] = r.y;
  out[3 * i + 2] = r.z;
}
}  // namespace

void smoke_normalize_cuda(const float* v, float* out, int64_t n, void* stream) {
  if (n == 0) return;
  constexpr int kBlock = 256;
  const int64_t grid = (n + kBlock - 1) / kBlock;
  smoke_normalize_kernel<<<static_cast<unsigned>(grid), kBlock, 0, static_cast<cudaStream_t>(stream)>>>(v, out, n);
}

}  // namespace irgspp
