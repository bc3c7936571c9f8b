// Host/device portability macros shared by every kernel. No torch headers here: .cu files
// include only CUDA and these headers so they compile fast and CI can compile-check them.
#pragma once

#if defined(__CUDACC__)
#define IRGS_HD __host__ __device__ __forceinline__
#define IRGS_DEVICE __device__ __forceinline__
#else
#define IRGS_HD inline
#define IRGS_DEVICE inline
#endif

#include <cstdint>
