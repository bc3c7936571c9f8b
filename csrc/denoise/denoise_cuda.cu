#include <cuda_runtime.h>

#include <cstdint>

#include "denoise.h"

namespace irgspp {

namespace {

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
// DENOISE_MAX_CHANNELS channels, ~41 MB).
template <int kKind, int kMaxC>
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
    bilateral_gather_pixel<false, kMaxC>(P, g, s, src, dst, C, H, W, y, x);
  else if (kKind == DENOISE_PASS_NORMALIZE)
    bilateral_gather_pixel<true, kMaxC>(P, g, s, src, dst, C, H, W, y, x);
  else
    bilateral_scatter_pixel<kMaxC>(P, g, s, src, dst, C, H, W, y, x);
}

// A-trous passes, tiled. Taps of an a-trous pass with stride s lie in the centre's residue class
// (x mod s, y mod s), so each block takes a 32 x 8 tile of one class's lattice (pixels rx + s u,
// ry + s v) and first copies the tile plus a 2-lattice-step apron (guide, slope and colour) into shared
// memory: every tap is then a shared-memory read, and each pixel is fetched from global memory
// (36 x 12) / (32 x 8) = 1.7 times per pass instead of 25. The arithmetic is bilateral_gather_at /
// bilateral_scatter_at, the same calls as the plain kernel's, so the two agree bitwise.
constexpr int kTileR = 2;
constexpr int kTileX = kBlockX + 2 * kTileR, kTileY = kBlockY + 2 * kTileR, kTileN = kTileX * kTileY;

template <int kStride>
struct DenoiseTileTaps {
  const float4* g;
  const float2* sl;
  const float* col;
  int rx, ry, u0, v0, lg;  // residue class, lattice origin of the tile (apron included), log2(stride)
  __device__ __forceinline__ int64_t index(int y, int x) const {
    return (((y - ry) >> lg) - v0) * kTileX + (((x - rx) >> lg) - u0);
  }
  __device__ __forceinline__ float z(int64_t k) const { return g[k].w; }
  __device__ __forceinline__ Vec3 normal(int64_t k) const {
    const float4 v = g[k];
    return make_vec3(v.x, v.y, v.z);
  }
  __device__ __forceinline__ float slope_x(int64_t k) const { return sl[k].x; }
  __device__ __forceinline__ float slope_y(int64_t k) const { return sl[k].y; }
  __device__ __forceinline__ const float* row(int64_t k) const { return col + k * kStride; }
};

template <int kKind, int kMaxC>
__global__ void __launch_bounds__(kBlockX* kBlockY)
    denoise_atrous_tiled_kernel(const BilateralPass P, const float* __restrict__ guide,
                                const float* __restrict__ slope, const float* __restrict__ in,
                                float* __restrict__ out, int C, int H, int W) {
  constexpr int kStride = kMaxC | 1;  // odd row stride: lattice neighbours fall in different banks
  __shared__ float4 sg[kTileN];
  __shared__ float2 ss[kTileN];
  __shared__ float sc[kTileN * kStride];
  const int s = P.step, lg = __ffs(s) - 1;
  const int rx = blockIdx.x & (s - 1), ry = blockIdx.y & (s - 1);
  const int u0 = static_cast<int>(blockIdx.x >> lg) * kBlockX - kTileR;
  const int v0 = static_cast<int>(blockIdx.y >> lg) * kBlockY - kTileR;
  const int64_t off = static_cast<int64_t>(blockIdx.z) * H * W;
  const float4* g4 = reinterpret_cast<const float4*>(guide) + off;
  const float2* s2 = reinterpret_cast<const float2*>(slope) + off;
  const float* src = in + C * off;
  for (int k = threadIdx.y * kBlockX + threadIdx.x; k < kTileN; k += kBlockX * kBlockY) {
    const int ty = k / kTileX, tx = k - ty * kTileX;
    const int px = rx + (u0 + tx) * s, py = ry + (v0 + ty) * s;
    if (px < 0 || px >= W || py < 0 || py >= H) continue;  // never read: taps outside are skipped
    const int64_t q = static_cast<int64_t>(py) * W + px;
    sg[k] = __ldg(g4 + q);
    ss[k] = __ldg(s2 + q);
    const float* r = src + C * q;
#pragma unroll
    for (int c = 0; c < kMaxC; ++c)
      if (c < C) sc[k * kStride + c] = __ldg(r + c);
  }
  __syncthreads();
  const int x = rx + (u0 + kTileR + static_cast<int>(threadIdx.x)) * s;
  const int y = ry + (v0 + kTileR + static_cast<int>(threadIdx.y)) * s;
  if (x >= W || y >= H) return;
  const DenoiseTileTaps<kStride> T{sg, ss, sc, rx, ry, u0, v0, lg};
  float* dst = out + C * (off + static_cast<int64_t>(y) * W + x);
  if (kKind == DENOISE_PASS_FORWARD)
    bilateral_gather_at<false, kMaxC>(P, T, dst, C, H, W, y, x);
  else if (kKind == DENOISE_PASS_NORMALIZE)
    bilateral_gather_at<true, kMaxC>(P, T, dst, C, H, W, y, x);
  else
    bilateral_scatter_at<kMaxC>(P, T, dst, C, H, W, y, x);
}

int g_denoise_kernel = DENOISE_CUDA_TILED;

template <int kKind, int kMaxC>
void launch_kind(const BilateralPass& P, const float* guide, const float* slope, const float* in, float* out, int C,
                 dim3 grid, dim3 block, cudaStream_t st, int64_t B, int H, int W) {
  const bool aligned = (reinterpret_cast<uintptr_t>(guide) % 16 == 0) && (reinterpret_cast<uintptr_t>(slope) % 8 == 0);
  if (P.mode == DENOISE_MODE_ATROUS && P.radius == kTileR && g_denoise_kernel == DENOISE_CUDA_TILED && aligned) {
    const int s = P.step;
    const int lw = (W + s - 1) / s, lh = (H + s - 1) / s;  // lattice size of the largest residue class
    const dim3 tgrid(static_cast<unsigned>(((lw + kBlockX - 1) / kBlockX) * s),
                     static_cast<unsigned>(((lh + kBlockY - 1) / kBlockY) * s), static_cast<unsigned>(B));
    denoise_atrous_tiled_kernel<kKind, kMaxC><<<tgrid, block, 0, st>>>(P, guide, slope, in, out, C, H, W);
  } else {
    denoise_pass_kernel<kKind, kMaxC><<<grid, block, 0, st>>>(P, guide, slope, in, out, C, H, W);
  }
}

template <int kMaxC>
void launch_pass(const BilateralPass& P, int kind, const float* guide, const float* slope, const float* in,
                 float* out, int C, dim3 grid, dim3 block, cudaStream_t st, int64_t B, int H, int W) {
  if (kind == DENOISE_PASS_FORWARD)
    launch_kind<DENOISE_PASS_FORWARD, kMaxC>(P, guide, slope, in, out, C, grid, block, st, B, H, W);
  else if (kind == DENOISE_PASS_NORMALIZE)
    launch_kind<DENOISE_PASS_NORMALIZE, kMaxC>(P, guide, slope, in, out, C, grid, block, st, B, H, W);
  else
    launch_kind<DENOISE_PASS_SCATTER, kMaxC>(P, guide, slope, in, out, C, grid, block, st, B, H, W);
}

dim3 image_grid(int64_t B, int H, int W) {
  return dim3(static_cast<unsigned>((W + kBlockX - 1) / kBlockX), static_cast<unsigned>((H + kBlockY - 1) / kBlockY),
              static_cast<unsigned>(B));
}

}  // namespace

int denoise_set_cuda_kernel(int kernel) {
  const int previous = g_denoise_kernel;
  if (kernel == DENOISE_CUDA_TILED || kernel == DENOISE_CUDA_PLAIN) g_denoise_kernel = kernel;
  return previous;
}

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
      launch_pass<3>(P, kind, guide, slope, in, out, C, grid, block, st, B, H, W);
      break;
    case 8:
      launch_pass<8>(P, kind, guide, slope, in, out, C, grid, block, st, B, H, W);
      break;
    default:
      launch_pass<DENOISE_MAX_CHANNELS>(P, kind, guide, slope, in, out, C, grid, block, st, B, H, W);
  }
}

}  // namespace irgspp
