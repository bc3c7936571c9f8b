#include "relight.h"

namespace irgspp {

namespace {

// Dynamic chunks: background rows cost nothing, object rows cost S ray queries per pixel.
template <class View>
void relight_cpu_view(const RelightArgs& a, const RelightOut& o) {
  const int64_t P = a.H * a.W;
  if (a.schedule != RELIGHT_SCHEDULE_TWO_PASS) {
#pragma omp parallel for schedule(dynamic, 64)
    for (int64_t p = 0; p < P; ++p) relight_pixel<View>(a, o, p);
    return;
  }
  for (int64_t p0 = 0; p0 < P; p0 += a.band_rows * a.W) {
    const int64_t p1 = p0 + a.band_rows * a.W < P ? p0 + a.band_rows * a.W : P;
#pragma omp parallel for schedule(dynamic, 64)
    for (int64_t p = p0; p < p1; ++p) relight_trace_pixel<View>(a, p);
#pragma omp parallel for schedule(dynamic, 64)
    for (int64_t p = p0; p < p1; ++p) relight_pixel<View, RelightStored>(a, o, p);
  }
}

}  // namespace

void relight_cpu(const RelightArgs& a, const RelightOut& o) {
  if (a.bvh_width == 4) {
    relight_cpu_view<MeshBvh4View>(a, o);
  } else if (a.bvh_width == 8) {
    relight_cpu_view<MeshBvh8qView>(a, o);
  } else {
    relight_cpu_view<MeshBvhView>(a, o);
  }
}

}  // namespace irgspp
