// Native env-only shading ops: the MIS estimator (and its stratified baseline) over a G-buffer,
// and a per-sample debug dump. Launchers take raw pointers (no torch); CPU and CUDA run the same
// header functions (irgspp/mis.h, env_sampling.h).
#pragma once

#include <cstdint>

#include "irgspp/env_sampling.h"
#include "irgspp/mis.h"

namespace irgspp {

struct ShadeEnvArgs {
  const float* normal;     // [P,3] world
  const float* wo;         // [P,3] world, toward the viewer
  const float* albedo;     // [P,3]
  const float* roughness;  // [P]
  const float* metallic;   // [P]
  int64_t P;
  EnvMapView env;
  EnvSamplerView sampler;  // tables only read when counts.n_light > 0
  MisCounts counts;
  uint32_t seed;
  int64_t pixel_offset;    // RNG pixel id of row p is pixel_offset + p ...
  const int64_t* pixel_ids = nullptr;  // ... or pixel_ids[p] where given
  const bool* uniform_flag = nullptr;  // where given, sampler.is_uniform is read from here (device)
};

// Stratified baseline parameters: n samples in an n_theta x n_phi grid, w = 2 pi / n.
struct StratifiedParams {
  int n, n_theta, n_phi;
  float w;
};

// Per-sample outputs [P,S,*] of mis_sample_debug (S = counts.total()).
struct MisDebugOut {
  float* dir;       // [P,S,3]
  float* pdf;       // [P,S,3] cosine, GGX, light
  float* fcos;      // [P,S,3]
  float* radiance;  // [P,S,3]
  float* weight;    // [P,S]
  float* contrib;   // [P,S,3]
};

// Outputs of mis_directions: the samples' directions, local directions, pdfs and balance weights
// (mis_draw: no light query, no BSDF), and each pixel's local view direction.
struct MisDirsOut {
  float* dir;       // [P,S,3] world
  float* local;     // [P,S,3] in the shading frame
  float* pdf;       // [P,S,3] cosine, GGX, light
  float* weight;    // [P,S]
  float* wo_local;  // [P,3]
  float* factors;   // [P,S,4] fixed_dir_factors: zd, scal, w, dscal
};

void shade_env_mis_cpu(const ShadeEnvArgs& a, float* out);
void mis_directions_cpu(const ShadeEnvArgs& a, const MisDirsOut& o);
void shade_env_stratified_cpu(const ShadeEnvArgs& a, const StratifiedParams& sp, float* out);
void mis_sample_debug_cpu(const ShadeEnvArgs& a, const MisDebugOut& o);

#ifdef IRGSPP_WITH_CUDA
// `stream` is a cudaStream_t passed as void* so this header needs no CUDA include.
void shade_env_mis_cuda(const ShadeEnvArgs& a, float* out, void* stream);
void shade_env_stratified_cuda(const ShadeEnvArgs& a, const StratifiedParams& sp, float* out, void* stream);
void mis_sample_debug_cuda(const ShadeEnvArgs& a, const MisDebugOut& o, void* stream);
void mis_directions_cuda(const ShadeEnvArgs& a, const MisDirsOut& o, void* stream);
#endif

// Shared per-pixel bodies (host and device).
IRGS_HD ShadingPoint shade_point_at(const ShadeEnvArgs& a, int64_t p) {
  const Vec3 n = make_vec3(a.normal[3 * p], a.normal[3 * p + 1], a.normal[3 * p + 2]);
  const Vec3 v = make_vec3(a.wo[3 * p], a.wo[3 * p + 1], a.wo[3 * p + 2]);
  const Vec3 alb = make_vec3(a.albedo[3 * p], a.albedo[3 * p + 1], a.albedo[3 * p + 2]);
  const int64_t id = a.pixel_ids != nullptr ? a.pixel_ids[p] : a.pixel_offset + p;
  return make_shading_point(n, v, alb, a.roughness[p], a.metallic[p], a.seed, static_cast<uint64_t>(id));
}

IRGS_HD void shade_env_mis_pixel(const ShadeEnvArgs& a, int64_t p, float* out) {
  const ShadingPoint sp = shade_point_at(a, p);
  const EnvRadiance rad{a.env};
  Vec3 r;
  if (a.counts.n_light > 0) {
    r = mis_estimate_pixel(sp, a.counts, EnvLightSampler{a.sampler}, rad);
  } else {
    r = mis_estimate_pixel(sp, a.counts, NoLightSampler{}, rad);
  }
  out[3 * p] = r.x;
  out[3 * p + 1] = r.y;
  out[3 * p + 2] = r.z;
}

IRGS_HD void shade_env_stratified_pixel(const ShadeEnvArgs& a, const StratifiedParams& st, int64_t p, float* out) {
  const ShadingPoint sp = shade_point_at(a, p);
  const EnvRadiance rad{a.env};
  Vec3 acc = make_vec3(0.0f, 0.0f, 0.0f);
  if (sp.wo.z >= MIN_COS) {
    for (int s = 0; s < st.n; ++s) acc += stratified_contribution(sp, s, st.n_theta, st.n_phi, st.w, rad);
  }
  out[3 * p] = acc.x;
  out[3 * p + 1] = acc.y;
  out[3 * p + 2] = acc.z;
}

template <class LightSampler>
IRGS_HD void mis_debug_sample(const ShadeEnvArgs& a, const LightSampler& ls, const ShadingPoint& sp, int64_t p, int s,
                              const MisDebugOut& o) {
  const int S = a.counts.total();
  const int64_t k = p * S + s;
  const MisSample smp = mis_draw(sp, a.counts, ls, s);
  float vis;
  const Vec3 L = EnvRadiance{a.env}(smp.dir, &vis);
  const Vec3 f = mis_fcos(sp, smp);
  const Vec3 c = mis_contribution_from(sp, smp, L, vis);
  const float d3[3] = {smp.dir.x, smp.dir.y, smp.dir.z};
  const float p3[3] = {smp.pdf_cos, smp.pdf_ggx, smp.pdf_light};
  const float f3[3] = {f.x, f.y, f.z};
  const float l3[3] = {L.x, L.y, L.z};
  const float c3[3] = {c.x, c.y, c.z};
  for (int i = 0; i < 3; ++i) {
    o.dir[3 * k + i] = d3[i];
    o.pdf[3 * k + i] = p3[i];
    o.fcos[3 * k + i] = f3[i];
    o.radiance[3 * k + i] = l3[i];
    o.contrib[3 * k + i] = c3[i];
  }
  o.weight[k] = smp.weight;
}

IRGS_HD void mis_debug_pixel(const ShadeEnvArgs& a, int64_t p, const MisDebugOut& o) {
  const ShadingPoint sp = shade_point_at(a, p);
  const int S = a.counts.total();
  for (int s = 0; s < S; ++s) {
    if (a.counts.n_light > 0) mis_debug_sample(a, EnvLightSampler{a.sampler}, sp, p, s, o);
    else mis_debug_sample(a, NoLightSampler{}, sp, p, s, o);
  }
}

template <class LightSampler>
IRGS_HD void mis_directions_with(const ShadeEnvArgs& a, const LightSampler& ls, int64_t p, const MisDirsOut& o) {
  const ShadingPoint sp = shade_point_at(a, p);
  const int S = a.counts.total();
  for (int s = 0; s < S; ++s) {
    const int64_t k = p * S + s;
    const MisSample smp = mis_draw(sp, a.counts, ls, s);
    const float d3[3] = {smp.dir.x, smp.dir.y, smp.dir.z};
    const float l3[3] = {smp.local.x, smp.local.y, smp.local.z};
    const float p3[3] = {smp.pdf_cos, smp.pdf_ggx, smp.pdf_light};
    for (int i = 0; i < 3; ++i) {
      o.dir[3 * k + i] = d3[i];
      o.local[3 * k + i] = l3[i];
      o.pdf[3 * k + i] = p3[i];
    }
    o.weight[k] = smp.weight;
    const FixedDirFactors f = fixed_dir_factors(sp.wo, smp.local, sp.mat.alpha);
    o.factors[4 * k] = f.zd;
    o.factors[4 * k + 1] = f.scal;
    o.factors[4 * k + 2] = f.w;
    o.factors[4 * k + 3] = f.dscal;
  }
  o.wo_local[3 * p] = sp.wo.x;
  o.wo_local[3 * p + 1] = sp.wo.y;
  o.wo_local[3 * p + 2] = sp.wo.z;
}

IRGS_HD void mis_directions_pixel(const ShadeEnvArgs& a, int64_t p, const MisDirsOut& o) {
  EnvSamplerView sv = a.sampler;
  if (a.uniform_flag != nullptr) sv.is_uniform = *a.uniform_flag;
  if (a.counts.n_light > 0) mis_directions_with(a, EnvLightSampler{sv}, p, o);
  else mis_directions_with(a, NoLightSampler{}, p, o);
}

}  // namespace irgspp
