"""Numerical constants shared by the torch, C++ and CUDA paths.

Each constant is defined here once, with its reason, and mirrored in
``csrc/include/irgspp/constants.h``; ``tests/test_constants.py`` checks that the two agree
(and, when the extension is built, that the compiled values agree too).
"""

from __future__ import annotations

import math

PI = math.pi
INV_PI = 1.0 / math.pi
TWO_PI = 2.0 * math.pi
INV_TWO_PI = 1.0 / (2.0 * math.pi)
INV_FOUR_PI = 1.0 / (4.0 * math.pi)

# Below this squared length a vector has no reliable direction in float32 (its components are
# ~1e-10 relative), so normalisation returns a fallback instead of dividing by ~0.
NORMALIZE_EPS2 = 1e-20

# GGX alpha = roughness^2. Below 1e-4 the NDF peak D ~ 1/(pi alpha^2) exceeds 3e7 and float32
# products of D with G and F lose all precision; the evaluation clamps alpha here.
MIN_GGX_ALPHA = 1e-4
# Below this alpha a lobe is treated as a mirror where a delta path is needed.
MIRROR_GGX_ALPHA = 1e-3

# Cosines smaller than this are treated as grazing: below it 1/cos factors (pdf conversions,
# Smith lambda) blow up past 1e7, and a sample there carries no energy that float32 can resolve.
MIN_COS = 1e-7

# Fresnel reflectance at normal incidence for dielectrics (index ~1.5), metallic workflow.
DIELECTRIC_F0 = 0.04

# 2D Gaussian splatting thresholds (3DGS/2DGS convention): contributions below 1/255 are
# invisible in an 8-bit image and skipped; alpha is capped at 0.99 so transmittance never hits
# exactly 0 (the backward pass divides by 1 - alpha); blending stops once T < 1e-4.
SPLAT_MIN_ALPHA = 1.0 / 255.0
SPLAT_MAX_ALPHA = 0.99
SPLAT_T_MIN = 1e-4
# 2DGS low-pass filter: screen-space Gaussian of this variance (pixels^2, as sigma^2 = 1/2 in
# 2DGS's "FilterInvSquare" = 2) guarantees every splat covers at least about one pixel when it
# is seen edge-on.
SPLAT_LOWPASS_INV_SQ = 2.0

# --- raster (irgspp/raster) ---
# Splats whose centre depth is outside (near, far) are culled (2DGS: z <= 0.2 is culled). The
# same two planes map depth to m = far/(far-near)·(1 - near/z) in [0, 1) for the 2DGS
# depth-distortion term, so the term is scale-aware like 2DGS's (which uses near 0.2, far 100).
SPLAT_NEAR_PLANE = 0.2
SPLAT_FAR_PLANE = 100.0
# Median depth is the depth of the splat at which transmittance falls through this (2DGS).
SPLAT_MEDIAN_T = 0.5

# Probability densities below this are treated as zero (invalid sample): weight and pdf are 0.
MIN_PDF = 1e-12

# Environment-map sampling: pdf per solid angle = pdf_uv / (2π² sin θ). Below this sin θ (within
# ~1e-7 rad of a pole) the ratio exceeds ~1e6·pdf_uv and float32 products with it lose meaning;
# such directions carry a vanishing share of the sphere, so their pdf is 0 (an invalid sample).
ENV_MIN_SIN_THETA = 1e-7

# --- denoise (cross-bilateral filter, paper Eq. 7) ---
# B3-spline a-trous taps h = [1/16, 1/4, 3/8, 1/4, 1/16] (SVGF): centre, first and second neighbour.
DENOISE_B3_CENTER = 3.0 / 8.0
DENOISE_B3_NEAR = 1.0 / 4.0
DENOISE_B3_FAR = 1.0 / 16.0
# The depth term's epsilon, relative to the centre depth: exp(-|z(p)-z(q)| / (sigma_z |grad z(p).(p-q)|
# + eps z(p))). Relative so the term stays scale-invariant (scene units do not matter). 1e-3 z is about
# one pixel footprint for a ~60 degree, 800 px camera: a fronto-parallel plane (grad z = 0) still
# accepts the sub-footprint second-order depth changes of a gently curved surface, and float32 depth
# rounding (~1e-7 z) is far below it.
DENOISE_DEPTH_EPS_REL = 1e-3
# Demodulation by a factor f (an albedo or a split-sum prediction; irgspp.denoise) divides by
# max(f, eps * mean_c(f)): a channel below 1% of the factor's channel mean would amplify the parts of
# the radiance not proportional to it (other lobes, noise) by more than 100x relative to the pixel's
# confidence mean_c(f), with which its ratio is weighted. Relative, so the factor's scale does not
# matter. Re-modulation multiplies by the same clamped factor: exact round trip.
DENOISE_ALBEDO_EPS = 1e-2
