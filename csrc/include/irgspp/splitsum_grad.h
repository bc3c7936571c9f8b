// Backward of splitsum_shade (splitsum.h), host and device: the gradient torch autograd gives
// irgspp/shading/splitsum.py's shade_splitsum (same clamp masks, same pole substitutions), for the
// fused split-sum op of stage 1 (csrc/splitsum).
//
// Conventions of the reference this follows:
//   - clamp(x, lo, hi) passes the gradient where lo <= x <= hi (both ends included), floor none;
//   - at a pole (x = y = 0) the azimuth gets no gradient, and sqrt(x² + y²) has gradient 0 there;
//   - pixels with n·wo <= 0 shade to 0 and get no gradient at all;
//   - wo gets no gradient (stage 1's view directions are constants).
// Texel gradients are scattered with the caller's `add(float* p, float v)` (an atomic add).
#pragma once

#include <cstdint>

#include "irgspp/splitsum.h"

namespace irgspp {

// Bilinear footprint of env_lookup at direction d and the derivatives of its fractions.
struct EnvTap {
  int64_t idx[4];  // texel indices i*W + j of (i0,j0), (i0,j1), (i1,j0), (i1,j1)
  float fx, fy;
  Vec3 dfx, dfy;  // d fx / d d, d fy / d d
};

IRGS_HD EnvTap env_tap(const EnvMapView& env, Vec3 d) {
  const int h = env.H, w = env.W;
  const float r2 = d.x * d.x + d.y * d.y;
  const float r = safe_sqrt(r2);
  const bool pole = r2 <= 0.0f;
  const float px = pole ? 1.0f : d.x, py = pole ? 0.0f : d.y;
  float u = 0.5f - atan2f(py, px) * INV_TWO_PI;
  if (u >= 1.0f) u = u - 1.0f;
  if (u < 0.0f) u = u + 1.0f;
  const bool zero = pole && d.z == 0.0f;
  const float rr = zero ? 0.0f : r, zz = zero ? 1.0f : d.z;
  const float v = atan2f(rr, zz) * INV_PI;
  // du/dd: u = 0.5 - atan2(y, x) / 2pi; none at a pole.
  const float du_dx = pole ? 0.0f : py / r2 * INV_TWO_PI;
  const float du_dy = pole ? 0.0f : -px / r2 * INV_TWO_PI;
  // dv/dd: v = atan2(r, z) / pi with r = sqrt(x² + y²) (gradient 0 at r2 = 0).
  const float q = rr * rr + zz * zz;
  const float dv_dr = zero ? 0.0f : zz / q * INV_PI;
  const float dv_dz = zero ? 0.0f : -rr / q * INV_PI;
  const float dr_dx = r2 > 0.0f ? d.x / r : 0.0f, dr_dy = r2 > 0.0f ? d.y / r : 0.0f;
  const float x = u * static_cast<float>(w) - 0.5f;
  const float y_raw = v * static_cast<float>(h) - 0.5f;
  const float y = clampf(y_raw, 0.0f, static_cast<float>(h) - 1.0f);
  const float x0 = floorf(x);
  const float y0 = fminf(floorf(y), static_cast<float>(h - 1));
  EnvTap t;
  t.fx = x - x0;
  t.fy = y - y0;
  const float sx = static_cast<float>(w);
  const float sy = (y_raw >= 0.0f && y_raw <= static_cast<float>(h) - 1.0f) ? static_cast<float>(h) : 0.0f;
  t.dfx = make_vec3(sx * du_dx, sx * du_dy, 0.0f);
  t.dfy = make_vec3(sy * dv_dr * dr_dx, sy * dv_dr * dr_dy, sy * dv_dz);
  const int64_t j0 = wrap_column(x0, w);
  const int64_t j1 = (j0 + 1) % w;
  const int64_t i0 = static_cast<int64_t>(y0);
  const int64_t i1 = i0 + 1 < h ? i0 + 1 : h - 1;
  t.idx[0] = i0 * w + j0;
  t.idx[1] = i0 * w + j1;
  t.idx[2] = i1 * w + j0;
  t.idx[3] = i1 * w + j1;
  return t;
}

// Value of a tap (env_lookup's result) and, per channel, its gradient w.r.t. the direction.
IRGS_HD Vec3 env_tap_value(const float* data, const EnvTap& t, Vec3* grad_dir /* [3]: channel c */) {
  Vec3 out;
  float* o = &out.x;
  for (int c = 0; c < 3; ++c) {
    const float t00 = data[3 * t.idx[0] + c], t01 = data[3 * t.idx[1] + c];
    const float t10 = data[3 * t.idx[2] + c], t11 = data[3 * t.idx[3] + c];
    const float top = t00 * (1.0f - t.fx) + t01 * t.fx;
    const float bot = t10 * (1.0f - t.fx) + t11 * t.fx;
    o[c] = top * (1.0f - t.fy) + bot * t.fy;
    const float d_fx = (t01 - t00) * (1.0f - t.fy) + (t11 - t10) * t.fy;
    const float d_fy = bot - top;
    grad_dir[c] = t.dfx * d_fx + t.dfy * d_fy;
  }
  return out;
}

// Scatter g (per channel) times the tap's bilinear weights into grad_data [texels][3].
template <class AddF>
IRGS_HD void env_tap_scatter(float* grad_data, const EnvTap& t, Vec3 g, AddF add) {
  const float w[4] = {(1.0f - t.fx) * (1.0f - t.fy), t.fx * (1.0f - t.fy), (1.0f - t.fx) * t.fy, t.fx * t.fy};
  const float* gc = &g.x;
  for (int k = 0; k < 4; ++k) {
    if (w[k] == 0.0f) continue;
    for (int c = 0; c < 3; ++c)
      if (gc[c] != 0.0f) add(grad_data + 3 * t.idx[k] + c, gc[c] * w[k]);
  }
}

struct SplitSumGrad {
  Vec3 normal, albedo;
  float roughness, metallic;
};

// Gradient of splitsum_shade's output (upstream g) w.r.t. normal, albedo, roughness, metallic;
// the prefiltered levels' and the irradiance map's texel gradients are added into g_levels
// (layout of s.levels) and g_irradiance (layout of s.irradiance.data).
template <class AddF>
IRGS_HD SplitSumGrad splitsum_shade_bwd(const SplitSumView& s, Vec3 n, Vec3 wo, Vec3 albedo, float roughness,
                                        float metallic, Vec3 g, float* g_levels, float* g_irradiance, AddF add) {
  SplitSumGrad out{make_vec3(0.0f, 0.0f, 0.0f), make_vec3(0.0f, 0.0f, 0.0f), 0.0f, 0.0f};
  const float mu = dot(n, wo);
  if (!(mu > 0.0f)) return out;
  const Vec3 refl = n * (2.0f * mu) - wo;
  const FgTap fg = splitsum_fg_tap(s, mu, roughness);
  const Vec3 f0 = base_reflectance(albedo, metallic);
  // Level blend of lookup_specular.
  const int nl = s.num_levels;
  const bool r_in = roughness >= 0.0f && roughness <= 1.0f;
  const float t = clampf(roughness, 0.0f, 1.0f) * static_cast<float>(nl - 1);
  const float k0f = fminf(floorf(t), static_cast<float>(nl - 2));
  const float f = t - k0f;
  const int k0 = static_cast<int>(k0f);
  const EnvMapView la = splitsum_level(s, k0), lb = splitsum_level(s, k0 + 1);
  const EnvTap ta = env_tap(la, refl), tb = env_tap(lb, refl);
  Vec3 dla[3], dlb[3], de[3];
  const Vec3 va = env_tap_value(la.data, ta, dla), vb = env_tap_value(lb.data, tb, dlb);
  const Vec3 L = va * (1.0f - f) + vb * f;
  const EnvTap te = env_tap(s.irradiance, n);
  const Vec3 E = env_tap_value(s.irradiance.data, te, de);

  const float* gc = &g.x;
  const float* Lc = &L.x;
  const float* f0c = &f0.x;
  const float* alb = &albedo.x;
  const float* Ec = &E.x;
  const float* vac = &va.x;
  const float* vbc = &vb.x;
  float gA = 0.0f, gB = 0.0f, gm = 0.0f, gf = 0.0f;
  Vec3 gL, gE, grefl = make_vec3(0.0f, 0.0f, 0.0f), gn = make_vec3(0.0f, 0.0f, 0.0f);
  float* gLc = &gL.x;
  float* gEc = &gE.x;
  float* galb = &out.albedo.x;
  for (int c = 0; c < 3; ++c) {
    const float spec_w = f0c[c] * fg.a + fg.b;
    gLc[c] = gc[c] * spec_w;
    gA += gc[c] * Lc[c] * f0c[c];
    gB += gc[c] * Lc[c];
    const float gf0 = gc[c] * Lc[c] * fg.a;
    gEc[c] = gc[c] * (1.0f - metallic) * alb[c];
    galb[c] = gc[c] * (1.0f - metallic) * Ec[c] + gf0 * metallic;
    gm += gf0 * (alb[c] - DIELECTRIC_F0) - gc[c] * alb[c] * Ec[c];
    gf += gLc[c] * (vbc[c] - vac[c]);
    grefl += dla[c] * (gLc[c] * (1.0f - f)) + dlb[c] * (gLc[c] * f);
    gn += de[c] * gEc[c];
  }
  out.metallic = gm;
  out.roughness = (r_in ? gf * static_cast<float>(nl - 1) : 0.0f) + gA * fg.da_dr + gB * fg.db_dr;
  const float gmu = gA * fg.da_dmu + gB * fg.db_dmu;
  // refl = 2 mu n - wo with mu = n.wo: d/dn = 2 (grefl.n) wo + 2 mu grefl.
  out.normal = gn + wo * (gmu + 2.0f * dot(grefl, n)) + grefl * (2.0f * mu);
  env_tap_scatter(g_levels + s.level_off[k0], ta, gL * (1.0f - f), add);
  env_tap_scatter(g_levels + s.level_off[k0 + 1], tb, gL * f, add);
  env_tap_scatter(g_irradiance, te, gE, add);
  return out;
}

}  // namespace irgspp
