"""Input factories shared by the mesh / TSDF tests and benchmarks/bench_mesh.py."""

from __future__ import annotations

import math

import torch

from irgspp.camera import Camera


def random_soup(n: int, seed: int, size: float = 0.08) -> tuple[torch.Tensor, torch.Tensor]:
    """n random triangles (edge ~size) in the unit cube: vertices [3n,3] float32, faces [n,3] int64."""
    g = torch.Generator().manual_seed(seed)
    c = torch.rand(n, 1, 3, generator=g)
    v = (c + size * torch.randn(n, 3, 3, generator=g)).reshape(-1, 3)
    return v.float(), torch.arange(3 * n).reshape(n, 3)


def random_rays(r: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """r rays from a shell around the unit cube towards random points inside it: (o, unit d)."""
    g = torch.Generator().manual_seed(seed)
    o = torch.randn(r, 3, generator=g)
    o = 0.5 + 1.5 * o / o.norm(dim=-1, keepdim=True)
    tgt = torch.rand(r, 3, generator=g) * 1.6 - 0.3  # some rays pass beside the cube
    d = tgt - o
    return o.float(), (d / d.norm(dim=-1, keepdim=True)).float()


def torus_grid(nu: int, nv: int, R: float = 0.6, r: float = 0.25, bumps: float = 0.1):
    """Closed bumpy torus with 2·nu·nv triangles: vertices [nu·nv,3] float32, faces int64."""
    u = torch.arange(nu, dtype=torch.float64) * (2 * math.pi / nu)
    v = torch.arange(nv, dtype=torch.float64) * (2 * math.pi / nv)
    U, V = torch.meshgrid(u, v, indexing="ij")
    rr = r * (1 + bumps * torch.sin(5 * U) * torch.sin(7 * V))
    x = (R + rr * torch.cos(V)) * torch.cos(U)
    y = (R + rr * torch.cos(V)) * torch.sin(U)
    z = rr * torch.sin(V)
    verts = torch.stack([x, y, z], -1).reshape(-1, 3).float()
    i = torch.arange(nu).view(-1, 1).expand(nu, nv)
    j = torch.arange(nv).view(1, -1).expand(nu, nv)
    a = i * nv + j
    b = ((i + 1) % nu) * nv + j
    c = ((i + 1) % nu) * nv + (j + 1) % nv
    d = i * nv + (j + 1) % nv
    faces = torch.cat([torch.stack([a, b, c], -1), torch.stack([a, c, d], -1)]).reshape(-1, 3)
    return verts, faces


def orbit_cameras(n: int, radius: float, width: int, height: int, fov: float = 0.7) -> list[Camera]:
    """n cameras on a Fibonacci sphere of the given radius, looking at the origin."""
    cams = []
    golden = math.pi * (3 - math.sqrt(5))
    for k in range(n):
        z = 1 - 2 * (k + 0.5) / n
        rho = math.sqrt(max(0.0, 1 - z * z))
        eye = [radius * rho * math.cos(golden * k), radius * rho * math.sin(golden * k), radius * z]
        up = (0.0, 0.0, 1.0) if abs(z) < 0.99 else (1.0, 0.0, 0.0)
        cams.append(Camera.look_at(eye, [0.0, 0.0, 0.0], up=up, fov_x=fov, width=width, height=height))
    return cams


def sphere_depth(cam: Camera, radius: float) -> torch.Tensor:
    """Exact z-depth [H,W] of a sphere at the origin (0 = background)."""
    o, d, scale = cam.generate_rays(return_depth_scale=True)
    o, d = o.double(), d.double()
    b = (o * d).sum(-1)
    c = (o * o).sum(-1) - radius**2
    disc = b * b - c
    t = -b - torch.sqrt(disc.clamp(min=0))
    hit = (disc > 0) & (t > 0)
    return torch.where(hit, t * scale.double(), torch.zeros_like(t)).float()


def torus_sdf(p: torch.Tensor, R: float, r: float) -> torch.Tensor:
    q = torch.stack([torch.sqrt(p[..., 0] ** 2 + p[..., 1] ** 2) - R, p[..., 2]], -1)
    return q.norm(dim=-1) - r


def torus_depth(cam: Camera, R: float, r: float, iters: int = 200) -> torch.Tensor:
    """z-depth [H,W] of the torus (axis z) by sphere tracing its exact SDF (0 = background)."""
    o, d, scale = cam.generate_rays(return_depth_scale=True)
    o, d = o.double(), d.double()
    t = torch.zeros(o.shape[:-1], dtype=torch.float64)
    for _ in range(iters):
        t = t + torus_sdf(o + t[..., None] * d, R, r)
    hit = torus_sdf(o + t[..., None] * d, R, r).abs() < 1e-7
    return torch.where(hit & (t > 0), t * scale.double(), torch.zeros_like(t)).float()
