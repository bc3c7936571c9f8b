"""Input factories for the 2DGRT tests and benchmark (random splat scenes and rays)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from irgspp.gaussians import _quat_from_z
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


# ---- scenes for the tracer-vs-rasterizer comparison (tests/test_gstrace_raster.py) -----------


def _twist(q: Tensor, angle: Tensor) -> Tensor:
    """q followed by a rotation of ``angle`` [N] about the splat's own z (its normal)."""
    z = torch.zeros_like(angle)
    return _qmul(q, torch.stack([torch.cos(0.5 * angle), z, z, torch.sin(0.5 * angle)], -1))


def layered_scene(
    cam,
    seed: int,
    sh_degree: int = 0,
    nfeat: int = 3,
    layers: int = 6,
    z0: float = 2.0,
    dz: float = 0.8,
    cell: float = 15.0,
    sigma_px: tuple[float, float] = (1.4, 1.6),
    max_tilt: float = math.radians(40.0),
    opacity: tuple[float, float] = (0.3, 0.75),
) -> Scene:
    """Splats on which the tracer and the 2DGS rasterizer compute the same function.

    ``layers`` layers at camera depths z0, z0 + dz, ...; in each, one splat per ``cell``-pixel
    grid cell (grid offset random per layer, centre jittered by ±0.5 px, centre depth exactly the
    layer's), normal tilted up to ``max_tilt`` from the direction towards the camera centre,
    facing the camera or away from it at random, random twist, scales of ``sigma_px`` pixels at
    its depth (focal length f = min(fx, fy)), random opacity, SH (DC ~ 0.6, higher bands ~ 0.15)
    and features in [0, 1]. With the defaults and a camera with f = 80 px whose image corners are
    <= 32° off axis (``layered_camera`` in tests/test_gstrace_raster.py):

    - splats of one layer never overlap where alpha >= 1/255: the cutoff radius is <= 3.24·1.6 px
      times <= 1.18 (an off-axis splat facing the camera is stretched radially by 1/cos 32°) and
      1.07 (the near side of a tilted splat) ≈ 6.5 px, below half the 14 px centre distance;
    - the depth of a hit on a splat differs from its centre depth by <= 3.24·σ·sin(40° + 32°) <=
      0.37 (σ <= 1.6·6/80 world units) < dz/2, so per pixel the order of hits along the ray
      (tracer) is the order of centre depths (rasterizer);
    - opacity <= 0.75 over <= 6 layers keeps T >= 0.25^6 > SPLAT_T_MIN: neither stops early;
    - the minor axis of every footprint is >= 1.4·cos 40° ≈ 1.07 px, above the 1/√2 px below
      which the rasterizer's low-pass term wins (it still wins within ~0.01 px of a few
      footprint centres, which perspective shifts off the projected mean; tests mask that).
    """
    g = torch.Generator().manual_seed(seed)
    f = min(cam.fx, cam.fy)
    pix, zs = [], []
    for layer in range(layers):
        off = torch.rand(2, generator=g) * cell
        xs = torch.arange(-1, cam.width / cell + 1) * cell + off[0]
        ys = torch.arange(-1, cam.height / cell + 1) * cell + off[1]
        yy, xx = torch.meshgrid(ys, xs, indexing="ij")
        p = torch.stack([xx, yy], -1).reshape(-1, 2)
        pix.append(p + torch.rand(p.shape, generator=g) - 0.5)
        zs.append(torch.full((p.shape[0],), z0 + layer * dz))
    pix, z = torch.cat(pix), torch.cat(zs)
    n = pix.shape[0]
    means = cam.unproject(pix, z)
    # Tilt about a random axis away from v, the unit direction from the mean to the camera.
    v = torch.nn.functional.normalize(cam.center - means, dim=-1)
    a = torch.nn.functional.normalize(torch.linalg.cross(v, torch.randn(n, 3, generator=g), dim=-1), dim=-1)
    th = (torch.rand(n, generator=g) * max_tilt)[:, None]
    nrm = v * torch.cos(th) + torch.linalg.cross(a, v, dim=-1) * torch.sin(th)
    nrm = torch.where((torch.rand(n, generator=g) < 0.5)[:, None], -nrm, nrm)  # half face away
    quats = _twist(_quat_from_z(nrm), torch.rand(n, generator=g) * 2 * math.pi)
    s_px = sigma_px[0] + (sigma_px[1] - sigma_px[0]) * torch.rand(n, 2, generator=g)
    scales = s_px * z[:, None] / f
    op = opacity[0] + (opacity[1] - opacity[0]) * torch.rand(n, generator=g)
    k = (sh_degree + 1) ** 2
    sh = torch.randn(n, k, 3, generator=g) * torch.tensor([0.6] + [0.15] * (k - 1))[:, None]
    feats = torch.rand(n, nfeat, generator=g) if nfeat > 0 else None
    return Scene(means.contiguous(), quats.contiguous(), scales.contiguous(), op, sh.contiguous(), feats)


def smooth_sphere_scene(
    n: int,
    seed: int,
    sigma: float,
    sh_degree: int = 0,
    nfeat: int = 3,
    opacity: tuple[float, float] = (0.4, 0.9),
) -> Scene:
    """n splats tangent to the unit sphere (random twist, scales sigma·exp(0.2·N(0,1)); n·σ² ≈ 2
    covers it about twice), with attributes that vary smoothly over the surface plus a little
    per-splat noise, as a fitted surface has: SH DC 0.3·sin(2p) + 0.05·N(0,1), higher bands 0.1·N,
    features 0.5 + 0.3·sin(2p + 1) + 0.02·N. Overlapping neighbours then differ by ~0.1 in colour,
    feature and normal, which bounds what the blending order changes (see test_gstrace_raster)."""
    g = torch.Generator().manual_seed(seed)
    p = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=-1)
    quats = _twist(_quat_from_z(p), torch.rand(n, generator=g) * 2 * math.pi)
    scales = sigma * torch.exp(0.2 * torch.randn(n, 2, generator=g))
    op = opacity[0] + (opacity[1] - opacity[0]) * torch.rand(n, generator=g)
    k = (sh_degree + 1) ** 2
    sh = torch.randn(n, k, 3, generator=g) * 0.1
    sh[:, 0] = 0.3 * torch.sin(2 * p) + 0.05 * torch.randn(n, 3, generator=g)
    feats = None
    if nfeat > 0:
        ph = torch.sin(2 * p[:, torch.arange(nfeat) % 3] + 1.0)
        feats = (0.5 + 0.3 * ph + 0.02 * torch.randn(n, nfeat, generator=g)).contiguous()
    return Scene(p.contiguous(), quats.contiguous(), scales.contiguous(), op, sh.contiguous(), feats)


def stop_scene(cam) -> Scene:
    """Four large fronto-parallel splats (σ ≈ 8 px) at depths 2, 2.5, 3, 3.5 around the image
    centre, opacity 0.97: near the centre T falls to ~1e-3 after two and below 1e-4 with the
    third, so the rasterizer stops there and the tracer terminates. Fronto-parallel splats have
    hit depth = centre depth (same order) and wide footprints (no low-pass effect)."""
    g = torch.Generator().manual_seed(3)
    m = 4
    pix = torch.tensor([[cam.width / 2, cam.height / 2]]) + torch.randn(m, 2, generator=g) * 2.0
    z = torch.tensor([2.0, 2.5, 3.0, 3.5])
    means = cam.unproject(pix, z)
    quats = _quat_from_z(-cam.forward.expand(m, 3).contiguous())
    scales = (8.0 * z / cam.fx)[:, None].expand(m, 2).contiguous()
    sh = torch.randn(m, 1, 3, generator=g) * 0.6
    return Scene(means, quats, scales, torch.full((m,), 0.97), sh, torch.rand(m, 3, generator=g))
