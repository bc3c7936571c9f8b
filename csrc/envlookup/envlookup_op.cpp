// Torch glue of the env lookup op (forward; backward w.r.t. the map): schemas, checks, CPU / CUDA.
// Python: irgspp.envmap.EnvMap.lookup(dirs, backend="native").
#include <ATen/ATen.h>
#include <torch/library.h>
#ifdef IRGSPP_WITH_CUDA
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#endif

#include "envlookup.h"

namespace irgspp {
namespace {

using at::Tensor;

void check(const Tensor& data, const Tensor& dirs) {
  TORCH_CHECK(data.scalar_type() == at::kFloat && dirs.scalar_type() == at::kFloat,
              "env_lookup: data and dirs must be float32, got ", data.scalar_type(), " and ", dirs.scalar_type());
  TORCH_CHECK(data.device() == dirs.device(), "env_lookup: data is on ", data.device(), ", dirs on ", dirs.device());
  TORCH_CHECK(data.dim() == 3 && data.size(2) == 3 && data.size(0) >= 1 && data.size(1) >= 1 &&
                  data.size(0) * data.size(1) < (int64_t(1) << 31),
              "env_lookup: data must be [H,W,3], got ", data.sizes());
  TORCH_CHECK(dirs.dim() == 2 && dirs.size(1) == 3, "env_lookup: dirs must be [N,3], got ", dirs.sizes());
}

template <bool kCuda>
Tensor fwd_impl(const Tensor& data_in, const Tensor& dirs_in) {
  check(data_in, dirs_in);
  const Tensor data = data_in.contiguous(), dirs = dirs_in.contiguous();
  const int H = static_cast<int>(data.size(0)), W = static_cast<int>(data.size(1));
  Tensor out = at::empty({dirs.size(0), 3}, dirs.options());
  if constexpr (kCuda) {
#ifdef IRGSPP_WITH_CUDA
    const c10::cuda::CUDAGuard guard(dirs.device());
    env_lookup_fwd_cuda(data.data_ptr<float>(), H, W, dirs.data_ptr<float>(), dirs.size(0), out.data_ptr<float>(),
                        c10::cuda::getCurrentCUDAStream().stream());
#endif
  } else {
    env_lookup_fwd_cpu(data.data_ptr<float>(), H, W, dirs.data_ptr<float>(), dirs.size(0), out.data_ptr<float>());
  }
  return out;
}

template <bool kCuda>
Tensor bwd_impl(const Tensor& grad_in, const Tensor& data_in, const Tensor& dirs_in) {
  check(data_in, dirs_in);
  TORCH_CHECK(grad_in.scalar_type() == at::kFloat && grad_in.device() == dirs_in.device() &&
                  grad_in.sizes() == dirs_in.sizes(),
              "env_lookup_bwd: grad must be float32 ", dirs_in.sizes(), " on ", dirs_in.device(), ", got ",
              grad_in.sizes());
  const Tensor grad = grad_in.contiguous(), dirs = dirs_in.contiguous();
  const int H = static_cast<int>(data_in.size(0)), W = static_cast<int>(data_in.size(1));
  Tensor gd = at::zeros({H, W, 3}, dirs.options());
  if constexpr (kCuda) {
#ifdef IRGSPP_WITH_CUDA
    const c10::cuda::CUDAGuard guard(dirs.device());
    env_lookup_bwd_cuda(grad.data_ptr<float>(), H, W, dirs.data_ptr<float>(), dirs.size(0), gd.data_ptr<float>(),
                        c10::cuda::getCurrentCUDAStream().stream());
#endif
  } else {
    env_lookup_bwd_cpu(grad.data_ptr<float>(), H, W, dirs.data_ptr<float>(), dirs.size(0), gd.data_ptr<float>());
  }
  return gd;
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(irgspp, m) {
  m.def("env_lookup(Tensor data, Tensor dirs) -> Tensor");
  m.def("env_lookup_bwd(Tensor grad, Tensor data, Tensor dirs) -> Tensor");
}
TORCH_LIBRARY_IMPL(irgspp, CPU, m) {
  m.impl("env_lookup", &fwd_impl<false>);
  m.impl("env_lookup_bwd", &bwd_impl<false>);
}
#ifdef IRGSPP_WITH_CUDA
TORCH_LIBRARY_IMPL(irgspp, CUDA, m) {
  m.impl("env_lookup", &fwd_impl<true>);
  m.impl("env_lookup_bwd", &bwd_impl<true>);
}
#endif

}  // namespace irgspp
