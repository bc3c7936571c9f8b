// Lat-long environment map lookup and importance sampling from EnvSampler's tables: twin of
// irgspp/envmap.py (dir_to_uv, uv_to_dir, EnvMap.lookup, EnvSampler.sample/pdf; the inversion
// formula is documented in EnvSampler's docstring). Tables are float32, row-major:
//   data [H][W][3], marginal_cdf [H+2] (cell rows), conditional_cdf [H+1][W+1] (cell columns),
//   cells [(H+1)*W][5] (EnvSampler.cell_table: per cell its four corner weights, luminance x
//   sin theta of the node, and its probability), so that a pdf or a sample reads one cell's 20
//   bytes instead of twelve texel values and four sines.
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
  const float* marginal;     // [H+2] over cell rows
  const float* conditional;  // [H+1][W+1] over cell columns
  const float* cells;        // [(H+1)*W][5]: g00, g01, g10, g11, p_cell of cell (r, c) at r*W + c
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
  const int64_t j0 = wrap_column(x0, w);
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

struct EnvCell {
  float g00, g01, g10, g11;  // node rows r, r+1 x columns c, c+1 mod W
  float p;                   // the cell's probability (marginal x conditional mass)
};

// Cell (r, c), r in [0, H], c in [0, W): EnvSampler's table (the corner weights are its
// node_weight, luminance x sin theta of the node row, 0 on the pole rows).
IRGS_HD EnvCell env_cell(const EnvSamplerView& s, int r, int64_t c) {
  const float* q = s.cells + 5 * (static_cast<int64_t>(r) * s.W + c);
  return EnvCell{q[0], q[1], q[2], q[3], q[4]};
}

// v extent of cell row r in texel units: 1/2 for the two pole half-rows, else 1.
IRGS_HD float env_cell_span(int r, int h) { return (r == 0 || r == h) ? 0.5f : 1.0f; }

// Inverse CDF of the density proportional to (1-x) a + x b on [0, 1] (a, b >= 0) at xi in [0, 1).
IRGS_HD float env_sample_linear(float xi, float a, float b) {
  const float m = fmaxf(a, b);
  if (!(m > 0.0f)) return clampf(xi, 0.0f, 1.0f);
  a = a / m;
  b = b / m;
  const float num = xi * (a + b);
  const float den = a + sqrtf((1.0f - xi) * a * a + xi * b * b);
  const float t = den > 0.0f ? num / den : 0.0f;
  return clampf(t, 0.0f, 1.0f);
}

// Sampling density per solid angle of direction d (EnvSampler.pdf).
IRGS_HD float env_pdf(const EnvSamplerView& s, Vec3 d) {
  const float xy2 = d.x * d.x + d.y * d.y;
  const float norm = sqrtf(xy2 + d.z * d.z);
  if (s.is_uniform) return norm > 0.0f ? INV_FOUR_PI : 0.0f;
  const int h = s.H, w = s.W;
  float u, v;
  env_dir_to_uv(d, &u, &v);
  const float xs = u * static_cast<float>(w) - 0.5f;
  const float xf = floorf(xs);
  const float fw = clampf(xs - xf, 0.0f, 1.0f);
  const int64_t c = wrap_column(xf, w);
  const float ys = v * static_cast<float>(h) - 0.5f;
  const float yf = floorf(ys);
  int r;
  float t;
  if (!(ys >= 0.0f)) {  // also a NaN row: no float-to-int cast of NaN below
    r = 0;
    t = v * static_cast<float>(2 * h);
  } else {
    r = static_cast<int>(yf) + 1;
    if (r > h) r = h;
    t = r == h ? (ys - static_cast<float>(h - 1)) * 2.0f : ys - yf;
  }
  t = clampf(t, 0.0f, 1.0f);
  const EnvCell g = env_cell(s, r, c);
  const float val = (g.g00 * (1.0f - fw) + g.g01 * fw) * (1.0f - t) + (g.g10 * (1.0f - fw) + g.g11 * fw) * t;
  const float mean = ((g.g00 + g.g01) + (g.g10 + g.g11)) * 0.25f;
  const float q = mean > 0.0f ? val / mean : 1.0f;
  const float pdf_uv = g.p * q * static_cast<float>(static_cast<int64_t>(h) * w) / env_cell_span(r, h);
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
    const int r = env_find_interval(s.marginal, h + 1, xi1);
    const float e1 = env_cell_offset(xi1, s.marginal[r], s.marginal[r + 1]);
    const float* row = s.conditional + static_cast<int64_t>(r) * (w + 1);
    const int c = env_find_interval(row, w, xi2);
    const float e2 = env_cell_offset(xi2, row[c], row[c + 1]);
    const EnvCell g = env_cell(s, r, c);
    const float t = env_sample_linear(e1, g.g00 + g.g01, g.g10 + g.g11);
    const float fw = env_sample_linear(e2, g.g00 * (1.0f - t) + g.g10 * t, g.g01 * (1.0f - t) + g.g11 * t);
    const float lo = r == 0 ? 0.0f : (r == h ? static_cast<float>(h) - 0.5f : static_cast<float>(r) - 0.5f);
    d = env_uv_to_dir((static_cast<float>(c) + 0.5f + fw) / static_cast<float>(w),
                      (lo + t * env_cell_span(r, h)) / static_cast<float>(h));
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
