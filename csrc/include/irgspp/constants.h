// Mirror of irgspp/constants.py (the reasons are written there, once).
// tests/test_constants.py parses this file and checks every value against the Python module.
#pragma once

namespace irgspp {

constexpr float PI = 3.14159265358979323846f;
constexpr float INV_PI = 0.31830988618379067154f;
constexpr float TWO_PI = 6.28318530717958647692f;
constexpr float INV_TWO_PI = 0.15915494309189533577f;
constexpr float INV_FOUR_PI = 0.07957747154594766788f;

constexpr float NORMALIZE_EPS2 = 1e-20f;
constexpr float MIN_GGX_ALPHA = 1e-4f;
constexpr float MIRROR_GGX_ALPHA = 1e-3f;
constexpr float MIN_COS = 1e-7f;
constexpr float DIELECTRIC_F0 = 0.04f;

constexpr float SPLAT_MIN_ALPHA = 1.0f / 255.0f;
constexpr float SPLAT_MAX_ALPHA = 0.99f;
constexpr float SPLAT_T_MIN = 1e-4f;
constexpr float SPLAT_LOWPASS_INV_SQ = 2.0f;
// Low-pass modes of the rasterizer (a per-call argument): 2DGS's max(G, G_lowpass), or the
// low-pass term weighted by the splat's screen area over its own (raster_math.h, lowpass_weight).
constexpr int RASTER_LOWPASS_MAX = 0;
constexpr int RASTER_LOWPASS_AREA = 1;

// raster
constexpr float SPLAT_NEAR_PLANE = 0.2f;
constexpr float SPLAT_FAR_PLANE = 100.0f;
constexpr float SPLAT_MEDIAN_T = 0.5f;

constexpr float MIN_PDF = 1e-12f;

constexpr float ENV_MIN_SIN_THETA = 1e-7f;

// denoise (cross-bilateral filter, paper Eq. 7)
constexpr float DENOISE_B3_CENTER = 3.0f / 8.0f;
constexpr float DENOISE_B3_NEAR = 1.0f / 4.0f;
constexpr float DENOISE_B3_FAR = 1.0f / 16.0f;
constexpr float DENOISE_DEPTH_EPS_REL = 1e-3f;
constexpr float DENOISE_ALBEDO_EPS = 1e-2f;

}  // namespace irgspp
