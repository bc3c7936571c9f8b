// Lat-long environment map lookup and importance sampling from EnvSampler's tables: twin of
// irgspp/envmap.py (dir_to_uv, uv_to_dir, EnvMap.lookup, EnvSampler.sample/pdf; the inversion
// formula is documented in EnvSampler's docstring). Tables are float32, row-major:
//   data [H][W][3], marginal_cdf [H+1], conditional_cdf [H][W+1].
#pragma once

#include <cmath>
#include <cstdint>

#include "irgspp/common.h"
#include "irgspp/constants.h"
#include "irgspp/numerics.h"
#include "irgspp/vec.h"

namespace irgspp {

// ENV_MIN_SIN_THETA comes from constants.h (shared with irgspp/constants.py).
// Largest float32 below 1 (envmap._ONE_MINUS_EPS).
constexpr float ENV_ONE_MINUS_EPS = 0.99999994039535522461f;
// 2 pi^2 rounded to float32, as torch multiplies the Python double constant into float32.
constexpr float ENV_TWO_PI_SQ = 19.739208802178716f;

struct EnvMapView {
  const float* data;  // [H][W][3]
  int H, W;
};

struct EnvSamplerView {
  const float* marginal;     // [H+1]
  const float* conditional;  // [H][W+1]
  int H, W;
  bool is_uniform;
};

IRGS_HD void env_dir_to_uv(Vec3 d, float* u_out, float* v_out) {
  const float r2 = d.x * d.x + d.y * d.y;
  const float r = safe_sqrt(r2);
  const bool pole = r2 <= 0.0f;
  const float phi = atan2f(pole ? 0.0f : d.y, pole ? 1.0f : d.x);
  float u = 0.5f - phi * INV_TWO_PI;
  if (u >= 1.0f) u = u - 1.0f;
  if (u < 0.0f) u = u + 1.0f;
  const bool zero = pole && d.z == 0.0f;
  const float theta = atan2f(zero ? 0.0f : r, zero ? 1.0f : d.z);
  *u_out = u;
  *v_out = theta * INV_PI;
}

IRGS_HD Vec3 env_uv_to_dir(float u, float v) {
  const float phi = (0.5f - u) * TWO_PI;
  const float theta = v * PI;
  const float st = sinf(theta);
  return make_vec3(st * cosf(phi), st * sinf(phi), cosf(theta));
}

// Bilinear lookup, u wrapped, v clamped (EnvMap.lookup).
IRGS_HD Vec3 env_lookup(const EnvMapView& env, Vec3 d) {
  const int h = env.H, w = env.W;
  float u, v;
  env_dir_to_uv(d, &u, &v);
  const float x = u * static_cast<float>(w) - 0.5f;
  const float y = clampf(v * static_cast<float>(h) - 0.5f, 0.0f, static_cast<float>(h) - 1.0f);
  const float x0 = floorf(x);
  const float y0 = fminf(floorf(y), static_cast<float>(h - 1));
  const float fx = x - x0, fy = y - y0;
  int64_t j0 = static_cast<int64_t>(x0) % w;
  if (j0 < 0) j0 += w;
  const int64_t j1 = (j0 + 1) % w;
  const int64_t i0 = static_cast<int64_t>(y0);
  const int64_t i1 = i0 + 1 < h ? i0 + 1 : h - 1;
  const float* p00 = env.data + 3 * (i0 * w + j0);
  const float* p01 = env.data + 3 * (i0 * w + j1);
  const float* p10 = env.data + 3 * (i1 * w + j0);
  const float* p11 = env.data + 3 * (i1 * w + j1);
  Vec3 out;
  float* o = &out.x;
  for (int c = 0; c < 3; ++c) {
    const float top = p00[c] * (1.0f - fx) + p01[c] * fx;
    const float bot = p10[c] * (1.0f - fx) + p11[c] * fx;
    o[c] = top * (1.0f - fy) + bot * fy;
  }
  return out;
}

// Largest k in [0, n-1] with cdf[k] <= xi (cdf has n+1 entries), fixed-depth bisection.
IRGS_HD int env_find_interval(const float* cdf, int n, float xi) {
  int steps = 1;
  while ((1 << steps) < (n > 2 ? n : 2)) ++steps;  // ceil(log2(max(n, 2)))
  int lo = 0, hi = n;
  for (int s = 0; s < steps; ++s) {
    const int mid = (lo + hi) >> 1;
    if (cdf[mid] <= xi) lo = mid;
    else hi = mid;
  }
  return lo;
}

IRGS_HD float env_cell_offset(float xi, float lo, float hi) {
  const float den = hi - lo;
  const float t = den > 0.0f ? (xi - lo) / den : 0.5f;
  return clampf(t, 0.0f, ENV_ONE_MINUS_EPS);
}

// Sampling density per solid angle of direction d (EnvSampler.pdf).
IRGS_HD float env_pdf(const EnvSamplerView& s, Vec3 d) {
  const float xy2 = d.x * d.x + d.y * d.y;
  const float norm = sqrtf(xy2 + d.z * d.z);
  if (s.is_uniform) return norm > 0.0f ? INV_FOUR_PI : 0.0f;
  const int h = s.H, w = s.W;
  float u, v;
  env_dir_to_uv(d, &u, &v);
  int64_t j = static_cast<int64_t>(floorf(u * static_cast<float>(w)));
  int64_t i = static_cast<int64_t>(floorf(v * static_cast<float>(h)));
  j = j < 0 ? 0 : (j > w - 1 ? w - 1 : j);
  i = i < 0 ? 0 : (i > h - 1 ? h - 1 : i);
  const int64_t base = i * (w + 1) + j;
  const float pdf_uv =
      (s.marginal[i + 1] - s.marginal[i]) * (s.conditional[base + 1] - s.conditional[base]) * static_cast<float>(h * w);
  const float sin_t = sqrtf(xy2) / (norm > 0.0f ? norm : 1.0f);
  if (!(sin_t > ENV_MIN_SIN_THETA)) return 0.0f;
  const float pdf = pdf_uv / (ENV_TWO_PI_SQ * sin_t);
  return pdf >= MIN_PDF ? pdf : 0.0f;
}

// Direction from two uniforms (EnvSampler.sample); *pdf = env_pdf(returned direction).
IRGS_HD Vec3 env_sample(const EnvSamplerView& s, float u0, float u1, float* pdf) {
  const float xi1 = clampf(u0, 0.0f, ENV_ONE_MINUS_EPS), xi2 = clampf(u1, 0.0f, ENV_ONE_MINUS_EPS);
  Vec3 d;
  if (s.is_uniform) {
    const float z = 1.0f - 2.0f * xi1;
    const float r = safe_sqrt(1.0f - z * z);
    const float phi = TWO_PI * xi2;
    d = make_vec3(r * cosf(phi), r * sinf(phi), z);
  } else {
    const int h = s.H, w = s.W;
    const int i = env_find_interval(s.marginal, h, xi1);
    const float dv = env_cell_offset(xi1, s.marginal[i], s.marginal[i + 1]);
    const float* row = s.conditional + static_cast<int64_t>(i) * (w + 1);
    const int j = env_find_interval(row, w, xi2);
    const float du = env_cell_offset(xi2, row[j], row[j + 1]);
    d = env_uv_to_dir((static_cast<float>(j) + du) / static_cast<float>(w),
                      (static_cast<float>(i) + dv) / static_cast<float>(h));
  }
  if (pdf) *pdf = env_pdf(s, d);
  return d;
}

// Light-sampler and radiance functors for the env-only case (the MIS header takes any type with
// these members, so mesh / Gaussian traced light plugs in the same way).
struct EnvLightSampler {
  EnvSamplerView view;
  IRGS_HD Vec3 sample(float u0, float u1, float* pdf) const { return env_sample(view, u0, u1, pdf); }
  IRGS_HD float pdf(Vec3 d) const { return env_pdf(view, d); }
};

struct EnvRadiance {
  EnvMapView env;
  // Incident radiance from world direction d; *visibility in [0, 1] (1: nothing occludes).
  IRGS_HD Vec3 operator()(Vec3 d, float* visibility) const {
    *visibility = 1.0f;
    return env_lookup(env, d);
  }
};

}  // namespace irgspp
