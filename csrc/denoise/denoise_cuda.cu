#include <cuda_runtime.h>

#include "denoise.h"

namespace irgspp {

namespace {

// 32 x 8 threads; 16 x 16, 64 x 4 and 32 x 4 measured within 3% of it (H100, 800 x 800).
constexpr int kBlockX = 32;
constexpr int kBlockY = 8;

__global__ void denoise_guide_kernel(const float* __restrict__ depth, const float* __restrict__ normal,
                                     const uint8_t* __restrict__ mask, float* __restrict__ guide, int64_t n) {
  const int64_t i = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (i >= n) return;
  denoise_guide_pixel(depth, normal, mask, i, guide);
}

__global__ void denoise_slope_kernel(const float* __restrict__ guide, float* __restrict__ slope, int H, int W) {
  const int x = blockIdx.x * blockDim.x + threadIdx.x;
  const int y = blockIdx.y * blockDim.y + threadIdx.y;
  if (x >= W || y >= H) return;
  const int64_t off = static_cast<int64_t>(blockIdx.z) * H * W;
  denoise_slope_pixel(guide + 4 * off, H, W, y, x, slope + 2 * off);
}

// One thread per pixel; taps are read through L1/L2 (the guide buffer of an 800 x 800 frame is
// ~10 MB and stays resident in L2 across the passes of a cascade, as does a colour buffer of up to
// DENOISE_MAX_CHANNELS channels, ~41 MB). A shared-memory tiled variant (one a-trous residue class
// per block, tile + apron staged in shared memory, each pixel fetched 1.7 times per pass instead
// of 25) measured slower on an H200 at 800 x 800 (5 passes, 3 channels: 0.569 vs 0.510 ms;
// forward + backward 1.905 vs 1.695 ms; 12 channels, 4 passes: 0.700 vs 0.673 ms), so it was
// removed: the taps are presumably cache hits already, and staging only added work (not profiled).
// What did help (H100, 800 x 800, 5 forward passes of 3 channels, one A/B run of the variants):
// the compile-time 5 x 5 loop of the a-trous passes 0.486 -> 0.337 ms, the guide pixel as one
// float4 load 0.326, __expf 0.314, __logf 0.268 (transposed cascade 0.893 -> 0.527 ms; 12 channels,
// 3 passes 0.489 -> 0.448 ms).
template <int kKind, int kMaxC, int kRadius>
__global__ void denoise_pass_kernel(const BilateralPass P, const float* __restrict__ guide,
                                    const float* __restrict__ slope, const float* __restrict__ in,
                                    float* __restrict__ out, int C, int H, int W) {
  const int x = blockIdx.x * blockDim.x + threadIdx.x;
  const int y = blockIdx.y * blockDim.y + threadIdx.y;
  if (x >= W || y >= H) return;
  const int64_t off = static_cast<int64_t>(blockIdx.z) * H * W;
  const float* g = guide + 4 * off;
  const float* s = slope + 2 * off;
  const float* src = in + C * off;
  float* dst = out + C * off;
  if (kKind == DENOISE_PASS_FORWARD)
    bilateral_gather_pixel<false, kMaxC, kRadius>(P, g, s, src, dst, C, H, W, y, x);
  else if (kKind == DENOISE_PASS_NORMALIZE)
    bilateral_gather_pixel<true, kMaxC, kRadius>(P, g, s, src, dst, C, H, W, y, x);
  else
    bilateral_scatter_pixel<kMaxC, kRadius>(P, g, s, src, dst, C, H, W, y, x);
}

template <int kMaxC, int kRadius>
void launch_pass_radius(const BilateralPass& P, int kind, const float* guide, const float* slope, const float* in,
                        float* out, int C, dim3 grid, dim3 block, cudaStream_t st, int H, int W) {
  if (kind == DENOISE_PASS_FORWARD)
    denoise_pass_kernel<DENOISE_PASS_FORWARD, kMaxC, kRadius>
        <<<grid, block, 0, st>>>(P, guide, slope, in, out, C, H, W);
  else if (kind == DENOISE_PASS_NORMALIZE)
    denoise_pass_kernel<DENOISE_PASS_NORMALIZE, kMaxC, kRadius>
        <<<grid, block, 0, st>>>(P, guide, slope, in, out, C, H, W);
  else
    denoise_pass_kernel<DENOISE_PASS_SCATTER, kMaxC, kRadius>
        <<<grid, block, 0, st>>>(P, guide, slope, in, out, C, H, W);
}

// A-trous passes get the unrolled 5 x 5 loop (kRadius = 2); the wide window reads P.radius.
template <int kMaxC>
void launch_pass(const BilateralPass& P, int kind, const float* guide, const float* slope, const float* in,
                 float* out, int C, dim3 grid, dim3 block, cudaStream_t st, int H, int W) {
  if (P.mode == DENOISE_MODE_ATROUS)
    launch_pass_radius<kMaxC, 2>(P, kind, guide, slope, in, out, C, grid, block, st, H, W);
  else
    launch_pass_radius<kMaxC, -1>(P, kind, guide, slope, in, out, C, grid, block, st, H, W);
}

dim3 image_grid(int64_t B, int H, int W) {
  return dim3(static_cast<unsigned>((W + kBlockX - 1) / kBlockX), static_cast<unsigned>((H + kBlockY - 1) / kBlockY),
              static_cast<unsigned>(B));
}

}  // namespace

void denoise_guides_cuda(const float* depth, const float* normal, const uint8_t* mask, float* guide, float* slope,
                         int64_t B, int H, int W, void* stream) {
  const int64_t n = B * H * W;
  if (n == 0) return;
  cudaStream_t st = static_cast<cudaStream_t>(stream);
  constexpr int kBlock = 256;
  denoise_guide_kernel<<<static_cast<unsigned>((n + kBlock - 1) / kBlock), kBlock, 0, st>>>(depth, normal, mask,
                                                                                          guide, n);
  denoise_slope_kernel<<<image_grid(B, H, W), dim3(kBlockX, kBlockY), 0, st>>>(guide, slope, H, W);
}

void denoise_pass_cuda(const BilateralPass& P, int kind, const float* guide, const float* slope, const float* in,
                       float* out, int C, int64_t B, int H, int W, void* stream) {
  if (B * H * W == 0) return;
  cudaStream_t st = static_cast<cudaStream_t>(stream);
  const dim3 grid = image_grid(B, H, W), block(kBlockX, kBlockY);
  switch (denoise_channel_bound(C)) {
    case 3:
      launch_pass<3>(P, kind, guide, slope, in, out, C, grid, block, st, H, W);
      break;
    case 8:
      launch_pass<8>(P, kind, guide, slope, in, out, C, grid, block, st, H, W);
      break;
    default:
      launch_pass<DENOISE_MAX_CHANNELS>(P, kind, guide, slope, in, out, C, grid, block, st, H, W);
  }
}

}  // namespace irgspp
