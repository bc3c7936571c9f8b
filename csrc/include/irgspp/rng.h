// Counter-based RNG: twin of irgspp/shading/rng.py (the construction is documented there).
// Every number is a pure function of (seed, pixel, sample, dim), so CPU, CUDA and torch draw
// identical streams in any order.
#pragma once

#include <cstdint>

#include "irgspp/common.h"

namespace irgspp {

constexpr uint32_t RNG_GOLDEN = 0x9e3779b9u;
// 2^-24: (h >> 8) * 2^-24 is exactly representable and < 1.
constexpr float RNG_U24 = 5.9604644775390625e-8f;

// Wellons' lowbias32 integer hash.
IRGS_HD uint32_t rng_mix(uint32_t x) {
  x ^= x >> 16;
  x *= 0x7feb352du;
  x ^= x >> 15;
  x *= 0x846ca68bu;
  x ^= x >> 16;
  return x;
}

IRGS_HD uint32_t rng_step(uint32_t h, uint32_t k) { return rng_mix((h ^ k) + RNG_GOLDEN); }

// (seed, pixel) partial key; compute once per pixel.
IRGS_HD uint32_t rng_pixel_key(uint32_t seed, uint64_t pixel) {
  uint32_t h = rng_mix(seed + RNG_GOLDEN);
  h = rng_step(h, static_cast<uint32_t>(pixel & 0xffffffffull));
  return rng_step(h, static_cast<uint32_t>(pixel >> 32));
}

IRGS_HD uint32_t rng_sample_key(uint32_t pixel_key, uint32_t sample) { return rng_step(pixel_key, sample); }

IRGS_HD uint32_t rng_u32_from_key(uint32_t sample_key, uint32_t dim) { return rng_step(sample_key, dim); }

// float in [0, 1) with 24 random bits.
IRGS_HD float rng_uniform_from_key(uint32_t sample_key, uint32_t dim) {
  return static_cast<float>(rng_u32_from_key(sample_key, dim) >> 8) * RNG_U24;
}

IRGS_HD float rng_uniform(uint32_t seed, uint64_t pixel, uint32_t sample, uint32_t dim) {
  return rng_uniform_from_key(rng_sample_key(rng_pixel_key(seed, pixel), sample), dim);
}

}  // namespace irgspp
