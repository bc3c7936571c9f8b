// Torch glue of depth_to_normal: schemas and CPU / CUDA registrations.
#include <ATen/ATen.h>
#include <torch/library.h>
#ifdef IRGSPP_WITH_CUDA
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#endif

#include "depth_normal.h"

namespace irgspp {
namespace {

using at::Tensor;

void check_inputs(const Tensor& depth, const Tensor& Ks, const Tensor& viewmats) {
  TORCH_CHECK(depth.dim() == 3, "depth_normal: depth must be [C,H,W], got ", depth.sizes());
  const int64_t C = depth.size(0);
  for (const auto& [t, name] : {std::pair<const Tensor&, const char*>{depth, "depth"}, {Ks, "Ks"}, {viewmats, "viewmats"}}) {
    TORCH_CHECK(t.scalar_type() == at::kFloat, "depth_normal: ", name, " must be float32, got ", t.scalar_type());
    TORCH_CHECK(t.device() == depth.device(), "depth_normal: ", name, " is on ", t.device(), ", depth on ",
                depth.device());
  }
  TORCH_CHECK(Ks.dim() == 3 && Ks.size(0) == C && Ks.size(1) == 3 && Ks.size(2) == 3,
              "depth_normal: Ks must be [C,3,3] with C = ", C, ", got ", Ks.sizes());
  TORCH_CHECK(viewmats.dim() == 3 && viewmats.size(0) == C && viewmats.size(1) == 4 && viewmats.size(2) == 4,
              "depth_normal: viewmats must be [C,4,4] with C = ", C, ", got ", viewmats.sizes());
  TORCH_CHECK(depth.size(1) < (int64_t(1) << 30) && depth.size(2) < (int64_t(1) << 30), "depth_normal: image too large");
}

template <bool kCuda>
Tensor fwd_impl(const Tensor& depth_in, const Tensor& Ks_in, const Tensor& vm_in) {
  check_inputs(depth_in, Ks_in, vm_in);
  const Tensor depth = depth_in.contiguous(), Ks = Ks_in.contiguous(), vm = vm_in.contiguous();
  const int64_t C = depth.size(0);
  const int H = static_cast<int>(depth.size(1)), W = static_cast<int>(depth.size(2));
  Tensor normal = at::empty({C, H, W, 3}, depth.options());
  if constexpr (kCuda) {
#ifdef IRGSPP_WITH_CUDA
    const c10::cuda::CUDAGuard guard(depth.device());
    depth_normal_fwd_cuda(depth.data_ptr<float>(), Ks.data_ptr<float>(), vm.data_ptr<float>(), normal.data_ptr<float>(),
                          C, H, W, c10::cuda::getCurrentCUDAStream().stream());
#endif
  } else {
    depth_normal_fwd_cpu(depth.data_ptr<float>(), Ks.data_ptr<float>(), vm.data_ptr<float>(), normal.data_ptr<float>(),
                         C, H, W);
  }
  return normal;
}

template <bool kCuda>
Tensor bwd_impl(const Tensor& depth_in, const Tensor& Ks_in, const Tensor& vm_in, const Tensor& grad_in) {
  check_inputs(depth_in, Ks_in, vm_in);
  const Tensor depth = depth_in.contiguous(), Ks = Ks_in.contiguous(), vm = vm_in.contiguous();
  const int64_t C = depth.size(0);
  const int H = static_cast<int>(depth.size(1)), W = static_cast<int>(depth.size(2));
  TORCH_CHECK(grad_in.scalar_type() == at::kFloat && grad_in.device() == depth.device() &&
                  grad_in.sizes() == at::IntArrayRef({C, H, W, 3}),
              "depth_normal_bwd: grad must be float32 [C,H,W,3] on the depth's device, got ", grad_in.sizes());
  const Tensor grad = grad_in.contiguous();
  Tensor gd = at::empty({C, H, W}, depth.options());
  if constexpr (kCuda) {
#ifdef IRGSPP_WITH_CUDA
    const c10::cuda::CUDAGuard guard(depth.device());
    depth_normal_bwd_cuda(depth.data_ptr<float>(), Ks.data_ptr<float>(), vm.data_ptr<float>(), grad.data_ptr<float>(),
                          gd.data_ptr<float>(), C, H, W, c10::cuda::getCurrentCUDAStream().stream());
#endif
  } else {
    depth_normal_bwd_cpu(depth.data_ptr<float>(), Ks.data_ptr<float>(), vm.data_ptr<float>(), grad.data_ptr<float>(),
                         gd.data_ptr<float>(), C, H, W);
  }
  return gd;
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(irgspp, m) {
  m.def("depth_normal(Tensor depth, Tensor Ks, Tensor viewmats) -> Tensor");
  m.def("depth_normal_bwd(Tensor depth, Tensor Ks, Tensor viewmats, Tensor grad_normal) -> Tensor");
}
TORCH_LIBRARY_IMPL(irgspp, CPU, m) {
  m.impl("depth_normal", &fwd_impl<false>);
  m.impl("depth_normal_bwd", &bwd_impl<false>);
}
#ifdef IRGSPP_WITH_CUDA
TORCH_LIBRARY_IMPL(irgspp, CUDA, m) {
  m.impl("depth_normal", &fwd_impl<true>);
  m.impl("depth_normal_bwd", &bwd_impl<true>);
}
#endif

}  // namespace irgspp
