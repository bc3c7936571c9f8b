// CUDA 2DGS rasterizer: tile-based forward (one block per tile, RASTER_TILE^2 threads, splats and their channel
// values staged in shared memory in batches) and backward (same tiles walked back to front; each
// splat's gradients summed over the warp by a reduce-scatter, then one atomic per value). Per-splat and per-pixel math lives in irgspp/raster_math.h (shared with CPU).
#include <cuda_runtime.h>

#include "irgspp/raster_math.h"
#include "raster.h"

namespace irgspp {

namespace {

constexpr int kBlock = RASTER_TILE * RASTER_TILE;  // one thread per pixel of a tile (64 at the default 8)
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
                                  float* depth, int* rect, float* rgb, float* normal, float* means2d, bool* visible) {
  const int64_t ci = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (ci >= d.C * d.N) return;
  const int64_t c = ci / d.N, i = ci % d.N;
  splat_preprocess(means + 3 * i, quats + 4 * i, scales + 2 * i, opac[i], viewmats + 16 * c, Ks + 9 * c, d.width,
                   d.height, d.near, d.far, H + RASTER_H * ci, c2 + 2 * ci, depth + ci, rect + 4 * ci);
  splat_color_normal(means + 3 * i, quats + 4 * i, sh + int64_t(3) * d.K * i, d.degree, campos + 3 * c, rgb + 3 * ci,
                     normal + 3 * ci);
  splat_screen_meta(H + RASTER_H * ci, rect + 4 * ci, means2d + 2 * ci, visible + ci);
}

// 128 threads per block: at ~170 registers a 256-thread block leaves one block (8 warps) per SM.
constexpr int kPreBwdBlock = 128;

__global__ void __launch_bounds__(kPreBwdBlock) preprocess_bwd_kernel(RasterDims d, const float* __restrict__ means, const float* __restrict__ quats,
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

// Channel values of a batch staged in shared memory (CMAX <= 16: 16 KiB at most), or read from
// global memory (warp-uniform loads) for more channels (the static shared-memory limit). Staging
// measured on an H200 at 800^2, 1M surface splats: forward 2.83 -> 2.17 ms (6 channels), 3.89 ->
// 2.57 ms (16); backward 5.89 -> 5.17 ms and 7.62 -> 6.19 ms.
template <int CMAX>
struct BatchChannels {
  static constexpr bool kShared = CMAX <= 16;
  float* s;
  const float* __restrict__ ch;
  int D;
  __device__ __forceinline__ void load(int slot, int id) {
    if constexpr (kShared) {
      const float* v = ch + static_cast<int64_t>(id) * D;
#pragma unroll
      for (int k = 0; k < CMAX; ++k)
        if (k < D) s[slot * CMAX + k] = __ldg(v + k);
    }
  }
  __device__ __forceinline__ float get(int slot, int id, int k) const {
    if constexpr (kShared) return s[slot * CMAX + k];
    return __ldg(ch + static_cast<int64_t>(id) * D + k);
  }
};

template <int CMAX>
__global__ void __launch_bounds__(kBlock)
    render_fwd_kernel(RenderDims d, const int* __restrict__ tile_start, const int* __restrict__ ids,
                      const float* __restrict__ H, const float* __restrict__ c2, const float* __restrict__ opac,
                      const int* __restrict__ rect, const float* __restrict__ ch, float* __restrict__ acc,
                      float* __restrict__ aux, float* __restrict__ t_final, int* __restrict__ last,
                      int* __restrict__ median) {
  __shared__ SharedSplat batch[kBlock];
  __shared__ float s_ch[BatchChannels<CMAX>::kShared ? kBlock * CMAX : 1];
  BatchChannels<CMAX> bch{s_ch, ch, d.D};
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
    if (b0 + tid < end) {
      const int id = ids[b0 + tid];
      load_splat(batch[tid], id, H, c2, opac, rect, d.N);
      bch.load(tid, id);
    }
    __syncthreads();
    const int nb = min(kBlock, end - b0);
    for (int j = 0; j < nb && !s.done; ++j) {
      const SharedSplat& sp = batch[j];
      const float w = pixel_forward_step(sp.H, sp.c2x, sp.c2y, sp.o, sp.rect, x, y, d.near, d.far, d.lowpass, b0 + j, s);
      if (w == 0.0f) continue;
#pragma unroll
      for (int k = 0; k < CMAX; ++k)
        if (k < d.D) a[k] += w * bch.get(j, sp.id, k);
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

// Reduce-scatter of NV per-lane values v[0..NV) over the warp (NV a power of two, 2..32): a
// butterfly in which each exchange halves the values a lane still holds, so NV values cost
// NV - 1 + (5 - log2 NV) shuffles instead of 5 per value. Afterwards lanes L with
// L % (32 / NV) == 0 hold the warp total of value L / (32 / NV) in v[0].
template <int NV, int O = 16>
__device__ __forceinline__ float warp_reduce_scatter(float* v, int lane) {
  if constexpr (O == 0) {
    return v[0];
  } else {
    constexpr int half = NV * O / 32;  // values exchanged at this step (0: a plain sum step)
    if constexpr (half > 0) {
      // Bitwise selects: a ternary on the two values is turned into a select of their
      // addresses, which moves the whole array to local memory.
      const unsigned m = (lane & O) ? 0xffffffffu : 0u;  // upper lanes keep the upper half
#pragma unroll
      for (int i = 0; i < half; ++i) {
        const unsigned lo = __float_as_uint(v[i]), hi = __float_as_uint(v[i + half]);
        const float send = __uint_as_float((lo & m) | (hi & ~m));
        const float keep = __uint_as_float((hi & m) | (lo & ~m));
        v[i] = keep + __shfl_xor_sync(kFull, send, O);
      }
    } else {
      v[0] += __shfl_xor_sync(kFull, v[0], O);
    }
    return warp_reduce_scatter<NV, O / 2>(v, lane);
  }
}

// Per-splat gradient slots of the backward, in reduction order: H (9), c2 (2), opacity, then
// the D channels. Null outputs (not needed) and exact zeros are not written.
struct GradOut {
  float *gH, *gc2, *gopac, *gch;
  int64_t N;
  int D;
};

// vals[BASE..BASE+NV) hold slots OFF + BASE.. (OFF = 12 when only channel gradients are reduced).
template <int NV, int BASE, int OFF>
__device__ __forceinline__ void reduce_and_add(float* vals, int lane, const GradOut& out, int64_t g) {
  const float r = warp_reduce_scatter<NV>(vals + BASE, lane);
  constexpr int kStride = 32 / NV;
  if (lane % kStride != 0) return;
  const int j = OFF + BASE + lane / kStride;
  float* dst = nullptr;
  if (j < RASTER_H)
    dst = out.gH ? out.gH + RASTER_H * g + j : nullptr;
  else if (j < RASTER_H + 2)
    dst = out.gc2 ? out.gc2 + 2 * g + (j - RASTER_H) : nullptr;
  else if (j == RASTER_H + 2)
    dst = out.gopac ? out.gopac + g % out.N : nullptr;
  else if (j - (RASTER_H + 3) < out.D)
    dst = out.gch ? out.gch + g * out.D + (j - (RASTER_H + 3)) : nullptr;
  if (dst && r != 0.0f) atomicAdd(dst, r);
}

// All NVALS values: groups of 16, then one of 8 and/or 4 (compile-time recursion keeps every
// index a constant; 16-value groups keep the live registers bounded).
template <int NVALS, int OFF, int BASE = 0>
__device__ __forceinline__ void reduce_all(float* vals, int lane, const GradOut& out, int64_t g) {
  constexpr int left = NVALS - BASE;
  static_assert(left % 4 == 0, "raster bwd: value count must be a multiple of 4");
  if constexpr (left >= 16) {
    reduce_and_add<16, BASE, OFF>(vals, lane, out, g);
    reduce_all<NVALS, OFF, BASE + 16>(vals, lane, out, g);
  } else if constexpr (left >= 8) {
    reduce_and_add<8, BASE, OFF>(vals, lane, out, g);
    reduce_all<NVALS, OFF, BASE + 8>(vals, lane, out, g);
  } else if constexpr (left == 4) {
    reduce_and_add<4, BASE, OFF>(vals, lane, out, g);
  }
}

// Up to 16 channels the backward is held to 64 registers (4 blocks of 256 per SM; H100, 800^2,
// surface splats: 3-21% faster than the compiler's 72-87 registers at 3 blocks). With more
// channels the reduction values alone exceed that budget. Other tile sizes keep the same threads
// per SM (1024, or 256).
constexpr int bwd_min_blocks(int cmax) {
  const int threads = cmax <= 16 ? 1024 : 256;
  return threads / kBlock > 1 ? threads / kBlock : 1;
}

// GEOM: gradients of H, c2 and opacity wanted (else only the channels', e.g. materials over a
// frozen geometry: the per-pair work is then the transmittance walk and the channel weights).
template <int CMAX, bool GEOM>
__global__ void __launch_bounds__(kBlock, bwd_min_blocks(CMAX))
    render_bwd_kernel(RenderDims d, const int* __restrict__ tile_start, const int* __restrict__ ids,
                      const float* __restrict__ H, const float* __restrict__ c2, const float* __restrict__ opac,
                      const int* __restrict__ rect, const float* __restrict__ ch, const float* __restrict__ t_final,
                      const int* __restrict__ last, const int* __restrict__ median, const float* __restrict__ g_acc,
                      const float* __restrict__ g_aux, float* gH, float* gc2, float* gopac, float* gch) {
  constexpr int kOff = GEOM ? 0 : RASTER_H + 3;  // first slot held in vals
  constexpr int kVals = RASTER_H + 3 + CMAX - kOff;
  __shared__ SharedSplat batch[kBlock];
  __shared__ float s_ch[BatchChannels<CMAX>::kShared ? kBlock * CMAX : 1];
  BatchChannels<CMAX> bch{s_ch, ch, d.D};
  __shared__ int s_max_last;
  const GradOut out{gH, gc2, gopac, gch, d.N, d.D};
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
    if (tid < nb) {
      const int id = ids[b0 + tid];
      load_splat(batch[tid], id, H, c2, opac, rect, d.N);
      bch.load(tid, id);
    }
    __syncthreads();
    for (int j = nb - 1; j >= 0; --j) {
      const int pos = b0 + j;
      const SharedSplat& sp = batch[j];
      float vals[kVals];
#pragma unroll
      for (int k = 0; k < kVals; ++k) vals[k] = 0.0f;
      float w = 0.0f;
      if (pos < my_last && rect_contains(sp.rect, x, y)) {
        if constexpr (GEOM) {
          float gdot = 0.0f;
#pragma unroll
          for (int k = 0; k < CMAX; ++k)
            if (k < d.D) gdot += ga[k] * bch.get(j, sp.id, k);
          w = pixel_backward_step(sp.H, sp.c2x, sp.c2y, sp.o, sp.rect, x, y, d.near, d.far, d.lowpass, pos == med, gdot, gx,
                                  T, acc_b, vals, vals + RASTER_H, vals + RASTER_H + 2);
        } else {
          w = pixel_backward_weight(sp.H, sp.c2x, sp.c2y, sp.o, sp.rect, x, y, d.lowpass, T);
        }
      }
      if (!__any_sync(kFull, w != 0.0f)) continue;
#pragma unroll
      for (int k = 0; k < CMAX; ++k) vals[RASTER_H + 3 + k - kOff] = ga[k] * w;
      reduce_all<kVals, kOff>(vals, lane, out, sp.id);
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
  if (gH || gc2 || gopac)
    render_bwd_kernel<CMAX, true><<<grid, block, 0, stream>>>(d, tile_start, ids, H, c2, opac, rect, ch, t_final,
                                                               last, median, g_acc, g_aux, gH, gc2, gopac, gch);
  else
    render_bwd_kernel<CMAX, false><<<grid, block, 0, stream>>>(d, tile_start, ids, H, c2, opac, rect, ch, t_final,
                                                                last, median, g_acc, g_aux, gH, gc2, gopac, gch);
}

}  // namespace

void raster_preprocess_cuda(const RasterDims& d, const float* means, const float* quats, const float* scales,
                            const float* opac, const float* sh, const float* viewmats, const float* Ks,
                            const float* campos, float* H, float* c2, float* depth, int* rect, float* rgb,
                            float* normal, float* means2d, bool* visible, void* stream) {
  const int64_t n = d.C * d.N;
  if (n == 0) return;
  const unsigned grid = static_cast<unsigned>((n + 255) / 256);
  preprocess_kernel<<<grid, 256, 0, static_cast<cudaStream_t>(stream)>>>(d, means, quats, scales, opac, sh, viewmats,
                                                                         Ks, campos, H, c2, depth, rect, rgb, normal,
                                                                         means2d, visible);
}

void raster_preprocess_bwd_cuda(const RasterDims& d, const float* means, const float* quats, const float* scales,
                                const float* sh, const float* viewmats, const float* Ks, const float* campos,
                                const int* rect, const float* gH, const float* gc2, const float* grgb,
                                const float* gnormal, float* gmeans, float* gquats, float* gscales, float* gsh,
                                void* stream) {
  if (d.N == 0) return;
  const unsigned grid = static_cast<unsigned>((d.N + kPreBwdBlock - 1) / kPreBwdBlock);
  preprocess_bwd_kernel<<<grid, kPreBwdBlock, 0, static_cast<cudaStream_t>(stream)>>>(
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
