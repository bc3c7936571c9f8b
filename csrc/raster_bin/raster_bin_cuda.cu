// CUDA tile binning: per-splat tile counts, their inclusive scan (CUB), one kernel emitting the
// (global tile << 32 | depth bits, flat index) pairs of every splat, a stable CUB radix sort over
// only the 32 + tile bits that can be set, and tile_start by binary search in the sorted keys.
#include <cuda_runtime.h>

#include <cub/device/device_radix_sort.cuh>
#include <cub/device/device_scan.cuh>

#include "raster_bin.h"

namespace irgspp {

namespace {

constexpr int kBlock = 256;

unsigned blocks_for(int64_t n) { return static_cast<unsigned>((n + kBlock - 1) / kBlock); }

int64_t num_tiles(const BinDims& d) { return d.C * int64_t(d.tiles_x) * int64_t(d.tiles_y); }

const char* last_error() {
  const cudaError_t e = cudaGetLastError();
  return e == cudaSuccess ? nullptr : cudaGetErrorString(e);
}

__global__ void count_kernel(BinDims d, const int* __restrict__ rect, int64_t* __restrict__ counts) {
  const int64_t ci = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (ci >= d.C * d.N) return;
  counts[ci] = tile_range_count(splat_tile_range(rect + 4 * ci, d.width, d.height));
}

// Splat ci owns slots [incl[ci-1], incl[ci]) and fills them in row-major tile order; within a key the
// order of slots is the splat index order, which the stable sort keeps. Slots >= cap are not
// written (cap = M on the exact path; the capacity path keeps the first cap slots).
__global__ void emit_kernel(BinDims d, const int* __restrict__ rect, const float* __restrict__ depth,
                            const int64_t* __restrict__ incl, int64_t cap, uint64_t* __restrict__ keys,
                            int* __restrict__ vals) {
  const int64_t ci = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (ci >= d.C * d.N) return;
  const int64_t end = incl[ci] < cap ? incl[ci] : cap;
  int64_t k = ci > 0 ? incl[ci - 1] : 0;
  if (k >= end) return;
  const TileRange r = splat_tile_range(rect + 4 * ci, d.width, d.height);
  const int64_t base = (ci / d.N) * int64_t(d.tiles_x) * int64_t(d.tiles_y);
  const float z = depth[ci];
  for (int ty = r.y0; ty < r.y1; ++ty) {
    for (int tx = r.x0; tx < r.x1; ++tx) {
      if (k == end) return;
      keys[k] = bin_key(base + int64_t(ty) * d.tiles_x + tx, z);
      vals[k] = static_cast<int>(ci);
      ++k;
    }
  }
}

// Capacity path: slots [M, cap) (M = *total, on the device) get the key of the one-past-last tile
// with all depth bits set, so the sort puts them last and no tile's list reaches them; ids -1.
__global__ void pad_kernel(int64_t cap, int64_t n_tiles, const int64_t* __restrict__ total,
                           uint64_t* __restrict__ keys, int* __restrict__ vals) {
  const int64_t j = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (j >= cap || j < *total) return;
  keys[j] = (static_cast<uint64_t>(n_tiles) << 32) | 0xffffffffull;
  vals[j] = -1;
}

// tile_start[u] = first position whose tile is >= u (torch.searchsorted, left), u in [0, n_tiles]:
// empty tiles get the start of the next non-empty one and tile_start[n_tiles] = m.
__global__ void tile_start_kernel(int64_t m, int64_t n_tiles, const uint64_t* __restrict__ keys,
                                  int* __restrict__ tile_start) {
  const int64_t u = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (u > n_tiles) return;
  int64_t lo = 0, hi = m;
  while (lo < hi) {
    const int64_t mid = lo + (hi - lo) / 2;
    if (static_cast<int64_t>(keys[mid] >> 32) < u)
      lo = mid + 1;
    else
      hi = mid;
  }
  tile_start[u] = static_cast<int>(lo);
}

}  // namespace

size_t raster_bin_scan_bytes_cuda(int64_t n) {
  size_t bytes = 0;
  cub::DeviceScan::InclusiveSum(nullptr, bytes, static_cast<const int64_t*>(nullptr), static_cast<int64_t*>(nullptr),
                                static_cast<int>(n));
  return bytes;
}

const char* raster_bin_count_cuda(const BinDims& d, const int* rect, int64_t* offsets, void* temp, size_t temp_bytes,
                                  void* stream) {
  const int64_t n = d.C * d.N;
  if (n == 0) return nullptr;
  const cudaStream_t s = static_cast<cudaStream_t>(stream);
  count_kernel<<<blocks_for(n), kBlock, 0, s>>>(d, rect, offsets);
  if (const char* err = last_error()) return err;
  size_t bytes = temp_bytes;
  const cudaError_t e = cub::DeviceScan::InclusiveSum(temp, bytes, static_cast<const int64_t*>(offsets), offsets + n,
                                                      static_cast<int>(n), s);
  return e == cudaSuccess ? nullptr : cudaGetErrorString(e);
}

size_t raster_bin_sort_bytes_cuda(const BinDims& d, int64_t m) {
  cub::DoubleBuffer<uint64_t> keys(nullptr, nullptr);
  cub::DoubleBuffer<int> vals(nullptr, nullptr);
  size_t bytes = 0;
  cub::DeviceRadixSort::SortPairs(nullptr, bytes, keys, vals, static_cast<int>(m), 0, bin_key_end_bit(num_tiles(d)));
  return bytes;
}

const char* raster_bin_sort_cuda(const BinDims& d, const int* rect, const float* depth, const int64_t* offsets,
                                 int64_t slots, bool pad, uint64_t* keys0, uint64_t* keys1, int* vals0, int* vals1,
                                 void* temp, size_t temp_bytes, int* tile_start, int* which, void* stream) {
  const int64_t n = d.C * d.N, n_tiles = num_tiles(d);
  *which = 0;
  if (n == 0 || slots == 0) return nullptr;
  const cudaStream_t s = static_cast<cudaStream_t>(stream);
  emit_kernel<<<blocks_for(n), kBlock, 0, s>>>(d, rect, depth, offsets + n, slots, keys0, vals0);
  if (const char* err = last_error()) return err;
  if (pad) {
    pad_kernel<<<blocks_for(slots), kBlock, 0, s>>>(slots, n_tiles, offsets + 2 * n - 1, keys0, vals0);
    if (const char* err = last_error()) return err;
  }
  cub::DoubleBuffer<uint64_t> keys(keys0, keys1);
  cub::DoubleBuffer<int> vals(vals0, vals1);
  size_t bytes = temp_bytes;
  const cudaError_t e = cub::DeviceRadixSort::SortPairs(temp, bytes, keys, vals, static_cast<int>(slots), 0,
                                                        bin_key_end_bit(n_tiles), s);
  if (e != cudaSuccess) return cudaGetErrorString(e);
  *which = vals.Current() == vals1 ? 1 : 0;
  tile_start_kernel<<<blocks_for(n_tiles + 1), kBlock, 0, s>>>(slots, n_tiles, keys.Current(), tile_start);
  return last_error();
}

}  // namespace irgspp
