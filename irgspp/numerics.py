"""Safe elementwise helpers used across irgspp (torch).

The C++/CUDA twins live in ``csrc/include/irgspp/numerics.h``. Every function is finite for
finite input and has a finite gradient everywhere, including at the clamp points.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .constants import NORMALIZE_EPS2


def safe_sqrt(x: Tensor) -> Tensor:
    """sqrt(max(x, 0)) whose gradient at x <= 0 is 0 instead of inf/NaN.

    Rounding makes quantities that are mathematically >= 0 (1 - cos^2, discriminants) slightly
    negative; a plain sqrt then returns NaN.
    """
    pos = x > 0
    return torch.where(pos, torch.sqrt(torch.where(pos, x, torch.ones_like(x))), torch.zeros_like(x))


def safe_acos(x: Tensor) -> Tensor:
    """acos(clamp(x, -1, 1)); dot products of unit vectors can round to 1 + 1e-7.

    The gradient at |x| = 1 is infinite mathematically; the clamp makes it 0 there.
    """
    return torch.acos(torch.clamp(x, -1.0, 1.0))


def safe_asin(x: Tensor) -> Tensor:
    """asin(clamp(x, -1, 1))."""
    return torch.asin(torch.clamp(x, -1.0, 1.0))


def safe_div(a: Tensor, b: Tensor, eps: float = 1e-12) -> Tensor:
    """a / b with |b| clamped below by ``eps`` (sign kept); 0 where both are 0."""
    sign = torch.where(b < 0, -torch.ones_like(b), torch.ones_like(b))
    return a / (sign * torch.clamp(b.abs(), min=eps))


def safe_normalize(v: Tensor, fallback: Tensor | None = None, dim: int = -1) -> Tensor:
    """v / |v| along ``dim``; vectors with |v|^2 < NORMALIZE_EPS2 return ``fallback``.

    fallback: broadcastable to v, default the unit +z axis (a valid normal/direction).
    The gradient is 0 for degenerate inputs rather than inf.
    """
    n2 = (v * v).sum(dim=dim, keepdim=True)
    ok = n2 > NORMALIZE_EPS2
    inv = torch.rsqrt(torch.where(ok, n2, torch.ones_like(n2)))
    if fallback is None:
        fallback = torch.zeros_like(v)
        idx = [slice(None)] * v.dim()
        idx[dim] = slice(v.shape[dim] - 1, v.shape[dim])
        fallback[tuple(idx)] = 1.0
    return torch.where(ok, v * inv, fallback.to(v).expand_as(v))


def clamp01(x: Tensor) -> Tensor:
    """clamp to [0, 1] (materials, alphas)."""
    return torch.clamp(x, 0.0, 1.0)


def dot(a: Tensor, b: Tensor, dim: int = -1, keepdim: bool = False) -> Tensor:
    """Sum of a*b along ``dim``."""
    return (a * b).sum(dim=dim, keepdim=keepdim)


def luminance(rgb: Tensor) -> Tensor:
    """Rec. 709 luminance of linear RGB [..., 3] -> [...]."""
    w = torch.tensor([0.2126, 0.7152, 0.0722], dtype=rgb.dtype, device=rgb.device)
    return (rgb * w).sum(-1)


def srgb_to_linear(x: Tensor) -> Tensor:
    """IEC 61966-2-1 sRGB decoding, for values in [0, 1]."""
    x = clamp01(x)
    return torch.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)


_SRGB_CUT = 0.0031308


def _srgb_encode(x: Tensor) -> Tensor:
    x = clamp01(x)
    # Clamp before the power so its gradient at 0 stays finite.
    return torch.where(x <= _SRGB_CUT, 12.92 * x, 1.055 * torch.clamp(x, min=_SRGB_CUT) ** (1 / 2.4) - 0.055)


class _LinearToSrgb(torch.autograd.Function):
    """The encoding with a closed-form backward (3 ops instead of the ~10 autograd records of the
    clamp / where / pow chain): dy/dx = 12.92 below the cut, (y + 0.055) / (2.4 x) above it (the
    power's derivative from the saved output), 0 outside [0, 1] as torch.clamp's (whose gradient
    passes at the bounds themselves)."""

    @staticmethod
    def forward(ctx, x):
        y = _srgb_encode(x)
        ctx.save_for_backward(x, y)
        return y

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g):
        x, y = ctx.saved_tensors
        slope = torch.where(x <= _SRGB_CUT, 12.92, (y + 0.055) / (2.4 * torch.clamp(x, min=_SRGB_CUT)))
        return torch.where((x >= 0) & (x <= 1), g * slope, 0.0)


def linear_to_srgb(x: Tensor) -> Tensor:
    """IEC 61966-2-1 sRGB encoding; input clamped to [0, 1] first (HDR values clip).
    Differentiable with a closed-form backward (the clamp's zero gradient outside [0, 1])."""
    if torch.is_grad_enabled() and x.requires_grad:
        return _LinearToSrgb.apply(x)
    return _srgb_encode(x)
