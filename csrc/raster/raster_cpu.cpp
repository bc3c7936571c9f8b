// CPU 2DGS rasterizer: the same per-splat and per-pixel math as the CUDA kernels
// (irgspp/raster_math.h) over the same per-tile sorted lists, OpenMP over splats / tiles.
#include <vector>

#include "irgspp/raster_math.h"
#include "raster.h"

namespace irgspp {

void raster_preprocess_cpu(const RasterDims& d, const float* means, const float* quats, const float* scales,
                           const float* opac, const float* sh, const float* viewmats, const float* Ks,
                           const float* campos, float* H, float* c2, float* depth, int* rect, float* rgb,
                           float* normal, float* means2d, bool* visible) {
  const int64_t total = d.C * d.N;
#pragma omp parallel for schedule(static)
  for (int64_t ci = 0; ci < total; ++ci) {
    const int64_t c = ci / d.N, i = ci % d.N;
    splat_preprocess(means + 3 * i, quats + 4 * i, scales + 2 * i, opac[i], viewmats + 16 * c, Ks + 9 * c, d.width,
                     d.height, d.near, d.far, H + RASTER_H * ci, c2 + 2 * ci, depth + ci, rect + 4 * ci);
    splat_color_normal(means + 3 * i, quats + 4 * i, sh + int64_t(3) * d.K * i, d.degree, campos + 3 * c,
                       rgb + 3 * ci, normal + 3 * ci);
    splat_screen_meta(H + RASTER_H * ci, rect + 4 * ci, means2d + 2 * ci, visible + ci);
  }
}

void raster_preprocess_bwd_cpu(const RasterDims& d, const float* means, const float* quats, const float* scales,
                               const float* sh, const float* viewmats, const float* Ks, const float* campos,
                               const int* rect, const float* gH, const float* gc2, const float* grgb,
                               const float* gnormal, float* gmeans, float* gquats, float* gscales, float* gsh) {
#pragma omp parallel for schedule(static)
  for (int64_t i = 0; i < d.N; ++i) {
    float gm[3] = {0.f, 0.f, 0.f}, gq[4] = {0.f, 0.f, 0.f, 0.f}, gs[2] = {0.f, 0.f};
    float* gshi = gsh + int64_t(3) * d.K * i;
    for (int64_t c = 0; c < d.C; ++c) {
      const int64_t ci = c * d.N + i;
      const int* r = rect + 4 * ci;
      if (!(r[0] < r[2] && r[1] < r[3])) continue;  // culled: no gradient
      splat_backward(means + 3 * i, quats + 4 * i, scales + 2 * i, sh + int64_t(3) * d.K * i, d.degree,
                     viewmats + 16 * c, Ks + 9 * c, campos + 3 * c, gH ? gH + RASTER_H * ci : nullptr,
                     gc2 ? gc2 + 2 * ci : nullptr, grgb ? grgb + 3 * ci : nullptr,
                     gnormal ? gnormal + 3 * ci : nullptr, gm, gq, gs, gshi);
    }
    for (int k = 0; k < 3; ++k) gmeans[3 * i + k] = gm[k];
    for (int k = 0; k < 4; ++k) gquats[4 * i + k] = gq[k];
    for (int k = 0; k < 2; ++k) gscales[2 * i + k] = gs[k];
  }
}

void raster_render_cpu(const RenderDims& d, const int* tile_start, const int* ids, const float* H, const float* c2,
                       const float* opac, const int* rect, const float* ch, float* acc, float* aux, float* t_final,
                       int* last, int* median) {
  const int64_t ntiles = d.C * d.tiles_x * d.tiles_y;
#pragma omp parallel for schedule(dynamic, 1)
  for (int64_t t = 0; t < ntiles; ++t) {
    const int64_t c = t / (d.tiles_x * d.tiles_y);
    const int ty = static_cast<int>((t / d.tiles_x) % d.tiles_y), tx = static_cast<int>(t % d.tiles_x);
    const int start = tile_start[t], end = tile_start[t + 1];
    for (int y = ty * RASTER_TILE; y < (ty + 1) * RASTER_TILE && y < d.height; ++y) {
      for (int x = tx * RASTER_TILE; x < (tx + 1) * RASTER_TILE && x < d.width; ++x) {
        const int64_t pix = (c * d.height + y) * d.width + x;
        float* a = acc + pix * d.D;
        for (int k = 0; k < d.D; ++k) a[k] = 0.0f;
        PixelState s;
        pixel_state_init(s, start);
        for (int pos = start; pos < end && !s.done; ++pos) {
          const int64_t g = ids[pos];
          const int64_t o_i = g % d.N;
          const float w = pixel_forward_step(H + RASTER_H * g, c2[2 * g], c2[2 * g + 1], opac[o_i], rect + 4 * g, x,
                                             y, d.near, d.far, d.lowpass, pos, s);
          if (w == 0.0f) continue;
          const float* v = ch + g * d.D;
          for (int k = 0; k < d.D; ++k) a[k] += w * v[k];
        }
        float* x5 = aux + pix * RASTER_AUX;
        x5[0] = 1.0f - s.T, x5[1] = s.z, x5[2] = s.m1, x5[3] = s.m2, x5[4] = s.median;
        t_final[pix] = s.T;
        last[pix] = s.last;
        median[pix] = s.med;
      }
    }
  }
}

namespace {
inline void atomic_add(float* p, float v) {
#pragma omp atomic
  *p += v;
}
}  // namespace

void raster_render_bwd_cpu(const RenderDims& d, const int* tile_start, const int* ids, const float* H,
                           const float* c2, const float* opac, const int* rect, const float* ch,
                           const float* t_final, const int* last, const int* median, const float* g_acc,
                           const float* g_aux, float* gH, float* gc2, float* gopac, float* gch) {
  const int64_t ntiles = d.C * d.tiles_x * d.tiles_y;
#pragma omp parallel for schedule(dynamic, 1)
  for (int64_t t = 0; t < ntiles; ++t) {
    const int64_t c = t / (d.tiles_x * d.tiles_y);
    const int ty = static_cast<int>((t / d.tiles_x) % d.tiles_y), tx = static_cast<int>(t % d.tiles_x);
    const int start = tile_start[t];
    for (int y = ty * RASTER_TILE; y < (ty + 1) * RASTER_TILE && y < d.height; ++y) {
      for (int x = tx * RASTER_TILE; x < (tx + 1) * RASTER_TILE && x < d.width; ++x) {
        const int64_t pix = (c * d.height + y) * d.width + x;
        const float* ga = g_acc + pix * d.D;
        const float* gx = g_aux + pix * RASTER_AUX;
        float T = t_final[pix], acc_b = 0.0f;
        const int med = median[pix];
        for (int pos = last[pix] - 1; pos >= start; --pos) {
          const int64_t g = ids[pos];
          const int64_t o_i = g % d.N;
          const float* v = ch + g * d.D;
          float gdot = 0.0f;
          for (int k = 0; k < d.D; ++k) gdot += ga[k] * v[k];
          float lgH[RASTER_H] = {0.f, 0.f, 0.f, 0.f, 0.f, 0.f, 0.f, 0.f, 0.f}, lgc2[2] = {0.f, 0.f}, lgo = 0.f;
          const float w = pixel_backward_step(H + RASTER_H * g, c2[2 * g], c2[2 * g + 1], opac[o_i], rect + 4 * g,
                                              x, y, d.near, d.far, d.lowpass, pos == med, gdot, gx, T, acc_b, lgH, lgc2, &lgo);
          if (w == 0.0f) continue;
          if (gH)
            for (int k = 0; k < RASTER_H; ++k) atomic_add(gH + RASTER_H * g + k, lgH[k]);
          if (gc2) atomic_add(gc2 + 2 * g, lgc2[0]), atomic_add(gc2 + 2 * g + 1, lgc2[1]);
          if (gopac) atomic_add(gopac + o_i, lgo);
          if (gch)
            for (int k = 0; k < d.D; ++k) atomic_add(gch + g * d.D + k, ga[k] * w);
        }
      }
    }
  }
}

}  // namespace irgspp
