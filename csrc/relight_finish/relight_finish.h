// Fused per-pixel glue of irgspp.render.finish for denoise_mode="split" (twin of the torch path
// _denoise_layers + irgspp.denoise.denoise_layers' packing / unpacking + finish's compositing):
//
//   pack:   the three split layers of a shaded pixel (exposure e applied)
//             x0 = e·diffuse                          f0 = (1 - metallic)·albedo
//             x1 = e·direct - e·direct_diffuse        f1 = specular_albedo·specular_prefiltered
//             x2 = e·indirect - (e·diffuse - e·direct_diffuse)    f2 = specular_albedo
//           each demodulated as a normalised convolution: f ← max(f, 0), conf = mean_c(f),
//           f̃ = max(f, DENOISE_ALBEDO_EPS·conf), packed = (conf·x/f̃, conf) (0 where conf ≤ 0);
//           12 channels per pixel, the layout denoise_layers hands the filter.
//   unpack: per layer f̃·num/den where conf > 0 and den > 0, else x; summed; background pixels of
//           the guide (guide[3] ≤ 0) get Σx; then finish's radiance (0 off the mask) and image
//           (alpha·radiance + (1 - alpha)·background on the mask, background elsewhere).
//
// The operations and their order are the torch path's, so on the CPU (no FMA contraction) the
// results are bit for bit the same; the products that feed a sum use explicitly rounded
// operations on the GPU too. NaN propagates as in torch (clamp / maximum keep NaN).
#pragma once

#include <cstdint>

#include "irgspp/common.h"
#include "irgspp/constants.h"
#include "irgspp/raytri.h"

namespace irgspp {

constexpr int RELIGHT_FINISH_LAYERS = 3;
constexpr int RELIGHT_FINISH_PACKED = 4 * RELIGHT_FINISH_LAYERS;  // channels of the packed buffer

struct RelightFinishIn {
  const float* direct;          // [P,3]
  const float* indirect;        // [P,3]
  const float* diffuse;         // [P,3]
  const float* direct_diffuse;  // [P,3]
  const float* spec_albedo;     // [P,3]
  const float* spec_pref;       // [P,3]
  const float* albedo;          // [P,3]
  const float* metallic;        // [P]
  float exposure;
  int64_t P;
};

// torch.clamp(min=0) and torch.maximum: NaN in, NaN out.
IRGS_HD float fin_clamp0(float v) { return v < 0.0f ? 0.0f : v; }
IRGS_HD float fin_maximum(float a, float b) {
  if (a != a) return a;
  if (b != b) return b;
  return a > b ? a : b;
}

// The three layers (x, f) of pixel p, exposure applied, before demodulation.
IRGS_HD void fin_layers(const RelightFinishIn& in, int64_t p, float x[RELIGHT_FINISH_LAYERS][3],
                        float f[RELIGHT_FINISH_LAYERS][3]) {
  const float e = in.exposure;
  const float one_m = 1.0f - in.metallic[p];
  for (int c = 0; c < 3; ++c) {
    const int64_t i = 3 * p + c;
    const float diff = in.diffuse[i] * e, dd = in.direct_diffuse[i] * e;
    const float dir = in.direct[i] * e, ind = in.indirect[i] * e;
    const float sa = in.spec_albedo[i];
    x[0][c] = diff;
    f[0][c] = one_m * in.albedo[i];
    x[1][c] = dir - dd;
    f[1][c] = sa * in.spec_pref[i];
    x[2][c] = ind - (diff - dd);
    f[2][c] = sa;
  }
}

// Demodulation of one layer: f̃ (written to ft), conf, valid (conf > 0).
IRGS_HD void fin_demod(const float f_in[3], float ft[3], float* conf_out, bool* valid_out) {
  float f[3];
  for (int c = 0; c < 3; ++c) f[c] = fin_clamp0(f_in[c]);
  const float conf = ((f[0] + f[1]) + f[2]) / 3.0f;  // torch's mean over a last dim of 3 (CPU)
  const float floor = DENOISE_ALBEDO_EPS * conf;
  for (int c = 0; c < 3; ++c) ft[c] = fin_maximum(f[c], floor);
  *conf_out = conf;
  *valid_out = conf > 0.0f;
}

IRGS_HD void relight_finish_pack_pixel(const RelightFinishIn& in, int64_t p, float* packed) {
  float x[RELIGHT_FINISH_LAYERS][3], f[RELIGHT_FINISH_LAYERS][3];
  fin_layers(in, p, x, f);
  float* out = packed + RELIGHT_FINISH_PACKED * p;
  for (int l = 0; l < RELIGHT_FINISH_LAYERS; ++l) {
    float ft[3], conf;
    bool valid;
    fin_demod(f[l], ft, &conf, &valid);
    for (int c = 0; c < 3; ++c) {
      const float ratio = valid ? x[l][c] / ft[c] : 0.0f;
      out[4 * l + c] = conf * ratio;
    }
    out[4 * l + 3] = conf;
  }
}

struct RelightFinishOut {
  const float* filtered;    // [P,12] the filter's output of the packed buffer
  const float* guide;       // [P,4] denoise_guides' guide (channel 3 > 0: a filtered pixel)
  const uint8_t* mask;      // [P] the G-buffer's mask
  const float* alpha;       // [P]
  const float* background;  // [P,3]
  float* radiance;          // [P,3]
  float* image;             // [P,3]
};

IRGS_HD void relight_finish_unpack_pixel(const RelightFinishIn& in, const RelightFinishOut& o, int64_t p) {
  float x[RELIGHT_FINISH_LAYERS][3], f[RELIGHT_FINISH_LAYERS][3];
  fin_layers(in, p, x, f);
  const float* y = o.filtered + RELIGHT_FINISH_PACKED * p;
  float out[3], total[3];
  for (int l = 0; l < RELIGHT_FINISH_LAYERS; ++l) {
    float ft[3], conf;
    bool valid;
    fin_demod(f[l], ft, &conf, &valid);
    const float den = y[4 * l + 3];
    const bool ok = valid && den > 0.0f;
    for (int c = 0; c < 3; ++c) {
      const float part = ok ? rt_mul(ft[c], y[4 * l + c]) / den : x[l][c];
      out[c] = l == 0 ? part : rt_add(out[c], part);
      total[c] = l == 0 ? x[l][c] : rt_add(total[c], x[l][c]);
    }
  }
  const bool filtered = o.guide[4 * p + 3] > 0.0f;
  const bool fg = o.mask[p] != 0;
  const float a = o.alpha[p];
  for (int c = 0; c < 3; ++c) {
    const float r = fg ? (filtered ? out[c] : total[c]) : 0.0f;
    const float bg = o.background[3 * p + c];
    o.radiance[3 * p + c] = r;
    o.image[3 * p + c] = fg ? rt_add(rt_mul(a, r), rt_mul(1.0f - a, bg)) : bg;
  }
}

void relight_finish_pack_cpu(const RelightFinishIn& in, float* packed);
void relight_finish_unpack_cpu(const RelightFinishIn& in, const RelightFinishOut& o);
#ifdef IRGSPP_WITH_CUDA
void relight_finish_pack_cuda(const RelightFinishIn& in, float* packed, void* stream);
void relight_finish_unpack_cuda(const RelightFinishIn& in, const RelightFinishOut& o, void* stream);
#endif

}  // namespace irgspp
