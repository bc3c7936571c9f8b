"""2D Gaussian splat (surfel) geometry shared by the rasterizer and the ray tracer (torch).

A splat has centre ``mean`` [3], rotation ``quat`` [4] (w, x, y, z; normalised here) and two
scales ``scale`` [2]. Its tangent axes are the first two columns of R(q) scaled by the scales;
its normal is the third column. The C++/CUDA twin is ``csrc/include/irgspp/splat.h``.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .constants import SPLAT_MIN_ALPHA
from .numerics import safe_normalize


def normalize_quat(quats: Tensor) -> Tensor:
    """Unit quaternions [..., 4] (w, x, y, z); a zero quaternion maps to the identity."""
    ident = torch.zeros_like(quats)
    ident[..., 0] = 1.0
    return safe_normalize(quats, fallback=ident)


def quat_to_rotmat(quats: Tensor) -> Tensor:
    """Rotation matrices [..., 3, 3] from quaternions [..., 4] (w, x, y, z), normalised first."""
    w, x, y, z = normalize_quat(quats).unbind(-1)
    r = torch.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - w * z),
            2 * (x * z + w * y),
            2 * (x * y + w * z),
            1 - 2 * (x * x + z * z),
            2 * (y * z - w * x),
            2 * (x * z - w * y),
            2 * (y * z + w * x),
            1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    )
    return r.reshape(*quats.shape[:-1], 3, 3)


def splat_axes(quats: Tensor, scales: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Scaled tangents t_u, t_v [..., 3] and unit normal n [..., 3] of each splat."""
    r = quat_to_rotmat(quats)
    return r[..., :, 0] * scales[..., 0:1], r[..., :, 1] * scales[..., 1:2], r[..., :, 2]


def splat_cutoff_radius(opacity: Tensor, min_alpha: float = SPLAT_MIN_ALPHA) -> Tensor:
    """Radius, in splat units, beyond which o·exp(-r²/2) < min_alpha: sqrt(2 ln(o/min_alpha)).

    Zero for splats whose opacity is already below ``min_alpha`` (they never contribute).
    """
    ratio = torch.clamp(opacity / min_alpha, min=1.0)
    return torch.sqrt(2.0 * torch.log(ratio))


# Upper bound of splat_cutoff_radius for opacity <= 1: sqrt(2 ln 255) ≈ 3.33.
MAX_CUTOFF_RADIUS = math.sqrt(2.0 * math.log(1.0 / SPLAT_MIN_ALPHA))
