// Torch glue of the 2DGS rasterizer: schemas and CPU / CUDA registrations. Tile binning and
// sorting are the separate op raster_bin (csrc/raster_bin/).
#include <ATen/ATen.h>
#include <torch/library.h>

#include <tuple>
#ifdef IRGSPP_WITH_CUDA
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#endif

#include "irgspp/raster_math.h"
#include "irgspp/sh.h"
#include "raster.h"

namespace irgspp {
namespace {

using at::Tensor;
using Tensor8 = std::tuple<Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor>;
using Tensor5 = std::tuple<Tensor, Tensor, Tensor, Tensor, Tensor>;
using Tensor4 = std::tuple<Tensor, Tensor, Tensor, Tensor>;

void check(const Tensor& t, const char* name, at::ScalarType dt, std::initializer_list<int64_t> shape,
           const Tensor& ref) {
  TORCH_CHECK(t.scalar_type() == dt, "raster: ", name, " must be ", dt, ", got ", t.scalar_type());
  TORCH_CHECK(t.device() == ref.device(), "raster: ", name, " is on ", t.device(), ", expected ", ref.device());
  TORCH_CHECK(t.dim() == static_cast<int64_t>(shape.size()), "raster: ", name, " must have ", shape.size(),
              " dims, got ", t.sizes());
  int i = 0;
  for (int64_t s : shape) {
    TORCH_CHECK(s < 0 || t.size(i) == s, "raster: ", name, " has shape ", t.sizes(), ", dim ", i, " should be ", s);
    ++i;
  }
}

const float* fptr(const c10::optional<Tensor>& t) { return t.has_value() ? t->data_ptr<float>() : nullptr; }

struct Pre {
  RasterDims d;
  Tensor means, quats, scales, opac, sh, viewmats, Ks, campos;
};

Pre prepare(const Tensor& means, const Tensor& quats, const Tensor& scales, const Tensor& opac, const Tensor& sh,
            int64_t degree, const Tensor& viewmats, const Tensor& Ks, const Tensor& campos, int64_t width,
            int64_t height, double near, double far) {
  const auto f = at::kFloat;
  const int64_t N = means.size(0), C = viewmats.size(0);
  check(means, "means", f, {N, 3}, means);
  check(quats, "quats", f, {N, 4}, means);
  check(scales, "scales", f, {N, 2}, means);
  check(opac, "opacities", f, {N}, means);
  check(sh, "sh_coeffs", f, {N, -1, 3}, means);
  check(viewmats, "viewmats", f, {C, 4, 4}, means);
  check(Ks, "Ks", f, {C, 3, 3}, means);
  check(campos, "campos", f, {C, 3}, means);
  TORCH_CHECK(degree >= 0 && degree <= 3 && sh.size(1) >= (degree + 1) * (degree + 1),
              "raster: sh degree ", degree, " needs ", (degree + 1) * (degree + 1), " coefficients, got ", sh.size(1));
  TORCH_CHECK(C * N < (int64_t(1) << 31), "raster: C*N must be < 2^31, got ", C * N);
  TORCH_CHECK(width > 0 && height > 0, "raster: bad image size ", width, "x", height);
  Pre p;
  p.d = RasterDims{C, N, static_cast<int>(sh.size(1)), static_cast<int>(degree), static_cast<int>(width),
                   static_cast<int>(height), static_cast<float>(near), static_cast<float>(far)};
  p.means = means.contiguous(), p.quats = quats.contiguous(), p.scales = scales.contiguous();
  p.opac = opac.contiguous(), p.sh = sh.contiguous(), p.viewmats = viewmats.contiguous();
  p.Ks = Ks.contiguous(), p.campos = campos.contiguous();
  return p;
}

template <bool kCuda>
Tensor8 preprocess_impl(const Tensor& means, const Tensor& quats, const Tensor& scales, const Tensor& opac,
                        const Tensor& sh, int64_t degree, const Tensor& viewmats, const Tensor& Ks,
                        const Tensor& campos, int64_t width, int64_t height, double near, double far) {
  Pre p = prepare(means, quats, scales, opac, sh, degree, viewmats, Ks, campos, width, height, near, far);
  const auto fo = means.options();
  const int64_t C = p.d.C, N = p.d.N;
  Tensor H = at::empty({C, N, RASTER_H}, fo), c2 = at::empty({C, N, 2}, fo), depth = at::empty({C, N}, fo);
  Tensor rect = at::empty({C, N, 4}, fo.dtype(at::kInt));
  Tensor rgb = at::empty({C, N, 3}, fo), normal = at::empty({C, N, 3}, fo);
  Tensor means2d = at::empty({C, N, 2}, fo), visible = at::empty({C, N}, fo.dtype(at::kBool));
  if (C * N > 0) {
    auto args = std::make_tuple(p.means.data_ptr<float>(), p.quats.data_ptr<float>(), p.scales.data_ptr<float>(),
                                p.opac.data_ptr<float>(), p.sh.data_ptr<float>(), p.viewmats.data_ptr<float>(),
                                p.Ks.data_ptr<float>(), p.campos.data_ptr<float>());
    if constexpr (kCuda) {
#ifdef IRGSPP_WITH_CUDA
      const c10::cuda::CUDAGuard guard(means.device());
      raster_preprocess_cuda(p.d, std::get<0>(args), std::get<1>(args), std::get<2>(args), std::get<3>(args),
                             std::get<4>(args), std::get<5>(args), std::get<6>(args), std::get<7>(args),
                             H.data_ptr<float>(), c2.data_ptr<float>(), depth.data_ptr<float>(), rect.data_ptr<int>(),
                             rgb.data_ptr<float>(), normal.data_ptr<float>(), means2d.data_ptr<float>(),
                             visible.data_ptr<bool>(), c10::cuda::getCurrentCUDAStream().stream());
#endif
    } else {
      raster_preprocess_cpu(p.d, std::get<0>(args), std::get<1>(args), std::get<2>(args), std::get<3>(args),
                            std::get<4>(args), std::get<5>(args), std::get<6>(args), std::get<7>(args),
                            H.data_ptr<float>(), c2.data_ptr<float>(), depth.data_ptr<float>(), rect.data_ptr<int>(),
                            rgb.data_ptr<float>(), normal.data_ptr<float>(), means2d.data_ptr<float>(),
                            visible.data_ptr<bool>());
    }
  }
  return {H, c2, depth, rect, rgb, normal, means2d, visible};
}

c10::optional<Tensor> opt_contig(const c10::optional<Tensor>& t, const char* name, std::initializer_list<int64_t> shape,
                                 const Tensor& ref) {
  if (!t.has_value()) return c10::nullopt;
  check(*t, name, at::kFloat, shape, ref);
  return t->contiguous();
}

template <bool kCuda>
Tensor4 preprocess_bwd_impl(const Tensor& means, const Tensor& quats, const Tensor& scales, const Tensor& opac,
                            const Tensor& sh, int64_t degree, const Tensor& viewmats, const Tensor& Ks,
                            const Tensor& campos, int64_t width, int64_t height, double near, double far,
                            const Tensor& rect_in, const c10::optional<Tensor>& gH_in,
                            const c10::optional<Tensor>& gc2_in, const c10::optional<Tensor>& grgb_in,
                            const c10::optional<Tensor>& gnormal_in) {
  Pre p = prepare(means, quats, scales, opac, sh, degree, viewmats, Ks, campos, width, height, near, far);
  const int64_t C = p.d.C, N = p.d.N;
  check(rect_in, "rect", at::kInt, {C, N, 4}, means);
  const Tensor rect = rect_in.contiguous();
  const auto gH = opt_contig(gH_in, "grad_H", {C, N, RASTER_H}, means);
  const auto gc2 = opt_contig(gc2_in, "grad_c2", {C, N, 2}, means);
  const auto grgb = opt_contig(grgb_in, "grad_rgb", {C, N, 3}, means);
  const auto gnormal = opt_contig(gnormal_in, "grad_normal", {C, N, 3}, means);
  Tensor gmeans = at::zeros_like(p.means), gquats = at::zeros_like(p.quats), gscales = at::zeros_like(p.scales);
  Tensor gsh = at::zeros_like(p.sh);
  if (C * N > 0) {
    if constexpr (kCuda) {
#ifdef IRGSPP_WITH_CUDA
      const c10::cuda::CUDAGuard guard(means.device());
      raster_preprocess_bwd_cuda(p.d, p.means.data_ptr<float>(), p.quats.data_ptr<float>(), p.scales.data_ptr<float>(),
                                 p.sh.data_ptr<float>(), p.viewmats.data_ptr<float>(), p.Ks.data_ptr<float>(),
                                 p.campos.data_ptr<float>(), rect.data_ptr<int>(), fptr(gH), fptr(gc2), fptr(grgb),
                                 fptr(gnormal), gmeans.data_ptr<float>(), gquats.data_ptr<float>(),
                                 gscales.data_ptr<float>(), gsh.data_ptr<float>(),
                                 c10::cuda::getCurrentCUDAStream().stream());
#endif
    } else {
      raster_preprocess_bwd_cpu(p.d, p.means.data_ptr<float>(), p.quats.data_ptr<float>(), p.scales.data_ptr<float>(),
                                p.sh.data_ptr<float>(), p.viewmats.data_ptr<float>(), p.Ks.data_ptr<float>(),
                                p.campos.data_ptr<float>(), rect.data_ptr<int>(), fptr(gH), fptr(gc2), fptr(grgb),
                                fptr(gnormal), gmeans.data_ptr<float>(), gquats.data_ptr<float>(),
                                gscales.data_ptr<float>(), gsh.data_ptr<float>());
    }
  }
  return {gmeans, gquats, gscales, gsh};
}

struct Ren {
  RenderDims d;
  Tensor tile_start, ids, H, c2, opac, rect, ch;
};

Ren prepare_render(const Tensor& tile_start, const Tensor& ids, const Tensor& H, const Tensor& c2, const Tensor& opac,
                   const Tensor& rect, const Tensor& ch, int64_t width, int64_t height, double near, double far,
                   int64_t lowpass) {
  const int64_t C = H.size(0), N = H.size(1), D = ch.size(2);
  const int64_t tx = (width + RASTER_TILE - 1) / RASTER_TILE, ty = (height + RASTER_TILE - 1) / RASTER_TILE;
  check(H, "H", at::kFloat, {C, N, RASTER_H}, H);
  check(c2, "c2", at::kFloat, {C, N, 2}, H);
  check(opac, "opacities", at::kFloat, {N}, H);
  check(rect, "rect", at::kInt, {C, N, 4}, H);
  check(ch, "channels", at::kFloat, {C, N, -1}, H);
  check(tile_start, "tile_start", at::kInt, {C * tx * ty + 1}, H);
  check(ids, "ids", at::kInt, {-1}, H);
  TORCH_CHECK(D >= 1 && D <= 64, "raster: 1..64 blended channels supported, got ", D);
  TORCH_CHECK(lowpass == RASTER_LOWPASS_MAX || lowpass == RASTER_LOWPASS_AREA,
              "raster: lowpass must be 0 (max, 2DGS) or 1 (area), got ", lowpass);
  TORCH_CHECK(C * N < (int64_t(1) << 31) && ids.size(0) < (int64_t(1) << 31), "raster: too many splats");
  Ren r;
  r.d = RenderDims{C, N, static_cast<int>(D), static_cast<int>(width), static_cast<int>(height),
                   static_cast<int>(tx), static_cast<int>(ty), static_cast<float>(near), static_cast<float>(far),
                   static_cast<int>(lowpass)};
  r.tile_start = tile_start.contiguous(), r.ids = ids.contiguous(), r.H = H.contiguous(), r.c2 = c2.contiguous();
  r.opac = opac.contiguous(), r.rect = rect.contiguous(), r.ch = ch.contiguous();
  return r;
}

template <bool kCuda>
Tensor5 render_impl(const Tensor& tile_start, const Tensor& ids, const Tensor& H, const Tensor& c2,
                    const Tensor& opac, const Tensor& rect, const Tensor& ch, int64_t width, int64_t height,
                    double near, double far, int64_t lowpass) {
  Ren r = prepare_render(tile_start, ids, H, c2, opac, rect, ch, width, height, near, far, lowpass);
  const auto fo = H.options();
  const int64_t C = r.d.C;
  Tensor acc = at::empty({C, height, width, r.d.D}, fo), aux = at::empty({C, height, width, RASTER_AUX}, fo);
  Tensor t_final = at::empty({C, height, width}, fo);
  Tensor last = at::empty({C, height, width}, fo.dtype(at::kInt)), median = at::empty_like(last);
  if (C > 0) {
    if constexpr (kCuda) {
#ifdef IRGSPP_WITH_CUDA
      const c10::cuda::CUDAGuard guard(H.device());
      raster_render_cuda(r.d, r.tile_start.data_ptr<int>(), r.ids.data_ptr<int>(), r.H.data_ptr<float>(),
                         r.c2.data_ptr<float>(), r.opac.data_ptr<float>(), r.rect.data_ptr<int>(), r.ch.data_ptr<float>(),
                         acc.data_ptr<float>(), aux.data_ptr<float>(), t_final.data_ptr<float>(), last.data_ptr<int>(),
                         median.data_ptr<int>(), c10::cuda::getCurrentCUDAStream().stream());
#endif
    } else {
      raster_render_cpu(r.d, r.tile_start.data_ptr<int>(), r.ids.data_ptr<int>(), r.H.data_ptr<float>(),
                        r.c2.data_ptr<float>(), r.opac.data_ptr<float>(), r.rect.data_ptr<int>(), r.ch.data_ptr<float>(),
                        acc.data_ptr<float>(), aux.data_ptr<float>(), t_final.data_ptr<float>(), last.data_ptr<int>(),
                        median.data_ptr<int>());
    }
  }
  return {acc, aux, t_final, last, median};
}

template <bool kCuda>
Tensor4 render_bwd_impl(const Tensor& tile_start, const Tensor& ids, const Tensor& H, const Tensor& c2,
                        const Tensor& opac, const Tensor& rect, const Tensor& ch, int64_t width, int64_t height,
                        double near, double far, const Tensor& t_final_in, const Tensor& last_in,
                        const Tensor& median_in, const Tensor& g_acc_in, const Tensor& g_aux_in, bool need_geom,
                        bool need_opac, bool need_ch, int64_t lowpass) {
  Ren r = prepare_render(tile_start, ids, H, c2, opac, rect, ch, width, height, near, far, lowpass);
  const int64_t C = r.d.C;
  check(t_final_in, "t_final", at::kFloat, {C, height, width}, H);
  check(last_in, "last", at::kInt, {C, height, width}, H);
  check(median_in, "median", at::kInt, {C, height, width}, H);
  check(g_acc_in, "grad_acc", at::kFloat, {C, height, width, r.d.D}, H);
  check(g_aux_in, "grad_aux", at::kFloat, {C, height, width, RASTER_AUX}, H);
  const Tensor t_final = t_final_in.contiguous(), last = last_in.contiguous(), median = median_in.contiguous();
  const Tensor g_acc = g_acc_in.contiguous(), g_aux = g_aux_in.contiguous();
  Tensor gH = at::zeros_like(r.H), gc2 = at::zeros_like(r.c2), gopac = at::zeros_like(r.opac),
         gch = at::zeros_like(r.ch);
  float* pgH = need_geom ? gH.data_ptr<float>() : nullptr;
  float* pgc2 = need_geom ? gc2.data_ptr<float>() : nullptr;
  float* pgo = need_opac ? gopac.data_ptr<float>() : nullptr;
  float* pgch = need_ch ? gch.data_ptr<float>() : nullptr;
  if (C > 0 && (need_geom || need_opac || need_ch)) {
    if constexpr (kCuda) {
#ifdef IRGSPP_WITH_CUDA
      const c10::cuda::CUDAGuard guard(H.device());
      raster_render_bwd_cuda(r.d, r.tile_start.data_ptr<int>(), r.ids.data_ptr<int>(), r.H.data_ptr<float>(),
                             r.c2.data_ptr<float>(), r.opac.data_ptr<float>(), r.rect.data_ptr<int>(),
                             r.ch.data_ptr<float>(), t_final.data_ptr<float>(), last.data_ptr<int>(),
                             median.data_ptr<int>(), g_acc.data_ptr<float>(), g_aux.data_ptr<float>(), pgH, pgc2, pgo,
                             pgch, c10::cuda::getCurrentCUDAStream().stream());
#endif
    } else {
      raster_render_bwd_cpu(r.d, r.tile_start.data_ptr<int>(), r.ids.data_ptr<int>(), r.H.data_ptr<float>(),
                            r.c2.data_ptr<float>(), r.opac.data_ptr<float>(), r.rect.data_ptr<int>(),
                            r.ch.data_ptr<float>(), t_final.data_ptr<float>(), last.data_ptr<int>(),
                            median.data_ptr<int>(), g_acc.data_ptr<float>(), g_aux.data_ptr<float>(), pgH, pgc2, pgo,
                            pgch);
    }
  }
  return {gH, gc2, gopac, gch};
}

// Test op: sh_basis and sh_basis_grad of sh.h for unit directions [R,3] -> [R,4,16] (value, d/dx,
// d/dy, d/dz; entries past (degree+1)^2 are zero). CPU only.
Tensor sh_basis_grad_cpu(const Tensor& dirs_in, int64_t degree) {
  check(dirs_in, "dirs", at::kFloat, {-1, 3}, dirs_in);
  TORCH_CHECK(degree >= 0 && degree <= 3, "raster_sh_basis_grad: degree must be 0..3, got ", degree);
  const Tensor dirs = dirs_in.contiguous();
  const int64_t R = dirs.size(0);
  Tensor out = at::zeros({R, 4, 16}, dirs.options());
  const float* d = dirs.data_ptr<float>();
  float* o = out.data_ptr<float>();
  for (int64_t i = 0; i < R; ++i) {
    const Vec3 v = make_vec3(d[3 * i], d[3 * i + 1], d[3 * i + 2]);
    float* oi = o + 64 * i;
    sh_basis(static_cast<int>(degree), v, oi);
    sh_basis_grad(static_cast<int>(degree), v, oi + 16, oi + 32, oi + 48);
  }
  return out;
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(irgspp, m) {
  m.def(
      "raster_preprocess(Tensor means, Tensor quats, Tensor scales, Tensor opacities, Tensor sh, int degree, "
      "Tensor viewmats, Tensor Ks, Tensor campos, int width, int height, float near, float far) "
      "-> (Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor)");
  m.def(
      "raster_preprocess_bwd(Tensor means, Tensor quats, Tensor scales, Tensor opacities, Tensor sh, int degree, "
      "Tensor viewmats, Tensor Ks, Tensor campos, int width, int height, float near, float far, Tensor rect, "
      "Tensor? grad_H, Tensor? grad_c2, Tensor? grad_rgb, Tensor? grad_normal) -> (Tensor, Tensor, Tensor, Tensor)");
  m.def(
      "raster_render(Tensor tile_start, Tensor ids, Tensor H, Tensor c2, Tensor opacities, Tensor rect, "
      "Tensor channels, int width, int height, float near, float far, int lowpass=0) "
      "-> (Tensor, Tensor, Tensor, Tensor, Tensor)");
  m.def(
      "raster_render_bwd(Tensor tile_start, Tensor ids, Tensor H, Tensor c2, Tensor opacities, Tensor rect, "
      "Tensor channels, int width, int height, float near, float far, Tensor t_final, Tensor last, Tensor median, "
      "Tensor grad_acc, Tensor grad_aux, bool need_geom, bool need_opacity, bool need_channels, int lowpass=0) "
      "-> (Tensor, Tensor, Tensor, Tensor)");
  m.def("raster_sh_basis_grad(Tensor dirs, int degree) -> Tensor");
}
TORCH_LIBRARY_IMPL(irgspp, CPU, m) {
  m.impl("raster_preprocess", &preprocess_impl<false>);
  m.impl("raster_preprocess_bwd", &preprocess_bwd_impl<false>);
  m.impl("raster_render", &render_impl<false>);
  m.impl("raster_render_bwd", &render_bwd_impl<false>);
  m.impl("raster_sh_basis_grad", &sh_basis_grad_cpu);
}
#ifdef IRGSPP_WITH_CUDA
TORCH_LIBRARY_IMPL(irgspp, CUDA, m) {
  m.impl("raster_preprocess", &preprocess_impl<true>);
  m.impl("raster_preprocess_bwd", &preprocess_bwd_impl<true>);
  m.impl("raster_render", &render_impl<true>);
  m.impl("raster_render_bwd", &render_bwd_impl<true>);
}
#endif

}  // namespace irgspp
