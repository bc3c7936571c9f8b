// One direction of the env lookup op, forward and backward, shared by the CPU and CUDA loops.
#pragma once

#include "irgspp/env_sampling.h"
#include "irgspp/splitsum_grad.h"

namespace irgspp {

IRGS_HD void env_lookup_one(const float* data, int H, int W, const float* dirs, int64_t i, float* out) {
  const Vec3 v = env_lookup(EnvMapView{data, H, W}, make_vec3(dirs[3 * i], dirs[3 * i + 1], dirs[3 * i + 2]));
  out[3 * i] = v.x;
  out[3 * i + 1] = v.y;
  out[3 * i + 2] = v.z;
}

template <class AddF>
IRGS_HD void env_lookup_one_bwd(const float* grad, int H, int W, const float* dirs, int64_t i, float* grad_data,
                                AddF add) {
  const EnvTap t = env_tap(EnvMapView{nullptr, H, W}, make_vec3(dirs[3 * i], dirs[3 * i + 1], dirs[3 * i + 2]));
  env_tap_scatter(grad_data, t, make_vec3(grad[3 * i], grad[3 * i + 1], grad[3 * i + 2]), add);
}

}  // namespace irgspp
