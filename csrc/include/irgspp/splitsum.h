// Split-sum lookups (host and device): twin of irgspp/shading/splitsum.py's fg_lookup,
// PrefilteredEnv.lookup_specular / lookup_diffuse and shade_splitsum (same clamps, same operation
// order), for kernels that shade secondary hits without recursion.
//
// Tables are float32, row-major:
//   fg      [n_mu][n_r][2]  (scale A, bias B) at mu = (i + 0.5)/n_mu, roughness j/(n_r - 1)
//   levels  L lat-long maps packed back to back; level k is [H_k][W_k][3] at offset off[k]
//           (floats), roughness r_k = k/(L - 1); level 0 is the (unfiltered) map itself
//   irradiance  one lat-long map [H][W][3] of E(n)/pi
#pragma once

#include <cstdint>

#include "irgspp/bsdf.h"
#include "irgspp/common.h"
#include "irgspp/env_sampling.h"
#include "irgspp/numerics.h"
#include "irgspp/vec.h"

namespace irgspp {

// Most roughness levels a PrefilteredEnv may carry into a kernel (splitsum.py uses 6 by default).
constexpr int SPLITSUM_MAX_LEVELS = 16;

struct SplitSumView {
  const float* fg;  // [n_mu][n_r][2]
  int n_mu, n_r;
  const float* levels;  // packed levels
  int num_levels;       // L >= 2
  int level_h[SPLITSUM_MAX_LEVELS];
  int level_w[SPLITSUM_MAX_LEVELS];
  int64_t level_off[SPLITSUM_MAX_LEVELS];
  EnvMapView irradiance;
};

// (A, B) at cos theta_o = mu and roughness r, bilinear and clamped (fg_lookup), and their
// derivatives w.r.t. mu (before the clamp) and r (the backward of splitsum_grad.h; unused ones
// compile away).
struct FgTap {
  float a, b, da_dmu, db_dmu, da_dr, db_dr;
};

IRGS_HD FgTap splitsum_fg_tap(const SplitSumView& s, float mu, float r) {
  const int n_mu = s.n_mu, n_r = s.n_r;
  const float muc = clampf(mu, 0.0f, 1.0f);
  const float x_raw = muc * static_cast<float>(n_mu) - 0.5f;
  const float y_raw = r * static_cast<float>(n_r - 1);
  const float x = clampf(x_raw, 0.0f, static_cast<float>(n_mu) - 1.0f);
  const float y = clampf(y_raw, 0.0f, static_cast<float>(n_r) - 1.0f);
  const float x0 = fminf(floorf(x), static_cast<float>(n_mu - 2));
  const float y0 = fminf(floorf(y), static_cast<float>(n_r - 2));
  const float fx = x - x0, fy = y - y0;
  const int64_t i0 = static_cast<int64_t>(x0), j0 = static_cast<int64_t>(y0);
  const float* t00 = s.fg + 2 * (i0 * n_r + j0);
  const float* t10 = s.fg + 2 * ((i0 + 1) * n_r + j0);
  const float* t01 = s.fg + 2 * (i0 * n_r + j0 + 1);
  const float* t11 = s.fg + 2 * ((i0 + 1) * n_r + j0 + 1);
  const bool mu_in = mu >= 0.0f && mu <= 1.0f;
  const float sx =
      (mu_in && x_raw >= 0.0f && x_raw <= static_cast<float>(n_mu) - 1.0f) ? static_cast<float>(n_mu) : 0.0f;
  const float sy = (y_raw >= 0.0f && y_raw <= static_cast<float>(n_r) - 1.0f) ? static_cast<float>(n_r - 1) : 0.0f;
  float v[2], dx[2], dy[2];
  for (int c = 0; c < 2; ++c) {
    const float lo = t00[c] * (1.0f - fx) + t10[c] * fx;  // at j0
    const float hi = t01[c] * (1.0f - fx) + t11[c] * fx;  // at j0 + 1
    v[c] = lo * (1.0f - fy) + hi * fy;
    dx[c] = ((t10[c] - t00[c]) * (1.0f - fy) + (t11[c] - t01[c]) * fy) * sx;
    dy[c] = (hi - lo) * sy;
  }
  return FgTap{v[0], v[1], dx[0], dx[1], dy[0], dy[1]};
}

IRGS_HD void splitsum_fg(const SplitSumView& s, float mu, float r, float* a_out, float* b_out) {
  const FgTap t = splitsum_fg_tap(s, mu, r);
  *a_out = t.a;
  *b_out = t.b;
}

IRGS_HD EnvMapView splitsum_level(const SplitSumView& s, int k) {
  return EnvMapView{s.levels + s.level_off[k], s.level_h[k], s.level_w[k]};
}

// Prefiltered radiance in direction d at roughness r: bilinear within a level, linear between the
// two nearest levels (lookup_specular).
IRGS_HD Vec3 splitsum_specular(const SplitSumView& s, Vec3 d, float r) {
  const int n = s.num_levels;
  const float t = clampf(r, 0.0f, 1.0f) * static_cast<float>(n - 1);
  const float k0f = fminf(floorf(t), static_cast<float>(n - 2));
  const float f = t - k0f;
  const int k0 = static_cast<int>(k0f);
  const Vec3 a = env_lookup(splitsum_level(s, k0), d);
  const Vec3 b = env_lookup(splitsum_level(s, k0 + 1), d);
  return a * (1.0f - f) + b * f;
}

IRGS_HD Vec3 splitsum_diffuse(const SplitSumView& s, Vec3 n) { return env_lookup(s.irradiance, n); }

// (1 - m) albedo E(n) + Lpref(R, r) (F0 A + B), 0 unless n.wo > 0 (shade_splitsum); n, wo unit.
IRGS_HD Vec3 splitsum_shade(const SplitSumView& s, Vec3 n, Vec3 wo, Vec3 albedo, float roughness, float metallic) {
  const float mu = dot(n, wo);
  if (!(mu > 0.0f)) return make_vec3(0.0f, 0.0f, 0.0f);
  const Vec3 refl = n * (2.0f * mu) - wo;
  float a, b;
  splitsum_fg(s, clampf(mu, 0.0f, 1.0f), roughness, &a, &b);
  const Vec3 f0 = base_reflectance(albedo, metallic);
  const Vec3 spec = splitsum_specular(s, refl, roughness) * make_vec3(f0.x * a + b, f0.y * a + b, f0.z * a + b);
  const Vec3 diff = albedo * (1.0f - metallic) * splitsum_diffuse(s, n);
  return diff + spec;
}

}  // namespace irgspp
