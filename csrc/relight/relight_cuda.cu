#include <cuda_runtime.h>

#include <cstdlib>

#include "relight.h"

namespace irgspp {

namespace {
// 8x8 pixel tiles: neighbouring pixels of a warp (8 wide, 4 tall) shoot similar secondary rays,
// so their BVH traversals and env texel fetches stay coherent.
constexpr int kTile = 8;

// This thread's pixel of an 8x8 tile.
template <class View>
__device__ __forceinline__ void relight_thread(const RelightArgs& a, const RelightOut& o) {
  const int64_t x = blockIdx.x * static_cast<int64_t>(kTile) + threadIdx.x;
  const int64_t y = blockIdx.y * static_cast<int64_t>(kTile) + threadIdx.y;
  if (x >= a.W || y >= a.H) return;
  relight_pixel<View>(a, o, y * a.W + x);
}

// Args are passed by value (a few hundred bytes of kernel parameters).
template <class View>
__global__ void __launch_bounds__(kTile* kTile) relight_kernel(const RelightArgs a, const RelightOut o) {
  relight_thread<View>(a, o);
}

// The same kernel with room for more registers. Left to itself, ptxas gives the binary-tree kernel
// 80 registers and spills (sm_90: 556 bytes of spill stores) for 12 resident blocks per SM; asked
// for at least 8 blocks it takes 128 registers and spills 24 bytes. Which is faster is a GPU
// measurement: IRGSPP_RELIGHT_MINBLOCKS=8 selects this one (bench_relight's "minblocks8" rows);
// any other value, or none, the default.
template <class View>
__global__ void __launch_bounds__(kTile* kTile, 8) relight_kernel_mb8(const RelightArgs a, const RelightOut o) {
  relight_thread<View>(a, o);
}

template <class View>
void launch(const RelightArgs& a, const RelightOut& o, dim3 grid, dim3 block, cudaStream_t s, bool mb8) {
  if (mb8) {
    relight_kernel_mb8<View><<<grid, block, 0, s>>>(a, o);
  } else {
    relight_kernel<View><<<grid, block, 0, s>>>(a, o);
  }
}
}  // namespace

void relight_cuda(const RelightArgs& a, const RelightOut& o, void* stream) {
  if (a.H <= 0 || a.W <= 0) return;
  const dim3 block(kTile, kTile);
  const dim3 grid(static_cast<unsigned>((a.W + kTile - 1) / kTile), static_cast<unsigned>((a.H + kTile - 1) / kTile));
  const char* env = std::getenv("IRGSPP_RELIGHT_MINBLOCKS");
  const bool mb8 = env != nullptr && env[0] == '8' && env[1] == '\0';
  const cudaStream_t s = static_cast<cudaStream_t>(stream);
  if (a.bvh_width == 4) {
    launch<MeshBvh4View>(a, o, grid, block, s, mb8);
  } else if (a.bvh_width == 8) {
    launch<MeshBvh8qView>(a, o, grid, block, s, mb8);
  } else {
    launch<MeshBvhView>(a, o, grid, block, s, mb8);
  }
}

}  // namespace irgspp
