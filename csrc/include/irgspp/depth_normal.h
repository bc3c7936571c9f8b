// World normals from a depth map by central differences of back-projected points (2DGS), and the
// backward; shared by the CPU and CUDA kernels. Twin of irgspp.raster.depth_to_normal_reference:
// pixel (x, y) (centre x + 0.5, y + 0.5) at camera z d lifts to p = d·(xn, yn, 1) with
// yn = (y + 0.5 - cy)/fy, xn = (x + 0.5 - cx - s·yn)/fx; at interior pixels
// n = safe_normalize(R^T ((p[y+1] - p[y-1]) x (p[x+1] - p[x-1]))) (world; R^T of a camera-space
// cross product equals the cross product of the world-space differences), 0 on the border.
#pragma once

#include "irgspp/common.h"
#include "irgspp/constants.h"
#include "irgspp/vec.h"

namespace irgspp {

struct DnCamera {
  float fx, fy, cx, cy, skew;
  float R[9];  // world -> camera rotation, row-major
};

// K [9] row-major intrinsics, V [16] row-major world -> camera transform.
IRGS_HD DnCamera dn_camera(const float* K, const float* V) {
  DnCamera c{K[0], K[4], K[2], K[5], K[1], {}};
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) c.R[3 * i + j] = V[4 * i + j];
  return c;
}

// Camera-space direction (xn, yn, 1) of pixel (x, y): p = depth · dir.
IRGS_HD Vec3 dn_dir(const DnCamera& c, int x, int y) {
  const float yn = (static_cast<float>(y) + 0.5f - c.cy) / c.fy;
  const float xn = (static_cast<float>(x) + 0.5f - c.cx - c.skew * yn) / c.fx;
  return make_vec3(xn, yn, 1.0f);
}

IRGS_HD Vec3 dn_point(const DnCamera& c, const float* depth, int W, int x, int y) {
  return dn_dir(c, x, y) * depth[static_cast<int64_t>(y) * W + x];
}

IRGS_HD bool dn_interior(int x, int y, int W, int H) { return x >= 1 && y >= 1 && x <= W - 2 && y <= H - 2; }

// Unnormalised world normal at an interior pixel; a = p[y+1] - p[y-1], b = p[x+1] - p[x-1] (camera).
IRGS_HD Vec3 dn_raw(const DnCamera& c, const float* depth, int W, int x, int y, Vec3& a, Vec3& b) {
  a = dn_point(c, depth, W, x, y + 1) - dn_point(c, depth, W, x, y - 1);
  b = dn_point(c, depth, W, x + 1, y) - dn_point(c, depth, W, x - 1, y);
  const Vec3 nc = cross(a, b);
  const float* R = c.R;
  return make_vec3(R[0] * nc.x + R[3] * nc.y + R[6] * nc.z, R[1] * nc.x + R[4] * nc.y + R[7] * nc.z,
                   R[2] * nc.x + R[5] * nc.y + R[8] * nc.z);
}

// Forward at one pixel: out[3].
IRGS_HD void dn_forward(const DnCamera& c, const float* depth, int W, int H, int x, int y, float* out) {
  Vec3 n = make_vec3(0.0f, 0.0f, 0.0f);
  if (dn_interior(x, y, W, H)) {
    Vec3 a, b;
    const Vec3 r = dn_raw(c, depth, W, x, y, a, b);
    const float n2 = length2(r);
    n = n2 > NORMALIZE_EPS2 ? r * (1.0f / sqrtf(n2)) : make_vec3(0.0f, 0.0f, 1.0f);
  }
  out[0] = n.x, out[1] = n.y, out[2] = n.z;
}

// dL/d depth at pixel (x, y), gathered from the (up to four) interior neighbours whose stencil
// reads it. grad: [H*W*3] upstream gradient of the normals of this image.
IRGS_HD float dn_backward(const DnCamera& c, const float* depth, const float* grad, int W, int H, int x, int y) {
  const Vec3 dir = dn_dir(c, x, y);
  float gd = 0.0f;
  // (neighbour dx, dy, role): role 0 = this pixel is +a, 1 = -a, 2 = +b, 3 = -b.
  const int nb[4][3] = {{0, -1, 0}, {0, 1, 1}, {-1, 0, 2}, {1, 0, 3}};
  for (int k = 0; k < 4; ++k) {
    const int qx = x + nb[k][0], qy = y + nb[k][1];
    if (!dn_interior(qx, qy, W, H)) continue;
    Vec3 a, b;
    const Vec3 r = dn_raw(c, depth, W, qx, qy, a, b);
    const float n2 = length2(r);
    if (!(n2 > NORMALIZE_EPS2)) continue;  // constant fallback: no gradient
    const float inv = 1.0f / sqrtf(n2);
    const Vec3 n = r * inv;
    const float* gq = grad + 3 * (static_cast<int64_t>(qy) * W + qx);
    const Vec3 g = make_vec3(gq[0], gq[1], gq[2]);
    const Vec3 gw = (g - n * dot(n, g)) * inv;  // d/d r of the normalisation
    const float* R = c.R;                       // r = R^T nc: d/d nc = R gw
    const Vec3 gc = make_vec3(R[0] * gw.x + R[1] * gw.y + R[2] * gw.z, R[3] * gw.x + R[4] * gw.y + R[5] * gw.z,
                              R[6] * gw.x + R[7] * gw.y + R[8] * gw.z);
    const int role = nb[k][2];
    const Vec3 gv = role < 2 ? cross(b, gc) : cross(gc, a);  // d/da of a x b, d/db of a x b
    gd += (role == 0 || role == 2 ? 1.0f : -1.0f) * dot(gv, dir);
  }
  return gd;
}

}  // namespace irgspp
