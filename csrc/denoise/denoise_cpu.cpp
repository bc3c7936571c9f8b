#include "denoise.h"

namespace irgspp {

void denoise_guides_cpu(const float* depth, const float* normal, const uint8_t* mask, float* guide, float* slope,
                        int64_t B, int H, int W) {
  const int64_t n = B * H * W;
#pragma omp parallel for schedule(static)
  for (int64_t i = 0; i < n; ++i) denoise_guide_pixel(depth, normal, mask, i, guide);
  const int64_t rows = B * H;
#pragma omp parallel for schedule(static)
  for (int64_t r = 0; r < rows; ++r) {
    const int64_t b = r / H;
    const int y = static_cast<int>(r % H);
    const int64_t off = b * H * W;
    for (int x = 0; x < W; ++x) denoise_slope_pixel(guide + 4 * off, H, W, y, x, slope + 2 * off);
  }
}

namespace {

template <int kMaxC, int kRadius>
void pass_rows(const BilateralPass& P, int kind, const float* guide, const float* slope, const float* in, float* out,
               int C, int64_t B, int H, int W) {
  const int64_t rows = B * H;
#pragma omp parallel for schedule(dynamic, 4)
  for (int64_t r = 0; r < rows; ++r) {
    const int64_t b = r / H;
    const int y = static_cast<int>(r % H);
    const int64_t off = b * H * W;
    const float* g = guide + 4 * off;
    const float* s = slope + 2 * off;
    const float* src = in + C * off;
    float* dst = out + C * off;
    for (int x = 0; x < W; ++x) {
      if (kind == DENOISE_PASS_FORWARD)
        bilateral_gather_pixel<false, kMaxC, kRadius>(P, g, s, src, dst, C, H, W, y, x);
      else if (kind == DENOISE_PASS_NORMALIZE)
        bilateral_gather_pixel<true, kMaxC, kRadius>(P, g, s, src, dst, C, H, W, y, x);
      else
        bilateral_scatter_pixel<kMaxC, kRadius>(P, g, s, src, dst, C, H, W, y, x);
    }
  }
}

template <int kMaxC>
void pass_rows_mode(const BilateralPass& P, int kind, const float* guide, const float* slope, const float* in,
                    float* out, int C, int64_t B, int H, int W) {
  if (P.mode == DENOISE_MODE_ATROUS)
    pass_rows<kMaxC, 2>(P, kind, guide, slope, in, out, C, B, H, W);
  else
    pass_rows<kMaxC, -1>(P, kind, guide, slope, in, out, C, B, H, W);
}

}  // namespace

void denoise_pass_cpu(const BilateralPass& P, int kind, const float* guide, const float* slope, const float* in,
                      float* out, int C, int64_t B, int H, int W) {
  switch (denoise_channel_bound(C)) {
    case 3:
      pass_rows_mode<3>(P, kind, guide, slope, in, out, C, B, H, W);
      break;
    case 8:
      pass_rows_mode<8>(P, kind, guide, slope, in, out, C, B, H, W);
      break;
    default:
      pass_rows_mode<DENOISE_MAX_CHANNELS>(P, kind, guide, slope, in, out, C, B, H, W);
  }
}

}  // namespace irgspp
