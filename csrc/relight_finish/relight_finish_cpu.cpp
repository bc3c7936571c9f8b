#include "relight_finish.h"

namespace irgspp {

void relight_finish_pack_cpu(const RelightFinishIn& in, float* packed) {
#pragma omp parallel for schedule(static)
  for (int64_t p = 0; p < in.P; ++p) relight_finish_pack_pixel(in, p, packed);
}

void relight_finish_unpack_cpu(const RelightFinishIn& in, const RelightFinishOut& o) {
#pragma omp parallel for schedule(static)
  for (int64_t p = 0; p < in.P; ++p) relight_finish_unpack_pixel(in, o, p);
}

}  // namespace irgspp
