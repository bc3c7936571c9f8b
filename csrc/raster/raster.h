// 2DGS rasterizer launchers (CPU and CUDA). Raw pointers, contiguous float32 / int32 buffers:
//   preprocess: means [N,3], quats [N,4], scales [N,2], opacities [N], sh [N,K,3], viewmats [C,4,4],
//     Ks [C,3,3], campos [C,3] -> H [C,N,9], c2 [C,N,2], depth [C,N], rect [C,N,4] (int32),
//     rgb [C,N,3], normal [C,N,3], means2d [C,N,2] (projected centres), visible [C,N] (bool).
//   render: per-tile sorted lists (tile_start [C*TY*TX+1], ids [M] flat camera*N+splat) ->
//     acc [C,H,W,D], aux [C,H,W,5], t_final [C,H,W], last [C,H,W] (end of the processed list,
//     absolute), median [C,H,W] (list position of the median-depth splat, -1 if none).
// Backward buffers have the shapes of the matching forward inputs; null means "not needed".
#pragma once

#include <cstdint>

namespace irgspp {

struct RasterDims {
  int64_t C, N;
  int K;          // SH coefficients per splat (rows of sh)
  int degree;     // active SH degree
  int width, height;
  float near, far;
};

struct RenderDims {
  int64_t C, N;
  int D;  // blended channels per splat
  int width, height, tiles_x, tiles_y;
  float near, far;
  int lowpass;  // RASTER_LOWPASS_MAX or RASTER_LOWPASS_AREA (constants.h)
};

void raster_preprocess_cpu(const RasterDims& d, const float* means, const float* quats, const float* scales,
                           const float* opac, const float* sh, const float* viewmats, const float* Ks,
                           const float* campos, float* H, float* c2, float* depth, int* rect, float* rgb,
                           float* normal, float* means2d, bool* visible);
void raster_preprocess_bwd_cpu(const RasterDims& d, const float* means, const float* quats, const float* scales,
                               const float* sh, const float* viewmats, const float* Ks, const float* campos,
                               const int* rect, const float* gH, const float* gc2, const float* grgb,
                               const float* gnormal, float* gmeans, float* gquats, float* gscales, float* gsh);
void raster_render_cpu(const RenderDims& d, const int* tile_start, const int* ids, const float* H, const float* c2,
                       const float* opac, const int* rect, const float* ch, float* acc, float* aux, float* t_final,
                       int* last, int* median);
void raster_render_bwd_cpu(const RenderDims& d, const int* tile_start, const int* ids, const float* H,
                           const float* c2, const float* opac, const int* rect, const float* ch,
                           const float* t_final, const int* last, const int* median, const float* g_acc,
                           const float* g_aux, float* gH, float* gc2, float* gopac, float* gch);

#ifdef IRGSPP_WITH_CUDA
void raster_preprocess_cuda(const RasterDims& d, const float* means, const float* quats, const float* scales,
                            const float* opac, const float* sh, const float* viewmats, const float* Ks,
                            const float* campos, float* H, float* c2, float* depth, int* rect, float* rgb,
                            float* normal, float* means2d, bool* visible, void* stream);
void raster_preprocess_bwd_cuda(const RasterDims& d, const float* means, const float* quats, const float* scales,
                                const float* sh, const float* viewmats, const float* Ks, const float* campos,
                                const int* rect, const float* gH, const float* gc2, const float* grgb,
                                const float* gnormal, float* gmeans, float* gquats, float* gscales, float* gsh,
                                void* stream);
void raster_render_cuda(const RenderDims& d, const int* tile_start, const int* ids, const float* H,
                        const float* c2, const float* opac, const int* rect, const float* ch, float* acc,
                        float* aux, float* t_final, int* last, int* median, void* stream);
void raster_render_bwd_cuda(const RenderDims& d, const int* tile_start, const int* ids, const float* H,
                            const float* c2, const float* opac, const int* rect, const float* ch,
                            const float* t_final, const int* last, const int* median, const float* g_acc,
                            const float* g_aux, float* gH, float* gc2, float* gopac, float* gch, void* stream);
#endif

}  // namespace irgspp
