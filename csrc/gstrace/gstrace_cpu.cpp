// CPU 2DGRT: the LBVH build steps and the per-ray passes of the shared headers in OpenMP loops.
#include "gstrace.h"
#include "gstrace_ray.h"

namespace irgspp {

void gstrace_prepare_cpu(const float* means, const float* quats, const float* scales, const float* opacity,
                         int64_t n, float* splats, float* boxes) {
#pragma omp parallel for schedule(static)
  for (int64_t i = 0; i < n; ++i)
    raysplat_prepare(means + 3 * i, quats + 4 * i, scales + 2 * i, opacity[i], splats + RAYSPLAT_STRIDE * i,
                     boxes + 6 * i);
}

void gstrace_keys_cpu(const float* boxes, int64_t n, const float* scene, int64_t* keys) {
#pragma omp parallel for schedule(static)
  for (int64_t i = 0; i < n; ++i)
    keys[i] = static_cast<int64_t>(gsbvh_key(boxes + 6 * i, scene, scene + 3, static_cast<int32_t>(i)));
}

void gstrace_karras_cpu(const int64_t* keys, int64_t n, float* nodes, int32_t* parents) {
  const uint64_t* k = reinterpret_cast<const uint64_t*>(keys);
  if (n == 1) {
    gsbvh_single_node(k, nodes, parents);
    return;
  }
  parents[0] = -1;
#pragma omp parallel for schedule(static)
  for (int64_t i = 0; i < n - 1; ++i) gsbvh_karras_node(k, n, i, nodes, parents);
}

void gstrace_refit_cpu(float* nodes, const int32_t* parents, const int32_t* leaf_prim, const float* boxes,
                       int32_t* counters, int64_t n) {
  if (n == 1) {
    gsbvh_write_child_box(nodes, 0, ~leaf_prim[0], boxes + 6 * static_cast<int64_t>(leaf_prim[0]));
    return;
  }
#pragma omp parallel for schedule(static)
  for (int64_t j = 0; j < n; ++j) gsbvh_refit_leaf(nodes, parents, leaf_prim, boxes, counters, n, j);
}

void gstrace_forward_cpu(const GsTraceFwdArgs& a) {
  gstrace_dispatch_k(a.k, a.kbuf, [&]<int KCAP, bool kRegs, bool kDedup>() {
    if (a.scene.width == 4) {  // four-wide tree: the local k-buffer layout (the same results)
#pragma omp parallel for schedule(dynamic, 64)
      for (int64_t i = 0; i < a.r; ++i) gstrace_forward_ray<gstrace_wide_kcap(KCAP), false, kDedup, true>(a.scene, a, i);
    } else {
#pragma omp parallel for schedule(dynamic, 64)
      for (int64_t i = 0; i < a.r; ++i) gstrace_forward_ray<KCAP, kRegs, kDedup, false>(a.scene, a, i);
    }
  });
}

void gstrace_backward_cpu(const GsTraceBwdArgs& a) {
  gstrace_dispatch_k(a.k, a.kbuf, [&]<int KCAP, bool kRegs, bool kDedup>() {
    if (a.scene.width == 4) {
#pragma omp parallel for schedule(dynamic, 64)
      for (int64_t i = 0; i < a.r; ++i) gstrace_backward_ray<gstrace_wide_kcap(KCAP), false, kDedup, true>(a.scene, a, i);
    } else {
#pragma omp parallel for schedule(dynamic, 64)
      for (int64_t i = 0; i < a.r; ++i) gstrace_backward_ray<KCAP, kRegs, kDedup, false>(a.scene, a, i);
    }
  });
}

}  // namespace irgspp
