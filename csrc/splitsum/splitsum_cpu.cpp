// CPU fused split-sum shading: the per-pixel header code, OpenMP over pixels; texel gradients
// with atomic adds.
#include "splitsum_px.h"

namespace irgspp {

void splitsum_shade_fwd_cpu(const SplitSumShadeArgs& a, float* out) {
#pragma omp parallel for schedule(static)
  for (int64_t i = 0; i < a.P; ++i) splitsum_px_fwd(a, i, out);
}

void splitsum_shade_bwd_cpu(const SplitSumShadeArgs& a, const SplitSumShadeGrads& g) {
  const auto add = [](float* p, float v) {
#pragma omp atomic
    *p += v;
  };
#pragma omp parallel for schedule(static)
  for (int64_t i = 0; i < a.P; ++i) splitsum_px_bwd(a, g, i, add);
}

}  // namespace irgspp
