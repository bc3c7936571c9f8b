// Tile binning of splats, shared by the CPU and CUDA raster_bin kernels (twin of
// irgspp.raster.reference.bin_tiles): which tiles (RASTER_TILE pixels square) a splat's pixel
// rectangle touches, and the 64-bit radix-sort key (global tile << 32 | depth bits) of one (tile, splat) pair on CUDA.
#pragma once

#include <cstring>

#include "irgspp/common.h"
#include "irgspp/raster_math.h"

namespace irgspp {

struct BinDims {
  int64_t C, N;          // cameras, splats per camera
  int width, height;     // image size in pixels
  int tiles_x, tiles_y;  // tiles per image row / column
};

// Tiles [x0, x1) x [y0, y1) touched by a pixel rectangle (x0, y0, x1, y1); empty (all zero) when
// the rectangle is empty (a culled splat). The rectangle is first clipped to the image: the
// preprocess writes rectangles inside [0,W] x [0,H], where the clip changes nothing, and it keeps
// any other rectangle from addressing tiles that do not exist (the reference on the clipped
// rectangle gives the same lists).
struct TileRange {
  int x0, y0, x1, y1;
};

IRGS_HD int bin_clamp(int v, int lo, int hi) { return v < lo ? lo : (v > hi ? hi : v); }

IRGS_HD TileRange splat_tile_range(const int* rect, int width, int height) {
  TileRange t{0, 0, 0, 0};
  const int x0 = bin_clamp(rect[0], 0, width), y0 = bin_clamp(rect[1], 0, height);
  const int x1 = bin_clamp(rect[2], 0, width), y1 = bin_clamp(rect[3], 0, height);
  if (!(x1 > x0 && y1 > y0)) return t;
  // Non-negative here, so / is floor; (x1 - 1) / T + 1 is ceil(x1 / T) without overflow.
  t.x0 = x0 / RASTER_TILE, t.y0 = y0 / RASTER_TILE;
  t.x1 = (x1 - 1) / RASTER_TILE + 1, t.y1 = (y1 - 1) / RASTER_TILE + 1;
  return t;
}

IRGS_HD int64_t tile_range_count(const TileRange& t) {
  return static_cast<int64_t>(t.x1 - t.x0) * static_cast<int64_t>(t.y1 - t.y0);
}

// Bit pattern of a float32. Depths of visible splats are > near > 0, so their patterns (sign bit
// clear) sort like the values, as unsigned 32-bit integers.
IRGS_HD uint32_t float_bits(float f) {
#if defined(__CUDA_ARCH__)
  return __float_as_uint(f);
#else
  uint32_t u;
  std::memcpy(&u, &f, sizeof(u));
  return u;
#endif
}

// Key of a (global tile, splat) pair: global tile = camera * tiles_x * tiles_y + tile in the image.
IRGS_HD uint64_t bin_key(int64_t global_tile, float depth) {
  return (static_cast<uint64_t>(global_tile) << 32) | static_cast<uint64_t>(float_bits(depth));
}

// Bits the radix sort must look at: 32 depth bits plus the bit length of the number of tiles (so
// every global tile index < C * tiles_x * tiles_y fits).
IRGS_HD int bin_key_end_bit(int64_t n_tiles) {
  int bits = 0;
  while (bits < 31 && (int64_t(1) << bits) <= n_tiles) ++bits;
  return 32 + bits;
}

}  // namespace irgspp
