"""Scenes for the relighting tests and benchmark: a (bumpy) sphere over a ground quad, per-vertex
materials, a camera and a sky + sun environment map."""

from __future__ import annotations

import math

import torch

from irgspp.camera import Camera
from irgspp.envmap import EnvMap


def icosphere(subdiv: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Unit icosphere: vertices [V,3] float64, faces [F,3] int64 (F = 20·4^subdiv), outward winding."""
    t = (1.0 + 5.0**0.5) / 2.0
    v = torch.tensor(
        [[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
         [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]],
        dtype=torch.float64,
    )  # fmt: skip
    f = torch.tensor(
        [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4], [11, 10, 2],
         [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5],
         [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]],
        dtype=torch.int64,
    )  # fmt: skip
    v = v / v.norm(dim=-1, keepdim=True)
    for _ in range(subdiv):
        e = torch.cat([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        key = torch.minimum(e[:, 0], e[:, 1]) * (v.shape[0] + 1) + torch.maximum(e[:, 0], e[:, 1])
        uniq, inv = torch.unique(key, return_inverse=True)
        a = uniq // (v.shape[0] + 1)
        b = uniq % (v.shape[0] + 1)
        mid = v[a] + v[b]
        mid = mid / mid.norm(dim=-1, keepdim=True)
        m = inv.reshape(3, -1) + v.shape[0]
        v = torch.cat([v, mid])
        m01, m12, m20 = m[0], m[1], m[2]
        f = torch.cat(
            [
                torch.stack([f[:, 0], m01, m20], 1),
                torch.stack([f[:, 1], m12, m01], 1),
                torch.stack([f[:, 2], m20, m12], 1),
                torch.stack([m01, m12, m20], 1),
            ]
        )
    return v, f


def ground_quad(size: float, z: float, n: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    """A square grid of n×n cells at height z (normal +Z): vertices [(n+1)², 3], faces [2n², 3]."""
    s = torch.linspace(-size, size, n + 1, dtype=torch.float64)
    yy, xx = torch.meshgrid(s, s, indexing="ij")
    v = torch.stack([xx, yy, torch.full_like(xx, z)], -1).reshape(-1, 3)
    i = torch.arange(n)
    jj, ii = torch.meshgrid(i, i, indexing="ij")
    a = (jj * (n + 1) + ii).reshape(-1)
    b, c, d = a + 1, a + n + 1, a + n + 2
    f = torch.cat([torch.stack([a, b, d], 1), torch.stack([a, d, c], 1)])
    return v, f


def sphere_on_plane(subdiv: int = 3, plane_cells: int = 4, bumps: float = 0.0):
    """Sphere of radius 1 at the origin (optionally bumpy) over a ground quad at z = -1:
    (vertices [V,3] float32, faces [F,3] int64, is_sphere [V] bool)."""
    vs, fs = icosphere(subdiv)
    if bumps > 0:
        r = 1.0 + bumps * torch.sin(7 * vs[:, 0]) * torch.sin(6 * vs[:, 1]) * torch.sin(5 * vs[:, 2] + 1.0)
        vs = vs * r[:, None]
    vp, fp = ground_quad(4.0, -1.0 - (bumps if bumps > 0 else 0.0), plane_cells)
    v = torch.cat([vs, vp]).float()
    f = torch.cat([fs, fp + vs.shape[0]])
    is_sphere = torch.cat(
        [torch.ones(vs.shape[0], dtype=torch.bool), torch.zeros(vp.shape[0], dtype=torch.bool)]
    )
    return v, f, is_sphere


def sky_sun_env(h: int = 32, sun: float = 0.0, sun_dir=(0.5, 0.3, 0.8)) -> EnvMap:
    """Smooth sky (blue-ish zenith, warm horizon, dark ground) plus an optional one-texel sun of
    `sun` × the sky's mean radiance."""
    w = 2 * h
    e = EnvMap(torch.zeros(h, w, 3))
    d = e.texel_directions()
    z = d[..., 2:3]
    sky = torch.where(
        z > 0,
        torch.tensor([0.4, 0.6, 1.0]) * (0.5 + 0.5 * z) + torch.tensor([0.8, 0.5, 0.3]) * (1 - z) ** 4,
        torch.tensor([0.15, 0.12, 0.1]) * (1 + z),
    )
    sky = sky * (1.0 + 0.3 * torch.sin(3 * torch.atan2(d[..., 1:2], d[..., 0:1])))
    if sun > 0:
        sd = torch.tensor(sun_dir, dtype=torch.float32)
        sd = sd / sd.norm()
        k = int(torch.argmax((d * sd).sum(-1)))
        i, j = divmod(k, w)
        sky[i, j] = sky.mean(dim=(0, 1)) * sun
    return EnvMap(sky.float().contiguous())


def look_camera(
    width: int, height: int, eye=(3.2, -3.6, 2.0), target=(0.0, 0.0, -0.3), fov_deg: float = 40.0
):
    return Camera.look_at(eye=eye, target=target, up=(0.0, 0.0, 1.0), fov_x=math.radians(fov_deg),
                          width=width, height=height)  # fmt: skip


def vertex_materials(v: torch.Tensor, is_sphere: torch.Tensor, seed: int = 0):
    """Smooth random albedo [V,3], roughness [V], metallic [V] (sphere glossy, plane diffuse-ish)."""
    g = torch.Generator().manual_seed(seed)
    ph = torch.rand(3, 3, generator=g) * 6.0
    vv = v.double()
    albedo = 0.35 + 0.3 * torch.sin(vv @ ph.double()).float()
    rough = torch.where(
        is_sphere, 0.25 + 0.2 * torch.sin(2.0 * vv[:, 0]).float(), torch.full((v.shape[0],), 0.7)
    )
    metal = torch.where(is_sphere, (0.5 + 0.5 * torch.sin(3.0 * vv[:, 2]).float()), torch.zeros(v.shape[0]))
    return albedo.clamp(0.02, 0.98), rough.clamp(0.02, 1.0), metal.clamp(0.0, 1.0)
