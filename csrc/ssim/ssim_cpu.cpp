// CPU fused SSIM: the separable window rows first (every row of every image in parallel), then
// columns, in the CUDA kernel's tap order; the per-pixel math of irgspp/ssim.h.
#include <cstddef>
#include <vector>

#include "ssim.h"

namespace irgspp {

namespace {

// Horizontal pass of M maps: out[((b H + y) W + x) M + m][c]-ordered as [B,H,W,C,M] from the maps
// produced by load(b, y, x, c, vals[M]) (zero outside the image).
template <int M, class Load>
void hpass(const SsimWindow& win, int64_t B, int H, int W, int C, float* out, Load load) {
  const int r = win.radius;
#pragma omp parallel for schedule(static)
  for (int64_t by = 0; by < B * H; ++by) {
    const int64_t b = by / H;
    const int y = static_cast<int>(by % H);
    for (int x = 0; x < W; ++x)
      for (int c = 0; c < C; ++c) {
        float acc[M] = {};
        for (int k = 0; k <= 2 * r; ++k) {
          const int xx = x + k - r;
          if (xx < 0 || xx >= W) continue;
          float v[M];
          load(b, y, xx, c, v);
          for (int m = 0; m < M; ++m) acc[m] += win.w[k] * v[m];
        }
        float* o = out + ((by * W + x) * C + c) * M;
        for (int m = 0; m < M; ++m) o[m] = acc[m];
      }
  }
}

// Vertical pass of the [B,H,W,C,M] buffer h at pixel (b, y, x, c) into acc[M].
template <int M>
inline void vsum(const SsimWindow& win, const float* h, int64_t b, int y, int x, int c, int H, int W, int C,
                 float* acc) {
  const int r = win.radius;
  for (int m = 0; m < M; ++m) acc[m] = 0.f;
  for (int k = 0; k <= 2 * r; ++k) {
    const int yy = y + k - r;
    if (yy < 0 || yy >= H) continue;
    const float* v = h + (((b * H + yy) * W + x) * C + c) * M;
    for (int m = 0; m < M; ++m) acc[m] += win.w[k] * v[m];
  }
}

template <int M>
void bwd_impl(const float* x, const float* y, const float* parts, const float* scale, const SsimWindow& win,
              float* grad_x, float* grad_y, int64_t B, int H, int W, int C) {
  const int64_t plane = B * H * W * C;
  std::vector<float> h(static_cast<std::size_t>(plane) * M);
  hpass<M>(win, B, H, W, C, h.data(), [&](int64_t b, int yy, int xx, int c, float* v) {
    const int64_t i = ((b * H + yy) * W + xx) * C + c;
    for (int m = 0; m < M; ++m) v[m] = scale[b] * parts[m * plane + i];
  });
#pragma omp parallel for schedule(static)
  for (int64_t by = 0; by < B * H; ++by) {
    const int64_t b = by / H;
    const int yy = static_cast<int>(by % H);
    for (int xx = 0; xx < W; ++xx)
      for (int c = 0; c < C; ++c) {
        float f[M];
        vsum<M>(win, h.data(), b, yy, xx, c, H, W, C, f);
        const int64_t i = (by * W + xx) * C + c;
        grad_x[i] = f[0] + 2.f * x[i] * f[1] + y[i] * f[2];
        if constexpr (M == 4) {
          if (grad_y != nullptr) grad_y[i] = f[3] + 2.f * y[i] * f[1] + x[i] * f[2];
        }
      }
  }
}

}  // namespace

void ssim_fwd_cpu(const float* x, const float* y, const SsimWindow& win, float* s, float* parts, int nparts, int64_t B,
                  int H, int W, int C) {
  const int64_t plane = B * H * W * C;
  std::vector<float> h(static_cast<std::size_t>(plane) * 5);
  hpass<5>(win, B, H, W, C, h.data(), [&](int64_t b, int yy, int xx, int c, float* v) {
    const int64_t i = ((b * H + yy) * W + xx) * C + c;
    const float a = x[i], e = y[i];
    v[0] = a;
    v[1] = e;
    v[2] = a * a;
    v[3] = e * e;
    v[4] = a * e;
  });
#pragma omp parallel for schedule(static)
  for (int64_t by = 0; by < B * H; ++by) {
    const int64_t b = by / H;
    const int yy = static_cast<int>(by % H);
    for (int xx = 0; xx < W; ++xx)
      for (int c = 0; c < C; ++c) {
        float f[5];
        vsum<5>(win, h.data(), b, yy, xx, c, H, W, C, f);
        const SsimPixel p = ssim_pixel(f[0], f[1], f[2], f[3], f[4]);
        const int64_t i = (by * W + xx) * C + c;
        ssim_store(p, i, plane, nparts, s, parts);
      }
  }
}

void ssim_bwd_cpu(const float* x, const float* y, const float* parts, const float* scale, const SsimWindow& win,
                  float* grad_x, float* grad_y, int nparts, int64_t B, int H, int W, int C) {
  if (nparts == 4)
    bwd_impl<4>(x, y, parts, scale, win, grad_x, grad_y, B, H, W, C);
  else
    bwd_impl<3>(x, y, parts, scale, win, grad_x, grad_y, B, H, W, C);
}

}  // namespace irgspp
