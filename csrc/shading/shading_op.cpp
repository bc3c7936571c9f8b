// Torch glue for the env-only shading ops (schemas, CPU and CUDA registrations).
// Forward only: the relighting renderer needs no gradients; training uses the torch estimator.
#include <torch/library.h>
#include <ATen/ATen.h>
#ifdef IRGSPP_WITH_CUDA
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#endif

#include <cmath>
#include <limits>
#include <tuple>

#include "shading.h"

namespace irgspp {
namespace {

void check_f32(const at::Tensor& t, const char* name, at::IntArrayRef shape, const at::Device& dev) {
  TORCH_CHECK(t.scalar_type() == at::kFloat, name, " must be float32, got ", t.scalar_type());
  TORCH_CHECK(t.sizes() == shape, name, " must have shape ", shape, ", got ", t.sizes());
  TORCH_CHECK(t.device() == dev, name, " is on ", t.device(), " but normal is on ", dev);
}

struct Prepared {
  at::Tensor normal, wo, albedo, roughness, metallic, env, marginal, conditional, cells;
  ShadeEnvArgs args;
};

Prepared prepare(const at::Tensor& normal, const at::Tensor& wo, const at::Tensor& albedo,
                 const at::Tensor& roughness, const at::Tensor& metallic, const at::Tensor& env,
                 const at::Tensor& marginal, const at::Tensor& conditional, const at::Tensor& cells,
                 bool env_uniform, int64_t n_cos,
                 int64_t n_ggx, int64_t n_light, int64_t seed, int64_t pixel_offset) {
  TORCH_CHECK(normal.dim() == 2 && normal.size(1) == 3, "normal must be [P,3], got ", normal.sizes());
  const int64_t P = normal.size(0);
  const at::Device dev = normal.device();
  check_f32(normal, "normal", {P, 3}, dev);
  check_f32(wo, "wo", {P, 3}, dev);
  check_f32(albedo, "albedo", {P, 3}, dev);
  check_f32(roughness, "roughness", {P}, dev);
  check_f32(metallic, "metallic", {P}, dev);
  TORCH_CHECK(env.dim() == 3 && env.size(2) == 3 && env.size(0) >= 1 && env.size(1) >= 1,
              "env must be [H,W,3], got ", env.sizes());
  const int64_t H = env.size(0), W = env.size(1);
  check_f32(env, "env", {H, W, 3}, dev);
  check_f32(marginal, "marginal_cdf", {H + 2}, dev);
  check_f32(conditional, "conditional_cdf", {H + 1, W + 1}, dev);
  check_f32(cells, "cell_table", {(H + 1) * W, 5}, dev);
  TORCH_CHECK(n_cos >= 0 && n_ggx >= 0 && n_light >= 0 && n_cos + n_ggx + n_light > 0 &&
                  n_cos + n_ggx + n_light <= std::numeric_limits<int>::max() / 4,
              "counts must be >= 0 with a positive sum, got ", n_cos, ", ", n_ggx, ", ", n_light);
  TORCH_CHECK(seed >= 0 && seed <= 0xffffffffLL, "seed must be in [0, 2^32), got ", seed);
  TORCH_CHECK(pixel_offset >= 0, "pixel_offset must be >= 0, got ", pixel_offset);
  TORCH_CHECK(H * W < (int64_t(1) << 31), "env map too large: ", H, "x", W);
  Prepared r;
  r.normal = normal.contiguous();
  r.wo = wo.contiguous();
  r.albedo = albedo.contiguous();
  r.roughness = roughness.contiguous();
  r.metallic = metallic.contiguous();
  r.env = env.contiguous();
  r.marginal = marginal.contiguous();
  r.conditional = conditional.contiguous();
  r.cells = cells.contiguous();
  ShadeEnvArgs& a = r.args;
  a.normal = r.normal.data_ptr<float>();
  a.wo = r.wo.data_ptr<float>();
  a.albedo = r.albedo.data_ptr<float>();
  a.roughness = r.roughness.data_ptr<float>();
  a.metallic = r.metallic.data_ptr<float>();
  a.P = P;
  a.env = EnvMapView{r.env.data_ptr<float>(), static_cast<int>(H), static_cast<int>(W)};
  a.sampler = EnvSamplerView{r.marginal.data_ptr<float>(), r.conditional.data_ptr<float>(), r.cells.data_ptr<float>(),
                             static_cast<int>(H), static_cast<int>(W), env_uniform};
  a.counts = MisCounts{static_cast<int>(n_cos), static_cast<int>(n_ggx), static_cast<int>(n_light)};
  a.seed = static_cast<uint32_t>(seed);
  a.pixel_offset = pixel_offset;
  return r;
}

StratifiedParams strat_params(int64_t n) {
  TORCH_CHECK(n >= 1 && n <= std::numeric_limits<int>::max() / 4, "n_samples must be >= 1, got ", n);
  int a = static_cast<int>(std::sqrt(static_cast<double>(n)));
  while (a > 1 && (a + 1) * static_cast<int64_t>(a + 1) <= n) ++a;  // exact isqrt
  while (static_cast<int64_t>(a) * a > n) --a;
  while (n % a) --a;
  // Same value torch uses: the Python double 2*pi/n rounded to float32.
  return StratifiedParams{static_cast<int>(n), a, static_cast<int>(n / a),
                          static_cast<float>(6.283185307179586 / static_cast<double>(n))};
}

using Debug = std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor>;

Debug alloc_debug(const Prepared& pr, MisDebugOut* o) {
  const int64_t P = pr.args.P, S = pr.args.counts.total();
  auto opt = pr.normal.options();
  at::Tensor dir = at::empty({P, S, 3}, opt), pdf = at::empty({P, S, 3}, opt), fcos = at::empty({P, S, 3}, opt);
  at::Tensor rad = at::empty({P, S, 3}, opt), w = at::empty({P, S}, opt), c = at::empty({P, S, 3}, opt);
  *o = MisDebugOut{dir.data_ptr<float>(), pdf.data_ptr<float>(), fcos.data_ptr<float>(),
                   rad.data_ptr<float>(), w.data_ptr<float>(), c.data_ptr<float>()};
  return {dir, pdf, fcos, rad, w, c};
}

#define SHADE_ARGS                                                                                         \
  const at::Tensor &normal, const at::Tensor &wo, const at::Tensor &albedo, const at::Tensor &roughness,   \
      const at::Tensor &metallic, const at::Tensor &env, const at::Tensor &marginal,                       \
      const at::Tensor &conditional, const at::Tensor &cells, bool env_uniform, int64_t n_cos, int64_t n_ggx, \
      int64_t n_light, int64_t seed, int64_t pixel_offset
#define SHADE_PASS                                                                                               \
  normal, wo, albedo, roughness, metallic, env, marginal, conditional, cells, env_uniform, n_cos, n_ggx, n_light, \
      seed, pixel_offset

at::Tensor shade_env_mis_cpu_impl(SHADE_ARGS) {
  const Prepared pr = prepare(SHADE_PASS);
  at::Tensor out = at::empty({pr.args.P, 3}, pr.normal.options());
  shade_env_mis_cpu(pr.args, out.data_ptr<float>());
  return out;
}

at::Tensor shade_env_stratified_cpu_impl(const at::Tensor& normal, const at::Tensor& wo, const at::Tensor& albedo,
                                         const at::Tensor& roughness, const at::Tensor& metallic,
                                         const at::Tensor& env, int64_t n_samples, int64_t seed,
                                         int64_t pixel_offset) {
  // Dummy sampler tables (shapes only: no light samples are drawn).
  const at::Tensor marg = at::zeros({env.size(0) + 2}, env.options());
  const at::Tensor cond = at::zeros({env.size(0) + 1, env.size(1) + 1}, env.options());
  const at::Tensor cells = at::zeros({(env.size(0) + 1) * env.size(1), 5}, env.options());
  const Prepared pr = prepare(normal, wo, albedo, roughness, metallic, env, marg, cond, cells, true, n_samples, 0, 0,
                              seed, pixel_offset);
  at::Tensor out = at::empty({pr.args.P, 3}, pr.normal.options());
  shade_env_stratified_cpu(pr.args, strat_params(n_samples), out.data_ptr<float>());
  return out;
}

Debug mis_sample_debug_cpu_impl(SHADE_ARGS) {
  const Prepared pr = prepare(SHADE_PASS);
  MisDebugOut o;
  Debug r = alloc_debug(pr, &o);
  mis_sample_debug_cpu(pr.args, o);
  return r;
}

using Dirs = std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor>;

// The directions depend on the normal, the view and the roughness only: normal and roughness
// stand in for the albedo and metallic arguments of prepare (read into the unused Material).
template <bool kCuda>
Dirs mis_directions_impl(const at::Tensor& normal, const at::Tensor& wo, const at::Tensor& roughness,
                         const at::Tensor& env, const at::Tensor& marginal, const at::Tensor& conditional,
                         const at::Tensor& cells, const at::Tensor& env_uniform, int64_t n_cos, int64_t n_ggx, int64_t n_light, int64_t seed,
                         const at::Tensor& pixel) {
  Prepared pr = prepare(normal, wo, normal, roughness, roughness, env, marginal, conditional, cells, false, n_cos,
                        n_ggx, n_light, seed, 0);
  // The sampler's "uniform" flag as a device tensor: no host read (a sync) of it.
  TORCH_CHECK(env_uniform.scalar_type() == at::kBool && env_uniform.numel() == 1 &&
                  env_uniform.device() == normal.device(),
              "mis_directions: env_uniform must be one bool on ", normal.device(), ", got ", env_uniform.scalar_type(),
              " ", env_uniform.sizes(), " on ", env_uniform.device());
  const at::Tensor flag = env_uniform.contiguous();
  pr.args.uniform_flag = flag.data_ptr<bool>();
  const int64_t P = pr.args.P, S = pr.args.counts.total();
  TORCH_CHECK(pixel.scalar_type() == at::kLong && pixel.dim() == 1 && pixel.size(0) == P && pixel.device() == normal.device(),
              "mis_directions: pixel must be int64 [", P, "] on ", normal.device(), ", got ", pixel.scalar_type(), " ",
              pixel.sizes(), " on ", pixel.device());
  const at::Tensor ids = pixel.contiguous();
  pr.args.pixel_ids = ids.data_ptr<int64_t>();
  auto opt = pr.normal.options();
  at::Tensor dir = at::empty({P, S, 3}, opt), local = at::empty({P, S, 3}, opt), pdf = at::empty({P, S, 3}, opt);
  at::Tensor w = at::empty({P, S}, opt), wo_l = at::empty({P, 3}, opt), fac = at::empty({P, S, 4}, opt);
  const MisDirsOut o{dir.data_ptr<float>(), local.data_ptr<float>(), pdf.data_ptr<float>(), w.data_ptr<float>(),
                     wo_l.data_ptr<float>(), fac.data_ptr<float>()};
  if constexpr (kCuda) {
#ifdef IRGSPP_WITH_CUDA
    const c10::cuda::CUDAGuard guard(normal.device());
    mis_directions_cuda(pr.args, o, c10::cuda::getCurrentCUDAStream().stream());
#endif
  } else {
    mis_directions_cpu(pr.args, o);
  }
  return {dir, local, pdf, w, wo_l, fac};
}

#ifdef IRGSPP_WITH_CUDA
at::Tensor shade_env_mis_cuda_impl(SHADE_ARGS) {
  const c10::cuda::CUDAGuard guard(normal.device());
  const Prepared pr = prepare(SHADE_PASS);
  at::Tensor out = at::empty({pr.args.P, 3}, pr.normal.options());
  shade_env_mis_cuda(pr.args, out.data_ptr<float>(), c10::cuda::getCurrentCUDAStream().stream());
  return out;
}

at::Tensor shade_env_stratified_cuda_impl(const at::Tensor& normal, const at::Tensor& wo, const at::Tensor& albedo,
                                          const at::Tensor& roughness, const at::Tensor& metallic,
                                          const at::Tensor& env, int64_t n_samples, int64_t seed,
                                          int64_t pixel_offset) {
  const c10::cuda::CUDAGuard guard(normal.device());
  // Dummy sampler tables (shapes only: no light samples are drawn).
  const at::Tensor marg = at::zeros({env.size(0) + 2}, env.options());
  const at::Tensor cond = at::zeros({env.size(0) + 1, env.size(1) + 1}, env.options());
  const at::Tensor cells = at::zeros({(env.size(0) + 1) * env.size(1), 5}, env.options());
  const Prepared pr = prepare(normal, wo, albedo, roughness, metallic, env, marg, cond, cells, true, n_samples, 0, 0,
                              seed, pixel_offset);
  at::Tensor out = at::empty({pr.args.P, 3}, pr.normal.options());
  shade_env_stratified_cuda(pr.args, strat_params(n_samples), out.data_ptr<float>(),
                            c10::cuda::getCurrentCUDAStream().stream());
  return out;
}

Debug mis_sample_debug_cuda_impl(SHADE_ARGS) {
  const c10::cuda::CUDAGuard guard(normal.device());
  const Prepared pr = prepare(SHADE_PASS);
  MisDebugOut o;
  Debug r = alloc_debug(pr, &o);
  mis_sample_debug_cuda(pr.args, o, c10::cuda::getCurrentCUDAStream().stream());
  return r;
}
#endif

}  // namespace

TORCH_LIBRARY_FRAGMENT(irgspp, m) {
  m.def(
      "shade_env_mis(Tensor normal, Tensor wo, Tensor albedo, Tensor roughness, Tensor metallic, Tensor env, "
      "Tensor marginal_cdf, Tensor conditional_cdf, Tensor cell_table, bool env_uniform, int n_cos, int n_ggx, "
      "int n_light, int seed, int pixel_offset) -> Tensor");
  m.def(
      "shade_env_stratified(Tensor normal, Tensor wo, Tensor albedo, Tensor roughness, Tensor metallic, Tensor env, "
      "int n_samples, int seed, int pixel_offset) -> Tensor");
  m.def(
      "mis_sample_debug(Tensor normal, Tensor wo, Tensor albedo, Tensor roughness, Tensor metallic, Tensor env, "
      "Tensor marginal_cdf, Tensor conditional_cdf, Tensor cell_table, bool env_uniform, int n_cos, int n_ggx, "
      "int n_light, int seed, int pixel_offset) -> (Tensor, Tensor, Tensor, Tensor, Tensor, Tensor)");
  m.def(
      "mis_directions(Tensor normal, Tensor wo, Tensor roughness, Tensor env, Tensor marginal_cdf, "
      "Tensor conditional_cdf, Tensor cell_table, Tensor env_uniform, int n_cos, int n_ggx, int n_light, int seed, Tensor pixel) "
      "-> (Tensor, Tensor, Tensor, Tensor, Tensor, Tensor)");
}
TORCH_LIBRARY_IMPL(irgspp, CPU, m) {
  m.impl("shade_env_mis", &shade_env_mis_cpu_impl);
  m.impl("shade_env_stratified", &shade_env_stratified_cpu_impl);
  m.impl("mis_sample_debug", &mis_sample_debug_cpu_impl);
  m.impl("mis_directions", &mis_directions_impl<false>);
}
#ifdef IRGSPP_WITH_CUDA
TORCH_LIBRARY_IMPL(irgspp, CUDA, m) {
  m.impl("shade_env_mis", &shade_env_mis_cuda_impl);
  m.impl("shade_env_stratified", &shade_env_stratified_cuda_impl);
  m.impl("mis_sample_debug", &mis_sample_debug_cuda_impl);
  m.impl("mis_directions", &mis_directions_impl<true>);
}
#endif

}  // namespace irgspp
