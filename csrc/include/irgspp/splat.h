// 2D Gaussian splat geometry: twin of irgspp/splat.py. Quaternions are (w, x, y, z).
#pragma once

#include <cmath>

#include "irgspp/common.h"
#include "irgspp/constants.h"
#include "irgspp/vec.h"

namespace irgspp {

struct Mat3 {
  float m[3][3];  // row-major
};

// Rotation from a quaternion (w, x, y, z), normalised first (a zero quaternion gives identity,
// matching normalize_quat in Python).
IRGS_HD Mat3 quat_to_rotmat(float w, float x, float y, float z) {
  const float n2 = w * w + x * x + y * y + z * z;
  if (!(n2 > NORMALIZE_EPS2)) {
    w = 1.0f;
    x = y = z = 0.0f;
  } else {
    const float inv = 1.0f / sqrtf(n2);
    w *= inv, x *= inv, y *= inv, z *= inv;
  }
  Mat3 r;
  r.m[0][0] = 1.f - 2.f * (y * y + z * z), r.m[0][1] = 2.f * (x * y - w * z), r.m[0][2] = 2.f * (x * z + w * y);
  r.m[1][0] = 2.f * (x * y + w * z), r.m[1][1] = 1.f - 2.f * (x * x + z * z), r.m[1][2] = 2.f * (y * z - w * x);
  r.m[2][0] = 2.f * (x * z - w * y), r.m[2][1] = 2.f * (y * z + w * x), r.m[2][2] = 1.f - 2.f * (x * x + y * y);
  return r;
}

IRGS_HD Vec3 mat3_col(const Mat3& r, int c) { return make_vec3(r.m[0][c], r.m[1][c], r.m[2][c]); }

// sqrt(2 ln(o / min_alpha)), 0 when o <= min_alpha (same as splat_cutoff_radius in Python).
IRGS_HD float splat_cutoff_radius(float opacity, float min_alpha = SPLAT_MIN_ALPHA) {
  const float ratio = opacity / min_alpha;
  return ratio > 1.0f ? sqrtf(2.0f * logf(ratio)) : 0.0f;
}

}  // namespace irgspp
