"""Access to the compiled extension ``irgspp._C``.

Importing irgspp never compiles anything and never fails because the extension or CUDA is
missing; asking for a native op that is not built raises a RuntimeError that says how to build it.
"""

from __future__ import annotations

import importlib
from typing import Any

import torch

_C: Any = None
_IMPORT_ERROR: str | None = None


def _load() -> Any:
    global _C, _IMPORT_ERROR
    if _C is None and _IMPORT_ERROR is None:
        try:
            _C = importlib.import_module("irgspp._C")
        except ImportError as exc:  # not built, or built against another torch
            _IMPORT_ERROR = f"{type(exc).__name__}: {exc}"
    return _C


def native_info() -> dict:
    """What the native build contains.

    Returns a dict: ``built`` (bool), ``cuda`` (CUDA kernels compiled in), ``cuda_archs``,
    ``cuda_available`` (a GPU is visible now), ``ops`` (registered torch.ops.irgspp names),
    ``error`` (why the extension could not be loaded, or None), ``constants`` (compiled values),
    ``raster_tile`` (the rasterizer's tile edge this build was compiled with).
    """
    mod = _load()
    info: dict = {
        "built": mod is not None,
        "error": _IMPORT_ERROR,
        "cuda_available": torch.cuda.is_available(),
    }
    if mod is None:
        info.update(cuda=False, cuda_archs="", ops=[], constants={}, raster_tile=None)
        return info
    info.update(mod.build_info())
    info["ops"] = sorted(
        n.split("::", 1)[1] for n in torch._C._dispatch_get_all_op_names() if n.startswith("irgspp::")
    )
    return info


def has_native(op: str, device: torch.device | str | None = None) -> bool:
    """True when ``torch.ops.irgspp.<op>`` exists (and, for a CUDA device, CUDA kernels were built)."""
    mod = _load()
    if mod is None or not hasattr(torch.ops.irgspp, op):
        return False
    if device is not None and torch.device(device).type == "cuda":
        return bool(mod.build_info()["cuda"])
    return True


def native_op(op: str, device: torch.device | str):
    """The registered op ``torch.ops.irgspp.<op>`` for inputs on ``device``.

    Raises RuntimeError naming what is missing (no silent fallback): the extension is not built,
    or it was built without CUDA and the inputs are on a CUDA device.
    """
    mod = _load()
    if mod is None:
        raise RuntimeError(
            f"irgspp native op '{op}' needs the compiled extension irgspp._C, which could not be "
            f"loaded ({_IMPORT_ERROR}). Build it with `pip install -e . --no-build-isolation` or "
            "`python setup.py build_ext --inplace`."
        )
    if torch.device(device).type == "cuda" and not mod.build_info()["cuda"]:
        raise RuntimeError(
            f"irgspp native op '{op}' was asked for CUDA tensors, but this build has no CUDA kernels. "
            "Rebuild with a CUDA torch and nvcc present (IRGSPP_CUDA=1 to require it)."
        )
    if not hasattr(torch.ops.irgspp, op):
        raise RuntimeError(f"irgspp native op '{op}' is not in this build; rebuild the extension.")
    return getattr(torch.ops.irgspp, op)


def smoke_normalize(v: torch.Tensor) -> torch.Tensor:
    """Native safe_normalize of v [R,3] float32 (CPU or CUDA kernel); a build smoke test."""
    if not isinstance(v, torch.Tensor) or v.dim() != 2 or v.shape[-1] != 3:
        raise ValueError(f"v: expected a [R,3] tensor, got {getattr(v, 'shape', type(v))}")
    if v.dtype != torch.float32:
        raise TypeError(f"v: expected float32, got {v.dtype}")
    return native_op("smoke_normalize", v.device)(v)
