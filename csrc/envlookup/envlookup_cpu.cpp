// CPU env lookup op: OpenMP over directions; texel gradients with atomic adds.
#include "envlookup.h"

#include "envlookup_px.h"

namespace irgspp {

void env_lookup_fwd_cpu(const float* data, int H, int W, const float* dirs, int64_t N, float* out) {
#pragma omp parallel for schedule(static)
  for (int64_t i = 0; i < N; ++i) env_lookup_one(data, H, W, dirs, i, out);
}

void env_lookup_bwd_cpu(const float* grad, int H, int W, const float* dirs, int64_t N, float* grad_data) {
  const auto add = [](float* p, float v) {
#pragma omp atomic
    *p += v;
  };
#pragma omp parallel for schedule(static)
  for (int64_t i = 0; i < N; ++i) env_lookup_one_bwd(grad, H, W, dirs, i, grad_data, add);
}

}  // namespace irgspp
