// Host-side: fills a SplitSumView's level table from (H_k, W_k) pairs, checked; shared by the
// split-sum and relight ops' torch glue. Returns the floats the packed levels must hold.
#pragma once

#include <ATen/ATen.h>

#include "irgspp/splitsum.h"

namespace irgspp {

inline int64_t splitsum_fill_levels(SplitSumView& s, at::IntArrayRef level_shapes, const char* op) {
  const int64_t L = static_cast<int64_t>(level_shapes.size()) / 2;
  TORCH_CHECK(level_shapes.size() % 2 == 0 && L >= 2 && L <= SPLITSUM_MAX_LEVELS, op,
              ": level_shapes must hold (H_k, W_k) of 2..", SPLITSUM_MAX_LEVELS, " levels, got ",
              level_shapes.size(), " values");
  s.num_levels = static_cast<int>(L);
  int64_t off = 0;
  for (int64_t k = 0; k < SPLITSUM_MAX_LEVELS; ++k) {
    s.level_off[k] = off;
    s.level_h[k] = s.level_w[k] = 0;
    if (k >= L) continue;
    const int64_t h = level_shapes[2 * k], w = level_shapes[2 * k + 1];
    TORCH_CHECK(h >= 1 && w >= 1 && h < (1 << 20) && w < (1 << 20), op, ": level ", k, " has shape ", h, "x", w);
    s.level_h[k] = static_cast<int>(h);
    s.level_w[k] = static_cast<int>(w);
    off += 3 * h * w;
  }
  return off;
}

}  // namespace irgspp
