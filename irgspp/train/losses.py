"""Losses of paper Eq. 8 and the 2DGS/Ref-Gaussian regularisers.

All images are [H, W, C] float (or [B, H, W, C]); masks are [H, W] bool/float. Every loss is a
scalar tensor, finite for finite input (including empty masks, which give 0).
"""

from __future__ import annotations

import functools
import os
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

from irgspp._native import native_op
from irgspp.envmap import EnvMap

# 3DGS reconstruction loss: (1 - λ) L1 + λ (1 - SSIM) with λ = 0.2.
DSSIM_WEIGHT = 0.2
# SSIM constants for images in [0, 1] (Wang et al. 2004: K1 = 0.01, K2 = 0.03, L = 1).
SSIM_C1 = 0.01**2
SSIM_C2 = 0.03**2
# How SSIM's Gaussian window is applied: "auto" (the separable pair of 1-D convolutions on CPU
# cores, one 2-D depthwise convolution on CUDA), "2d" or "separable" everywhere. Same filter either
# way (sums in another order). The environment variable IRGSPP_SSIM_FILTER sets it at import;
# benchmarks/bench_ssim.py times both. On an H100 at 800² the 2-D convolutions of SSIM's forward
# and backward take 1.8 ms of a training iteration (logs/h100_2026-12-14_s12_tile8_profile_800*).
SSIM_FILTER = os.environ.get("IRGSPP_SSIM_FILTER", "auto")
_SSIM_FILTERS = ("auto", "2d", "separable")
# Which implementation ssim() runs: "fused" (the native op irgspp::ssim_fwd / ssim_bwd: one kernel
# each way, the separable window in shared memory, float32 only, windows up to 15), "torch" (the
# convolutions above, any float dtype) or "auto" (fused for float32 images with a window it holds
# on the devices of _SSIM_FUSED_AUTO_DEVICES, torch otherwise, e.g. the float64 gradchecks). On an
# H200 (bench_ssim.py, 3-channel float32, forward + backward) the fused op takes 0.90 ms at 800²
# against 2.55 ms for the 2-D convolution (0.73 vs 1.73 at 400²), the same SSIM to 1e-7, and its
# CUDA tests pass (tests/test_ssim_fused.py -m cuda), so "auto" uses it on CUDA as on the CPU.
# "auto" and "fused" need the compiled extension and raise if it is missing. Environment
# variable IRGSPP_SSIM_BACKEND; bench_ssim.py times all three.
SSIM_BACKEND = os.environ.get("IRGSPP_SSIM_BACKEND", "auto")
_SSIM_BACKENDS = ("auto", "fused", "torch")
_SSIM_FUSED_MAX_WINDOW = 15
_SSIM_FUSED_AUTO_DEVICES = ("cpu", "cuda")


def _bhwc(x: Tensor, name: str) -> Tensor:
    if x.dim() == 3:
        x = x.unsqueeze(0)
    if x.dim() != 4:
        raise ValueError(f"{name}: expected [H,W,C] or [B,H,W,C], got {tuple(x.shape)}")
    return x


@functools.lru_cache(maxsize=16)
def _ssim_window(size: int, sigma: float, channels: int, dtype: torch.dtype, device: str) -> Tensor:
    """Depthwise conv weight [channels, 1, size, size]: the normalised 2-D Gaussian (made once)."""
    with torch.inference_mode(False), torch.no_grad():
        g = _gauss_1d(size, sigma, dtype, device)
        return (g[:, None] * g[None, :]).expand(channels, 1, size, size).contiguous()


def _gauss_1d(size: int, sigma: float, dtype: torch.dtype, device: str) -> Tensor:
    ax = torch.arange(size, dtype=dtype, device=device) - (size - 1) / 2
    g = torch.exp(-(ax**2) / (2 * sigma**2))
    return g / g.sum()


@functools.lru_cache(maxsize=16)
def _ssim_window_1d(size: int, sigma: float, channels: int, dtype: torch.dtype, device: str):
    """The same Gaussian as two depthwise 1-D weights ([C,1,1,size], [C,1,size,1]), made once."""
    with torch.inference_mode(False), torch.no_grad():
        g = _gauss_1d(size, sigma, dtype, device)
        return (
            g.reshape(1, 1, 1, size).expand(channels, 1, 1, size).contiguous(),
            g.reshape(1, 1, size, 1).expand(channels, 1, size, 1).contiguous(),
        )


def _gauss_filter(t: Tensor, w: Tensor, pad: int, sigma: float, mode: str | None = None) -> Tensor:
    """Depthwise zero-padded Gaussian filter of t [B, C, H, W] with the window w [C', 1, k, k]
    (its first C channels). mode (default SSIM_FILTER): "2d", one 2-D convolution (one kernel, k²
    taps); "separable", the pair of 1-D convolutions, 2k taps (the same filter: the window is an
    outer product and zero padding commutes with it; sums in another order; on CPU cores 5x less
    time at k = 11); "auto", separable except on CUDA."""
    mode = SSIM_FILTER if mode is None else mode
    if mode not in _SSIM_FILTERS:
        raise ValueError(f"SSIM filter mode must be one of {_SSIM_FILTERS}, got {mode!r}")
    c = t.shape[1]
    if mode == "2d" or (mode == "auto" and t.device.type == "cuda"):
        return F.conv2d(t, w[:c], padding=pad, groups=c)
    wx, wy = _ssim_window_1d(w.shape[-1], sigma, c, t.dtype, str(t.device))
    return F.conv2d(F.conv2d(t, wx, padding=(0, pad), groups=c), wy, padding=(pad, 0), groups=c)


def ssim(x: Tensor, y: Tensor, window: int = 11, sigma: float = 1.5, per_image: bool = False) -> Tensor:
    """Mean SSIM of x, y [(B,) H, W, C] (Gaussian window, 'valid'-free: zero-padded like 3DGS).

    y may have batch 1 against x's B (one photo against several renders of it). per_image: the
    [B] means of each image instead of their overall mean. Differentiable w.r.t. x and y with a
    closed-form backward. SSIM_BACKEND picks the implementation: the fused native op (float32: one
    kernel each way) or torch convolutions (one convolution each way, ~25 ops instead of the ~45
    autograd records through the formula; any dtype, fp64 gradcheck in tests/test_train_utils.py).
    """
    x, y = _bhwc(x, "x"), _bhwc(y, "y")
    if y.shape[0] == 1 and x.shape[0] > 1 and y.shape[1:] == x.shape[1:]:
        y = y.expand_as(x)
    if x.shape != y.shape:
        raise ValueError(f"x and y must have the same shape, got {tuple(x.shape)} and {tuple(y.shape)}")
    if SSIM_BACKEND not in _SSIM_BACKENDS:
        raise ValueError(f"SSIM backend must be one of {_SSIM_BACKENDS}, got {SSIM_BACKEND!r}")
    fits = window % 2 == 1 and window <= _SSIM_FUSED_MAX_WINDOW and x.dtype == y.dtype == torch.float32
    if SSIM_BACKEND == "fused" or (
        SSIM_BACKEND == "auto" and fits and x.device.type in _SSIM_FUSED_AUTO_DEVICES
    ):
        if not fits:
            raise ValueError(
                f"the fused SSIM takes float32 images and odd windows up to {_SSIM_FUSED_MAX_WINDOW}, got "
                f"{x.dtype}/{y.dtype} and window {window} (SSIM_BACKEND='torch' takes any)"
            )
        s = _SsimFused.apply(x, y, int(window), float(sigma))
        return s if per_image else s.mean()
    c = x.shape[-1]
    w = _ssim_window(window, float(sigma), 5 * c, x.dtype, str(x.device))
    s = _SsimMean.apply(x.permute(0, 3, 1, 2), y.permute(0, 3, 1, 2), w, window // 2, float(sigma))
    return s if per_image else s.mean()


class _SsimFused(torch.autograd.Function):
    """[B] per-image means of the SSIM map by the native op on [B,H,W,C] float32 (irgspp/ssim.h):
    the forward keeps the per-pixel partials (3 maps, or 4 when y needs a gradient too), the
    backward filters them once and combines them with x and y in one kernel."""

    @staticmethod
    def forward(ctx, x, y, window: int, sigma: float):
        need_x, need_y = ctx.needs_input_grad[:2]
        nparts = 4 if need_y else 3 if need_x else 0
        smap, parts = native_op("ssim_fwd", x.device)(x, y, window, sigma, nparts)
        ctx.window, ctx.sigma = window, sigma
        ctx.save_for_backward(x, y, parts)
        return smap.mean(dim=(1, 2, 3))

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g):
        x, y, parts = ctx.saved_tensors
        n = x[0].numel()
        scale = (g.reshape(-1) / n).to(torch.float32).contiguous()
        gx, gy = native_op("ssim_bwd", x.device)(x, y, parts, scale, ctx.window, ctx.sigma)
        need_x, need_y = ctx.needs_input_grad[:2]
        return (gx if need_x else None), (gy if need_y else None), None, None


class _SsimMean(torch.autograd.Function):
    """[B] per-image means of S = (2 mx my + C1)(2 sxy + C2) / ((mx² + my² + C1)(sxx + syy + C2)),
    on [B,C,H,W] with the local moments from a depthwise Gaussian convolution (w: [5C,1,k,k]). Backward: the
    per-pixel partials w.r.t. the five filtered maps, filtered once more (the zero-padded
    symmetric convolution is its own adjoint), then the chain rule through x², y², xy."""

    @staticmethod
    def forward(ctx, xc, yc, w, pad: int, sigma: float):
        c = xc.shape[1]
        # The five local means in one depthwise convolution (each channel is filtered on its own).
        t = torch.cat((xc, yc, xc * xc, yc * yc, xc * yc), dim=1)
        mx, my, fxx, fyy, fxy = _gauss_filter(t, w, pad, sigma).split(c, dim=1)
        sxx = fxx - mx * mx
        syy = fyy - my * my
        sxy = fxy - mx * my
        a = 2 * mx * my + SSIM_C1
        b = 2 * sxy + SSIM_C2
        cc = mx * mx + my * my + SSIM_C1
        d = sxx + syy + SSIM_C2
        num = a * b
        den = cc * d
        s = num / den
        ctx.pad, ctx.sigma = pad, sigma
        ctx.save_for_backward(xc, yc, w, mx, my, a, b, cc, d, s)
        return s.mean(dim=(1, 2, 3))

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g):
        xc, yc, w, mx, my, a, b, cc, d, s = ctx.saved_tensors
        need_x, need_y = ctx.needs_input_grad[:2]
        c = xc.shape[1]
        gs = g.reshape(-1, 1, 1, 1) / s[0].numel()  # g: [B], one per image
        inv = gs / (cc * d)
        ga, gb = b * inv, a * inv  # d/dA, d/dB (times gs)
        gc, gd = -s * gs / cc, -s * gs / d  # d/dC, d/dD
        # A = 2 mx my + C1, B = 2 (fxy - mx my) + C2, C = mx² + my² + C1, D = fxx - mx² + fyy - my² + C2
        gab, gcd = 2 * (ga - gb), 2 * (gc - gd)
        parts, order = [], []
        if need_x:
            parts += [my * gab + mx * gcd, gd]  # d/d mx, d/d fxx
            order.append("x")
        if need_y:
            parts += [mx * gab + my * gcd, gd]  # d/d my, d/d fyy
            order.append("y")
        parts.append(2 * gb)  # d/d fxy
        filt = _gauss_filter(torch.cat(parts, dim=1), w, ctx.pad, ctx.sigma).split(c, dim=1)
        gxy = filt[-1]
        out = {}
        for n, name in enumerate(order):
            gm, gsq = filt[2 * n], filt[2 * n + 1]
            self_, other = (xc, yc) if name == "x" else (yc, xc)
            out[name] = gm + 2 * self_ * gsq + other * gxy
        # w: the window (a constant); pad, sigma: numbers.
        return out.get("x"), out.get("y"), None, None, None


def reconstruction_loss(
    pred: Tensor, gt: Tensor, dssim_weight: float = DSSIM_WEIGHT, per_image: bool = False
) -> Tensor:
    """L_c: (1 - λ)·L1 + λ·(1 - SSIM) between rendered radiance and the photo.

    per_image: pred [B, H, W, C] against one gt [H, W, C] (or [B, ...]) -> the [B] losses of each
    image, in one pass (stage 1 scores its SH and PBR renders of a view together).
    """
    if per_image:
        p4 = _bhwc(pred, "pred")
        l1 = (p4 - gt).abs().mean(dim=(1, 2, 3))
    else:
        l1 = (pred - gt).abs().mean()
    if dssim_weight == 0:
        return l1
    return (1 - dssim_weight) * l1 + dssim_weight * (1 - ssim(pred, gt, per_image=per_image))


def masked_l1(pred: Tensor, gt: Tensor, mask: Tensor | None = None) -> Tensor:
    """Mean |pred - gt| over masked elements; pred, gt [..., C], mask [...] (0 if empty)."""
    if pred.shape != gt.shape:
        raise ValueError(f"pred and gt must match, got {tuple(pred.shape)} and {tuple(gt.shape)}")
    err = (pred - gt).abs()
    if mask is None:
        return err.mean()
    m = mask.to(err.dtype).unsqueeze(-1).expand_as(err)
    return (err * m).sum() / m.sum().clamp(min=1.0)


def unbiased_l2(
    pred_a: Tensor, pred_b: Tensor, gt: Tensor, weight: Tensor, mask: Tensor | None = None
) -> Tensor:
    """Mean of weight · (pred_a - gt)(pred_b - gt) over masked elements, pred_* [..., C].

    pred_a and pred_b: two independent Monte Carlo estimates of the same pixels (``mis_halves``).
    The product's expectation is weight · (E pred - gt)^2, the squared error of the mean render,
    and its gradient is unbiased for that of the squared error, where an L1 or L2 loss on one noisy
    estimate also grows with the estimate's variance (E|X - y| >= |E X - y|) and so rewards
    materials and light that render with less noise. Single pixels can be negative.
    weight: [..., C] or broadcastable, not differentiated (e.g. the squared slope of the sRGB
    encoding at the target, so the loss approximates an L2 on sRGB values).
    """
    if pred_a.shape != gt.shape or pred_b.shape != gt.shape:
        raise ValueError(
            f"pred_a, pred_b and gt must match, got {tuple(pred_a.shape)}, {tuple(pred_b.shape)}, "
            f"{tuple(gt.shape)}"
        )
    err = weight.detach() * (pred_a - gt) * (pred_b - gt)
    if mask is None:
        return err.mean()
    m = mask.to(err.dtype).unsqueeze(-1).expand_as(err)
    return (err * m).sum() / m.sum().clamp(min=1.0)


def srgb_slope_sq(linear: Tensor, floor: float = 0.02) -> Tensor:
    """(d sRGB / d linear)^2 at max(linear, floor): the weight that makes a linear-space squared
    error approximate the squared error of sRGB values (the floor bounds it in the dark)."""
    x = linear.detach().clamp(min=floor, max=1.0)
    return (1.055 / 2.4 * x ** (1 / 2.4 - 1)) ** 2


def white_balance_light_loss(env_data: Tensor, mode: str = "texel") -> Tensor:
    """L_light: pulls the environment light toward neutral white balance.

    env_data [H, W, 3] linear radiance (lat-long). mode "texel" (IRGS's prior): each texel's
    deviation of its channels from their mean, so colour casts are explained by albedo, not by a
    tinted light -- it also greys out a light whose colour varies with direction (a blue sky over
    a warm floor), and the albedo then takes that colour as a function of the normal. "mean": the
    same deviation for the map's solid-angle-weighted mean colour only: it pins the one global
    colour cast that albedo and light can trade, and leaves the light's directional colour free.
    """
    if env_data.shape[-1] != 3:
        raise ValueError(f"env_data: expected [..., 3], got {tuple(env_data.shape)}")
    if mode == "texel":
        return (env_data - env_data.mean(-1, keepdim=True)).abs().mean()
    if mode != "mean":
        raise ValueError(f"mode: expected 'texel' or 'mean', got {mode!r}")
    if env_data.dim() != 3:
        raise ValueError(f"env_data: mode 'mean' takes a lat-long map [H, W, 3], got {tuple(env_data.shape)}")
    env = EnvMap(env_data)
    m = env.total_power() / (env.texel_solid_angle().sum() * env.W)  # solid-angle-weighted mean
    return (m - m.mean()).abs().mean()


def env_scale_loss(env_raw: Tensor, anchor: Tensor) -> Tensor:
    """Gauge fix of the albedo-light scale: the squared distance of the log of the learned env's
    solid-angle-weighted mean radiance per channel from ``anchor`` [3] (a log radiance), summed over
    the channels.

    env_raw [H, W, 3] log radiance (lat-long). Scaling the light by s and the albedo by 1/s leaves
    the diffuse render unchanged, so the photos hardly constrain that direction (only the fixed
    dielectric F0 of the specular term does), and any loss that grows with the albedo's magnitude
    (the edge-aware albedo smoothness) drifts along it. The level that trades with the albedo is the
    linear one (the irradiance is linear in the radiance), so the term pins each channel's mean
    radiance, not its mean log radiance (which a map can keep while it grows brighter through
    contrast), and leaves the light's shape and directional colour free.
    """
    if env_raw.dim() != 3 or env_raw.shape[-1] != 3:
        raise ValueError(f"env_raw: expected a lat-long map [H, W, 3], got {tuple(env_raw.shape)}")
    if anchor.shape != (3,):
        raise ValueError(f"anchor: expected [3], got {tuple(anchor.shape)}")
    return ((env_log_level(env_raw) - anchor) ** 2).sum()


def env_log_level(env_raw: Tensor) -> Tensor:
    """log of a lat-long log-radiance map's solid-angle-weighted mean radiance per channel, [3]
    (env_scale_loss's level; differentiable in env_raw)."""
    w = EnvMap(env_raw.detach()).texel_solid_angle()  # [H], positive
    # log of Σ w·exp(raw) / (W Σ w), as a logsumexp (no overflow for bright texels).
    lw = torch.log(w)[:, None, None].expand_as(env_raw).reshape(-1, 3)
    return torch.logsumexp(env_raw.reshape(-1, 3) + lw, dim=0) - torch.log(w.sum() * env_raw.shape[1])


def edge_aware_smoothness(
    value: Tensor, image: Tensor, mask: Tensor | None = None, gamma: float = 1.0
) -> Tensor:
    """L_s: mean |∇value| · exp(-γ |∇image|) over pixel pairs inside the mask (IRGS).

    value [H, W, C] material map (albedo, roughness, metallic), image [H, W, 3] the photo (guides
    where edges are allowed), mask [H, W] foreground. Forward differences in x and y.
    """
    if value.dim() != 3 or image.dim() != 3 or value.shape[:2] != image.shape[:2]:
        raise ValueError(
            f"value [H,W,C] and image [H,W,3] must share H,W: {tuple(value.shape)}, {tuple(image.shape)}"
        )
    total = value.new_zeros(())
    count = value.new_zeros(())
    for dim in (0, 1):
        dv = torch.diff(value, dim=dim).abs().mean(-1)
        di = torch.diff(image, dim=dim).abs().mean(-1)
        w = torch.exp(-gamma * di)
        if mask is not None:
            m = mask.to(value.dtype)
            pair = m.narrow(dim, 0, m.shape[dim] - 1) * m.narrow(dim, 1, m.shape[dim] - 1)
        else:
            pair = torch.ones_like(dv)
        total = total + (dv * w * pair).sum()
        count = count + pair.sum()
    return total / count.clamp(min=1.0)


def edge_aware_smoothness_terms(
    value: Tensor, groups: Sequence[int], image: Tensor, mask: Tensor | None = None, gamma: float = 1.0
) -> Tensor:
    """L_s of several material maps stacked along channels, sharing one guide image and mask.

    value [H, W, C] with C = sum(groups) (e.g. albedo 3, roughness 1, metallic 1); image, mask as
    in edge_aware_smoothness. Returns [K] (K = len(groups)): entry k equals
    edge_aware_smoothness(value[..., channels of group k], image, mask, gamma) up to float
    rounding (sums taken in another order). The guide weights and pair masks are computed once.
    """
    if value.dim() != 3 or image.dim() != 3 or value.shape[:2] != image.shape[:2]:
        raise ValueError(
            f"value [H,W,C] and image [H,W,3] must share H,W: {tuple(value.shape)}, {tuple(image.shape)}"
        )
    groups = [int(n) for n in groups]
    if not groups or min(groups) < 1 or sum(groups) != value.shape[-1]:
        raise ValueError(
            f"groups: expected channel counts >= 1 summing to C = {value.shape[-1]}, got {groups}"
        )
    m = mask.to(value.dtype) if mask is not None else None
    total = value.new_zeros(value.shape[-1])
    count = value.new_zeros(())
    for dim in (0, 1):
        dv = torch.diff(value, dim=dim).abs()
        w = torch.exp(-gamma * torch.diff(image, dim=dim).abs().mean(-1))
        if m is not None:
            pair = m.narrow(dim, 0, m.shape[dim] - 1) * m.narrow(dim, 1, m.shape[dim] - 1)
            w = w * pair
            count = count + pair.sum()
        else:
            count = count + w.numel()
        total = total + (dv * w.unsqueeze(-1)).sum(dim=(0, 1))
    per_channel = total / count.clamp(min=1.0)
    return torch.stack([part.mean() for part in per_channel.split(groups)])


def depth_normal_consistency(normal: Tensor, depth_normal: Tensor, alpha: Tensor | None = None) -> Tensor:
    """2DGS normal consistency: mean (1 - n·n_d) weighted by alpha; normals [H, W, 3]."""
    cos = (normal * depth_normal).sum(-1)
    err = 1.0 - cos
    if alpha is None:
        return err.mean()
    a = alpha.reshape(err.shape)
    return (err * a).sum() / a.sum().clamp(min=1e-6)


def mask_loss(alpha: Tensor, mask: Tensor) -> Tensor:
    """Binary cross-entropy between rendered alpha [H, W] and the object mask [H, W] (clamped)."""
    a = alpha.clamp(1e-6, 1 - 1e-6)
    m = mask.to(a.dtype)
    return F.binary_cross_entropy(a, m)
