// CUDA 2DGS rasterizer: tile-based forward (one 16x16 block per tile, splats staged in shared
// memory in batches) and backward (same tiles walked back to front, per-warp reductions before
// global atomics). Per-splat and per-pixel math lives in irgspp/raster_math.h (shared with CPU).
#include <cuda_runtime.h>

#include "irgspp/raster_math.h"
#include "raster.h"

namespace irgspp {

namespace {

constexpr int kBlock = RASTER_TILE * RASTER_TILE;  // 256 threads, one per pixel of a tile
constexpr unsigned kFull = 0xffffffffu;

struct SharedSplat {
  float H[RASTER_H];
  float c2x, c2y, o;
  int rect[4];
  int id;
};

__global__ void preprocess_kernel(RasterDims d, const float* __restrict__ means, const float* __restrict__ quats,
                                  const float* __restrict__ scales, const float* __restrict__ opac,
                                  const float* __restrict__ sh, const float* __restrict__ viewmats,
                                  const float* __restrict__ Ks, const float* __restrict__ campos, float* H, float* c2,
                                  float* depth, int* rect, float* rgb, float* normal) {
  const int64_t ci = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (ci >= d.C * d.N) return;
  const int64_t c = ci / d.N, i = ci % d.N;
  splat_preprocess(means + 3 * i, quats + 4 * i, scales + 2 * i, opac[i], viewmats + 16 * c, Ks + 9 * c, d.width,
                   d.height, d.near, d.far, H + RASTER_H * ci, c2 + 2 * ci, depth + ci, rect + 4 * ci);
  splat_color_normal(means + 3 * i, quats + 4 * i, sh + int64_t(3) * d.K * i, d.degree, campos + 3 * c, rgb + 3 * ci,
                     normal + 3 * ci);
}

__global__ void preprocess_bwd_kernel(RasterDims d, const float* __restrict__ means, const float* __restrict__ quats,
                                      const float* __restrict__ scales, const float* __restrict__ sh,
                                      const float* __restrict__ viewmats, const float* __restrict__ Ks,
                                      const float* __restrict__ campos, const int* __restrict__ rect,
                                      const float* gH, const float* gc2, const float* grgb, const float* gnormal,
                                      float* gmeans, float* gquats, float* gscales, float* gsh) {
  const int64_t i = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (i >= d.N) return;
  float gm[3] = {0.f, 0.f, 0.f}, gq[4] = {0.f, 0.f, 0.f, 0.f}, gs[2] = {0.f, 0.f};
  float* gshi = gsh + int64_t(3) * d.K * i;  // zero-initialised by the caller, owned by this thread
  for (int64_t c = 0; c < d.C; ++c) {
    const int64_t ci = c * d.N + i;
    const int* r = rect + 4 * ci;
    if (!(r[0] < r[2] && r[1] < r[3])) continue;
    splat_backward(means + 3 * i, quats + 4 * i, scales + 2 * i, sh + int64_t(3) * d.K * i, d.degree,
                   viewmats + 16 * c, Ks + 9 * c, campos + 3 * c, gH ? gH + RASTER_H * ci : nullptr,
                   gc2 ? gc2 + 2 * ci : nullptr, grgb ? grgb + 3 * ci : nullptr, gnormal ? gnormal + 3 * ci : nullptr,
                   gm, gq, gs, gshi);
  }
  for (int k = 0; k < 3; ++k) gmeans[3 * i + k] = gm[k];
  for (int k = 0; k < 4; ++k) gquats[4 * i + k] = gq[k];
  for (int k = 0; k < 2; ++k) gscales[2 * i + k] = gs[k];
}

__device__ __forceinline__ void load_splat(SharedSplat& s, int g, const float* __restrict__ H,
                                           const float* __restrict__ c2, const float* __restrict__ opac,
                                           const int* __restrict__ rect, int64_t N) {
  const int64_t gg = g;
#pragma unroll
  for (int k = 0; k < RASTER_H; ++k) s.H[k] = H[RASTER_H * gg + k];
  s.c2x = c2[2 * gg], s.c2y = c2[2 * gg + 1];
  s.o = opac[gg % N];
#pragma unroll
  for (int k = 0; k < 4; ++k) s.rect[k] = rect[4 * gg + k];
  s.id = g;
}

template <int CMAX>
__global__ void __launch_bounds__(kBlock)
    render_fwd_kernel(RenderDims d, const int* __restrict__ tile_start, const int* __restrict__ ids,
                      const float* __restrict__ H, const float* __restrict__ c2, const float* __restrict__ opac,
                      const int* __restrict__ rect, const float* __restrict__ ch, float* __restrict__ acc,
                      float* __restrict__ aux, float* __restrict__ t_final, int* __restrict__ last,
                      int* __restrict__ median) {
  __shared__ SharedSplat batch[kBlock];
  const int64_t c = blockIdx.z;
  const int tile = static_cast<int>((c * d.tiles_y + blockIdx.y) * d.tiles_x + blockIdx.x);
  const int tid = threadIdx.y * RASTER_TILE + threadIdx.x;
  const int x = blockIdx.x * RASTER_TILE + threadIdx.x, y = blockIdx.y * RASTER_TILE + threadIdx.y;
  const bool inside = x < d.width && y < d.height;
  const int start = tile_start[tile], end = tile_start[tile + 1];
  float a[CMAX];
#pragma unroll
  for (int k = 0; k < CMAX; ++k) a[k] = 0.0f;
  PixelState s;
  pixel_state_init(s, start);
  s.done = !inside;
  for (int b0 = start; b0 < end; b0 += kBlock) {
    if (__syncthreads_count(s.done) == kBlock) break;
    if (b0 + tid < end) load_splat(batch[tid], ids[b0 + tid], H, c2, opac, rect, d.N);
    __syncthreads();
    const int nb = min(kBlock, end - b0);
    for (int j = 0; j < nb && !s.done; ++j) {
      const SharedSplat& sp = batch[j];
      const float w = pixel_forward_step(sp.H, sp.c2x, sp.c2y, sp.o, sp.rect, x, y, d.near, d.far, b0 + j, s);
      if (w == 0.0f) continue;
      const float* v = ch + static_cast<int64_t>(sp.id) * d.D;
#pragma unroll
      for (int k = 0; k < CMAX; ++k)
        if (k < d.D) a[k] += w * __ldg(v + k);
    }
    __syncthreads();
  }
  if (!inside) return;
  const int64_t pix = (c * d.height + y) * d.width + x;
#pragma unroll
  for (int k = 0; k < CMAX; ++k)
    if (k < d.D) acc[pix * d.D + k] = a[k];
  float* x5 = aux + pix * RASTER_AUX;
  x5[0] = 1.0f - s.T, x5[1] = s.z, x5[2] = s.m1, x5[3] = s.m2, x5[4] = s.median;
  t_final[pix] = s.T;
  last[pix] = s.last;
  median[pix] = s.med;
}

__device__ __forceinline__ float warp_sum(float v) {
#pragma unroll
  for (int o = 16; o > 0; o >>= 1) v += __shfl_down_sync(kFull, v, o);
  return v;
}

template <int CMAX>
__global__ void __launch_bounds__(kBlock)
    render_bwd_kernel(RenderDims d, const int* __restrict__ tile_start, const int* __restrict__ ids,
                      const float* __restrict__ H, const float* __restrict__ c2, const float* __restrict__ opac,
                      const int* __restrict__ rect, const float* __restrict__ ch, const float* __restrict__ t_final,
                      const int* __restrict__ last, const int* __restrict__ median, const float* __restrict__ g_acc,
                      const float* __restrict__ g_aux, float* gH, float* gc2, float* gopac, float* gch) {
  __shared__ SharedSplat batch[kBlock];
  __shared__ int s_max_last;
  const int64_t c = blockIdx.z;
  const int tile = static_cast<int>((c * d.tiles_y + blockIdx.y) * d.tiles_x + blockIdx.x);
  const int tid = threadIdx.y * RASTER_TILE + threadIdx.x;
  const int lane = tid & 31;
  const int x = blockIdx.x * RASTER_TILE + threadIdx.x, y = blockIdx.y * RASTER_TILE + threadIdx.y;
  const bool inside = x < d.width && y < d.height;
  const int start = tile_start[tile];
  const int64_t pix = inside ? (c * d.height + y) * d.width + x : 0;
  float ga[CMAX];
#pragma unroll
  for (int k = 0; k < CMAX; ++k) ga[k] = (inside && k < d.D) ? g_acc[pix * d.D + k] : 0.0f;
  float gx[RASTER_AUX];
#pragma unroll
  for (int k = 0; k < RASTER_AUX; ++k) gx[k] = inside ? g_aux[pix * RASTER_AUX + k] : 0.0f;
  float T = inside ? t_final[pix] : 1.0f, acc_b = 0.0f;
  const int my_last = inside ? last[pix] : start;
  const int med = inside ? median[pix] : -1;
  if (tid == 0) s_max_last = start;
  __syncthreads();
  atomicMax(&s_max_last, my_last);
  __syncthreads();
  const int end = s_max_last;
  for (int b1 = end; b1 > start; b1 -= kBlock) {
    const int b0 = max(start, b1 - kBlock);
    const int nb = b1 - b0;
    __syncthreads();  // the previous batch is no longer read
    if (tid < nb) load_splat(batch[tid], ids[b0 + tid], H, c2, opac, rect, d.N);
    __syncthreads();
    for (int j = nb - 1; j >= 0; --j) {
      const int pos = b0 + j;
      const SharedSplat& sp = batch[j];
      float lgH[RASTER_H] = {0.f, 0.f, 0.f, 0.f, 0.f, 0.f, 0.f, 0.f, 0.f}, lgc2[2] = {0.f, 0.f}, lgo = 0.f;
      float w = 0.0f;
      const float* v = ch + static_cast<int64_t>(sp.id) * d.D;
      if (pos < my_last && rect_contains(sp.rect, x, y)) {
        float gdot = 0.0f;
#pragma unroll
        for (int k = 0; k < CMAX; ++k)
          if (k < d.D) gdot += ga[k] * __ldg(v + k);
        w = pixel_backward_step(sp.H, sp.c2x, sp.c2y, sp.o, sp.rect, x, y, d.near, d.far, pos == med, gdot, gx, T,
                                acc_b, lgH, lgc2, &lgo);
      }
      if (!__any_sync(kFull, w != 0.0f)) continue;
      const int64_t g = sp.id;
      if (gH) {
#pragma unroll
        for (int k = 0; k < RASTER_H; ++k) {
          const float r = warp_sum(lgH[k]);
          if (lane == 0) atomicAdd(gH + RASTER_H * g + k, r);
        }
        const float r0 = warp_sum(lgc2[0]), r1 = warp_sum(lgc2[1]);
        if (lane == 0) atomicAdd(gc2 + 2 * g, r0), atomicAdd(gc2 + 2 * g + 1, r1);
      }
      if (gopac) {
        const float r = warp_sum(lgo);
        if (lane == 0) atomicAdd(gopac + g % d.N, r);
      }
      if (gch) {
#pragma unroll
        for (int k = 0; k < CMAX; ++k) {
          if (k < d.D) {
            const float r = warp_sum(ga[k] * w);
            if (lane == 0) atomicAdd(gch + g * d.D + k, r);
          }
        }
      }
    }
  }
}

template <int CMAX>
void launch_render(const RenderDims& d, const int* tile_start, const int* ids, const float* H, const float* c2,
                   const float* opac, const int* rect, const float* ch, float* acc, float* aux, float* t_final,
                   int* last, int* median, cudaStream_t stream) {
  const dim3 grid(d.tiles_x, d.tiles_y, static_cast<unsigned>(d.C)), block(RASTER_TILE, RASTER_TILE);
  render_fwd_kernel<CMAX><<<grid, block, 0, stream>>>(d, tile_start, ids, H, c2, opac, rect, ch, acc, aux, t_final,
                                                       last, median);
}

template <int CMAX>
void launch_render_bwd(const RenderDims& d, const int* tile_start, const int* ids, const float* H, const float* c2,
                       const float* opac, const int* rect, const float* ch, const float* t_final, const int* last,
                       const int* median, const float* g_acc, const float* g_aux, float* gH, float* gc2,
                       float* gopac, float* gch, cudaStream_t stream) {
  const dim3 grid(d.tiles_x, d.tiles_y, static_cast<unsigned>(d.C)), block(RASTER_TILE, RASTER_TILE);
  render_bwd_kernel<CMAX><<<grid, block, 0, stream>>>(d, tile_start, ids, H, c2, opac, rect, ch, t_final, last,
                                                       median, g_acc, g_aux, gH, gc2, gopac, gch);
}

}  // namespace

void raster_preprocess_cuda(const RasterDims& d, const float* means, const float* quats, const float* scales,
                            const float* opac, const float* sh, const float* viewmats, const float* Ks,
                            const float* campos, float* H, float* c2, float* depth, int* rect, float* rgb,
                            float* normal, void* stream) {
  const int64_t n = d.C * d.N;
  if (n == 0) return;
  const unsigned grid = static_cast<unsigned>((n + 255) / 256);
  preprocess_kernel<<<grid, 256, 0, static_cast<cudaStream_t>(stream)>>>(d, means, quats, scales, opac, sh, viewmats,
                                                                         Ks, campos, H, c2, depth, rect, rgb, normal);
}

void raster_preprocess_bwd_cuda(const RasterDims& d, const float* means, const float* quats, const float* scales,
                                const float* sh, const float* viewmats, const float* Ks, const float* campos,
                                const int* rect, const float* gH, const float* gc2, const float* grgb,
                                const float* gnormal, float* gmeans, float* gquats, float* gscales, float* gsh,
                                void* stream) {
  if (d.N == 0) return;
  const unsigned grid = static_cast<unsigned>((d.N + 255) / 256);
  preprocess_bwd_kernel<<<grid, 256, 0, static_cast<cudaStream_t>(stream)>>>(
      d, means, quats, scales, sh, viewmats, Ks, campos, rect, gH, gc2, grgb, gnormal, gmeans, gquats, gscales, gsh);
}

void raster_render_cuda(const RenderDims& d, const int* tile_start, const int* ids, const float* H,
                        const float* c2, const float* opac, const int* rect, const float* ch, float* acc,
                        float* aux, float* t_final, int* last, int* median, void* stream) {
  if (d.C == 0 || d.tiles_x == 0 || d.tiles_y == 0) return;
  cudaStream_t s = static_cast<cudaStream_t>(stream);
  if (d.D <= 8)
    launch_render<8>(d, tile_start, ids, H, c2, opac, rect, ch, acc, aux, t_final, last, median, s);
  else if (d.D <= 16)
    launch_render<16>(d, tile_start, ids, H, c2, opac, rect, ch, acc, aux, t_final, last, median, s);
  else if (d.D <= 32)
    launch_render<32>(d, tile_start, ids, H, c2, opac, rect, ch, acc, aux, t_final, last, median, s);
  else
    launch_render<64>(d, tile_start, ids, H, c2, opac, rect, ch, acc, aux, t_final, last, median, s);
}

void raster_render_bwd_cuda(const RenderDims& d, const int* tile_start, const int* ids, const float* H,
                            const float* c2, const float* opac, const int* rect, const float* ch,
                            const float* t_final, const int* last, const int* median, const float* g_acc,
                            const float* g_aux, float* gH, float* gc2, float* gopac, float* gch, void* stream) {
  if (d.C == 0 || d.tiles_x == 0 || d.tiles_y == 0) return;
  cudaStream_t s = static_cast<cudaStream_t>(stream);
  if (d.D <= 8)
    launch_render_bwd<8>(d, tile_start, ids, H, c2, opac, rect, ch, t_final, last, median, g_acc, g_aux, gH, gc2,
                         gopac, gch, s);
  else if (d.D <= 16)
    launch_render_bwd<16>(d, tile_start, ids, H, c2, opac, rect, ch, t_final, last, median, g_acc, g_aux, gH, gc2,
                          gopac, gch, s);
  else if (d.D <= 32)
    launch_render_bwd<32>(d, tile_start, ids, H, c2, opac, rect, ch, t_final, last, median, g_acc, g_aux, gH, gc2,
                          gopac, gch, s);
  else
    launch_render_bwd<64>(d, tile_start, ids, H, c2, opac, rect, ch, t_final, last, median, g_acc, g_aux, gH, gc2,
                          gopac, gch, s);
}

}  // namespace irgspp
