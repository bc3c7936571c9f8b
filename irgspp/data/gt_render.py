"""A scene's GT mesh rendered by irgspp's own renderer, in scripts/make_scene.py's image conventions.

Shared by scripts/oracle_relight.py (the relighting ceiling with GT inputs) and
scripts/make_scene_fast.py (scenes of any size without Mitsuba). From a G-buffer rendered at s×s
sub-pixel centres (``GTMesh.gbuffer(camera, supersample=s)``):

- ``render_premultiplied``: ``shade_gbuffer`` (MIS, GT-mesh secondary rays shaded by split-sum, no
  denoising) per sub-pixel, premultiplied by the sub-pixel's coverage and box-averaged per pixel
  (Mitsuba's box pixel filter), with the pixel coverage;
- ``straight_alpha``: what make_scene.py stores in rgba.png: alpha quantised to 8 bit, colour
  divided by that alpha (0 where the pixel is not covered);
- ``footprint_maps``: GT albedo / roughness / metallic / normal / z-depth as pixel-footprint
  averages over the object divided by coverage (make_scene.py's ``aov`` renders).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from ..numerics import safe_normalize
from .gt_mesh import box_downsample

__all__ = ["MIN_COVERAGE", "render_premultiplied", "straight_alpha", "footprint_maps"]

# Coverage below which a pixel's straight colour and GT maps are undefined and stored as 0 (below
# half an 8-bit alpha step, so every pixel with a non-zero stored alpha has them).
MIN_COVERAGE = 1e-3
# rgba.png stores alpha in 8 bit; the straight colour is divided by the stored value so that
# colour × alpha read back from the PNG is the premultiplied render.
_ALPHA_LEVELS = 255.0


@torch.no_grad()
def render_premultiplied(
    gbuffer, supersample: int, mesh, env, spp: int | Sequence[int], seed: int = 0, backend: str = "auto"
) -> dict[str, Tensor]:
    """Shade a supersampled G-buffer and average it per pixel.

    gbuffer: GBuffer [H·s, W·s] (s = supersample); mesh: RelightMesh of secondary rays; env:
    RelightEnv (or EnvMap); spp: MIS samples per sub-pixel (``shade_gbuffer``'s spp). Returns
    ``prem`` [H,W,3] premultiplied radiance (direct + indirect), ``prem_direct`` [H,W,3] its
    direct part and ``cov`` [H,W] the coverage, float32 on the G-buffer's device.
    """
    from ..render import shade_gbuffer

    out = shade_gbuffer(gbuffer, mesh, env, spp, seed=seed, backend=backend)
    hit = gbuffer.alpha[..., None]
    return {
        "prem": box_downsample((out["direct"] + out["indirect"]) * hit, supersample),
        "prem_direct": box_downsample(out["direct"] * hit, supersample),
        "cov": box_downsample(gbuffer.alpha, supersample),
    }


def straight_alpha(prem: Tensor, cov: Tensor) -> tuple[Tensor, Tensor]:
    """(straight colour [H,W,3], alpha [H,W]) as make_scene.py writes rgba.png: alpha = coverage
    quantised to 8 bit, colour = prem / alpha where alpha > MIN_COVERAGE, else 0.

    prem: [H,W,3] premultiplied linear radiance; cov: [H,W] coverage in [0, 1] (float).
    """
    if prem.dim() != 3 or prem.shape[-1] != 3 or cov.shape != prem.shape[:2]:
        raise ValueError(f"prem must be [H,W,3] and cov [H,W], got {list(prem.shape)} and {list(cov.shape)}")
    a = torch.round(cov.clamp(0, 1) * _ALPHA_LEVELS) / _ALPHA_LEVELS
    ok = (a > MIN_COVERAGE)[..., None]
    straight = torch.where(
        ok, prem.clamp_min(0) / a.clamp_min(MIN_COVERAGE)[..., None], torch.zeros_like(prem)
    )
    return straight, a


@torch.no_grad()
def footprint_maps(gbuffer, supersample: int) -> dict[str, Tensor]:
    """GT maps of a supersampled G-buffer [H·s, W·s]: each the coverage-weighted mean over the
    pixel's sub-pixels, 0 where coverage <= MIN_COVERAGE.

    Returns albedo [H,W,3], roughness [H,W], metallic [H,W] (clipped to [0, 1]), normal [H,W,3]
    (the mean normal renormalised), depth [H,W] (mean camera z of the hits) and coverage [H,W],
    float32 on the G-buffer's device.
    """
    s = supersample
    w = gbuffer.alpha
    cov = box_downsample(w, s)
    ok = cov > MIN_COVERAGE
    inv = torch.where(ok, 1.0 / cov.clamp_min(MIN_COVERAGE), torch.zeros_like(cov))
    mean1 = lambda x: box_downsample(x * w, s) * inv  # noqa: E731
    mean3 = lambda x: box_downsample(x * w[..., None], s) * inv[..., None]  # noqa: E731
    n = safe_normalize(box_downsample(gbuffer.normal * w[..., None], s))
    return {
        "albedo": mean3(gbuffer.albedo).clamp(0, 1),
        "roughness": mean1(gbuffer.roughness).clamp(0, 1),
        "metallic": mean1(gbuffer.metallic).clamp(0, 1),
        "normal": torch.where(ok[..., None], n, torch.zeros_like(n)),
        "depth": mean1(gbuffer.depth),
        "coverage": cov,
    }
