"""Renderers built on the G-buffer: the relighting renderer (``relight``, ``relight_gbuffer``)."""

from .relight import (
    GBuffer,
    RelightEnv,
    RelightMesh,
    RelightResult,
    finish,
    gbuffer_from_gaussians,
    gbuffer_from_mesh,
    relight,
    relight_gbuffer,
    shade_gbuffer,
)

__all__ = [
    "GBuffer",
    "RelightEnv",
    "RelightMesh",
    "RelightResult",
    "finish",
    "gbuffer_from_gaussians",
    "gbuffer_from_mesh",
    "relight",
    "relight_gbuffer",
    "shade_gbuffer",
]
