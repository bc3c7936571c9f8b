"""Pure-torch 2DGS rasterizer: the test oracle of the native ops (float32 or float64, any device).

It evaluates every splat at every pixel (dense, O(C·H·W·N) memory): use it for small scenes only.
It computes the same function as ``csrc/include/irgspp/raster_math.h`` step by step, so the native
CPU/CUDA results must match it to float32 rounding, and torch autograd through it gives the
gradients the native backward must reproduce. The definitions are documented in
``irgspp.raster`` (module docstring); the stages are:

``preprocess``  per (camera, splat): the 2DGS homogeneous transform H, the low-pass centre, the
                centre depth, the pixel rectangle, SH colour and the camera-facing world normal.
``composite``   per pixel: front-to-back alpha blending of per-splat channels and the raw depth
                moments (the "raw" buffers the native render op also returns).
``bin_tiles``   the per-tile depth-sorted splat lists the native render op walks (oracle of the
                native ``raster_bin`` op, which must return the same integers).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ..constants import (
    SPLAT_LOWPASS_INV_SQ,
    SPLAT_MAX_ALPHA,
    SPLAT_MEDIAN_T,
    SPLAT_MIN_ALPHA,
    SPLAT_T_MIN,
)
from ..numerics import safe_normalize
from ..sh import sh_to_radiance
from ..splat import quat_to_rotmat, splat_cutoff_radius
from ._op import TILE_SIZE

# Entries of the raw auxiliary buffer [C,H,W,5] (same order as the native op).
AUX_ALPHA, AUX_DEPTH, AUX_M1, AUX_M2, AUX_MEDIAN = range(5)


def preprocess(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    sh_coeffs: Tensor,
    sh_degree: int,
    viewmats: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    near: float,
    far: float,
) -> dict[str, Tensor]:
    """Per-camera splat quantities.

    means [N,3], quats [N,4] (w,x,y,z), scales [N,2] (activated), opacities [N] in [0,1],
    sh_coeffs [N,K,3], viewmats [C,4,4] world-to-camera (OpenCV), Ks [C,3,3].
    Returns H [C,N,9] (row-major 3x3 with columns K·R·t_u, K·R·t_v, K·(R·mean + t)), c2 [C,N,2]
    (low-pass centre), depth [C,N] (camera z of the mean), rect [C,N,4] int64 pixel rectangle
    (x0, y0, x1, y1), zero for culled splats, visible [C,N] bool, rgb [C,N,3], normal [C,N,3].
    """
    dt = means.dtype
    R = viewmats[:, :3, :3].to(dt)
    t = viewmats[:, :3, 3].to(dt)
    K = Ks.to(dt)
    rot = quat_to_rotmat(quats)  # [N,3,3]
    tu = rot[..., :, 0] * scales[..., 0:1]
    tv = rot[..., :, 1] * scales[..., 1:2]
    n = rot[..., :, 2]
    KR = K @ R  # [C,3,3]
    a = torch.einsum("cij,nj->cni", KR, tu)
    b = torch.einsum("cij,nj->cni", KR, tv)
    pc = torch.einsum("cij,nj->cni", R, means) + t[:, None, :]
    e = torch.einsum("cij,cnj->cni", K, pc)
    H = torch.stack([a, b, e], dim=-1)  # [C,N,3,3], columns a, b, e
    depth = e[..., 2]

    # Low-pass centre: centre of the image of the 1-sigma circle, C* = H diag(1,1,-1) H^T.
    c02 = a[..., 0] * a[..., 2] + b[..., 0] * b[..., 2] - e[..., 0] * e[..., 2]
    c12 = a[..., 1] * a[..., 2] + b[..., 1] * b[..., 2] - e[..., 1] * e[..., 2]
    c22 = a[..., 2] ** 2 + b[..., 2] ** 2 - e[..., 2] ** 2

    with torch.no_grad():
        r = splat_cutoff_radius(opacities.detach()).to(dt).expand_as(depth)
        big_r = torch.clamp(r, min=1.0)
        zspread = torch.sqrt(a[..., 2] ** 2 + b[..., 2] ** 2)
        valid = (
            (opacities.detach() > SPLAT_MIN_ALPHA)
            & (depth > near)
            & (depth < far)
            & (depth - big_r * zspread > 0)
        )
    c22s = torch.where(valid, c22, -torch.ones_like(c22))
    c2 = torch.stack([c02 / c22s, c12 / c22s], dim=-1)
    with torch.no_grad():
        rect = _pixel_rect(a.detach(), b.detach(), e.detach(), c2.detach(), r, valid, width, height)
        valid = valid & (rect[..., 0] < rect[..., 2]) & (rect[..., 1] < rect[..., 3])
        rect = torch.where(valid[..., None], rect, torch.zeros_like(rect))

    cam_center = -(R.transpose(1, 2) @ t[..., None])[..., 0]  # [C,3]
    dirs = safe_normalize(means[None] - cam_center[:, None, :])
    rgb = sh_to_radiance(sh_coeffs[None].expand(R.shape[0], -1, -1, -1), dirs, sh_degree)
    # Normals face the camera (2DGS): flip where the normal points away from the viewer.
    with torch.no_grad():
        flip = ((n[None] * (cam_center[:, None, :] - means[None])).sum(-1) < 0).to(dt)
    normal = n[None] * (1.0 - 2.0 * flip[..., None])
    return {
        "H": H.reshape(*H.shape[:2], 9),
        "c2": c2,
        "depth": depth,
        "rect": rect,
        "visible": valid,
        "rgb": rgb,
        "normal": normal,
    }


def _pixel_rect(a, b, e, c2, r, valid, width: int, height: int) -> Tensor:
    """Pixels whose centres lie in the bounding box of the cutoff ellipse u²+v² <= r² and of the
    low-pass disc around c2 (radius r / sqrt(SPLAT_LOWPASS_INV_SQ)): [C,N,4] int64 (x0, y0, x1, y1)."""
    r2 = r * r
    p22 = r2 * (a[..., 2] ** 2 + b[..., 2] ** 2) - e[..., 2] ** 2
    p22 = torch.where(valid, p22, -torch.ones_like(p22))
    out = []
    for k in (0, 1):
        pk2 = r2 * (a[..., k] * a[..., 2] + b[..., k] * b[..., 2]) - e[..., k] * e[..., 2]
        # disc = P_k2² - P_kk P_22 written without cancellation (a Lorentzian cross product).
        w0 = b[..., k] * e[..., 2] - e[..., k] * b[..., 2]
        w1 = e[..., k] * a[..., 2] - a[..., k] * e[..., 2]
        w2 = a[..., k] * b[..., 2] - b[..., k] * a[..., 2]
        disc = r2 * torch.clamp(w0 * w0 + w1 * w1 - r2 * w2 * w2, min=0.0)
        centre = pk2 / p22
        half = torch.sqrt(disc) / (-p22)
        rl = r / math.sqrt(SPLAT_LOWPASS_INV_SQ)
        lo = torch.minimum(centre - half, c2[..., k] - rl)
        hi = torch.maximum(centre + half, c2[..., k] + rl)
        size = width if k == 0 else height
        lo = torch.nan_to_num(lo, nan=float(size + 1)).clamp(-1.0, size + 1.0)
        hi = torch.nan_to_num(hi, nan=-1.0).clamp(-1.0, size + 1.0)
        out.append(
            (
                torch.ceil(lo - 0.5).clamp(0, size).to(torch.int64),
                (torch.floor(hi - 0.5) + 1).clamp(0, size).to(torch.int64),
            )
        )
    (x0, x1), (y0, y1) = out
    return torch.stack([x0, y0, x1, y1], dim=-1)


def composite(
    pre: dict[str, Tensor],
    opacities: Tensor,
    channels: Tensor,
    width: int,
    height: int,
    near: float,
    far: float,
    lowpass: str = "max",
) -> tuple[Tensor, Tensor]:
    """Front-to-back blending of every splat at every pixel centre.

    channels [C,N,D] per-splat values blended with weights w_i = T_i α_i. lowpass: "max" (2DGS,
    G = max(G_hit, G_lp)) or "area" (G = max(G_hit, k·G_lp), k = min(1, LP·|det H| / z³)).
    Returns acc [C,H,W,D] = Σ w_i v_i and aux [C,H,W,5] = (1 - T_final, Σ w_i z_i, Σ w_i m_i,
    Σ w_i m_i², median depth), z_i the per-pixel depth of the hit, m_i its near/far mapping.
    """
    if lowpass not in ("max", "area"):
        raise ValueError(f"lowpass: expected 'max' or 'area', got {lowpass!r}")
    C, N = pre["depth"].shape
    dt = channels.dtype
    dev = channels.device
    ys, xs = torch.meshgrid(
        torch.arange(height, device=dev, dtype=dt) + 0.5,
        torch.arange(width, device=dev, dtype=dt) + 0.5,
        indexing="ij",
    )
    px = xs.reshape(-1, 1)
    py = ys.reshape(-1, 1)
    acc_all, aux_all = [], []
    for c in range(C):
        order = torch.argsort(pre["depth"][c].detach(), stable=True)
        vis = pre["visible"][c][order]
        idx = order[vis]
        H = pre["H"][c][idx].reshape(-1, 3, 3)  # [M,3,3]
        c2 = pre["c2"][c][idx]
        rect = pre["rect"][c][idx]
        o = opacities[idx]
        v = channels[c][idx]
        if idx.numel() == 0:
            acc_all.append(torch.zeros(height, width, channels.shape[-1], dtype=dt, device=dev))
            aux_all.append(torch.zeros(height, width, 5, dtype=dt, device=dev))
            continue
        h0, h1, h2 = H[:, 0, :], H[:, 1, :], H[:, 2, :]  # rows [M,3]
        l1 = h0[None] - px[..., None] * h2[None]  # [P,M,3]
        l2 = h1[None] - py[..., None] * h2[None]
        s = torch.linalg.cross(l1, l2, dim=-1)
        dx = px - c2[None, :, 0]
        dy = py - c2[None, :, 1]
        rho2d = SPLAT_LOWPASS_INV_SQ * (dx * dx + dy * dy)
        g2d = torch.exp(-0.5 * rho2d)
        if lowpass == "area":
            # The splat's 1-sigma screen area |det H| / z³ over the low-pass Gaussian's 1 / LP
            # (raster_math.h, lowpass_weight).
            kw = torch.clamp(SPLAT_LOWPASS_INV_SQ * torch.linalg.det(H).abs() / h2[:, 2] ** 3, max=1.0)
            g2d = kw[None] * g2d
        with torch.no_grad():
            s2d = s[..., 2]
            ok = s2d != 0
            sd = torch.where(ok, s2d, torch.ones_like(s2d))
            rho3d_d = (s[..., 0] / sd) ** 2 + (s[..., 1] / sd) ** 2
            use3d = ok & (rho3d_d <= rho2d)
            if lowpass == "area":
                use3d = use3d | (ok & torch.isfinite(rho3d_d) & (torch.exp(-0.5 * rho3d_d) >= g2d))
        s2 = torch.where(use3d, s[..., 2], torch.ones_like(s[..., 2]))
        u = torch.where(use3d, s[..., 0], torch.zeros_like(s2)) / s2
        vv = torch.where(use3d, s[..., 1], torch.zeros_like(s2)) / s2
        G = torch.where(use3d, torch.exp(-0.5 * (u * u + vv * vv)), g2d)
        z = torch.where(use3d, h2[None, :, 0] * u + h2[None, :, 1] * vv + h2[None, :, 2], h2[None, :, 2])
        inrect = (
            (px >= rect[None, :, 0])
            & (px < rect[None, :, 2])
            & (py >= rect[None, :, 1])
            & (py < rect[None, :, 3])
        )
        alpha = torch.clamp(o[None] * G, max=SPLAT_MAX_ALPHA)
        with torch.no_grad():
            keep = inrect & (alpha >= SPLAT_MIN_ALPHA)
        alpha = torch.where(keep, alpha, torch.zeros_like(alpha))
        one_m = 1.0 - alpha
        t_incl = torch.cumprod(one_m, dim=1)
        with torch.no_grad():
            live = t_incl >= SPLAT_T_MIN  # blending stops before the splat that drops T below T_MIN
        alpha = torch.where(live, alpha, torch.zeros_like(alpha))
        one_m = 1.0 - alpha
        t_incl = torch.cumprod(one_m, dim=1)
        t_excl = torch.cat([torch.ones_like(t_incl[:, :1]), t_incl[:, :-1]], dim=1)
        w = alpha * t_excl  # [P,M]
        contrib = alpha > 0
        zs = torch.where(contrib, z, torch.ones_like(z))
        m = far / (far - near) * (1.0 - near / zs)
        acc = w @ v  # [P,D]
        a_out = 1.0 - t_incl[:, -1]
        d1 = (w * zs).sum(1)
        m1 = (w * m).sum(1)
        m2 = (w * m * m).sum(1)
        with torch.no_grad():
            cand = contrib & (t_excl > SPLAT_MEDIAN_T)
            pos = torch.arange(1, cand.shape[1] + 1, device=dev).expand_as(cand)
            j = torch.where(cand, pos, torch.zeros_like(pos)).argmax(dim=1, keepdim=True)
            has = cand.any(dim=1)
        med = torch.where(has, torch.gather(zs, 1, j)[:, 0], torch.zeros_like(a_out))
        acc_all.append(acc.reshape(height, width, -1))
        aux_all.append(torch.stack([a_out, d1, m1, m2, med], dim=-1).reshape(height, width, 5))
    return torch.stack(acc_all), torch.stack(aux_all)


def bin_tiles(rect: Tensor, depth: Tensor, width: int, height: int) -> tuple[Tensor, Tensor]:
    """Per-tile depth-sorted splat lists in torch ops (any device): the oracle of ``raster_bin``.

    rect [C,N,4] integer pixel rectangles (x0, y0, x1, y1) inside [0,W]x[0,H], empty for culled
    splats; depth [C,N] float centre depths (compared as float32), > 0 wherever the rectangle is
    not empty. Returns tile_start [C·TY·TX + 1] int32 (list of global tile t = c·TY·TX + ty·TX + tx
    is ids[tile_start[t]:tile_start[t+1]]) and ids [M] int32 flat splat indices c·N + i, sorted by
    (camera, tile, depth), equal depths in index order.
    """
    tile_start, ids, _ = _bin(rect, depth, width, height, None)
    return tile_start, ids


def bin_tiles_capacity(
    rect: Tensor, depth: Tensor, width: int, height: int, capacity: int
) -> tuple[Tensor, Tensor, Tensor]:
    """Oracle of ``raster_bin_capacity``: the lists of the first ``capacity`` (tile, splat) pairs in
    slot order (splats in index order, each splat's tiles row-major), sorted as in ``bin_tiles``;
    ids padded with -1 to ``capacity``; and M [1] int64 (every pair, kept or not)."""
    return _bin(rect, depth, width, height, capacity)


def _bin(rect: Tensor, depth: Tensor, width: int, height: int, capacity: int | None):
    C, N = depth.shape
    dev = depth.device
    tx_n = (width + TILE_SIZE - 1) // TILE_SIZE
    ty_n = (height + TILE_SIZE - 1) // TILE_SIZE
    n_tiles = C * tx_n * ty_n
    r = rect.reshape(-1, 4).to(torch.int64)
    tx0 = r[:, 0] // TILE_SIZE
    ty0 = r[:, 1] // TILE_SIZE
    tw = torch.where(r[:, 2] > r[:, 0], (r[:, 2] + TILE_SIZE - 1) // TILE_SIZE - tx0, 0)
    th = torch.where(r[:, 3] > r[:, 1], (r[:, 3] + TILE_SIZE - 1) // TILE_SIZE - ty0, 0)
    counts = tw * th
    total = int(counts.sum())  # one host sync (the list length), as every tile rasterizer needs
    kept = total if capacity is None else min(total, capacity)
    m = torch.tensor([total], dtype=torch.int64, device=dev)
    pad = 0 if capacity is None else capacity - kept
    if kept == 0:
        return (
            torch.zeros(n_tiles + 1, dtype=torch.int32, device=dev),
            torch.full((pad,), -1, dtype=torch.int32, device=dev),
            m,
        )
    # Pairs in slot order (splat index order, each splat's tiles row-major); the first `kept`.
    flat = torch.repeat_interleave(torch.arange(C * N, device=dev), counts, output_size=total)[:kept]
    local = torch.arange(kept, device=dev) - (torch.cumsum(counts, 0) - counts)[flat]
    w = tw[flat]
    tile = (flat // N) * (tx_n * ty_n) + (ty0[flat] + local // w) * tx_n + (tx0[flat] + local % w)
    del local, w
    # Depths of visible splats are > near > 0, so their float32 bit patterns sort like the values.
    dbits = depth.reshape(-1).to(torch.float32).view(torch.int32).to(torch.int64)[flat]
    # Stable: splats at exactly equal depth keep index order on every device (torch's CUDA sort of
    # short arrays is a bitonic sort that would otherwise reorder ties, unlike the CPU path).
    keys, order = torch.sort((tile << 32) | dbits, stable=True)
    del dbits
    ids = flat[order].to(torch.int32)
    tile_start = torch.searchsorted(keys >> 32, torch.arange(n_tiles + 1, device=dev)).to(torch.int32)
    if pad:
        ids = torch.cat([ids, torch.full((pad,), -1, dtype=torch.int32, device=dev)])
    return tile_start, ids, m


def depth_to_normal(depth: Tensor, cams: list) -> Tensor:
    """Torch oracle of ``irgspp.raster.depth_to_normal`` (float32 or float64; inputs checked there).

    depth [C,H,W,1] camera z; cams: C Cameras of the depth's size. Returns [C,H,W,3] world normals
    safe_normalize((P[y+1] - P[y-1]) x (P[x+1] - P[x-1])) of the back-projected points P at
    interior pixels, 0 on the one-pixel border.
    """
    out = torch.zeros(*depth.shape[:3], 3, dtype=depth.dtype, device=depth.device)
    for c, cam in enumerate(cams):
        pix = cam.pixel_centers().to(depth)
        pts = cam.unproject(pix, depth[c, ..., 0])  # [H,W,3] world
        dy = pts[2:, 1:-1] - pts[:-2, 1:-1]
        dx = pts[1:-1, 2:] - pts[1:-1, :-2]
        out[c, 1:-1, 1:-1] = safe_normalize(torch.linalg.cross(dy, dx, dim=-1))
    return out
