// Lambert + GGX metallic BRDF in a local frame (z = normal): twin of irgspp/shading/bsdf.py.
// eval returns f * |cos theta_i|; zero unless wo.z, wi.z >= MIN_COS.
#pragma once

#include "irgspp/common.h"
#include "irgspp/constants.h"
#include "irgspp/sampling.h"
#include "irgspp/vec.h"

namespace irgspp {

struct Material {
  Vec3 albedo;
  float alpha;     // ggx_alpha(roughness), already clamped
  float metallic;
  Vec3 f0;         // base_reflectance(albedo, metallic)
};

IRGS_HD float ggx_alpha(float roughness) { return fmaxf(roughness * roughness, MIN_GGX_ALPHA); }

IRGS_HD Vec3 base_reflectance(Vec3 albedo, float metallic) {
  const float d = DIELECTRIC_F0 * (1.0f - metallic);
  return make_vec3(d + albedo.x * metallic, d + albedo.y * metallic, d + albedo.z * metallic);
}

IRGS_HD Material make_material(Vec3 albedo, float roughness, float metallic) {
  Material m;
  m.albedo = albedo;
  m.alpha = ggx_alpha(roughness);
  m.metallic = metallic;
  m.f0 = base_reflectance(albedo, metallic);
  return m;
}

IRGS_HD float schlick_weight(float cos) {
  const float c = 1.0f - fminf(fmaxf(cos, 0.0f), 1.0f);
  const float c2 = c * c;
  return c2 * c2 * c;
}

IRGS_HD Vec3 fresnel_schlick(Vec3 f0, float cos) {
  const float w = schlick_weight(cos);
  return make_vec3(f0.x + (1.0f - f0.x) * w, f0.y + (1.0f - f0.y) * w, f0.z + (1.0f - f0.z) * w);
}

IRGS_HD Vec3 eval_diffuse(const Material& m, Vec3 wo, Vec3 wi) {
  if (!(wo.z >= MIN_COS && wi.z >= MIN_COS)) return make_vec3(0.0f, 0.0f, 0.0f);
  const float k = 1.0f - m.metallic;
  return make_vec3(k * m.albedo.x * INV_PI * wi.z, k * m.albedo.y * INV_PI * wi.z, k * m.albedo.z * INV_PI * wi.z);
}

// D F G2 / (4 cos_o) with the height-correlated visibility 0.5 / (zi L'(wo) + zo L'(wi)).
IRGS_HD Vec3 eval_specular(const Material& m, Vec3 wo, Vec3 wi) {
  const float hx = wo.x + wi.x, hy = wo.y + wi.y, hz = wo.z + wi.z;
  const float hn2 = hx * hx + hy * hy + hz * hz;
  if (!(wo.z >= MIN_COS && wi.z >= MIN_COS && hn2 > 0.0f)) return make_vec3(0.0f, 0.0f, 0.0f);
  const float hinv = 1.0f / sqrtf(hn2);
  const Vec3 h = make_vec3(hx * hinv, hy * hinv, hz * hinv);
  const float d = ggx_d(h, m.alpha);
  const float den = wi.z * smith_lambda_term(wo, m.alpha) + wo.z * smith_lambda_term(wi, m.alpha);
  if (!(den > 0.0f)) return make_vec3(0.0f, 0.0f, 0.0f);
  const float vis = 0.5f / den;
  const Vec3 f = fresnel_schlick(m.f0, dot(wi, h));
  const float scal = d * vis * wi.z;
  return f * scal;
}

IRGS_HD Vec3 eval_bsdf(const Material& m, Vec3 wo, Vec3 wi) { return eval_diffuse(m, wo, wi) + eval_specular(m, wo, wi); }

}  // namespace irgspp
