// CPU fused SSIM: the separable window rows first, then columns, in the CUDA kernel's tap order;
// the per-pixel math of irgspp/ssim.h. Each image row is a flat run of W·C interleaved values, so
// both passes are unit-stride loops over it (tap k of value j is j + (k - r)·C in a row, or the
// same j in row y + k - r), which the compiler vectorises. Rows of all images run in parallel.
#include <algorithm>
#include <cstddef>
#include <vector>

#include "ssim.h"

namespace irgspp {

namespace {

// out[j] = sum_k w[k] in[j + (k - r) C] over the taps inside the row (zero padding), j < W C, the
// taps summed in order k = 0..2r. The interior (every tap inside) runs with the radius known at
// compile time (3DGS's r = 5 and the other common ones), so the tap loop unrolls and the loop over
// j vectorises; the border values and other radii take the generic loop.
template <int R>
inline void hfilter_interior(const float* w, const float* __restrict__ in, float* __restrict__ out, int lo, int hi,
                             int C) {
  for (int j = lo; j < hi; ++j) {
    float acc = 0.f;
#pragma GCC unroll 16
    for (int k = 0; k <= 2 * R; ++k) acc += w[k] * in[j + (k - R) * C];
    out[j] = acc;
  }
}

inline void hfilter(const SsimWindow& win, const float* __restrict__ in, float* __restrict__ out, int W, int C) {
  const int r = win.radius, n = W * C;
  auto generic = [&](int j) {
    float acc = 0.f;
    for (int k = 0; k <= 2 * r; ++k) {
      const int jj = j + (k - r) * C;
      if (jj >= 0 && jj < n) acc += win.w[k] * in[jj];
    }
    out[j] = acc;
  };
  const int lo = std::min(n, r * C), hi = std::max(lo, n - r * C);
  for (int j = 0; j < lo; ++j) generic(j);
  switch (r) {
    case 5: hfilter_interior<5>(win.w, in, out, lo, hi, C); break;
    case 3: hfilter_interior<3>(win.w, in, out, lo, hi, C); break;
    case 7: hfilter_interior<7>(win.w, in, out, lo, hi, C); break;
    default:
      for (int j = lo; j < hi; ++j) generic(j);
  }
  for (int j = hi; j < n; ++j) generic(j);
}

// acc[j] = sum_k w[k] rows[y + k - r][j] over the rows inside the image.
inline void vfilter(const SsimWindow& win, const float* plane, int y, int H, int64_t stride, int n, float* acc) {
  const int r = win.radius;
  for (int j = 0; j < n; ++j) acc[j] = 0.f;
  for (int k = 0; k <= 2 * r; ++k) {
    const int yy = y + k - r;
    if (yy < 0 || yy >= H) continue;
    const float w = win.w[k];
    const float* row = plane + yy * stride;
    for (int j = 0; j < n; ++j) acc[j] += w * row[j];
  }
}

// Horizontal pass of M maps for every row: h[m][(b H + y) W C + j]; make(b, y, m, buf) fills row
// (b, y) of map m (W C values).
template <int M, class Make>
std::vector<float> hpass_all(const SsimWindow& win, int64_t B, int H, int W, int C, Make make) {
  const int64_t n = int64_t(W) * C, plane = B * H * n;
  std::vector<float> h(static_cast<std::size_t>(plane) * M);
#pragma omp parallel
  {
    std::vector<float> buf(static_cast<std::size_t>(n));
#pragma omp for schedule(static)
    for (int64_t by = 0; by < B * H; ++by) {
      const int64_t b = by / H;
      const int y = static_cast<int>(by % H);
      for (int m = 0; m < M; ++m) {
        make(b, y, m, buf.data());
        hfilter(win, buf.data(), h.data() + m * plane + by * n, W, C);
      }
    }
  }
  return h;
}

template <int M>
void bwd_impl(const float* x, const float* y, const float* parts, const float* scale, const SsimWindow& win,
              float* grad_x, float* grad_y, int64_t B, int H, int W, int C) {
  const int n = W * C;
  const int64_t plane = B * H * int64_t(n);
  const std::vector<float> h = hpass_all<M>(win, B, H, W, C, [&](int64_t b, int yy, int m, float* buf) {
    const float* p = parts + m * plane + (b * H + yy) * int64_t(n);
    const float s = scale[b];
    for (int j = 0; j < n; ++j) buf[j] = s * p[j];
  });
#pragma omp parallel
  {
    std::vector<float> f(static_cast<std::size_t>(n) * M);
#pragma omp for schedule(static)
    for (int64_t by = 0; by < B * H; ++by) {
      const int64_t b = by / H;
      const int yy = static_cast<int>(by % H);
      for (int m = 0; m < M; ++m) vfilter(win, h.data() + m * plane + b * H * int64_t(n), yy, H, n, n, f.data() + m * n);
      const int64_t base = by * n;
      const float *f0 = f.data(), *f1 = f0 + n, *f2 = f1 + n;
      for (int j = 0; j < n; ++j) grad_x[base + j] = f0[j] + 2.f * x[base + j] * f1[j] + y[base + j] * f2[j];
      if constexpr (M == 4) {
        if (grad_y != nullptr) {
          const float* f3 = f2 + n;
          for (int j = 0; j < n; ++j) grad_y[base + j] = f3[j] + 2.f * y[base + j] * f1[j] + x[base + j] * f2[j];
        }
      }
    }
  }
}

}  // namespace

void ssim_fwd_cpu(const float* x, const float* y, const SsimWindow& win, float* s, float* parts, int nparts, int64_t B,
                  int H, int W, int C) {
  const int n = W * C;
  const int64_t plane = B * H * int64_t(n);
  const std::vector<float> h = hpass_all<5>(win, B, H, W, C, [&](int64_t b, int yy, int m, float* buf) {
    const int64_t base = (b * H + yy) * int64_t(n);
    const float *a = x + base, *e = y + base;
    switch (m) {
      case 0: for (int j = 0; j < n; ++j) buf[j] = a[j]; break;
      case 1: for (int j = 0; j < n; ++j) buf[j] = e[j]; break;
      case 2: for (int j = 0; j < n; ++j) buf[j] = a[j] * a[j]; break;
      case 3: for (int j = 0; j < n; ++j) buf[j] = e[j] * e[j]; break;
      default: for (int j = 0; j < n; ++j) buf[j] = a[j] * e[j]; break;
    }
  });
#pragma omp parallel
  {
    std::vector<float> f(static_cast<std::size_t>(n) * 5);
#pragma omp for schedule(static)
    for (int64_t by = 0; by < B * H; ++by) {
      const int64_t b = by / H;
      const int yy = static_cast<int>(by % H);
      for (int m = 0; m < 5; ++m) vfilter(win, h.data() + m * plane + b * H * int64_t(n), yy, H, n, n, f.data() + m * n);
      const int64_t base = by * n;
      for (int j = 0; j < n; ++j) {
        const SsimPixel p = ssim_pixel(f[j], f[n + j], f[2 * n + j], f[3 * n + j], f[4 * n + j]);
        ssim_store(p, base + j, plane, nparts, s, parts);
      }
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
