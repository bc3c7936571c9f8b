#!/usr/bin/env python
"""Synthetic ground-truth scenes rendered with Mitsuba 3 (the optional ``[synthetic]`` extra).

Procedural meshes with spatially varying principled materials (albedo, roughness, metallic
textures) lit by HDR environment maps, written in TensoIR layout (train_XXX/ test_XXX/ with
metadata.json, rgba.png, albedo.png, normal.png, roughness.png, metallic.png, depth.png and
rgba_{light}.png relit test views) plus a scene-level gt.json; ``--formats tensoir,nero`` also
writes the NeRO / GlossySynthetic layout under <out>/nero.

Conventions (DESIGN.md, checked by tests/test_mitsuba_conventions.py):
- env map: Mitsuba's ``envmap`` with to_world = ENV_TO_WORLD matches our lat-long convention,
  but places texel rows at v = j/(H-1); we feed it the map resampled to 2H+1 rows
  (``mitsuba_envmap_rows``) so its lookup equals bilinear interpolation of the original.
- sensor: to_world = Blender c2w @ diag(-1, 1, -1, 1).
- depth: Mitsuba 3.9.1's ``depth`` AOV is the ray distance measured from the near-clip plane
  point of the ray (t' = distance - near_clip / cos θ), NOT z-depth; we store camera z =
  t' cos θ + near_clip (per pixel centre).
- GT albedo / roughness / metallic: rendered with the ``aov`` integrator's ``albedo`` channel
  on a copy of the scene whose BSDFs are ``diffuse`` with the texture as reflectance (so they
  are pixel-footprint averages of exactly the textures Mitsuba uses); coverage comes from a
  constant-1 channel of the same samples and is divided out.
- Exposure: each light's scale is chosen after rendering so that <= ~1% of object pixels clip
  in 8-bit (the render is linear in the emitter, so scaling the HDR render is exact); the scale
  is recorded in gt.json and is part of the light.
- Material model: ``--bsdf principled`` (default; the committed scenes) is Mitsuba's Disney-style
  ``principled`` (diffuse with Schlick-weighted retro-reflection, exact dielectric Fresnel with
  eta 1.5, separable Smith G), not our Lambert + GGX metallic BRDF: a realistic target, not an
  exact one. ``--bsdf irgspp`` renders the same textures with our BRDF registered as a Mitsuba
  plugin (``register_irgspp_bsdf``), so the GT is exact for our material model
  (scripts/oracle_relight.py measures what either choice costs).

Usage:
  python scripts/make_scene.py --preset tiny --out assets/scenes/tiny
  python scripts/make_scene.py --preset demo --out assets/scenes/demo
  python scripts/make_scene.py --preset lowgloss --out assets/scenes/lowgloss
"""

from __future__ import annotations

import argparse
import math
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from irgspp.camera import Camera  # noqa: E402
from irgspp.data import imageio as dio  # noqa: E402
from irgspp.data._common import write_json  # noqa: E402
from irgspp.data.gt_render import MIN_COVERAGE  # noqa: E402  (below it a pixel's GT is undefined, stored 0)
from irgspp.data.tensoir import write_tensoir_view  # noqa: E402

# Mitsuba envmap frame -> our Z-up lat-long convention (DESIGN.md, Mitsuba facts).
ENV_TO_WORLD = [[0, 0, 1, 0], [1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 1]]
# Blender/OpenGL c2w -> Mitsuba sensor to_world (Mitsuba cameras look down +Z with +X left).
SENSOR_FLIP = np.diag([-1.0, 1.0, -1.0, 1.0])
# Near clip of the sensors: small, and corrected for exactly when converting depth.
NEAR_CLIP = 1e-3
# Fraction of object pixels allowed to clip (max channel > 1) after exposure.
CLIP_FRACTION = 0.01
ENVMAP_DIR = ROOT / "assets" / "envmaps"

PRESETS = {
    "tiny": dict(
        width=128,
        height=96,
        n_train=16,
        n_test=8,
        spp=256,
        aov_spp=16,
        objects=("blob",),
        train_light="courtyard",
        relight=("city", "forest"),
        fov_deg=40.0,
        radius=4.0,
        tex=(64, 128),
        mesh=(32, 64),
    ),
    "demo": dict(
        width=200,
        height=200,
        n_train=48,
        n_test=12,
        spp=128,
        aov_spp=16,
        objects=("blob", "torus"),
        train_light="courtyard",
        relight=("city", "night"),
        fov_deg=40.0,
        radius=5.0,
        tex=(128, 256),
        mesh=(64, 128),
    ),
    # Low gloss, two dielectric objects: the torus shadows the blob and both inter-reflect, and the
    # textures are piecewise-constant patches of a palette (no colour ramp across the object, so
    # shading is not in the texture's own span as on tiny's blob; docs/pipeline.md).
    "lowgloss": dict(
        width=128,
        height=128,
        n_train=32,
        n_test=8,
        spp=256,
        aov_spp=16,
        objects=("blob", "torus"),
        materials={"blob": "patches", "torus": "patches"},
        train_light="courtyard",
        relight=("city", "forest"),
        fov_deg=40.0,
        radius=5.0,
        tex=(64, 128),
        mesh=(48, 96),
    ),
    # The same objects, materials and lights at a size closer to the benchmarks' (100 views at 256²;
    # 197 s on 2 threads (llvm_ad_rgb), 13 MB): more views than lowgloss's 32 against the full schedule's
    # overfitting, more pixels against the representation's normal floor. Not committed; made when
    # needed (README, "Synthetic scenes").
    "lowgloss256": dict(
        width=256,
        height=256,
        n_train=100,
        n_test=8,
        spp=256,
        aov_spp=16,
        objects=("blob", "torus"),
        materials={"blob": "patches", "torus": "patches"},
        train_light="courtyard",
        relight=("city", "forest"),
        fov_deg=40.0,
        radius=5.0,
        tex=(64, 128),
        mesh=(48, 96),
    ),
    # Glossy (GlossySynthetic-like): both objects in "glossy_patches" (dielectric cells of roughness
    # 0.08-0.3 and metal cells of gold / silver / copper at 0.06-0.25), same objects and lights as
    # lowgloss256; for the glossy relighting goal (configs/glossy.yaml). Not committed.
    "glossy256": dict(
        width=256,
        height=256,
        n_train=100,
        n_test=8,
        spp=256,
        aov_spp=16,
        objects=("blob", "torus"),
        materials={"blob": "glossy_patches", "torus": "glossy_patches"},
        train_light="courtyard",
        relight=("city", "forest"),
        fov_deg=40.0,
        radius=5.0,
        tex=(64, 128),
        mesh=(48, 96),
    ),
}

# Base colours of the "glossy_patches" metal cells (linear): gold, silver, copper.
METAL_PALETTE = np.array([[0.95, 0.75, 0.35], [0.9, 0.9, 0.92], [0.93, 0.6, 0.5]])

# Palette of the "patches" textures (linear albedo): distinct hues and one grey, none near 0 or 1.
PATCH_PALETTE = np.array(
    [
        [0.62, 0.18, 0.14],
        [0.20, 0.48, 0.20],
        [0.14, 0.24, 0.58],
        [0.68, 0.58, 0.20],
        [0.45, 0.45, 0.45],
        [0.52, 0.22, 0.48],
        [0.18, 0.50, 0.52],
    ]
)


# ------------------------------------------------------------------------------- geometry


def _weld_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals, shared across vertices at the same position (UV seams,
    poles), so duplicated seam vertices shade identically."""
    key = np.round(v / 1e-6).astype(np.int64)
    _, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    acc = np.zeros((inv.max() + 1, 3))
    for k in range(3):
        np.add.at(acc, inv[f[:, k]], fn)
    n = acc[inv]
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def _grid_faces(nu: int, nv: int) -> np.ndarray:
    """Two triangles per quad of a (nv+1) x (nu+1) vertex grid, counter-clockwise seen from outside
    for our parametrisations."""
    i, j = np.meshgrid(np.arange(nv), np.arange(nu), indexing="ij")
    a = i * (nu + 1) + j
    b = a + 1
    c = a + (nu + 1)
    d = c + 1
    return np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)])


def make_blob(n_lat: int, n_lon: int, radius: float = 1.0, center=(0, 0, 0)):
    """A smoothly displaced UV sphere: (vertices [V,3], faces [F,3], uv [V,2], normals [V,3])."""
    th = np.linspace(0, math.pi, n_lat + 1)
    ph = np.linspace(0, 2 * math.pi, n_lon + 1)
    T, P = np.meshgrid(th, ph, indexing="ij")
    # every azimuthal term carries a sin(T) factor so the radius is single-valued at the poles
    r = radius * (
        1 + 0.10 * np.sin(3 * T) * np.cos(2 * P) + 0.06 * np.sin(T) ** 2 * np.cos(5 * T) * np.sin(3 * P + 0.5)
    )
    r = r * (1 + 0.05 * np.cos(T) ** 2)
    v = np.stack([r * np.sin(T) * np.cos(P), r * np.sin(T) * np.sin(P), r * np.cos(T)], -1).reshape(-1, 3)
    v = v + np.asarray(center, dtype=np.float64)
    uv = np.stack([P / (2 * math.pi), T / math.pi], -1).reshape(-1, 2)
    f = _grid_faces(n_lon, n_lat)
    f = f[np.abs(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])).sum(1) > 0]  # pole slivers
    n = _weld_normals(v, f)
    if np.mean(np.sum(n * (v - np.asarray(center, dtype=np.float64)), 1)) < 0:  # Mitsuba BSDFs are one-sided
        f = f[:, [0, 2, 1]]
        n = -n
    return v, f, uv, n


def make_torus(n_major: int, n_minor: int, R: float, r: float, center=(0, 0, 0), tilt_deg: float = 0.0):
    """A torus about +Z (tilted about X): (vertices, faces, uv, normals)."""
    a = np.linspace(0, 2 * math.pi, n_major + 1)
    b = np.linspace(0, 2 * math.pi, n_minor + 1)
    B, A = np.meshgrid(b, a, indexing="ij")
    v = np.stack([(R + r * np.cos(B)) * np.cos(A), (R + r * np.cos(B)) * np.sin(A), r * np.sin(B)], -1)
    v = v.reshape(-1, 3)
    t = math.radians(tilt_deg)
    rot = np.array([[1, 0, 0], [0, math.cos(t), -math.sin(t)], [0, math.sin(t), math.cos(t)]])
    v = v @ rot.T + np.asarray(center, dtype=np.float64)
    uv = np.stack([A / (2 * math.pi), B / (2 * math.pi)], -1).reshape(-1, 2)
    f = _grid_faces(n_major, n_minor)
    n = _weld_normals(v, f)
    # make sure normals point away from the tube centre line
    ring = np.stack([R * np.cos(A), R * np.sin(A), np.zeros_like(A)], -1).reshape(-1, 3) @ rot.T + center
    if np.mean(np.sum(n * (v - ring), 1)) < 0:
        f = f[:, [0, 2, 1]]
        n = -n
    return v, f, uv, n


def write_ply(path: Path, v, f, uv, n) -> None:
    """Binary little-endian PLY with positions, normals and (u, v) texture coordinates."""
    vert = np.zeros(len(v), dtype=[(k, "<f4") for k in ("x", "y", "z", "nx", "ny", "nz", "u", "v")])
    for k, col in zip(("x", "y", "z"), v.T, strict=True):
        vert[k] = col
    for k, col in zip(("nx", "ny", "nz"), n.T, strict=True):
        vert[k] = col
    vert["u"], vert["v"] = uv[:, 0], uv[:, 1]
    face = np.zeros(len(f), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    face["n"] = 3
    face["i"] = f
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(v)}\n"
        + "".join(f"property float {k}\n" for k in ("x", "y", "z", "nx", "ny", "nz", "u", "v"))
        + f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as fh:
        fh.write(header.encode("ascii"))
        fh.write(vert.tobytes())
        fh.write(face.tobytes())


# ------------------------------------------------------------------------------- textures


def _q8(x: np.ndarray) -> np.ndarray:
    """Quantise to the 8-bit values the texture PNG stores, so files and renders agree exactly."""
    return np.round(np.clip(x, 0, 1) * 255.0) / 255.0


def make_textures(kind: str, h: int, w: int, seed: int) -> dict[str, np.ndarray]:
    """Procedural linear textures (row 0 = v 0): albedo [h,w,3], roughness [h,w], metallic [h,w]."""
    rng = np.random.default_rng(seed)
    v, u = np.meshgrid((np.arange(h) + 0.5) / h, (np.arange(w) + 0.5) / w, indexing="ij")
    noise = (
        sum(
            rng.uniform(0.3, 1.0)
            * np.sin(2 * math.pi * (k1 * u + rng.uniform()))
            * np.sin(math.pi * (k2 * v + rng.uniform()))
            for k1, k2 in ((2, 3), (3, 5), (5, 2))
        )
        / 3.0
    )
    if kind == "blob":  # low gloss, dielectric, colourful
        hue = (u * 2 + 0.15 * noise) % 1.0
        base = np.stack([0.5 + 0.5 * np.cos(2 * math.pi * (hue + s)) for s in (0.0, 1 / 3, 2 / 3)], -1)
        checker = ((np.floor(u * 8) + np.floor(v * 6)) % 2)[..., None]
        albedo = 0.08 + 0.72 * base * (0.7 + 0.3 * checker)
        rough = 0.55 + 0.3 * (0.5 + 0.5 * noise) + 0.1 * checker[..., 0]
        metal = np.zeros((h, w))
    elif kind == "torus":  # glossy metal with dielectric bands
        gold = np.array([0.95, 0.75, 0.35])
        silver = np.array([0.9, 0.9, 0.92])
        t = (0.5 + 0.5 * np.sin(2 * math.pi * 3 * u))[..., None]
        albedo = gold * t + silver * (1 - t)
        band = (np.abs(((v * 4) % 1.0) - 0.5) < 0.12).astype(np.float64)
        albedo = albedo * (1 - band[..., None]) + np.array([0.1, 0.25, 0.6]) * band[..., None]
        rough = 0.12 + 0.18 * (0.5 + 0.5 * noise) + 0.25 * band
        metal = 1.0 - band
    elif kind == "patches":  # low gloss, dielectric, piecewise constant: 8 x 6 cells over (u, v)
        cu, cv = np.floor(u * 8).astype(int), np.floor(v * 6).astype(int)
        cell_colour = rng.integers(0, len(PATCH_PALETTE), size=(6, 8))
        cell_rough = rng.uniform(0.45, 0.8, size=(6, 8))
        albedo = PATCH_PALETTE[cell_colour[cv, cu]]
        rough = cell_rough[cv, cu]
        metal = np.zeros((h, w))
    elif kind == "glossy_patches":  # glossy: 8 x 6 cells, a third metal, all smooth
        cu, cv = np.floor(u * 8).astype(int), np.floor(v * 6).astype(int)
        cell_colour = rng.integers(0, len(PATCH_PALETTE), size=(6, 8))
        cell_metal = rng.uniform(size=(6, 8)) < 1 / 3
        cell_metal_colour = rng.integers(0, len(METAL_PALETTE), size=(6, 8))
        cell_rough = np.where(
            cell_metal, rng.uniform(0.06, 0.25, size=(6, 8)), rng.uniform(0.08, 0.3, size=(6, 8))
        )
        metal_cell = cell_metal[cv, cu]
        metal_colour = METAL_PALETTE[cell_metal_colour[cv, cu]]
        albedo = np.where(metal_cell[..., None], metal_colour, PATCH_PALETTE[cell_colour[cv, cu]])
        rough = cell_rough[cv, cu]
        metal = metal_cell.astype(np.float64)
    else:
        raise ValueError(f"unknown texture kind {kind!r}")
    return {"albedo": _q8(albedo), "roughness": _q8(rough), "metallic": _q8(metal)}


# ------------------------------------------------------------------------------- env maps


def mitsuba_envmap_rows(data: np.ndarray) -> np.ndarray:
    """[H, W, C] lat-long map -> [2H+1, W, C] whose rows at v = j/(2H) hold the bilinear
    interpolation of the original (texel centres at v = (i + 0.5)/H, clamped at the poles):
    Mitsuba's envmap places row j at v = j/(rows-1), so its lookup of this map equals our
    bilinear lookup of ``data``."""
    data = np.asarray(data)
    h = data.shape[0]
    out = np.empty((2 * h + 1, *data.shape[1:]), dtype=data.dtype)
    out[1::2] = data
    out[2:-1:2] = 0.5 * (data[:-1] + data[1:])
    out[0] = data[0]
    out[-1] = data[-1]
    return out


def envmap_path(name: str) -> Path:
    p = ENVMAP_DIR / f"{name}.exr"
    if not p.is_file():
        raise FileNotFoundError(
            f"env map {p} not found (available: {sorted(x.stem for x in ENVMAP_DIR.glob('*.exr'))})"
        )
    return p


# ------------------------------------------------------------------------------- cameras


def make_cameras(n: int, radius: float, width: int, height: int, fov_deg: float, seed: int, prefix: str):
    """n cameras on a Fibonacci spiral over elevations [-15°, 75°] (+ a random twist per split),
    looking at the origin with +Z up."""
    rng = np.random.default_rng(seed)
    off = rng.uniform(0, 2 * math.pi)
    golden = math.pi * (3 - math.sqrt(5))
    cams = []
    zlo, zhi = math.sin(math.radians(-15)), math.sin(math.radians(75))
    for k in range(n):
        z = zlo + (zhi - zlo) * (k + 0.5) / n
        az = off + golden * k
        rxy = math.sqrt(1 - z * z)
        eye = radius * np.array([rxy * math.cos(az), rxy * math.sin(az), z])
        target = rng.normal(0, 0.03, 3)
        cams.append(
            Camera.look_at(
                eye,
                target,
                (0, 0, 1),
                fov_x=math.radians(fov_deg),
                width=width,
                height=height,
                name=f"{prefix}_{k:03d}",
            )
        )
    return cams


# ------------------------------------------------------------------------------- Mitsuba


def _set_variant(variant: str, threads: int):
    import drjit as dr
    import mitsuba as mi

    if variant == "auto":
        try:
            mi.set_variant("llvm_ad_rgb")
            variant = "llvm_ad_rgb"
        except Exception as e:  # needs Debian's libllvm19
            print(f"llvm_ad_rgb unavailable ({e}); falling back to scalar_rgb", flush=True)
            mi.set_variant("scalar_rgb")
            variant = "scalar_rgb"
    else:
        mi.set_variant(variant)
    dr.set_thread_count(threads)
    mi.set_log_level(mi.LogLevel.Error)
    return mi, variant


# irgspp's BRDF (irgspp/shading/bsdf.py, DESIGN.md) as a Mitsuba BSDF plugin "irgspp" (``--bsdf
# irgspp``): Lambert (1 - m)·albedo/π + GGX with α = max(r², MIN_GGX_ALPHA), Schlick Fresnel with
# F0 = 0.04(1 - m) + albedo·m, height-correlated Smith G2; one-sided (zero unless both cosines
# >= MIN_COS). Sampling: our lobe choice (lum F(cos θv) vs lum kd), cosine or GGX VNDF.
IRGSPP_BSDF = "irgspp"


def register_irgspp_bsdf(mi) -> str:
    """Register the "irgspp" BSDF plugin for the current Mitsuba variant (idempotent); returns its
    name. Parameters: base_color (texture, linear), roughness, metallic (textures or floats)."""
    import drjit as dr

    from irgspp.constants import DIELECTRIC_F0, MIN_COS, MIN_GGX_ALPHA

    key = (IRGSPP_BSDF, mi.variant())
    if key in _REGISTERED:
        return IRGSPP_BSDF

    def _tex(props, name, default):
        if name in props:
            return (
                props.get_texture(name)
                if props.type(name) != mi.Properties.Type.Float
                else float(props[name])
            )
        return default

    class IrgsppBSDF(mi.BSDF):
        def __init__(self, props):
            mi.BSDF.__init__(self, props)
            self.base = _tex(props, "base_color", 0.5)
            self.rough = _tex(props, "roughness", 0.5)
            self.metal = _tex(props, "metallic", 0.0)
            diff = mi.BSDFFlags.DiffuseReflection | mi.BSDFFlags.FrontSide
            gloss = mi.BSDFFlags.GlossyReflection | mi.BSDFFlags.FrontSide
            self.m_components = [diff, gloss]
            self.m_flags = diff | gloss

        def _eval1(self, t, si, active):
            return mi.Float(t) if isinstance(t, float) else t.eval_1(si, active)

        def _params(self, si, active):
            base = mi.Color3f(self.base) if isinstance(self.base, float) else self.base.eval(si, active)
            r = self._eval1(self.rough, si, active)
            m = self._eval1(self.metal, si, active)
            alpha = dr.maximum(r * r, MIN_GGX_ALPHA)
            f0 = DIELECTRIC_F0 * (1.0 - m) + base * m
            kd = (1.0 - m) * base
            return alpha, f0, kd

        @staticmethod
        def _lam(c, a2):  # Λ'(ω) = sqrt(cos² + α² sin²)
            return dr.sqrt(dr.maximum(c * c + a2 * (1.0 - c * c), 0.0))

        def _eval_pdf(self, si, wo, active):
            alpha, f0, kd = self._params(si, active)
            ci = mi.Frame3f.cos_theta(si.wi)
            co = mi.Frame3f.cos_theta(wo)
            ok = active & (ci >= MIN_COS) & (co >= MIN_COS)
            h = dr.normalize(si.wi + wo)
            a2 = alpha * alpha
            ch = mi.Frame3f.cos_theta(h)
            dd = ch * ch * (a2 - 1.0) + 1.0
            d = a2 / (dr.pi * dd * dd)
            lam_i, lam_o = self._lam(ci, a2), self._lam(co, a2)
            vis = 0.5 / dr.maximum(co * lam_i + ci * lam_o, 1e-20)
            c5 = dr.clip(1.0 - dr.dot(wo, h), 0.0, 1.0)
            f = f0 + (1.0 - f0) * (c5 * c5 * c5 * c5 * c5)
            value = f * (d * vis * co) + kd * (dr.inv_pi * co)
            # Lobe choice as irgspp's sample_bsdf: lum(F(cos θv)) / (lum(F) + lum(kd)).
            cv = dr.clip(1.0 - ci, 0.0, 1.0)
            fv = f0 + (1.0 - f0) * (cv * cv * cv * cv * cv)
            ls, ld = mi.luminance(fv), mi.luminance(kd)
            ps = dr.select(ls + ld > 0, ls / dr.maximum(ls + ld, 1e-20), 0.5)
            pdf_ggx = dr.select(dr.dot(si.wi, h) > 0, d / (2.0 * (ci + lam_i)), 0.0)
            pdf = ps * pdf_ggx + (1.0 - ps) * dr.inv_pi * co
            return dr.select(ok, value, 0.0), dr.select(ok, pdf, 0.0), ps, alpha

        def eval(self, ctx, si, wo, active=True):
            return self._eval_pdf(si, wo, active)[0]

        def pdf(self, ctx, si, wo, active=True):
            return self._eval_pdf(si, wo, active)[1]

        def eval_pdf(self, ctx, si, wo, active=True):
            v, p, _, _ = self._eval_pdf(si, wo, active)
            return v, p

        def sample(self, ctx, si, sample1, sample2, active=True):
            alpha, f0, kd = self._params(si, active)
            ci = mi.Frame3f.cos_theta(si.wi)
            cv = dr.clip(1.0 - ci, 0.0, 1.0)
            fv = f0 + (1.0 - f0) * (cv * cv * cv * cv * cv)
            ls, ld = mi.luminance(fv), mi.luminance(kd)
            ps = dr.select(ls + ld > 0, ls / dr.maximum(ls + ld, 1e-20), 0.5)
            distr = mi.MicrofacetDistribution(mi.MicrofacetType.GGX, alpha, True)
            m_h, _ = distr.sample(si.wi, sample2)
            w_ggx = mi.reflect(si.wi, m_h)
            w_cos = mi.warp.square_to_cosine_hemisphere(sample2)
            pick_ggx = sample1 < ps
            wo = dr.select(pick_ggx, w_ggx, w_cos)
            value, pdf, _, _ = self._eval_pdf(si, wo, active)
            bs = dr.zeros(mi.BSDFSample3f)
            bs.wo = wo
            bs.pdf = pdf
            bs.eta = 1.0
            bs.sampled_type = dr.select(
                pick_ggx,
                mi.UInt32(+mi.BSDFFlags.GlossyReflection),
                mi.UInt32(+mi.BSDFFlags.DiffuseReflection),
            )
            bs.sampled_component = dr.select(pick_ggx, mi.UInt32(1), mi.UInt32(0))
            ok = active & (pdf > 0) & (ci >= MIN_COS)
            return bs, dr.select(ok, value / dr.maximum(pdf, 1e-20), 0.0)

        def eval_diffuse_reflectance(self, si, active=True):
            return self._params(si, active)[2]

        def to_string(self):
            return "IrgsppBSDF[Lambert + GGX metallic, irgspp/shading/bsdf.py]"

    mi.register_bsdf(IRGSPP_BSDF, lambda props: IrgsppBSDF(props))
    _REGISTERED.add(key)
    return IRGSPP_BSDF


_REGISTERED: set = set()


def _bitmap_tex(mi, arr: np.ndarray):
    a = np.ascontiguousarray(arr if arr.ndim == 3 else arr[..., None], dtype=np.float32)
    return {"type": "bitmap", "bitmap": mi.Bitmap(a), "raw": True, "filter_type": "bilinear"}


def _sensor(mi, cam: Camera, spp: int, seed_offset: int = 0):
    c2w = cam.to_blender_c2w().double().numpy()
    return mi.load_dict(
        {
            "type": "perspective",
            "fov": math.degrees(cam.fov_x),
            "fov_axis": "x",
            "near_clip": NEAR_CLIP,
            "far_clip": 1e4,
            "to_world": mi.ScalarTransform4f((c2w @ SENSOR_FLIP).tolist()),
            "film": {
                "type": "hdrfilm",
                "width": cam.width,
                "height": cam.height,
                "pixel_format": "rgba",
                "rfilter": {"type": "box"},
            },
            "sampler": {"type": "ldsampler", "sample_count": spp},
        }
    )


def _scene_dict(mi, objects: dict, bsdf_mode: str, integrator: dict, env: np.ndarray | None):
    """bsdf_mode: 'principled' (the real materials), 'irgspp' (the same textures with irgspp's BRDF,
    ``register_irgspp_bsdf``), 'albedo' (diffuse with the base colour) or 'rmc' (diffuse with
    (roughness, metallic, 1) -> GT channels + coverage)."""
    d = {"type": "scene", "integrator": integrator}
    if env is not None:
        d["env"] = {
            "type": "envmap",
            "bitmap": mi.Bitmap(np.ascontiguousarray(env, dtype=np.float32)),
            "to_world": mi.ScalarTransform4f(ENV_TO_WORLD),
        }
    for name, ob in objects.items():
        tex = ob["tex"]
        if bsdf_mode in ("principled", "irgspp"):
            bsdf = {
                "type": "principled" if bsdf_mode == "principled" else register_irgspp_bsdf(mi),
                "base_color": _bitmap_tex(mi, tex["albedo"]),
                "roughness": _bitmap_tex(mi, tex["roughness"]),
                "metallic": _bitmap_tex(mi, tex["metallic"]),
            }
        elif bsdf_mode == "albedo":
            bsdf = {"type": "diffuse", "reflectance": _bitmap_tex(mi, tex["albedo"])}
        else:
            rmc = np.stack([tex["roughness"], tex["metallic"], np.ones_like(tex["roughness"])], -1)
            bsdf = {"type": "diffuse", "reflectance": _bitmap_tex(mi, rmc)}
        d[name] = {"type": "ply", "filename": str(ob["ply"]), "bsdf": bsdf, "face_normals": False}
    return d


def render_gt_channels(mi, scene_albedo, scene_rmc, cam: Camera, spp: int, seed: int) -> dict:
    """Albedo, roughness, metallic, world normal, z-depth and coverage of one view."""
    a = np.array(mi.render(scene_albedo, sensor=_sensor(mi, cam, spp), seed=seed))  # albedo(3) depth nrm(3)
    b = np.array(mi.render(scene_rmc, sensor=_sensor(mi, cam, spp), seed=seed))  # (r, m, coverage)
    cov = b[..., 2]
    inv = np.where(cov > MIN_COVERAGE, 1.0 / np.maximum(cov, MIN_COVERAGE), 0.0)
    albedo = a[..., 0:3] * inv[..., None]
    t = a[..., 3] * inv
    n = a[..., 4:7]
    n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-8)
    n = np.where(cov[..., None] > MIN_COVERAGE, n, 0.0)
    cos = cam.ray_to_depth_scale().double().numpy()
    z = np.where(cov > MIN_COVERAGE, t * cos + NEAR_CLIP, 0.0)
    return {
        "albedo": np.clip(albedo, 0, 1),
        "roughness": np.clip(b[..., 0] * inv, 0, 1),
        "metallic": np.clip(b[..., 1] * inv, 0, 1),
        "normal": n,
        "depth": z,
        "coverage": cov,
    }


def exposure_scale(hdr_images: list[np.ndarray]) -> float:
    """Scale so that <= CLIP_FRACTION of object pixels (alpha > 0.99) have a channel > 1 (3 s.f.)."""
    vals = np.concatenate([im[..., :3].max(-1)[im[..., 3] > 0.99] for im in hdr_images])
    p = float(np.quantile(vals, 1.0 - CLIP_FRACTION))
    s = 1.0 / max(p, 1e-6)
    return float(f"{s:.3g}")


def _straight(img: np.ndarray, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """Mitsuba RGBA (premultiplied colour, hidden emitters) -> (straight rgb × scale, alpha)."""
    alpha = _q8(img[..., 3])  # the stored 8-bit alpha, so masks derived here match the PNG's
    rgb = np.maximum(img[..., :3], 0) * scale
    rgb = np.where(alpha[..., None] > MIN_COVERAGE, rgb / np.maximum(alpha[..., None], MIN_COVERAGE), 0.0)
    return rgb.astype(np.float32), alpha.astype(np.float32)


def generate(args) -> None:
    from irgspp.hdrio import read_exr

    cfg = dict(PRESETS[args.preset])
    for k in ("width", "height", "n_train", "n_test", "spp", "aov_spp"):
        if getattr(args, k) is not None:
            cfg[k] = getattr(args, k)
    out = Path(args.out)
    tmp = out.with_name(out.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    mi, variant = _set_variant(args.variant, args.threads)
    t0 = time.time()

    objects = {}
    th, tw = cfg["tex"]
    nlat, nlon = cfg["mesh"]
    placements = {
        "blob": dict(
            make=lambda: make_blob(
                nlat,
                nlon,
                0.75 if len(cfg["objects"]) > 1 else 1.0,
                (-0.55, -0.35, 0.0) if len(cfg["objects"]) > 1 else (0, 0, 0),
            )
        ),
        "torus": dict(make=lambda: make_torus(nlon, nlat // 2, 0.55, 0.2, (0.75, 0.55, 0.05), tilt_deg=35)),
    }
    for k, kind in enumerate(cfg["objects"]):
        v, f, uv, n = placements[kind]["make"]()
        ply = tmp / "meshes" / f"{kind}.ply"
        write_ply(ply, v, f, uv, n)
        tex = make_textures(cfg.get("materials", {}).get(kind, kind), th, tw, seed=args.seed + 17 * k)
        for key, arr in tex.items():
            dio.write_png(tmp / "textures" / f"{kind}_{key}.png", arr)
        objects[kind] = {"ply": ply, "tex": tex, "n_vertices": len(v), "n_faces": len(f)}

    cams = {
        "train": make_cameras(
            cfg["n_train"], cfg["radius"], cfg["width"], cfg["height"], cfg["fov_deg"], args.seed + 1, "train"
        ),
        "test": make_cameras(
            cfg["n_test"], cfg["radius"], cfg["width"], cfg["height"], cfg["fov_deg"], args.seed + 2, "test"
        ),
    }
    path_int = {"type": "path", "max_depth": args.max_depth, "hide_emitters": True}
    aov_int = {"type": "aov", "aovs": "aa:albedo,dd:depth,nn:sh_normal"}
    sc_alb = mi.load_dict(_scene_dict(mi, objects, "albedo", aov_int, None))
    sc_rmc = mi.load_dict(_scene_dict(mi, objects, "rmc", {"type": "aov", "aovs": "aa:albedo"}, None))

    lights = [cfg["train_light"], *cfg["relight"]]
    hdr: dict[str, dict[str, list[np.ndarray]]] = {}
    for light in lights:
        env = read_exr(envmap_path(light))
        sc = mi.load_dict(_scene_dict(mi, objects, args.bsdf, path_int, mitsuba_envmap_rows(env)))
        splits = ("train", "test") if light == cfg["train_light"] else ("test",)
        hdr[light] = {}
        for split in splits:
            hdr[light][split] = []
            for i, cam in enumerate(cams[split]):
                seed = args.seed * 100003 + (0 if split == "train" else 50000) + i
                hdr[light][split].append(
                    np.array(mi.render(sc, sensor=_sensor(mi, cam, cfg["spp"]), seed=seed))
                )
            print(
                f"[{time.time() - t0:7.1f}s] rendered {light}/{split} ({len(cams[split])} views)", flush=True
            )
        del sc
    scales = {light: exposure_scale([im for ims in hdr[light].values() for im in ims]) for light in lights}
    print(f"exposure scales: {scales}", flush=True)

    gt_cams = {}
    for split in ("train", "test"):
        gt_cams[split] = []
        for i, cam in enumerate(cams[split]):
            g = render_gt_channels(mi, sc_alb, sc_rmc, cam, cfg["aov_spp"], seed=7 + i)
            rgb, alpha = _straight(hdr[cfg["train_light"]][split][i], scales[cfg["train_light"]])
            fg = alpha > 0.5
            rec = {
                "camera": cam,
                "rgb": rgb,
                "alpha": alpha,
                "albedo": g["albedo"],
                "normal": g["normal"],
                "roughness": g["roughness"],
                "metallic": g["metallic"],
                "depth": g["depth"],
                "depth_valid": fg,
                "relit": {lt: _straight(hdr[lt]["test"][i], scales[lt]) for lt in cfg["relight"]}
                if split == "test"
                else {},
            }
            write_tensoir_view(tmp, split, i, rec)
            gt_cams[split].append(
                {
                    "name": cam.name,
                    "width": cam.width,
                    "height": cam.height,
                    "fov_x": cam.fov_x,
                    "c2w_blender": cam.to_blender_c2w().double().numpy().tolist(),
                    "K": cam.K.double().numpy().tolist(),
                }
            )
        print(f"[{time.time() - t0:7.1f}s] wrote {split} GT + images", flush=True)

    gt = {
        "generator": "scripts/make_scene.py",
        "command": args.command,
        "mitsuba": {
            "version": mi.__version__,
            "variant": variant,
            "spp": cfg["spp"],
            "aov_spp": cfg["aov_spp"],
            "integrator": path_int,
            "bsdf": args.bsdf,
        },
        "notes": [
            (
                "Images are rendered with Mitsuba's principled BSDF (Disney-style diffuse and specular), not "
                "irgspp's Lambert + GGX metallic BRDF: a realistic, not an exact, target."
            )
            if args.bsdf == "principled"
            else (
                "Images are rendered with irgspp's Lambert + GGX metallic BRDF registered as a Mitsuba BSDF "
                "(make_scene.py register_irgspp_bsdf): exact for irgspp's material model."
            ),
            "depth.png: camera z-depth (distance along the optical axis), uint16 v/65535*15, "
            "15 = background.",
            "albedo/roughness/metallic/normal: pixel-footprint averages over the object divided by coverage.",
            "rgba*.png: sRGB colour with straight alpha; light = scale * env map (scale chosen so <= 1% "
            "of object pixels clip).",
        ],
        "train_light": cfg["train_light"],
        "lights": {
            lt: {
                "file": os.path.relpath(envmap_path(lt), out),
                "scale": scales[lt],
                "to_world_mitsuba": ENV_TO_WORLD,
                "convention": "irgspp lat-long (DESIGN.md)",
            }
            for lt in lights
        },
        "objects": {
            k: {
                "mesh": f"meshes/{k}.ply",
                "n_vertices": o["n_vertices"],
                "n_faces": o["n_faces"],
                "textures": {t: f"textures/{k}_{t}.png" for t in ("albedo", "roughness", "metallic")},
                "texture_encoding": "linear 8-bit PNG, row 0 = v 0 in Mitsuba's uv lookup",
            }
            for k, o in objects.items()
        },
        "cameras": gt_cams,
        "render_seconds": round(time.time() - t0, 1),
    }
    write_json(tmp / "gt.json", gt)
    if "nero" in args.formats:
        from irgspp.data import load_tensoir
        from irgspp.data.export import export_scene

        export_scene(load_tensoir(tmp), tmp / "nero", "nero")
    if out.exists():
        shutil.rmtree(out)
    os.replace(tmp, out)
    print(f"done in {time.time() - t0:.1f}s -> {out}", flush=True)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", choices=sorted(PRESETS), default="tiny")
    ap.add_argument("--out", required=True)
    ap.add_argument("--variant", default="auto", help="auto (llvm_ad_rgb if it loads, else scalar_rgb)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--formats", default="tensoir", help="comma list: tensoir[,nero]")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-depth", type=int, default=6)
    ap.add_argument(
        "--bsdf",
        choices=("principled", IRGSPP_BSDF),
        default="principled",
        help="principled (Mitsuba's Disney-style BSDF) or irgspp (our BRDF as a Mitsuba plugin: exact GT)",
    )
    for k in ("width", "height", "n_train", "n_test", "spp", "aov_spp"):
        ap.add_argument("--" + k.replace("_", "-"), type=int, default=None)
    args = ap.parse_args(argv)
    args.formats = [f.strip() for f in args.formats.split(",") if f.strip()]
    bad = [f for f in args.formats if f not in ("tensoir", "nero")]
    if bad or "tensoir" not in args.formats:
        ap.error(f"--formats must include tensoir and may add nero, got {args.formats}")
    args.command = "python scripts/make_scene.py " + " ".join(argv if argv is not None else sys.argv[1:])
    generate(args)


if __name__ == "__main__":
    torch.set_num_threads(1)  # the machine is shared; Mitsuba's own threads are set by --threads
    main()
