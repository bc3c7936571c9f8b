// Torch glue for the smoke op (schema, CPU and CUDA registrations).
#include <torch/library.h>
#include <ATen/ATen.h>
#ifdef IRGSPP_WITH_CUDA
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#endif

#include "smoke.h"

namespace irgspp {
namespace {

void check_input(const at::Tensor& v) {
  TORCH_CHECK(v.dim() == 2 && v.size(1) == 3, "smoke_normalize: v must be [R,3], got ", v.sizes());
  TORCH_CHECK(v.scalar_type() == at::kFloat, "smoke_normalize: v must be float32, got ", v.scalar_type());
}

at::Tensor smoke_normalize_cpu_impl(const at::Tensor& v_in) {
  check_input(v_in);
  const at::Tensor v = v_in.contiguous();
  at::Tensor out = at::empty_like(v);
  smoke_normalize_cpu(v.data_ptr<float>(), out.data_ptr<float>(), v.size(0));
  return out;
}

#ifdef IRGSPP_WITH_CUDA
at::Tensor smoke_normalize_cuda_impl(const at::Tensor& v_in) {
  check_input(v_in);
  const c10::cuda::CUDAGuard guard(v_in.device());
  const at::Tensor v = v_in.contiguous();
  at::Tensor out = at::empty_like(v);
  smoke_normalize_cuda(v.data_ptr<float>(), out.data_ptr<float>(), v.size(0),
                       c10::cuda::getCurrentCUDAStream().stream());
  return out;
}
#endif

}  // namespace

TORCH_LIBRARY_FRAGMENT(irgspp, m) { m.def("smoke_normalize(Tensor v) -> Tensor"); }
TORCH_LIBRARY_IMPL(irgspp, CPU, m) { m.impl("smoke_normalize", &smoke_normalize_cpu_impl); }
#ifdef IRGSPP_WITH_CUDA
TORCH_LIBRARY_IMPL(irgspp, CUDA, m) { m.impl("smoke_normalize", &smoke_normalize_cuda_impl); }
#endif

}  // namespace irgspp
