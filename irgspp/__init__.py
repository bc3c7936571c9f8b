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


def __getattr__(name: str):
    if name in _SUBMODULES:
        return importlib.import_module(f".{name}", __name__)
    raise AttributeError(f"module 'irgspp' has no attribute {name!r}")


__all__ = ["native_info", "has_native", "__version__", *_SUBMODULES]
