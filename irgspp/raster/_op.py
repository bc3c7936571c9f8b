"""Autograd wrappers of the native rasterizer ops and the tile binning (torch, any device)."""

from __future__ import annotations

import torch
from torch import Tensor

from .._native import native_info, native_op


def _tile_size() -> int:
    """The build's tile edge (RASTER_TILE, csrc/include/irgspp/raster_math.h): 8 unless the
    extension was built with IRGSPP_RASTER_TILE=16 or 32; 8 without a build."""
    return int(native_info().get("raster_tile") or 8)


TILE_SIZE = _tile_size()  # the native ops and the torch reference bin with this edge


def bin_tiles(rect: Tensor, depth: Tensor, width: int, height: int) -> tuple[Tensor, Tensor]:
    """Per-tile depth-sorted splat lists (native ``raster_bin`` op of the inputs' device).

    rect [C,N,4] int32 pixel rectangles (x0, y0, x1, y1) inside [0,W]x[0,H] as the preprocess
    writes them, empty for culled splats; depth [C,N] float32 centre depths, > 0 wherever the
    rectangle is not empty. Returns tile_start [C·TY·TX + 1] int32 (list of global tile
    t = c·TY·TX + ty·TX + tx is ids[tile_start[t]:tile_start[t+1]]) and ids [M] int32 flat splat
    indices c·N + i, sorted by (camera, tile, depth), equal depths in index order: the same
    integers as ``reference.bin_tiles``. One host sync (M sizes the lists).
    """
    _check_bin_inputs(rect, depth, width, height)
    return native_op("raster_bin", depth.device)(rect, depth, width, height)


def _check_bin_inputs(rect, depth, width, height) -> None:
    if not isinstance(rect, Tensor) or not isinstance(depth, Tensor):
        raise TypeError(f"rect, depth: expected tensors, got {type(rect).__name__}, {type(depth).__name__}")
    if depth.dim() != 2:
        raise ValueError(f"depth: expected shape [C,N], got {list(depth.shape)}")
    if rect.shape != (*depth.shape, 4):
        raise ValueError(f"rect: expected shape [C,N,4] = {[*depth.shape, 4]}, got {list(rect.shape)}")
    if depth.dtype != torch.float32 or rect.dtype != torch.int32:
        raise TypeError(f"rect, depth: expected int32 and float32, got {rect.dtype} and {depth.dtype}")
    if rect.device != depth.device:
        raise ValueError(f"rect is on {rect.device}, depth on {depth.device}: expected one device")
    if not (isinstance(width, int) and isinstance(height, int) and width > 0 and height > 0):
        raise ValueError(f"width, height: expected positive ints, got {width!r}, {height!r}")


class _Preprocess(torch.autograd.Function):
    @staticmethod
    def forward(
        ctx, means, quats, scales, opacities, sh, viewmats, Ks, campos, degree, width, height, near, far
    ):
        op = native_op("raster_preprocess", means.device)
        H, c2, depth, rect, rgb, normal, means2d, visible = op(
            means, quats, scales, opacities, sh, degree, viewmats, Ks, campos, width, height, near, far
        )
        ctx.save_for_backward(means, quats, scales, opacities, sh, viewmats, Ks, campos, rect)
        ctx.args = (degree, width, height, near, far)
        ctx.mark_non_differentiable(depth, rect, means2d, visible)
        return H, c2, depth, rect, rgb, normal, means2d, visible

    @staticmethod
    def backward(ctx, gH, gc2, _gdepth, _grect, grgb, gnormal, _gmeans2d, _gvisible):
        means, quats, scales, opacities, sh, viewmats, Ks, campos, rect = ctx.saved_tensors
        degree, width, height, near, far = ctx.args
        need = ctx.needs_input_grad
        if not any(need[:5]):
            return (None,) * 13
        op = native_op("raster_preprocess_bwd", means.device)
        gm, gq, gs, gsh = op(
            means,
            quats,
            scales,
            opacities,
            sh,
            degree,
            viewmats,
            Ks,
            campos,
            width,
            height,
            near,
            far,
            rect,
            gH,
            gc2,
            grgb if need[4] or need[0] else None,
            gnormal,
        )
        # opacities: only the (non-differentiable) cutoff rectangle depends on them here, their
        # gradient comes from the render op. viewmats, Ks, campos: camera gradients are not
        # computed (poses are fixed inputs). degree..far: not tensors.
        return (
            gm if need[0] else None,
            gq if need[1] else None,
            gs if need[2] else None,
            None,
            gsh if need[4] else None,
        ) + (None,) * 8


class _Render(torch.autograd.Function):
    """Blending of the per-tile lists. ``means2d`` [C,N,2] (or None) is the screen-space leaf: its
    gradient is dL/dδ for a translation δ of each splat's footprint, H -> S(δ) H with
    S = [[1,0,δx],[0,1,δy],[0,0,1]] and c2 -> c2 + δ, i.e. Σ_j gH[r,j]·H[2,j] + gc2[r] for r = x, y
    (its values are not used)."""

    @staticmethod
    def forward(
        ctx, H, c2, opacities, channels, rect, tile_start, ids, means2d, width, height, near, far, lowpass
    ):
        op = native_op("raster_render", H.device)
        acc, aux, t_final, last, median = op(
            tile_start, ids, H, c2, opacities, rect, channels, width, height, near, far, lowpass
        )
        ctx.save_for_backward(H, c2, opacities, channels, rect, tile_start, ids, t_final, last, median)
        ctx.args = (width, height, near, far, lowpass)
        return acc, aux

    @staticmethod
    def backward(ctx, g_acc, g_aux):
        H, c2, opacities, channels, rect, tile_start, ids, t_final, last, median = ctx.saved_tensors
        width, height, near, far, lowpass = ctx.args
        need = ctx.needs_input_grad
        need_shift = need[7]
        need_geom, need_opac, need_ch = need[0] or need[1] or need_shift, need[2], need[3]
        if not (need_geom or need_opac or need_ch):
            return (None,) * 13
        if g_acc is None:
            g_acc = torch.zeros(*t_final.shape, channels.shape[-1], dtype=H.dtype, device=H.device)
        if g_aux is None:
            g_aux = torch.zeros(*t_final.shape, 5, dtype=H.dtype, device=H.device)
        op = native_op("raster_render_bwd", H.device)
        gH, gc2, gop, gch = op(
            tile_start,
            ids,
            H,
            c2,
            opacities,
            rect,
            channels,
            width,
            height,
            near,
            far,
            t_final,
            last,
            median,
            g_acc,
            g_aux,
            need_geom,
            need_opac,
            need_ch,
            lowpass,
        )
        g_shift = None
        if need_shift:
            Hm, g = H.view(*H.shape[:2], 3, 3), gH.view(*H.shape[:2], 3, 3)
            g_shift = (g[..., :2, :] * Hm[..., 2:3, :]).sum(-1) + gc2
        # rect, tile_start, ids: integer bookkeeping; width..lowpass: not tensors.
        return (
            gH if need[0] else None,
            gc2 if need[1] else None,
            gop if need_opac else None,
            gch if need_ch else None,
            None,
            None,
            None,
            g_shift,
        ) + (None,) * 5


def native_raster(
    means,
    quats,
    scales,
    opacities,
    sh,
    degree,
    viewmats,
    Ks,
    campos,
    channels_extra,
    width,
    height,
    near,
    far,
    binning=None,
    lowpass=0,
):
    """Native pipeline: preprocess -> bin -> render. Returns (acc [C,H,W,D], aux [C,H,W,5], pre dict).

    lowpass: 0 (RASTER_LOWPASS_MAX, 2DGS) or 1 (RASTER_LOWPASS_AREA), see ``irgspp.raster``.
    binning: None (exact lists, one host sync) or a ``binning.BinCapacity`` (no sync on most
    renders; the dict's "complete" is then its 0-d bool tensor, or None for an exact binning)."""
    H, c2, depth, rect, rgb, normal, means2d, visible = _Preprocess.apply(
        means, quats, scales, opacities, sh, viewmats, Ks, campos, degree, width, height, near, far
    )
    if torch.is_grad_enabled() and any(t.requires_grad for t in (means, quats, scales)):
        means2d.requires_grad_(True)  # a non-differentiable output: a fresh leaf
    else:
        # H and c2 depend on means, quats and scales alone; they require grad here only because
        # another input of the preprocess (sh) does. Detached, the render backward skips the
        # geometry gradients (frozen geometry: materials and SH only).
        H, c2 = H.detach(), c2.detach()
    parts = [rgb, normal]
    if channels_extra is not None:
        parts.append(channels_extra.unsqueeze(0).expand(H.shape[0], -1, -1))
    channels = torch.cat(parts, dim=-1)
    if binning is None:
        tile_start, ids = bin_tiles(rect, depth, width, height)
        complete = None
    else:
        tile_start, ids, complete = binning.bin(rect, depth, width, height)
    acc, aux = _Render.apply(
        H, c2, opacities, channels, rect, tile_start, ids, means2d, width, height, near, far, lowpass
    )
    return acc, aux, {"means2d": means2d, "visible": visible, "depth": depth, "complete": complete}
