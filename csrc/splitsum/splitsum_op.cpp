// Torch glue of the fused split-sum shading op (forward and backward): schemas, checks, CPU /
// CUDA registrations. Python: irgspp.shading.splitsum.shade_splitsum(..., backend="native").
#include <ATen/ATen.h>
#include <torch/library.h>
#ifdef IRGSPP_WITH_CUDA
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#endif

#include <vector>

#include "splitsum.h"
#include "splitsum_view.h"

namespace irgspp {
namespace {

using at::Tensor;

void check_f32(const Tensor& t, const char* name, const Tensor& ref) {
  TORCH_CHECK(t.scalar_type() == at::kFloat, "splitsum_shade: ", name, " must be float32, got ", t.scalar_type());
  TORCH_CHECK(t.device() == ref.device(), "splitsum_shade: ", name, " is on ", t.device(), ", normal on ",
              ref.device());
}

// Checks every input, returns contiguous copies in `keep` and the argument block pointing at them.
SplitSumShadeArgs make_args(const Tensor& normal, const Tensor& wo, const Tensor& albedo, const Tensor& roughness,
                            const Tensor& metallic, const Tensor& fg, const Tensor& levels,
                            at::IntArrayRef level_shapes, const Tensor& irradiance, std::vector<Tensor>& keep) {
  TORCH_CHECK(normal.dim() == 2 && normal.size(1) == 3, "splitsum_shade: normal must be [P,3], got ", normal.sizes());
  const int64_t P = normal.size(0);
  const std::pair<const Tensor*, const char*> px3[] = {{&normal, "normal"}, {&wo, "wo"}, {&albedo, "albedo"}};
  for (const auto& [t, name] : px3) {
    check_f32(*t, name, normal);
    TORCH_CHECK(t->dim() == 2 && t->size(0) == P && t->size(1) == 3, "splitsum_shade: ", name, " must be [", P,
                ",3], got ", t->sizes());
  }
  const std::pair<const Tensor*, const char*> px1[] = {{&roughness, "roughness"}, {&metallic, "metallic"}};
  for (const auto& [t, name] : px1) {
    check_f32(*t, name, normal);
    TORCH_CHECK(t->dim() == 1 && t->size(0) == P, "splitsum_shade: ", name, " must be [", P, "], got ", t->sizes());
  }
  check_f32(fg, "fg", normal);
  check_f32(levels, "levels", normal);
  check_f32(irradiance, "irradiance", normal);
  TORCH_CHECK(fg.dim() == 3 && fg.size(0) >= 2 && fg.size(1) >= 2 && fg.size(2) == 2,
              "splitsum_shade: fg must be [n_mu>=2, n_r>=2, 2], got ", fg.sizes());
  TORCH_CHECK(irradiance.dim() == 3 && irradiance.size(0) >= 1 && irradiance.size(1) >= 1 && irradiance.size(2) == 3,
              "splitsum_shade: irradiance must be [H,W,3], got ", irradiance.sizes());
  keep = {normal.contiguous(), wo.contiguous(),  albedo.contiguous(),     roughness.contiguous(),
          metallic.contiguous(), fg.contiguous(), levels.contiguous(), irradiance.contiguous()};
  SplitSumShadeArgs a;
  a.normal = keep[0].data_ptr<float>();
  a.wo = keep[1].data_ptr<float>();
  a.albedo = keep[2].data_ptr<float>();
  a.roughness = keep[3].data_ptr<float>();
  a.metallic = keep[4].data_ptr<float>();
  a.P = P;
  SplitSumView& s = a.view;
  s.fg = keep[5].data_ptr<float>();
  s.n_mu = static_cast<int>(fg.size(0));
  s.n_r = static_cast<int>(fg.size(1));
  s.levels = keep[6].data_ptr<float>();
  const int64_t off = splitsum_fill_levels(s, level_shapes, "splitsum_shade");
  TORCH_CHECK(levels.dim() == 1 && levels.numel() == off, "splitsum_shade: levels must be a flat float32 [", off,
              "] tensor (the levels of level_shapes back to back), got ", levels.sizes());
  s.irradiance = EnvMapView{keep[7].data_ptr<float>(), static_cast<int>(irradiance.size(0)),
                            static_cast<int>(irradiance.size(1))};
  return a;
}

template <bool kCuda>
Tensor fwd_impl(const Tensor& normal, const Tensor& wo, const Tensor& albedo, const Tensor& roughness,
                const Tensor& metallic, const Tensor& fg, const Tensor& levels, at::IntArrayRef level_shapes,
                const Tensor& irradiance) {
  std::vector<Tensor> keep;
  const SplitSumShadeArgs a = make_args(normal, wo, albedo, roughness, metallic, fg, levels, level_shapes, irradiance,
                                        keep);
  Tensor out = at::empty({a.P, 3}, normal.options());
  if constexpr (kCuda) {
#ifdef IRGSPP_WITH_CUDA
    const c10::cuda::CUDAGuard guard(normal.device());
    splitsum_shade_fwd_cuda(a, out.data_ptr<float>(), c10::cuda::getCurrentCUDAStream().stream());
#endif
  } else {
    splitsum_shade_fwd_cpu(a, out.data_ptr<float>());
  }
  return out;
}

template <bool kCuda>
std::vector<Tensor> bwd_impl(const Tensor& grad_in, const Tensor& normal, const Tensor& wo, const Tensor& albedo,
                             const Tensor& roughness, const Tensor& metallic, const Tensor& fg, const Tensor& levels,
                             at::IntArrayRef level_shapes, const Tensor& irradiance) {
  std::vector<Tensor> keep;
  const SplitSumShadeArgs a = make_args(normal, wo, albedo, roughness, metallic, fg, levels, level_shapes, irradiance,
                                        keep);
  check_f32(grad_in, "grad", normal);
  TORCH_CHECK(grad_in.dim() == 2 && grad_in.size(0) == a.P && grad_in.size(1) == 3,
              "splitsum_shade_bwd: grad must be [", a.P, ",3], got ", grad_in.sizes());
  const Tensor grad = grad_in.contiguous();
  Tensor gn = at::empty_like(keep[0]), ga = at::empty_like(keep[2]);
  Tensor gr = at::empty_like(keep[3]), gm = at::empty_like(keep[4]);
  Tensor gl = at::zeros_like(keep[6]), gi = at::zeros_like(keep[7]);
  const SplitSumShadeGrads g{grad.data_ptr<float>(), gn.data_ptr<float>(), ga.data_ptr<float>(),
                             gr.data_ptr<float>(),   gm.data_ptr<float>(), gl.data_ptr<float>(),
                             gi.data_ptr<float>()};
  if constexpr (kCuda) {
#ifdef IRGSPP_WITH_CUDA
    const c10::cuda::CUDAGuard guard(normal.device());
    splitsum_shade_bwd_cuda(a, g, c10::cuda::getCurrentCUDAStream().stream());
#endif
  } else {
    splitsum_shade_bwd_cpu(a, g);
  }
  return {gn, ga, gr, gm, gl, gi};
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(irgspp, m) {
  m.def(
      "splitsum_shade(Tensor normal, Tensor wo, Tensor albedo, Tensor roughness, Tensor metallic, Tensor fg, "
      "Tensor levels, int[] level_shapes, Tensor irradiance) -> Tensor");
  m.def(
      "splitsum_shade_bwd(Tensor grad, Tensor normal, Tensor wo, Tensor albedo, Tensor roughness, Tensor metallic, "
      "Tensor fg, Tensor levels, int[] level_shapes, Tensor irradiance) -> Tensor[]");
}
TORCH_LIBRARY_IMPL(irgspp, CPU, m) {
  m.impl("splitsum_shade", &fwd_impl<false>);
  m.impl("splitsum_shade_bwd", &bwd_impl<false>);
}
#ifdef IRGSPP_WITH_CUDA
TORCH_LIBRARY_IMPL(irgspp, CUDA, m) {
  m.impl("splitsum_shade", &fwd_impl<true>);
  m.impl("splitsum_shade_bwd", &bwd_impl<true>);
}
#endif

}  // namespace irgspp
