// Cross-bilateral (SVGF-style) filter weights of the paper's Eq. 7 and the per-pixel filter
// passes, written once for the CPU and CUDA paths (== irgspp/denoise_reference.py).
// Colour buffers: [H,W,C], any C in [1, DENOISE_MAX_CHANNELS] (see the pass functions).
//
// Per-pixel guide buffers (computed once per frame):
//   guide [H,W,4] = (nx, ny, nz, z): unit normal and depth; z = 0 marks background (never a tap,
//                   left untouched).
//   slope [H,W,2] = (dz/dx, dz/dy) in depth units per pixel (x = column, y = row).
// Weight between a centre p and a tap q = p + o (o in pixels, stride included):
//   w = k(o) * exp(-|z(p)-z(q)| / (sigma_z |grad z(p).o| + DENOISE_DEPTH_EPS_REL z(p)))
//         * max(0, n(p).n(q))^sigma_n
// with k the B3-spline product h(i)h(j) (a-trous) or exp(-|o|^2 / (2 sigma^2)) (wide window). The three
// factors are evaluated as one exp of a sum of logs. The centre tap has weight k(0) exactly, so every
// normalisation sum is >= k(0) > 0.
#pragma once

#include <cmath>

#include "irgspp/common.h"
#include "irgspp/constants.h"
#include "irgspp/numerics.h"
#include "irgspp/vec.h"

namespace irgspp {

enum DenoiseMode : int { DENOISE_MODE_ATROUS = 0, DENOISE_MODE_WIDE = 1 };

// One filter pass: taps at offsets (i, j) * step for i, j in [-radius, radius].
struct BilateralPass {
  int mode;
  int step;
  int radius;
  float inv_two_sigma2;  // wide window: 1 / (2 sigma_spatial^2)
  float sigma_z;
  float sigma_n;  // 0 disables the normal term
  float log_h[3];  // a-trous: log of the B3 taps for |i| = 0, 1, 2
};

// Pass `iteration` (0-based) of a cascade: a-trous stride 2^iteration, or the single wide window.
inline BilateralPass make_bilateral_pass(int mode, int iteration, int radius, float sigma_spatial,
                                         float sigma_z, float sigma_n) {
  BilateralPass P;
  P.mode = mode;
  P.step = mode == DENOISE_MODE_ATROUS ? (1 << iteration) : 1;
  P.radius = mode == DENOISE_MODE_ATROUS ? 2 : radius;
  P.inv_two_sigma2 = mode == DENOISE_MODE_WIDE ? 0.5f / (sigma_spatial * sigma_spatial) : 0.0f;
  P.sigma_z = sigma_z;
  P.sigma_n = sigma_n;
  P.log_h[0] = logf(DENOISE_B3_CENTER);
  P.log_h[1] = logf(DENOISE_B3_NEAR);
  P.log_h[2] = logf(DENOISE_B3_FAR);
  return P;
}

IRGS_HD bool denoise_finite(float v) { return fabsf(v) <= 3.402823466e38f; }  // false for NaN/inf

// Depth slope along one axis from the neighbours' depths (0 = background or outside): where both
// neighbours are foreground, the one-sided difference of smaller magnitude (equal to the central
// difference on a plane, up to perspective curvature, but never the jump across a depth
// discontinuity, which a central difference would turn into a tolerance of half the jump and let the
// filter leak across the edge); one-sided where only one neighbour is foreground; 0 when isolated.
IRGS_HD float denoise_depth_slope(float zm, float z0, float zp) {
  const bool has_m = zm > 0.0f, has_p = zp > 0.0f;
  if (has_m && has_p) {
    const float a = z0 - zm, b = zp - z0;
    return fabsf(a) <= fabsf(b) ? a : b;
  }
  if (has_p) return zp - z0;
  if (has_m) return z0 - zm;
  return 0.0f;
}

// log k(i, j) of the spatial term (tap indices, not pixels: the a-trous kernel is stride-free).
IRGS_HD float denoise_log_spatial(const BilateralPass& P, int i, int j) {
  if (P.mode == DENOISE_MODE_ATROUS) return P.log_h[i < 0 ? -i : i] + P.log_h[j < 0 ? -j : j];
  return -static_cast<float>(i * i + j * j) * P.inv_two_sigma2;
}

// Eq. 7 weight of a foreground tap q seen from a foreground centre p (zq > 0 is checked here), offset
// o = q - p in pixels. Not for the centre tap itself (its weight is exp(log_spatial) exactly).
IRGS_HD float bilateral_weight(const BilateralPass& P, float log_spatial, float zp, float sxp, float syp,
                               Vec3 np, float zq, Vec3 nq, float ox, float oy) {
  if (!(zq > 0.0f)) return 0.0f;
  float lw = log_spatial;
  if (P.sigma_n > 0.0f) {
    const float c = fminf(dot(np, nq), 1.0f);
    if (!(c > 0.0f)) return 0.0f;
#if defined(__CUDA_ARCH__)
    lw += P.sigma_n * __logf(c);  // see the fast-math note below
#else
    lw += P.sigma_n * logf(c);
#endif
  }
  const float denom = P.sigma_z * fabsf(sxp * ox + syp * oy) + DENOISE_DEPTH_EPS_REL * zp;
#if defined(__CUDA_ARCH__)
  // Fast math on the GPU, where this is the denoiser's hot loop: __fdividef (<= 2 ulp; denom >= eps z
  // > 0 and far below 2^126), __expf (lw <= 0: relative error ~2^-21 plus 2 ulp per unit of |lw|) and
  // __logf (absolute error <= 2^-21.4 on [0.5, 2], times sigma_n: <= 5e-5 relative weight error at the
  // default 128). The CPU evaluates the exact functions. On an H100 the five a-trous passes of an
  // 800 x 800 frame take 0.276 ms with these against 0.337 ms with exact functions (same unrolled
  // kernel), and differ from the CPU by at most 4.2e-6 (forward) / 2.0e-5 (transposed) on O(1)
  // values; the CUDA tests bound the difference.
  lw -= __fdividef(fabsf(zp - zq), denom);
  return __expf(lw);
#else
  lw -= fabsf(zp - zq) / denom;
  return expf(lw);
#endif
}

// Guide pixel i: returns its depth and writes its normal. On the GPU one 16-byte load (the glue
// hands the kernels 16-byte-aligned guide buffers).
IRGS_HD float denoise_load_guide(const float* guide, int64_t i, Vec3& n) {
#if defined(__CUDA_ARCH__)
  const float4 g = __ldg(reinterpret_cast<const float4*>(guide) + i);
  n = make_vec3(g.x, g.y, g.z);
  return g.w;
#else
  n = make_vec3(guide[4 * i], guide[4 * i + 1], guide[4 * i + 2]);
  return guide[4 * i + 3];
#endif
}

// Guide pixel i from raw inputs: foreground = mask (if any) and finite depth > 0 and a finite normal
// of length^2 > NORMALIZE_EPS2 (normalised here); background gets (0, 0, 0, 0).
IRGS_HD void denoise_guide_pixel(const float* depth, const float* normal, const uint8_t* mask, int64_t i,
                                 float* guide) {
  const float z = depth[i];
  const Vec3 n = make_vec3(normal[3 * i], normal[3 * i + 1], normal[3 * i + 2]);
  const bool fg = (mask == nullptr || mask[i] != 0) && z > 0.0f && denoise_finite(z) &&
                  denoise_finite(n.x) && denoise_finite(n.y) && denoise_finite(n.z) &&
                  length2(n) > NORMALIZE_EPS2;
  if (!fg) {
    guide[4 * i] = guide[4 * i + 1] = guide[4 * i + 2] = guide[4 * i + 3] = 0.0f;
    return;
  }
  const Vec3 u = safe_normalize(n);
  guide[4 * i] = u.x;
  guide[4 * i + 1] = u.y;
  guide[4 * i + 2] = u.z;
  guide[4 * i + 3] = z;
}

// Screen-space depth gradient at (y, x) of one H x W image (guide already filled).
IRGS_HD void denoise_slope_pixel(const float* guide, int H, int W, int y, int x, float* slope) {
  const int64_t p = static_cast<int64_t>(y) * W + x;
  const float z0 = guide[4 * p + 3];
  float sx = 0.0f, sy = 0.0f;
  if (z0 > 0.0f) {
    const float zl = x > 0 ? guide[4 * (p - 1) + 3] : 0.0f;
    const float zr = x < W - 1 ? guide[4 * (p + 1) + 3] : 0.0f;
    const float zu = y > 0 ? guide[4 * (p - W) + 3] : 0.0f;
    const float zd = y < H - 1 ? guide[4 * (p + W) + 3] : 0.0f;
    sx = denoise_depth_slope(zl, z0, zr);
    sy = denoise_depth_slope(zu, z0, zd);
  }
  slope[2 * p] = sx;
  slope[2 * p + 1] = sy;
}

// Colour buffers hold C channels per pixel, interleaved ([H,W,C]), 1 <= C <= DENOISE_MAX_CHANNELS;
// every channel is filtered with the same weights (packing several signals into one buffer computes
// the weights once for all of them). The pass functions are templated on an upper bound kMaxC of C so
// the per-channel accumulators are fixed-size arrays (registers on the GPU); channels c >= C are
// skipped by a compile-time-unrolled guard.
constexpr int DENOISE_MAX_CHANNELS = 16;

#if defined(__CUDACC__)
#define IRGS_DENOISE_UNROLL _Pragma("unroll")
#else
#define IRGS_DENOISE_UNROLL
#endif

// Forward pass at centre p = (y, x) of one image: out[p] = sum_q w(p,q) in[q] / sum_q w(p,q)
// (kNormOnly: out[p] = in[p] / sum_q w(p,q), the first half of the transposed pass). Background p:
// out[p] = in[p]. kRadius >= 0 fixes the tap radius at compile time (the a-trous passes: 2, so the
// 5 x 5 loop unrolls with constant spatial weights); -1 reads P.radius.
template <bool kNormOnly, int kMaxC, int kRadius>
IRGS_HD void bilateral_gather_pixel(const BilateralPass& P, const float* guide, const float* slope,
                                    const float* in, float* out, int C, int H, int W, int y, int x) {
  const int64_t p = static_cast<int64_t>(y) * W + x;
  const float* src_p = in + C * p;
  float* dst_p = out + C * p;
  Vec3 np;
  const float zp = denoise_load_guide(guide, p, np);
  if (!(zp > 0.0f)) {
    IRGS_DENOISE_UNROLL
    for (int c = 0; c < kMaxC; ++c)
      if (c < C) dst_p[c] = src_p[c];
    return;
  }
  const float sxp = slope[2 * p], syp = slope[2 * p + 1];
  const int R = kRadius >= 0 ? kRadius : P.radius, s = P.step;
  float wsum = 0.0f;
  float acc[kMaxC];
  IRGS_DENOISE_UNROLL
  for (int c = 0; c < kMaxC; ++c) acc[c] = 0.0f;
  IRGS_DENOISE_UNROLL
  for (int j = -R; j <= R; ++j) {
    const int qy = y + j * s;
    if (qy < 0 || qy >= H) continue;
    IRGS_DENOISE_UNROLL
    for (int i = -R; i <= R; ++i) {
      const int qx = x + i * s;
      if (qx < 0 || qx >= W) continue;
      const int64_t q = static_cast<int64_t>(qy) * W + qx;
      const float ls = denoise_log_spatial(P, i, j);
      float w;
      if (i == 0 && j == 0) {
        w = expf(ls);
      } else {
        Vec3 nq;
        const float zq = denoise_load_guide(guide, q, nq);
        w = bilateral_weight(P, ls, zp, sxp, syp, np, zq, nq, static_cast<float>(i * s), static_cast<float>(j * s));
      }
      wsum += w;
      if (!kNormOnly) {
        const float* src_q = in + C * q;
        IRGS_DENOISE_UNROLL
        for (int c = 0; c < kMaxC; ++c)
          if (c < C) acc[c] += w * src_q[c];
      }
    }
  }
  const float inv = 1.0f / wsum;
  IRGS_DENOISE_UNROLL
  for (int c = 0; c < kMaxC; ++c)
    if (c < C) dst_p[c] = kNormOnly ? src_p[c] * inv : acc[c] * inv;
}

// Second half of the transposed pass at q = (y, x): out[q] = sum_p w(p,q) u[p] over foreground centres
// p = q - o, with u = in / sum (from bilateral_gather_pixel<true>). The weight is computed by the same
// call, with the same arguments, as in the forward pass, so it is bitwise the forward weight.
template <int kMaxC, int kRadius>
IRGS_HD void bilateral_scatter_pixel(const BilateralPass& P, const float* guide, const float* slope,
                                     const float* u, float* out, int C, int H, int W, int y, int x) {
  const int64_t q = static_cast<int64_t>(y) * W + x;
  float* dst_q = out + C * q;
  Vec3 nq;
  const float zq = denoise_load_guide(guide, q, nq);
  if (!(zq > 0.0f)) {  // a background pixel feeds only itself
    const float* u_q = u + C * q;
    IRGS_DENOISE_UNROLL
    for (int c = 0; c < kMaxC; ++c)
      if (c < C) dst_q[c] = u_q[c];
    return;
  }
  const int R = kRadius >= 0 ? kRadius : P.radius, s = P.step;
  float acc[kMaxC];
  IRGS_DENOISE_UNROLL
  for (int c = 0; c < kMaxC; ++c) acc[c] = 0.0f;
  IRGS_DENOISE_UNROLL
  for (int j = -R; j <= R; ++j) {
    const int py = y - j * s;
    if (py < 0 || py >= H) continue;
    IRGS_DENOISE_UNROLL
    for (int i = -R; i <= R; ++i) {
      const int px = x - i * s;
      if (px < 0 || px >= W) continue;
      const int64_t p = static_cast<int64_t>(py) * W + px;
      Vec3 np;
      const float zp = denoise_load_guide(guide, p, np);
      if (!(zp > 0.0f)) continue;
      const float ls = denoise_log_spatial(P, i, j);
      const float w = (i == 0 && j == 0)
                          ? expf(ls)
                          : bilateral_weight(P, ls, zp, slope[2 * p], slope[2 * p + 1], np, zq, nq,
                                             static_cast<float>(i * s), static_cast<float>(j * s));
      const float* u_p = u + C * p;
      IRGS_DENOISE_UNROLL
      for (int c = 0; c < kMaxC; ++c)
        if (c < C) acc[c] += w * u_p[c];
    }
  }
  IRGS_DENOISE_UNROLL
  for (int c = 0; c < kMaxC; ++c)
    if (c < C) dst_q[c] = acc[c];
}

// The channel bounds the launchers instantiate: 3 (one RGB signal), 8 and DENOISE_MAX_CHANNELS.
// Returns the smallest one >= C (C in [1, DENOISE_MAX_CHANNELS]).
inline int denoise_channel_bound(int C) { return C <= 3 ? 3 : (C <= 8 ? 8 : DENOISE_MAX_CHANNELS); }

}  // namespace irgspp
