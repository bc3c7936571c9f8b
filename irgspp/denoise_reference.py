"""Pure-torch reference of the cross-bilateral denoiser (paper Eq. 7): the test oracle.

The same algorithm as ``csrc/include/irgspp/bilateral.h`` (read that header's comment for the exact
weight), written as loops over the taps with whole-image shifts; fp64-capable and differentiable by
plain autograd in the colour. Slow (one set of full-image ops per tap): for tests and small images.

Layout (shared with the native op): guide [B,H,W,4] = (unit normal, depth) with depth 0 marking
background; slope [B,H,W,2] = (dz/dx, dz/dy) per pixel, x along columns, y along rows.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from .constants import (
    DENOISE_B3_CENTER,
    DENOISE_B3_FAR,
    DENOISE_B3_NEAR,
    DENOISE_DEPTH_EPS_REL,
    NORMALIZE_EPS2,
)

MODE_ATROUS = 0
MODE_WIDE = 1
_LOG_B3 = (math.log(DENOISE_B3_CENTER), math.log(DENOISE_B3_NEAR), math.log(DENOISE_B3_FAR))


def shift(t: torch.Tensor, dy: int, dx: int) -> torch.Tensor:
    """out[b, y, x] = t[b, y + dy, x + dx], zero outside the image. t: [B,H,W,C]."""
    B, H, W, C = t.shape
    if abs(dy) >= H or abs(dx) >= W:
        return torch.zeros_like(t)
    p = F.pad(t, (0, 0, max(-dx, 0), max(dx, 0), max(-dy, 0), max(dy, 0)))
    y0, x0 = max(dy, 0), max(dx, 0)
    return p[:, y0 : y0 + H, x0 : x0 + W, :]


def depth_slope(zm: torch.Tensor, z0: torch.Tensor, zp: torch.Tensor, scheme: str = "minabs") -> torch.Tensor:
    """Depth slope from the neighbours' depths (0 = background/outside), see bilateral.h.

    scheme "minabs" (what the library uses): the one-sided difference of smaller magnitude where both
    neighbours are foreground. scheme "central": the central difference there (kept only so a test
    can show how it leaks across depth steps). One-sided where one neighbour is foreground, else 0.
    """
    has_m, has_p = zm > 0, zp > 0
    a, b = z0 - zm, zp - z0
    both = (a + b) * 0.5 if scheme == "central" else torch.where(a.abs() <= b.abs(), a, b)
    out = torch.where(has_p, b, torch.where(has_m, a, torch.zeros_like(z0)))
    return torch.where(has_m & has_p, both, out)


def guides_reference(
    depth: torch.Tensor, normal: torch.Tensor, mask: torch.Tensor | None = None, scheme: str = "minabs"
) -> tuple[torch.Tensor, torch.Tensor]:
    """Guide buffers from depth [B,H,W], normal [B,H,W,3], mask [B,H,W] bool (optional).

    Returns guide [B,H,W,4] and slope [B,H,W,2] in depth's dtype.
    """
    n2 = (normal * normal).sum(-1)
    fg = (depth > 0) & torch.isfinite(depth) & torch.isfinite(normal).all(-1) & (n2 > NORMALIZE_EPS2)
    if mask is not None:
        fg = fg & mask.bool()
    z = torch.where(fg, depth, torch.zeros_like(depth))
    inv = torch.where(fg, n2, torch.ones_like(n2)).rsqrt()
    n = torch.where(fg[..., None], normal * inv[..., None], torch.zeros_like(normal))
    guide = torch.cat([n, z[..., None]], -1)
    zz = z[..., None]
    sx = depth_slope(shift(zz, 0, -1), zz, shift(zz, 0, 1), scheme)
    sy = depth_slope(shift(zz, -1, 0), zz, shift(zz, 1, 0), scheme)
    slope = torch.where(fg[..., None], torch.cat([sx, sy], -1), torch.zeros_like(torch.cat([sx, sy], -1)))
    return guide, slope


def _taps(mode: int, iteration: int, radius: int, sigma_spatial: float):
    """(i, j, step, log k(i, j)) for every tap of one pass."""
    if mode == MODE_ATROUS:
        step, r = 2**iteration, 2
        return [
            (i, j, step, _LOG_B3[abs(i)] + _LOG_B3[abs(j)])
            for j in range(-r, r + 1)
            for i in range(-r, r + 1)
        ]
    inv2s2 = 0.5 / (sigma_spatial * sigma_spatial)
    r = radius
    return [(i, j, 1, -(i * i + j * j) * inv2s2) for j in range(-r, r + 1) for i in range(-r, r + 1)]


def _tap_weight(guide, slope, i, j, step, log_k, sigma_z, sigma_n):
    """Weight w(p, p + o) at every centre p for the tap offset o = (i, j) * step. [B,H,W]."""
    zp, np_ = guide[..., 3], guide[..., :3]
    fg = zp > 0
    if i == 0 and j == 0:
        return torch.where(fg, torch.full_like(zp, math.exp(log_k)), torch.zeros_like(zp))
    ox, oy = i * step, j * step
    gq = shift(guide, oy, ox)
    zq, nq = gq[..., 3], gq[..., :3]
    valid = fg & (zq > 0)
    lw = torch.full_like(zp, log_k)
    if sigma_n > 0:
        c = (np_ * nq).sum(-1).clamp(max=1.0)
        valid = valid & (c > 0)
        lw = lw + sigma_n * torch.log(c.clamp(min=1e-30))
    denom = sigma_z * (slope[..., 0] * ox + slope[..., 1] * oy).abs() + DENOISE_DEPTH_EPS_REL * zp
    denom = torch.where(fg, denom, torch.ones_like(denom))
    lw = lw - (zp - zq).abs() / denom
    return torch.where(valid, torch.exp(lw), torch.zeros_like(lw))


def filter_pass_reference(
    color, guide, slope, mode, iteration, radius, sigma_spatial, sigma_z, sigma_n, transpose=False
) -> torch.Tensor:
    """One pass of the filter (transpose=True: its transpose). color [B,H,W,3] -> [B,H,W,3]."""
    fg = guide[..., 3:4] > 0
    taps = _taps(mode, iteration, radius, sigma_spatial)
    weights = [(i, j, s, _tap_weight(guide, slope, i, j, s, lk, sigma_z, sigma_n)) for i, j, s, lk in taps]
    wsum = sum(w for *_, w in weights)[..., None]
    wsum = torch.where(fg, wsum, torch.ones_like(wsum))
    if not transpose:
        acc = sum(w[..., None] * shift(color, j * s, i * s) for i, j, s, w in weights)
        return torch.where(fg, acc / wsum, color)
    u = color / wsum
    acc = sum(shift(w[..., None] * u, -j * s, -i * s) for i, j, s, w in weights)
    return torch.where(fg, acc, u)


def filter_reference(
    color: torch.Tensor,
    guide: torch.Tensor,
    slope: torch.Tensor,
    mode: int,
    iterations: int,
    radius: int,
    sigma_spatial: float,
    sigma_z: float,
    sigma_n: float,
    transpose: bool = False,
) -> torch.Tensor:
    """The whole filter (a-trous cascade of ``iterations`` passes, or one wide window) or its transpose
    (the reversed cascade of transposed passes). color [B,H,W,3]; returns [B,H,W,3]."""
    passes = list(range(iterations)) if mode == MODE_ATROUS else [0]
    if transpose:
        passes = passes[::-1]
    out = color
    for it in passes:
        out = filter_pass_reference(
            out, guide, slope, mode, it, radius, sigma_spatial, sigma_z, sigma_n, transpose
        )
    return out
