// Watertight ray-triangle intersection (Woop, Benthin, Wald, "Watertight Ray/Triangle
// Intersection", JCGT 2013), written once for host and device.
//
// Why watertight: a ray through a shared edge or vertex of a closed mesh must hit at least one of
// the triangles sharing it, or relighting leaks light through the mesh. The test shears the
// triangle into a ray-aligned frame and evaluates the three 2D edge functions; an edge shared by
// two triangles gives exactly negated values in both (P.x*Q.y - P.y*Q.x is antisymmetric in IEEE
// arithmetic), and a zero is re-evaluated in double.
//
// Every product and sum goes through rt_mul / rt_add / rt_sub. On the device these are the
// _rn intrinsics, which the compiler never contracts into FMAs: contraction would break the
// antisymmetry above and would make CPU and CUDA results differ in the last bit. With them the
// CPU and CUDA paths return bit-identical t and barycentrics. (Host builds must not enable FMA
// contraction either; the default x86-64 flags do not.)
#pragma once

#include <cmath>

#include "irgspp/common.h"
#include "irgspp/vec.h"

namespace irgspp {

IRGS_HD float rt_mul(float a, float b) {
#if defined(__CUDA_ARCH__)
  return __fmul_rn(a, b);
#else
  return a * b;
#endif
}
IRGS_HD float rt_add(float a, float b) {
#if defined(__CUDA_ARCH__)
  return __fadd_rn(a, b);
#else
  return a + b;
#endif
}
IRGS_HD float rt_sub(float a, float b) {
#if defined(__CUDA_ARCH__)
  return __fsub_rn(a, b);
#else
  return a - b;
#endif
}

// True for a finite x (false for NaN and +-inf); portable to host and device without <cmath>
// overload questions. Valid because no fast-math flag is used anywhere in the build.
IRGS_HD bool rt_finite(float x) { return (x - x) == 0.0f; }

// Component k (0, 1, 2) of v via selects, so the device code keeps v in registers.
IRGS_HD float vec_get(Vec3 v, int k) { return k == 0 ? v.x : (k == 1 ? v.y : v.z); }

// Per-ray precomputation of the shear transform.
struct WatertightRay {
  Vec3 org;
  int kx, ky, kz;  // kz: dominant axis of the direction; (kx, ky) keep the winding
  float sx, sy, sz;
  bool valid;  // false for a zero, NaN or infinite direction (the ray hits nothing)
};

IRGS_HD WatertightRay make_watertight_ray(Vec3 o, Vec3 d) {
  WatertightRay r;
  r.org = o;
  const float ax = fabsf(d.x), ay = fabsf(d.y), az = fabsf(d.z);
  r.kz = (ax >= ay && ax >= az) ? 0 : (ay >= az ? 1 : 2);
  r.kx = r.kz == 2 ? 0 : r.kz + 1;
  r.ky = r.kx == 2 ? 0 : r.kx + 1;
  const float dz = vec_get(d, r.kz);
  if (dz < 0.0f) {
    const int tmp = r.kx;
    r.kx = r.ky;
    r.ky = tmp;
  }
  const bool finite = rt_finite(o.x) && rt_finite(o.y) && rt_finite(o.z) && rt_finite(d.x) &&
                      rt_finite(d.y) && rt_finite(d.z);
  r.valid = finite && dz != 0.0f;
  const float safe_dz = r.valid ? dz : 1.0f;
  r.sx = vec_get(d, r.kx) / safe_dz;
  r.sy = vec_get(d, r.ky) / safe_dz;
  r.sz = 1.0f / safe_dz;
  return r;
}

// Intersection of the ray with triangle (p0, p1, p2) at t in [tmin, tmax] (inclusive).
// On a hit writes t and the barycentric weights (b1, b2) of p1 and p2 (p = (1-b1-b2) p0 + b1 p1
// + b2 p2, Embree's (u, v)) and returns true. Degenerate (zero-area) triangles never hit.
IRGS_HD bool intersect_triangle_watertight(const WatertightRay& r, Vec3 p0, Vec3 p1, Vec3 p2, float tmin,
                                           float tmax, float* t_out, float* b1_out, float* b2_out) {
  const Vec3 A = make_vec3(rt_sub(p0.x, r.org.x), rt_sub(p0.y, r.org.y), rt_sub(p0.z, r.org.z));
  const Vec3 B = make_vec3(rt_sub(p1.x, r.org.x), rt_sub(p1.y, r.org.y), rt_sub(p1.z, r.org.z));
  const Vec3 C = make_vec3(rt_sub(p2.x, r.org.x), rt_sub(p2.y, r.org.y), rt_sub(p2.z, r.org.z));
  const float Akz = vec_get(A, r.kz), Bkz = vec_get(B, r.kz), Ckz = vec_get(C, r.kz);
  const float Ax = rt_sub(vec_get(A, r.kx), rt_mul(r.sx, Akz));
  const float Ay = rt_sub(vec_get(A, r.ky), rt_mul(r.sy, Akz));
  const float Bx = rt_sub(vec_get(B, r.kx), rt_mul(r.sx, Bkz));
  const float By = rt_sub(vec_get(B, r.ky), rt_mul(r.sy, Bkz));
  const float Cx = rt_sub(vec_get(C, r.kx), rt_mul(r.sx, Ckz));
  const float Cy = rt_sub(vec_get(C, r.ky), rt_mul(r.sy, Ckz));
  float U = rt_sub(rt_mul(Cx, By), rt_mul(Cy, Bx));
  float V = rt_sub(rt_mul(Ax, Cy), rt_mul(Ay, Cx));
  float W = rt_sub(rt_mul(Bx, Ay), rt_mul(By, Ax));
  if (U == 0.0f || V == 0.0f || W == 0.0f) {
    // Products of two floats are exact in double, so the sign of each edge function is exact.
    U = static_cast<float>(static_cast<double>(Cx) * By - static_cast<double>(Cy) * Bx);
    V = static_cast<float>(static_cast<double>(Ax) * Cy - static_cast<double>(Ay) * Cx);
    W = static_cast<float>(static_cast<double>(Bx) * Ay - static_cast<double>(By) * Ax);
  }
  if ((U < 0.0f || V < 0.0f || W < 0.0f) && (U > 0.0f || V > 0.0f || W > 0.0f)) return false;
  const float det = rt_add(rt_add(U, V), W);
  if (det == 0.0f || !rt_finite(det)) return false;
  const float Az = rt_mul(r.sz, Akz), Bz = rt_mul(r.sz, Bkz), Cz = rt_mul(r.sz, Ckz);
  const float T = rt_add(rt_add(rt_mul(U, Az), rt_mul(V, Bz)), rt_mul(W, Cz));
  const float t = T / det;
  if (!(t >= tmin && t <= tmax)) return false;
  *t_out = t;
  *b1_out = V / det;
  *b2_out = W / det;
  return true;
}

}  // namespace irgspp
