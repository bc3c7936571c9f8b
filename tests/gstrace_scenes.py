"""Input factories for the 2DGRT tests and benchmark (random splat scenes and rays)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from irgspp.splat import quat_to_rotmat


@dataclass
class Scene:
    means: Tensor
    quats: Tensor
    scales: Tensor
    opacity: Tensor
    sh: Tensor | None
    features: Tensor | None

    def to(self, device, dtype=None) -> Scene:
        def mv(t):
            return None if t is None else t.to(device=device, dtype=dtype or t.dtype)

        return Scene(
            *(mv(t) for t in (self.means, self.quats, self.scales, self.opacity, self.sh, self.features))
        )

    def tensors(self) -> list[Tensor | None]:
        return [self.means, self.quats, self.scales, self.opacity, self.sh, self.features]


def random_scene(n: int, seed: int, sh_degree: int = 1, nfeat: int = 2, extent: float = 1.0) -> Scene:
    g = torch.Generator().manual_seed(seed)
    means = (torch.rand(n, 3, generator=g) * 2 - 1) * extent
    quats = torch.randn(n, 4, generator=g)
    scales = torch.exp(torch.rand(n, 2, generator=g) * 2.0 - 3.0) * extent  # 0.05 .. 0.37
    opacity = torch.rand(n, generator=g) * 0.9 + 0.05
    sh = torch.randn(n, (sh_degree + 1) ** 2, 3, generator=g) * 0.4 if sh_degree >= 0 else None
    feats = torch.rand(n, nfeat, generator=g) if nfeat > 0 else None
    return Scene(means, quats, scales, opacity, sh, feats)


def random_rays(r: int, seed: int, radius: float = 3.0, spread: float = 0.6) -> tuple[Tensor, Tensor]:
    """Rays from a sphere of ``radius`` towards the origin (with jitter), unit directions."""
    g = torch.Generator().manual_seed(seed)
    o = torch.nn.functional.normalize(torch.randn(r, 3, generator=g), dim=-1) * radius
    target = torch.randn(r, 3, generator=g) * spread
    d = torch.nn.functional.normalize(target - o, dim=-1)
    return o, d


def surface_rays(scene: Scene, r: int, seed: int) -> tuple[Tensor, Tensor]:
    """Rays leaving random splats' surfaces (a point of the disc) over the normal's hemisphere."""
    g = torch.Generator().manual_seed(seed)
    idx = torch.randint(0, scene.means.shape[0], (r,), generator=g)
    rot = quat_to_rotmat(scene.quats[idx])
    uv = torch.randn(r, 2, generator=g) * 0.5
    o = (
        scene.means[idx]
        + rot[:, :, 0] * (uv[:, :1] * scene.scales[idx, :1])
        + rot[:, :, 1] * (uv[:, 1:] * scene.scales[idx, 1:])
    )
    d = torch.nn.functional.normalize(torch.randn(r, 3, generator=g), dim=-1)
    n = rot[:, :, 2]
    d = torch.where(((d * n).sum(-1, keepdim=True) < 0), -d, d)
    return o, d


def stacked_scene(m: int = 64, opacity: float = 0.1, ties: bool = True) -> Scene:
    """m splats facing +z stacked along z (a ray along z crosses all of them); with ``ties`` the
    second half duplicates the first half's planes so equal t must be ordered by index."""
    z = torch.arange(m, dtype=torch.float32) * 0.01
    if ties:
        z[m // 2 :] = z[: m - m // 2]
    means = torch.stack([torch.zeros(m), torch.zeros(m), z], -1)
    quats = torch.tensor([[1.0, 0.0, 0.0, 0.0]]).repeat(m, 1)
    scales = torch.full((m, 2), 0.5)
    g = torch.Generator().manual_seed(0)
    op = torch.full((m,), opacity) + 0.02 * torch.rand(m, generator=g)
    sh = torch.randn(m, 4, 3, generator=g) * 0.4
    feats = torch.rand(m, 3, generator=g)
    return Scene(means, quats, scales, op, sh, feats)


def bumpy_sphere_scene(n: int, seed: int, sh_degree: int = 1, nfeat: int = 0) -> Scene:
    """Splats tangent to a bumpy unit sphere, sized to cover it about twice (benchmark scenes)."""
    g = torch.Generator().manual_seed(seed)
    p = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=-1)
    th, ph = torch.acos(p[:, 2].clamp(-1, 1)), torch.atan2(p[:, 1], p[:, 0])
    rad = 1.0 + 0.08 * torch.sin(5 * th) * torch.cos(4 * ph)
    means = p * rad[:, None]
    # normal ~ radial; quaternion rotating +z onto it (up to a random twist about it)
    n_ = p
    z = torch.tensor([0.0, 0.0, 1.0]).expand_as(n_)
    axis = torch.cross(z, n_, dim=-1)
    w = 1.0 + n_[:, 2]
    q = torch.cat([w[:, None], axis], -1)
    flip = w < 1e-6
    q[flip] = torch.tensor([0.0, 1.0, 0.0, 0.0])
    q = torch.nn.functional.normalize(q, dim=-1)
    twist = torch.rand(n, generator=g) * math.pi
    qt = torch.stack([torch.cos(twist), torch.zeros(n), torch.zeros(n), torch.sin(twist)], -1)
    q = _qmul(q, qt)
    s = math.sqrt(4 * math.pi / n) * 0.7
    scales = s * torch.exp(torch.randn(n, 2, generator=g) * 0.2)
    opacity = torch.rand(n, generator=g) * 0.5 + 0.5
    sh = torch.randn(n, (sh_degree + 1) ** 2, 3, generator=g) * 0.3
    feats = torch.rand(n, nfeat, generator=g) if nfeat > 0 else None
    return Scene(means, q, scales, opacity, sh, feats)


def _qmul(a: Tensor, b: Tensor) -> Tensor:
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        -1,
    )
