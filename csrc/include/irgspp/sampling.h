// Direction samplers with exact pdfs, local frame z = normal: twin of
// irgspp/shading/sampling.py (same formulas, same float32 operation order; see its docstring).
#pragma once

#include <cmath>

#include "irgspp/common.h"
#include "irgspp/constants.h"
#include "irgspp/numerics.h"
#include "irgspp/vec.h"

namespace irgspp {

struct Frame {
  Vec3 t, b, n;
};

// Duff et al. 2017 branchless ONB; sign = +1 for n.z >= 0 (incl. -0.0), as in torch.
IRGS_HD Frame frame_from_normal(Vec3 n) {
  const float sign = n.z >= 0.0f ? 1.0f : -1.0f;
  const float a = -1.0f / (sign + n.z);
  const float bb = n.x * n.y * a;
  Frame f;
  f.t = make_vec3(1.0f + sign * n.x * n.x * a, sign * bb, -sign * n.x);
  f.b = make_vec3(bb, sign + n.y * n.y * a, -n.y);
  f.n = n;
  return f;
}

IRGS_HD Vec3 to_local(const Frame& f, Vec3 v) { return make_vec3(dot(v, f.t), dot(v, f.b), dot(v, f.n)); }
IRGS_HD Vec3 to_world(const Frame& f, Vec3 v) {
  return make_vec3(f.t.x * v.x + f.b.x * v.y + f.n.x * v.z, f.t.y * v.x + f.b.y * v.y + f.n.y * v.z,
                   f.t.z * v.x + f.b.z * v.y + f.n.z * v.z);
}

IRGS_HD Vec3 reflect(Vec3 wo, Vec3 m) { return m * (2.0f * dot(wo, m)) - wo; }

// ---------------------------------------------------------------- cosine
IRGS_HD float pdf_cosine(Vec3 wi) { return wi.z >= MIN_COS ? wi.z * INV_PI : 0.0f; }

IRGS_HD Vec3 sample_cosine(float u0, float u1, float* pdf) {
  const float r = sqrtf(u0);
  const float phi = TWO_PI * u1;
  const float z = safe_sqrt(1.0f - u0);
  const Vec3 wi = make_vec3(r * cosf(phi), r * sinf(phi), z);
  if (pdf) *pdf = pdf_cosine(wi);
  return wi;
}

// ---------------------------------------------------------------- GGX
// alpha^2 / (pi (alpha^2 cos^2 + sin^2)^2), sin^2 = x^2 + y^2 (no cancellation at tiny alpha).
IRGS_HD float ggx_d(Vec3 m, float alpha) {
  const float a2 = alpha * alpha;
  const float s2 = m.x * m.x + m.y * m.y;
  const float den = a2 * (m.z * m.z) + s2;
  if (!(m.z > 0.0f && den > 0.0f)) return 0.0f;
  return a2 * INV_PI / (den * den);
}

// sqrt(cos^2 + alpha^2 sin^2) = |cos|(1 + 2 Lambda).
IRGS_HD float smith_lambda_term(Vec3 w, float alpha) {
  const float a2 = alpha * alpha;
  const float s2 = w.x * w.x + w.y * w.y;
  return safe_sqrt(w.z * w.z + a2 * s2);
}

// Heitz 2018 visible-normal sampling (isotropic alpha); wo local with wo.z > 0.
IRGS_HD Vec3 sample_ggx_vndf_normal(Vec3 wo, float alpha, float u0, float u1) {
  const float ax = alpha * wo.x, ay = alpha * wo.y;
  float vz = wo.z;
  const float vn2 = ax * ax + ay * ay + vz * vz;
  const float vinv = 1.0f / sqrtf(vn2 > 0.0f ? vn2 : 1.0f);
  const float vx = ax * vinv, vy = ay * vinv;
  vz = vz * vinv;
  const float lensq = vx * vx + vy * vy;
  const bool has = lensq > 0.0f;
  const float linv = 1.0f / sqrtf(has ? lensq : 1.0f);
  const float t1x = has ? -vy * linv : 1.0f;
  const float t1y = has ? vx * linv : 0.0f;
  const float t2x = -vz * t1y;
  const float t2y = vz * t1x;
  const float t2z = vx * t1y - vy * t1x;
  const float r = sqrtf(u0);
  const float phi = TWO_PI * u1;
  const float p1 = r * cosf(phi);
  float p2 = r * sinf(phi);
  const float s = 0.5f * (1.0f + vz);
  p2 = (1.0f - s) * safe_sqrt(1.0f - p1 * p1) + s * p2;
  const float pz = safe_sqrt(1.0f - p1 * p1 - p2 * p2);
  const float nx = p1 * t1x + p2 * t2x + pz * vx;
  const float ny = p1 * t1y + p2 * t2y + pz * vy;
  const float nz = p2 * t2z + pz * vz;
  const float mx = alpha * nx, my = alpha * ny, mz = fmaxf(nz, 0.0f);
  const float mn2 = mx * mx + my * my + mz * mz;
  if (!(mn2 > 0.0f)) return make_vec3(0.0f, 0.0f, 1.0f);
  const float minv = 1.0f / sqrtf(mn2);
  return make_vec3(mx * minv, my * minv, mz * minv);
}

// D_v(h)/(4 wo.h) = D(h) / (2 (wo.z + Lambda'(wo))), h = normalize(wo + wi); 0 if invalid.
IRGS_HD float pdf_ggx_vndf(Vec3 wo, Vec3 wi, float alpha) {
  const float hx = wo.x + wi.x, hy = wo.y + wi.y, hz = wo.z + wi.z;
  const float hn2 = hx * hx + hy * hy + hz * hz;
  if (!(hn2 > 0.0f) || !(wo.z >= MIN_COS) || !(wi.z >= MIN_COS)) return 0.0f;
  const float hinv = 1.0f / sqrtf(hn2);
  const Vec3 h = make_vec3(hx * hinv, hy * hinv, hz * hinv);
  if (!(dot(wo, h) > 0.0f)) return 0.0f;
  const float d = ggx_d(h, alpha);
  const float lam = smith_lambda_term(wo, alpha);
  const float pdf = d / (2.0f * (wo.z + lam));
  return pdf >= MIN_PDF ? pdf : 0.0f;
}

IRGS_HD Vec3 sample_ggx_vndf(Vec3 wo, float alpha, float u0, float u1, float* pdf) {
  // Below the horizon: mirror about +z (invalid, pdf 0), as in torch.
  const Vec3 m = wo.z >= MIN_COS ? sample_ggx_vndf_normal(wo, alpha, u0, u1) : make_vec3(0.0f, 0.0f, 1.0f);
  const Vec3 wi = reflect(wo, m);
  if (pdf) *pdf = pdf_ggx_vndf(wo, wi, alpha);
  return wi;
}

// ---------------------------------------------------------------- uniform / stratified
IRGS_HD float pdf_uniform_hemisphere(Vec3 wi) { return wi.z >= MIN_COS ? INV_TWO_PI : 0.0f; }

IRGS_HD Vec3 sample_uniform_hemisphere(float u0, float u1, float* pdf) {
  const float z = u0;
  const float r = safe_sqrt(1.0f - z * z);
  const float phi = TWO_PI * u1;
  const Vec3 wi = make_vec3(r * cosf(phi), r * sinf(phi), z);
  if (pdf) *pdf = pdf_uniform_hemisphere(wi);
  return wi;
}

// Sample s of n in an (n_theta x n_phi) grid over (cos theta, phi); see strata_grid in Python.
IRGS_HD Vec3 sample_stratified_hemisphere(int s, int n_theta, int n_phi, float u0, float u1, float* pdf) {
  const float it = static_cast<float>(s / n_phi), ip = static_cast<float>(s % n_phi);
  return sample_uniform_hemisphere((it + u0) / static_cast<float>(n_theta), (ip + u1) / static_cast<float>(n_phi),
                                   pdf);
}

}  // namespace irgspp
