// Python module irgspp._C: loading it registers every op (torch.ops.irgspp.*) defined by the
// TORCH_LIBRARY_FRAGMENT blocks of the other translation units; build_info() says what was built.
#include <torch/extension.h>

#include "irgspp/constants.h"
#include "irgspp/raster_math.h"

#ifndef IRGSPP_CUDA_ARCHS
#define IRGSPP_CUDA_ARCHS ""
#endif

namespace {

py::dict build_info() {
  py::dict d;
#ifdef IRGSPP_WITH_CUDA
  d["cuda"] = true;
#else
  d["cuda"] = false;
#endif
  d["cuda_archs"] = std::string(IRGSPP_CUDA_ARCHS);
  py::dict c;
  c["PI"] = irgspp::PI;
  c["INV_PI"] = irgspp::INV_PI;
  c["TWO_PI"] = irgspp::TWO_PI;
  c["INV_TWO_PI"] = irgspp::INV_TWO_PI;
  c["INV_FOUR_PI"] = irgspp::INV_FOUR_PI;
  c["NORMALIZE_EPS2"] = irgspp::NORMALIZE_EPS2;
  c["MIN_GGX_ALPHA"] = irgspp::MIN_GGX_ALPHA;
  c["MIRROR_GGX_ALPHA"] = irgspp::MIRROR_GGX_ALPHA;
  c["MIN_COS"] = irgspp::MIN_COS;
  c["DIELECTRIC_F0"] = irgspp::DIELECTRIC_F0;
  c["SPLAT_MIN_ALPHA"] = irgspp::SPLAT_MIN_ALPHA;
  c["SPLAT_MAX_ALPHA"] = irgspp::SPLAT_MAX_ALPHA;
  c["SPLAT_T_MIN"] = irgspp::SPLAT_T_MIN;
  c["SPLAT_LOWPASS_INV_SQ"] = irgspp::SPLAT_LOWPASS_INV_SQ;
  c["MIN_PDF"] = irgspp::MIN_PDF;
  c["ENV_MIN_SIN_THETA"] = irgspp::ENV_MIN_SIN_THETA;
  c["SPLAT_NEAR_PLANE"] = irgspp::SPLAT_NEAR_PLANE;
  c["SPLAT_FAR_PLANE"] = irgspp::SPLAT_FAR_PLANE;
  c["SPLAT_MEDIAN_T"] = irgspp::SPLAT_MEDIAN_T;
  // denoise
  c["DENOISE_B3_CENTER"] = irgspp::DENOISE_B3_CENTER;
  c["DENOISE_B3_NEAR"] = irgspp::DENOISE_B3_NEAR;
  c["DENOISE_B3_FAR"] = irgspp::DENOISE_B3_FAR;
  c["DENOISE_DEPTH_EPS_REL"] = irgspp::DENOISE_DEPTH_EPS_REL;
  c["DENOISE_ALBEDO_EPS"] = irgspp::DENOISE_ALBEDO_EPS;
  d["constants"] = c;
  d["raster_tile"] = irgspp::RASTER_TILE;  // build-time choice (IRGSPP_RASTER_TILE), not a shared constant
  return d;
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.doc() = "irgspp native kernels (ops are registered under torch.ops.irgspp)";
  m.def("build_info", &build_info, "What this build contains: CUDA or not, archs, constants.");
}
