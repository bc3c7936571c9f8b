// Cross-bilateral denoiser (paper Eq. 7): launchers for the guide buffers and for one filter pass.
// Images are B x H x W, row-major, contiguous float32: depth [B,H,W], normal [B,H,W,3], colour
// [B,H,W,C] (1 <= C <= DENOISE_MAX_CHANNELS, all channels filtered with the same weights), mask [B,H,W]
// uint8 (nullable), guide [B,H,W,4], slope [B,H,W,2]. Weights: irgspp/bilateral.h.
#pragma once

#include <cstdint>

#include "irgspp/bilateral.h"

namespace irgspp {

// What one pass computes (see bilateral.h): the forward filter, or one of the two halves of its
// transpose (divide by the weight sum at the centre, then scatter back to the taps).
enum DenoisePassKind : int { DENOISE_PASS_FORWARD = 0, DENOISE_PASS_NORMALIZE = 1, DENOISE_PASS_SCATTER = 2 };

void denoise_guides_cpu(const float* depth, const float* normal, const uint8_t* mask, float* guide, float* slope,
                        int64_t B, int H, int W);
void denoise_pass_cpu(const BilateralPass& P, int kind, const float* guide, const float* slope, const float* in,
                      float* out, int C, int64_t B, int H, int W);

#ifdef IRGSPP_WITH_CUDA
// `stream` is a cudaStream_t passed as void* so this header needs no CUDA include.
void denoise_guides_cuda(const float* depth, const float* normal, const uint8_t* mask, float* guide, float* slope,
                         int64_t B, int H, int W, void* stream);
void denoise_pass_cuda(const BilateralPass& P, int kind, const float* guide, const float* slope, const float* in,
                       float* out, int C, int64_t B, int H, int W, void* stream);
#endif

}  // namespace irgspp
