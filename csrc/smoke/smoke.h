// Smoke op: safe_normalize over R vectors, the same header function on CPU and CUDA.
// It exists so a fresh build can prove on any machine that the CPU and CUDA paths run and agree.
#pragma once

#include <cstdint>

namespace irgspp {

void smoke_normalize_cpu(const float* v, float* out, int64_t n);

#ifdef IRGSPP_WITH_CUDA
// `stream` is a cudaStream_t passed as void* so this header needs no CUDA include.
void smoke_normalize_cuda(const float* v, float* out, int64_t n, void* stream);
#endif

}  // namespace irgspp
