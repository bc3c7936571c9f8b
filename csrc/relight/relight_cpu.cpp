#include "relight.h"

namespace irgspp {

void relight_cpu(const RelightArgs& a, const RelightOut& o) {
  const int64_t P = a.H * a.W;
  // Dynamic chunks: background rows cost nothing, object rows cost S ray queries per pixel.
  if (a.bvh_width == 4) {
#pragma omp parallel for schedule(dynamic, 64)
    for (int64_t p = 0; p < P; ++p) relight_pixel<MeshBvh4View>(a, o, p);
  } else if (a.bvh_width == 8) {
#pragma omp parallel for schedule(dynamic, 64)
    for (int64_t p = 0; p < P; ++p) relight_pixel<MeshBvh8qView>(a, o, p);
  } else {
#pragma omp parallel for schedule(dynamic, 64)
    for (int64_t p = 0; p < P; ++p) relight_pixel<MeshBvhView>(a, o, p);
  }
}

}  // namespace irgspp
