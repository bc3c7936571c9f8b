// Fused split-sum shading launchers (CPU and CUDA): splitsum_shade (irgspp/splitsum.h) per pixel
// and its backward (irgspp/splitsum_grad.h). Raw pointers, no torch: float32, contiguous.
#pragma once

#include <cstdint>

#include "irgspp/splitsum.h"

namespace irgspp {

struct SplitSumShadeArgs {
  const float* normal;     // [P,3] unit world normals
  const float* wo;         // [P,3] unit, toward the viewer
  const float* albedo;     // [P,3]
  const float* roughness;  // [P]
  const float* metallic;   // [P]
  int64_t P;
  SplitSumView view;
};

// Backward outputs; every pointer is written (the texel ones are accumulated into: zero them).
struct SplitSumShadeGrads {
  const float* grad;  // [P,3] upstream
  float* normal;      // [P,3]
  float* albedo;      // [P,3]
  float* roughness;   // [P]
  float* metallic;    // [P]
  float* levels;      // like view.levels
  float* irradiance;  // like view.irradiance.data
};

void splitsum_shade_fwd_cpu(const SplitSumShadeArgs& a, float* out);
void splitsum_shade_bwd_cpu(const SplitSumShadeArgs& a, const SplitSumShadeGrads& g);
#ifdef IRGSPP_WITH_CUDA
void splitsum_shade_fwd_cuda(const SplitSumShadeArgs& a, float* out, void* stream);
void splitsum_shade_bwd_cuda(const SplitSumShadeArgs& a, const SplitSumShadeGrads& g, void* stream);
#endif

}  // namespace irgspp
