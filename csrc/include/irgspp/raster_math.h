// 2D Gaussian splatting rasterizer math shared by the CPU and CUDA kernels (twin of
// irgspp/raster/reference.py). Per (camera, splat): the 2DGS homogeneous transform H mapping
// splat-plane (u, v, 1) to image homogeneous coordinates, the low-pass centre, the pixel
// rectangle, SH colour and the camera-facing normal, with their backward. Per (pixel, splat): the
// exact ray-splat intersection (two planes), the Gaussian with low-pass fallback, and its backward.
#pragma once

#include <cmath>

#include "irgspp/common.h"
#include "irgspp/constants.h"
#include "irgspp/numerics.h"
#include "irgspp/sh.h"
#include "irgspp/splat.h"
#include "irgspp/vec.h"

namespace irgspp {

// Tile edge in pixels (irgspp.raster.TILE_SIZE, read from the build): 8 unless the build sets
// IRGSPP_RASTER_TILE (setup.py passes the environment variable of that name) to 16 or 32. A CUDA
// block is one tile, a thread per pixel, so the edge must give whole warps and at most 1024 threads.
// 8 rather than gsplat's 16: a pixel walks the list of every splat touching its tile, and fewer
// pixels per tile make those lists shorter. Measured on an H100 (150k splats at 200^2, 300k at
// 800^2, training profiles): forward 3.04 -> 1.45 and 1.03 -> 0.65 ms, backward 6.89 -> 3.54 and
// 2.22 -> 1.59 ms; binning 0.08 -> 0.09 ms (more pairs); on 2 CPU cores the demo trains in 36 s
// instead of 49 (benchmarks/results/logs/h100_2026-12-14_s12_tile*).
#ifndef IRGSPP_RASTER_TILE
#define IRGSPP_RASTER_TILE 8
#endif
constexpr int RASTER_TILE = IRGSPP_RASTER_TILE;
static_assert(RASTER_TILE == 8 || RASTER_TILE == 16 || RASTER_TILE == 32, "IRGSPP_RASTER_TILE must be 8, 16 or 32");
constexpr int RASTER_AUX = 5;     // aux channels: 1 - T, Σwz, Σwm, Σwm², median depth
constexpr int RASTER_H = 9;       // floats of H per splat (row-major 3x3, columns a, b, e)

IRGS_HD float depth_to_m(float z, float near, float far) { return far / (far - near) * (1.0f - near / z); }
// m and dm/dz from one reciprocal of z (the per-pair backward): m = f·(1 - near/z),
// dm/dz = f·near/z², f = far/(far - near) (loop invariant). m is within 2 ulp of depth_to_m.
IRGS_HD void depth_to_m_and_grad(float z, float near, float far, float& m, float& dm) {
  const float f = far / (far - near), iz = 1.0f / z;
  m = f * (1.0f - near * iz);
  dm = f * near * iz * iz;
}


// Columns a = K R t_u, b = K R t_v, e = K (R mean + t) of H for one camera; also the rotation.
IRGS_HD void splat_transform(const float* mean, const float* quat, const float* scale, const float* viewmat,
                             const float* K, float* a, float* b, float* e, Mat3& rot) {
  rot = quat_to_rotmat(quat[0], quat[1], quat[2], quat[3]);
  float tu[3], tv[3], pc[3];
  for (int i = 0; i < 3; ++i) {
    tu[i] = rot.m[i][0] * scale[0];
    tv[i] = rot.m[i][1] * scale[1];
  }
  for (int i = 0; i < 3; ++i) {
    float rtu = 0.f, rtv = 0.f, rm = viewmat[4 * i + 3];
    for (int j = 0; j < 3; ++j) {
      rtu += viewmat[4 * i + j] * tu[j];
      rtv += viewmat[4 * i + j] * tv[j];
      rm += viewmat[4 * i + j] * mean[j];
    }
    a[i] = rtu, b[i] = rtv, pc[i] = rm;
  }
  float ra[3], rb[3];
  for (int i = 0; i < 3; ++i) ra[i] = a[i], rb[i] = b[i];
  for (int i = 0; i < 3; ++i) {
    a[i] = K[3 * i] * ra[0] + K[3 * i + 1] * ra[1] + K[3 * i + 2] * ra[2];
    b[i] = K[3 * i] * rb[0] + K[3 * i + 1] * rb[1] + K[3 * i + 2] * rb[2];
    e[i] = K[3 * i] * pc[0] + K[3 * i + 1] * pc[1] + K[3 * i + 2] * pc[2];
  }
}

// Forward preprocess of one splat for one camera. Writes H[9], c2[2], depth, rect[4] (pixel
// x0, y0, x1, y1; all zero when culled) and returns whether the splat is visible.
IRGS_HD bool splat_preprocess(const float* mean, const float* quat, const float* scale, float opacity,
                              const float* viewmat, const float* K, int width, int height, float near,
                              float far, float* H, float* c2, float* depth_out, int* rect) {
  float a[3], b[3], e[3];
  Mat3 rot;
  splat_transform(mean, quat, scale, viewmat, K, a, b, e, rot);
  for (int i = 0; i < 3; ++i) H[3 * i] = a[i], H[3 * i + 1] = b[i], H[3 * i + 2] = e[i];
  const float depth = e[2];
  *depth_out = depth;
  rect[0] = rect[1] = rect[2] = rect[3] = 0;
  c2[0] = c2[1] = 0.0f;
  const float r = splat_cutoff_radius(opacity);
  const float big_r = fmaxf(r, 1.0f);
  const float zspread = sqrtf(a[2] * a[2] + b[2] * b[2]);
  // The whole disc of radius max(r, 1) must be in front of the camera: then its image is a
  // bounded ellipse (c22 < 0) and every hit inside it has positive depth.
  if (!(opacity > SPLAT_MIN_ALPHA && depth > near && depth < far && depth - big_r * zspread > 0.0f)) return false;
  const float c02 = a[0] * a[2] + b[0] * b[2] - e[0] * e[2];
  const float c12 = a[1] * a[2] + b[1] * b[2] - e[1] * e[2];
  const float c22 = a[2] * a[2] + b[2] * b[2] - e[2] * e[2];
  c2[0] = c02 / c22;
  c2[1] = c12 / c22;
  const float r2 = r * r;
  const float p22 = r2 * (a[2] * a[2] + b[2] * b[2]) - e[2] * e[2];
  const float rl = r / sqrtf(SPLAT_LOWPASS_INV_SQ);
  int lohi[4];
  for (int k = 0; k < 2; ++k) {
    const float pk2 = r2 * (a[k] * a[2] + b[k] * b[2]) - e[k] * e[2];
    // disc = P_k2² - P_kk P_22 written without cancellation (a Lorentzian cross product).
    const float w0 = b[k] * e[2] - e[k] * b[2];
    const float w1 = e[k] * a[2] - a[k] * e[2];
    const float w2 = a[k] * b[2] - b[k] * a[2];
    const float disc = r2 * fmaxf(w0 * w0 + w1 * w1 - r2 * w2 * w2, 0.0f);
    const float centre = pk2 / p22;
    const float half = sqrtf(disc) / (-p22);
    float lo = fminf(centre - half, c2[k] - rl);
    float hi = fmaxf(centre + half, c2[k] + rl);
    const float size = static_cast<float>(k == 0 ? width : height);
    if (!(lo == lo)) lo = size + 1.0f;  // NaN: empty
    if (!(hi == hi)) hi = -1.0f;
    lo = fminf(fmaxf(lo, -1.0f), size + 1.0f);
    hi = fminf(fmaxf(hi, -1.0f), size + 1.0f);
    const int isize = k == 0 ? width : height;
    int l = static_cast<int>(ceilf(lo - 0.5f));
    int h = static_cast<int>(floorf(hi - 0.5f)) + 1;
    l = l < 0 ? 0 : (l > isize ? isize : l);
    h = h < 0 ? 0 : (h > isize ? isize : h);
    lohi[2 * k] = l, lohi[2 * k + 1] = h;
  }
  if (!(lohi[0] < lohi[1] && lohi[2] < lohi[3])) return false;
  rect[0] = lohi[0], rect[1] = lohi[2], rect[2] = lohi[1], rect[3] = lohi[3];
  return true;
}

// Projected centre (H[2]/H[8], H[5]/H[8]) in pixels, 0 where not finite, and whether the splat's
// rectangle is non-empty (it survived culling and touches the image).
IRGS_HD void splat_screen_meta(const float* H, const int* rect, float* means2d, bool* visible) {
  const float mx = H[2] / H[8], my = H[5] / H[8];
  means2d[0] = mx - mx == 0.0f ? mx : 0.0f;  // x - x is NaN exactly for NaN and +-inf
  means2d[1] = my - my == 0.0f ? my : 0.0f;
  *visible = rect[0] < rect[2] && rect[1] < rect[3];
}

// SH colour (3DGS: max(eval + 0.5, 0), direction camera centre -> mean) and the world normal
// flipped to face the camera. campos: camera centre [3].
IRGS_HD void splat_color_normal(const float* mean, const float* quat, const float* sh, int degree,
                                const float* campos, float* rgb, float* normal) {
  const Vec3 d = make_vec3(mean[0] - campos[0], mean[1] - campos[1], mean[2] - campos[2]);
  const Vec3 dir = safe_normalize(d);
  const Vec3 c = eval_sh(degree, sh, dir);
  rgb[0] = fmaxf(c.x + SH_OFFSET, 0.0f);
  rgb[1] = fmaxf(c.y + SH_OFFSET, 0.0f);
  rgb[2] = fmaxf(c.z + SH_OFFSET, 0.0f);
  const Mat3 rot = quat_to_rotmat(quat[0], quat[1], quat[2], quat[3]);
  Vec3 n = mat3_col(rot, 2);
  if (dot(n, d) > 0.0f) n = -n;  // n·(campos - mean) < 0: faces away
  normal[0] = n.x, normal[1] = n.y, normal[2] = n.z;
}

// d/dq of R(q̂) for unit q̂ given gR, then through the normalisation q̂ = q/|q|.
IRGS_HD void quat_backward(const float* quat, const Mat3& gR, float* gq) {
  float w = quat[0], x = quat[1], y = quat[2], z = quat[3];
  const float n2 = w * w + x * x + y * y + z * z;
  gq[0] = gq[1] = gq[2] = gq[3] = 0.0f;
  if (!(n2 > NORMALIZE_EPS2)) return;  // identity fallback: constant
  const float inv = 1.0f / sqrtf(n2);
  w *= inv, x *= inv, y *= inv, z *= inv;
  const auto& g = gR.m;
  const float gw = 2.f * (-z * g[0][1] + y * g[0][2] + z * g[1][0] - x * g[1][2] - y * g[2][0] + x * g[2][1]);
  const float gx = 2.f * (y * g[0][1] + z * g[0][2] + y * g[1][0] - 2.f * x * g[1][1] - w * g[1][2] + z * g[2][0] +
                          w * g[2][1] - 2.f * x * g[2][2]);
  const float gy = 2.f * (-2.f * y * g[0][0] + x * g[0][1] + w * g[0][2] + x * g[1][0] + z * g[1][2] -
                          w * g[2][0] + z * g[2][1] - 2.f * y * g[2][2]);
  const float gz = 2.f * (-2.f * z * g[0][0] - w * g[0][1] + x * g[0][2] + w * g[1][0] - 2.f * z * g[1][1] +
                          y * g[1][2] + x * g[2][0] + y * g[2][1]);
  const float dp = w * gw + x * gx + y * gy + z * gz;
  gq[0] = (gw - w * dp) * inv;
  gq[1] = (gx - x * dp) * inv;
  gq[2] = (gy - y * dp) * inv;
  gq[3] = (gz - z * dp) * inv;
}

// SH colour backward for one splat: gsh[3k + c] += b_k(dir)·gc[c] and returns d(Σ_c gc[c]·colour_c)/d dir.
template <int DEG>
IRGS_HD Vec3 sh_color_backward(const float* sh, Vec3 dir, const float* gc, float* gsh) {
  constexpr int nk = (DEG + 1) * (DEG + 1);
  float bas[16], bx[16], by[16], bz[16];
  sh_basis(DEG, dir, bas);
  sh_basis_grad(DEG, dir, bx, by, bz);
  Vec3 gdir = make_vec3(0.f, 0.f, 0.f);
#if defined(__CUDA_ARCH__)
#pragma unroll
#endif
  for (int k = 0; k < nk; ++k) {
    gsh[3 * k] += bas[k] * gc[0];
    gsh[3 * k + 1] += bas[k] * gc[1];
    gsh[3 * k + 2] += bas[k] * gc[2];
    const float s = sh[3 * k] * gc[0] + sh[3 * k + 1] * gc[1] + sh[3 * k + 2] * gc[2];
    gdir += make_vec3(bx[k], by[k], bz[k]) * s;
  }
  return gdir;
}

// Backward of splat_preprocess (through H and c2) and splat_color_normal for one camera.
// Adds to gmean[3], gquat[4], gscale[2] and writes gsh[K*3] += for the first (degree+1)^2 rows.
// gH: [9], gc2: [2], grgb: [3], gnormal: [3] (any may be null).
IRGS_HD void splat_backward(const float* mean, const float* quat, const float* scale, const float* sh,
                            int degree, const float* viewmat, const float* K, const float* campos,
                            const float* gH, const float* gc2, const float* grgb, const float* gnormal,
                            float* gmean, float* gquat, float* gscale, float* gsh) {
  float a[3], b[3], e[3];
  Mat3 rot;
  splat_transform(mean, quat, scale, viewmat, K, a, b, e, rot);
  float ga[3] = {0.f, 0.f, 0.f}, gb[3] = {0.f, 0.f, 0.f}, ge[3] = {0.f, 0.f, 0.f};
  if (gH)
    for (int i = 0; i < 3; ++i) ga[i] = gH[3 * i], gb[i] = gH[3 * i + 1], ge[i] = gH[3 * i + 2];
  if (gc2) {
    const float c02 = a[0] * a[2] + b[0] * b[2] - e[0] * e[2];
    const float c12 = a[1] * a[2] + b[1] * b[2] - e[1] * e[2];
    const float c22 = a[2] * a[2] + b[2] * b[2] - e[2] * e[2];
    const float g02 = gc2[0] / c22, g12 = gc2[1] / c22;
    const float g22 = -(gc2[0] * c02 + gc2[1] * c12) / (c22 * c22);
    ga[0] += g02 * a[2], ga[2] += g02 * a[0], gb[0] += g02 * b[2], gb[2] += g02 * b[0];
    ge[0] -= g02 * e[2], ge[2] -= g02 * e[0];
    ga[1] += g12 * a[2], ga[2] += g12 * a[1], gb[1] += g12 * b[2], gb[2] += g12 * b[1];
    ge[1] -= g12 * e[2], ge[2] -= g12 * e[1];
    ga[2] += 2.f * g22 * a[2], gb[2] += 2.f * g22 * b[2], ge[2] -= 2.f * g22 * e[2];
  }
  // a = K R t_u: g(R t_u) = K^T ga, g t_u = R^T K^T ga; likewise b and e (e = K (R mean + t)).
  float kga[3], kgb[3], kge[3];
  for (int j = 0; j < 3; ++j) {
    kga[j] = K[j] * ga[0] + K[3 + j] * ga[1] + K[6 + j] * ga[2];
    kgb[j] = K[j] * gb[0] + K[3 + j] * gb[1] + K[6 + j] * gb[2];
    kge[j] = K[j] * ge[0] + K[3 + j] * ge[1] + K[6 + j] * ge[2];
  }
  float gtu[3], gtv[3];
  for (int j = 0; j < 3; ++j) {
    gtu[j] = viewmat[j] * kga[0] + viewmat[4 + j] * kga[1] + viewmat[8 + j] * kga[2];
    gtv[j] = viewmat[j] * kgb[0] + viewmat[4 + j] * kgb[1] + viewmat[8 + j] * kgb[2];
    gmean[j] += viewmat[j] * kge[0] + viewmat[4 + j] * kge[1] + viewmat[8 + j] * kge[2];
  }
  Mat3 gR;
  for (int i = 0; i < 3; ++i) {
    gR.m[i][0] = gtu[i] * scale[0];
    gR.m[i][1] = gtv[i] * scale[1];
    gR.m[i][2] = 0.0f;
  }
  gscale[0] += gtu[0] * rot.m[0][0] + gtu[1] * rot.m[1][0] + gtu[2] * rot.m[2][0];
  gscale[1] += gtv[0] * rot.m[0][1] + gtv[1] * rot.m[1][1] + gtv[2] * rot.m[2][1];
  const Vec3 d = make_vec3(mean[0] - campos[0], mean[1] - campos[1], mean[2] - campos[2]);
  if (gnormal) {
    const float sgn = dot(mat3_col(rot, 2), d) > 0.0f ? -1.0f : 1.0f;
    for (int i = 0; i < 3; ++i) gR.m[i][2] = sgn * gnormal[i];
  }
  float gq[4];
  quat_backward(quat, gR, gq);
  for (int i = 0; i < 4; ++i) gquat[i] += gq[i];
  if (grgb) {
    const float n2 = length2(d);
    const Vec3 dir = safe_normalize(d);
    const Vec3 c = eval_sh(degree, sh, dir);
    const float gc[3] = {c.x + SH_OFFSET > 0.f ? grgb[0] : 0.f, c.y + SH_OFFSET > 0.f ? grgb[1] : 0.f,
                         c.z + SH_OFFSET > 0.f ? grgb[2] : 0.f};
    Vec3 gdir;
    switch (degree) {  // a compile-time degree keeps the basis arrays in registers on the GPU
      case 0: gdir = sh_color_backward<0>(sh, dir, gc, gsh); break;
      case 1: gdir = sh_color_backward<1>(sh, dir, gc, gsh); break;
      case 2: gdir = sh_color_backward<2>(sh, dir, gc, gsh); break;
      default: gdir = sh_color_backward<3>(sh, dir, gc, gsh); break;
    }
    if (n2 > NORMALIZE_EPS2) {
      const float inv = 1.0f / sqrtf(n2);
      const Vec3 gd = (gdir - dir * dot(dir, gdir)) * inv;
      gmean[0] += gd.x, gmean[1] += gd.y, gmean[2] += gd.z;
    }
  }
}

// ---- per pixel -------------------------------------------------------------------------------

struct PixelHit {
  float G, z, u, v;
  float l1[3], l2[3], inv_s2;
  float dx, dy;
  bool use3d;
  bool weighted;  // the low-pass term carries an area weight k < 1 (RASTER_LOWPASS_AREA)
};

// Area weight of the low-pass term: k = min(1, LP·|det H| / z³), the splat's 1-sigma ellipse area
// on screen (|det J| at its centre, J = d(pixel)/d(u,v) = det H / w³ for a homography) over the
// low-pass Gaussian's (1 / LP): the low-pass term then carries no more opacity mass than the
// splat itself, so sub-pixel and edge-on splats no longer widen silhouettes (with k = 1, as 2DGS,
// a dense surface of small splats renders 1-1.6 px larger than its mask). Returns k and det H.
IRGS_HD float lowpass_weight(const float* H, float& det) {
  det = H[0] * (H[4] * H[8] - H[5] * H[7]) - H[1] * (H[3] * H[8] - H[5] * H[6]) +
        H[2] * (H[3] * H[7] - H[4] * H[6]);
  const float z = H[8];
  const float k = SPLAT_LOWPASS_INV_SQ * fabsf(det) / (z * z * z);
  return k < 1.0f ? k : 1.0f;  // NaN (z = 0) -> 1: the 2DGS term
}

// Evaluate one splat (H[9], low-pass centre c2) at pixel centre (px, py). 2DGS: the hit (u, v) is
// the intersection of the planes {x·h_z = h_x} and {y·h_z = h_y} in splat coordinates; the
// Gaussian is max(exp(-(u²+v²)/2), k·exp(-LP·|p - c2|²/2)) with k = 1 (RASTER_LOWPASS_MAX, 2DGS:
// the smaller exponent) or k = lowpass_weight(H) (RASTER_LOWPASS_AREA), and the depth is the
// hit's camera z, or the centre depth when the low-pass term wins (2DGS).
IRGS_HD void pixel_eval(const float* H, float c2x, float c2y, float px, float py, int lowpass, PixelHit& h) {
  for (int j = 0; j < 3; ++j) {
    h.l1[j] = H[j] - px * H[6 + j];
    h.l2[j] = H[3 + j] - py * H[6 + j];
  }
  const float s0 = h.l1[1] * h.l2[2] - h.l1[2] * h.l2[1];
  const float s1 = h.l1[2] * h.l2[0] - h.l1[0] * h.l2[2];
  const float s2 = h.l1[0] * h.l2[1] - h.l1[1] * h.l2[0];
  h.dx = px - c2x;
  h.dy = py - c2y;
  const float rho2d = SPLAT_LOWPASS_INV_SQ * (h.dx * h.dx + h.dy * h.dy);
  h.use3d = false;
  h.weighted = false;
  h.u = h.v = 0.0f;
  float k = 1.0f, g2 = -1.0f;  // g2: exp(-rho2d/2) once computed
  bool have_k = false;
  if (s2 != 0.0f) {
    // One reciprocal for u, v and the backward (an IEEE division costs several times a multiply
    // on the GPU). |s2| below ~1e-38 gives inv = inf and u, v = inf or NaN: rho3d <= rho2d is
    // then false and the low-pass branch is taken, as for s2 = 0.
    const float inv = 1.0f / s2;
    const float u = s0 * inv, v = s1 * inv;
    const float rho3d = u * u + v * v;
    bool use3d = rho3d <= rho2d;
    // With the area weight k <= 1 the ray-splat term also wins where rho3d <= rho2d - 2 ln k
    // (only computed where the unweighted low-pass would win, and for a finite rho3d).
    if (lowpass == RASTER_LOWPASS_AREA && !use3d && rho3d - rho3d == 0.0f) {
      float det;
      k = lowpass_weight(H, det);
      have_k = true;
      g2 = expf(-0.5f * rho2d);
      use3d = expf(-0.5f * rho3d) >= k * g2;
    }
    if (use3d) {
      h.use3d = true;
      h.u = u, h.v = v, h.inv_s2 = inv;
      h.G = expf(-0.5f * rho3d);
      h.z = H[6] * u + H[7] * v + H[8];
      return;
    }
  }
  if (lowpass == RASTER_LOWPASS_AREA) {
    if (!have_k) {
      float det;
      k = lowpass_weight(H, det);
    }
    h.weighted = k < 1.0f;
  }
  h.G = k * (g2 >= 0.0f ? g2 : expf(-0.5f * rho2d));
  h.z = H[8];
}

// Backward of pixel_eval for upstream gG, gz: adds to gH[9] and gc2[2].
IRGS_HD void pixel_eval_backward(const float* H, float px, float py, const PixelHit& h, float gG, float gz,
                                 float* gH, float* gc2) {
  if (h.use3d) {
    const float gu = -h.G * h.u * gG + H[6] * gz;
    const float gv = -h.G * h.v * gG + H[7] * gz;
    gH[6] += h.u * gz, gH[7] += h.v * gz, gH[8] += gz;
    const float inv = h.inv_s2;
    const float gs[3] = {gu * inv, gv * inv, -(gu * h.u + gv * h.v) * inv};
    // s = l1 x l2: g l1 = l2 x gs, g l2 = gs x l1.
    const float g1[3] = {h.l2[1] * gs[2] - h.l2[2] * gs[1], h.l2[2] * gs[0] - h.l2[0] * gs[2],
                         h.l2[0] * gs[1] - h.l2[1] * gs[0]};
    const float g2[3] = {gs[1] * h.l1[2] - gs[2] * h.l1[1], gs[2] * h.l1[0] - gs[0] * h.l1[2],
                         gs[0] * h.l1[1] - gs[1] * h.l1[0]};
    for (int j = 0; j < 3; ++j) {
      gH[j] += g1[j];
      gH[3 + j] += g2[j];
      gH[6 + j] -= px * g1[j] + py * g2[j];
    }
  } else {
    const float k = gG * h.G * SPLAT_LOWPASS_INV_SQ;
    gc2[0] += k * h.dx;
    gc2[1] += k * h.dy;
    gH[8] += gz;
    if (h.weighted) {
      // G = k·g with k = LP·|det H|/z³ (z = H[8]): dG/dH = G·(cof(H)/det H - 3 e_8 / z).
      float det;
      lowpass_weight(H, det);
      const float c = gG * h.G / det;
      gH[0] += c * (H[4] * H[8] - H[5] * H[7]);
      gH[1] -= c * (H[3] * H[8] - H[5] * H[6]);
      gH[2] += c * (H[3] * H[7] - H[4] * H[6]);
      gH[3] -= c * (H[1] * H[8] - H[2] * H[7]);
      gH[4] += c * (H[0] * H[8] - H[2] * H[6]);
      gH[5] -= c * (H[0] * H[7] - H[1] * H[6]);
      gH[6] += c * (H[1] * H[5] - H[2] * H[4]);
      gH[7] -= c * (H[0] * H[5] - H[2] * H[3]);
      gH[8] += c * (H[0] * H[4] - H[1] * H[3]) - 3.0f * gG * h.G / H[8];
    }
  }
}

IRGS_HD bool rect_contains(const int* rect, int x, int y) {
  return x >= rect[0] && x < rect[2] && y >= rect[1] && y < rect[3];
}

// alpha of a hit: min(SPLAT_MAX_ALPHA, o·G); `clamped` tells whether the cap is active.
IRGS_HD float hit_alpha(float opacity, float G, bool& clamped) {
  const float a = opacity * G;
  clamped = a > SPLAT_MAX_ALPHA;
  return clamped ? SPLAT_MAX_ALPHA : a;
}

// alpha of the splat at pixel (x, y) (its hit in h), or 0 when the pixel is outside the splat's
// rectangle or alpha < SPLAT_MIN_ALPHA (skipped).
IRGS_HD float pixel_alpha(const float* H, float c2x, float c2y, float o, const int* rect, int x, int y, int lowpass,
                          PixelHit& h, bool& clamped) {
  clamped = false;
  if (!rect_contains(rect, x, y)) return 0.0f;
  pixel_eval(H, c2x, c2y, x + 0.5f, y + 0.5f, lowpass, h);
  const float alpha = hit_alpha(o, h.G, clamped);
  return alpha < SPLAT_MIN_ALPHA ? 0.0f : alpha;
}

// Per-pixel blending state (front to back).
struct PixelState {
  float T;            // transmittance before the next splat
  float z, m1, m2;    // Σ w z, Σ w m, Σ w m²
  float median;       // depth of the splat where T falls through SPLAT_MEDIAN_T
  int last;           // list position after the last contributing splat
  int med;            // list position of the median splat, -1 if none
  bool done;
};

IRGS_HD void pixel_state_init(PixelState& s, int start) {
  s.T = 1.0f, s.z = s.m1 = s.m2 = s.median = 0.0f, s.last = start, s.med = -1, s.done = false;
}

// One front-to-back step for the splat at list position `pos`. Returns the blending weight
// w = T·alpha (0 when skipped; sets s.done when T would drop below SPLAT_T_MIN, in which case the
// splat does not contribute, as in 3DGS/2DGS/gsplat). The caller adds w·v to its channels.
IRGS_HD float pixel_forward_step(const float* H, float c2x, float c2y, float o, const int* rect, int x, int y,
                                 float near, float far, int lowpass, int pos, PixelState& s) {
  PixelHit h;
  bool clamped;
  const float alpha = pixel_alpha(H, c2x, c2y, o, rect, x, y, lowpass, h, clamped);
  if (alpha == 0.0f) return 0.0f;
  const float test_t = s.T * (1.0f - alpha);
  if (test_t < SPLAT_T_MIN) {
    s.done = true;
    return 0.0f;
  }
  const float w = alpha * s.T;
  const float m = depth_to_m(h.z, near, far);
  s.z += w * h.z;
  s.m1 += w * m;
  s.m2 += w * m * m;
  if (s.T > SPLAT_MEDIAN_T) {
    s.median = h.z;
    s.med = pos;
  }
  s.T = test_t;
  s.last = pos + 1;
  return w;
}

// One back-to-front backward step (positions in decreasing order, from s.last - 1). T is the
// transmittance after this splat on entry and before it on exit; acc_b is the running
// Σ_{j>i} (w_j / T_{i+1}) (g·val_j) of the splats behind. gdot = Σ_k g_acc[k]·v_k for this
// splat's channels (computed by the caller, who also adds g_acc·w to the channel gradients).
// g_aux: upstream of (1-T, Σwz, Σwm, Σwm², median). Returns w (0 when the splat is skipped) and
// adds to gH[9], gc2[2], *go.
IRGS_HD float pixel_backward_step(const float* H, float c2x, float c2y, float o, const int* rect, int x, int y,
                                  float near, float far, int lowpass, bool is_median, float gdot,
                                  const float* g_aux, float& T, float& acc_b, float* gH, float* gc2, float* go) {
  PixelHit h;
  bool clamped;
  const float alpha = pixel_alpha(H, c2x, c2y, o, rect, x, y, lowpass, h, clamped);
  if (alpha == 0.0f) return 0.0f;
  const float px = x + 0.5f, py = y + 0.5f;
  T = T / (1.0f - alpha);
  const float w = alpha * T;
  float m, dm;
  depth_to_m_and_grad(h.z, near, far, m, dm);
  const float gval = gdot + g_aux[0] + g_aux[1] * h.z + g_aux[2] * m + g_aux[3] * m * m;
  const float galpha = T * (gval - acc_b);
  acc_b = alpha * gval + (1.0f - alpha) * acc_b;
  float gz = w * (g_aux[1] + (g_aux[2] + 2.0f * m * g_aux[3]) * dm);
  if (is_median) gz += g_aux[4];
  float gG = 0.0f;
  if (!clamped) {
    *go += galpha * h.G;
    gG = galpha * o;
  }
  pixel_eval_backward(H, px, py, h, gG, gz, gH, gc2);
  return w;
}

// The weight-only backward step (channel gradients alone): the same transmittance walk as
// pixel_backward_step (T after this splat on entry, before it on exit) returning w = alpha·T, or 0
// when the splat is skipped.
IRGS_HD float pixel_backward_weight(const float* H, float c2x, float c2y, float o, const int* rect, int x, int y,
                                    int lowpass, float& T) {
  PixelHit h;
  bool clamped;
  const float alpha = pixel_alpha(H, c2x, c2y, o, rect, x, y, lowpass, h, clamped);
  if (alpha == 0.0f) return 0.0f;
  T = T / (1.0f - alpha);
  return alpha * T;
}

}  // namespace irgspp
