// Per-ray 2DGRT forward and backward, written once for the CPU loops and the CUDA kernels.
// The k-buffer march (gstrace_march) is shared by both passes, so the backward pass re-traverses
// and meets exactly the hits the forward pass blended, in the same order.
#pragma once

#include <cmath>
#include <cstdint>
#include <type_traits>

#include "gstrace.h"
#include "irgspp/common.h"
#include "irgspp/constants.h"
#include "irgspp/gsbvh.h"
#include "irgspp/gsbvh4.h"
#include "irgspp/raysplat.h"
#include "irgspp/sh.h"
#include "irgspp/vec.h"

namespace irgspp {

IRGS_HD void gs_atomic_add(float* p, float v) {
#if defined(__CUDA_ARCH__)
  atomicAdd(p, v);
#else
#pragma omp atomic
  *p += v;
#endif
}

struct GsRay {
  Vec3 o, d;
  float dlen, t_min, t_max;
};

IRGS_HD GsRay gstrace_load_ray(const float* origins, const float* dirs, const float* tmin, const float* tmax,
                               int64_t i) {
  GsRay r;
  r.o = make_vec3(origins[3 * i], origins[3 * i + 1], origins[3 * i + 2]);
  r.d = make_vec3(dirs[3 * i], dirs[3 * i + 1], dirs[3 * i + 2]);
  r.dlen = sqrtf(length2(r.d));
  r.t_min = tmin[i];
  r.t_max = tmax[i];
  return r;
}

// (t, splat index) keys: a < b.
IRGS_HD bool gs_key_less(float ta, int32_t ia, float tb, int32_t ib) { return ta < tb || (ta == tb && ia < ib); }

// The march's k-buffer (the k <= KCAP smallest keys of a round, sorted), two layouts with one
// interface and identical contents:
// - GsKBufLocal: arrays filled by insertion at a run-time position (local memory on a GPU);
// - GsKBufRegs: every slot addressed at compile time (insertion = one compare-and-swap pass over
//   the KCAP slots, pop = a shift), so the buffer can live in registers (kbuf = 1 of the ops).
template <int KCAP, bool kDedup>
struct GsKBufLocal {
  float kt[KCAP], ka[KCAP];
  int32_t ki[KCAP];
  int cnt = 0, head = 0;
  IRGS_HD void clear() { cnt = 0, head = 0; }
  IRGS_HD int count() const { return cnt; }
  // Offers a hit to a buffer of capacity k; once full, *t_hi is the k-th key's t (culls farther boxes).
  // kDedup (split-reference trees, which reach one splat through several boxes, its hit the same key
  // each time): a key already held is not offered twice. The check costs O(1): keys are unique and
  // sorted, so a held copy sits right below the insertion point; the shift is then undone (and a
  // full buffer's dropped k-th key restored). Other trees offer each key once and skip it.
  IRGS_HD void offer(float t, float al, int32_t prim, int k, float* t_hi) {
    if (cnt == k && !gs_key_less(t, prim, kt[k - 1], ki[k - 1])) return;
    const bool full = cnt == k;
    const int end = full ? k - 1 : cnt;  // the shift moves slots [pos, end) up by one
    float dt = 0.0f, da = 0.0f;
    int32_t di = 0;
    if constexpr (kDedup) dt = kt[end], da = ka[end], di = ki[end];
    int pos = end;
    while (pos > 0 && gs_key_less(t, prim, kt[pos - 1], ki[pos - 1])) {
      kt[pos] = kt[pos - 1];
      ka[pos] = ka[pos - 1];
      ki[pos] = ki[pos - 1];
      --pos;
    }
    if constexpr (kDedup) {
      if (pos > 0 && kt[pos - 1] == t && ki[pos - 1] == prim) {
        for (int q = pos; q < end; ++q) kt[q] = kt[q + 1], ka[q] = ka[q + 1], ki[q] = ki[q + 1];
        kt[end] = dt, ka[end] = da, ki[end] = di;
        return;
      }
    }
    kt[pos] = t;
    ka[pos] = al;
    ki[pos] = prim;
    if (cnt < k) ++cnt;
    if (cnt == k) *t_hi = kt[k - 1];
  }
  // The smallest key not popped yet (call at most count() times per round).
  IRGS_HD void pop(float* t, float* al, int32_t* prim) {
    *t = kt[head], *al = ka[head], *prim = ki[head];
    ++head;
  }
};

template <int KCAP, bool kDedup>
struct GsKBufRegs {
  float kt[KCAP], ka[KCAP];
  int32_t ki[KCAP];
  int cnt = 0;
  float tk = INFINITY;  // the k-th key once full (early reject without the pass)
  int32_t ik = 0x7fffffff;
  IRGS_HD void clear() {
    cnt = 0, tk = INFINITY, ik = 0x7fffffff;
#if defined(__CUDA_ARCH__)
#pragma unroll
#endif
    for (int j = 0; j < KCAP; ++j) kt[j] = INFINITY, ka[j] = 0.0f, ki[j] = 0x7fffffff;
  }
  IRGS_HD int count() const { return cnt; }
  IRGS_HD void offer(float t, float al, int32_t prim, int k, float* t_hi) {
    if (cnt == k && !gs_key_less(t, prim, tk, ik)) return;
    if constexpr (kDedup) {  // a key already held is not offered twice (see GsKBufLocal::offer)
      bool held = false;
#if defined(__CUDA_ARCH__)
#pragma unroll
#endif
      for (int j = 0; j < KCAP; ++j) held = held || (j < cnt && kt[j] == t && ki[j] == prim);
      if (held) return;
    }
    float ct = t, ca = al;
    int32_t ci = prim;
    // Slots >= k stay empty; the key pushed past slot k-1 (the old k-th) is dropped.
#if defined(__CUDA_ARCH__)
#pragma unroll
#endif
    for (int j = 0; j < KCAP; ++j) {
      if (j < k && gs_key_less(ct, ci, kt[j], ki[j])) {
        const float st = kt[j], sa = ka[j];
        const int32_t si = ki[j];
        kt[j] = ct, ka[j] = ca, ki[j] = ci;
        ct = st, ca = sa, ci = si;
      }
      if (j == k - 1) tk = kt[j], ik = ki[j];
    }
    if (cnt < k) ++cnt;
    if (cnt == k) *t_hi = tk;
  }
  IRGS_HD void pop(float* t, float* al, int32_t* prim) {
    *t = kt[0], *al = ka[0], *prim = ki[0];
#if defined(__CUDA_ARCH__)
#pragma unroll
#endif
    for (int j = 0; j + 1 < KCAP; ++j) kt[j] = kt[j + 1], ka[j] = ka[j + 1], ki[j] = ki[j + 1];
    kt[KCAP - 1] = INFINITY, ka[KCAP - 1] = 0.0f, ki[KCAP - 1] = 0x7fffffff;
  }
};

// Hits are ordered by the key (t, splat index), so equal t never makes a re-traversal skip or
// repeat a hit. Each round gathers the k smallest keys above the last processed one (the k-buffer
// KBuf; once full, its worst t culls farther boxes), blends them in order and stops when
// T < t_trans (right after the hit that crossed it); a round that found fewer than k hits is the
// last. on_hit(prim, t, alpha, T_before) is called for every blended hit.
// GsMarch holds a march's state between rounds.
template <class KBuf>
struct GsMarch {
  KBuf buf;
  float T, t_last, t_hi;
  int32_t total, i_last;
  bool terminated;
  IRGS_HD void start(const GsRay& ray) {
    T = 1.0f;
    total = 0;
    t_last = ray.t_min;
    i_last = 0x7fffffff;  // first round: only t > t_min, which the hit test enforces
    terminated = false;
  }
  IRGS_HD void begin_round(const GsRay& ray) {
    buf.clear();
    t_hi = ray.t_max;
  }
  // A leaf of the round's traversal: offers the splat's hit if it is beyond the last processed key.
  IRGS_HD void leaf(const GsScene& sc, const GsRay& ray, int k, int32_t prim) {
    SplatHit h;
    if (!raysplat_hit(sc.splats + static_cast<int64_t>(prim) * RAYSPLAT_STRIDE, ray.o, ray.d, ray.dlen, ray.t_min,
                      ray.t_max, &h))
      return;
    if (!gs_key_less(t_last, i_last, h.t, prim)) return;  // already processed
    buf.offer(h.t, h.alpha, prim, k, &t_hi);
  }
  // Blends the round's hits in order; true when the march is over (terminated, or the round found
  // fewer than k hits).
  template <class OnHit>
  IRGS_HD bool end_round(int k, float t_trans, OnHit&& on_hit) {
    const int cnt = buf.count();
    float t = 0.0f, al = 0.0f;
    int32_t prim = 0;
    for (int j = 0; j < cnt; ++j) {
      buf.pop(&t, &al, &prim);
      on_hit(prim, t, al, T);
      T *= 1.0f - al;
      ++total;
      if (T < t_trans) {
        terminated = true;
        return true;
      }
    }
    if (cnt < k) return true;
    t_last = t;  // the k-th key, blended last
    i_last = prim;
    return false;
  }
};

// kWide: the scene's tree is four-wide (GsScene::width 4, gsbvh4.h), else binary; a template
// parameter so that each kernel holds one traversal (both inlined in one kernel cost the binary
// path 16-24 registers and a spill on sm_90).
template <class KBuf, bool kWide, class OnHit>
IRGS_HD float gstrace_march(const GsScene& sc, const GsRay& ray, int k, float t_trans, bool* terminated,
                            int32_t* nhits, OnHit&& on_hit) {
  GsMarch<KBuf> m;
  m.start(ray);
  if (ray.dlen > 0.0f) {
    while (true) {
      m.begin_round(ray);
      auto leaf = [&](int32_t prim) { m.leaf(sc, ray, k, prim); };
      // Either tree offers the same primitives (gsbvh4.h): the k-buffer keeps the same k keys.
      if constexpr (kWide)
        gsbvh4_traverse(sc.nodes, sc.num_nodes, ray.o, ray.d, m.t_last, m.t_hi, leaf, sc.pop_cull);
      else
        gsbvh_traverse(sc.nodes, sc.num_nodes, ray.o, ray.d, m.t_last, m.t_hi, leaf, sc.pop_cull);
      if (m.end_round(k, t_trans, on_hit)) break;
    }
  }
  *terminated = m.terminated;
  *nhits = m.total;
  return m.T;
}

// KBuf for KCAP slots: registers layout when kRegs; duplicate keys dropped when kDedup.
template <int KCAP, bool kRegs, bool kDedup>
using GsKBuf = typename std::conditional<kRegs, GsKBufRegs<KCAP, kDedup>, GsKBufLocal<KCAP, kDedup>>::type;

// SH basis of the ray's unit direction (nb = (degree+1)^2 values), zero terms when no SH.
IRGS_HD int gstrace_basis(const GsScene& sc, Vec3 dh, float* basis) {
  if (sc.sh == nullptr) return 0;
  sh_basis(sc.sh_degree, dh, basis);
  return (sc.sh_degree + 1) * (sc.sh_degree + 1);
}

// The forward pass's per-ray accumulators: the blended channels of the hits a march meets.
struct GsFwdAcc {
  float basis[16];
  int nb;
  float rgb[3], nrm[3], depth;
  float feat[GSTRACE_MAX_FEATURES];
  IRGS_HD void start(const GsScene& sc, const GsRay& ray) {
    const Vec3 dh = ray.dlen > 0.0f ? ray.d / ray.dlen : make_vec3(0.0f, 0.0f, 1.0f);
    nb = gstrace_basis(sc, dh, basis);
    for (int c = 0; c < 3; ++c) rgb[c] = 0.0f, nrm[c] = 0.0f;
    depth = 0.0f;
    for (int f = 0; f < sc.nfeat; ++f) feat[f] = 0.0f;
  }
  IRGS_HD void hit(const GsScene& sc, const GsRay& ray, int32_t prim, float t, float al, float Tb) {
    const float w = al * Tb;
    const float* sp = sc.splats + static_cast<int64_t>(prim) * RAYSPLAT_STRIDE;
    const Vec3 n = make_vec3(sp[12], sp[13], sp[14]);
    const float sign = dot(ray.d, n) < 0.0f ? 1.0f : -1.0f;
    nrm[0] += w * sign * n.x, nrm[1] += w * sign * n.y, nrm[2] += w * sign * n.z;
    depth += w * t;
    if (nb > 0) {
      const float* c = sc.sh + static_cast<int64_t>(prim) * sc.sh_k * 3;
      for (int ch = 0; ch < 3; ++ch) {
        float raw = 0.0f;
        for (int kk = 0; kk < nb; ++kk) raw += basis[kk] * c[3 * kk + ch];
        rgb[ch] += w * fmaxf(raw + SH_OFFSET, 0.0f);
      }
    }
    const float* fp = sc.feat + static_cast<int64_t>(prim) * sc.nfeat;
    for (int f = 0; f < sc.nfeat; ++f) feat[f] += w * fp[f];
  }
  // A terminated ray is opaque: its channels are renormalised by the accumulated weight 1 - T.
  IRGS_HD void store(const GsScene& sc, const GsTraceFwdArgs& a, int64_t i, float T, bool term, int32_t nh) const {
    const float s = term ? 1.0f / (1.0f - T) : 1.0f;
    if (a.rgb != nullptr)
      for (int ch = 0; ch < 3; ++ch) a.rgb[3 * i + ch] = rgb[ch] * s;
    for (int f = 0; f < sc.nfeat; ++f) a.feat_out[i * sc.nfeat + f] = feat[f] * s;
    for (int c = 0; c < 3; ++c) a.normal[3 * i + c] = nrm[c] * s;
    a.depth[i] = depth * s;
    a.alpha[i] = term ? 1.0f : 1.0f - T;
    a.trans[i] = T;
    a.nhits[i] = nh;
  }
};

template <int KCAP, bool kRegs, bool kDedup, bool kWide>
IRGS_HD void gstrace_forward_ray(const GsScene& sc, const GsTraceFwdArgs& a, int64_t i) {
  const GsRay ray = gstrace_load_ray(a.origins, a.dirs, a.tmin, a.tmax, i);
  GsFwdAcc acc;
  acc.start(sc, ray);
  bool term;
  int32_t nh;
  const float T = gstrace_march<GsKBuf<KCAP, kRegs, kDedup>, kWide>(
      sc, ray, a.k, a.t_trans, &term, &nh,
      [&](int32_t prim, float t, float al, float Tb) { acc.hit(sc, ray, prim, t, al, Tb); });
  acc.store(sc, a, i, T, term, nh);
}

// Backward of one ray: re-traverse; for each blended hit i with weight w_i = α_i T_i,
// dC/dα_i = c_i T_i − (Σ_{j>i} w_j c_j)/(1 − α_i) (the tail sum is C − C_upto_i, C from the
// forward pass), then through α = o·exp(−(u²+v²)/2), the plane hit t and the rotation.
// GsBwdAcc holds a ray's backward state: start (its channels and upstream gradients), hit (one
// blended hit's gradients, added to the splat's atomically), store (the ray's own gradients).
struct GsBwdAcc {
  // Channels: 0..2 rgb, 3..5 normal, 6 depth, 7.. features.
  static constexpr int NC0 = 7;
  float basis[16], gbasis[16];
  int nb, F, nc;
  float Tf, g_alpha;
  float C[NC0 + GSTRACE_MAX_FEATURES], G[NC0 + GSTRACE_MAX_FEATURES], Cup[NC0 + GSTRACE_MAX_FEATURES];
  Vec3 g_o, g_d;
  IRGS_HD void start(const GsScene& sc, const GsTraceBwdArgs& a, const GsRay& ray, int64_t i) {
    const Vec3 dh = ray.d / ray.dlen;
    nb = gstrace_basis(sc, dh, basis);
    F = sc.nfeat;
    Tf = a.trans[i];
    const bool term = Tf < a.t_trans;
    const float s = term ? 1.0f / (1.0f - Tf) : 1.0f;
    nc = NC0 + F;
    float gdot = 0.0f;  // Σ g·out over all channels
    for (int c = 0; c < nc; ++c) {
      float out, g;
      if (c < 3) {
        out = nb > 0 ? a.rgb[3 * i + c] : 0.0f;
        g = nb > 0 ? a.g_rgb[3 * i + c] : 0.0f;
      } else if (c < 6) {
        out = a.normal[3 * i + c - 3];
        g = a.g_normal[3 * i + c - 3];
      } else if (c == 6) {
        out = a.depth[i];
        g = a.g_depth[i];
      } else {
        out = a.feat_out[i * F + c - NC0];
        g = a.g_feat[i * F + c - NC0];
      }
      C[c] = out / s;
      G[c] = g * s;
      Cup[c] = 0.0f;
      gdot += g * out;
    }
    // alpha_out = 1 − T (not terminated) or 1 with channels C/(1 − T) (terminated): both give
    // dL/dα_i ∋ g_alpha' · T/(1 − α_i).
    g_alpha = term ? -s * gdot : a.g_alpha[i];
    for (int kk = 0; kk < 16; ++kk) gbasis[kk] = 0.0f;
    g_o = make_vec3(0.0f, 0.0f, 0.0f), g_d = make_vec3(0.0f, 0.0f, 0.0f);
  }
  IRGS_HD void hit(const GsScene& sc, const GsTraceBwdArgs& a, const GsRay& ray, int32_t prim, float t, float al,
                   float Tb) {
    const int64_t p = prim;
    const float w = al * Tb;
    const Mat3 R = quat_to_rotmat(a.quats[4 * p], a.quats[4 * p + 1], a.quats[4 * p + 2], a.quats[4 * p + 3]);
    const Vec3 r0 = mat3_col(R, 0), r1 = mat3_col(R, 1), n = mat3_col(R, 2);
    const Vec3 mu = make_vec3(a.means[3 * p], a.means[3 * p + 1], a.means[3 * p + 2]);
    const float s0 = a.scales[2 * p], s1 = a.scales[2 * p + 1], op = a.opacity[p];
    const float b = dot(ray.d, n);
    const Vec3 diff = ray.o + ray.d * t - mu;
    const float u = dot(diff, r0) / s0, v = dot(diff, r1) / s1;
    const float ex = expf(-0.5f * (u * u + v * v));
    const float sign = b < 0.0f ? 1.0f : -1.0f;
    // channel values of this hit
    float cv[NC0 + GSTRACE_MAX_FEATURES];
    float raw[3] = {0.0f, 0.0f, 0.0f};
    const float* shc = nb > 0 ? sc.sh + p * sc.sh_k * 3 : nullptr;
    for (int ch = 0; ch < 3; ++ch) {
      for (int kk = 0; kk < nb; ++kk) raw[ch] += basis[kk] * shc[3 * kk + ch];
      cv[ch] = nb > 0 ? fmaxf(raw[ch] + SH_OFFSET, 0.0f) : 0.0f;
    }
    cv[3] = sign * n.x, cv[4] = sign * n.y, cv[5] = sign * n.z, cv[6] = t;
    for (int f = 0; f < F; ++f) cv[NC0 + f] = sc.feat[p * F + f];
    const float inv1a = 1.0f / (1.0f - al);
    float g_al = g_alpha * Tf * inv1a;
    for (int c = 0; c < nc; ++c) {
      Cup[c] += w * cv[c];
      g_al += G[c] * (cv[c] * Tb - (C[c] - Cup[c]) * inv1a);
    }
    // α = min(MAX_ALPHA, o·ex): no gradient through the clamp.
    const bool clamped = op * ex > SPLAT_MAX_ALPHA;
    const float g_op = clamped ? 0.0f : g_al * ex;
    const float g_G = clamped ? 0.0f : -g_al * op * ex;
    const float gu = g_G * u, gv = g_G * v;
    const Vec3 gdiff = r0 * (gu / s0) + r1 * (gv / s1);
    const float gt = G[6] * w + dot(gdiff, ray.d);
    const float gtb = gt / b;
    const Vec3 g_mu = n * gtb - gdiff;
    g_o += gdiff - n * gtb;
    g_d += gdiff * t - n * (gtb * t);
    const float gnw = sign * w;
    const Vec3 g_n = (mu - ray.o) * gtb - ray.d * (gtb * t) + make_vec3(G[3] * gnw, G[4] * gnw, G[5] * gnw);
    const Vec3 g_r0 = diff * (gu / s0), g_r1 = diff * (gv / s1);
    if (a.g_means != nullptr) {
      const float dR[3][3] = {{g_r0.x, g_r1.x, g_n.x}, {g_r0.y, g_r1.y, g_n.y}, {g_r0.z, g_r1.z, g_n.z}};
      float dq[4];
      quat_to_rotmat_vjp(a.quats + 4 * p, dR, dq);
      gs_atomic_add(a.g_means + 3 * p, g_mu.x);
      gs_atomic_add(a.g_means + 3 * p + 1, g_mu.y);
      gs_atomic_add(a.g_means + 3 * p + 2, g_mu.z);
      for (int c = 0; c < 4; ++c) gs_atomic_add(a.g_quats + 4 * p + c, dq[c]);
      gs_atomic_add(a.g_scales + 2 * p, -gu * u / s0);
      gs_atomic_add(a.g_scales + 2 * p + 1, -gv * v / s1);
      gs_atomic_add(a.g_opacity + p, g_op);
    }
    for (int ch = 0; ch < 3 && nb > 0; ++ch) {
      if (!(raw[ch] + SH_OFFSET > 0.0f)) continue;
      const float gc = G[ch] * w;
      for (int kk = 0; kk < nb; ++kk) {
        gbasis[kk] += gc * shc[3 * kk + ch];
        if (a.g_sh != nullptr) gs_atomic_add(a.g_sh + (p * sc.sh_k + kk) * 3 + ch, gc * basis[kk]);
      }
    }
    if (a.g_feat_in != nullptr)
      for (int f = 0; f < F; ++f) gs_atomic_add(a.g_feat_in + p * F + f, G[NC0 + f] * w);
  }
  IRGS_HD void store(const GsScene& sc, const GsTraceBwdArgs& a, const GsRay& ray, int64_t i) {
    const Vec3 dh = ray.d / ray.dlen;
    if (a.g_origins != nullptr) {
      if (nb > 0) {
        // SH is evaluated at d/|d|: chain through the basis and the normalisation.
        float bx[16], by[16], bz[16];
        sh_basis_grad(sc.sh_degree, dh, bx, by, bz);
        Vec3 gdh = make_vec3(0.0f, 0.0f, 0.0f);
        for (int kk = 0; kk < nb; ++kk) gdh += make_vec3(bx[kk], by[kk], bz[kk]) * gbasis[kk];
        g_d += (gdh - dh * dot(dh, gdh)) / ray.dlen;
      }
      a.g_origins[3 * i] = g_o.x, a.g_origins[3 * i + 1] = g_o.y, a.g_origins[3 * i + 2] = g_o.z;
      a.g_dirs[3 * i] = g_d.x, a.g_dirs[3 * i + 1] = g_d.y, a.g_dirs[3 * i + 2] = g_d.z;
    }
  }
};

template <int KCAP, bool kRegs, bool kDedup, bool kWide>
IRGS_HD void gstrace_backward_ray(const GsScene& sc, const GsTraceBwdArgs& a, int64_t i) {
  const GsRay ray = gstrace_load_ray(a.origins, a.dirs, a.tmin, a.tmax, i);
  if (!(ray.dlen > 0.0f)) return;
  GsBwdAcc acc;
  acc.start(sc, a, ray, i);
  bool term2;
  int32_t nh;
  gstrace_march<GsKBuf<KCAP, kRegs, kDedup>, kWide>(
      sc, ray, a.k, a.t_trans, &term2, &nh,
      [&](int32_t prim, float t, float al, float Tb) { acc.hit(sc, a, ray, prim, t, al, Tb); });
  acc.store(sc, a, ray, i);
}

}  // namespace irgspp
