// Fused relighting kernel: per pixel, MIS (or stratified) samples at the G-buffer point, ONE
// closest-hit query against the mesh BVH per sample, split-sum shading of the hit (no recursion),
// direct and indirect accumulated separately. Launchers take raw pointers (no torch); the CPU
// (OpenMP) and CUDA (one thread per pixel) loops call the same relight_pixel below (the two-pass
// schedule splits it at the query: relight_trace_pixel stores each sample's hit, then
// relight_pixel<View, RelightStored> shades from the store).
//
// Per sample s (recipe of irgspp/mis.h): smp = mis_draw(sp, counts, env sampler, s); a ray from
// x + ray_offset * n along smp.dir (n the normalised G-buffer normal); a miss sees the env map
// (visibility 1) -> direct; a hit interpolates the vertex attributes [albedo(3), roughness,
// metallic, normal(3)] with the barycentrics, orients the normal toward the ray's origin and
// shades with splitsum_shade under the same map -> indirect. Contributions come from
// mis_contribution_from; the diffuse-lobe part (eval_diffuse) is accumulated too (all samples, and
// misses only), for the denoiser and for comparisons with a Lambertian reference renderer. Two
// sample-free split-sum terms of the G-buffer point itself are written for the denoiser's
// demodulation: the specular directional albedo F0 A + B and the prefiltered env radiance
// Lpref(reflect(wo, n), r) (their product is the unoccluded split-sum specular prediction).
#pragma once

#include <cstdint>

#include "irgspp/bsdf.h"
#include "irgspp/bvh.h"
#include "irgspp/bvh4.h"
#include "irgspp/bvh8q.h"
#include "irgspp/env_sampling.h"
#include "irgspp/mis.h"
#include "irgspp/splitsum.h"

namespace irgspp {

// Vertex attribute layout of the mesh: albedo rgb, roughness, metallic, normal xyz.
constexpr int RELIGHT_VERTEX_ATTRS = 8;

constexpr int RELIGHT_SCHEDULE_FUSED = 0;
constexpr int RELIGHT_SCHEDULE_TWO_PASS = 1;

// A stored closest hit: face (-1: miss) and barycentrics (MeshHit's fields).
struct RelightHit {
  int32_t face;
  float b1, b2;
};
static_assert(sizeof(RelightHit) == 12, "RelightHit is stored as three int32 words per sample");

struct RelightArgs {
  // G-buffer, P = H * W pixels, row-major.
  const float* position;   // [P,3] world
  const float* normal;     // [P,3] world (normalised inside)
  const float* wo;         // [P,3] world, toward the viewer
  const float* albedo;     // [P,3]
  const float* roughness;  // [P]
  const float* metallic;   // [P]
  const uint8_t* mask;     // [P] 1 = shade, 0 = skip (outputs 0)
  int64_t H, W;
  // Mesh: BVH + faces [F,3] int32 + vertex attributes [V,8]; num_prims = 0 means no mesh. The
  // binary tree (bvh), its four-wide collapse (bvh4, bvh_width 4) or its compressed eight-wide
  // collapse (bvh8q, bvh_width 8): the launchers pick the traversal at compile time
  // (relight_pixel<View>), never per ray.
  MeshBvhView bvh;
  MeshBvh4View bvh4;
  MeshBvh8qView bvh8q;
  int bvh_width;
  const int32_t* faces;
  const float* vattr;
  // Light.
  EnvMapView env;
  EnvSamplerView sampler;  // read only when counts.n_light > 0
  SplitSumView splitsum;
  MisCounts counts;
  int stratified_n;  // > 0: stratified uniform-hemisphere baseline with this many samples
  int strat_theta, strat_phi;
  float strat_w;
  uint32_t seed;
  int64_t pixel_offset;  // RNG pixel id of pixel p is pixel_offset + p
  float ray_offset;      // world units along n
  // Two-pass schedule (RELIGHT_SCHEDULE_TWO_PASS; MIS only): the image is shaded in bands of
  // band_rows pixel rows (a multiple of 8 but the last); pass 1 draws each sample and traces it,
  // writing its closest hit to `hits` ([S][band_rows * W] RelightHit, band-relative pixels), pass 2
  // draws the same samples again and shades them from the stored hits. Same results bit for bit
  // as the fused kernel: the same samples, hits and operations, only split at the query.
  int schedule;
  int64_t band_rows;
  RelightHit* hits;
};

struct RelightOut {
  float* direct;    // [P,3]
  float* indirect;  // [P,3]
  float* diffuse;   // [P,3] diffuse-lobe part of direct + indirect
  float* direct_diffuse;  // [P,3] diffuse-lobe part of direct (what Mitsuba's `diffuse` + `direct` renders)
  float* specular_albedo;       // [P,3] F0 A(mu, r) + B(mu, r) at the G-buffer point
  float* specular_prefiltered;  // [P,3] Lpref(reflect(wo, n), r) at the G-buffer point
};

void relight_cpu(const RelightArgs& a, const RelightOut& o);
#ifdef IRGSPP_WITH_CUDA
void relight_cuda(const RelightArgs& a, const RelightOut& o, void* stream);
#endif

IRGS_HD Vec3 relight_load3(const float* p, int64_t i) { return make_vec3(p[3 * i], p[3 * i + 1], p[3 * i + 2]); }

// The tree a launcher traverses: relight_bvh<MeshBvhView | MeshBvh4View | MeshBvh8qView>(a).
template <class View>
IRGS_HD const View& relight_bvh(const RelightArgs& a);
template <>
IRGS_HD const MeshBvhView& relight_bvh<MeshBvhView>(const RelightArgs& a) {
  return a.bvh;
}
template <>
IRGS_HD const MeshBvh4View& relight_bvh<MeshBvh4View>(const RelightArgs& a) {
  return a.bvh4;
}
template <>
IRGS_HD const MeshBvh8qView& relight_bvh<MeshBvh8qView>(const RelightArgs& a) {
  return a.bvh8q;
}

// The closest hit along (o, d) (false: a miss, or no mesh).
template <class View>
IRGS_HD bool relight_query(const RelightArgs& a, Vec3 o, Vec3 d, MeshHit* h) {
  const View& bvh = relight_bvh<View>(a);
  return bvh.num_prims > 0 && closest_hit(bvh, o, d, 0.0f, INFINITY, h);
}

// Incident radiance in direction d given the query's result: env on a miss, split-sum of the hit
// otherwise.
IRGS_HD Vec3 relight_radiance(const RelightArgs& a, Vec3 d, bool found, const MeshHit& h) {
  if (!found) return env_lookup(a.env, d);
  const int64_t f = h.face;
  const int64_t i0 = a.faces[3 * f], i1 = a.faces[3 * f + 1], i2 = a.faces[3 * f + 2];
  const float w0 = 1.0f - h.b1 - h.b2;
  float v[RELIGHT_VERTEX_ATTRS];
  const float* p0 = a.vattr + RELIGHT_VERTEX_ATTRS * i0;
  const float* p1 = a.vattr + RELIGHT_VERTEX_ATTRS * i1;
  const float* p2 = a.vattr + RELIGHT_VERTEX_ATTRS * i2;
  for (int k = 0; k < RELIGHT_VERTEX_ATTRS; ++k) v[k] = (w0 * p0[k] + h.b1 * p1[k]) + h.b2 * p2[k];
  const Vec3 wo_h = make_vec3(-d.x, -d.y, -d.z);
  Vec3 n = safe_normalize(make_vec3(v[5], v[6], v[7]));
  if (dot(n, wo_h) < 0.0f) n = -n;  // two-sided: baked normals of open / TSDF meshes may face away
  return splitsum_shade(a.splitsum, n, wo_h, make_vec3(v[0], v[1], v[2]), v[3], v[4]);
}

// Incident radiance along (o, d): env on a miss, split-sum of the hit otherwise; *hit_out tells which.
template <class View>
IRGS_HD Vec3 relight_incident(const RelightArgs& a, Vec3 o, Vec3 d, bool* hit_out) {
  MeshHit h;
  *hit_out = relight_query<View>(a, o, d, &h);
  return relight_radiance(a, d, *hit_out, h);
}

// The RelightHit index of sample s of pixel p in the current band.
IRGS_HD int64_t relight_slot(const RelightArgs& a, int64_t p, int s) {
  const int64_t band_pixels = a.band_rows * a.W;
  return static_cast<int64_t>(s) * band_pixels + p % band_pixels;
}

// Where a sample's closest hit comes from: the query itself (the fused kernel) or pass 1's store
// (the two-pass schedule's pass 2), for sample s of pixel p.
template <class View>
struct RelightTraced {
  IRGS_HD bool operator()(const RelightArgs& a, Vec3 o, Vec3 d, int64_t, int, MeshHit* h) const {
    return relight_query<View>(a, o, d, h);
  }
};
struct RelightStored {
  IRGS_HD bool operator()(const RelightArgs& a, Vec3, Vec3, int64_t p, int s, MeshHit* h) const {
    const RelightHit r = a.hits[relight_slot(a, p, s)];
    h->face = r.face;
    h->b1 = r.b1;
    h->b2 = r.b2;
    return r.face >= 0;
  }
};

struct RelightAcc {
  Vec3 direct, indirect, diffuse, direct_diffuse;
};

IRGS_HD RelightAcc relight_zero() {
  const Vec3 z = make_vec3(0.0f, 0.0f, 0.0f);
  return RelightAcc{z, z, z, z};
}

IRGS_HD void relight_store(float* out, int64_t p, Vec3 v) {
  out[3 * p] = v.x;
  out[3 * p + 1] = v.y;
  out[3 * p + 2] = v.z;
}

template <class HitSource, class LightSampler>
IRGS_HD RelightAcc relight_mis(const RelightArgs& a, const ShadingPoint& sp, Vec3 origin, const LightSampler& ls,
                               int64_t p) {
  RelightAcc acc = relight_zero();
  const int n = a.counts.total();
  for (int s = 0; s < n; ++s) {
    const MisSample smp = mis_draw(sp, a.counts, ls, s);
    if (!(smp.weight > 0.0f)) continue;
    MeshHit h;
    const bool hit = HitSource{}(a, origin, smp.dir, p, s, &h);
    const Vec3 L = relight_radiance(a, smp.dir, hit, h);
    const Vec3 c = mis_contribution_from(sp, smp, L, 1.0f);
    const Vec3 cd = eval_diffuse(sp.mat, sp.wo, smp.local) * (L * smp.weight);
    if (hit) {
      acc.indirect += c;
    } else {
      acc.direct += c;
      acc.direct_diffuse += cd;
    }
    acc.diffuse += cd;
  }
  return acc;
}

template <class View>
struct RelightTracedRadiance {
  const RelightArgs* a;
  Vec3 origin;
  bool* hit;
  IRGS_HD Vec3 operator()(Vec3 d, float* visibility) const {
    *visibility = 1.0f;
    return relight_incident<View>(*a, origin, d, hit);
  }
};

// Split-sum specular factors of a shaded G-buffer pixel (mu = n.wo >= MIN_COS, n and wo unit world
// vectors): F0 A(mu, r) + B(mu, r) and Lpref(2 mu n - wo, r), the lookups of splitsum_shade.
IRGS_HD void relight_specular_factors(const RelightArgs& a, Vec3 n, Vec3 wo, const Material& mat, float roughness,
                                      Vec3* albedo_out, Vec3* prefiltered_out) {
  const float mu = dot(n, wo);
  const Vec3 refl = n * (2.0f * mu) - wo;
  float fa, fb;
  splitsum_fg(a.splitsum, clampf(mu, 0.0f, 1.0f), roughness, &fa, &fb);
  *albedo_out = make_vec3(mat.f0.x * fa + fb, mat.f0.y * fa + fb, mat.f0.z * fa + fb);
  *prefiltered_out = splitsum_specular(a.splitsum, refl, roughness);
}

// Pass 1 of the two-pass schedule: pixel p's samples drawn and traced, each closest hit stored
// (samples the fused kernel skips store nothing: pass 2 skips them too).
template <class View, class LightSampler>
IRGS_HD void relight_trace_samples(const RelightArgs& a, const ShadingPoint& sp, Vec3 origin, const LightSampler& ls,
                                   int64_t p) {
  const int n = a.counts.total();
  for (int s = 0; s < n; ++s) {
    const MisSample smp = mis_draw(sp, a.counts, ls, s);
    if (!(smp.weight > 0.0f)) continue;
    MeshHit h{INFINITY, -1, 0.0f, 0.0f};
    const bool hit = relight_query<View>(a, origin, smp.dir, &h);
    a.hits[relight_slot(a, p, s)] = RelightHit{hit ? h.face : -1, h.b1, h.b2};
  }
}

template <class View>
IRGS_HD void relight_trace_pixel(const RelightArgs& a, int64_t p) {
  if (!a.mask[p]) return;
  const ShadingPoint sp =
      make_shading_point(relight_load3(a.normal, p), relight_load3(a.wo, p), relight_load3(a.albedo, p),
                         a.roughness[p], a.metallic[p], a.seed, static_cast<uint64_t>(a.pixel_offset + p));
  if (!(sp.wo.z >= MIN_COS)) return;
  const Vec3 origin = relight_load3(a.position, p) + sp.frame.n * a.ray_offset;
  if (a.counts.n_light > 0) {
    relight_trace_samples<View>(a, sp, origin, EnvLightSampler{a.sampler}, p);
  } else {
    relight_trace_samples<View>(a, sp, origin, NoLightSampler{}, p);
  }
}

// Pixel p shaded; HitSource RelightTraced<View> (the fused kernel, and the stratified baseline)
// or RelightStored (pass 2 of the two-pass schedule, MIS only).
template <class View, class HitSource = RelightTraced<View>>
IRGS_HD void relight_pixel(const RelightArgs& a, const RelightOut& o, int64_t p) {
  RelightAcc acc = relight_zero();
  Vec3 spec_albedo = make_vec3(0.0f, 0.0f, 0.0f), spec_pref = spec_albedo;
  if (a.mask[p]) {
    const ShadingPoint sp =
        make_shading_point(relight_load3(a.normal, p), relight_load3(a.wo, p), relight_load3(a.albedo, p),
                           a.roughness[p], a.metallic[p], a.seed, static_cast<uint64_t>(a.pixel_offset + p));
    // Every f cos is 0 below this (mis_estimate_pixel skips the same pixels).
    if (sp.wo.z >= MIN_COS) {
      relight_specular_factors(a, sp.frame.n, safe_normalize(relight_load3(a.wo, p)), sp.mat, a.roughness[p],
                               &spec_albedo, &spec_pref);
      const Vec3 origin = relight_load3(a.position, p) + sp.frame.n * a.ray_offset;
      if (a.stratified_n > 0) {
        bool hit = false;
        const RelightTracedRadiance<View> rad{&a, origin, &hit};
        for (int s = 0; s < a.stratified_n; ++s) {
          const Vec3 c = stratified_contribution(sp, s, a.strat_theta, a.strat_phi, a.strat_w, rad);
          if (hit) acc.indirect += c;
          else acc.direct += c;
          hit = false;
        }
        // The stratified baseline is only used for error-vs-time curves: no diffuse split.
      } else if (a.counts.n_light > 0) {
        acc = relight_mis<HitSource>(a, sp, origin, EnvLightSampler{a.sampler}, p);
      } else {
        acc = relight_mis<HitSource>(a, sp, origin, NoLightSampler{}, p);
      }
    }
  }
  relight_store(o.direct, p, acc.direct);
  relight_store(o.indirect, p, acc.indirect);
  relight_store(o.diffuse, p, acc.diffuse);
  relight_store(o.direct_diffuse, p, acc.direct_diffuse);
  relight_store(o.specular_albedo, p, spec_albedo);
  relight_store(o.specular_prefiltered, p, spec_pref);
}

}  // namespace irgspp
