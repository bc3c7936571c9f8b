"""Lat-long (equirectangular) HDR environment maps: direction <-> uv, lookup, rotation,
resampling, and importance-sampling tables.

Convention (DESIGN.md, world Z up): a direction d = (x, y, z) maps to

    u = 0.5 - atan2(y, x) / (2π)   wrapped to [0, 1), left to right
    v = acos(z) / π                v = 0 is the top row (zenith), v = 1 the nadir

so the centre column (u = 0.5) looks toward +X and u = 0.25 toward +Y. Texel (i = row, j = col)
has its centre at u = (j + 0.5)/W, v = (i + 0.5)/H and solid angle (2π/W)(π/H) sin θ_i with
θ_i = (i + 0.5)π/H. Rotating the environment about Z by φ (content at d moves to R_z(φ)d)
shifts u by -φ/(2π).

Split-sum prefiltering lives elsewhere (shading/splitsum.py).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence

import torch
from torch import Tensor

from .constants import ENV_MIN_SIN_THETA, INV_FOUR_PI, MIN_PDF, PI, TWO_PI
from .hdrio import read_hdr_image, write_hdr_image
from .numerics import luminance, safe_sqrt

__all__ = ["EnvMap", "EnvSampler", "dir_to_uv", "uv_to_dir", "ENV_MIN_SIN_THETA"]

# Largest float32 below 1: uniform numbers are clamped here so that an input of exactly 1.0 (or a
# continuous offset that rounds up to 1) never selects the texel past the end of a table.
_ONE_MINUS_EPS = 1.0 - 2.0**-24
# A rotation whose shift is within this many texels of an integer is applied as an exact roll
# (no interpolation), so φ = 2πk/W computed in floating point reproduces the texels bit-exactly.
_INTEGER_SHIFT_TOL = 1e-6
# Weights of the texel average of a 1D linear interpolant over one texel: ∫ hat ∗ box =
# (1/8, 3/4, 1/8) of the left, centre and right texel values.
_BILINEAR_MEAN_STENCIL = (0.125, 0.75, 0.125)


# --------------------------------------------------------------------------- validation


def _check_tensor(x, name: str, last: int | None, floating: bool = True) -> None:
    if not isinstance(x, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if floating and not x.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor, got dtype {x.dtype}")
    if last is not None and (x.dim() < 1 or x.shape[-1] != last):
        raise ValueError(f"{name} must have shape [..., {last}], got {tuple(x.shape)}")


def _check_device(x: Tensor, ref: Tensor, name: str) -> None:
    if x.device != ref.device:
        raise ValueError(
            f"{name} is on {x.device} but the environment map is on {ref.device}; move one of them"
        )


# --------------------------------------------------------------------------- mapping


def dir_to_uv(d: Tensor) -> Tensor:
    """Directions -> lat-long coordinates.

    d: [..., 3] float, need not be unit length (the zero vector maps to (0.5, 0)).
    Returns uv: [..., 2], same dtype, u in [0, 1), v in [0, 1]. Gradients are finite everywhere
    (0 at the poles, where the azimuth is undefined).
    """
    _check_tensor(d, "d", 3)
    x, y, z = d.unbind(-1)
    r2 = x * x + y * y
    r = safe_sqrt(r2)
    pole = r2 <= 0
    # atan2(0, 0) has a NaN gradient: substitute a harmless point where the azimuth is undefined.
    phi = torch.atan2(torch.where(pole, torch.zeros_like(y), y), torch.where(pole, torch.ones_like(x), x))
    u = 0.5 - phi * (1.0 / TWO_PI)
    u = torch.where(u >= 1.0, u - 1.0, u)  # atan2 = -π gives exactly 1
    u = torch.where(u < 0.0, u + 1.0, u)
    zero = pole & (z == 0)
    # atan2(r, z) is accurate near the poles, unlike acos(z).
    theta = torch.atan2(torch.where(zero, torch.zeros_like(r), r), torch.where(zero, torch.ones_like(z), z))
    v = theta * (1.0 / PI)
    return torch.stack((u, v), dim=-1)


def uv_to_dir(uv: Tensor) -> Tensor:
    """Lat-long coordinates -> unit directions (inverse of dir_to_uv).

    uv: [..., 2] float (u wraps, v in [0, 1]). Returns d: [..., 3], same dtype, unit length.
    """
    _check_tensor(uv, "uv", 2)
    u, v = uv.unbind(-1)
    phi = (0.5 - u) * TWO_PI
    theta = v * PI
    st = torch.sin(theta)
    return torch.stack((st * torch.cos(phi), st * torch.sin(phi), torch.cos(theta)), dim=-1)


def _row_theta(h: int, device, dtype) -> Tensor:
    """θ of texel-row centres, [H]."""
    return (torch.arange(h, device=device, dtype=dtype) + 0.5) * (PI / h)


# --------------------------------------------------------------------------- EnvMap


class EnvMap:
    """A lat-long HDR environment map.

    data: [H, W, 3] float tensor (float32 normally), linear radiance, row 0 = zenith. It is held
    as given (no copy), so an ``nn.Parameter`` stays a leaf and ``lookup`` is differentiable
    w.r.t. it. Every operation follows ``data``'s device. Methods returning an EnvMap
    (rotated, resampled, scaled, to) build new tensors and stay differentiable.
    """

    def __init__(self, data: Tensor):
        _check_tensor(data, "data", None)
        if data.dim() != 3 or data.shape[2] != 3 or data.shape[0] < 1 or data.shape[1] < 1:
            raise ValueError(f"data must have shape [H, W, 3] with H, W >= 1, got {tuple(data.shape)}")
        self.data = data

    # ----- construction / I/O

    @classmethod
    def from_file(
        cls,
        path: str | os.PathLike,
        scale: float = 1.0,
        clamp_negative: bool = True,
        device: torch.device | str | None = None,
    ) -> EnvMap:
        """Load an ``.exr`` or ``.hdr`` map as float32 radiance × ``scale``.

        clamp_negative: lossy codecs (DWA) leave small negative values (down to ~-2e-3 in the
        bundled Poly Haven maps); radiance is non-negative, so they are set to 0 by default.
        NaN/Inf in the file raise ValueError (from hdrio).
        """
        if not (isinstance(scale, (int, float)) and math.isfinite(scale) and scale >= 0):
            raise ValueError(f"scale must be a finite number >= 0, got {scale!r}")
        data = torch.from_numpy(read_hdr_image(path)).to(device=device)
        if clamp_negative:
            data = data.clamp_min(0.0)
        return cls(data * scale if scale != 1.0 else data)

    def save(self, path: str | os.PathLike) -> None:
        """Write ``data`` as ``.exr`` (float32, lossless) or ``.hdr`` (RGBE) by extension; atomic."""
        write_hdr_image(path, self.data.detach().float().cpu().numpy())

    @classmethod
    def constant(
        cls,
        rgb: float | Sequence[float] | Tensor,
        H: int,
        W: int,
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float32,
    ) -> EnvMap:
        """A uniform map of radiance ``rgb`` (scalar or 3 values), shape [H, W, 3]."""
        if not (isinstance(H, int) and isinstance(W, int) and H >= 1 and W >= 1):
            raise ValueError(f"H and W must be integers >= 1, got H={H!r}, W={W!r}")
        c = torch.as_tensor(rgb, dtype=dtype, device=device).reshape(-1)
        if c.numel() == 1:
            c = c.expand(3)
        if c.numel() != 3:
            raise ValueError(f"rgb must be a scalar or 3 values, got {c.numel()} values")
        return cls(c.reshape(1, 1, 3).expand(H, W, 3).clone())

    # ----- basic properties

    @property
    def H(self) -> int:
        return self.data.shape[0]

    @property
    def W(self) -> int:
        return self.data.shape[1]

    @property
    def device(self) -> torch.device:
        return self.data.device

    @property
    def dtype(self) -> torch.dtype:
        return self.data.dtype

    def __repr__(self) -> str:
        return f"EnvMap(H={self.H}, W={self.W}, dtype={self.dtype}, device={self.device})"

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> EnvMap:
        return EnvMap(self.data.to(device=device, dtype=dtype))

    def scaled(self, s: float | Sequence[float] | Tensor) -> EnvMap:
        """Radiance × s (scalar or per-channel [3])."""
        st = torch.as_tensor(s, dtype=self.dtype, device=self.device)
        if st.numel() not in (1, 3):
            raise ValueError(f"s must be a scalar or 3 values, got shape {tuple(st.shape)}")
        return EnvMap(self.data * st.reshape(-1))

    def texel_directions(self) -> Tensor:
        """Unit directions of the texel centres, [H, W, 3] in ``data``'s dtype."""
        i = torch.arange(self.H, device=self.device, dtype=self.dtype)
        j = torch.arange(self.W, device=self.device, dtype=self.dtype)
        vv, uu = torch.meshgrid((i + 0.5) / self.H, (j + 0.5) / self.W, indexing="ij")
        return uv_to_dir(torch.stack((uu, vv), dim=-1))

    def texel_solid_angle(self) -> Tensor:
        """Per-row texel solid angle (2π/W)(π/H) sin θ_i, [H] in ``data``'s dtype."""
        theta = _row_theta(self.H, self.device, self.dtype)
        return (TWO_PI / self.W) * (PI / self.H) * torch.sin(theta)

    def total_power(self) -> Tensor:
        """∫ L dω per channel, [3]: Σ_ij L_ij (2π/W)(π/H) sin θ_i. A constant map gives 4π·L
        up to the midpoint rule's O((π/H)²/24) relative error."""
        return (self.data * self.texel_solid_angle()[:, None, None]).sum(dim=(0, 1))

    # ----- evaluation

    def lookup(self, dirs: Tensor) -> Tensor:
        """Bilinear radiance lookup, wrapping in u and clamping in v (no blending across a pole).

        dirs: [..., 3] float on ``data``'s device, need not be unit length.
        Returns [..., 3] in ``data``'s dtype; differentiable w.r.t. ``data`` (and ``dirs``).
        A direction at a texel centre returns that texel.
        """
        _check_tensor(dirs, "dirs", 3)
        _check_device(dirs, self.data, "dirs")
        h, w = self.H, self.W
        uv = dir_to_uv(dirs)
        x = uv[..., 0] * w - 0.5
        y = (uv[..., 1] * h - 0.5).clamp(0.0, h - 1.0)
        x0 = torch.floor(x)
        y0 = torch.floor(y).clamp(max=h - 1)
        fx = (x - x0).to(self.dtype).unsqueeze(-1)
        fy = (y - y0).to(self.dtype).unsqueeze(-1)
        j0 = x0.long() % w
        j1 = (j0 + 1) % w
        i0 = y0.long()
        i1 = (i0 + 1).clamp(max=h - 1)
        flat = self.data.reshape(h * w, 3)

        def tex(i: Tensor, j: Tensor) -> Tensor:
            return flat[(i * w + j).reshape(-1)].reshape(*i.shape, 3)

        top = tex(i0, j0) * (1 - fx) + tex(i0, j1) * fx
        bot = tex(i1, j0) * (1 - fx) + tex(i1, j1) * fx
        return top * (1 - fy) + bot * fy

    # ----- transforms

    def rotated(self, phi: float) -> EnvMap:
        """The environment rotated about +Z by ``phi`` radians (content at d moves to R_z(φ)d).

        ``rotated(phi).lookup(d) == lookup(R_z(-phi) d)``: u shifts by -φ/(2π), i.e. new column j
        samples the old map at column j + s, s = φW/(2π), linearly between the two nearest
        columns. Shifts within 1e-6 texel of an integer are exact rolls. Differentiable.
        """
        if isinstance(phi, Tensor):
            phi = float(phi)
        if not (isinstance(phi, (int, float)) and math.isfinite(phi)):
            raise ValueError(f"phi must be a finite number (radians), got {phi!r}")
        s = phi * self.W / TWO_PI
        k = math.floor(s)
        f = s - k
        if abs(s - round(s)) <= _INTEGER_SHIFT_TOL:
            k, f = round(s), 0.0
        a = torch.roll(self.data, shifts=-k, dims=1)  # a[:, j] = data[:, j + k]
        if f == 0.0:
            return EnvMap(a)
        b = torch.roll(self.data, shifts=-(k + 1), dims=1)
        return EnvMap(a * (1.0 - f) + b * f)

    def resampled(self, H: int, W: int) -> EnvMap:
        """Area-preserving resampling to [H, W, 3].

        Each output texel is the solid-angle-weighted mean of the input over its footprint: an
        exact box filter, separable because dω = dφ · d(cos θ). Total energy measured with exact
        texel solid angles is conserved to rounding; ``total_power`` (midpoint sin θ rule) agrees
        to O((π/H)²). A 1-texel sun keeps all its energy in the output texel(s) it overlaps.
        Differentiable w.r.t. ``data``.
        """
        if not (isinstance(H, int) and isinstance(W, int) and H >= 1 and W >= 1):
            raise ValueError(f"H and W must be integers >= 1, got H={H!r}, W={W!r}")
        dev = self.device
        f64 = torch.float64

        def overlap(n_out: int, n_in: int, measure) -> Tensor:
            e_out = torch.arange(n_out + 1, device=dev, dtype=f64) / n_out
            e_in = torch.arange(n_in + 1, device=dev, dtype=f64) / n_in
            lo = torch.maximum(e_out[:-1, None], e_in[None, :-1])
            hi = torch.minimum(e_out[1:, None], e_in[None, 1:])
            wgt = torch.where(hi > lo, measure(hi) - measure(lo), torch.zeros_like(lo))
            return wgt / wgt.sum(dim=1, keepdim=True)

        au = overlap(W, self.W, lambda t: t)  # [W_out, W_in], measure du
        av = overlap(H, self.H, lambda t: -torch.cos(PI * t))  # [H_out, H_in], measure sin θ dθ
        out = torch.einsum("ai,ijc,bj->abc", av.to(self.dtype), self.data, au.to(self.dtype))
        return EnvMap(out)

    def sampler(self, filter: str = "bilinear") -> EnvSampler:
        """Importance-sampling tables for the current ``data`` (see EnvSampler)."""
        return EnvSampler(self, filter=filter)


# --------------------------------------------------------------------------- sampling


def _find_interval(cdf: Tensor, row_start: Tensor, n: int, xi: Tensor) -> Tensor:
    """Largest k in [0, n-1] with cdf[row_start + k] <= xi (cdf rows have n+1 entries, first 0).

    Equals ``torch.searchsorted(row, xi, right=True) - 1`` clamped to [0, n-1], written as a
    fixed-depth bisection over a flat table so that it runs per sample without gathering whole
    rows, exactly as the C++/CUDA twin does (pbrt's FindInterval).
    """
    lo = torch.zeros_like(row_start)
    hi = torch.full_like(row_start, n)
    for _ in range(max(1, math.ceil(math.log2(max(n, 2))))):
        mid = (lo + hi) >> 1
        go_right = cdf[row_start + mid] <= xi
        lo = torch.where(go_right, mid, lo)
        hi = torch.where(go_right, hi, mid)
    return lo


class EnvSampler:
    """Piecewise-constant 2D importance sampling of an EnvMap in (u, v), by luminance × sin θ.

    Tables (plain tensors on the map's device, float32, built in float64 from ``data`` detached;
    rebuild the sampler after the map changes):

    - ``func`` [H, W]: f_ij = Lbar_ij · sin θ_i, θ_i = (i + 0.5)π/H, where Lbar is the texel
      luminance clamped at 0 (``filter="texel"``), or by default (``filter="bilinear"``) the mean
      over the texel of the luminance of the bilinear ``lookup``: the (1/8, 3/4, 1/8) ⊗
      (1/8, 3/4, 1/8) stencil with u wrapped and v clamped. The default keeps pdf > 0 wherever
      ``lookup`` > 0 (a black texel beside a bright one still receives interpolated light), so a
      pure light-sampling estimator stays unbiased.
    - ``row_integral`` [H]: r_i = (1/W) Σ_j f_ij (= ∫ f du over row i).
    - ``integral`` [] : (1/H) Σ_i r_i (= ∫∫ f du dv).
    - ``marginal_cdf`` [H+1]: M_0 = 0, M_k = Σ_{i<k} r_i / Σ_i r_i, M_H = 1.
    - ``conditional_cdf`` [H, W+1]: C_i,0 = 0, C_i,k = Σ_{j<k} f_ij / Σ_j f_ij, C_i,W = 1; a row
      with Σ_j f_ij = 0 is uniform, C_i,k = k/W.
    - ``is_uniform`` (bool): the map has zero sampling energy; uniform sphere sampling is used.

    Inversion (float32; ξ = clamp(u2, 0, 1 - 2^-24)):

        i  = largest i in [0, H-1] with M_i <= ξ1          (binary search, _find_interval)
        dv = (ξ1 - M_i) / (M_{i+1} - M_i)   if the denominator > 0, else 0.5; dv <= 1 - 2^-24
        j  = largest j in [0, W-1] with C_i,j <= ξ2
        du = (ξ2 - C_i,j) / (C_i,j+1 - C_i,j)   same guards
        u = (j + du)/W,  v = (i + dv)/H,  d = uv_to_dir(u, v)
          = (sin θ cos φ, sin θ sin φ, cos θ), θ = πv, φ = 2π(0.5 - u)

    pdf of a direction d (the returned sample pdf is exactly ``pdf(d)`` of the returned d):

        (u, v) = dir_to_uv(d); j = clamp(floor(uW), 0, W-1); i = clamp(floor(vH), 0, H-1)
        pdf_uv = (M_{i+1} - M_i) · (C_i,j+1 - C_i,j) · H · W        (exact density of the
                                                                    inversion above)
        sin θ  = sqrt(x² + y²) / |d|
        pdf    = pdf_uv / (2π² sin θ)  if sin θ > ENV_MIN_SIN_THETA, else 0;  pdf < MIN_PDF -> 0

    Uniform fallback (``is_uniform``): z = 1 - 2ξ1, φ = 2πξ2, d = (√(1-z²) cos φ, √(1-z²) sin φ, z),
    pdf = 1/(4π) for every non-zero d.
    """

    def __init__(self, envmap: EnvMap, filter: str = "bilinear"):
        if not isinstance(envmap, EnvMap):
            raise TypeError(f"envmap must be an EnvMap, got {type(envmap).__name__}")
        if filter not in ("bilinear", "texel"):
            raise ValueError(f"filter must be 'bilinear' or 'texel', got {filter!r}")
        self.envmap = envmap
        self.filter = filter
        h, w = envmap.H, envmap.W
        dev = envmap.device
        f64 = torch.float64
        with torch.no_grad():
            data = envmap.data.detach().to(f64)
            if not torch.isfinite(data).all():
                raise ValueError("envmap.data contains NaN/Inf; cannot build sampling tables")
            lum = luminance(data).clamp_min(0.0)
            if filter == "bilinear":
                lum = self._bilinear_mean(lum)
            func = lum * torch.sin(_row_theta(h, dev, f64))[:, None]
            row_sum = func.sum(dim=1)
            total = row_sum.sum()
            self.is_uniform = not bool(total > 0)
            ramp_w = torch.arange(w + 1, device=dev, dtype=f64) / w
            cond = (
                torch.cumsum(func, dim=1)
                / torch.where(row_sum > 0, row_sum, torch.ones_like(row_sum))[:, None]
            )
            cond = torch.cat((torch.zeros(h, 1, device=dev, dtype=f64), cond), dim=1)
            cond = torch.where((row_sum > 0)[:, None], cond, ramp_w.expand(h, w + 1))
            cond[:, -1] = 1.0
            if self.is_uniform:
                marg = torch.arange(h + 1, device=dev, dtype=f64) / h
            else:
                marg = torch.cat((torch.zeros(1, device=dev, dtype=f64), torch.cumsum(row_sum, 0) / total))
            marg[-1] = 1.0
            f32 = torch.float32
            self.func = func.to(f32)
            self.row_integral = (row_sum / w).to(f32)
            self.integral = (total / (h * w)).to(f32)
            self.conditional_cdf = cond.clamp(0.0, 1.0).to(f32).contiguous()
            self.marginal_cdf = marg.clamp(0.0, 1.0).to(f32).contiguous()

    @staticmethod
    def _bilinear_mean(lum: Tensor) -> Tensor:
        """Texel mean of the bilinear interpolant of ``lum`` [H, W] (u wrapped, v clamped)."""
        a, b, c = _BILINEAR_MEAN_STENCIL
        lum = a * torch.roll(lum, 1, dims=1) + b * lum + a * torch.roll(lum, -1, dims=1)
        up = torch.cat((lum[:1], lum[:-1]), dim=0)
        down = torch.cat((lum[1:], lum[-1:]), dim=0)
        return c * up + b * lum + c * down

    @property
    def H(self) -> int:
        return self.envmap.H

    @property
    def W(self) -> int:
        return self.envmap.W

    @property
    def device(self) -> torch.device:
        return self.envmap.device

    def texel_probabilities(self) -> Tensor:
        """Probability that a sample lands in each texel, [H, W] float64 (sums to 1).

        (M_{i+1} - M_i)(C_i,j+1 - C_i,j), or for the uniform fallback the exact spherical-zone
        share (cos θ_top - cos θ_bottom) / (2W). For χ² tests and diagnostics.
        """
        if self.is_uniform:
            edges = torch.arange(self.H + 1, device=self.device, dtype=torch.float64) * (PI / self.H)
            zone = (torch.cos(edges[:-1]) - torch.cos(edges[1:])) / (2.0 * self.W)
            return zone[:, None].expand(self.H, self.W).clone()
        m = self.marginal_cdf.double()
        c = self.conditional_cdf.double()
        return (m[1:] - m[:-1])[:, None] * (c[:, 1:] - c[:, :-1])

    def pdf(self, dirs: Tensor) -> Tensor:
        """Sampling density per unit solid angle of directions ``dirs``.

        dirs: [..., 3] float on the map's device (need not be unit). Returns [...] float32,
        finite and >= 0 (0 within ENV_MIN_SIN_THETA of a pole and for the zero vector).
        """
        _check_tensor(dirs, "dirs", 3)
        _check_device(dirs, self.marginal_cdf, "dirs")
        d = dirs.detach().float()
        x, y, z = d.unbind(-1)
        norm = torch.sqrt(x * x + y * y + z * z)
        if self.is_uniform:
            return torch.where(norm > 0, torch.full_like(norm, INV_FOUR_PI), torch.zeros_like(norm))
        h, w = self.H, self.W
        uv = dir_to_uv(d)
        j = torch.floor(uv[..., 0] * w).long().clamp(0, w - 1)
        i = torch.floor(uv[..., 1] * h).long().clamp(0, h - 1)
        m = self.marginal_cdf
        c = self.conditional_cdf.reshape(-1)
        base = i * (w + 1) + j
        pdf_uv = (m[i + 1] - m[i]) * (c[base + 1] - c[base]) * float(h * w)
        sin_t = torch.sqrt(x * x + y * y) / torch.where(norm > 0, norm, torch.ones_like(norm))
        ok = sin_t > ENV_MIN_SIN_THETA
        pdf = pdf_uv / (2.0 * PI * PI * torch.where(ok, sin_t, torch.ones_like(sin_t)))
        pdf = torch.where(ok & (pdf >= MIN_PDF), pdf, torch.zeros_like(pdf))
        return pdf

    def sample(self, u2: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Draw directions proportional to the tables.

        u2: [..., 2] float uniform numbers in [0, 1) on the map's device (clamped to
        [0, 1 - 2^-24]). Returns (dirs [..., 3] float32 unit, pdf [...] float32 per unit solid
        angle (== self.pdf(dirs)), radiance [..., 3] = envmap.lookup(dirs), differentiable
        w.r.t. envmap.data). A sample with pdf 0 is invalid: give it weight 0.
        """
        _check_tensor(u2, "u2", 2)
        _check_device(u2, self.marginal_cdf, "u2")
        xi = u2.detach().float().clamp(0.0, _ONE_MINUS_EPS)
        xi1, xi2 = xi[..., 0], xi[..., 1]
        if self.is_uniform:
            z = 1.0 - 2.0 * xi1
            r = safe_sqrt(1.0 - z * z)
            phi = TWO_PI * xi2
            dirs = torch.stack((r * torch.cos(phi), r * torch.sin(phi), z), dim=-1)
        else:
            h, w = self.H, self.W
            m = self.marginal_cdf
            c = self.conditional_cdf.reshape(-1)
            zero = torch.zeros_like(xi1, dtype=torch.long)
            i = _find_interval(m, zero, h, xi1)
            dv = self._offset(xi1, m[i], m[i + 1])
            row = i * (w + 1)
            j = _find_interval(c, row, w, xi2)
            du = self._offset(xi2, c[row + j], c[row + j + 1])
            uv = torch.stack(((j.float() + du) / w, (i.float() + dv) / h), dim=-1)
            dirs = uv_to_dir(uv)
        return dirs, self.pdf(dirs), self.envmap.lookup(dirs.to(self.envmap.dtype))

    @staticmethod
    def _offset(xi: Tensor, lo: Tensor, hi: Tensor) -> Tensor:
        """Continuous position (xi - lo)/(hi - lo) inside the chosen cell, in [0, 1)."""
        den = hi - lo
        ok = den > 0
        t = (xi - lo) / torch.where(ok, den, torch.ones_like(den))
        return torch.where(ok, t, torch.full_like(t, 0.5)).clamp(0.0, _ONE_MINUS_EPS)
