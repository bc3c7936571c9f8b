// Torch glue for the fused relighting op (schema, CPU and CUDA registrations). Forward only.
#include <torch/library.h>
#include <ATen/ATen.h>
#ifdef IRGSPP_WITH_CUDA
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#endif

#include <cmath>
#include <cstdlib>
#include <limits>
#include <tuple>
#include <vector>

#include "relight.h"
#include "../splitsum/splitsum_view.h"

namespace irgspp {
namespace {

void check_t(const at::Tensor& t, const char* name, at::ScalarType st, at::IntArrayRef shape, const at::Device& dev) {
  TORCH_CHECK(t.scalar_type() == st, "relight: ", name, " must be ", st, ", got ", t.scalar_type());
  TORCH_CHECK(t.sizes() == shape, "relight: ", name, " must have shape ", shape, ", got ", t.sizes());
  TORCH_CHECK(t.device() == dev, "relight: ", name, " is on ", t.device(), " but position is on ", dev);
  TORCH_CHECK(t.is_contiguous(), "relight: ", name, " must be contiguous");
}

using Out6 = std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor>;

struct Prepared {
  RelightArgs args;
  at::Tensor hits;  // the two-pass schedule's per-sample hit store (one band)
};

// Samples a two-pass band may hold (12 bytes each: 192 MiB); a band is at least 8 rows.
constexpr int64_t kTwoPassMaxSlots = int64_t(1) << 24;

#define RELIGHT_ARGS                                                                                           \
  const at::Tensor &position, const at::Tensor &normal, const at::Tensor &wo, const at::Tensor &albedo,        \
      const at::Tensor &roughness, const at::Tensor &metallic, const at::Tensor &mask, const at::Tensor &nodes, \
      const at::Tensor &tris, const at::Tensor &faces, const at::Tensor &vattr, const at::Tensor &env,          \
      const at::Tensor &marginal, const at::Tensor &conditional, const at::Tensor &cells, bool env_uniform,     \
      const at::Tensor &fg,                                                                                     \
      const at::Tensor &levels, at::IntArrayRef level_shapes, const at::Tensor &irradiance, int64_t n_cos,      \
      int64_t n_ggx, int64_t n_light, int64_t strat_n, int64_t strat_theta, int64_t strat_phi, double strat_w,  \
      int64_t seed, int64_t pixel_offset, double ray_offset, int64_t schedule
#define RELIGHT_PASS                                                                                          \
  position, normal, wo, albedo, roughness, metallic, mask, nodes, tris, faces, vattr, env, marginal,          \
      conditional, cells, env_uniform, fg, levels, level_shapes, irradiance, n_cos, n_ggx, n_light, strat_n,         \
      strat_theta, strat_phi, strat_w, seed, pixel_offset, ray_offset, schedule

// Every tensor must already be contiguous (the Python wrapper makes them so): the args keep raw
// pointers into them.
Prepared prepare(RELIGHT_ARGS) {
  TORCH_CHECK(position.dim() == 3 && position.size(2) == 3, "relight: position must be [H,W,3], got ",
              position.sizes());
  const int64_t H = position.size(0), W = position.size(1);
  const at::Device dev = position.device();
  const auto f32 = at::kFloat;
  check_t(position, "position", f32, {H, W, 3}, dev);
  check_t(normal, "normal", f32, {H, W, 3}, dev);
  check_t(wo, "wo", f32, {H, W, 3}, dev);
  check_t(albedo, "albedo", f32, {H, W, 3}, dev);
  check_t(roughness, "roughness", f32, {H, W}, dev);
  check_t(metallic, "metallic", f32, {H, W}, dev);
  check_t(mask, "mask", at::kBool, {H, W}, dev);
  TORCH_CHECK(nodes.dim() == 2 &&
                  (nodes.size(1) == 16 || nodes.size(1) == 32 || nodes.size(1) == MESHBVH8Q_NODE_WORDS),
              "relight: nodes must be [M,16] (binary), [M,32] (four-wide) or [M,24] (compressed eight-wide), got ",
              nodes.sizes());
  TORCH_CHECK(tris.dim() == 2 && tris.size(1) == 12, "relight: tris must be [F,12], got ", tris.sizes());
  const int64_t M = nodes.size(0), F = tris.size(0), NW = nodes.size(1);
  check_t(nodes, "nodes", at::kInt, {M, NW}, dev);
  check_t(tris, "tris", at::kInt, {F, 12}, dev);
  check_t(faces, "faces", at::kInt, {F, 3}, dev);
  TORCH_CHECK(vattr.dim() == 2 && vattr.size(1) == RELIGHT_VERTEX_ATTRS, "relight: vertex_attrs must be [V,8], got ",
              vattr.sizes());
  check_t(vattr, "vertex_attrs", f32, {vattr.size(0), RELIGHT_VERTEX_ATTRS}, dev);
  TORCH_CHECK(F == 0 || M >= 1, "relight: a mesh with faces needs BVH nodes");
  TORCH_CHECK(M < std::numeric_limits<int32_t>::max() && F < std::numeric_limits<int32_t>::max(),
              "relight: mesh too large");
  TORCH_CHECK(env.dim() == 3 && env.size(2) == 3 && env.size(0) >= 1 && env.size(1) >= 1,
              "relight: env must be [H,W,3], got ", env.sizes());
  const int64_t eh = env.size(0), ew = env.size(1);
  check_t(env, "env", f32, {eh, ew, 3}, dev);
  check_t(marginal, "marginal_cdf", f32, {eh + 2}, dev);
  check_t(conditional, "conditional_cdf", f32, {eh + 1, ew + 1}, dev);
  check_t(cells, "cell_table", f32, {(eh + 1) * ew, 5}, dev);
  TORCH_CHECK(eh * ew < (int64_t(1) << 31), "relight: env map too large");
  TORCH_CHECK(fg.dim() == 3 && fg.size(2) == 2 && fg.size(0) >= 2 && fg.size(1) >= 2,
              "relight: fg_table must be [n_mu,n_r,2] with n >= 2, got ", fg.sizes());
  check_t(fg, "fg_table", f32, {fg.size(0), fg.size(1), 2}, dev);
  TORCH_CHECK(irradiance.dim() == 3 && irradiance.size(2) == 3, "relight: irradiance must be [h,w,3], got ",
              irradiance.sizes());
  check_t(irradiance, "irradiance", f32, {irradiance.size(0), irradiance.size(1), 3}, dev);
  TORCH_CHECK(n_cos >= 0 && n_ggx >= 0 && n_light >= 0 && n_cos + n_ggx + n_light <= (1 << 24),
              "relight: counts must be >= 0, got ", n_cos, ", ", n_ggx, ", ", n_light);
  TORCH_CHECK(strat_n > 0 || n_cos + n_ggx + n_light > 0, "relight: no samples requested");
  TORCH_CHECK(strat_n <= 0 || (strat_theta * strat_phi == strat_n && strat_theta >= 1),
              "relight: stratified grid must satisfy n_theta * n_phi = n");
  TORCH_CHECK(seed >= 0 && seed <= 0xffffffffLL, "relight: seed must be in [0, 2^32), got ", seed);
  TORCH_CHECK(pixel_offset >= 0, "relight: pixel_offset must be >= 0, got ", pixel_offset);
  TORCH_CHECK(std::isfinite(ray_offset) && ray_offset >= 0.0, "relight: ray_offset must be finite and >= 0");
  TORCH_CHECK(schedule == RELIGHT_SCHEDULE_FUSED || schedule == RELIGHT_SCHEDULE_TWO_PASS,
              "relight: schedule must be 0 (fused) or 1 (two-pass), got ", schedule);
  TORCH_CHECK(schedule == RELIGHT_SCHEDULE_FUSED || strat_n <= 0,
              "relight: the two-pass schedule shades MIS samples only (the stratified baseline runs fused)");

  Prepared r;
  RelightArgs& a = r.args;
  a.position = position.data_ptr<float>();
  a.normal = normal.data_ptr<float>();
  a.wo = wo.data_ptr<float>();
  a.albedo = albedo.data_ptr<float>();
  a.roughness = roughness.data_ptr<float>();
  a.metallic = metallic.data_ptr<float>();
  a.mask = reinterpret_cast<const uint8_t*>(mask.data_ptr<bool>());  // bool is one byte, 0 or 1
  a.H = H;
  a.W = W;
  const BvhF4* node_ptr = reinterpret_cast<const BvhF4*>(nodes.data_ptr<int32_t>());
  const BvhF4* tri_ptr = reinterpret_cast<const BvhF4*>(tris.data_ptr<int32_t>());
  a.bvh_width = NW == 32 ? 4 : NW == MESHBVH8Q_NODE_WORDS ? 8 : 2;
  // The other view stays empty (num_prims 0): the launcher traverses only the given one.
  a.bvh = MeshBvhView{NW == 16 ? node_ptr : nullptr, tri_ptr, NW == 16 ? static_cast<int32_t>(M) : 0,
                      NW == 16 ? static_cast<int32_t>(F) : 0};
  a.bvh4 = MeshBvh4View{NW == 32 ? node_ptr : nullptr, tri_ptr, NW == 32 ? static_cast<int32_t>(M) : 0,
                        NW == 32 ? static_cast<int32_t>(F) : 0};
  const bool w8 = NW == MESHBVH8Q_NODE_WORDS;
  a.bvh8q = MeshBvh8qView{w8 ? node_ptr : nullptr, tri_ptr, w8 ? static_cast<int32_t>(M) : 0,
                          w8 ? static_cast<int32_t>(F) : 0};
  a.faces = faces.data_ptr<int32_t>();
  a.vattr = vattr.data_ptr<float>();
  a.env = EnvMapView{env.data_ptr<float>(), static_cast<int>(eh), static_cast<int>(ew)};
  a.sampler = EnvSamplerView{marginal.data_ptr<float>(), conditional.data_ptr<float>(), cells.data_ptr<float>(),
                             static_cast<int>(eh), static_cast<int>(ew), env_uniform};
  SplitSumView& s = a.splitsum;
  s.fg = fg.data_ptr<float>();
  s.n_mu = static_cast<int>(fg.size(0));
  s.n_r = static_cast<int>(fg.size(1));
  s.levels = levels.data_ptr<float>();
  const int64_t off = splitsum_fill_levels(s, level_shapes, "relight");
  TORCH_CHECK(levels.scalar_type() == f32 && levels.dim() == 1 && levels.numel() == off && levels.device() == dev &&
                  levels.is_contiguous(),
              "relight: levels must be a contiguous float32 [", off, "] tensor on ", dev, ", got ", levels.sizes());
  s.irradiance = EnvMapView{irradiance.data_ptr<float>(), static_cast<int>(irradiance.size(0)),
                            static_cast<int>(irradiance.size(1))};
  a.counts = MisCounts{static_cast<int>(n_cos), static_cast<int>(n_ggx), static_cast<int>(n_light)};
  a.stratified_n = strat_n > 0 ? static_cast<int>(strat_n) : 0;
  a.strat_theta = static_cast<int>(strat_theta);
  a.strat_phi = static_cast<int>(strat_phi);
  a.strat_w = static_cast<float>(strat_w);
  a.seed = static_cast<uint32_t>(seed);
  a.pixel_offset = pixel_offset;
  a.ray_offset = static_cast<float>(ray_offset);
  a.schedule = static_cast<int>(schedule);
  a.band_rows = H;
  a.hits = nullptr;
  const int64_t S = n_cos + n_ggx + n_light;
  if (schedule == RELIGHT_SCHEDULE_TWO_PASS && H > 0 && W > 0) {
    // IRGSPP_RELIGHT_TWO_PASS_SLOTS lowers the band size (tests cut small images into several bands).
    int64_t slots = kTwoPassMaxSlots;
    if (const char* env = std::getenv("IRGSPP_RELIGHT_TWO_PASS_SLOTS")) {
      const long long v = std::atoll(env);
      if (v > 0 && v < slots) slots = v;
    }
    int64_t rows = slots / (S * W) / 8 * 8;
    rows = rows < 8 ? 8 : rows;
    a.band_rows = rows < H ? rows : H;
    r.hits = at::empty({S * a.band_rows * W, 3}, position.options().dtype(at::kInt));
    a.hits = reinterpret_cast<RelightHit*>(r.hits.data_ptr<int32_t>());
  }
  return r;
}

Out6 alloc(const at::Tensor& position, RelightOut* o) {
  at::Tensor d = at::empty_like(position), i = at::empty_like(position), f = at::empty_like(position);
  at::Tensor dd = at::empty_like(position), sa = at::empty_like(position), sp = at::empty_like(position);
  *o = RelightOut{d.data_ptr<float>(),  i.data_ptr<float>(),  f.data_ptr<float>(),
                  dd.data_ptr<float>(), sa.data_ptr<float>(), sp.data_ptr<float>()};
  return {d, i, f, dd, sa, sp};
}

Out6 relight_cpu_impl(RELIGHT_ARGS) {
  const Prepared pr = prepare(RELIGHT_PASS);
  RelightOut o;
  Out6 r = alloc(position, &o);
  relight_cpu(pr.args, o);
  return r;
}

#ifdef IRGSPP_WITH_CUDA
Out6 relight_cuda_impl(RELIGHT_ARGS) {
  const c10::cuda::CUDAGuard guard(position.device());
  const Prepared pr = prepare(RELIGHT_PASS);
  RelightOut o;
  Out6 r = alloc(position, &o);
  relight_cuda(pr.args, o, c10::cuda::getCurrentCUDAStream().stream());
  return r;
}
#endif

}  // namespace

TORCH_LIBRARY_FRAGMENT(irgspp, m) {
  m.def(
      "relight(Tensor position, Tensor normal, Tensor wo, Tensor albedo, Tensor roughness, Tensor metallic, "
      "Tensor mask, Tensor nodes, Tensor tris, Tensor faces, Tensor vertex_attrs, Tensor env, Tensor marginal_cdf, "
      "Tensor conditional_cdf, Tensor cell_table, bool env_uniform, Tensor fg_table, Tensor levels, int[] level_shapes, "
      "Tensor irradiance, int n_cos, int n_ggx, int n_light, int strat_n, int strat_theta, int strat_phi, "
      "float strat_w, int seed, int pixel_offset, float ray_offset, int schedule) "
      "-> (Tensor, Tensor, Tensor, Tensor, Tensor, Tensor)");
}
TORCH_LIBRARY_IMPL(irgspp, CPU, m) { m.impl("relight", &relight_cpu_impl); }
#ifdef IRGSPP_WITH_CUDA
TORCH_LIBRARY_IMPL(irgspp, CUDA, m) { m.impl("relight", &relight_cuda_impl); }
#endif

}  // namespace irgspp
