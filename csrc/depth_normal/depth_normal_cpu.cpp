// CPU depth-to-normal: the shared per-pixel math of irgspp/depth_normal.h, OpenMP over rows.
#include "depth_normal.h"

#include "irgspp/depth_normal.h"

namespace irgspp {

void depth_normal_fwd_cpu(const float* depth, const float* Ks, const float* viewmats, float* normal, int64_t C, int H,
                          int W) {
  const int64_t hw = static_cast<int64_t>(H) * W;
#pragma omp parallel for schedule(static)
  for (int64_t cy = 0; cy < C * H; ++cy) {
    const int64_t c = cy / H;
    const int y = static_cast<int>(cy % H);
    const DnCamera cam = dn_camera(Ks + 9 * c, viewmats + 16 * c);
    for (int x = 0; x < W; ++x) dn_forward(cam, depth + c * hw, W, H, x, y, normal + 3 * (c * hw + int64_t(y) * W + x));
  }
}

void depth_normal_bwd_cpu(const float* depth, const float* Ks, const float* viewmats, const float* grad,
                          float* grad_depth, int64_t C, int H, int W) {
  const int64_t hw = static_cast<int64_t>(H) * W;
#pragma omp parallel for schedule(static)
  for (int64_t cy = 0; cy < C * H; ++cy) {
    const int64_t c = cy / H;
    const int y = static_cast<int>(cy % H);
    const DnCamera cam = dn_camera(Ks + 9 * c, viewmats + 16 * c);
    for (int x = 0; x < W; ++x)
      grad_depth[c * hw + int64_t(y) * W + x] = dn_backward(cam, depth + c * hw, grad + 3 * c * hw, W, H, x, y);
  }
}

}  // namespace irgspp
