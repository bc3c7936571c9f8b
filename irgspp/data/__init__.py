"""Datasets: one ``Scene`` type for NeRF-synthetic / Blender, TensoIR-synthetic, NeRO
GlossySynthetic and COLMAP captures (see docs/data.md).

    scene = load_scene("assets/scenes/tiny", resolution=2, device="cpu")
    cams = scene.cameras["train"]            # list[irgspp.camera.Camera]
    rgb = scene.rgb("train", 0)             # [H, W, 3] linear, straight alpha
    alpha = scene.alpha("train", 0)         # [H, W]
    if scene.has("albedo"): scene.albedo("test", 0)
    rgb_city, a = scene.relit("test", 0, "city")
    env = scene.lights["city"].load(device)  # EnvMap (radiance x scale)
"""

from __future__ import annotations

from pathlib import Path

import torch

from .blender import is_blender, load_blender
from .colmap import is_colmap, load_colmap
from .nero import is_nero, load_nero
from .scene import CHANNELS, MASK_THRESHOLD, EnvLight, Frame, Scene, Source
from .tensoir import is_tensoir, load_tensoir

__all__ = [
    "load_scene",
    "detect_format",
    "Scene",
    "Frame",
    "Source",
    "EnvLight",
    "CHANNELS",
    "MASK_THRESHOLD",
    "FORMATS",
    "load_blender",
    "load_tensoir",
    "load_nero",
    "load_colmap",
]

FORMATS = {
    "tensoir": (is_tensoir, load_tensoir),
    "blender": (is_blender, load_blender),
    "nero": (is_nero, load_nero),
    "colmap": (is_colmap, load_colmap),
}


def detect_format(path) -> str:
    """Name of the dataset layout of folder ``path`` (tensoir, blender, nero, colmap)."""
    p = Path(path)
    if not p.is_dir():
        raise FileNotFoundError(f"scene folder not found: {p}")
    for name, (probe, _) in FORMATS.items():
        if probe(p):
            return name
    raise ValueError(
        f"{p}: cannot tell the dataset format; expected one of: train_XXX/metadata.json (tensoir), "
        "transforms_train.json (blender), <k>-camera.pkl (nero), sparse/0/cameras.{txt,bin} (colmap)"
    )


def load_scene(
    path,
    format: str = "auto",
    resolution: int = 1,
    device: torch.device | str = "cpu",
    cache: bool = True,
    **kwargs,
) -> Scene:
    """Load a dataset scene.

    path: scene folder. format: "auto" | "tensoir" | "blender" | "nero" | "colmap".
    resolution: integer downscale factor (1 = full size, 2 = half, 4 = quarter); images are
        area-averaged and cameras scaled to match.
    device: where image tensors and cameras live. cache: keep decoded images on ``device``.
    kwargs: format options, e.g. ``envmap_dir`` (folder of <light>.exr/.hdr for TensoIR /
        NeRO relighting), ``test_every`` (NeRO / COLMAP split), ``images`` (COLMAP image folder).
    """
    if not isinstance(format, str):
        raise TypeError(f"format must be a str, got {type(format).__name__}")
    fmt = detect_format(path) if format == "auto" else format
    if fmt not in FORMATS:
        raise ValueError(f"format must be 'auto' or one of {sorted(FORMATS)}, got {format!r}")
    return FORMATS[fmt][1](path, resolution=resolution, device=device, cache=cache, **kwargs)
