// A/B harness: the rasterizer's CUDA launchers behind a C ABI (ctypes; no torch headers).
#include "raster_cuda.cu"

extern "C" void ab_render_fwd(long long C, long long N, int D, int W, int Hh, float near, float far,
                              const int* tile_start, const int* ids, const float* H, const float* c2,
                              const float* opac, const int* rect, const float* ch, float* acc, float* aux,
                              float* t_final, int* last, int* median) {
  using namespace irgspp;
  const int tx = (W + RASTER_TILE - 1) / RASTER_TILE, ty = (Hh + RASTER_TILE - 1) / RASTER_TILE;
  RenderDims d{C, N, D, W, Hh, tx, ty, near, far};
  raster_render_cuda(d, tile_start, ids, H, c2, opac, rect, ch, acc, aux, t_final, last, median, nullptr);
}

extern "C" void ab_render_bwd(long long C, long long N, int D, int W, int Hh, float near, float far,
                              const int* tile_start, const int* ids, const float* H, const float* c2,
                              const float* opac, const int* rect, const float* ch, const float* t_final,
                              const int* last, const int* median, const float* g_acc, const float* g_aux, float* gH,
                              float* gc2, float* gopac, float* gch) {
  using namespace irgspp;
  const int tx = (W + RASTER_TILE - 1) / RASTER_TILE, ty = (Hh + RASTER_TILE - 1) / RASTER_TILE;
  RenderDims d{C, N, D, W, Hh, tx, ty, near, far};
  raster_render_bwd_cuda(d, tile_start, ids, H, c2, opac, rect, ch, t_final, last, median, g_acc, g_aux, gH, gc2,
                         gopac, gch, nullptr);
}

extern "C" void ab_preprocess_bwd(long long C, long long N, int K, int degree, int W, int Hh, float near, float far,
                                  const float* means, const float* quats, const float* scales, const float* sh,
                                  const float* viewmats, const float* Ks, const float* campos, const int* rect,
                                  const float* gH, const float* gc2, const float* grgb, const float* gnormal,
                                  float* gmeans, float* gquats, float* gscales, float* gsh) {
  using namespace irgspp;
  RasterDims d{C, N, K, degree, W, Hh, near, far};
  raster_preprocess_bwd_cuda(d, means, quats, scales, sh, viewmats, Ks, campos, rect, gH, gc2, grgb, gnormal, gmeans,
                             gquats, gscales, gsh, nullptr);
}
