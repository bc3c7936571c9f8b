// Balance-heuristic MIS over cosine / GGX-VNDF / light samples, one shading point at a time:
// twin of irgspp/shading/mis.py (same RNG stream, formulas and operation order).
//
// Reuse (relighting renderer): build a ShadingPoint per pixel, then for each sample s call
// mis_draw (direction + pdfs + balance weight, no light query), query the incident light in
// sample.dir however the renderer does it (env lookup, BVH ray, ...), and accumulate
// mis_contribution_from(sp, sample, radiance, visibility). mis_contribution / mis_estimate_pixel
// wrap these with a radiance functor: `Vec3 operator()(Vec3 dir_world, float* visibility) const`.
// A LightSampler is any type with `Vec3 sample(float u0, float u1, float* pdf) const` and
// `float pdf(Vec3 dir_world) const` (EnvLightSampler, NoLightSampler).
#pragma once

#include <cstdint>

#include "irgspp/bsdf.h"
#include "irgspp/common.h"
#include "irgspp/constants.h"
#include "irgspp/numerics.h"
#include "irgspp/rng.h"
#include "irgspp/sampling.h"
#include "irgspp/vec.h"

namespace irgspp {

// Samples [0, n_cos) are cosine, [n_cos, n_cos + n_ggx) GGX, then n_light light samples.
struct MisCounts {
  int n_cos, n_ggx, n_light;
  IRGS_HD int total() const { return n_cos + n_ggx + n_light; }
};

struct ShadingPoint {
  Frame frame;        // (t, b, n) with n the normalised shading normal
  Vec3 wo;            // local direction toward the viewer
  Material mat;
  uint32_t pixel_key; // rng_pixel_key(seed, pixel)
};

struct MisSample {
  Vec3 dir;     // world unit direction
  Vec3 local;   // same in the shading frame
  float pdf_cos, pdf_ggx, pdf_light;  // every strategy's pdf at this direction
  float weight; // 1 / sum_k n_k p_k, or 0 for an invalid sample
};

struct NoLightSampler {
  IRGS_HD Vec3 sample(float, float, float* pdf) const {
    *pdf = 0.0f;
    return make_vec3(0.0f, 0.0f, 1.0f);
  }
  IRGS_HD float pdf(Vec3) const { return 0.0f; }
};

// normal, wo_world need not be unit (re-normalised like the torch path).
IRGS_HD ShadingPoint make_shading_point(Vec3 normal, Vec3 wo_world, Vec3 albedo, float roughness, float metallic,
                                        uint32_t seed, uint64_t pixel) {
  ShadingPoint sp;
  const Vec3 n = safe_normalize(normal);
  const Vec3 v = safe_normalize(wo_world);
  sp.frame = frame_from_normal(n);
  sp.wo = to_local(sp.frame, v);
  sp.mat = make_material(albedo, roughness, metallic);
  sp.pixel_key = rng_pixel_key(seed, pixel);
  return sp;
}

template <class LightSampler>
IRGS_HD MisSample mis_draw(const ShadingPoint& sp, const MisCounts& c, const LightSampler& light, int s) {
  const uint32_t key = rng_sample_key(sp.pixel_key, static_cast<uint32_t>(s));
  const float u0 = rng_uniform_from_key(key, 0u), u1 = rng_uniform_from_key(key, 1u);
  MisSample r;
  int strategy;
  if (s < c.n_cos) {
    strategy = 0;
    r.local = sample_cosine(u0, u1, nullptr);
    r.dir = to_world(sp.frame, r.local);
  } else if (s < c.n_cos + c.n_ggx) {
    strategy = 1;
    r.local = sample_ggx_vndf(sp.wo, sp.mat.alpha, u0, u1, nullptr);
    r.dir = to_world(sp.frame, r.local);
  } else {
    strategy = 2;
    float unused;
    r.dir = light.sample(u0, u1, &unused);
    r.local = to_local(sp.frame, r.dir);
  }
  r.pdf_cos = pdf_cosine(r.local);
  r.pdf_ggx = pdf_ggx_vndf(sp.wo, r.local, sp.mat.alpha);
  r.pdf_light = c.n_light > 0 ? light.pdf(r.dir) : 0.0f;
  const float own = strategy == 0 ? r.pdf_cos : (strategy == 1 ? r.pdf_ggx : r.pdf_light);
  const float denom = (static_cast<float>(c.n_cos) * r.pdf_cos + static_cast<float>(c.n_ggx) * r.pdf_ggx) +
                      static_cast<float>(c.n_light) * r.pdf_light;
  r.weight = (own > 0.0f && denom >= MIN_PDF) ? 1.0f / denom : 0.0f;
  return r;
}

// The direction factors of f cos for a fixed (wo, wi) pair in the shading frame and GGX alpha:
// twin of irgspp/shading/bsdf.py's fixed_dirs (same operations and guards). zd: cos theta_i where
// both cosines >= MIN_COS, else 0; scal: D vis cos theta_i (0 where invalid); w: Schlick weight
// (1 - wi.h)^5; dscal: d scal / d alpha.
struct FixedDirFactors {
  float zd, scal, w, dscal;
};

IRGS_HD FixedDirFactors fixed_dir_factors(Vec3 wo, Vec3 wi, float alpha) {
  const float zo = wo.z, zi = wi.z;
  const bool valid = zo >= MIN_COS && zi >= MIN_COS;
  const Vec3 hv = wo + wi;
  const float hn2 = dot(hv, hv);
  const bool ok = valid && hn2 > 0.0f;
  const float hinv = 1.0f / sqrtf(ok ? hn2 : 1.0f);
  const Vec3 h = ok ? hv * hinv : make_vec3(0.0f, 0.0f, 1.0f);
  const float a2 = alpha * alpha;
  const float mz = h.z, mz2 = h.z * h.z, s2h = h.x * h.x + h.y * h.y;
  float den_d = a2 * mz2 + s2h;
  const bool okd = mz > 0.0f && den_d > 0.0f;
  den_d = okd ? den_d : 1.0f;
  const float d = okd ? a2 * INV_PI / (den_d * den_d) : 0.0f;
  const float s2o = wo.x * wo.x + wo.y * wo.y, s2i = wi.x * wi.x + wi.y * wi.y;
  const float qo = wo.z * wo.z + a2 * s2o, qi = wi.z * wi.z + a2 * s2i;
  const float lo = qo > 0.0f ? sqrtf(qo) : 0.0f, li = qi > 0.0f ? sqrtf(qi) : 0.0f;
  const float den = zi * lo + zo * li;
  const bool okv = ok && den > 0.0f;
  const float vis = 0.5f / (okv ? den : 1.0f);
  FixedDirFactors f;
  f.scal = okv ? d * vis * zi : 0.0f;
  const float dd = okd ? (s2h - a2 * mz2) * INV_PI / (den_d * den_d * den_d) : 0.0f;
  const float dlo = qo > 0.0f ? s2o / (2.0f * lo) : 0.0f;
  const float dli = qi > 0.0f ? s2i / (2.0f * li) : 0.0f;
  const float dvis = vis * (zi * dlo + zo * dli) / (okv ? den : 1.0f);
  f.dscal = okv ? (dd * vis - d * dvis) * zi * (2.0f * alpha) : 0.0f;
  f.zd = valid ? zi : 0.0f;
  const float c = 1.0f - clampf(dot(wi, h), 0.0f, 1.0f);
  const float c2 = c * c;
  f.w = c2 * c2 * c;
  return f;
}

IRGS_HD Vec3 mis_fcos(const ShadingPoint& sp, const MisSample& smp) { return eval_bsdf(sp.mat, sp.wo, smp.local); }

// f cos * L * V * weight for a drawn sample whose incident light the caller already queried.
IRGS_HD Vec3 mis_contribution_from(const ShadingPoint& sp, const MisSample& smp, Vec3 radiance, float visibility) {
  if (!(smp.weight > 0.0f)) return make_vec3(0.0f, 0.0f, 0.0f);
  return mis_fcos(sp, smp) * (radiance * (visibility * smp.weight));
}

template <class LightSampler, class Radiance>
IRGS_HD Vec3 mis_contribution(const ShadingPoint& sp, const MisCounts& c, const LightSampler& light,
                              const Radiance& radiance, int s) {
  const MisSample smp = mis_draw(sp, c, light, s);
  if (!(smp.weight > 0.0f)) return make_vec3(0.0f, 0.0f, 0.0f);
  float vis;
  const Vec3 L = radiance(smp.dir, &vis);
  return mis_contribution_from(sp, smp, L, vis);
}

template <class LightSampler, class Radiance>
IRGS_HD Vec3 mis_estimate_pixel(const ShadingPoint& sp, const MisCounts& c, const LightSampler& light,
                                const Radiance& radiance) {
  Vec3 acc = make_vec3(0.0f, 0.0f, 0.0f);
  if (!(sp.wo.z >= MIN_COS)) return acc;  // every f cos is 0: skip the light queries
  const int n = c.total();
  for (int s = 0; s < n; ++s) acc += mis_contribution(sp, c, light, radiance, s);
  return acc;
}

// IRGS-style baseline: stratified uniform hemisphere, sample s of n in an (n_theta x n_phi)
// grid; w = float(2 pi / n) computed by the caller in double (as torch does).
template <class Radiance>
IRGS_HD Vec3 stratified_contribution(const ShadingPoint& sp, int s, int n_theta, int n_phi, float w,
                                     const Radiance& radiance) {
  const uint32_t key = rng_sample_key(sp.pixel_key, static_cast<uint32_t>(s));
  const float u0 = rng_uniform_from_key(key, 0u), u1 = rng_uniform_from_key(key, 1u);
  float pdf;
  const Vec3 local = sample_stratified_hemisphere(s, n_theta, n_phi, u0, u1, &pdf);
  if (!(pdf > 0.0f)) return make_vec3(0.0f, 0.0f, 0.0f);
  const Vec3 dir = to_world(sp.frame, local);
  float vis;
  const Vec3 L = radiance(dir, &vis);
  return eval_bsdf(sp.mat, sp.wo, local) * (L * (vis * w));
}

}  // namespace irgspp
