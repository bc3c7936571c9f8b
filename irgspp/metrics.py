"""Image, normal, albedo and environment-map metrics.

Images are channels-last float tensors ``[..., H, W, C]`` (a leading batch [B] is allowed) in
[0, 1] unless stated; metrics follow the device of their inputs and return float tensors.

PSNR has two variants, both in dB with peak 1:

- ``psnr``: pooled MSE over every pixel and channel, 10·log10(1 / MSE). This is the textbook
  definition and what scikit-image's ``peak_signal_noise_ratio`` computes.
- ``psnr_per_channel``: PSNR of each channel separately, then averaged. This is what IRGS (and
  3DGS-derived code, ``utils/image_utils.psnr`` on [3, H, W] images followed by ``.mean()``)
  reports; it is >= the pooled value (Jensen) and differs when channel errors differ.

SSIM: 11x11 Gaussian window, σ = 1.5, K1 = 0.01, K2 = 0.03, data range 1, per channel then
averaged. ``border="valid"`` (default) averages only where the window fits, exactly like
``skimage.metrics.structural_similarity(gaussian_weights=True, sigma=1.5,
use_sample_covariance=False, data_range=1)`` and TensoIR's ``rgb_ssim``; ``border="zero"`` is the
3DGS / IRGS implementation (zero padding, mean over all pixels).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from .sh import sh_basis

__all__ = [
    "psnr",
    "psnr_per_channel",
    "mse",
    "ssim",
    "lpips",
    "lpips_available",
    "LPIPSUnavailable",
    "normal_angular_error",
    "albedo_scale",
    "align_albedo",
    "normal_sh2_explained",
    "envmap_psnr",
    "envmap_ssim",
    "SSIM_WINDOW",
    "SSIM_SIGMA",
]

# SSIM constants of Wang et al. 2004 (and every NeRF / 3DGS evaluation script).
SSIM_WINDOW = 11
SSIM_SIGMA = 1.5
SSIM_K1 = 0.01
SSIM_K2 = 0.03
# MSE floor so identical images give a large finite PSNR (10·log10(1e20) = 200 dB), not inf.
MSE_FLOOR = 1e-20
# Predicted albedo below this is clamped before GT/pred ratios (TensoIR's clamp(min=1e-6)).
ALBEDO_EPS = 1e-6
# Normals shorter than this are treated as missing (angle 90° against any unit normal).
NORMAL_EPS = 1e-8


def _check_pair(pred: Tensor, gt: Tensor, name: str = "pred", min_dim: int = 3) -> None:
    for n, t in ((name, pred), ("gt", gt)):
        if not isinstance(t, Tensor):
            raise TypeError(f"{n} must be a torch.Tensor, got {type(t).__name__}")
        if not t.is_floating_point():
            raise TypeError(f"{n} must be floating point, got {t.dtype}")
        if t.dim() < min_dim:
            raise ValueError(f"{n} must have shape [..., H, W, C], got {list(t.shape)}")
    if pred.shape != gt.shape:
        raise ValueError(
            f"{name} and gt must have the same shape, got {list(pred.shape)} and {list(gt.shape)}"
        )
    if pred.device != gt.device:
        raise ValueError(f"{name} and gt must be on one device, got {pred.device} and {gt.device}")


def _check_mask(mask: Tensor | None, ref: Tensor) -> Tensor | None:
    """mask: [..., H, W] bool/float matching ref [..., H, W, C] -> bool [..., H, W]."""
    if mask is None:
        return None
    if not isinstance(mask, Tensor):
        raise TypeError(f"mask must be a torch.Tensor [..., H, W] or None, got {type(mask).__name__}")
    if tuple(mask.shape) != tuple(ref.shape[:-1]):
        raise ValueError(f"mask must have shape {list(ref.shape[:-1])} ([..., H, W]), got {list(mask.shape)}")
    m = mask if mask.dtype == torch.bool else mask > 0.5
    if not bool(m.any()):
        raise ValueError("mask selects no pixels")
    return m.to(ref.device)


def mse(pred: Tensor, gt: Tensor, mask: Tensor | None = None) -> Tensor:
    """Pooled mean squared error over pixels (mask [..., H, W] selects pixels) and channels."""
    _check_pair(pred, gt)
    m = _check_mask(mask, pred)
    d = (pred - gt) ** 2
    return d.mean() if m is None else d[m].mean()


def psnr(pred: Tensor, gt: Tensor, mask: Tensor | None = None, max_val: float = 1.0) -> Tensor:
    """PSNR from the pooled MSE (textbook / scikit-image). pred, gt: [..., H, W, C];
    mask: optional [..., H, W] (PSNR over those pixels only). Returns a scalar tensor (dB)."""
    e = mse(pred, gt, mask).clamp_min(MSE_FLOOR)
    return 10.0 * torch.log10(max_val**2 / e)


def psnr_per_channel(pred: Tensor, gt: Tensor, mask: Tensor | None = None, max_val: float = 1.0) -> Tensor:
    """Mean over channels of per-channel PSNR (IRGS / 3DGS convention); per image when a batch
    [B, H, W, C] is given, then averaged over the batch. Returns a scalar tensor (dB)."""
    _check_pair(pred, gt)
    m = _check_mask(mask, pred)
    d = (pred - gt) ** 2
    batch = pred.shape[:-3]
    d = d.reshape(-1, *pred.shape[-3:])
    mm = None if m is None else m.reshape(-1, *pred.shape[-3:-1])
    vals = []
    for b in range(d.shape[0]):
        e = d[b].reshape(-1, d.shape[-1]) if mm is None else d[b][mm[b]]
        if e.numel() == 0:
            raise ValueError(f"mask selects no pixels in image {b} of batch {list(batch)}")
        vals.append((10.0 * torch.log10(max_val**2 / e.mean(0).clamp_min(MSE_FLOOR))).mean())
    return torch.stack(vals).mean()


def _gaussian_window(dtype, device) -> Tensor:
    x = torch.arange(SSIM_WINDOW, dtype=torch.float64) - (SSIM_WINDOW - 1) / 2
    g = torch.exp(-(x**2) / (2 * SSIM_SIGMA**2))
    g = g / g.sum()
    return g.to(dtype=dtype, device=device)


def _ssim_map(x: Tensor, y: Tensor, border: str, data_range: float) -> Tensor:
    """x, y: [B, C, H, W] -> SSIM map [B, C, H', W']."""
    c = x.shape[1]
    g = _gaussian_window(x.dtype, x.device)
    kx = g.view(1, 1, 1, -1).expand(c, 1, 1, -1)
    ky = g.view(1, 1, -1, 1).expand(c, 1, -1, 1)
    pad = SSIM_WINDOW // 2 if border == "zero" else 0

    def blur(t: Tensor) -> Tensor:
        t = F.conv2d(t, kx, padding=(0, pad), groups=c)
        return F.conv2d(t, ky, padding=(pad, 0), groups=c)

    mx, my = blur(x), blur(y)
    sxx = blur(x * x) - mx * mx
    syy = blur(y * y) - my * my
    sxy = blur(x * y) - mx * my
    c1 = (SSIM_K1 * data_range) ** 2
    c2 = (SSIM_K2 * data_range) ** 2
    return ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sxx + syy + c2))


def ssim(pred: Tensor, gt: Tensor, border: str = "valid", data_range: float = 1.0) -> Tensor:
    """SSIM (11x11 Gaussian, σ=1.5) of [..., H, W, C] images, mean over pixels, channels and
    batch; see the module docstring for ``border`` ("valid" = scikit-image, "zero" = 3DGS/IRGS).
    Images need H, W >= 11 for "valid". Returns a scalar tensor."""
    _check_pair(pred, gt)
    if border not in ("valid", "zero"):
        raise ValueError(f"border must be 'valid' or 'zero', got {border!r}")
    h, w, c = pred.shape[-3:]
    if border == "valid" and (h < SSIM_WINDOW or w < SSIM_WINDOW):
        raise ValueError(f"SSIM with border='valid' needs H, W >= {SSIM_WINDOW}, got {h}x{w}")
    x = pred.reshape(-1, h, w, c).permute(0, 3, 1, 2)
    y = gt.reshape(-1, h, w, c).permute(0, 3, 1, 2)
    return _ssim_map(x, y, border, data_range).mean()


# ------------------------------------------------------------------------------- LPIPS


class LPIPSUnavailable(RuntimeError):
    """LPIPS needs the ``lpips`` package and its backbone weights already on disk."""


_LPIPS_BACKBONE_FILES = {"alex": "alexnet-owt-7be5be79.pth", "vgg": "vgg16-397923af.pth"}
_LPIPS_MODELS: dict = {}


def lpips_available(net: str = "alex") -> tuple[bool, str]:
    """(available, reason): whether ``lpips`` can run without downloading anything."""
    import importlib.util
    import os

    if net not in _LPIPS_BACKBONE_FILES:
        return False, f"net must be one of {sorted(_LPIPS_BACKBONE_FILES)}, got {net!r}"
    if importlib.util.find_spec("lpips") is None:
        return False, "the 'lpips' package is not installed (pip install lpips); LPIPS skipped"
    ckpt = os.path.join(torch.hub.get_dir(), "checkpoints", _LPIPS_BACKBONE_FILES[net])
    if not os.path.isfile(ckpt):
        return False, (
            f"LPIPS backbone weights not found at {ckpt}; irgspp never downloads at run time — place "
            "the torchvision checkpoint there to enable LPIPS; LPIPS skipped"
        )
    return True, "ok"


def lpips(pred: Tensor, gt: Tensor, net: str = "alex") -> Tensor:
    """LPIPS distance of [..., H, W, 3] images in [0, 1] (mean over the batch), using the
    ``lpips`` package with locally present weights only. Raises LPIPSUnavailable otherwise."""
    _check_pair(pred, gt)
    ok, why = lpips_available(net)
    if not ok:
        raise LPIPSUnavailable(why)
    import lpips as _lp

    key = (net, str(pred.device))
    if key not in _LPIPS_MODELS:
        _LPIPS_MODELS[key] = _lp.LPIPS(net=net, verbose=False).to(pred.device).eval()
    h, w, c = pred.shape[-3:]
    x = pred.reshape(-1, h, w, c).permute(0, 3, 1, 2) * 2 - 1
    y = gt.reshape(-1, h, w, c).permute(0, 3, 1, 2) * 2 - 1
    with torch.no_grad():
        return _LPIPS_MODELS[key](x, y).mean()


# ------------------------------------------------------------------------------- normals


def normal_angle_map(pred: Tensor, gt: Tensor) -> Tensor:
    """Per-pixel angle in degrees [..., H, W] between normal maps [..., H, W, 3] (normalised
    here; a zero/missing normal counts as 90°)."""
    _check_pair(pred, gt)
    if pred.shape[-1] != 3:
        raise ValueError(f"normals must have shape [..., H, W, 3], got {list(pred.shape)}")
    p = pred / pred.norm(dim=-1, keepdim=True).clamp_min(NORMAL_EPS)
    g = gt / gt.norm(dim=-1, keepdim=True).clamp_min(NORMAL_EPS)
    return torch.rad2deg(torch.acos((p * g).sum(-1).clamp(-1.0, 1.0)))


def normal_angular_error(pred: Tensor, gt: Tensor, mask: Tensor | None = None) -> Tensor:
    """Mean angular error in degrees between normal maps [..., H, W, 3] (normalised here).

    mask [..., H, W]: average over the foreground (the usual TensoIR / IRGS number); None:
    over all pixels (the all-pixels variant; a zero/missing normal counts as 90°).
    """
    ang = normal_angle_map(pred, gt)
    m = _check_mask(mask, pred)
    return ang.mean() if m is None else ang[m].mean()


# ------------------------------------------------------------------------------- albedo


def albedo_scale(pred: Tensor, gt: Tensor, mask: Tensor, per_channel: bool = True) -> Tensor:
    """Scale s that aligns a predicted albedo to GT (albedo and light share a scale ambiguity).

    pred, gt: [..., H, W, 3] (pass all test views stacked to align them jointly, as TensoIR /
    IRGS do); mask [..., H, W] foreground. per_channel: s [3] = per-channel median of
    gt / max(pred, 1e-6) over the foreground; else s [1] = the median of those ratios pooled over
    all channels (single-channel variant).
    """
    _check_pair(pred, gt)
    m = _check_mask(mask, pred)
    ratio = gt[m] / pred[m].clamp_min(ALBEDO_EPS)  # [P, 3]
    if per_channel:
        return ratio.median(dim=0).values
    return ratio.reshape(-1).median().reshape(1)


def align_albedo(pred: Tensor, gt: Tensor, mask: Tensor, per_channel: bool = True) -> tuple[Tensor, Tensor]:
    """(pred · s clamped to [0, 1], s) with s from ``albedo_scale``."""
    s = albedo_scale(pred, gt, mask, per_channel)
    return (pred * s).clamp(0.0, 1.0), s


def normal_sh2_explained(values: Tensor, normal: Tensor, mask: Tensor | None = None) -> Tensor:
    """Per-channel fraction (R²) of values' variance that an order-2 spherical harmonic of the
    normal explains: the least-squares fit of values [..., C] on the 9 real SH basis functions of
    normal [..., 3] (normalised here) over the mask [...] (None: all entries).

    The irradiance of any distant light on a convex diffuse surface is, to within a few percent,
    such a function (Ramamoorthi & Hanrahan 2001). Applied to log(aligned albedo / GT albedo) it
    says how much of an albedo error is a wrong light's irradiance painted into the albedo (the
    albedo-light ambiguity); applied to log(GT albedo) it says how much of the true texture lies in
    that same span, where diffuse shading cannot separate it from the light. Returns [C] in
    [0, 1] (0 for a channel without variance). Computed in float64.
    """
    if normal.shape[-1] != 3 or values.shape[:-1] != normal.shape[:-1]:
        raise ValueError(
            f"values [..., C] and normal [..., 3] must share leading dims: {tuple(values.shape)}, "
            f"{tuple(normal.shape)}"
        )
    v = values.reshape(-1, values.shape[-1]).double()
    n = normal.reshape(-1, 3).double()
    if mask is not None:
        if mask.shape != values.shape[:-1]:
            raise ValueError(
                f"mask {tuple(mask.shape)} must match values' leading dims {tuple(values.shape[:-1])}"
            )
        m = mask.reshape(-1).bool()
        v, n = v[m], n[m]
    n = n / n.norm(dim=-1, keepdim=True).clamp_min(NORMAL_EPS)
    if v.shape[0] < 10:
        raise ValueError(f"need at least 10 samples to fit 9 SH coefficients, got {v.shape[0]}")
    if not (torch.isfinite(v).all() and torch.isfinite(n).all()):
        raise ValueError("values and normal must be finite (NaN or inf inside the mask)")
    basis = sh_basis(n, 2)
    coef = torch.linalg.lstsq(basis, v).solution
    res = v - basis @ coef
    var = v.var(dim=0, unbiased=False)
    r2 = 1.0 - res.var(dim=0, unbiased=False) / var.clamp_min(1e-300)
    return torch.where(var > 0, r2.clamp(0.0, 1.0), torch.zeros_like(r2)).to(values.dtype)


# ------------------------------------------------------------------------------- env maps


def _env_prepare(pred, gt, height: int | None, width: int | None, tonemap: str):
    from .envmap import EnvMap

    pe = pred if isinstance(pred, EnvMap) else EnvMap(pred)
    ge = gt if isinstance(gt, EnvMap) else EnvMap(gt)
    if pe.device != ge.device:
        raise ValueError(f"pred and gt env maps must be on one device, got {pe.device} and {ge.device}")
    h = height or min(pe.H, ge.H)
    w = width or min(pe.W, ge.W)
    a = pe.resampled(h, w).data if (pe.H, pe.W) != (h, w) else pe.data
    b = ge.resampled(h, w).data if (ge.H, ge.W) != (h, w) else ge.data
    if tonemap == "srgb":

        def tm(t: Tensor) -> Tensor:
            c = t.clamp(0, 1)
            return torch.where(c <= 0.0031308, c * 12.92, 1.055 * c.clamp_min(1e-12) ** (1 / 2.4) - 0.055)

        a, b = tm(a), tm(b)
    elif tonemap == "log":
        a, b = torch.log1p(a.clamp_min(0)), torch.log1p(b.clamp_min(0))
        top = float(b.max().clamp_min(1e-6))
        a, b = a / top, b / top
    elif tonemap != "none":
        raise ValueError(f"tonemap must be 'srgb', 'log' or 'none', got {tonemap!r}")
    return a, b


def envmap_psnr(
    pred, gt, height: int | None = None, width: int | None = None, tonemap: str = "srgb"
) -> Tensor:
    """PSNR between two lat-long maps (EnvMap or [H, W, 3] tensors) after area-preserving
    resampling of both to height x width (default: the smaller of the two sizes).

    tonemap: "srgb" (clip to [0, 1], sRGB-encode; the usual reporting), "log" (log1p, normalised
    by the GT maximum) or "none" (linear values as they are)."""
    a, b = _env_prepare(pred, gt, height, width, tonemap)
    return psnr(a, b)


def envmap_ssim(
    pred, gt, height: int | None = None, width: int | None = None, tonemap: str = "srgb"
) -> Tensor:
    """SSIM between two lat-long maps after the same resampling / tonemapping as envmap_psnr.
    The u direction wraps, but SSIM here treats the map as a plain image (valid border)."""
    a, b = _env_prepare(pred, gt, height, width, tonemap)
    return ssim(a, b)
