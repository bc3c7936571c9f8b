#include "shading.h"

namespace irgspp {

void shade_env_mis_cpu(const ShadeEnvArgs& a, float* out) {
#pragma omp parallel for schedule(dynamic, 64)
  for (int64_t p = 0; p < a.P; ++p) shade_env_mis_pixel(a, p, out);
}

void shade_env_stratified_cpu(const ShadeEnvArgs& a, const StratifiedParams& st, float* out) {
#pragma omp parallel for schedule(dynamic, 64)
  for (int64_t p = 0; p < a.P; ++p) shade_env_stratified_pixel(a, st, p, out);
}

void mis_sample_debug_cpu(const ShadeEnvArgs& a, const MisDebugOut& o) {
#pragma omp parallel for schedule(dynamic, 64)
  for (int64_t p = 0; p < a.P; ++p) mis_debug_pixel(a, p, o);
}

void mis_directions_cpu(const ShadeEnvArgs& a, const MisDirsOut& o) {
#pragma omp parallel for schedule(dynamic, 64)
  for (int64_t p = 0; p < a.P; ++p) mis_directions_pixel(a, p, o);
}

}  // namespace irgspp
