// C++/CUDA twins of irgspp/numerics.py: finite for finite input.
#pragma once

#include <cmath>
#include <cstdint>

#include "irgspp/common.h"
#include "irgspp/constants.h"
#include "irgspp/vec.h"

namespace irgspp {

IRGS_HD float clampf(float x, float lo, float hi) { return fminf(fmaxf(x, lo), hi); }
IRGS_HD float clamp01(float x) { return clampf(x, 0.0f, 1.0f); }
IRGS_HD float safe_sqrt(float x) { return x > 0.0f ? sqrtf(x) : 0.0f; }
IRGS_HD float safe_acos(float x) { return acosf(clampf(x, -1.0f, 1.0f)); }
IRGS_HD float safe_asin(float x) { return asinf(clampf(x, -1.0f, 1.0f)); }

// Texel column floor(x) wrapped into [0, w). A NaN or infinite x (from a NaN direction) maps to
// column 0 instead of an undefined float-to-integer cast; the caller's interpolation weight,
// computed from x itself, still carries the NaN into the result.
IRGS_HD int64_t wrap_column(float x_floor, int w) {
  if (!(fabsf(x_floor) < 1.0e18f)) return 0;
  int64_t j = static_cast<int64_t>(x_floor) % w;
  return j < 0 ? j + w : j;
}

// v/|v|, or `fallback` when |v|^2 < NORMALIZE_EPS2 (same rule as numerics.safe_normalize).
IRGS_HD Vec3 safe_normalize(Vec3 v, Vec3 fallback) {
  const float n2 = length2(v);
  if (!(n2 > NORMALIZE_EPS2)) return fallback;
  const float inv = 1.0f / sqrtf(n2);
  return v * inv;
}
IRGS_HD Vec3 safe_normalize(Vec3 v) { return safe_normalize(v, make_vec3(0.0f, 0.0f, 1.0f)); }

}  // namespace irgspp
