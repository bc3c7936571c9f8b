#include <cuda_runtime.h>

#include <cstdlib>
#include <cstring>

#include "relight.h"

namespace irgspp {

namespace {
// 8x8 pixel tiles: neighbouring pixels of a warp (8 wide, 4 tall) shoot similar secondary rays,
// so their BVH traversals and env texel fetches stay coherent.
constexpr int kTile = 8;

// This thread's pixel of an 8x8 tile; tile rows start at row0 (a band's first row).
template <class View, class HitSource>
__device__ __forceinline__ void relight_thread(const RelightArgs& a, const RelightOut& o, int64_t row0) {
  const int64_t x = blockIdx.x * static_cast<int64_t>(kTile) + threadIdx.x;
  const int64_t y = row0 + blockIdx.y * static_cast<int64_t>(kTile) + threadIdx.y;
  if (x >= a.W || y >= a.H) return;
  relight_pixel<View, HitSource>(a, o, y * a.W + x);
}

// Args are passed by value (a few hundred bytes of kernel parameters). Register allocation left to
// ptxas (binary tree, sm_90: 80 registers and 644 bytes of spill stores, 12 resident blocks per SM).
template <class View, class HitSource>
__global__ void __launch_bounds__(kTile* kTile) relight_kernel(const RelightArgs a, const RelightOut o, int64_t row0) {
  relight_thread<View, HitSource>(a, o, row0);
}

// The same kernel compiled for at least MB resident blocks per SM: for 8, 128 registers and 48
// bytes of spill stores; for 16, at most 64 registers and 840 bytes of spills but 32 resident warps
// instead of 24. Measured on an H200 (s29, one call, 800², 1.32M triangles): 8/4/4 spp 5.49 ms at
// 16 blocks vs 6.09 left to ptxas and 7.07 at 8; 16/8/8 10.65 / 11.70 / 13.66; 256/128/128 162 /
// 175 / 204. The binary tree's kernel therefore runs the 16-block build by default; the wide
// trees' (159 / 168 registers left to ptxas, not timed at 16 blocks) keep ptxas's choice.
// IRGSPP_RELIGHT_MINBLOCKS selects another for an A/B: 0 (ptxas's choice), 8 or 16; any other
// value, or none, the default.
template <class View, int MB>
__global__ void __launch_bounds__(kTile* kTile, MB) relight_kernel_mb(const RelightArgs a, const RelightOut o) {
  relight_thread<View, RelightTraced<View>>(a, o, 0);
}

// Blocks per SM the view's kernel is built for by default (0: ptxas's choice).
template <class View>
constexpr int kDefaultMinBlocks = 0;
template <>
constexpr int kDefaultMinBlocks<MeshBvhView> = 16;

// Pass 1 of the two-pass schedule over one band: every sample drawn and traced, hits stored.
template <class View>
__global__ void __launch_bounds__(kTile* kTile) relight_trace_kernel(const RelightArgs a, int64_t row0) {
  const int64_t x = blockIdx.x * static_cast<int64_t>(kTile) + threadIdx.x;
  const int64_t y = row0 + blockIdx.y * static_cast<int64_t>(kTile) + threadIdx.y;
  if (x >= a.W || y >= a.H) return;
  relight_trace_pixel<View>(a, y * a.W + x);
}

// IRGSPP_RELIGHT_MINBLOCKS as 0 / 8 / 16, or `fallback` when unset or another value.
int min_blocks_env(int fallback) {
  const char* env = std::getenv("IRGSPP_RELIGHT_MINBLOCKS");
  if (env == nullptr) return fallback;
  if (std::strcmp(env, "0") == 0) return 0;
  if (std::strcmp(env, "8") == 0) return 8;
  if (std::strcmp(env, "16") == 0) return 16;
  return fallback;
}

template <class View>
void launch(const RelightArgs& a, const RelightOut& o, cudaStream_t s) {
  const dim3 block(kTile, kTile);
  const auto tiles_x = static_cast<unsigned>((a.W + kTile - 1) / kTile);
  if (a.schedule == RELIGHT_SCHEDULE_TWO_PASS) {
    for (int64_t row0 = 0; row0 < a.H; row0 += a.band_rows) {
      const int64_t rows = a.H - row0 < a.band_rows ? a.H - row0 : a.band_rows;
      const dim3 grid(tiles_x, static_cast<unsigned>((rows + kTile - 1) / kTile));
      relight_trace_kernel<View><<<grid, block, 0, s>>>(a, row0);
      relight_kernel<View, RelightStored><<<grid, block, 0, s>>>(a, o, row0);
    }
    return;
  }
  const dim3 grid(tiles_x, static_cast<unsigned>((a.H + kTile - 1) / kTile));
  const int mb = min_blocks_env(kDefaultMinBlocks<View>);
  if (mb == 8) {
    relight_kernel_mb<View, 8><<<grid, block, 0, s>>>(a, o);
  } else if (mb == 16) {
    relight_kernel_mb<View, 16><<<grid, block, 0, s>>>(a, o);
  } else {
    relight_kernel<View, RelightTraced<View>><<<grid, block, 0, s>>>(a, o, 0);
  }
}
}  // namespace

void relight_cuda(const RelightArgs& a, const RelightOut& o, void* stream) {
  if (a.H <= 0 || a.W <= 0) return;
  const cudaStream_t s = static_cast<cudaStream_t>(stream);
  if (a.bvh_width == 4) {
    launch<MeshBvh4View>(a, o, s);
  } else if (a.bvh_width == 8) {
    launch<MeshBvh8qView>(a, o, s);
  } else {
    launch<MeshBvhView>(a, o, s);
  }
}

}  // namespace irgspp
