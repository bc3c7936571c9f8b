// One pixel of the fused split-sum op, forward and backward, shared by the CPU and CUDA loops.
#pragma once

#include "irgspp/splitsum_grad.h"
#include "splitsum.h"

namespace irgspp {

IRGS_HD Vec3 splitsum_load3(const float* p, int64_t i) { return make_vec3(p[3 * i], p[3 * i + 1], p[3 * i + 2]); }

IRGS_HD void splitsum_px_fwd(const SplitSumShadeArgs& a, int64_t i, float* out) {
  const Vec3 v = splitsum_shade(a.view, splitsum_load3(a.normal, i), splitsum_load3(a.wo, i),
                                splitsum_load3(a.albedo, i), a.roughness[i], a.metallic[i]);
  out[3 * i] = v.x;
  out[3 * i + 1] = v.y;
  out[3 * i + 2] = v.z;
}

template <class AddF>
IRGS_HD void splitsum_px_bwd(const SplitSumShadeArgs& a, const SplitSumShadeGrads& g, int64_t i, AddF add) {
  const SplitSumGrad r =
      splitsum_shade_bwd(a.view, splitsum_load3(a.normal, i), splitsum_load3(a.wo, i), splitsum_load3(a.albedo, i),
                         a.roughness[i], a.metallic[i], splitsum_load3(g.grad, i), g.levels, g.irradiance, add);
  g.normal[3 * i] = r.normal.x;
  g.normal[3 * i + 1] = r.normal.y;
  g.normal[3 * i + 2] = r.normal.z;
  g.albedo[3 * i] = r.albedo.x;
  g.albedo[3 * i + 1] = r.albedo.y;
  g.albedo[3 * i + 2] = r.albedo.z;
  g.roughness[i] = r.roughness;
  g.metallic[i] = r.metallic;
}

}  // namespace irgspp
