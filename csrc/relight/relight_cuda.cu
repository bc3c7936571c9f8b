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

// Args are passed by value (a few hundred bytes of kernel parameters).
template <class View, class HitSource>
__global__ void __launch_bounds__(kTile* kTile) relight_kernel(const RelightArgs a, const RelightOut o, int64_t row0) {
  relight_thread<View, HitSource>(a, o, row0);
}

// The same kernel compiled for at least MB resident blocks per SM. Left to itself, ptxas gives the
// binary-tree kernel 80 registers and spills (sm_90: 556 bytes of spill stores) for 12 resident
// blocks; for at least 8 blocks it takes 128 registers and spills 24 bytes, for 16 at most 64
// registers (more spills, two thirds more resident warps). Which is faster is a GPU measurement:
// IRGSPP_RELIGHT_MINBLOCKS=8 or 16 selects one (bench_relight's "minblocks8" rows,
// relight_breakdown's shading rows); any other value, or none, the default.
template <class View, int MB>
__global__ void __launch_bounds__(kTile* kTile, MB) relight_kernel_mb(const RelightArgs a, const RelightOut o) {
  relight_thread<View, RelightTraced<View>>(a, o, 0);
}

// Pass 1 of the two-pass schedule over one band: every sample drawn and traced, hits stored.
template <class View>
__global__ void __launch_bounds__(kTile* kTile) relight_trace_kernel(const RelightArgs a, int64_t row0) {
  const int64_t x = blockIdx.x * static_cast<int64_t>(kTile) + threadIdx.x;
  const int64_t y = row0 + blockIdx.y * static_cast<int64_t>(kTile) + threadIdx.y;
  if (x >= a.W || y >= a.H) return;
  relight_trace_pixel<View>(a, y * a.W + x);
}

int min_blocks_env() {
  const char* env = std::getenv("IRGSPP_RELIGHT_MINBLOCKS");
  if (env == nullptr) return 0;
  if (std::strcmp(env, "8") == 0) return 8;
  if (std::strcmp(env, "16") == 0) return 16;
  return 0;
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
  const int mb = min_blocks_env();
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
