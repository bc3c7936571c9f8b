// CPU tile binning: a counting sort by global tile (splats scattered in index order), then a sort of
// each tile's (depth bits, flat index) pairs, which is the stable depth sort of the reference.
// Cameras own disjoint tile ranges, so the count and scatter run in parallel over cameras; the
// per-tile sorts run in parallel over tiles. Small inputs stay serial: a parallel region costs more
// than they do (much more on an oversubscribed machine, where OpenMP barriers spin).
#include <algorithm>
#include <utility>
#include <vector>

#include "raster_bin.h"

namespace irgspp {

namespace {
constexpr int64_t kParallelPairs = int64_t(1) << 15;  // fewer pairs (or splat views, to count): serial
constexpr int64_t kMaxPairs = (int64_t(1) << 31) - 1;  // ids and tile_start are int32
}  // namespace

int64_t raster_bin_count_cpu(const BinDims& d, const int* rect, int64_t* tile_offsets) {
  const int64_t per_cam = int64_t(d.tiles_x) * d.tiles_y, n_tiles = d.C * per_cam;
  // M first, per splat (cheap), so that a list too long for int32 fails before M increments.
  int64_t m = 0;
  for (int64_t ci = 0; ci < d.C * d.N; ++ci) m += tile_range_count(splat_tile_range(rect + 4 * ci, d.width, d.height));
  if (m > kMaxPairs) return m;
  std::fill(tile_offsets, tile_offsets + n_tiles + 1, int64_t(0));
#pragma omp parallel for schedule(static) if (d.C > 1 && d.C * d.N > kParallelPairs)
  for (int64_t c = 0; c < d.C; ++c) {
    int64_t* cnt = tile_offsets + 1 + c * per_cam;  // count of tile t lands in slot t + 1
    for (int64_t i = 0; i < d.N; ++i) {
      const TileRange r = splat_tile_range(rect + 4 * (c * d.N + i), d.width, d.height);
      for (int ty = r.y0; ty < r.y1; ++ty)
        for (int tx = r.x0; tx < r.x1; ++tx) ++cnt[int64_t(ty) * d.tiles_x + tx];
    }
  }
  for (int64_t t = 0; t < n_tiles; ++t) tile_offsets[t + 1] += tile_offsets[t];
  return tile_offsets[n_tiles];
}

void raster_bin_fill_cpu(const BinDims& d, const int* rect, const float* depth, const int64_t* tile_offsets,
                         int* tile_start, int* ids) {
  const int64_t per_cam = int64_t(d.tiles_x) * d.tiles_y, n_tiles = d.C * per_cam;
  const int64_t m = tile_offsets[n_tiles];
  for (int64_t t = 0; t <= n_tiles; ++t) tile_start[t] = static_cast<int>(tile_offsets[t]);
  if (m == 0) return;
  // depth bits << 32 | flat index (< 2^31, checked by the caller): sorting these integers orders a
  // tile by depth, equal depths by index.
  std::vector<uint64_t> keys(static_cast<size_t>(m));
  std::vector<int64_t> cursor(tile_offsets, tile_offsets + n_tiles);
#pragma omp parallel for schedule(static) if (d.C > 1 && m > kParallelPairs)
  for (int64_t c = 0; c < d.C; ++c) {
    int64_t* cur = cursor.data() + c * per_cam;
    for (int64_t i = 0; i < d.N; ++i) {
      const int64_t ci = c * d.N + i;
      const TileRange r = splat_tile_range(rect + 4 * ci, d.width, d.height);
      if (tile_range_count(r) == 0) continue;
      const uint64_t key = (uint64_t(float_bits(depth[ci])) << 32) | uint64_t(ci);
      for (int ty = r.y0; ty < r.y1; ++ty)
        for (int tx = r.x0; tx < r.x1; ++tx) keys[cur[int64_t(ty) * d.tiles_x + tx]++] = key;
    }
  }
#pragma omp parallel for schedule(dynamic, 16) if (m > kParallelPairs)
  for (int64_t t = 0; t < n_tiles; ++t) {
    std::sort(keys.begin() + tile_offsets[t], keys.begin() + tile_offsets[t + 1]);
    for (int64_t j = tile_offsets[t]; j < tile_offsets[t + 1]; ++j) ids[j] = static_cast<int>(keys[j] & 0xffffffffu);
  }
}

void raster_bin_fill_truncated_cpu(const BinDims& d, const int* rect, const float* depth, int64_t cap,
                                   int* tile_start, int* ids) {
  const int64_t per_cam = int64_t(d.tiles_x) * d.tiles_y, n_tiles = d.C * per_cam;
  // (global tile << 32 | depth bits, flat index) in slot order, the first cap of them.
  std::vector<std::pair<uint64_t, int>> pairs;
  pairs.reserve(static_cast<size_t>(cap));
  for (int64_t ci = 0; ci < d.C * d.N && int64_t(pairs.size()) < cap; ++ci) {
    const TileRange r = splat_tile_range(rect + 4 * ci, d.width, d.height);
    const int64_t base = (ci / d.N) * per_cam;
    for (int ty = r.y0; ty < r.y1 && int64_t(pairs.size()) < cap; ++ty)
      for (int tx = r.x0; tx < r.x1 && int64_t(pairs.size()) < cap; ++tx)
        pairs.emplace_back(bin_key(base + int64_t(ty) * d.tiles_x + tx, depth[ci]), static_cast<int>(ci));
  }
  std::stable_sort(pairs.begin(), pairs.end(),
                   [](const std::pair<uint64_t, int>& a, const std::pair<uint64_t, int>& b) { return a.first < b.first; });
  int64_t j = 0;
  for (int64_t t = 0; t <= n_tiles; ++t) {
    while (j < int64_t(pairs.size()) && static_cast<int64_t>(pairs[j].first >> 32) < t) ++j;
    tile_start[t] = static_cast<int>(j);
  }
  for (size_t k = 0; k < pairs.size(); ++k) ids[k] = pairs[k].second;
  for (int64_t k = static_cast<int64_t>(pairs.size()); k < cap; ++k) ids[k] = -1;
}

}  // namespace irgspp
