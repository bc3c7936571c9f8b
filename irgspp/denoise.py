"""Cross-bilateral Monte Carlo denoiser (SVGF-style, paper Eq. 7).

Weight between a pixel p and a tap q (offset o = q - p in pixels):

    w(p, q) = k(o) · exp(-|z(p) - z(q)| / (σ_z |∇z(p)·o| + ε z(p))) · max(0, n(p)·n(q))^σ_n

with ε = ``constants.DENOISE_DEPTH_EPS_REL`` (relative, so the term does not depend on scene units),
∇z a screen-space depth gradient (per axis: the smaller-magnitude one-sided difference where both
neighbours are foreground, so a depth step never widens its own tolerance; one-sided at the
foreground's border; 0 for an isolated pixel), and k the spatial term:

- ``mode="atrous"`` (default): SVGF's à-trous cascade, ``iterations`` passes of 5×5 taps with stride
  2^i; k is the B3 spline h(i)h(j), h = [1/16, 1/4, 3/8, 1/4, 1/16], and o includes the stride.
  ``sigma_spatial``/``radius`` are unused.
- ``mode="wide"``: one window of (2·radius+1)² taps with k = exp(-|o|²/(2 σ_spatial²)).

Each pass normalises by the sum of its weights; the centre tap's weight is k(0) > 0 exactly, so the
sum never vanishes. Background pixels (mask false, depth ≤ 0 or non-finite, non-finite or zero
normal) are returned unchanged and never used as taps. Guides (depth, normal, albedo as a guide)
get no gradient; the filter is linear in the colour, so its backward is the transposed filter
(for the cascade: the reversed cascade of transposed passes), computed by the same kernels.

Defaults: 5 iterations, σ_z = 1, σ_n = 128 (SVGF's values); wide window σ_spatial = 2, radius
⌈3 σ_spatial⌉.

Colour buffers may carry any number of channels C ≤ ``MAX_CHANNELS``, all filtered with the same
weights: :func:`denoise_layers` packs several signals (each demodulated by its own factor) into one
buffer so a frame runs one cascade. Demodulation by a factor f (an albedo, a split-sum prediction)
is a normalised convolution with the factor's channel mean a = mean_c(f) as a per-tap confidence:

    out(p) = f̃(p) · Σ_q w(p,q) a(q) x(q)/f̃(q)  /  Σ_q w(p,q) a(q),    f̃ = max(f, ε a)

(ε = ``constants.DENOISE_ALBEDO_EPS``, relative to a, so the rule does not depend on the factor's
scale). x = k·f is returned exactly wherever f ≥ ε a; pixels whose factor vanishes (the diffuse
layer of a metal) neither contribute nor dilute the average — a plain x/f̃ filter would mix their
zero ratio into the neighbours —, and keep their input. With a ≡ 1 this is the plain filter of x/f̃.
"""

from __future__ import annotations

import math

import torch

from . import denoise_reference as _ref
from ._native import native_op
from .constants import DENOISE_ALBEDO_EPS

__all__ = ["denoise", "denoise_guides", "denoise_layers", "filter_radiance", "MAX_CHANNELS"]

_MODES = {"atrous": _ref.MODE_ATROUS, "wide": _ref.MODE_WIDE}
_BACKENDS = ("native", "reference")
# More than 16 a-trous passes would reach 2^17 px; a wide window past radius 64 costs > 16k taps per
# pixel, where the a-trous cascade reaches the same footprint with 25 taps per pass.
MAX_ITERATIONS = 16
MAX_RADIUS = 64
# Channels per colour buffer: the kernels' accumulator bound (DENOISE_MAX_CHANNELS in
# csrc/include/irgspp/bilateral.h; tests/test_denoise.py checks the two agree).
MAX_CHANNELS = 16


def _check_tensor(name: str, t, shape: tuple, ref: torch.Tensor) -> None:
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name}: expected a tensor of shape {list(shape)}, got {type(t).__name__}")
    if tuple(t.shape) != tuple(shape):
        raise ValueError(f"{name}: expected shape {list(shape)}, got {list(t.shape)}")
    if t.device != ref.device:
        raise ValueError(f"{name}: expected device {ref.device} (that of color), got {t.device}")


def _check_float(name: str, t: torch.Tensor, dtype: torch.dtype) -> None:
    if t.dtype != dtype:
        raise TypeError(f"{name}: expected dtype {dtype} (that of color), got {t.dtype}")


def _number(name: str, v, lo: float, strict: bool = False) -> float:
    if (
        isinstance(v, bool)
        or not isinstance(v, (int, float))
        or not math.isfinite(v)
        or v < lo
        or (strict and v == lo)
    ):
        rel = ">" if strict else ">="
        raise ValueError(f"{name}: expected a finite number {rel} {lo}, got {v!r}")
    return float(v)


def _integer(name: str, v, lo: int, hi: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise ValueError(f"{name}: expected an integer in [{lo}, {hi}], got {v!r}")
    return v


class _BilateralFilter(torch.autograd.Function):
    """y = A x for the filter matrix A built from fixed guides; backward x̄ = Aᵀ ȳ."""

    @staticmethod
    def forward(ctx, color, guide, slope, cfg, backend):
        ctx.save_for_backward(guide, slope)
        ctx.cfg, ctx.backend = cfg, backend
        return _apply(color, guide, slope, cfg, backend, transpose=False)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        guide, slope = ctx.saved_tensors
        gc = None
        if ctx.needs_input_grad[0]:
            gc = _apply(grad.contiguous(), guide, slope, ctx.cfg, ctx.backend, transpose=True)
        # guide, slope: geometry guides, not differentiated (the weights are treated as constants);
        # cfg, backend: not tensors.
        return gc, None, None, None, None


def _apply(color, guide, slope, cfg, backend, transpose):
    mode, iterations, radius, sigma_spatial, sigma_z, sigma_n = cfg
    if backend == "reference":
        with torch.no_grad():
            return _ref.filter_reference(
                color, guide, slope, mode, iterations, radius, sigma_spatial, sigma_z, sigma_n, transpose
            )
    op = native_op("denoise_filter", color.device)
    return op(color, guide, slope, mode, iterations, radius, sigma_spatial, sigma_z, sigma_n, transpose)


def denoise_guides(
    depth: torch.Tensor, normal: torch.Tensor, mask: torch.Tensor | None = None, backend: str = "native"
) -> tuple[torch.Tensor, torch.Tensor]:
    """Guide buffers of a frame (computed once, reusable for several colour inputs).

    depth [B,H,W], normal [B,H,W,3] (any length; normalised), mask [B,H,W] bool or None; float32 for
    the native backend. Returns guide [B,H,W,4] = (unit normal, depth, 0 for background) and slope
    [B,H,W,2] = (dz/dx, dz/dy) per pixel, detached.
    """
    depth, normal = depth.detach(), normal.detach()
    if backend == "reference":
        return _ref.guides_reference(depth, normal, mask)
    return native_op("denoise_guides", depth.device)(depth.contiguous(), normal.contiguous(), mask)


def filter_radiance(
    color: torch.Tensor,
    guide: torch.Tensor,
    slope: torch.Tensor,
    *,
    mode: str = "atrous",
    iterations: int = 5,
    radius: int | None = None,
    sigma_spatial: float = 2.0,
    sigma_z: float = 1.0,
    sigma_n: float = 128.0,
    backend: str = "native",
) -> torch.Tensor:
    """The bare filter on color [B,H,W,C] (1 ≤ C ≤ ``MAX_CHANNELS``, every channel with the same
    weights) with guides from :func:`denoise_guides`; differentiable in color (transposed filter).
    Parameters as in :func:`denoise`. Returns [B,H,W,C]."""
    if not isinstance(color, torch.Tensor) or color.dim() != 4 or not 1 <= color.shape[-1] <= MAX_CHANNELS:
        got = list(color.shape) if isinstance(color, torch.Tensor) else type(color).__name__
        raise ValueError(f"color: expected shape [B,H,W,C] with 1 <= C <= {MAX_CHANNELS}, got {got}")
    if mode not in _MODES:
        raise ValueError(f"mode: expected one of {sorted(_MODES)}, got {mode!r}")
    if backend not in _BACKENDS:
        raise ValueError(f"backend: expected one of {_BACKENDS}, got {backend!r}")
    iterations = _integer("iterations", iterations, 0, MAX_ITERATIONS)
    sigma_spatial = _number("sigma_spatial", sigma_spatial, 0.0, strict=True)
    if radius is None:
        radius = min(math.ceil(3.0 * sigma_spatial), MAX_RADIUS)
    radius = _integer("radius", radius, 0, MAX_RADIUS)
    sigma_z = _number("sigma_z", sigma_z, 0.0)
    sigma_n = _number("sigma_n", sigma_n, 0.0)
    cfg = (_MODES[mode], iterations, radius, sigma_spatial, sigma_z, sigma_n)
    return _BilateralFilter.apply(color.contiguous(), guide, slope, cfg, backend)


def _filter_kwargs(mode, iterations, radius, sigma_spatial, sigma_z, sigma_n, backend) -> dict:
    return dict(
        mode=mode,
        iterations=iterations,
        radius=radius,
        sigma_spatial=sigma_spatial,
        sigma_z=sigma_z,
        sigma_n=sigma_n,
        backend=backend,
    )


def _check_frame(color, depth, normal, mask, backend):
    """Validate one layer's colour against the guides; returns whether the frame is batched."""
    if not isinstance(color, torch.Tensor):
        raise TypeError(f"color: expected a tensor [H,W,3] or [B,H,W,3], got {type(color).__name__}")
    if color.dim() not in (3, 4) or color.shape[-1] != 3:
        raise ValueError(f"color: expected shape [H,W,3] or [B,H,W,3], got {list(color.shape)}")
    if backend not in _BACKENDS:
        raise ValueError(f"backend: expected one of {_BACKENDS}, got {backend!r}")
    allowed = (torch.float32,) if backend == "native" else (torch.float32, torch.float64)
    if color.dtype not in allowed:
        hint = " (use backend='reference' for float64)" if backend == "native" else ""
        raise TypeError(f"color: expected dtype in {allowed}{hint}, got {color.dtype}")
    img = tuple(color.shape[:-1])
    _check_tensor("depth", depth, img, color)
    _check_tensor("normal", normal, tuple(color.shape), color)
    _check_float("depth", depth, color.dtype)
    _check_float("normal", normal, color.dtype)
    if mask is not None:
        _check_tensor("mask", mask, img, color)
        if mask.dtype != torch.bool:
            raise TypeError(f"mask: expected dtype torch.bool, got {mask.dtype}")
    return color.dim() == 4


def denoise_layers(
    layers,
    depth: torch.Tensor,
    normal: torch.Tensor,
    mask: torch.Tensor | None = None,
    *,
    mode: str = "atrous",
    iterations: int = 5,
    radius: int | None = None,
    sigma_spatial: float = 2.0,
    sigma_z: float = 1.0,
    sigma_n: float = 128.0,
    backend: str = "native",
) -> torch.Tensor:
    """Denoise several radiance layers with ONE filter cascade (shared Eq. 7 weights) and sum them.

    Args:
        layers: sequence of ``(radiance, factor)`` pairs, at most ``MAX_CHANNELS // 4`` with a factor
            (each takes 4 channels of the packed buffer, a plain layer 3). radiance: [H,W,3] or
            [B,H,W,3] (all layers alike; differentiable); factor: like radiance (≥ 0; negative values
            count as 0) or None. A layer with a factor is demodulated by it as a normalised convolution
            with confidence mean_c(factor) (module docstring); gradients flow to the factor too.
        depth, normal, mask: the guides, as in :func:`denoise`.
        mode, iterations, radius, sigma_spatial, sigma_z, sigma_n, backend: as in :func:`denoise`.

    Returns:
        The sum of the filtered layers, shaped like a radiance; background pixels get the sum of the
        unfiltered layers.
    """
    layers = list(layers)
    if not layers:
        raise ValueError("layers: expected at least one (radiance, factor) pair, got none")
    for k, item in enumerate(layers):
        if not (isinstance(item, (tuple, list)) and len(item) == 2):
            got = type(item).__name__
            raise TypeError(f"layers[{k}]: expected a (radiance, factor or None) pair, got {got}")
    first = layers[0][0]
    batched = _check_frame(first, depth, normal, mask, backend)
    for k, (x, f) in enumerate(layers):
        _check_tensor(f"layers[{k}] radiance", x, tuple(first.shape), first)
        _check_float(f"layers[{k}] radiance", x, first.dtype)
        if f is not None:
            _check_tensor(f"layers[{k}] factor", f, tuple(first.shape), first)
            _check_float(f"layers[{k}] factor", f, first.dtype)
    channels = sum(3 if f is None else 4 for _, f in layers)
    if channels > MAX_CHANNELS:
        raise ValueError(
            f"layers: {channels} packed channels exceed MAX_CHANNELS = {MAX_CHANNELS} "
            "(3 per plain layer, 4 per demodulated one)"
        )
    if not batched:
        depth, normal = depth[None], normal[None]
        mask = None if mask is None else mask[None]
        layers = [(x[None], None if f is None else f[None]) for x, f in layers]

    guide, slope = denoise_guides(depth, normal, mask, backend)
    packed, plans = [], []
    for x, f in layers:
        if f is None:
            packed.append(x)
            plans.append(None)
            continue
        f = f.clamp(min=0.0)
        conf = f.mean(-1, keepdim=True)
        valid = conf > 0
        ft = torch.maximum(f, DENOISE_ALBEDO_EPS * conf)
        ratio = torch.where(valid, x / torch.where(valid, ft, torch.ones_like(ft)), torch.zeros_like(x))
        packed += [conf * ratio, conf]
        plans.append((ft, valid, conf))
    kw = _filter_kwargs(mode, iterations, radius, sigma_spatial, sigma_z, sigma_n, backend)
    y = filter_radiance(packed[0] if len(packed) == 1 else torch.cat(packed, -1), guide, slope, **kw)
    if len(layers) == 1 and plans[0] is None:
        # One plain layer: the filter itself copies background pixels bit for bit.
        return y if batched else y[0]
    out, total, c = None, None, 0
    for (x, _), plan in zip(layers, plans, strict=True):
        if plan is None:
            part, c = y[..., c : c + 3], c + 3
        else:
            ft, valid, _conf = plan
            num, den, c = y[..., c : c + 3], y[..., c + 3 : c + 4], c + 4
            # den > 0 wherever the centre's confidence is > 0 (the centre tap's weight never vanishes).
            ok = valid & (den > 0)
            part = torch.where(ok, ft * num / torch.where(ok, den, torch.ones_like(den)), x)
        out = part if out is None else out + part
        total = x if total is None else total + x
    # Bitwise untouched background (x / f̃ · f̃ can differ from x by an ulp).
    out = torch.where(guide[..., 3:4] > 0, out, total)
    return out if batched else out[0]


def denoise(
    color: torch.Tensor,
    depth: torch.Tensor,
    normal: torch.Tensor,
    albedo: torch.Tensor | None = None,
    mask: torch.Tensor | None = None,
    *,
    specular: torch.Tensor | None = None,
    specular_albedo: torch.Tensor | None = None,
    demodulate: bool | None = None,
    mode: str = "atrous",
    iterations: int = 5,
    radius: int | None = None,
    sigma_spatial: float = 2.0,
    sigma_z: float = 1.0,
    sigma_n: float = 128.0,
    backend: str = "native",
) -> torch.Tensor:
    """Edge-aware denoising of a Monte Carlo render with the cross-bilateral weights of Eq. 7.

    Args:
        color: [H,W,3] or [B,H,W,3] linear radiance (the diffuse part when ``specular`` is given).
            float32 (native backend) or float32/float64 (reference backend). Differentiable.
        depth: [H,W] or [B,H,W] depth (> 0 foreground; ≤ 0, inf or NaN is background). Any scale.
        normal: [H,W,3] or [B,H,W,3] surface normals (normalised inside).
        albedo: like color, or None. With ``demodulate`` the colour is demodulated by it (module
            docstring: a normalised convolution with confidence mean_c(albedo); radiance = albedo ×
            smooth irradiance keeps its texture exactly). Gradients flow to albedo.
        mask: [H,W] or [B,H,W] bool, True = foreground; None: foreground wherever depth is valid.
        specular: like color, or None: a separately estimated specular part, filtered as its own
            layer (in the same cascade) and added to the filtered diffuse part.
        specular_albedo: like color, or None: the factor ``specular`` is demodulated by (e.g. the
            split-sum F0·A + B); None filters it as is.
        demodulate: default True when albedo is given; True without albedo is an error.
        mode: "atrous" (cascade of 5×5 passes, stride 2^i) or "wide" (one Gaussian window).
        iterations: à-trous passes (default 5: a footprint of ±62 px); 0 returns color unchanged.
        radius: wide-window half width in px (default ⌈3 σ_spatial⌉, at most ``MAX_RADIUS``).
        sigma_spatial: wide-window Gaussian σ in px (unused by the à-trous B3 kernel).
        sigma_z: depth tolerance in units of the depth gradient (≥ 0).
        sigma_n: normal exponent (≥ 0; 0 disables the normal term).
        backend: "native" (C++/CUDA kernels, float32) or "reference" (pure torch, slow, float64-capable).

    Returns:
        The filtered radiance, same shape, dtype and device as color; background pixels unchanged
        (diffuse + specular inputs summed there too).
    """
    _check_frame(color, depth, normal, mask, backend)
    if albedo is not None:
        _check_tensor("albedo", albedo, tuple(color.shape), color)
        _check_float("albedo", albedo, color.dtype)
    if specular is not None:
        _check_tensor("specular", specular, tuple(color.shape), color)
        _check_float("specular", specular, color.dtype)
    if specular_albedo is not None:
        if specular is None:
            raise ValueError("specular_albedo: needs a specular tensor like color, got specular=None")
        _check_tensor("specular_albedo", specular_albedo, tuple(color.shape), color)
        _check_float("specular_albedo", specular_albedo, color.dtype)
    if demodulate is None:
        demodulate = albedo is not None
    if demodulate and albedo is None:
        raise ValueError("demodulate: True needs an albedo tensor like color, got albedo=None")
    layers = [(color, albedo if demodulate else None)]
    if specular is not None:
        layers.append((specular, specular_albedo))
    kw = _filter_kwargs(mode, iterations, radius, sigma_spatial, sigma_z, sigma_n, backend)
    return denoise_layers(layers, depth, normal, mask, **kw)


class _CallableModule(type(math)):
    """Lets ``irgspp.denoise(color, depth, normal, ...)`` call :func:`denoise` while
    ``irgspp.denoise`` stays the module (``from irgspp.denoise import denoise_layers`` works)."""

    def __call__(self, *args, **kwargs):
        return denoise(*args, **kwargs)


import sys as _sys  # noqa: E402

_sys.modules[__name__].__class__ = _CallableModule
