// Fused SSIM (Wang et al. 2004, the 3DGS loss): the per-pixel formula and its partials, shared by
// the CPU and CUDA kernels. Twin of irgspp.train.losses._SsimMean (torch ops).
//
// With the five Gaussian-filtered moments mx = G*x, my = G*y, fxx = G*x², fyy = G*y², fxy = G*xy
// (zero padding, separable window applied rows first, taps in order):
//   S = (2 mx my + C1)(2 (fxy - mx my) + C2) / ((mx² + my² + C1)(fxx - mx² + fyy - my² + C2)).
// Backward, for an upstream weight g per pixel: the partials of S with respect to the filtered maps
// (dS/dmx, dS/dmy, dS/dfxx = dS/dfyy, dS/dfxy), filtered once more (the zero-padded symmetric filter
// is its own adjoint), then grad_x = G*dmx + 2 x G*dfxx + y G*dfxy (and the same with x, y swapped).
#pragma once

#include <cstdint>

#include "irgspp/common.h"

namespace irgspp {

// Largest window radius the kernels hold (window 2r + 1 ≤ 15); 3DGS uses 11 (r = 5).
constexpr int kSsimMaxRadius = 7;
constexpr float kSsimC1 = 0.01f * 0.01f;
constexpr float kSsimC2 = 0.03f * 0.03f;

struct SsimWindow {
  int radius;
  float w[2 * kSsimMaxRadius + 1];  // normalised 1-D Gaussian, w[k] for offset k - radius
};

// S and its partials at one pixel from the five filtered moments. The denominators are at least
// C1 > 0 and C2 > 0 whenever the moments are exact (variances ≥ 0); rounding can push a variance a
// little below zero, which only matters when fxx + fyy ≈ mx² + my² ≫ C2, and then d stays near C2.
struct SsimPixel {
  float s, dmx, dmy, dff, dfxy;  // dff = dS/dfxx = dS/dfyy
};

IRGS_HD SsimPixel ssim_pixel(float mx, float my, float fxx, float fyy, float fxy) {
  const float a = 2.f * mx * my + kSsimC1;
  const float b = 2.f * (fxy - mx * my) + kSsimC2;
  const float c = mx * mx + my * my + kSsimC1;
  const float d = (fxx - mx * mx) + (fyy - my * my) + kSsimC2;
  const float inv = 1.f / (c * d);
  SsimPixel p;
  p.s = a * b * inv;
  const float ga = b * inv, gb = a * inv;  // dS/dA, dS/dB
  const float gc = -p.s / c, gd = -p.s / d;  // dS/dC, dS/dD
  const float gab = 2.f * (ga - gb), gcd = 2.f * (gc - gd);
  p.dmx = my * gab + mx * gcd;
  p.dmy = mx * gab + my * gcd;
  p.dff = gd;
  p.dfxy = 2.f * gb;
  return p;
}

// Writes S and the partials of pixel i (parts: [nparts, plane] in the order dmx, dff, dfxy, dmy).
IRGS_HD void ssim_store(const SsimPixel& p, int64_t i, int64_t plane, int nparts, float* s, float* parts) {
  s[i] = p.s;
  if (nparts == 0) return;
  parts[i] = p.dmx;
  parts[plane + i] = p.dff;
  parts[2 * plane + i] = p.dfxy;
  if (nparts == 4) parts[3 * plane + i] = p.dmy;
}

}  // namespace irgspp
