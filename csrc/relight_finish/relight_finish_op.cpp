// Torch glue for the fused finish of a split-denoised relit frame (irgspp.render.finish): the
// packing of the three demodulated layers for the denoiser and, after it, their unpacking and the
// compositing. Forward only (finish runs without gradients).
#include <torch/library.h>
#include <ATen/ATen.h>
#ifdef IRGSPP_WITH_CUDA
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#endif

#include <tuple>
#include <vector>

#include "relight_finish.h"

namespace irgspp {
namespace {

void check_like(const at::Tensor& t, const char* name, at::ScalarType st, int64_t numel, const at::Device& dev) {
  TORCH_CHECK(t.scalar_type() == st, "relight_finish: ", name, " must be ", st, ", got ", t.scalar_type());
  TORCH_CHECK(t.numel() == numel, "relight_finish: ", name, " has ", t.numel(), " elements, expected ", numel);
  TORCH_CHECK(t.device() == dev, "relight_finish: ", name, " is on ", t.device(), " but direct is on ", dev);
  TORCH_CHECK(t.is_contiguous(), "relight_finish: ", name, " must be contiguous");
}

#define FIN_ARGS                                                                                          \
  const at::Tensor &direct, const at::Tensor &indirect, const at::Tensor &diffuse,                        \
      const at::Tensor &direct_diffuse, const at::Tensor &spec_albedo, const at::Tensor &spec_pref,       \
      const at::Tensor &albedo, const at::Tensor &metallic, double exposure
#define FIN_PASS direct, indirect, diffuse, direct_diffuse, spec_albedo, spec_pref, albedo, metallic, exposure

RelightFinishIn prepare(FIN_ARGS) {
  TORCH_CHECK(direct.dim() >= 1 && direct.size(-1) == 3, "relight_finish: direct must be [...,3], got ",
              direct.sizes());
  const int64_t n3 = direct.numel();
  const auto dev = direct.device();
  check_like(direct, "direct", at::kFloat, n3, dev);
  check_like(indirect, "indirect", at::kFloat, n3, dev);
  check_like(diffuse, "diffuse", at::kFloat, n3, dev);
  check_like(direct_diffuse, "direct_diffuse", at::kFloat, n3, dev);
  check_like(spec_albedo, "specular_albedo", at::kFloat, n3, dev);
  check_like(spec_pref, "specular_prefiltered", at::kFloat, n3, dev);
  check_like(albedo, "albedo", at::kFloat, n3, dev);
  check_like(metallic, "metallic", at::kFloat, n3 / 3, dev);
  return RelightFinishIn{direct.data_ptr<float>(),      indirect.data_ptr<float>(),  diffuse.data_ptr<float>(),
                         direct_diffuse.data_ptr<float>(), spec_albedo.data_ptr<float>(), spec_pref.data_ptr<float>(),
                         albedo.data_ptr<float>(),      metallic.data_ptr<float>(),  static_cast<float>(exposure),
                         n3 / 3};
}

at::Tensor alloc_packed(const at::Tensor& direct) {
  std::vector<int64_t> shape(direct.sizes().begin(), direct.sizes().end());
  shape.back() = RELIGHT_FINISH_PACKED;
  return at::empty(shape, direct.options());
}

RelightFinishOut prepare_out(const RelightFinishIn& in, const at::Tensor& direct, const at::Tensor& filtered,
                             const at::Tensor& guide, const at::Tensor& mask, const at::Tensor& alpha,
                             const at::Tensor& background, at::Tensor* radiance, at::Tensor* image) {
  const auto dev = direct.device();
  check_like(filtered, "filtered", at::kFloat, RELIGHT_FINISH_PACKED * in.P, dev);
  check_like(guide, "guide", at::kFloat, 4 * in.P, dev);
  TORCH_CHECK(mask.scalar_type() == at::kBool || mask.scalar_type() == at::kByte,
              "relight_finish: mask must be bool or uint8, got ", mask.scalar_type());
  check_like(mask, "mask", mask.scalar_type(), in.P, dev);
  check_like(alpha, "alpha", at::kFloat, in.P, dev);
  check_like(background, "background", at::kFloat, 3 * in.P, dev);
  *radiance = at::empty_like(direct);
  *image = at::empty_like(direct);
  return RelightFinishOut{filtered.data_ptr<float>(),
                          guide.data_ptr<float>(),
                          static_cast<const uint8_t*>(mask.data_ptr()),
                          alpha.data_ptr<float>(),
                          background.data_ptr<float>(),
                          radiance->data_ptr<float>(),
                          image->data_ptr<float>()};
}

#define UNPACK_ARGS                                                                                      \
  const at::Tensor &filtered, FIN_ARGS, const at::Tensor &guide, const at::Tensor &mask, const at::Tensor &alpha, \
      const at::Tensor &background

at::Tensor pack_cpu_impl(FIN_ARGS) {
  const RelightFinishIn in = prepare(FIN_PASS);
  at::Tensor packed = alloc_packed(direct);
  relight_finish_pack_cpu(in, packed.data_ptr<float>());
  return packed;
}

std::tuple<at::Tensor, at::Tensor> unpack_cpu_impl(UNPACK_ARGS) {
  const RelightFinishIn in = prepare(FIN_PASS);
  at::Tensor radiance, image;
  const RelightFinishOut o = prepare_out(in, direct, filtered, guide, mask, alpha, background, &radiance, &image);
  relight_finish_unpack_cpu(in, o);
  return {radiance, image};
}

#ifdef IRGSPP_WITH_CUDA
at::Tensor pack_cuda_impl(FIN_ARGS) {
  const c10::cuda::CUDAGuard guard(direct.device());
  const RelightFinishIn in = prepare(FIN_PASS);
  at::Tensor packed = alloc_packed(direct);
  relight_finish_pack_cuda(in, packed.data_ptr<float>(), c10::cuda::getCurrentCUDAStream().stream());
  return packed;
}

std::tuple<at::Tensor, at::Tensor> unpack_cuda_impl(UNPACK_ARGS) {
  const c10::cuda::CUDAGuard guard(direct.device());
  const RelightFinishIn in = prepare(FIN_PASS);
  at::Tensor radiance, image;
  const RelightFinishOut o = prepare_out(in, direct, filtered, guide, mask, alpha, background, &radiance, &image);
  relight_finish_unpack_cuda(in, o, c10::cuda::getCurrentCUDAStream().stream());
  return {radiance, image};
}
#endif

}  // namespace

TORCH_LIBRARY_FRAGMENT(irgspp, m) {
  m.def(
      "relight_finish_pack(Tensor direct, Tensor indirect, Tensor diffuse, Tensor direct_diffuse, "
      "Tensor specular_albedo, Tensor specular_prefiltered, Tensor albedo, Tensor metallic, float exposure) "
      "-> Tensor");
  m.def(
      "relight_finish_unpack(Tensor filtered, Tensor direct, Tensor indirect, Tensor diffuse, "
      "Tensor direct_diffuse, Tensor specular_albedo, Tensor specular_prefiltered, Tensor albedo, "
      "Tensor metallic, float exposure, Tensor guide, Tensor mask, Tensor alpha, Tensor background) "
      "-> (Tensor, Tensor)");
}
TORCH_LIBRARY_IMPL(irgspp, CPU, m) {
  m.impl("relight_finish_pack", &pack_cpu_impl);
  m.impl("relight_finish_unpack", &unpack_cpu_impl);
}
#ifdef IRGSPP_WITH_CUDA
TORCH_LIBRARY_IMPL(irgspp, CUDA, m) {
  m.impl("relight_finish_pack", &pack_cuda_impl);
  m.impl("relight_finish_unpack", &unpack_cuda_impl);
}
#endif

}  // namespace irgspp
