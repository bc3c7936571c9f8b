// 2D Gaussian ray tracer (2DGRT): launcher declarations (raw pointers, no torch).
// Tensors (all contiguous, float32 unless noted), N splats, R rays, M = max(N-1, 1) nodes:
//   splats [N,16] prepared splats (irgspp/raysplat.h), boxes [N,6], nodes [M,16],
//   parents [2N-1] int32, leaf_prim [N] int32, keys [N] int64 (irgspp/gsbvh.h).
#pragma once

#include <cstdint>

namespace irgspp {

// Feature channels per splat handled by the tracer (albedo 3 + roughness + metallic = 5 in
// IRGS++); a fixed cap keeps per-ray accumulators in registers / local memory.
constexpr int GSTRACE_MAX_FEATURES = 16;
constexpr int GSTRACE_MAX_K = 64;

struct GsScene {
  const float* nodes;
  int64_t num_nodes;  // 0: empty scene
  const float* splats;
  const float* sh;  // [N,sh_k,3] or nullptr
  int sh_k, sh_degree;
  const float* feat;  // [N,nfeat] (may be nullptr when nfeat == 0)
  int nfeat;
};

struct GsTraceFwdArgs {
  GsScene scene;
  const float *origins, *dirs, *tmin, *tmax;  // [R,3], [R,3], [R], [R]
  int64_t r;
  int k;
  float t_trans;
  // outputs: rgb [R,3] (nullptr without SH), feat_out [R,F], normal [R,3], depth, alpha, trans [R],
  // nhits [R] int32
  float *rgb, *feat_out, *normal, *depth, *alpha, *trans;
  int32_t* nhits;
};

struct GsTraceBwdArgs {
  GsScene scene;
  const float *origins, *dirs, *tmin, *tmax;
  int64_t r;
  int k;
  float t_trans;
  const float *means, *quats, *scales, *opacity;  // raw parameters [N,3], [N,4], [N,2], [N]
  // forward outputs (rgb may be nullptr without SH) and upstream gradients of the same shapes
  const float *rgb, *feat_out, *normal, *depth, *trans;
  const float *g_rgb, *g_feat, *g_normal, *g_depth, *g_alpha;
  // accumulated gradients (zero-initialised; nullptr = not wanted): g_means..g_opacity together
  float *g_means, *g_quats, *g_scales, *g_opacity, *g_sh, *g_feat_in, *g_origins, *g_dirs;
};

void gstrace_prepare_cpu(const float* means, const float* quats, const float* scales, const float* opacity,
                         int64_t n, float* splats, float* boxes);
void gstrace_keys_cpu(const float* boxes, int64_t n, const float* scene, int64_t* keys);
void gstrace_karras_cpu(const int64_t* keys, int64_t n, float* nodes, int32_t* parents);
void gstrace_refit_cpu(float* nodes, const int32_t* parents, const int32_t* leaf_prim, const float* boxes,
                       int32_t* counters, int64_t n);
void gstrace_forward_cpu(const GsTraceFwdArgs& a);
void gstrace_backward_cpu(const GsTraceBwdArgs& a);

#ifdef IRGSPP_WITH_CUDA
// `stream` is a cudaStream_t; `scene` (6 floats: lo.xyz, 1/extent.xyz) is a device pointer.
void gstrace_prepare_cuda(const float* means, const float* quats, const float* scales, const float* opacity,
                          int64_t n, float* splats, float* boxes, void* stream);
void gstrace_keys_cuda(const float* boxes, int64_t n, const float* scene, int64_t* keys, void* stream);
void gstrace_karras_cuda(const int64_t* keys, int64_t n, float* nodes, int32_t* parents, void* stream);
void gstrace_refit_cuda(float* nodes, const int32_t* parents, const int32_t* leaf_prim, const float* boxes,
                        int32_t* counters, int64_t n, void* stream);
void gstrace_forward_cuda(const GsTraceFwdArgs& a, void* stream);
void gstrace_backward_cuda(const GsTraceBwdArgs& a, void* stream);
#endif

}  // namespace irgspp
