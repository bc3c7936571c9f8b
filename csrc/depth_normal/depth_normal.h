// Depth-to-normal launchers (CPU and CUDA): depth [C,H,W], Ks [C,3,3], viewmats [C,4,4] (float32,
// contiguous) -> normal [C,H,W,3]; backward: grad_normal [C,H,W,3] -> grad_depth [C,H,W].
#pragma once

#include <cstdint>

namespace irgspp {

void depth_normal_fwd_cpu(const float* depth, const float* Ks, const float* viewmats, float* normal, int64_t C, int H,
                          int W);
void depth_normal_bwd_cpu(const float* depth, const float* Ks, const float* viewmats, const float* grad,
                          float* grad_depth, int64_t C, int H, int W);

#ifdef IRGSPP_WITH_CUDA
void depth_normal_fwd_cuda(const float* depth, const float* Ks, const float* viewmats, float* normal, int64_t C, int H,
                           int W, void* stream);
void depth_normal_bwd_cuda(const float* depth, const float* Ks, const float* viewmats, const float* grad,
                           float* grad_depth, int64_t C, int H, int W, void* stream);
#endif

}  // namespace irgspp
