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

import functools
import math
import os
from collections.abc import Sequence

import torch
from torch import Tensor

from .constants import ENV_MIN_SIN_THETA, INV_FOUR_PI, MIN_PDF, PI, TWO_PI
from .hdrio import read_hdr_image, write_hdr_image
from .numerics import safe_sqrt

__all__ = ["EnvMap", "EnvSampler", "dir_to_uv", "uv_to_dir", "ENV_MIN_SIN_THETA"]

# Largest float32 below 1: uniform numbers are clamped here so that an input of exactly 1.0 (or a
# continuous offset that rounds up to 1) never selects the texel past the end of a table.
_ONE_MINUS_EPS = 1.0 - 2.0**-24
# A rotation whose shift is within this many texels of an integer is applied as an exact roll
# (no interpolation), so φ = 2πk/W computed in floating point reproduces the texels bit-exactly.
_INTEGER_SHIFT_TOL = 1e-6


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
    return torch.stack(_uv_of(x, y, z, r2, safe_sqrt(r2)), dim=-1)


def _uv_of(
    x: Tensor, y: Tensor, z: Tensor, r2: Tensor, r: Tensor, poles: bool = True
) -> tuple[Tensor, Tensor]:
    """(u, v) [...] of dir_to_uv from the components, r2 = x² + y² and r = sqrt(r2).

    poles=False skips the substitutions at the poles and the zero vector (they only keep the
    gradient finite; the values there may then differ: for callers that ignore them)."""
    if poles:
        pole = r2 <= 0
        # atan2(0, 0) has a NaN gradient: substitute a harmless point where the azimuth is undefined.
        y, x = torch.where(pole, 0.0, y), torch.where(pole, 1.0, x)
        zero = pole & (z == 0)
        r, z = torch.where(zero, 0.0, r), torch.where(zero, 1.0, z)
    u = 0.5 - torch.atan2(y, x) * (1.0 / TWO_PI)
    u = torch.where(u >= 1.0, u - 1.0, u)  # atan2 = -π gives exactly 1
    u = torch.where(u < 0.0, u + 1.0, u)
    # atan2(r, z) is accurate near the poles, unlike acos(z).
    return u, torch.atan2(r, z) * (1.0 / PI)


def _bilerp_rows(table: Tensor, r0: Tensor, r1: Tensor, j0: Tensor, j1: Tensor, fx: Tensor, fy: Tensor):
    """Bilinear blend of rows table[r0+j0], [r0+j1], [r1+j0], [r1+j1] of table [M,C] with weights
    fx, fy [..., 1] -> [..., C]. The four texels in one gather; index_select's backward is an
    index_add (an indexed read's backward is a sorting index_put: 4.9 ms per stage-2 iteration on
    an H200)."""
    idx = torch.stack((r0 + j0, r0 + j1, r1 + j0, r1 + j1), dim=-1)
    tex = table.index_select(0, idx.reshape(-1)).reshape(*idx.shape, table.shape[-1])
    t00, t01, t10, t11 = tex.unbind(-2)
    gx = 1 - fx
    top = t00 * gx + t01 * fx
    bot = t10 * gx + t11 * fx
    return top * (1 - fy) + bot * fy


def uv_to_dir(uv: Tensor) -> Tensor:
    """Lat-long coordinates -> unit directions (inverse of dir_to_uv).

    uv: [..., 2] float (u wraps, v in [0, 1]). Returns d: [..., 3], same dtype, unit length.
    """
    _check_tensor(uv, "uv", 2)
    u, v = uv.unbind(-1)
    return _dir_of(u, v)


def _dir_of(u: Tensor, v: Tensor) -> Tensor:
    """uv_to_dir from u, v [...]: [..., 3]."""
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

    def lookup(self, dirs: Tensor, backend: str = "reference") -> Tensor:
        """Bilinear radiance lookup, wrapping in u and clamping in v (no blending across a pole).

        dirs: [..., 3] float on ``data``'s device, need not be unit length.
        Returns [..., 3] in ``data``'s dtype; differentiable w.r.t. ``data`` (and ``dirs``).
        A direction at a texel centre returns that texel.
        backend: "reference" (torch ops) or "native" (one C++/CUDA kernel each way, float32; the
        same values to float32 rounding and the same gradient w.r.t. ``data``; ``dirs`` must not
        require a gradient).
        """
        _check_tensor(dirs, "dirs", 3)
        _check_device(dirs, self.data, "dirs")
        if backend == "native":
            if dirs.requires_grad:
                raise ValueError("backend='native': no gradient w.r.t. dirs; detach them or use 'reference'")
            if self.data.dtype != torch.float32 or dirs.dtype != torch.float32:
                raise TypeError(f"backend='native' takes float32; data {self.data.dtype}, dirs {dirs.dtype}")
            out = _NativeLookup.apply(self.data, dirs.reshape(-1, 3))
            return out.reshape(*dirs.shape[:-1], 3)
        if backend != "reference":
            raise ValueError(f"backend: expected 'reference' or 'native', got {backend!r}")
        h, w = self.H, self.W
        dx, dy, dz = dirs.unbind(-1)
        r2 = dx * dx + dy * dy
        # r2 >= +0, so sqrt(r2) == safe_sqrt(r2); the safe one only for its gradient at 0.
        u, v = _uv_of(dx, dy, dz, r2, safe_sqrt(r2) if r2.requires_grad else torch.sqrt(r2))
        x = u * w - 0.5
        y = (v * h - 0.5).clamp(0.0, h - 1.0)
        x0 = torch.floor(x)
        y0 = torch.floor(y).clamp(max=h - 1)
        fx = (x - x0).to(self.dtype).unsqueeze(-1)
        fy = (y - y0).to(self.dtype).unsqueeze(-1)
        j0 = x0.long() % w
        j1 = (j0 + 1) % w
        i0 = y0.long()
        r0 = i0 * w
        r1 = (i0 + 1).clamp(max=h - 1) * w
        return _bilerp_rows(self.data.reshape(h * w, 3), r0, r1, j0, j1, fx, fy)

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
        dev, dt = str(self.device), self.dtype
        au = _overlap_weights(W, self.W, False, dev, dt)  # [W_out, W_in], measure du
        av = _overlap_weights(H, self.H, True, dev, dt)  # [H_out, H_in], measure sin θ dθ
        out = torch.einsum("ai,ijc,bj->abc", av, self.data, au)
        return EnvMap(out)

    def sampler(self, filter: str = "bilinear", check_finite: bool = True) -> EnvSampler:
        """Importance-sampling tables for the current ``data`` (see EnvSampler)."""
        return EnvSampler(self, filter=filter, check_finite=check_finite)


class _NativeLookup(torch.autograd.Function):
    """EnvMap.lookup as one op each way (csrc/envlookup); gradient w.r.t. the map only."""

    @staticmethod
    def forward(ctx, data, dirs):
        from ._native import native_op

        ctx.save_for_backward(data, dirs)
        return native_op("env_lookup", dirs.device)(data, dirs)

    @staticmethod
    def backward(ctx, g):
        from ._native import native_op

        data, dirs = ctx.saved_tensors
        if not ctx.needs_input_grad[0]:
            return None, None
        return native_op("env_lookup_bwd", dirs.device)(g.contiguous(), data, dirs), None


@functools.lru_cache(maxsize=32)
def _overlap_weights(n_out: int, n_in: int, polar: bool, device: str, dtype: torch.dtype) -> Tensor:
    """[n_out, n_in] row-normalised overlaps of output and input cells on [0, 1] (float64 math),
    in measure du (polar False) or sin θ dθ = d(-cos πv) (polar True); made once per shape."""
    f64 = torch.float64
    with torch.inference_mode(False), torch.no_grad():
        e_out = torch.arange(n_out + 1, device=device, dtype=f64) / n_out
        e_in = torch.arange(n_in + 1, device=device, dtype=f64) / n_in
        lo = torch.maximum(e_out[:-1, None], e_in[None, :-1])
        hi = torch.minimum(e_out[1:, None], e_in[None, 1:])

        def measure(t: Tensor) -> Tensor:
            return -torch.cos(PI * t) if polar else t

        wgt = torch.where(hi > lo, measure(hi) - measure(lo), torch.zeros_like(lo))
        return (wgt / wgt.sum(dim=1, keepdim=True)).to(dtype)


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
    """Importance sampling of an EnvMap with a density that follows the bilinear ``lookup``.

    The luminance of ``lookup`` is bilinear on *cells* whose corners are texel centres (u wraps;
    in v the half texel next to each pole is constant, because lookup clamps v). The sampler's
    density in (u, v) is, on every cell, the bilinear interpolant of corner weights

        g = lum · s,   lum = max(0, 0.2126 r + 0.7152 g + 0.0722 b) of the texel (float32),
                       s = sin θ of the corner's row: sin((i + 0.5)π/H) for texel row i, 0 at a pole

    so that pdf(ω) = pdf_uv / (2π² sin θ) ∝ bilinear(lum · s) / sin θ: exactly proportional to
    lum(lookup(ω)) up to how sin θ varies between the two corner rows of a cell: the ratio lies
    in [s_lo, s_hi] / sin θ, i.e. 1 ± (π/H)·|cot θ| away from the poles (±2.5% at 45° for H = 128)
    and within a factor 3 in the two cell rows next to the pole half-rows; inside a pole half-row
    (density ∝ distance to the pole) it is s_1·2Hv / sin(πv) ∈ [1 - π²/(24H²), 1]. The density
    is > 0 wherever lookup > 0 (up to the MIN_PDF / ENV_MIN_SIN_THETA cuts and float32 tables).

    Cells: row r in [0, H] spans v in [lo_r, lo_r + span_r]/H with lo_0 = 0, span_0 = 1/2 (zenith
    half texel), lo_r = r - 1/2, span_r = 1 for 1 <= r < H, lo_H = H - 1/2, span_H = 1/2 (nadir);
    its corner rows are node rows r, r + 1 of the node table below. Column c in [0, W-1] spans u
    in [c + 1/2, c + 3/2]/W between texel columns c and (c + 1) mod W.

    Tables (plain tensors on the map's device, float32, summed in float64 from the float32
    weights; rebuild the sampler after the map changes):

    - ``node_weight`` [H+2, W]: g at node rows k = 0 (zenith, s = 0, lum of texel row 0),
      k = 1..H (texel row k - 1) and k = H+1 (nadir, s = 0, lum of texel row H-1).
    - ``row_integral`` [H+1]: ∫∫ over cell row r of the bilinear density f (du dv).
    - ``integral`` [] : Σ_r row_integral_r (= ∫∫ f du dv; ∫ lum dω ≈ 2π² · integral).
    - ``marginal_cdf`` [H+2]: cumulative row_integral, normalised (0 first, 1 last).
    - ``conditional_cdf`` [H+1, W+1]: per cell row, cumulative cell masses (corner sums),
      normalised; a row of zero mass is uniform, k/W.
    - ``is_uniform`` (bool): the map has zero sampling energy; uniform sphere sampling is used.
      Reading it waits for the device; sample/pdf do not need it (they select the fallback with
      a device-side flag unless the constructor's checks already brought it to the host).

    Sampling and pdf read a cell's four corner weights from ``node_weight`` (the float32
    operations of csrc/include/irgspp/env_sampling.h, which computes them from the env tensor it
    is given: equal up to the rounding of sin), so a cell's inside always matches its pdf.
    Inversion (float32; ξ = clamp(u2, 0, 1 - 2^-24)):

        r = largest r with M_r <= ξ1 (search);      ξ1' = (ξ1 - M_r)/(M_{r+1} - M_r)  (0.5 if 0)
        c = largest c with C_r,c <= ξ2;             ξ2' likewise
        t = lin(ξ1', g00 + g01, g10 + g11)          (v-marginal of the cell: linear)
        w = lin(ξ2', g00(1-t) + g10 t, g01(1-t) + g11 t)   (u given t: linear)
        lin(ξ, a, b) = inverse CDF of the density ∝ (1-x)a + x b on [0, 1]
                     = ξ(a+b) / (a + sqrt((1-ξ)a² + ξb²))  (a, b scaled by max(a, b); ξ if a+b = 0)
        u = (c + 1/2 + w)/W,  v = (lo_r + span_r t)/H,  d = uv_to_dir(u, v)

    pdf of a direction d (the sample's pdf is ``pdf`` of the returned d):

        (u, v) = dir_to_uv(d); x = uW - 1/2, c = floor(x) mod W, w = x - floor(x);
        y = vH - 1/2: y < 0 -> r = 0, t = 2Hv; else r = min(floor(y) + 1, H), t = y - floor(y)
            (r = H: t = 2(y - (H - 1)))
        q      = bilinear(g)(t, w) / mean(g00, g01, g10, g11)     (1 if the mean is 0)
        pdf_uv = (M_{r+1} - M_r)(C_r,c+1 - C_r,c) · q · HW / span_r
        pdf    = pdf_uv / (2π² sin θ), sin θ = sqrt(x² + y²)/|d|; 0 if sin θ <= ENV_MIN_SIN_THETA
                 or pdf < MIN_PDF.

    Uniform fallback (``is_uniform``): z = 1 - 2ξ1, φ = 2πξ2, d = (√(1-z²) cos φ, √(1-z²) sin φ, z),
    pdf = 1/(4π) for every non-zero d.

    ``filter`` is kept for compatibility and must be "bilinear" (the former piecewise-constant
    "texel" tables left the interpolated halo of a bright texel unsampled and are gone).
    ``check_finite`` (default True): raise ValueError for NaN/Inf in the map or its luminance;
    each check waits for the device, so a training loop that rebuilds the sampler every step
    passes False and watches its loss instead (a non-finite map then gives non-finite samples).

    The searches are exact replacements of the bisection (``_find_interval``, the C++ twin's):
    ``searchsorted`` over the marginal, and one ``searchsorted`` over all conditional rows keyed
    as (row << 32 | float32 bits), which orders like (row, value) for values >= 0.
    """

    def __init__(self, envmap: EnvMap, filter: str = "bilinear", check_finite: bool = True):
        if not isinstance(envmap, EnvMap):
            raise TypeError(f"envmap must be an EnvMap, got {type(envmap).__name__}")
        if filter != "bilinear":
            raise ValueError(f"filter must be 'bilinear', got {filter!r}")
        self.envmap = envmap
        self.filter = filter
        h, w = envmap.H, envmap.W
        f32, f64 = torch.float32, torch.float64
        self._k = k = _sampler_constants(h, w, str(envmap.device))
        with torch.no_grad():
            data = envmap.data.detach()
            if check_finite and not torch.isfinite(data).all():
                raise ValueError("envmap.data contains NaN/Inf; cannot build sampling tables")
            r, gc, b = data.float().unbind(-1)
            lum = (r * 0.2126 + gc * 0.7152 + b * 0.0722).clamp_min(0.0)
            # Node rows 0 and H+1 (the poles) have s = 0.
            g = torch.nn.functional.pad(lum * k["sin_rows"][:, None], (0, 0, 1, 1))  # [H+2, W]
            if check_finite and not torch.isfinite(g).all():
                raise ValueError("envmap.data overflows float32 luminance; cannot build sampling tables")
            g64 = g.to(f64)
            top, bot = g64[:-1], g64[1:]
            cell = top + torch.roll(top, -1, dims=1) + bot + torch.roll(bot, -1, dims=1)  # [H+1, W]
            cs = cell.sum(dim=1)
            row_sum = cs * k["span64"]
            total = row_sum.sum()
            nonzero = total > 0
            self._uniform = ~nonzero  # device-side flag
            # Known on the host only where a check already waited for the device.
            self._uniform_host = bool(self._uniform) if check_finite else None
            cond = torch.cumsum(cell, dim=1) / torch.where(cs > 0, cs, 1.0)[:, None]
            cond = torch.nn.functional.pad(cond, (1, 0))
            cond = torch.where((cs > 0)[:, None], cond, k["ramp_w"])
            cond[:, -1].fill_(1.0)  # fill_: no host-to-device copy of a scalar (a sync)
            marg = torch.cumsum(row_sum, 0) / torch.where(nonzero, total, 1.0)
            marg = torch.nn.functional.pad(marg, (1, 0))
            marg = torch.where(nonzero, marg, k["ramp_h"])
            marg[-1:].fill_(1.0)
            self.node_weight = g
            self._row_sum = row_sum
            self.conditional_cdf = cond.clamp(0.0, 1.0).to(f32).contiguous()
            self.marginal_cdf = m = marg.clamp(0.0, 1.0).to(f32).contiguous()
            c = self.conditional_cdf
            # Per cell: the four corner weights and the cell's probability, one gather per lookup.
            p_cell = (m[1:] - m[:-1])[:, None] * (c[:, 1:] - c[:, :-1])
            gt, gb = g[:-1], g[1:]
            self._cells = (
                torch.stack((gt, torch.roll(gt, -1, dims=1), gb, torch.roll(gb, -1, dims=1), p_cell), dim=-1)
                .reshape(-1, 5)
                .contiguous()
            )
            self._cond_keys = ((k["rows"] << 32) | _float_bits(c)).reshape(-1)

    # ----- shared float32 building blocks (mirrored in env_sampling.h)

    @staticmethod
    def _lin(xi: Tensor, a: Tensor, b: Tensor) -> Tensor:
        """Inverse CDF of the density ∝ (1-x)a + x b on [0, 1] (a, b >= 0), at xi in [0, 1)."""
        m = torch.maximum(a, b)
        ok = m > 0
        mm = torch.where(ok, m, 1.0)
        a, b = a / mm, b / mm
        num = xi * (a + b)
        den = a + torch.sqrt((1.0 - xi) * a * a + xi * b * b)
        pos = den > 0
        t = torch.where(pos, num / torch.where(pos, den, 1.0), 0.0)
        return torch.where(ok, t, xi).clamp(0.0, 1.0)

    @staticmethod
    def _offset(xi: Tensor, lo: Tensor, hi: Tensor) -> Tensor:
        """Rescaled uniform (xi - lo)/(hi - lo) inside the chosen table interval, in [0, 1)."""
        den = hi - lo
        ok = den > 0
        t = (xi - lo) / torch.where(ok, den, 1.0)
        return torch.where(ok, t, 0.5).clamp(0.0, _ONE_MINUS_EPS)

    @staticmethod
    def _uniform_dirs(xi1: Tensor, xi2: Tensor) -> Tensor:
        """The uniform-sphere fallback's directions [..., 3]."""
        z = 1.0 - 2.0 * xi1
        s2 = 1.0 - z * z
        r = torch.where(s2 > 0, torch.sqrt(s2), 0.0)  # safe_sqrt's values, no gradient needed
        phi = TWO_PI * xi2
        return torch.stack((r * torch.cos(phi), r * torch.sin(phi), z), dim=-1)

    @property
    def row_integral(self) -> Tensor:
        """[H+1] float32: ∫∫ over cell row r of the bilinear density (computed when asked)."""
        return (self._row_sum * (0.25 / (self.H * self.W))).to(torch.float32)  # corner mean × area

    @property
    def integral(self) -> Tensor:
        """[] float32: Σ_r row_integral_r."""
        return (self._row_sum.sum() * (0.25 / (self.H * self.W))).to(torch.float32)

    @property
    def cell_table(self) -> Tensor:
        """[(H+1)·W, 5] float32: per cell (row r, column c, at r·W + c) its four corner weights
        g00, g01, g10, g11 (``node_weight`` at rows r, r+1 and columns c, c+1 mod W) and its
        probability (marginal × conditional mass): what ``pdf`` and ``sample`` gather, and what the
        native kernels read (irgspp/env_sampling.h)."""
        return self._cells

    @property
    def uniform_flag(self) -> Tensor:
        """[] bool on the map's device: True when the map is black (sampling falls back to uniform
        directions). ``is_uniform`` is the same on the host (reading it may wait for the device)."""
        return self._uniform

    @property
    def is_uniform(self) -> bool:
        if self._uniform_host is None:
            self._uniform_host = bool(self._uniform)
        return self._uniform_host

    # ----- properties

    @property
    def H(self) -> int:
        return self.envmap.H

    @property
    def W(self) -> int:
        return self.envmap.W

    @property
    def device(self) -> torch.device:
        return self.envmap.device

    def cell_probabilities(self) -> Tensor:
        """Probability of each cell [H+1, W] float64 (sums to 1; zeros for the uniform fallback)."""
        m = self.marginal_cdf.double()
        c = self.conditional_cdf.double()
        return (m[1:] - m[:-1])[:, None] * (c[:, 1:] - c[:, :-1])

    def texel_probabilities(self) -> Tensor:
        """Probability that a sample lands in each texel's footprint, [H, W] float64 (sums to 1).

        Exact integrals of the in-cell bilinear density over the four texel quarters a cell
        overlaps; for the uniform fallback the spherical-zone share (cos θ_top - cos θ_bottom) /
        (2W). For χ² tests and diagnostics.
        """
        h, w = self.H, self.W
        dev = self.device
        if self.is_uniform:
            edges = torch.arange(h + 1, device=dev, dtype=torch.float64) * (PI / h)
            zone = (torch.cos(edges[:-1]) - torch.cos(edges[1:])) / (2.0 * w)
            return zone[:, None].expand(h, w).clone()
        g = self.node_weight.double()
        g00, g01 = g[:-1], torch.roll(g[:-1], -1, dims=1)
        g10, g11 = g[1:], torch.roll(g[1:], -1, dims=1)
        mean = 0.25 * (g00 + g01 + g10 + g11)
        # ∫ over a half [0, 1/2] or [1/2, 1] of the hat (1 - x) or x: A[half][corner]
        A = ((0.375, 0.125), (0.125, 0.375))
        p_cell = self.cell_probabilities()
        out = torch.zeros(h * w, device=dev, dtype=torch.float64)
        rows = torch.arange(h + 1, device=dev)
        cols = torch.arange(w, device=dev)
        for th in (0, 1):
            # texel row of this v half: the zenith cell is all in row 0, the nadir cell in row H-1
            ti = torch.where(rows == 0, 0, torch.where(rows == h, h - 1, rows - 1 + th))
            for wh in (0, 1):
                val = A[th][0] * (A[wh][0] * g00 + A[wh][1] * g01) + A[th][1] * (
                    A[wh][0] * g10 + A[wh][1] * g11
                )
                q = torch.where(mean > 0, val / torch.where(mean > 0, mean, torch.ones_like(mean)), 0.25)
                tj = (cols + wh) % w
                idx = ti[:, None] * w + tj[None, :]
                out.index_add_(0, idx.reshape(-1), (p_cell * q).reshape(-1))
        return out.reshape(h, w)

    # ----- pdf and sampling

    def pdf(self, dirs: Tensor) -> Tensor:
        """Sampling density per unit solid angle of directions ``dirs``.

        dirs: [..., 3] float on the map's device (need not be unit). Returns [...] float32,
        finite and >= 0 (0 within ENV_MIN_SIN_THETA of a pole and for the zero vector).
        """
        _check_tensor(dirs, "dirs", 3)
        _check_device(dirs, self.marginal_cdf, "dirs")
        # Contiguous components: on the CPU, atan2 rounds differently for strided inputs.
        x, y, z = dirs.detach().float().movedim(-1, 0).contiguous().unbind(0)
        r2 = x * x + y * y
        norm = torch.sqrt(r2 + z * z)
        if self._uniform_host:
            return torch.where(norm > 0, INV_FOUR_PI, 0.0)
        h, w = self.H, self.W
        rxy = torch.sqrt(r2)
        # No pole guards: within ENV_MIN_SIN_THETA of a pole (and at 0) the pdf is 0 whatever u, v are.
        u, v = _uv_of(x, y, z, r2, rxy, poles=False)
        xs = u * w - 0.5
        xf = torch.floor(xs)
        fw = (xs - xf).clamp(0.0, 1.0)
        c = xf.long() % w
        ys = v * h - 0.5
        yf = torch.floor(ys)
        top = ys < 0
        r = torch.where(top, 0.0, (yf + 1).clamp(max=h)).long()
        t = torch.where(top, v * float(2 * h), torch.where(r == h, (ys - float(h - 1)) * 2.0, ys - yf))
        t = t.clamp(0.0, 1.0)
        g00, g01, g10, g11, p_cell = self._cells[r * w + c].unbind(-1)
        gw = 1.0 - fw
        val = (g00 * gw + g01 * fw) * (1.0 - t) + (g10 * gw + g11 * fw) * t
        mean = ((g00 + g01) + (g10 + g11)) * 0.25
        pos = mean > 0
        q = torch.where(pos, val / torch.where(pos, mean, 1.0), 1.0)
        pdf_uv = p_cell * q * float(h * w) / self._k["span"][r]
        sin_t = rxy / torch.where(norm > 0, norm, 1.0)
        ok = sin_t > ENV_MIN_SIN_THETA
        pdf = pdf_uv / (2.0 * PI * PI * torch.where(ok, sin_t, 1.0))
        pdf = torch.where(ok & (pdf >= MIN_PDF), pdf, 0.0)
        if self._uniform_host is None:
            pdf = torch.where(self._uniform, torch.where(norm > 0, INV_FOUR_PI, 0.0), pdf)
        return pdf

    def sample_dirs(self, u2: Tensor) -> Tensor:
        """The directions of ``sample`` alone (no pdf, no radiance): [..., 3] float32 unit."""
        _check_tensor(u2, "u2", 2)
        _check_device(u2, self.marginal_cdf, "u2")
        xi1, xi2 = u2.detach().float().clamp(0.0, _ONE_MINUS_EPS).unbind(-1)
        if self._uniform_host:
            return self._uniform_dirs(xi1, xi2)
        h, w = self.H, self.W
        r = (torch.searchsorted(self.marginal_cdf, xi1.contiguous(), right=True) - 1).clamp(0, h)
        m = self.marginal_cdf
        e1 = self._offset(xi1, m[r], m[r + 1])
        row = r * (w + 1)
        # Entries <= (r, ξ2) over all rows: the r·(W+1) of the rows above, then those of row r.
        cnt = torch.searchsorted(self._cond_keys, (r << 32) | _float_bits(xi2), right=True)
        c = (cnt - 1 - row).clamp(0, w - 1)
        cc = self.conditional_cdf.reshape(-1)
        base = row + c
        e2 = self._offset(xi2, cc[base], cc[base + 1])
        g00, g01, g10, g11, _ = self._cells[r * w + c].unbind(-1)
        t = self._lin(e1, g00 + g01, g10 + g11)
        fw = self._lin(e2, g00 * (1.0 - t) + g10 * t, g01 * (1.0 - t) + g11 * t)
        lo, span = self._k["lo_span"][r].unbind(-1)
        dirs = _dir_of((c.float() + 0.5 + fw) / w, (lo + t * span) / h)
        if self._uniform_host is None:
            dirs = torch.where(self._uniform, self._uniform_dirs(xi1, xi2), dirs)
        return dirs

    def sample(self, u2: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Draw directions from the density above.

        u2: [..., 2] float uniform numbers in [0, 1) on the map's device (clamped to
        [0, 1 - 2^-24]). Returns (dirs [..., 3] float32 unit, pdf [...] float32 per unit solid
        angle (== self.pdf(dirs)), radiance [..., 3] = envmap.lookup(dirs), differentiable
        w.r.t. envmap.data). A sample with pdf 0 is invalid: give it weight 0.
        """
        dirs = self.sample_dirs(u2)
        return dirs, self.pdf(dirs), self.envmap.lookup(dirs.to(self.envmap.dtype))


def _float_bits(x: Tensor) -> Tensor:
    """int64 keys of float32 values >= 0 (or -0) that order as the values: their bit patterns
    without the sign bit."""
    return x.view(torch.int32).to(torch.int64) & 0x7FFFFFFF


@functools.lru_cache(maxsize=16)
def _sampler_constants(h: int, w: int, device: str) -> dict[str, Tensor]:
    """Tables of an H×W sampler that do not depend on the map (made once per shape and device)."""
    f32, f64 = torch.float32, torch.float64
    with torch.inference_mode(False), torch.no_grad():
        dev = torch.device(device)
        i = torch.arange(h, device=dev)
        # sin θ of the texel rows, in float32 as env_sampling.h computes it.
        dth = torch.tensor(PI, dtype=f32, device=dev) / h
        sin_rows = torch.sin((i.float() + 0.5) * dth)
        r = torch.arange(h + 1, device=dev)
        pole = (r == 0) | (r == h)
        span = torch.where(pole, 0.5, 1.0).to(f32)  # v extent of cell row r in texel units
        lo = torch.where(r == 0, 0.0, torch.where(r == h, h - 0.5, r.float() - 0.5))
        return {
            "sin_rows": sin_rows,
            "span": span,
            "span64": span.to(f64),
            "lo_span": torch.stack((lo, span), dim=-1),
            "rows": r[:, None],
            "ramp_w": torch.arange(w + 1, device=dev, dtype=f64) / w,
            "ramp_h": torch.arange(h + 2, device=dev, dtype=f64) / (h + 1),
        }
