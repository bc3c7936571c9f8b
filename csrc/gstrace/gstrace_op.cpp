// Torch glue of the 2D Gaussian ray tracer: build / refit the LBVH, forward and backward trace.
// One implementation per op serves CPU and CUDA; `on_cuda` picks the launcher.
#include <torch/library.h>
#include <ATen/ATen.h>
#ifdef IRGSPP_WITH_CUDA
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#endif

#include <cstring>
#include <optional>
#include <tuple>
#include <vector>

#include "gstrace.h"
#include "irgspp/gsbvh.h"
#include "irgspp/gsbvh4.h"
#include "irgspp/raysplat.h"
#include "irgspp/sah_build.h"

namespace irgspp {
namespace {

using at::Tensor;

void check_f32(const Tensor& t, const char* name, std::vector<int64_t> shape, const Tensor& like) {
  TORCH_CHECK(t.scalar_type() == at::kFloat, "gstrace: ", name, " must be float32, got ", t.scalar_type());
  TORCH_CHECK(t.device() == like.device(), "gstrace: ", name, " is on ", t.device(), ", expected ", like.device());
  TORCH_CHECK(t.dim() == static_cast<int64_t>(shape.size()), "gstrace: ", name, " must have ", shape.size(),
              " dims, got ", t.sizes());
  for (size_t i = 0; i < shape.size(); ++i)
    TORCH_CHECK(shape[i] < 0 || t.size(i) == shape[i], "gstrace: ", name, " has shape ", t.sizes(),
                ", expected dim ", i, " = ", shape[i]);
}

bool on_cuda(const Tensor& t) { return t.device().is_cuda(); }

#ifdef IRGSPP_WITH_CUDA
void* stream_of(const Tensor& t) { return c10::cuda::getCurrentCUDAStream(t.device().index()).stream(); }
#define GS_GUARD(t) const c10::cuda::OptionalCUDAGuard guard_(on_cuda(t) ? std::optional<c10::Device>((t).device()) : std::nullopt)
#else
#define GS_GUARD(t) (void)0
#endif

std::tuple<Tensor, Tensor> prepare(const Tensor& means, const Tensor& quats, const Tensor& scales,
                                   const Tensor& opacity) {
  const int64_t n = means.size(0);
  check_f32(means, "means", {n, 3}, means);
  check_f32(quats, "quats", {n, 4}, means);
  check_f32(scales, "scales", {n, 2}, means);
  check_f32(opacity, "opacity", {n}, means);
  Tensor m = means.contiguous(), q = quats.contiguous(), s = scales.contiguous(), o = opacity.contiguous();
  Tensor splats = at::empty({n, 16}, means.options());
  Tensor boxes = at::empty({n, 6}, means.options());
  if (n == 0) return {splats, boxes};
  if (on_cuda(means)) {
#ifdef IRGSPP_WITH_CUDA
    gstrace_prepare_cuda(m.data_ptr<float>(), q.data_ptr<float>(), s.data_ptr<float>(), o.data_ptr<float>(), n,
                         splats.data_ptr<float>(), boxes.data_ptr<float>(), stream_of(means));
#else
    TORCH_CHECK(false, "gstrace: built without CUDA");
#endif
  } else {
    gstrace_prepare_cpu(m.data_ptr<float>(), q.data_ptr<float>(), s.data_ptr<float>(), o.data_ptr<float>(), n,
                        splats.data_ptr<float>(), boxes.data_ptr<float>());
  }
  return {splats, boxes};
}

void refit_into(Tensor& nodes, const Tensor& parents, const Tensor& leaf_prim, const Tensor& boxes, int64_t n) {
  if (n == 0) return;
  Tensor counters = at::zeros({std::max<int64_t>(n - 1, 1)}, parents.options());
  if (on_cuda(nodes)) {
#ifdef IRGSPP_WITH_CUDA
    gstrace_refit_cuda(nodes.data_ptr<float>(), parents.data_ptr<int32_t>(), leaf_prim.data_ptr<int32_t>(),
                       boxes.data_ptr<float>(), counters.data_ptr<int32_t>(), n, stream_of(nodes));
#endif
  } else {
    gstrace_refit_cpu(nodes.data_ptr<float>(), parents.data_ptr<int32_t>(), leaf_prim.data_ptr<int32_t>(),
                      boxes.data_ptr<float>(), counters.data_ptr<int32_t>(), n);
  }
}

// -> (nodes [M,16], parents [2N-1] int32, leaf_prim [N] int32, splats [N,16])
std::tuple<Tensor, Tensor, Tensor, Tensor> gstrace_build(const Tensor& means, const Tensor& quats,
                                                         const Tensor& scales, const Tensor& opacity) {
  GS_GUARD(means);
  TORCH_CHECK(means.dim() == 2, "gstrace_build: means must be [N,3], got ", means.sizes());
  const int64_t n = means.size(0);
  TORCH_CHECK(n < (int64_t(1) << 31) - 1, "gstrace_build: too many splats (", n, ")");
  auto [splats, boxes] = prepare(means, quats, scales, opacity);
  const auto iopt = means.options().dtype(at::kInt);
  if (n == 0)
    return {at::zeros({0, 16}, means.options()), at::zeros({0}, iopt), at::zeros({0}, iopt), splats};
  const int64_t m = std::max<int64_t>(n - 1, 1);
  Tensor nodes = at::zeros({m, 16}, means.options());
  Tensor parents = at::empty({2 * n - 1}, iopt);
  // Scene box of the box centres: Morton codes quantise centres inside it.
  Tensor centres = (boxes.narrow(1, 0, 3) + boxes.narrow(1, 3, 3)) * 0.5;
  Tensor lo = std::get<0>(centres.min(0)), hi = std::get<0>(centres.max(0));
  Tensor inv_ext = 1.0 / at::clamp_min(hi - lo, 1e-20);
  Tensor scene = at::cat({lo, inv_ext}).contiguous();
  Tensor keys = at::empty({n}, means.options().dtype(at::kLong));
  if (on_cuda(means)) {
#ifdef IRGSPP_WITH_CUDA
    gstrace_keys_cuda(boxes.data_ptr<float>(), n, scene.data_ptr<float>(), keys.data_ptr<int64_t>(),
                      stream_of(means));
#endif
  } else {
    gstrace_keys_cpu(boxes.data_ptr<float>(), n, scene.data_ptr<float>(), keys.data_ptr<int64_t>());
  }
  // Keys are < 2^62, so a signed sort orders them as unsigned.
  Tensor sorted = std::get<0>(keys.sort()).contiguous();
  Tensor leaf_prim = at::bitwise_and(sorted, 0xffffffffLL).to(at::kInt).contiguous();
  if (on_cuda(means)) {
#ifdef IRGSPP_WITH_CUDA
    gstrace_karras_cuda(sorted.data_ptr<int64_t>(), n, nodes.data_ptr<float>(), parents.data_ptr<int32_t>(),
                        stream_of(means));
#endif
  } else {
    gstrace_karras_cpu(sorted.data_ptr<int64_t>(), n, nodes.data_ptr<float>(), parents.data_ptr<int32_t>());
  }
  refit_into(nodes, parents, leaf_prim, boxes, n);
  return {nodes, parents, leaf_prim, splats};
}

// gstrace_build with a binned-SAH topology (irgspp/sah_build.h) instead of the Morton one: the splat
// boxes go to the CPU for the topology, which comes back for the refit on the splats' device. For
// splats that stay put over many traces (stage 2, relighting): fewer boxes per ray.
std::tuple<Tensor, Tensor, Tensor, Tensor> gstrace_build_sah(const Tensor& means, const Tensor& quats,
                                                             const Tensor& scales, const Tensor& opacity) {
  TORCH_CHECK(means.dim() == 2, "gstrace_build_sah: means must be [N,3], got ", means.sizes());
  const int64_t n = means.size(0);
  if (n <= 1) return gstrace_build(means, quats, scales, opacity);  // no split to choose
  GS_GUARD(means);
  TORCH_CHECK(n < (int64_t(1) << 31) - 1, "gstrace_build_sah: too many splats (", n, ")");
  auto [splats, boxes] = prepare(means, quats, scales, opacity);
  const Tensor hb = boxes.cpu().contiguous();
  const Tensor centres = ((hb.narrow(1, 0, 3) + hb.narrow(1, 3, 3)) * 0.5).contiguous();
  const int64_t m = n - 1;
  const auto iopt = at::TensorOptions().dtype(at::kInt);
  Tensor perm = at::empty({n}, iopt), children = at::empty({m, 4}, iopt);
  Tensor parents = at::empty({2 * n - 1}, iopt);  // internal nodes first, then leaves (gsbvh.h)
  int32_t* pp = parents.data_ptr<int32_t>();
  sah_build_topology(SahInput{hb.data_ptr<float>(), centres.data_ptr<float>(), n},
                     SahOutput{perm.data_ptr<int32_t>(), children.data_ptr<int32_t>(), pp + m, pp});
  // The Gaussian BVH names a leaf child by its primitive (~prim), not its sorted position.
  Tensor nodes = at::zeros({m, 16}, hb.options());
  float* np = nodes.data_ptr<float>();
  const int32_t* cp = children.data_ptr<int32_t>();
  const int32_t* prm = perm.data_ptr<int32_t>();
  for (int64_t i = 0; i < m; ++i) {
    for (int c = 0; c < 2; ++c) {
      const int32_t ref = cp[4 * i + c];
      np[GSBVH_NODE_STRIDE * i + 12 + c] = bvh_i2f(ref >= 0 ? ref : ~prm[~ref]);
    }
  }
  nodes = nodes.to(means.device());
  parents = parents.to(means.device());
  Tensor leaf_prim = perm.to(means.device());
  refit_into(nodes, parents, leaf_prim, boxes, n);
  return {nodes, parents, leaf_prim, splats};
}

// gstrace_build_sah over split references: each splat's α ≥ α_min ellipse cut into a
// `grid` × `grid` grid of pieces in its own plane (raysplat_piece_box; pieces outside the ellipse
// dropped, splats that are never hit have no reference), every piece a leaf of its own box that
// names the splat. Large tilted discs have boxes that are mostly empty; their pieces' boxes are
// much tighter, so a ray enters fewer boxes of splats it does not hit. The march blends a splat
// reached through several pieces once (the k-buffer keeps one copy of a key). Built on the host
// (topology), boxes filled on the splats' device. -> (nodes [R-1,16], parents
// [2R-1], leaf_prim [R] (the splat of each leaf, in tree order), splats [N,16]); a refit needs a
// rebuild (the Python tracer does it).
std::tuple<Tensor, Tensor, Tensor, Tensor> gstrace_build_sah_split(const Tensor& means, const Tensor& quats,
                                                                   const Tensor& scales, const Tensor& opacity,
                                                                   int64_t grid) {
  TORCH_CHECK(means.dim() == 2, "gstrace_build_sah_split: means must be [N,3], got ", means.sizes());
  TORCH_CHECK(grid >= 1 && grid <= 8, "gstrace_build_sah_split: grid must be in [1, 8], got ", grid);
  GS_GUARD(means);
  const int64_t n = means.size(0);
  auto [splats, boxes_dev] = prepare(means, quats, scales, opacity);
  const Tensor hm = means.detach().cpu().contiguous(), hq = quats.detach().cpu().contiguous();
  const Tensor hs = scales.detach().cpu().contiguous(), ho = opacity.detach().cpu().contiguous();
  const float *pm = hm.data_ptr<float>(), *pq = hq.data_ptr<float>(), *ps = hs.data_ptr<float>(),
              *po = ho.data_ptr<float>();
  std::vector<float> rbox;
  std::vector<int32_t> rprim;
  rbox.reserve(static_cast<size_t>(n) * 6 * grid);
  rprim.reserve(static_cast<size_t>(n) * grid);
  for (int64_t p = 0; p < n; ++p) {
    for (int i = 0; i < grid; ++i) {
      for (int j = 0; j < grid; ++j) {
        float b[6];
        if (!raysplat_piece_box(pm + 3 * p, pq + 4 * p, ps + 2 * p, po[p], static_cast<int>(grid), i, j, b)) continue;
        rbox.insert(rbox.end(), b, b + 6);
        rprim.push_back(static_cast<int32_t>(p));
      }
    }
  }
  const int64_t r = static_cast<int64_t>(rprim.size());
  TORCH_CHECK(r < (int64_t(1) << 31) - 1, "gstrace_build_sah_split: too many references (", r, ")");
  const auto fopt = at::TensorOptions().dtype(at::kFloat);
  const auto iopt = at::TensorOptions().dtype(at::kInt);
  const auto dev = means.device();
  if (r == 0)
    return {at::zeros({0, 16}, means.options()), at::zeros({0}, means.options().dtype(at::kInt)),
            at::zeros({0}, means.options().dtype(at::kInt)), splats};
  if (r == 1) {
    Tensor nodes = at::zeros({1, 16}, fopt);
    float* np = nodes.data_ptr<float>();
    for (int a = 0; a < 6; ++a) np[a] = rbox[a];
    np[12] = bvh_i2f(~rprim[0]);
    np[13] = bvh_i2f(GSBVH_EMPTY);
    Tensor parents = at::full({1}, -1, iopt), leaf_prim = at::full({1}, rprim[0], iopt);
    return {nodes.to(dev), parents.to(dev), leaf_prim.to(dev), splats};
  }
  std::vector<float> centres(static_cast<size_t>(r) * 3);
  for (int64_t k = 0; k < r; ++k)
    for (int a = 0; a < 3; ++a) centres[3 * k + a] = 0.5f * (rbox[6 * k + a] + rbox[6 * k + 3 + a]);
  const int64_t m = r - 1;
  Tensor perm = at::empty({r}, iopt), children = at::empty({m, 4}, iopt), parents = at::empty({2 * r - 1}, iopt);
  int32_t* pp = parents.data_ptr<int32_t>();
  sah_build_topology(SahInput{rbox.data(), centres.data(), r},
                     SahOutput{perm.data_ptr<int32_t>(), children.data_ptr<int32_t>(), pp + m, pp});
  // Leaves name their reference for the bottom-up box fill (refit_into, as for the other trees;
  // a splat's pieces may be siblings, so its id alone would not tell their slots apart), then
  // their splat for the traversal.
  Tensor nodes = at::zeros({m, 16}, fopt);
  float* np = nodes.data_ptr<float>();
  const int32_t* cp = children.data_ptr<int32_t>();
  const int32_t* prm = perm.data_ptr<int32_t>();
  for (int64_t i = 0; i < m; ++i)
    for (int c = 0; c < 2; ++c) {
      const int32_t ref = cp[4 * i + c];
      np[GSBVH_NODE_STRIDE * i + 12 + c] = bvh_i2f(ref >= 0 ? ref : ~prm[~ref]);
    }
  nodes = nodes.to(dev);
  parents = parents.to(dev);
  const Tensor ref_prim = at::from_blob(rprim.data(), {r}, iopt).to(dev);
  refit_into(nodes, parents, perm.to(dev), at::from_blob(rbox.data(), {r, 6}, fopt).to(dev), r);
  Tensor ids = nodes.narrow(1, 12, 2).contiguous().view(at::kInt);
  const Tensor leaf = ids < 0;
  const Tensor prim_ids = -1 - ref_prim.index_select(0, (-1 - ids.clamp_max(-1)).flatten().to(at::kLong)).view(ids.sizes());
  nodes.narrow(1, 12, 2).copy_(at::where(leaf, prim_ids, ids).view(at::kFloat));
  Tensor leaf_prim = ref_prim.index_select(0, perm.to(dev).to(at::kLong));
  return {nodes, parents, leaf_prim, splats};
}

// -> (nodes [M,16] refitted copy, splats [N,16]) for moved splats of an unchanged count.
std::tuple<Tensor, Tensor> gstrace_refit(const Tensor& nodes_in, const Tensor& parents, const Tensor& leaf_prim,
                                         const Tensor& means, const Tensor& quats, const Tensor& scales,
                                         const Tensor& opacity) {
  GS_GUARD(means);
  const int64_t n = means.size(0);
  TORCH_CHECK(leaf_prim.size(0) == n, "gstrace_refit: the tree has ", leaf_prim.size(0), " leaves but ", n,
              " splats were given; rebuild when the number of splats changes");
  TORCH_CHECK(nodes_in.device() == means.device(), "gstrace_refit: tree and splats on different devices");
  auto [splats, boxes] = prepare(means, quats, scales, opacity);
  Tensor nodes = nodes_in.clone();
  refit_into(nodes, parents, leaf_prim, boxes, n);
  return {nodes, splats};
}

// -> four-wide nodes [M4,32] (gsbvh4.h) of a binary tree [M,16], on its device (collapsed on the host).
Tensor gstrace_collapse4(const Tensor& nodes) {
  TORCH_CHECK(nodes.dim() == 2 && nodes.size(1) == GSBVH_NODE_STRIDE && nodes.scalar_type() == at::kFloat,
              "gstrace_collapse4: nodes must be float32 [M,16], got ", nodes.sizes());
  const Tensor host = nodes.to(at::kCPU).contiguous();
  int need = 0;
  const std::vector<float> wide = gsbvh4_collapse(host.data_ptr<float>(), host.size(0), &need);
  TORCH_CHECK(need <= GSBVH4_STACK, "gstrace_collapse4: this tree needs ", need,
              " traversal stack entries in four-wide form, more than the ", GSBVH4_STACK,
              " the kernels hold; trace it with width=2");
  const int64_t m4 = static_cast<int64_t>(wide.size()) / GSBVH4_NODE_STRIDE;
  Tensor out = at::empty({m4, GSBVH4_NODE_STRIDE}, host.options());
  if (m4 > 0) std::memcpy(out.data_ptr<float>(), wide.data(), wide.size() * sizeof(float));
  return out.to(nodes.device());
}

GsScene make_scene(const Tensor& nodes, const Tensor& splats, const std::optional<Tensor>& sh,
                   const std::optional<Tensor>& features, int64_t sh_degree) {
  GsScene sc;
  const int64_t n = splats.size(0);
  check_f32(splats, "splats", {n, 16}, splats);
  TORCH_CHECK(nodes.dim() == 2 && (nodes.size(1) == GSBVH_NODE_STRIDE || nodes.size(1) == GSBVH4_NODE_STRIDE),
              "gstrace: nodes must be [M,16] (binary) or [M,32] (four-wide), got ", nodes.sizes());
  check_f32(nodes, "nodes", {-1, nodes.size(1)}, splats);
  TORCH_CHECK(nodes.is_contiguous() && splats.is_contiguous(), "gstrace: tree tensors must be contiguous");
  sc.width = nodes.size(1) == GSBVH4_NODE_STRIDE ? 4 : 2;
  sc.nodes = nodes.data_ptr<float>();
  sc.num_nodes = n == 0 ? 0 : nodes.size(0);
  sc.splats = splats.data_ptr<float>();
  sc.pop_cull = false;  // set from kbuf by the callers
  sc.sh = nullptr;
  sc.sh_k = 0;
  sc.sh_degree = 0;
  if (sh.has_value()) {
    check_f32(*sh, "sh", {n, -1, 3}, splats);
    TORCH_CHECK(sh->is_contiguous(), "gstrace: sh must be contiguous");
    TORCH_CHECK(sh_degree >= 0 && sh_degree <= 3 && sh->size(1) >= (sh_degree + 1) * (sh_degree + 1),
                "gstrace: sh_degree ", sh_degree, " needs ", (sh_degree + 1) * (sh_degree + 1),
                " coefficients, sh has ", sh->size(1));
    sc.sh = sh->data_ptr<float>();
    sc.sh_k = static_cast<int>(sh->size(1));
    sc.sh_degree = static_cast<int>(sh_degree);
  }
  sc.feat = nullptr;
  sc.nfeat = 0;
  if (features.has_value()) {
    check_f32(*features, "features", {n, -1}, splats);
    TORCH_CHECK(features->is_contiguous(), "gstrace: features must be contiguous");
    TORCH_CHECK(features->size(1) <= GSTRACE_MAX_FEATURES, "gstrace: at most ", GSTRACE_MAX_FEATURES,
                " feature channels, got ", features->size(1));
    sc.feat = features->data_ptr<float>();
    sc.nfeat = static_cast<int>(features->size(1));
  }
  return sc;
}

void check_rays(const Tensor& origins, const Tensor& dirs, const Tensor& tmin, const Tensor& tmax,
                const Tensor& like, int64_t k) {
  const int64_t r = origins.size(0);
  check_f32(origins, "origins", {r, 3}, like);
  check_f32(dirs, "dirs", {r, 3}, like);
  check_f32(tmin, "t_min", {r}, like);
  check_f32(tmax, "t_max", {r}, like);
  TORCH_CHECK(origins.is_contiguous() && dirs.is_contiguous() && tmin.is_contiguous() && tmax.is_contiguous(),
              "gstrace: ray tensors must be contiguous");
  TORCH_CHECK(k >= 1 && k <= GSTRACE_MAX_K, "gstrace: k must be in [1, ", GSTRACE_MAX_K, "], got ", k);
}

void check_kbuf(int64_t kbuf) {
  TORCH_CHECK(kbuf >= 0 && kbuf <= 15,
              "gstrace: kbuf must be in [0, 15] (bit 0: registers layout, bit 1: drop repeated keys, bit 2: persistent "
              "CUDA threads, bit 3: cull popped nodes), got ",
              kbuf);
}

Tensor ray_counter(int64_t kbuf, const Tensor& like) {
  if (!(kbuf & GSTRACE_KBUF_PERSISTENT) || !on_cuda(like)) return Tensor();
  return at::zeros({1}, like.options().dtype(at::kLong));
}

// -> (rgb [R,3] (zeros [R,0] without SH), features [R,F], normal [R,3], depth [R], alpha [R],
//     transmittance T_final [R], num_hits [R] int32)
std::vector<Tensor> gstrace_forward(const Tensor& nodes, const Tensor& splats, const std::optional<Tensor>& sh,
                                    const std::optional<Tensor>& features, const Tensor& origins,
                                    const Tensor& dirs, const Tensor& tmin, const Tensor& tmax, int64_t k,
                                    double t_trans, int64_t sh_degree, int64_t kbuf) {
  GS_GUARD(splats);
  GsTraceFwdArgs a;
  a.scene = make_scene(nodes, splats, sh, features, sh_degree);
  check_rays(origins, dirs, tmin, tmax, splats, k);
  const int64_t r = origins.size(0);
  const auto fo = splats.options();
  Tensor rgb = at::zeros({r, sh.has_value() ? 3 : 0}, fo), feat = at::zeros({r, a.scene.nfeat}, fo);
  Tensor normal = at::zeros({r, 3}, fo), depth = at::zeros({r}, fo), alpha = at::zeros({r}, fo);
  Tensor trans = at::ones({r}, fo), nhits = at::zeros({r}, fo.dtype(at::kInt));
  if (r == 0) return {rgb, feat, normal, depth, alpha, trans, nhits};
  a.origins = origins.data_ptr<float>();
  a.dirs = dirs.data_ptr<float>();
  a.tmin = tmin.data_ptr<float>();
  a.tmax = tmax.data_ptr<float>();
  a.r = r;
  a.k = static_cast<int>(k);
  check_kbuf(kbuf);
  a.kbuf = static_cast<int>(kbuf);
  a.scene.pop_cull = (kbuf & GSTRACE_KBUF_POP_CULL) != 0;
  // The persistent schedule's ray counter (CUDA only; the CPU loops schedule rays themselves).
  const Tensor next_ray = ray_counter(kbuf, splats);
  a.next_ray = next_ray.defined() ? reinterpret_cast<unsigned long long*>(next_ray.data_ptr<int64_t>()) : nullptr;
  a.t_trans = static_cast<float>(t_trans);
  a.rgb = sh.has_value() ? rgb.data_ptr<float>() : nullptr;
  a.feat_out = feat.data_ptr<float>();
  a.normal = normal.data_ptr<float>();
  a.depth = depth.data_ptr<float>();
  a.alpha = alpha.data_ptr<float>();
  a.trans = trans.data_ptr<float>();
  a.nhits = nhits.data_ptr<int32_t>();
  if (on_cuda(splats)) {
#ifdef IRGSPP_WITH_CUDA
    gstrace_forward_cuda(a, stream_of(splats));
#endif
  } else {
    gstrace_forward_cpu(a);
  }
  return {rgb, feat, normal, depth, alpha, trans, nhits};
}

// -> [g_means, g_quats, g_scales, g_opacity, g_sh, g_features, g_origins, g_dirs]; a gradient
//    that was not asked for is an empty tensor.
std::vector<Tensor> gstrace_backward(const Tensor& nodes, const Tensor& splats, const Tensor& means,
                                     const Tensor& quats, const Tensor& scales, const Tensor& opacity,
                                     const std::optional<Tensor>& sh, const std::optional<Tensor>& features,
                                     const Tensor& origins, const Tensor& dirs, const Tensor& tmin,
                                     const Tensor& tmax, const Tensor& out_rgb, const Tensor& out_feat,
                                     const Tensor& out_normal, const Tensor& out_depth, const Tensor& out_trans,
                                     const Tensor& g_rgb, const Tensor& g_feat, const Tensor& g_normal,
                                     const Tensor& g_depth, const Tensor& g_alpha, int64_t k, double t_trans,
                                     int64_t sh_degree, bool need_geom, bool need_sh, bool need_feat,
                                     bool need_rays, int64_t kbuf) {
  GS_GUARD(splats);
  GsTraceBwdArgs a;
  a.scene = make_scene(nodes, splats, sh, features, sh_degree);
  check_rays(origins, dirs, tmin, tmax, splats, k);
  const int64_t n = splats.size(0), r = origins.size(0);
  const int F = a.scene.nfeat;
  check_f32(means, "means", {n, 3}, splats);
  check_f32(quats, "quats", {n, 4}, splats);
  check_f32(scales, "scales", {n, 2}, splats);
  check_f32(opacity, "opacity", {n}, splats);
  const int64_t c3 = sh.has_value() ? 3 : 0;
  check_f32(out_rgb, "out_rgb", {r, c3}, splats);
  check_f32(g_rgb, "g_rgb", {r, c3}, splats);
  check_f32(out_feat, "out_feat", {r, F}, splats);
  check_f32(g_feat, "g_feat", {r, F}, splats);
  check_f32(out_normal, "out_normal", {r, 3}, splats);
  check_f32(g_normal, "g_normal", {r, 3}, splats);
  check_f32(out_depth, "out_depth", {r}, splats);
  check_f32(g_depth, "g_depth", {r}, splats);
  check_f32(out_trans, "out_trans", {r}, splats);
  check_f32(g_alpha, "g_alpha", {r}, splats);
  Tensor m = means.contiguous(), q = quats.contiguous(), s = scales.contiguous(), o = opacity.contiguous();
  Tensor orgb = out_rgb.contiguous(), ofeat = out_feat.contiguous(), onrm = out_normal.contiguous(),
         odep = out_depth.contiguous(), otr = out_trans.contiguous();
  Tensor grgb = g_rgb.contiguous(), gfeat = g_feat.contiguous(), gnrm = g_normal.contiguous(),
         gdep = g_depth.contiguous(), galp = g_alpha.contiguous();
  const auto fo = splats.options();
  Tensor empty = at::empty({0}, fo);
  Tensor gm = need_geom ? at::zeros({n, 3}, fo) : empty, gq = need_geom ? at::zeros({n, 4}, fo) : empty;
  Tensor gs = need_geom ? at::zeros({n, 2}, fo) : empty, go = need_geom ? at::zeros({n}, fo) : empty;
  const bool want_sh = need_sh && sh.has_value(), want_feat = need_feat && F > 0;
  Tensor gsh = want_sh ? at::zeros_like(*sh) : empty, gf = want_feat ? at::zeros({n, F}, fo) : empty;
  Tensor gor = need_rays ? at::zeros({r, 3}, fo) : empty, gdir = need_rays ? at::zeros({r, 3}, fo) : empty;
  if (r == 0 || n == 0) return {gm, gq, gs, go, gsh, gf, gor, gdir};
  a.origins = origins.data_ptr<float>();
  a.dirs = dirs.data_ptr<float>();
  a.tmin = tmin.data_ptr<float>();
  a.tmax = tmax.data_ptr<float>();
  a.r = r;
  a.k = static_cast<int>(k);
  check_kbuf(kbuf);
  a.kbuf = static_cast<int>(kbuf);
  a.scene.pop_cull = (kbuf & GSTRACE_KBUF_POP_CULL) != 0;
  // The persistent schedule's ray counter (CUDA only; the CPU loops schedule rays themselves).
  const Tensor next_ray = ray_counter(kbuf, splats);
  a.next_ray = next_ray.defined() ? reinterpret_cast<unsigned long long*>(next_ray.data_ptr<int64_t>()) : nullptr;
  a.t_trans = static_cast<float>(t_trans);
  a.means = m.data_ptr<float>();
  a.quats = q.data_ptr<float>();
  a.scales = s.data_ptr<float>();
  a.opacity = o.data_ptr<float>();
  a.rgb = c3 ? orgb.data_ptr<float>() : nullptr;
  a.feat_out = ofeat.data_ptr<float>();
  a.normal = onrm.data_ptr<float>();
  a.depth = odep.data_ptr<float>();
  a.trans = otr.data_ptr<float>();
  a.g_rgb = c3 ? grgb.data_ptr<float>() : nullptr;
  a.g_feat = gfeat.data_ptr<float>();
  a.g_normal = gnrm.data_ptr<float>();
  a.g_depth = gdep.data_ptr<float>();
  a.g_alpha = galp.data_ptr<float>();
  a.g_means = need_geom ? gm.data_ptr<float>() : nullptr;
  a.g_quats = need_geom ? gq.data_ptr<float>() : nullptr;
  a.g_scales = need_geom ? gs.data_ptr<float>() : nullptr;
  a.g_opacity = need_geom ? go.data_ptr<float>() : nullptr;
  a.g_sh = want_sh ? gsh.data_ptr<float>() : nullptr;
  a.g_feat_in = want_feat ? gf.data_ptr<float>() : nullptr;
  a.g_origins = need_rays ? gor.data_ptr<float>() : nullptr;
  a.g_dirs = need_rays ? gdir.data_ptr<float>() : nullptr;
  if (on_cuda(splats)) {
#ifdef IRGSPP_WITH_CUDA
    gstrace_backward_cuda(a, stream_of(splats));
#endif
  } else {
    gstrace_backward_cpu(a);
  }
  return {gm, gq, gs, go, gsh, gf, gor, gdir};
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(irgspp, m) {
  m.def("gstrace_build(Tensor means, Tensor quats, Tensor scales, Tensor opacity) -> (Tensor, Tensor, Tensor, Tensor)");
  m.def(
      "gstrace_build_sah(Tensor means, Tensor quats, Tensor scales, Tensor opacity) -> "
      "(Tensor, Tensor, Tensor, Tensor)");
  m.def(
      "gstrace_build_sah_split(Tensor means, Tensor quats, Tensor scales, Tensor opacity, int grid) -> "
      "(Tensor, Tensor, Tensor, Tensor)");
  m.def("gstrace_collapse4(Tensor nodes) -> Tensor");
  m.def(
      "gstrace_refit(Tensor nodes, Tensor parents, Tensor leaf_prim, Tensor means, Tensor quats, Tensor scales, "
      "Tensor opacity) -> (Tensor, Tensor)");
  m.def(
      "gstrace_forward(Tensor nodes, Tensor splats, Tensor? sh, Tensor? features, Tensor origins, Tensor dirs, "
      "Tensor t_min, Tensor t_max, int k, float t_trans, int sh_degree, int kbuf=0) -> Tensor[]");
  m.def(
      "gstrace_backward(Tensor nodes, Tensor splats, Tensor means, Tensor quats, Tensor scales, Tensor opacity, "
      "Tensor? sh, Tensor? features, Tensor origins, Tensor dirs, Tensor t_min, Tensor t_max, Tensor out_rgb, "
      "Tensor out_feat, Tensor out_normal, Tensor out_depth, Tensor out_trans, Tensor g_rgb, Tensor g_feat, "
      "Tensor g_normal, Tensor g_depth, Tensor g_alpha, int k, float t_trans, int sh_degree, bool need_geom, "
      "bool need_sh, bool need_feat, bool need_rays, int kbuf=0) -> Tensor[]");
}
TORCH_LIBRARY_IMPL(irgspp, CPU, m) {
  m.impl("gstrace_collapse4", &gstrace_collapse4);
  m.impl("gstrace_build", &gstrace_build);
  m.impl("gstrace_build_sah", &gstrace_build_sah);
  m.impl("gstrace_build_sah_split", &gstrace_build_sah_split);
  m.impl("gstrace_refit", &gstrace_refit);
  m.impl("gstrace_forward", &gstrace_forward);
  m.impl("gstrace_backward", &gstrace_backward);
}
#ifdef IRGSPP_WITH_CUDA
TORCH_LIBRARY_IMPL(irgspp, CUDA, m) {
  m.impl("gstrace_collapse4", &gstrace_collapse4);
  m.impl("gstrace_build", &gstrace_build);
  m.impl("gstrace_build_sah", &gstrace_build_sah);
  m.impl("gstrace_build_sah_split", &gstrace_build_sah_split);
  m.impl("gstrace_refit", &gstrace_refit);
  m.impl("gstrace_forward", &gstrace_forward);
  m.impl("gstrace_backward", &gstrace_backward);
}
#endif

}  // namespace irgspp
