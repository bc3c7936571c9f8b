// Torch glue for the cross-bilateral denoiser: guide buffers, and the whole cascade (forward or
// transposed) in one call so a frame costs one dispatch from Python.
#include <torch/library.h>
#include <ATen/ATen.h>
#ifdef IRGSPP_WITH_CUDA
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#endif

#include <cstdint>
#include <optional>
#include <tuple>

#include "denoise.h"

namespace irgspp {
namespace {

constexpr int64_t kMaxBatchCuda = 65535;  // grid.z

void check_f32(const at::Tensor& t, const char* name) {
  TORCH_CHECK(t.scalar_type() == at::kFloat, "denoise: ", name, " must be float32, got ", t.scalar_type());
}

void check_guides_input(const at::Tensor& depth, const at::Tensor& normal, const std::optional<at::Tensor>& mask) {
  TORCH_CHECK(depth.dim() == 3, "denoise_guides: depth must be [B,H,W], got ", depth.sizes());
  TORCH_CHECK(normal.dim() == 4 && normal.size(3) == 3 && normal.size(0) == depth.size(0) &&
                  normal.size(1) == depth.size(1) && normal.size(2) == depth.size(2),
              "denoise_guides: normal must be [B,H,W,3] matching depth ", depth.sizes(), ", got ", normal.sizes());
  check_f32(depth, "depth");
  check_f32(normal, "normal");
  TORCH_CHECK(normal.device() == depth.device(), "denoise_guides: normal and depth on different devices");
  if (mask.has_value()) {
    TORCH_CHECK(mask->sizes() == depth.sizes(), "denoise_guides: mask must be [B,H,W] like depth, got ",
                mask->sizes());
    TORCH_CHECK(mask->scalar_type() == at::kBool || mask->scalar_type() == at::kByte,
                "denoise_guides: mask must be bool or uint8, got ", mask->scalar_type());
    TORCH_CHECK(mask->device() == depth.device(), "denoise_guides: mask and depth on different devices");
  }
}

void check_filter_input(const at::Tensor& color, const at::Tensor& guide, const at::Tensor& slope, int64_t mode,
                        int64_t iterations, int64_t radius, double sigma_spatial, double sigma_z, double sigma_n) {
  TORCH_CHECK(color.dim() == 4 && color.size(3) >= 1 && color.size(3) <= DENOISE_MAX_CHANNELS,
              "denoise_filter: color must be [B,H,W,C] with 1 <= C <= ", DENOISE_MAX_CHANNELS, ", got ",
              color.sizes());
  const auto B = color.size(0), H = color.size(1), W = color.size(2);
  TORCH_CHECK(guide.dim() == 4 && guide.size(0) == B && guide.size(1) == H && guide.size(2) == W &&
                  guide.size(3) == 4,
              "denoise_filter: guide must be [B,H,W,4] matching color, got ", guide.sizes());
  TORCH_CHECK(slope.dim() == 4 && slope.size(0) == B && slope.size(1) == H && slope.size(2) == W &&
                  slope.size(3) == 2,
              "denoise_filter: slope must be [B,H,W,2] matching color, got ", slope.sizes());
  check_f32(color, "color");
  check_f32(guide, "guide");
  check_f32(slope, "slope");
  TORCH_CHECK(guide.device() == color.device() && slope.device() == color.device(),
              "denoise_filter: color, guide and slope must be on one device");
  TORCH_CHECK(mode == DENOISE_MODE_ATROUS || mode == DENOISE_MODE_WIDE, "denoise_filter: bad mode ", mode);
  TORCH_CHECK(H < (1 << 30) && W < (1 << 30), "denoise_filter: image too large");
  if (mode == DENOISE_MODE_ATROUS) {
    TORCH_CHECK(iterations >= 0 && iterations <= 16, "denoise_filter: iterations must be in [0,16], got ",
                iterations);
  } else {
    TORCH_CHECK(radius >= 0 && radius <= 64 && sigma_spatial > 0.0, "denoise_filter: wide window needs radius in "
                "[0,64] and sigma_spatial > 0, got ", radius, ", ", sigma_spatial);
  }
  TORCH_CHECK(sigma_z >= 0.0 && sigma_n >= 0.0, "denoise_filter: sigma_z and sigma_n must be >= 0");
}

using PassFn = void (*)(const BilateralPass&, int, const float*, const float*, const float*, float*, int, int64_t,
                        int, int, void*);

// Forward: passes 0..K-1 in order. Transposed: passes K-1..0, each as (normalise, scatter).
at::Tensor run_cascade(const at::Tensor& color_in, const at::Tensor& guide_in, const at::Tensor& slope_in,
                       int64_t mode, int64_t iterations, int64_t radius, double sigma_spatial, double sigma_z,
                       double sigma_n, bool transpose, PassFn pass, void* stream) {
  const at::Tensor color = color_in.contiguous(), slope = slope_in.contiguous();
  // The kernels read a guide pixel as one 16-byte vector: a view at an odd storage offset is copied.
  at::Tensor guide = guide_in.contiguous();
  if (reinterpret_cast<uintptr_t>(guide.data_ptr()) % 16 != 0) guide = guide.clone();
  const int64_t B = color.size(0);
  const int H = static_cast<int>(color.size(1)), W = static_cast<int>(color.size(2));
  const int C = static_cast<int>(color.size(3));
  const int passes = mode == DENOISE_MODE_ATROUS ? static_cast<int>(iterations) : 1;
  if (passes == 0) return color.clone();
  at::Tensor a = at::empty_like(color), b = at::empty_like(color);
  at::Tensor u = transpose ? at::empty_like(color) : at::Tensor();  // g / sum of weights, per pass
  const float* src = color.data_ptr<float>();
  const float* g = guide.data_ptr<float>();
  const float* s = slope.data_ptr<float>();
  for (int k = 0; k < passes; ++k) {
    const int it = transpose ? passes - 1 - k : k;
    const BilateralPass P = make_bilateral_pass(static_cast<int>(mode), it, static_cast<int>(radius),
                                                static_cast<float>(sigma_spatial), static_cast<float>(sigma_z),
                                                static_cast<float>(sigma_n));
    if (!transpose) {
      pass(P, DENOISE_PASS_FORWARD, g, s, src, a.data_ptr<float>(), C, B, H, W, stream);
    } else {
      pass(P, DENOISE_PASS_NORMALIZE, g, s, src, u.data_ptr<float>(), C, B, H, W, stream);
      pass(P, DENOISE_PASS_SCATTER, g, s, u.data_ptr<float>(), a.data_ptr<float>(), C, B, H, W, stream);
    }
    src = a.data_ptr<float>();
    std::swap(a, b);  // the result is now in b; a is free
  }
  return b;
}

void pass_cpu(const BilateralPass& P, int kind, const float* g, const float* s, const float* in, float* out, int C,
              int64_t B, int H, int W, void*) {
  denoise_pass_cpu(P, kind, g, s, in, out, C, B, H, W);
}

const uint8_t* mask_ptr(const std::optional<at::Tensor>& m) {
  return m.has_value() ? reinterpret_cast<const uint8_t*>(m->data_ptr()) : nullptr;
}

std::tuple<at::Tensor, at::Tensor> denoise_guides_cpu_impl(const at::Tensor& depth_in, const at::Tensor& normal_in,
                                                           const std::optional<at::Tensor>& mask_in) {
  check_guides_input(depth_in, normal_in, mask_in);
  const at::Tensor depth = depth_in.contiguous(), normal = normal_in.contiguous();
  std::optional<at::Tensor> mask;
  if (mask_in.has_value()) mask = mask_in->contiguous();
  const int64_t B = depth.size(0), H = depth.size(1), W = depth.size(2);
  at::Tensor guide = at::empty({B, H, W, 4}, depth.options());
  at::Tensor slope = at::empty({B, H, W, 2}, depth.options());
  denoise_guides_cpu(depth.data_ptr<float>(), normal.data_ptr<float>(), mask_ptr(mask), guide.data_ptr<float>(),
                     slope.data_ptr<float>(), B, static_cast<int>(H), static_cast<int>(W));
  return {guide, slope};
}

at::Tensor denoise_filter_cpu_impl(const at::Tensor& color, const at::Tensor& guide, const at::Tensor& slope,
                                   int64_t mode, int64_t iterations, int64_t radius, double sigma_spatial,
                                   double sigma_z, double sigma_n, bool transpose) {
  check_filter_input(color, guide, slope, mode, iterations, radius, sigma_spatial, sigma_z, sigma_n);
  return run_cascade(color, guide, slope, mode, iterations, radius, sigma_spatial, sigma_z, sigma_n, transpose,
                     &pass_cpu, nullptr);
}

#ifdef IRGSPP_WITH_CUDA
void pass_cuda(const BilateralPass& P, int kind, const float* g, const float* s, const float* in, float* out, int C,
               int64_t B, int H, int W, void* stream) {
  denoise_pass_cuda(P, kind, g, s, in, out, C, B, H, W, stream);
}

std::tuple<at::Tensor, at::Tensor> denoise_guides_cuda_impl(const at::Tensor& depth_in, const at::Tensor& normal_in,
                                                            const std::optional<at::Tensor>& mask_in) {
  check_guides_input(depth_in, normal_in, mask_in);
  TORCH_CHECK(depth_in.size(0) <= kMaxBatchCuda, "denoise_guides: batch too large for CUDA grid");
  const c10::cuda::CUDAGuard guard(depth_in.device());
  const at::Tensor depth = depth_in.contiguous(), normal = normal_in.contiguous();
  std::optional<at::Tensor> mask;
  if (mask_in.has_value()) mask = mask_in->contiguous();
  const int64_t B = depth.size(0), H = depth.size(1), W = depth.size(2);
  at::Tensor guide = at::empty({B, H, W, 4}, depth.options());
  at::Tensor slope = at::empty({B, H, W, 2}, depth.options());
  denoise_guides_cuda(depth.data_ptr<float>(), normal.data_ptr<float>(), mask_ptr(mask), guide.data_ptr<float>(),
                      slope.data_ptr<float>(), B, static_cast<int>(H), static_cast<int>(W),
                      c10::cuda::getCurrentCUDAStream().stream());
  return {guide, slope};
}

at::Tensor denoise_filter_cuda_impl(const at::Tensor& color, const at::Tensor& guide, const at::Tensor& slope,
                                    int64_t mode, int64_t iterations, int64_t radius, double sigma_spatial,
                                    double sigma_z, double sigma_n, bool transpose) {
  check_filter_input(color, guide, slope, mode, iterations, radius, sigma_spatial, sigma_z, sigma_n);
  TORCH_CHECK(color.size(0) <= kMaxBatchCuda, "denoise_filter: batch too large for CUDA grid");
  const c10::cuda::CUDAGuard guard(color.device());
  return run_cascade(color, guide, slope, mode, iterations, radius, sigma_spatial, sigma_z, sigma_n, transpose,
                     &pass_cuda, c10::cuda::getCurrentCUDAStream().stream());
}
#endif

}  // namespace

TORCH_LIBRARY_FRAGMENT(irgspp, m) {
  m.def("denoise_guides(Tensor depth, Tensor normal, Tensor? mask) -> (Tensor, Tensor)");
  m.def(
      "denoise_filter(Tensor color, Tensor guide, Tensor slope, int mode, int iterations, int radius, "
      "float sigma_spatial, float sigma_z, float sigma_n, bool transpose) -> Tensor");
}
TORCH_LIBRARY_IMPL(irgspp, CPU, m) {
  m.impl("denoise_guides", &denoise_guides_cpu_impl);
  m.impl("denoise_filter", &denoise_filter_cpu_impl);
}
#ifdef IRGSPP_WITH_CUDA
TORCH_LIBRARY_IMPL(irgspp, CUDA, m) {
  m.impl("denoise_guides", &denoise_guides_cuda_impl);
  m.impl("denoise_filter", &denoise_filter_cuda_impl);
}
#endif

}  // namespace irgspp
