// Real spherical harmonics degree 0-3, 3DGS basis: twin of irgspp/sh.py (same constants, order,
// offset 0.5 and clamp). Coefficients are laid out [K][3] per splat (K = (degree+1)^2 or more).
#pragma once

#include "irgspp/common.h"
#include "irgspp/vec.h"

namespace irgspp {

constexpr float SH_C0 = 0.28209479177387814f;
constexpr float SH_C1 = 0.4886025119029199f;
constexpr float SH_C2_0 = 1.0925484305920792f, SH_C2_1 = -1.0925484305920792f, SH_C2_2 = 0.31539156525252005f,
                SH_C2_3 = -1.0925484305920792f, SH_C2_4 = 0.5462742152960396f;
constexpr float SH_C3_0 = -0.5900435899266435f, SH_C3_1 = 2.890611442640554f, SH_C3_2 = -0.4570457994644658f,
                SH_C3_3 = 0.3731763325901154f, SH_C3_4 = -0.4570457994644658f, SH_C3_5 = 1.445305721320277f,
                SH_C3_6 = -0.5900435899266435f;
constexpr float SH_OFFSET = 0.5f;

// Basis values b[0..(degree+1)^2) for a unit direction d.
IRGS_HD void sh_basis(int degree, Vec3 d, float* b) {
  const float x = d.x, y = d.y, z = d.z;
  b[0] = SH_C0;
  if (degree < 1) return;
  b[1] = -SH_C1 * y;
  b[2] = SH_C1 * z;
  b[3] = -SH_C1 * x;
  if (degree < 2) return;
  const float xx = x * x, yy = y * y, zz = z * z, xy = x * y, yz = y * z, xz = x * z;
  b[4] = SH_C2_0 * xy;
  b[5] = SH_C2_1 * yz;
  b[6] = SH_C2_2 * (2.0f * zz - xx - yy);
  b[7] = SH_C2_3 * xz;
  b[8] = SH_C2_4 * (xx - yy);
  if (degree < 3) return;
  b[9] = SH_C3_0 * y * (3.0f * xx - yy);
  b[10] = SH_C3_1 * xy * z;
  b[11] = SH_C3_2 * y * (4.0f * zz - xx - yy);
  b[12] = SH_C3_3 * z * (2.0f * zz - 3.0f * xx - 3.0f * yy);
  b[13] = SH_C3_4 * x * (4.0f * zz - xx - yy);
  b[14] = SH_C3_5 * z * (xx - yy);
  b[15] = SH_C3_6 * x * (xx - 3.0f * yy);
}

// d b_k / d(x, y, z) for k < (degree+1)^2, as three arrays (for gradients w.r.t. the direction).
IRGS_HD void sh_basis_grad(int degree, Vec3 d, float* bx, float* by, float* bz) {
  const float x = d.x, y = d.y, z = d.z;
  bx[0] = by[0] = bz[0] = 0.0f;
  if (degree < 1) return;
  bx[1] = 0.0f, by[1] = -SH_C1, bz[1] = 0.0f;
  bx[2] = 0.0f, by[2] = 0.0f, bz[2] = SH_C1;
  bx[3] = -SH_C1, by[3] = 0.0f, bz[3] = 0.0f;
  if (degree < 2) return;
  const float xx = x * x, yy = y * y, zz = z * z;
  bx[4] = SH_C2_0 * y, by[4] = SH_C2_0 * x, bz[4] = 0.0f;
  bx[5] = 0.0f, by[5] = SH_C2_1 * z, bz[5] = SH_C2_1 * y;
  bx[6] = -2.0f * SH_C2_2 * x, by[6] = -2.0f * SH_C2_2 * y, bz[6] = 4.0f * SH_C2_2 * z;
  bx[7] = SH_C2_3 * z, by[7] = 0.0f, bz[7] = SH_C2_3 * x;
  bx[8] = 2.0f * SH_C2_4 * x, by[8] = -2.0f * SH_C2_4 * y, bz[8] = 0.0f;
  if (degree < 3) return;
  bx[9] = SH_C3_0 * 6.0f * x * y, by[9] = SH_C3_0 * 3.0f * (xx - yy), bz[9] = 0.0f;
  bx[10] = SH_C3_1 * y * z, by[10] = SH_C3_1 * x * z, bz[10] = SH_C3_1 * x * y;
  bx[11] = SH_C3_2 * (-2.0f * x * y), by[11] = SH_C3_2 * (4.0f * zz - xx - 3.0f * yy),
  bz[11] = SH_C3_2 * 8.0f * y * z;
  bx[12] = SH_C3_3 * (-6.0f * x * z), by[12] = SH_C3_3 * (-6.0f * y * z),
  bz[12] = SH_C3_3 * (6.0f * zz - 3.0f * xx - 3.0f * yy);
  bx[13] = SH_C3_4 * (4.0f * zz - 3.0f * xx - yy), by[13] = SH_C3_4 * (-2.0f * x * y),
  bz[13] = SH_C3_4 * 8.0f * x * z;
  bx[14] = SH_C3_5 * 2.0f * x * z, by[14] = SH_C3_5 * (-2.0f * y * z), bz[14] = SH_C3_5 * (xx - yy);
  bx[15] = SH_C3_6 * (3.0f * xx - 3.0f * yy), by[15] = SH_C3_6 * (-6.0f * x * y), bz[15] = 0.0f;
}

// Raw SH sum (no offset, no clamp) of `coeffs` ([K][3] floats) in direction d.
template <int DEG>
IRGS_HD Vec3 eval_sh_t(const float* coeffs, Vec3 d) {
  float b[16];
  sh_basis(DEG, d, b);
  constexpr int n = (DEG + 1) * (DEG + 1);
  Vec3 c = make_vec3(0.0f, 0.0f, 0.0f);
#if defined(__CUDA_ARCH__)
#pragma unroll
#endif
  for (int k = 0; k < n; ++k) c += make_vec3(coeffs[3 * k], coeffs[3 * k + 1], coeffs[3 * k + 2]) * b[k];
  return c;
}

// Dispatches on the degree so that the basis stays in registers on the GPU (no local memory).
IRGS_HD Vec3 eval_sh(int degree, const float* coeffs, Vec3 d) {
  switch (degree) {
    case 0: return eval_sh_t<0>(coeffs, d);
    case 1: return eval_sh_t<1>(coeffs, d);
    case 2: return eval_sh_t<2>(coeffs, d);
    default: return eval_sh_t<3>(coeffs, d);
  }
}

}  // namespace irgspp
