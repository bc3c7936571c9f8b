"""Real spherical harmonics, degree 0-3, in the 3DGS basis and sign convention.

Radiance from SH follows 3DGS: ``c(d) = max(Σ_k b_k(d) · coeffs_k + 0.5, 0)``. The C++/CUDA twin is
``csrc/include/irgspp/sh.h`` (same constants, same order, same offset); tests compare the two.
"""

from __future__ import annotations

import torch
from torch import Tensor

SH_C0 = 0.28209479177387814
SH_C1 = 0.4886025119029199
SH_C2 = (
    1.0925484305920792,
    -1.0925484305920792,
    0.31539156525252005,
    -1.0925484305920792,
    0.5462742152960396,
)
SH_C3 = (
    -0.5900435899266435,
    2.890611442640554,
    -0.4570457994644658,
    0.3731763325901154,
    -0.4570457994644658,
    1.445305721320277,
    -0.5900435899266435,
)
# 3DGS stores colour SH around 0.5 grey so a zero-initialised DC term gives a mid-grey splat.
SH_OFFSET = 0.5


def num_sh_coeffs(degree: int) -> int:
    """(degree + 1)^2 coefficients per channel."""
    if degree not in (0, 1, 2, 3):
        raise ValueError(f"degree: expected 0..3, got {degree}")
    return (degree + 1) ** 2


def sh_basis(dirs: Tensor, degree: int) -> Tensor:
    """SH basis values b_k(d) for unit directions dirs [..., 3] -> [..., (degree+1)^2]."""
    num_sh_coeffs(degree)
    if dirs.shape[-1] != 3:
        raise ValueError(f"dirs: expected [..., 3], got {tuple(dirs.shape)}")
    x, y, z = dirs.unbind(-1)
    out = [torch.full_like(x, SH_C0)]
    if degree >= 1:
        out += [-SH_C1 * y, SH_C1 * z, -SH_C1 * x]
    if degree >= 2:
        xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
        out += [
            SH_C2[0] * xy,
            SH_C2[1] * yz,
            SH_C2[2] * (2.0 * zz - xx - yy),
            SH_C2[3] * xz,
            SH_C2[4] * (xx - yy),
        ]
    if degree >= 3:
        out += [
            SH_C3[0] * y * (3.0 * xx - yy),
            SH_C3[1] * xy * z,
            SH_C3[2] * y * (4.0 * zz - xx - yy),
            SH_C3[3] * z * (2.0 * zz - 3.0 * xx - 3.0 * yy),
            SH_C3[4] * x * (4.0 * zz - xx - yy),
            SH_C3[5] * z * (xx - yy),
            SH_C3[6] * x * (xx - 3.0 * yy),
        ]
    return torch.stack(out, dim=-1)


def eval_sh(coeffs: Tensor, dirs: Tensor, degree: int | None = None) -> Tensor:
    """Σ_k b_k(d) coeffs_k without offset or clamp.

    coeffs: [..., K, 3] with K >= (degree+1)^2 (extra coefficients are ignored, so a model can
    grow its active degree during training); dirs: [..., 3] unit. Returns [..., 3].
    """
    if coeffs.dim() < 2 or coeffs.shape[-1] != 3:
        raise ValueError(f"coeffs: expected [..., K, 3], got {tuple(coeffs.shape)}")
    k = coeffs.shape[-2]
    if degree is None:
        degree = round(k**0.5) - 1
    n = num_sh_coeffs(degree)
    if k < n:
        raise ValueError(f"coeffs: degree {degree} needs {n} coefficients, got {k}")
    basis = sh_basis(dirs, degree)
    return (basis.unsqueeze(-1) * coeffs[..., :n, :]).sum(-2)


def sh_to_radiance(coeffs: Tensor, dirs: Tensor, degree: int | None = None) -> Tensor:
    """3DGS colour: max(eval_sh + 0.5, 0), [..., 3]."""
    return torch.clamp_min(eval_sh(coeffs, dirs, degree) + SH_OFFSET, 0.0)


def rgb_to_sh_dc(rgb: Tensor) -> Tensor:
    """DC coefficient giving colour ``rgb`` [..., 3] in every direction."""
    return (rgb - SH_OFFSET) / SH_C0
