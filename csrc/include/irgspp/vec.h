// Small 3-vector math usable from host and device code.
#pragma once

#include <cmath>

#include "irgspp/common.h"

namespace irgspp {

struct Vec3 {
  float x, y, z;
};

IRGS_HD Vec3 make_vec3(float x, float y, float z) { return Vec3{x, y, z}; }
IRGS_HD Vec3 operator+(Vec3 a, Vec3 b) { return {a.x + b.x, a.y + b.y, a.z + b.z}; }
IRGS_HD Vec3 operator-(Vec3 a, Vec3 b) { return {a.x - b.x, a.y - b.y, a.z - b.z}; }
IRGS_HD Vec3 operator-(Vec3 a) { return {-a.x, -a.y, -a.z}; }
IRGS_HD Vec3 operator*(Vec3 a, float s) { return {a.x * s, a.y * s, a.z * s}; }
IRGS_HD Vec3 operator*(float s, Vec3 a) { return {a.x * s, a.y * s, a.z * s}; }
IRGS_HD Vec3 operator*(Vec3 a, Vec3 b) { return {a.x * b.x, a.y * b.y, a.z * b.z}; }
IRGS_HD Vec3 operator/(Vec3 a, float s) { return {a.x / s, a.y / s, a.z / s}; }
IRGS_HD Vec3& operator+=(Vec3& a, Vec3 b) {
  a.x += b.x;
  a.y += b.y;
  a.z += b.z;
  return a;
}
IRGS_HD float dot(Vec3 a, Vec3 b) { return a.x * b.x + a.y * b.y + a.z * b.z; }
IRGS_HD Vec3 cross(Vec3 a, Vec3 b) {
  return {a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x};
}
IRGS_HD float length2(Vec3 a) { return dot(a, a); }

}  // namespace irgspp
