#include "irgspp/numerics.h"
#include "smoke.h"

namespace irgspp {

void smoke_normalize_cpu(const float* v, float* out, int64_t n) {
  for (int64_t i = 0; i < n; ++i) {
    const Vec3 r = safe_normalize(make_vec3(v[3 * i], v[3 * i + 1], v[3 * i + 2]));
    out[3 * i] = r.x;
    out[3 * i + 1] = r.y;
    out[3 * i + 2] = r.z;
  }
}

}  // namespace irgspp
