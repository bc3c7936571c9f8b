#include <cuda_runtime.h>

#include "relight.h"

namespace irgspp {

namespace {
// 8x8 pixel tiles: neighbouring pixels of a warp (8 wide, 4 tall) shoot similar secondary rays,
// so their BVH traversals and env texel fetches stay coherent.
constexpr int kTile = 8;

// Args are passed by value (a few hundred bytes of kernel parameters).
template <class View>
__global__ void __launch_bounds__(kTile* kTile) relight_kernel(const RelightArgs a, const RelightOut o) {
  const int64_t x = blockIdx.x * static_cast<int64_t>(kTile) + threadIdx.x;
  const int64_t y = blockIdx.y * static_cast<int64_t>(kTile) + threadIdx.y;
  if (x >= a.W || y >= a.H) return;
  relight_pixel<View>(a, o, y * a.W + x);
}
}  // namespace

void relight_cuda(const RelightArgs& a, const RelightOut& o, void* stream) {
  if (a.H <= 0 || a.W <= 0) return;
  const dim3 block(kTile, kTile);
  const dim3 grid(static_cast<unsigned>((a.W + kTile - 1) / kTile), static_cast<unsigned>((a.H + kTile - 1) / kTile));
  if (a.bvh_width == 4) {
    relight_kernel<MeshBvh4View><<<grid, block, 0, static_cast<cudaStream_t>(stream)>>>(a, o);
  } else if (a.bvh_width == 8) {
    relight_kernel<MeshBvh8qView><<<grid, block, 0, static_cast<cudaStream_t>(stream)>>>(a, o);
  } else {
    relight_kernel<MeshBvhView><<<grid, block, 0, static_cast<cudaStream_t>(stream)>>>(a, o);
  }
}

}  // namespace irgspp
