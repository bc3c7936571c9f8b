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
// Largest k the registers k-buffer layout is compiled for (3 x KCAP live values per ray).
constexpr int GSTRACE_MAX_K_REGS = 16;
// Bits of the ops' kbuf argument: the registers layout, and de-duplication of repeated keys.
constexpr int GSTRACE_KBUF_REGS = 1;
constexpr int GSTRACE_KBUF_DEDUP = 2;
// Bit 2: the CUDA launch's schedule. Set: persistent threads, each taking the next untraced ray
// from a global counter when its ray is done (a warp no longer waits for its slowest ray before
// the lanes of its finished rays get new ones); clear: one thread per ray. The CPU loops take rays
// dynamically either way. Results are the same (each ray's work does not depend on its thread).
constexpr int GSTRACE_KBUF_PERSISTENT = 4;
// Bit 3: skip a popped BVH node the ray enters beyond the k-buffer's current bound (gsbvh_traverse
// pop_cull; the same hits, fewer node loads once the buffer is full).
constexpr int GSTRACE_KBUF_POP_CULL = 8;

struct GsScene {
  const float* nodes;
  int64_t num_nodes;  // 0: empty scene
  int width;          // 2: binary nodes (gsbvh.h, 16 floats), 4: four-wide nodes (gsbvh4.h, 32 floats)
  const float* splats;
  const float* sh;  // [N,sh_k,3] or nullptr
  int sh_k, sh_degree;
  const float* feat;  // [N,nfeat] (may be nullptr when nfeat == 0)
  int nfeat;
  bool pop_cull;  // gsbvh_traverse's pop_cull (GSTRACE_KBUF_POP_CULL)
};

struct GsTraceFwdArgs {
  GsScene scene;
  const float *origins, *dirs, *tmin, *tmax;  // [R,3], [R,3], [R], [R]
  int64_t r;
  int k;
  int kbuf;  // k-buffer: bit 0 registers layout (k <= GSTRACE_MAX_K_REGS; else local arrays), bit 1 dedup
  float t_trans;
  // outputs: rgb [R,3] (nullptr without SH), feat_out [R,F], normal [R,3], depth, alpha, trans [R],
  // nhits [R] int32
  float *rgb, *feat_out, *normal, *depth, *alpha, *trans;
  int32_t* nhits;
  unsigned long long* next_ray;  // persistent schedule: the zeroed ray counter (device), else nullptr
};

struct GsTraceBwdArgs {
  GsScene scene;
  const float *origins, *dirs, *tmin, *tmax;
  int64_t r;
  int k;
  int kbuf;  // as GsTraceFwdArgs::kbuf
  float t_trans;
  const float *means, *quats, *scales, *opacity;  // raw parameters [N,3], [N,4], [N,2], [N]
  // forward outputs (rgb may be nullptr without SH) and upstream gradients of the same shapes
  const float *rgb, *feat_out, *normal, *depth, *trans;
  const float *g_rgb, *g_feat, *g_normal, *g_depth, *g_alpha;
  // accumulated gradients (zero-initialised; nullptr = not wanted): g_means..g_opacity together
  float *g_means, *g_quats, *g_scales, *g_opacity, *g_sh, *g_feat_in, *g_origins, *g_dirs;
  unsigned long long* next_ray;  // as GsTraceFwdArgs::next_ray
};

// Calls f.template operator()<KCAP, kRegs, kDedup>() for the k-buffer a launch of (k, kbuf) uses:
// KCAP the smallest of 8, 16, 32, GSTRACE_MAX_K holding k; the registers layout (kbuf bit 0) only for
// k <= GSTRACE_MAX_K_REGS; kDedup (kbuf bit 1, GSTRACE_KBUF_DEDUP) drops repeated keys, which only
// split-reference trees produce.
// k-buffer capacity of the four-wide tree's kernels: 16 or GSTRACE_MAX_K (a capacity only bounds
// the arrays; the k-buffer runs with the call's k), so that it adds 2 capacities, not 4, to the
// kernels compiled.
constexpr int gstrace_wide_kcap(int kcap) { return kcap <= 16 ? 16 : GSTRACE_MAX_K; }

template <bool kDedup, class F>
void gstrace_dispatch_kcap(int k, bool regs, F&& f) {
  if (k <= 8) {
    if (regs)
      f.template operator()<8, true, kDedup>();
    else
      f.template operator()<8, false, kDedup>();
  } else if (k <= 16) {
    if (regs)
      f.template operator()<16, true, kDedup>();
    else
      f.template operator()<16, false, kDedup>();
  } else if (k <= 32) {
    f.template operator()<32, false, kDedup>();
  } else {
    f.template operator()<GSTRACE_MAX_K, false, kDedup>();
  }
}
template <class F>
void gstrace_dispatch_k(int k, int kbuf, F&& f) {
  const bool regs = (kbuf & GSTRACE_KBUF_REGS) != 0 && k <= GSTRACE_MAX_K_REGS;
  if (kbuf & GSTRACE_KBUF_DEDUP)
    gstrace_dispatch_kcap<true>(k, regs, f);
  else
    gstrace_dispatch_kcap<false>(k, regs, f);
}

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
