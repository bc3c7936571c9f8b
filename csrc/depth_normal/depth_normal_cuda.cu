// CUDA depth-to-normal: one thread per pixel, the shared math of irgspp/depth_normal.h.
#include <cuda_runtime.h>

#include "depth_normal.h"
#include "irgspp/depth_normal.h"

namespace irgspp {

namespace {

constexpr int kBlockX = 32, kBlockY = 8;

__global__ void depth_normal_fwd_kernel(const float* __restrict__ depth, const float* __restrict__ Ks,
                                        const float* __restrict__ viewmats, float* __restrict__ normal, int H, int W) {
  const int x = blockIdx.x * kBlockX + threadIdx.x, y = blockIdx.y * kBlockY + threadIdx.y;
  const int64_t c = blockIdx.z;
  if (x >= W || y >= H) return;
  const int64_t hw = static_cast<int64_t>(H) * W;
  const DnCamera cam = dn_camera(Ks + 9 * c, viewmats + 16 * c);
  dn_forward(cam, depth + c * hw, W, H, x, y, normal + 3 * (c * hw + int64_t(y) * W + x));
}

__global__ void depth_normal_bwd_kernel(const float* __restrict__ depth, const float* __restrict__ Ks,
                                        const float* __restrict__ viewmats, const float* __restrict__ grad,
                                        float* __restrict__ grad_depth, int H, int W) {
  const int x = blockIdx.x * kBlockX + threadIdx.x, y = blockIdx.y * kBlockY + threadIdx.y;
  const int64_t c = blockIdx.z;
  if (x >= W || y >= H) return;
  const int64_t hw = static_cast<int64_t>(H) * W;
  const DnCamera cam = dn_camera(Ks + 9 * c, viewmats + 16 * c);
  grad_depth[c * hw + int64_t(y) * W + x] = dn_backward(cam, depth + c * hw, grad + 3 * c * hw, W, H, x, y);
}

dim3 grid_of(int64_t C, int H, int W) {
  return dim3((W + kBlockX - 1) / kBlockX, (H + kBlockY - 1) / kBlockY, static_cast<unsigned>(C));
}

}  // namespace

void depth_normal_fwd_cuda(const float* depth, const float* Ks, const float* viewmats, float* normal, int64_t C, int H,
                           int W, void* stream) {
  if (C == 0 || H == 0 || W == 0) return;
  depth_normal_fwd_kernel<<<grid_of(C, H, W), dim3(kBlockX, kBlockY), 0, static_cast<cudaStream_t>(stream)>>>(
      depth, Ks, viewmats, normal, H, W);
}

void depth_normal_bwd_cuda(const float* depth, const float* Ks, const float* viewmats, const float* grad,
                           float* grad_depth, int64_t C, int H, int W, void* stream) {
  if (C == 0 || H == 0 || W == 0) return;
  depth_normal_bwd_kernel<<<grid_of(C, H, W), dim3(kBlockX, kBlockY), 0, static_cast<cudaStream_t>(stream)>>>(
      depth, Ks, viewmats, grad, grad_depth, H, W);
}

}  // namespace irgspp
