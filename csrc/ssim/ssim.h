// Fused SSIM launchers (CPU and CUDA). Images x, y [B,H,W,C] float32 contiguous.
//   forward: s [B,H,W,C] the SSIM map; when nparts > 0 also the partials parts [nparts,B,H,W,C]
//            in the order dS/dmx, dS/dfxx (= dS/dfyy), dS/dfxy, then dS/dmy when nparts = 4.
//   backward: scale [B] (the upstream gradient of each image's map, e.g. g_b / (H W C) for a mean)
//            -> grad_x [B,H,W,C] and, when nparts = 4 and grad_y is not null, grad_y.
#pragma once

#include <cstdint>

#include "irgspp/ssim.h"

namespace irgspp {

void ssim_fwd_cpu(const float* x, const float* y, const SsimWindow& win, float* s, float* parts, int nparts, int64_t B,
                  int H, int W, int C);
void ssim_bwd_cpu(const float* x, const float* y, const float* parts, const float* scale, const SsimWindow& win,
                  float* grad_x, float* grad_y, int nparts, int64_t B, int H, int W, int C);

#ifdef IRGSPP_WITH_CUDA
void ssim_fwd_cuda(const float* x, const float* y, const SsimWindow& win, float* s, float* parts, int nparts, int64_t B,
                   int H, int W, int C, void* stream);
void ssim_bwd_cuda(const float* x, const float* y, const float* parts, const float* scale, const SsimWindow& win,
                   float* grad_x, float* grad_y, int nparts, int64_t B, int H, int W, int C, void* stream);
#endif

}  // namespace irgspp
