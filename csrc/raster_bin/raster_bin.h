// Tile binning of the 2DGS rasterizer (CPU and CUDA launchers; raw pointers, no torch).
// Inputs: rect [C,N,4] int32 pixel rectangles (empty = culled; clipped to the image), depth [C,N]
// float32 (centre depth, > 0 wherever the rectangle is not empty). Outputs: tile_start
// [C*TY*TX+1] int32 and ids [M] int32 (flat c*N+i), the splats of global tile t being
// ids[tile_start[t]:tile_start[t+1]], sorted by depth with ties in index order: exactly
// irgspp.raster.reference.bin_tiles. Depths with the sign bit set (outside that contract) sort as
// unsigned bits, after the positive ones, on both backends.
// Both backends run in two phases because M (the number of (tile, splat) pairs) sizes the
// buffers: count (M is read on the host), then fill.
// The capacity variant (raster_bin_capacity) sizes the lists by a caller-given capacity instead, so
// the host never reads M: the lists hold the first min(M, cap) pairs in slot order (splats in
// index order, each splat's tiles row-major), then sorted as above; ids [cap] is -1 past them and
// M comes back as a device tensor. With M <= cap the lists equal the exact ones.
#pragma once

#include <cstddef>
#include <cstdint>

#include "irgspp/tile_bin.h"

namespace irgspp {

// Per-tile counts: tile_offsets [C*TY*TX+1] int64 receives the exclusive prefix sum of the
// number of splats per global tile (tile_offsets[last] = M). Returns M; when M > 2^31 - 1 it
// returns at once, tile_offsets unwritten (the caller raises).
int64_t raster_bin_count_cpu(const BinDims& d, const int* rect, int64_t* tile_offsets);
// Lists from the counts above: tile_start [C*TY*TX+1], ids [M].
void raster_bin_fill_cpu(const BinDims& d, const int* rect, const float* depth, const int64_t* tile_offsets,
                         int* tile_start, int* ids);
// Capacity variant when M > cap: the first cap pairs in slot order, stably sorted by (tile, depth
// bits): tile_start [C*TY*TX+1] (last entry cap), ids [cap]. Serial (an overflow path).
void raster_bin_fill_truncated_cpu(const BinDims& d, const int* rect, const float* depth, int64_t cap,
                                   int* tile_start, int* ids);

#ifdef IRGSPP_WITH_CUDA
// Launchers return nullptr on success, else the CUDA error string. `stream` is a cudaStream_t
// passed as void*; `temp` is caller-allocated device scratch of the size the *_bytes query gives.
//
// Phase 1: offsets [2, C*N] int64: row 0 per-splat tile counts, row 1 their inclusive prefix sum
// (so M = offsets[1][C*N-1], read on the host). Needs C*N > 0.
size_t raster_bin_scan_bytes_cuda(int64_t n);
const char* raster_bin_count_cuda(const BinDims& d, const int* rect, int64_t* offsets, void* temp, size_t temp_bytes,
                                  void* stream);
// Phase 2: emit (key, flat index) pairs into keys0 / vals0 [slots], radix-sort them on 32 + tile
// bits (CUB, stable) ping-ponging with keys1 / vals1, and write tile_start from the sorted keys.
// *which = 0 or 1 says whether the sorted ids ended in vals0 or vals1. Exact lists: slots = M,
// pad = false. Capacity lists: slots = the capacity, pad = true (M stays on the device: slots past
// it get a key after every tile's and id -1; the first `slots` pairs are kept when M > slots).
// Scratch: raster_bin_sort_bytes_cuda(d, slots). Needs 0 < slots < 2^31.
size_t raster_bin_sort_bytes_cuda(const BinDims& d, int64_t m);
const char* raster_bin_sort_cuda(const BinDims& d, const int* rect, const float* depth, const int64_t* offsets,
                                 int64_t slots, bool pad, uint64_t* keys0, uint64_t* keys1, int* vals0, int* vals1,
                                 void* temp, size_t temp_bytes, int* tile_start, int* which, void* stream);
#endif

}  // namespace irgspp
