// CUDA fused SSIM: one 16x16 block of output pixels per thread block, one channel after another;
// the image tile and its halo in shared memory, the separable window rows first then columns (the
// CPU kernel's tap order), the per-pixel math of irgspp/ssim.h. Forward: the five moments, S and
// the partials in one pass; backward: the partials (times the per-image scale) filtered once more
// and combined with x and y.
#include <cuda_runtime.h>

#include "ssim.h"

namespace irgspp {

namespace {

constexpr int kTile = 16;
constexpr int kHalo = kTile + 2 * kSsimMaxRadius;  // shared rows / columns held for the largest window

__global__ void __launch_bounds__(kTile* kTile)
    ssim_fwd_kernel(const float* __restrict__ x, const float* __restrict__ y, SsimWindow win, float* __restrict__ s,
                    float* __restrict__ parts, int nparts, int H, int W, int C, int64_t plane) {
  __shared__ float sx[kHalo][kHalo], sy[kHalo][kHalo];
  __shared__ float sh[5][kHalo][kTile];
  const int r = win.radius, span = kTile + 2 * r;
  const int tx = threadIdx.x, ty = threadIdx.y, tid = ty * kTile + tx;
  const int x0 = blockIdx.x * kTile, y0 = blockIdx.y * kTile;
  const int64_t b = blockIdx.z;
  const float* xb = x + b * H * W * C;
  const float* yb = y + b * H * W * C;
  for (int c = 0; c < C; ++c) {
    for (int i = tid; i < span * span; i += kTile * kTile) {
      const int ly = i / span, lx = i % span;
      const int gy = y0 + ly - r, gx = x0 + lx - r;
      const bool in = gy >= 0 && gy < H && gx >= 0 && gx < W;
      const int64_t g = (int64_t(gy) * W + gx) * C + c;
      sx[ly][lx] = in ? xb[g] : 0.f;
      sy[ly][lx] = in ? yb[g] : 0.f;
    }
    __syncthreads();
    for (int i = tid; i < span * kTile; i += kTile * kTile) {
      const int ly = i / kTile, lx = i % kTile;
      float m0 = 0.f, m1 = 0.f, m2 = 0.f, m3 = 0.f, m4 = 0.f;
      for (int k = 0; k <= 2 * r; ++k) {
        const float a = sx[ly][lx + k], e = sy[ly][lx + k], w = win.w[k];
        m0 += w * a;
        m1 += w * e;
        m2 += w * (a * a);
        m3 += w * (e * e);
        m4 += w * (a * e);
      }
      sh[0][ly][lx] = m0;
      sh[1][ly][lx] = m1;
      sh[2][ly][lx] = m2;
      sh[3][ly][lx] = m3;
      sh[4][ly][lx] = m4;
    }
    __syncthreads();
    const int gx = x0 + tx, gy = y0 + ty;
    if (gx < W && gy < H) {
      float f[5] = {0.f, 0.f, 0.f, 0.f, 0.f};
      for (int k = 0; k <= 2 * r; ++k) {
        const float w = win.w[k];
#pragma unroll
        for (int m = 0; m < 5; ++m) f[m] += w * sh[m][ty + k][tx];
      }
      const SsimPixel p = ssim_pixel(f[0], f[1], f[2], f[3], f[4]);
      const int64_t i = ((b * H + gy) * W + gx) * C + c;
      ssim_store(p, i, plane, nparts, s, parts);
    }
    __syncthreads();  // the next channel overwrites the shared tiles
  }
}

template <int M>
__global__ void __launch_bounds__(kTile* kTile)
    ssim_bwd_kernel(const float* __restrict__ x, const float* __restrict__ y, const float* __restrict__ parts,
                    const float* __restrict__ scale, SsimWindow win, float* __restrict__ grad_x,
                    float* __restrict__ grad_y, int H, int W, int C, int64_t plane) {
  __shared__ float sp[M][kHalo][kHalo];
  __shared__ float sh[M][kHalo][kTile];
  const int r = win.radius, span = kTile + 2 * r;
  const int tx = threadIdx.x, ty = threadIdx.y, tid = ty * kTile + tx;
  const int x0 = blockIdx.x * kTile, y0 = blockIdx.y * kTile;
  const int64_t b = blockIdx.z;
  const float sc = scale[b];
  const int64_t base = b * H * W * C;
  for (int c = 0; c < C; ++c) {
    for (int i = tid; i < span * span; i += kTile * kTile) {
      const int ly = i / span, lx = i % span;
      const int gy = y0 + ly - r, gx = x0 + lx - r;
      const bool in = gy >= 0 && gy < H && gx >= 0 && gx < W;
      const int64_t g = base + (int64_t(gy) * W + gx) * C + c;
#pragma unroll
      for (int m = 0; m < M; ++m) sp[m][ly][lx] = in ? sc * parts[m * plane + g] : 0.f;
    }
    __syncthreads();
    for (int i = tid; i < span * kTile; i += kTile * kTile) {
      const int ly = i / kTile, lx = i % kTile;
      float acc[M];
#pragma unroll
      for (int m = 0; m < M; ++m) acc[m] = 0.f;
      for (int k = 0; k <= 2 * r; ++k) {
        const float w = win.w[k];
#pragma unroll
        for (int m = 0; m < M; ++m) acc[m] += w * sp[m][ly][lx + k];
      }
#pragma unroll
      for (int m = 0; m < M; ++m) sh[m][ly][lx] = acc[m];
    }
    __syncthreads();
    const int gx = x0 + tx, gy = y0 + ty;
    if (gx < W && gy < H) {
      float f[M];
#pragma unroll
      for (int m = 0; m < M; ++m) f[m] = 0.f;
      for (int k = 0; k <= 2 * r; ++k) {
        const float w = win.w[k];
#pragma unroll
        for (int m = 0; m < M; ++m) f[m] += w * sh[m][ty + k][tx];
      }
      const int64_t i = base + (int64_t(gy) * W + gx) * C + c;
      const float xi = x[i], yi = y[i];
      grad_x[i] = f[0] + 2.f * xi * f[1] + yi * f[2];
      if constexpr (M == 4) {
        if (grad_y != nullptr) grad_y[i] = f[3] + 2.f * yi * f[1] + xi * f[2];
      }
    }
    __syncthreads();
  }
}

dim3 grid_of(int64_t B, int H, int W) {
  return dim3((W + kTile - 1) / kTile, (H + kTile - 1) / kTile, static_cast<unsigned>(B));
}

}  // namespace

void ssim_fwd_cuda(const float* x, const float* y, const SsimWindow& win, float* s, float* parts, int nparts, int64_t B,
                   int H, int W, int C, void* stream) {
  if (B == 0 || H == 0 || W == 0 || C == 0) return;
  const int64_t plane = B * H * W * C;
  ssim_fwd_kernel<<<grid_of(B, H, W), dim3(kTile, kTile), 0, static_cast<cudaStream_t>(stream)>>>(
      x, y, win, s, parts, nparts, H, W, C, plane);
}

void ssim_bwd_cuda(const float* x, const float* y, const float* parts, const float* scale, const SsimWindow& win,
                   float* grad_x, float* grad_y, int nparts, int64_t B, int H, int W, int C, void* stream) {
  if (B == 0 || H == 0 || W == 0 || C == 0) return;
  const int64_t plane = B * H * W * C;
  const auto st = static_cast<cudaStream_t>(stream);
  if (nparts == 4)
    ssim_bwd_kernel<4><<<grid_of(B, H, W), dim3(kTile, kTile), 0, st>>>(x, y, parts, scale, win, grad_x, grad_y, H, W,
                                                                         C, plane);
  else
    ssim_bwd_kernel<3><<<grid_of(B, H, W), dim3(kTile, kTile), 0, st>>>(x, y, parts, scale, win, grad_x, nullptr, H,
                                                                         W, C, plane);
}

}  // namespace irgspp
