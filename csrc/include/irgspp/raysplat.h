// Ray / 2D-Gaussian-splat hit math shared by the CPU and CUDA tracers (twin of
// irgspp/tracing/gaussian_reference.py). A splat is stored for traversal as 16 floats
// ("prepared splat"):
//   [0..2] mean, [3] opacity (0 when a scale is <= 0: such a splat is never hit),
//   [4..6] R[:,0]/s0, [8..10] R[:,1]/s1, [12..14] n = R[:,2];
//   [7] q_max = 2 ln(opacity / SPLAT_MIN_ALPHA): u² + v² beyond it (with a margin) cannot reach the
//   min alpha, so the hit test rejects it before the exp; [11], [15] unused.
// Its bound is the disc of radius cutoff·s (cutoff = sqrt(2 ln(o/α_min))) in its plane, as an AABB.
#pragma once

#include <cmath>

#include "irgspp/common.h"
#include "irgspp/constants.h"
#include "irgspp/splat.h"
#include "irgspp/vec.h"

namespace irgspp {

constexpr int RAYSPLAT_STRIDE = 16;
// AABB padding: a fraction of the disc radius plus a fraction of the coordinates' magnitude, so
// the BVH slab test (rounded differently from the exact hit) never rejects a hit the hit test
// accepts: a hit point then lies >= pad inside its box, i.e. >= pad/|d| along the ray.
constexpr float RAYSPLAT_BOX_PAD_REL = 1e-2f;
constexpr float RAYSPLAT_BOX_PAD_ABS = 1e-6f;

// Relative and absolute margin of the q_max pre-reject in raysplat_hit.
constexpr float RAYSPLAT_QMAX_MARGIN = 1e-4f;

struct SplatHit {
  float t, alpha;
};

// Fill the prepared splat `out` (16 floats) and its bound `box` (lo.xyz, hi.xyz).
IRGS_HD void raysplat_prepare(const float* mean, const float* quat, const float* scale, float opacity, float* out,
                              float* box) {
  const Mat3 r = quat_to_rotmat(quat[0], quat[1], quat[2], quat[3]);
  const float s0 = scale[0], s1 = scale[1];
  const bool good = s0 > 0.0f && s1 > 0.0f && opacity > 0.0f;
  const float is0 = good ? 1.0f / s0 : 0.0f, is1 = good ? 1.0f / s1 : 0.0f;
  out[0] = mean[0], out[1] = mean[1], out[2] = mean[2], out[3] = good ? opacity : 0.0f;
  for (int a = 0; a < 3; ++a) {
    out[4 + a] = r.m[a][0] * is0;
    out[8 + a] = r.m[a][1] * is1;
    out[12 + a] = r.m[a][2];
  }
  out[7] = good ? 2.0f * logf(opacity / SPLAT_MIN_ALPHA) : -INFINITY;
  out[11] = out[15] = 0.0f;
  const float cut = good ? splat_cutoff_radius(opacity) : 0.0f;
  const float ss0 = good ? s0 : 0.0f, ss1 = good ? s1 : 0.0f;
  const float pad_r = RAYSPLAT_BOX_PAD_REL * cut * fmaxf(ss0, ss1);
  const float mag = fmaxf(fabsf(mean[0]), fmaxf(fabsf(mean[1]), fabsf(mean[2])));
  for (int a = 0; a < 3; ++a) {
    const float e0 = r.m[a][0] * ss0, e1 = r.m[a][1] * ss1;
    const float ext = cut * sqrtf(e0 * e0 + e1 * e1) + pad_r + RAYSPLAT_BOX_PAD_ABS * mag;
    box[a] = mean[a] - ext;
    box[3 + a] = mean[a] + ext;
  }
}

// Bound of one piece of a splat's α ≥ α_min ellipse for split-reference trees: the ellipse, in
// its own plane with coordinates normalised to the unit disc, cut by a g × g grid over [-1, 1]²;
// piece (i, j) = cell [u_i, u_i+1] × [v_j, v_j+1] ∩ disc, mapped by p = mean + u·a + v·b
// (a = cut·s0·R[:,0], b = cut·s1·R[:,1]). The region is convex, so each coordinate's extremes lie
// at a cell corner inside the disc, a crossing of a cell edge with the circle, or the circle's
// tangent point of that coordinate when it lies in the cell: the box of those candidates is the
// exact box of the piece, padded as raysplat_prepare pads (so the slab test never rejects a hit
// the hit test accepts, on either side of a cut). Returns false for a cell outside the disc and
// for a splat that is never hit (raysplat_prepare's `good`); g = 1 gives the ellipse's box.
// Host only (the split build runs on the CPU).
inline bool raysplat_piece_box(const float* mean, const float* quat, const float* scale, float opacity, int g, int i,
                               int j, float* box) {
  const float s0 = scale[0], s1 = scale[1];
  if (!(s0 > 0.0f && s1 > 0.0f && opacity > 0.0f)) return false;
  const Mat3 r = quat_to_rotmat(quat[0], quat[1], quat[2], quat[3]);
  const float cut = splat_cutoff_radius(opacity);
  if (!(cut > 0.0f)) return false;
  const float u0 = -1.0f + 2.0f * i / g, u1 = -1.0f + 2.0f * (i + 1) / g;
  const float v0 = -1.0f + 2.0f * j / g, v1 = -1.0f + 2.0f * (j + 1) / g;
  // At most 4 corners + 8 edge crossings + 6 tangent points.
  float cu[18], cv[18];
  int nc = 0;
  auto add = [&](float u, float v) {
    if (u >= u0 && u <= u1 && v >= v0 && v <= v1 && u * u + v * v <= 1.0f + 1e-6f) cu[nc] = u, cv[nc] = v, ++nc;
  };
  add(u0, v0), add(u0, v1), add(u1, v0), add(u1, v1);
  for (int e = 0; e < 2; ++e) {
    const float u = e == 0 ? u0 : u1, v = e == 0 ? v0 : v1;
    if (fabsf(u) <= 1.0f) {
      const float w = sqrtf(fmaxf(1.0f - u * u, 0.0f));
      add(u, w), add(u, -w);
    }
    if (fabsf(v) <= 1.0f) {
      const float w = sqrtf(fmaxf(1.0f - v * v, 0.0f));
      add(w, v), add(-w, v);
    }
  }
  float a[3], b[3];
  for (int c = 0; c < 3; ++c) a[c] = cut * s0 * r.m[c][0], b[c] = cut * s1 * r.m[c][1];
  for (int c = 0; c < 3; ++c) {
    const float len = sqrtf(a[c] * a[c] + b[c] * b[c]);
    if (len > 0.0f) add(a[c] / len, b[c] / len), add(-a[c] / len, -b[c] / len);
  }
  if (nc == 0) return false;
  const float pad_r = RAYSPLAT_BOX_PAD_REL * cut * fmaxf(s0, s1);
  const float mag = fmaxf(fabsf(mean[0]), fmaxf(fabsf(mean[1]), fabsf(mean[2])));
  const float pad = pad_r + RAYSPLAT_BOX_PAD_ABS * mag;
  for (int c = 0; c < 3; ++c) {
    float lo = INFINITY, hi = -INFINITY;
    for (int k = 0; k < nc; ++k) {
      const float x = mean[c] + cu[k] * a[c] + cv[k] * b[c];
      lo = fminf(lo, x), hi = fmaxf(hi, x);
    }
    box[c] = lo - pad;
    box[3 + c] = hi + pad;
  }
  return true;
}

// Exact ray-plane hit of prepared splat `sp` for ray o + t d (|d| = dlen): returns false when
// the ray is parallel to the plane (|d·n| < MIN_COS |d|), t is outside (t_min, t_max) or the
// alpha is below SPLAT_MIN_ALPHA (NaN rejects too).
IRGS_HD bool raysplat_hit(const float* sp, Vec3 o, Vec3 d, float dlen, float t_min, float t_max, SplatHit* hit) {
  const float op = sp[3];
  if (!(op > 0.0f)) return false;
  const Vec3 mu = make_vec3(sp[0], sp[1], sp[2]);
  const Vec3 n = make_vec3(sp[12], sp[13], sp[14]);
  const float dn = dot(d, n);
  if (!(fabsf(dn) >= MIN_COS * dlen)) return false;
  const float t = dot(mu - o, n) / dn;
  if (!(t > t_min && t < t_max)) return false;
  const Vec3 diff = o + d * t - mu;
  const float u = dot(diff, make_vec3(sp[4], sp[5], sp[6]));
  const float v = dot(diff, make_vec3(sp[8], sp[9], sp[10]));
  const float q = u * u + v * v;
  // Conservative pre-reject: beyond q_max (1 + 1e-4) + 1e-4 the alpha is below the minimum by a
  // relative 5e-5 (q_max + 1) or more, far past the float error of the exact test below, which
  // alone decides every other case: the accepted hits are exactly those without this line.
  if (q > sp[7] * (1.0f + RAYSPLAT_QMAX_MARGIN) + RAYSPLAT_QMAX_MARGIN) return false;
  const float alpha = fminf(SPLAT_MAX_ALPHA, op * expf(-0.5f * q));
  if (!(alpha >= SPLAT_MIN_ALPHA)) return false;
  hit->t = t;
  hit->alpha = alpha;
  return true;
}

// Vector-Jacobian product of quat_to_rotmat (including the normalisation): dR[a][c] = dL/dR_ac
// -> dL/dq (w, x, y, z). Zero for a degenerate quaternion (the identity fallback is constant).
IRGS_HD void quat_to_rotmat_vjp(const float* q, const float dR[3][3], float* dq) {
  float w = q[0], x = q[1], y = q[2], z = q[3];
  const float n2 = w * w + x * x + y * y + z * z;
  if (!(n2 > NORMALIZE_EPS2)) {
    dq[0] = dq[1] = dq[2] = dq[3] = 0.0f;
    return;
  }
  const float inv = 1.0f / sqrtf(n2);
  w *= inv, x *= inv, y *= inv, z *= inv;
  const float(*G)[3] = dR;
  const float gw = 2.f * (-z * G[0][1] + y * G[0][2] + z * G[1][0] - x * G[1][2] - y * G[2][0] + x * G[2][1]);
  const float gx = 2.f * (y * G[0][1] + z * G[0][2] + y * G[1][0] - 2.f * x * G[1][1] - w * G[1][2] + z * G[2][0] +
                          w * G[2][1] - 2.f * x * G[2][2]);
  const float gy = 2.f * (-2.f * y * G[0][0] + x * G[0][1] + w * G[0][2] + x * G[1][0] + z * G[1][2] - w * G[2][0] +
                          z * G[2][1] - 2.f * y * G[2][2]);
  const float gz = 2.f * (-2.f * z * G[0][0] - w * G[0][1] + x * G[0][2] + w * G[1][0] - 2.f * z * G[1][1] +
                          y * G[1][2] + x * G[2][0] + y * G[2][1]);
  const float proj = w * gw + x * gx + y * gy + z * gz;
  dq[0] = (gw - w * proj) * inv;
  dq[1] = (gx - x * proj) * inv;
  dq[2] = (gy - y * proj) * inv;
  dq[3] = (gz - z * proj) * inv;
}

}  // namespace irgspp
