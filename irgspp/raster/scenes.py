"""Synthetic splat scenes shared by the rasterizer tests and benchmark (deterministic per seed)."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ..camera import Camera
from ..gaussians import _quat_from_z
from ..sh import num_sh_coeffs


def orbit_cameras(
    num: int, width: int, height: int, radius: float = 3.0, fov_x: float = 0.9, device="cpu", seed: int = 0
) -> list[Camera]:
    """``num`` cameras on a sphere of ``radius`` looking at the origin (z up), jittered per seed."""
    g = torch.Generator().manual_seed(seed)
    cams = []
    for i in range(num):
        az = 2 * math.pi * i / max(num, 1) + 0.3 * float(torch.rand(1, generator=g))
        el = 0.5 * (float(torch.rand(1, generator=g)) - 0.5)
        eye = [
            radius * math.cos(el) * math.cos(az),
            radius * math.cos(el) * math.sin(az),
            radius * math.sin(el),
        ]
        cams.append(Camera.look_at(eye, [0.0, 0.0, 0.0], fov_x=fov_x, width=width, height=height).to(device))
    return cams


def random_scene(
    n: int,
    seed: int = 0,
    sh_degree: int = 3,
    num_features: int = 5,
    extent: float = 0.8,
    scale_range: tuple[float, float] = (0.02, 0.2),
    dtype: torch.dtype = torch.float32,
    device="cpu",
) -> dict[str, Tensor]:
    """Random surfels in a cube of half-size ``extent`` around the origin: keyword arguments for
    ``rasterize`` (means, quats, scales, opacities, sh_coeffs, features)."""
    g = torch.Generator().manual_seed(seed)
    k = num_sh_coeffs(sh_degree)
    lo, hi = math.log(scale_range[0]), math.log(scale_range[1])
    d = {
        "means": (torch.rand(n, 3, generator=g) * 2 - 1) * extent,
        "quats": torch.randn(n, 4, generator=g),
        "scales": torch.exp(lo + (hi - lo) * torch.rand(n, 2, generator=g)),
        "opacities": 0.05 + 0.9 * torch.rand(n, generator=g),
        "sh_coeffs": torch.randn(n, k, 3, generator=g) * torch.tensor([1.0] + [0.3] * (k - 1))[:, None],
        "features": torch.rand(n, num_features, generator=g) if num_features else None,
    }
    return {key: (v.to(device=device, dtype=dtype) if v is not None else None) for key, v in d.items()}


def sphere_scene(
    n: int, seed: int = 0, sh_degree: int = 3, radius: float = 1.0, bump: float = 0.08, device="cpu"
) -> dict[str, Tensor]:
    """Surface-distributed surfels: on a bumpy sphere, tangent to it (facing outward), sized so
    that they cover it about twice over. Keyword arguments for ``rasterize`` (no features)."""
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(n, 3, generator=g)
    d = d / d.norm(dim=-1, keepdim=True)
    x, y, z = d.unbind(-1)

    def surf(dd):
        a, b, c = dd.unbind(-1)
        return radius * (1.0 + bump * torch.sin(5 * a) * torch.sin(4 * b) * torch.sin(3 * c + 1.0))

    r = surf(d)
    pts = d * r[:, None]
    # Outward normal of the bumpy surface by finite differences in two tangent directions.
    t1 = torch.linalg.cross(d, torch.tensor([0.0, 0.0, 1.0]).expand_as(d), dim=-1)
    t1 = torch.where(t1.norm(dim=-1, keepdim=True) < 1e-3, torch.tensor([1.0, 0.0, 0.0]).expand_as(d), t1)
    t1 = t1 / t1.norm(dim=-1, keepdim=True)
    t2 = torch.linalg.cross(d, t1, dim=-1)
    h = 1e-3

    def p(dd):
        dd = dd / dd.norm(dim=-1, keepdim=True)
        return dd * surf(dd)[:, None]

    n1 = torch.linalg.cross(p(d + h * t1) - p(d - h * t1), p(d + h * t2) - p(d - h * t2), dim=-1)
    n1 = n1 / n1.norm(dim=-1, keepdim=True)
    n1 = torch.where((n1 * d).sum(-1, keepdim=True) < 0, -n1, n1)
    quats = _quat_from_z(n1)
    # Area per splat 4πr²/n, two-fold coverage: scale σ with π(2σ)² ≈ 2·area.
    sigma = math.sqrt(2 * 4 * math.pi * radius**2 / n / (4 * math.pi))
    scales = sigma * torch.exp(0.2 * torch.randn(n, 2, generator=g))
    k = num_sh_coeffs(sh_degree)
    sh = torch.randn(n, k, 3, generator=g) * torch.tensor([0.5] + [0.1] * (k - 1))[:, None]
    sh[:, 0] += 0.3 * torch.stack([x, y, z], -1)
    out = {
        "means": pts,
        "quats": quats,
        "scales": scales,
        # <= 0.98 keeps o·G below SPLAT_MAX_ALPHA = 0.99 and gsplat's 0.999 cap: both clamp alike.
        "opacities": 0.5 + 0.48 * torch.rand(n, generator=g),
        "sh_coeffs": sh,
    }
    return {key: v.to(device=device, dtype=torch.float32).contiguous() for key, v in out.items()}
