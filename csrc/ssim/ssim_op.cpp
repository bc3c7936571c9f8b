// Torch glue of the fused SSIM: schemas and CPU / CUDA registrations.
//   ssim_fwd(x, y, window, sigma, nparts) -> (s, parts)        x, y [B,H,W,C] float32
//   ssim_bwd(x, y, parts, scale, window, sigma) -> (grad_x, grad_y)
// nparts: 0 (no backward), 3 (grad_x only) or 4 (grad_x and grad_y). grad_y is empty when parts
// holds 3 maps.
#include <ATen/ATen.h>
#include <torch/library.h>

#include <cmath>
#include <tuple>
#ifdef IRGSPP_WITH_CUDA
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#endif

#include "ssim.h"

namespace irgspp {
namespace {

using at::Tensor;

SsimWindow make_window(int64_t window, double sigma) {
  TORCH_CHECK(window >= 1 && window % 2 == 1 && window <= 2 * kSsimMaxRadius + 1,
              "ssim: window must be odd and at most ", 2 * kSsimMaxRadius + 1, ", got ", window);
  TORCH_CHECK(std::isfinite(sigma) && sigma > 0, "ssim: sigma must be positive and finite, got ", sigma);
  SsimWindow w{};
  w.radius = static_cast<int>(window / 2);
  // The normalised Gaussian in double, then rounded once (torch's _gauss_1d computes it in the
  // images' dtype; the two agree to float32 rounding).
  double g[2 * kSsimMaxRadius + 1], sum = 0.0;
  for (int k = 0; k < window; ++k) {
    const double d = k - w.radius;
    g[k] = std::exp(-d * d / (2.0 * sigma * sigma));
    sum += g[k];
  }
  for (int k = 0; k < window; ++k) w.w[k] = static_cast<float>(g[k] / sum);
  return w;
}

void check_pair(const Tensor& x, const Tensor& y) {
  TORCH_CHECK(x.dim() == 4, "ssim: x must be [B,H,W,C], got ", x.sizes());
  TORCH_CHECK(x.sizes() == y.sizes(), "ssim: x and y must have the same shape, got ", x.sizes(), " and ", y.sizes());
  TORCH_CHECK(x.scalar_type() == at::kFloat && y.scalar_type() == at::kFloat, "ssim: x and y must be float32, got ",
              x.scalar_type(), " and ", y.scalar_type());
  TORCH_CHECK(x.device() == y.device(), "ssim: x is on ", x.device(), ", y on ", y.device());
  TORCH_CHECK(x.size(0) <= 65535, "ssim: at most 65535 images per call, got ", x.size(0));
  TORCH_CHECK(x.size(1) < (int64_t(1) << 30) && x.size(2) < (int64_t(1) << 30) && x.size(3) < (int64_t(1) << 30),
              "ssim: image too large");
}

template <bool kCuda>
std::tuple<Tensor, Tensor> fwd_impl(const Tensor& x_in, const Tensor& y_in, int64_t window, double sigma,
                                    int64_t nparts) {
  check_pair(x_in, y_in);
  TORCH_CHECK(nparts == 0 || nparts == 3 || nparts == 4, "ssim_fwd: nparts must be 0, 3 or 4, got ", nparts);
  const SsimWindow win = make_window(window, sigma);
  const Tensor x = x_in.contiguous(), y = y_in.contiguous();
  const int64_t B = x.size(0);
  const int H = static_cast<int>(x.size(1)), W = static_cast<int>(x.size(2)), C = static_cast<int>(x.size(3));
  Tensor s = at::empty_like(x);
  Tensor parts = at::empty({nparts, B, H, W, C}, x.options());
  if (s.numel() == 0) return {s, parts};
  float* pp = nparts > 0 ? parts.data_ptr<float>() : nullptr;
  if constexpr (kCuda) {
#ifdef IRGSPP_WITH_CUDA
    const c10::cuda::CUDAGuard guard(x.device());
    ssim_fwd_cuda(x.data_ptr<float>(), y.data_ptr<float>(), win, s.data_ptr<float>(), pp, static_cast<int>(nparts), B,
                  H, W, C, c10::cuda::getCurrentCUDAStream().stream());
#endif
  } else {
    ssim_fwd_cpu(x.data_ptr<float>(), y.data_ptr<float>(), win, s.data_ptr<float>(), pp, static_cast<int>(nparts), B, H,
                 W, C);
  }
  return {s, parts};
}

template <bool kCuda>
std::tuple<Tensor, Tensor> bwd_impl(const Tensor& x_in, const Tensor& y_in, const Tensor& parts_in,
                                    const Tensor& scale_in, int64_t window, double sigma) {
  check_pair(x_in, y_in);
  const SsimWindow win = make_window(window, sigma);
  const int64_t B = x_in.size(0);
  const int H = static_cast<int>(x_in.size(1)), W = static_cast<int>(x_in.size(2)), C = static_cast<int>(x_in.size(3));
  TORCH_CHECK(parts_in.dim() == 5 && (parts_in.size(0) == 3 || parts_in.size(0) == 4) &&
                  parts_in.sizes().slice(1) == x_in.sizes() && parts_in.scalar_type() == at::kFloat &&
                  parts_in.device() == x_in.device(),
              "ssim_bwd: parts must be float32 [3 or 4,B,H,W,C] on x's device (from ssim_fwd), got ", parts_in.sizes());
  TORCH_CHECK(scale_in.dim() == 1 && scale_in.size(0) == B && scale_in.scalar_type() == at::kFloat &&
                  scale_in.device() == x_in.device(),
              "ssim_bwd: scale must be float32 [B] on x's device, got ", scale_in.sizes());
  const Tensor x = x_in.contiguous(), y = y_in.contiguous(), parts = parts_in.contiguous(),
               scale = scale_in.contiguous();
  const int nparts = static_cast<int>(parts.size(0));
  Tensor gx = at::empty_like(x);
  Tensor gy = nparts == 4 ? at::empty_like(x) : at::empty({0}, x.options());
  if (gx.numel() == 0) return {gx, gy};
  float* gyp = nparts == 4 ? gy.data_ptr<float>() : nullptr;
  if constexpr (kCuda) {
#ifdef IRGSPP_WITH_CUDA
    const c10::cuda::CUDAGuard guard(x.device());
    ssim_bwd_cuda(x.data_ptr<float>(), y.data_ptr<float>(), parts.data_ptr<float>(), scale.data_ptr<float>(), win,
                  gx.data_ptr<float>(), gyp, nparts, B, H, W, C, c10::cuda::getCurrentCUDAStream().stream());
#endif
  } else {
    ssim_bwd_cpu(x.data_ptr<float>(), y.data_ptr<float>(), parts.data_ptr<float>(), scale.data_ptr<float>(), win,
                 gx.data_ptr<float>(), gyp, nparts, B, H, W, C);
  }
  return {gx, gy};
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(irgspp, m) {
  m.def("ssim_fwd(Tensor x, Tensor y, int window, float sigma, int nparts) -> (Tensor, Tensor)");
  m.def("ssim_bwd(Tensor x, Tensor y, Tensor parts, Tensor scale, int window, float sigma) -> (Tensor, Tensor)");
}
TORCH_LIBRARY_IMPL(irgspp, CPU, m) {
  m.impl("ssim_fwd", &fwd_impl<false>);
  m.impl("ssim_bwd", &bwd_impl<false>);
}
#ifdef IRGSPP_WITH_CUDA
TORCH_LIBRARY_IMPL(irgspp, CUDA, m) {
  m.impl("ssim_fwd", &fwd_impl<true>);
  m.impl("ssim_bwd", &bwd_impl<true>);
}
#endif

}  // namespace irgspp
