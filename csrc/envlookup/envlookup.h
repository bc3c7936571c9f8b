// Bilinear lat-long env-map lookup as an op (EnvMap.lookup's formulas, irgspp/env_sampling.h):
// forward, and the backward w.r.t. the map's texels (scatter of the bilinear weights; the
// directions get no gradient). Raw pointers, float32, contiguous.
#pragma once

#include <cstdint>

namespace irgspp {

// data [H,W,3], dirs [N,3] -> out [N,3];  grad [N,3] -> grad_data [H,W,3] (accumulated: zero it).
void env_lookup_fwd_cpu(const float* data, int H, int W, const float* dirs, int64_t N, float* out);
void env_lookup_bwd_cpu(const float* grad, int H, int W, const float* dirs, int64_t N, float* grad_data);
#ifdef IRGSPP_WITH_CUDA
void env_lookup_fwd_cuda(const float* data, int H, int W, const float* dirs, int64_t N, float* out, void* stream);
void env_lookup_bwd_cuda(const float* grad, int H, int W, const float* dirs, int64_t N, float* grad_data,
                         void* stream);
#endif

}  // namespace irgspp
