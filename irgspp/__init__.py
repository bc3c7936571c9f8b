"""irgspp: inverse rendering with 2D Gaussian splatting (IRGS++).

Geometry, materials (albedo, roughness, metallic) and an HDR environment light from multi-view
photos, and relighting under new HDR maps. Submodules are imported lazily so ``import irgspp``
is cheap and never compiles or needs CUDA.
"""

from __future__ import annotations

import importlib

from ._native import has_native, native_info

__version__ = "0.1.0"

_SUBMODULES = (
    "camera",
    "constants",
    "data",
    "denoise",
    "envmap",
    "hdrio",
    "mesh",
    "metrics",
    "numerics",
    "raster",
    "render",
    "shading",
    "tracing",
    "train",
)


# The main entry points at top level, imported on first use: name -> (submodule, attribute).
# ``irgspp.denoise`` is the submodule and is also callable as ``irgspp.denoise(color, ...)``.
_ENTRY_POINTS = {
    "rasterize": ("raster", "rasterize"),
    "GaussianTracer": ("tracing.gaussian", "GaussianTracer"),
    "MeshTracer": ("tracing", "MeshTracer"),
    "relight": ("render", "relight"),
    "EnvMap": ("envmap", "EnvMap"),
    "Camera": ("camera", "Camera"),
    "Gaussians2D": ("gaussians", "Gaussians2D"),
}


def __getattr__(name: str):
    if name in _SUBMODULES:
        return importlib.import_module(f".{name}", __name__)
    if name in _ENTRY_POINTS:
        module, attr = _ENTRY_POINTS[name]
        return getattr(importlib.import_module(f".{module}", __name__), attr)
    raise AttributeError(f"module 'irgspp' has no attribute {name!r}")


__all__ = ["native_info", "has_native", "__version__", *_SUBMODULES, *_ENTRY_POINTS]
