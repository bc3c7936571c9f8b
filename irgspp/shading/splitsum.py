"""Split-sum shading (Karis 2013): FG table, GGX-prefiltered environment chain, irradiance.

- ``fg_table``: (scale A, bias B) with ∫ f_spec cos dωi = F0·A + B for our GGX BRDF (Schlick
  Fresnel, height-correlated Smith), computed here by our own integration: VNDF importance
  sampling of ``bsdf.eval_specular`` / ``sampling.pdf_ggx_vndf`` in float64 over a deterministic
  Fibonacci lattice (no downloaded LUT). Grid: μ = cos θo at cell centres (i + 0.5)/N,
  roughness at nodes j/(N - 1); ``fg_lookup`` interpolates bilinearly (clamped).
- ``PrefilteredEnv``: level k holds L filtered by the GGX lobe of roughness r_k = k/(L - 1)
  under the split-sum assumption n = v = R: weight D(h)·max(0, R·l) dω_l, h = normalize(R + l),
  normalised per output texel. Level 0 is the map itself (mirror). Level k's lat-long resolution
  is chosen from the lobe width (≈ π / (2α_k) rows, clamped to [min_height, max_height]) so the
  dense weight matrices stay small. Everything is a differentiable function of ``envmap.data``
  (weights are constants, cached per resolution), so stage 1 can learn the map through it.
- Diffuse irradiance map E(n) = (1/π) ∫ L(l) max(0, n·l) dω_l (a Lambertian albedo-1 surface).
"""

from __future__ import annotations

import functools
import math

import torch
from torch import Tensor

from ..constants import MIN_GGX_ALPHA
from ..envmap import _bilerp_rows, _uv_of
from ..numerics import safe_sqrt
from .bsdf import eval_specular
from .sampling import ggx_d, sample_ggx_vndf

__all__ = ["fg_table", "fg_lookup", "PrefilteredEnv", "shade_splitsum", "FG_TABLE_SIZE", "FG_TABLE_SAMPLES"]

# 32x32 cells: A and B vary smoothly (bilinear error < 1e-3 away from μ -> 0); 1024
# low-discrepancy samples per cell give an integration error ~1e-3 (the VNDF weight F G2/G1 <= 1;
# tests/test_bsdf.py compares A + B with brute-force quadrature to 4e-3).
FG_TABLE_SIZE = 32
FG_TABLE_SAMPLES = 1024
_GOLDEN_FRAC = (math.sqrt(5.0) - 1.0) / 2.0


def _fibonacci_lattice(n: int, dtype, device) -> Tensor:
    i = torch.arange(n, dtype=dtype, device=device)
    return torch.stack(((i + 0.5) / n, torch.frac(i * _GOLDEN_FRAC)), dim=-1)


@functools.lru_cache(maxsize=4)
def _fg_table_cpu(size: int, samples: int) -> Tensor:
    f64 = torch.float64
    mu = (torch.arange(size, dtype=f64) + 0.5) / size
    r = torch.arange(size, dtype=f64) / (size - 1)
    alpha = torch.clamp(r * r, min=MIN_GGX_ALPHA)
    wo = torch.stack((torch.sqrt(1.0 - mu * mu), torch.zeros_like(mu), mu), dim=-1)  # [M,3]
    u = _fibonacci_lattice(samples, f64, "cpu")  # [S,2]
    # f0 = 0 gives the bias integrand, f0 = 1 gives A + B.
    f0 = torch.tensor([0.0, 1.0], dtype=f64)
    aE = alpha[:, None]  # [R,1]
    rows = []
    for k in range(size):  # one μ at a time keeps the working set ~ size·samples
        woE = wo[k].expand(size, samples, 3)
        wi, pdf = sample_ggx_vndf(woE, aE.expand(size, samples), u)
        val = eval_specular(woE, wi, f0, aE)  # [R,S,2]
        ok = (pdf > 0).unsqueeze(-1)
        w = torch.where(
            ok, val / torch.where(ok, pdf.unsqueeze(-1), torch.ones_like(val)), torch.zeros_like(val)
        )
        rows.append(w.mean(dim=1))
    est = torch.stack(rows)  # [M,R,2]
    bias = est[..., 0]
    scale = est[..., 1] - bias
    return torch.stack((scale, bias), dim=-1).contiguous()


def fg_table(
    size: int = FG_TABLE_SIZE, samples: int = FG_TABLE_SAMPLES, device=None, dtype=torch.float32
) -> Tensor:
    """The split-sum table [size(μ), size(r), 2] (scale A, bias B), cached (float64 build).

    Entry [i, j] is at μ = (i + 0.5)/size, roughness j/(size - 1).
    """
    if not (isinstance(size, int) and size >= 2 and isinstance(samples, int) and samples >= 1):
        raise ValueError(f"size must be an int >= 2 and samples an int >= 1, got {size!r}, {samples!r}")
    return _fg_table_cpu(size, samples).to(device=device, dtype=dtype)


def fg_lookup(mu: Tensor, roughness: Tensor, table: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Bilinear (A, B) at cos θo = mu [...] and roughness [...] (clamped to the table).

    Differentiable w.r.t. mu and roughness. Returns two [...] tensors in mu's dtype.
    """
    if table is None:
        table = fg_table(device=mu.device, dtype=mu.dtype)
    n_mu, n_r = table.shape[0], table.shape[1]
    mu, roughness = torch.broadcast_tensors(mu, roughness)
    x = (mu * n_mu - 0.5).clamp(0.0, n_mu - 1.0)
    y = (roughness * (n_r - 1)).clamp(0.0, n_r - 1.0)
    x0 = torch.floor(x).clamp(max=n_mu - 2)
    y0 = torch.floor(y).clamp(max=n_r - 2)
    fx = (x - x0).unsqueeze(-1)
    fy = (y - y0).unsqueeze(-1)
    i0, j0 = x0.long(), y0.long()
    t = table.to(mu.dtype)
    v = (t[i0, j0] * (1 - fx) + t[i0 + 1, j0] * fx) * (1 - fy) + (
        t[i0, j0 + 1] * (1 - fx) + t[i0 + 1, j0 + 1] * fx
    ) * fy
    return v[..., 0], v[..., 1]


def _texel_dirs_and_omega(h: int, w: int, dtype, device) -> tuple[Tensor, Tensor]:
    from ..envmap import EnvMap

    e = EnvMap(torch.zeros(h, w, 3, dtype=dtype, device=device))
    d = e.texel_directions().reshape(-1, 3)
    om = e.texel_solid_angle()[:, None].expand(h, w).reshape(-1)
    return d, om


@functools.lru_cache(maxsize=16)
def _ggx_filter_weights(h: int, alpha: float, device_str: str) -> Tensor:
    """[h*2h, h*2h] float32 row-stochastic weights of the GGX lobe (n = v = R) at this resolution."""
    f64 = torch.float64
    d, om = _texel_dirs_and_omega(h, 2 * h, f64, device_str)
    out = []
    a = torch.tensor(alpha, dtype=f64)
    for chunk in d.split(1024):
        cos_rl = chunk @ d.T  # [c, n]
        hv = chunk[:, None, :] + d[None, :, :]
        hn = hv / hv.norm(dim=-1, keepdim=True).clamp_min(1e-30)
        ch = (hn * chunk[:, None, :]).sum(-1).clamp(-1.0, 1.0)
        s2 = torch.linalg.cross(hn, chunk[:, None, :].expand_as(hn)).pow(2).sum(-1)
        m = torch.stack((torch.sqrt(s2), torch.zeros_like(s2), ch), dim=-1)
        wgt = ggx_d(m, a) * cos_rl.clamp_min(0.0) * om[None, :]
        # The own texel always counts, so a lobe narrower than a texel degrades to the identity.
        wgt = wgt + (cos_rl >= cos_rl.max(dim=1, keepdim=True).values) * 1e-30
        out.append(wgt / wgt.sum(dim=1, keepdim=True))
    return torch.cat(out).to(torch.float32)


@functools.lru_cache(maxsize=8)
def _irradiance_weights(h: int, h_src: int, device_str: str) -> Tensor:
    f64 = torch.float64
    d_out, _ = _texel_dirs_and_omega(h, 2 * h, f64, device_str)
    d_src, om = _texel_dirs_and_omega(h_src, 2 * h_src, f64, device_str)
    wgt = (d_out @ d_src.T).clamp_min(0.0) * om[None, :]
    # Normalised by the quadrature's own ∫ cos dω (π up to O(h²)) so a constant map is exact.
    return (wgt / wgt.sum(dim=1, keepdim=True)).to(torch.float32)


# Largest combined weight matrix PrefilteredEnv builds (floats; 2^25 = 128 MiB in float32): beyond
# it (large max_height) the levels are filtered one matmul each.
_MAX_COMBINED_WEIGHTS = 1 << 25


def _box_resample_matrix(h: int, h_src: int, device_str: str) -> Tensor:
    """[h*2h, h_src*2h_src] float64 dense form of EnvMap.resampled from h_src x 2h_src rows."""
    from ..envmap import _overlap_weights

    f64 = torch.float64
    av = _overlap_weights(h, h_src, True, device_str, f64)  # [h, h_src]
    au = _overlap_weights(2 * h, 2 * h_src, False, device_str, f64)  # [2h, 2h_src]
    return torch.einsum("ai,bj->abij", av, au).reshape(h * 2 * h, h_src * 2 * h_src)


@functools.lru_cache(maxsize=8)
def _combined_weights(
    heights: tuple[int, ...], alphas: tuple[float, ...], h_irr: int, h_c: int, device_str: str
) -> Tensor:
    """[rows, h_c*2h_c] float32: the GGX levels (heights, alphas) then the irradiance map, each
    as filter weights times the box resampling from the common h_c x 2h_c source. Exact (to
    rounding) because h_c's texel grid refines every level's: a box average over a coarse texel
    is the measure-weighted mean of the fine texels' box averages."""
    with torch.inference_mode(False), torch.no_grad():
        parts = []
        for h, a in zip(heights, alphas, strict=True):
            w = _ggx_filter_weights(h, a, device_str).double()
            parts.append(w if h == h_c else w @ _box_resample_matrix(h, h_c, device_str))
        w = _irradiance_weights(h_irr, 2 * h_irr, device_str).double()
        parts.append(w if 2 * h_irr == h_c else w @ _box_resample_matrix(2 * h_irr, h_c, device_str))
        return torch.cat(parts).to(torch.float32).contiguous()


class _ApplyWeights(torch.autograd.Function):
    """W @ x for constant weights W [R, S] and x [S, C], backward (gᵀW)ᵀ: torch's Wᵀ @ g for a
    skinny g takes a slow CPU path (43 ms vs 4 ms for a [3072, 2048] W on 2 cores)."""

    @staticmethod
    def forward(ctx, w, x):
        ctx.save_for_backward(w)
        return w @ x

    @staticmethod
    def backward(ctx, g):
        (w,) = ctx.saved_tensors
        return None, (g.t() @ w).t()


@functools.lru_cache(maxsize=8)
def _fg_table_on(device_str: str) -> Tensor:
    """fg_table() on a device, made once (a constant: no host copy per shading call)."""
    with torch.inference_mode(False), torch.no_grad():
        return fg_table(device=device_str, dtype=torch.float32).contiguous()


@functools.lru_cache(maxsize=16)
def _level_table(shapes: tuple[tuple[int, int], ...], device: str) -> Tensor:
    """[L, 3] int64 (H, W, offset of the level's first texel) of a packed mip chain."""
    offs, o = [], 0
    for h, w in shapes:
        offs.append(o)
        o += h * w
    with torch.inference_mode(False):
        return torch.tensor([(h, w, off) for (h, w), off in zip(shapes, offs, strict=True)], device=device)


class PrefilteredEnv:
    """GGX-prefiltered mip chain + diffuse irradiance of an EnvMap (differentiable in its data).

    envmap: EnvMap [H, W, 3] (W = 2H expected for the filtered levels; level 0 is used as is).
    levels: number of roughness levels L >= 2 (r_k = k/(L - 1)); min_height / max_height bound
    the filtered levels' rows; irradiance_height: rows of the irradiance map (source 2× that).
    Rebuild after the map changes (cheap: a few small matmuls; weights are cached).
    """

    def __init__(
        self, envmap, levels: int = 6, min_height: int = 8, max_height: int = 32, irradiance_height: int = 16
    ):
        from ..envmap import EnvMap

        if not isinstance(envmap, EnvMap):
            raise TypeError(f"envmap must be an EnvMap, got {type(envmap).__name__}")
        if not (isinstance(levels, int) and levels >= 2):
            raise ValueError(f"levels must be an int >= 2, got {levels!r}")
        if not (
            isinstance(min_height, int) and isinstance(max_height, int) and 2 <= min_height <= max_height
        ):
            raise ValueError(f"need 2 <= min_height <= max_height, got {min_height!r}, {max_height!r}")
        self.roughness_levels = [k / (levels - 1) for k in range(levels)]
        dev = str(envmap.device)
        srcs: dict[int, Tensor] = {}  # the map resampled once per level height (several share one)

        def source(h: int) -> Tensor:
            if h not in srcs:
                same = (envmap.H, envmap.W) == (h, 2 * h)  # resampling to its own grid is the identity
                srcs[h] = (envmap.data if same else envmap.resampled(h, 2 * h).data).reshape(-1, 3)
            return srcs[h]

        heights, alphas = [], []
        for r in self.roughness_levels[1:]:
            alpha = max(r * r, MIN_GGX_ALPHA)
            h = 2 ** round(math.log2(max(math.pi / (2.0 * alpha), 1.0)))
            heights.append(int(min(max(h, min_height), max_height)))
            alphas.append(float(alpha))
        h_irr, hs = irradiance_height, 2 * irradiance_height
        h_c = max(max(heights), hs)
        rows = sum(2 * h * h for h in heights) + 2 * h_irr * h_irr
        self.levels = [envmap]
        if all(h_c % h == 0 for h in (*heights, hs)) and rows * 2 * h_c * h_c <= _MAX_COMBINED_WEIGHTS:
            # Every filtered level and the irradiance map in one matmul from one resampled source
            # (the map's autograd graph: a few ops instead of a few per level).
            wgt = _combined_weights(tuple(heights), tuple(alphas), h_irr, h_c, dev).to(envmap.dtype)
            out = _ApplyWeights.apply(wgt, source(h_c))
            o = 0
            for h in heights:
                self.levels.append(EnvMap(out[o : o + 2 * h * h].reshape(h, 2 * h, 3)))
                o += 2 * h * h
            self.irradiance = EnvMap(out[o:].reshape(h_irr, 2 * h_irr, 3))
        else:
            for h, alpha in zip(heights, alphas, strict=True):
                wgt = _ggx_filter_weights(h, alpha, dev).to(envmap.dtype)
                self.levels.append(EnvMap(_ApplyWeights.apply(wgt, source(h)).reshape(h, 2 * h, 3)))
            wgt = _irradiance_weights(h_irr, hs, dev).to(envmap.dtype)
            self.irradiance = EnvMap(_ApplyWeights.apply(wgt, source(hs)).reshape(h_irr, 2 * h_irr, 3))
        # All levels in one flat texel table, for lookups that touch two levels per direction.
        self._packed = torch.cat([lv.data.reshape(-1, 3) for lv in self.levels])
        self._level_tab = _level_table(tuple((lv.H, lv.W) for lv in self.levels), dev)

    def lookup_specular(self, dirs: Tensor, roughness: Tensor) -> Tensor:
        """Prefiltered radiance in reflection directions dirs [..., 3] at roughness [...] -> [..., 3]
        (bilinear within a level, linear between the two nearest levels)."""
        n = len(self.levels)
        t = (roughness.clamp(0.0, 1.0) * (n - 1)).unsqueeze(-1)
        k0 = torch.floor(t).clamp(max=n - 2)
        f = t - k0
        k0 = k0.long().squeeze(-1)
        # Only the two levels each direction blends are looked up (EnvMap.lookup's arithmetic, the
        # level's size per direction): the same values as looking up every level.
        x, y, z = dirs.unbind(-1)
        r2 = x * x + y * y
        u, v = _uv_of(x, y, z, r2, safe_sqrt(r2))
        a = self._lookup_level(k0, u, v)
        b = self._lookup_level(k0 + 1, u, v)
        return a * (1 - f) + b * f

    def _lookup_level(self, k: Tensor, u: Tensor, v: Tensor) -> Tensor:
        """Bilinear lookup (EnvMap.lookup) of level k [...] at lat-long (u, v) [...] -> [..., 3]."""
        hwo = self._level_tab[k]  # [..., 3] int64: H, W, offset into _packed
        hl, wl, off = hwo.unbind(-1)
        h, w = hl.to(u.dtype), wl.to(u.dtype)
        x = u * w - 0.5
        y = torch.minimum((v * h - 0.5).clamp(min=0.0), h - 1.0)
        x0 = torch.floor(x)
        y0 = torch.minimum(torch.floor(y), h - 1)
        dt = self._packed.dtype
        fx = (x - x0).to(dt).unsqueeze(-1)
        fy = (y - y0).to(dt).unsqueeze(-1)
        j0 = x0.long() % wl
        j1 = (j0 + 1) % wl
        i0 = y0.long()
        r0 = off + i0 * wl
        r1 = off + torch.minimum(i0 + 1, hl - 1) * wl
        return _bilerp_rows(self._packed, r0, r1, j0, j1, fx, fy)

    def lookup_diffuse(self, normal: Tensor) -> Tensor:
        """Irradiance / π at unit normals [..., 3] -> [..., 3] (radiance of an albedo-1 Lambertian)."""
        return self.irradiance.lookup(normal)


class _SplitSumNative(torch.autograd.Function):
    """The fused op (csrc/splitsum): one kernel each way instead of ~150 torch ops forward."""

    @staticmethod
    def forward(ctx, normal, wo, albedo, roughness, metallic, fg, levels, level_shapes, irradiance):
        from .._native import native_op

        args = (normal, wo, albedo, roughness, metallic, fg, levels, level_shapes, irradiance)
        ctx.level_shapes = level_shapes
        ctx.save_for_backward(normal, wo, albedo, roughness, metallic, fg, levels, irradiance)
        return native_op("splitsum_shade", normal.device)(*args)

    @staticmethod
    def backward(ctx, g):
        from .._native import native_op

        normal, wo, albedo, roughness, metallic, fg, levels, irradiance = ctx.saved_tensors
        gn, ga, gr, gm, gl, gi = native_op("splitsum_shade_bwd", normal.device)(
            g.contiguous(), normal, wo, albedo, roughness, metallic, fg, levels, ctx.level_shapes, irradiance
        )
        return gn, None, ga, gr, gm, None, gl, None, gi


def shade_splitsum(
    normal: Tensor,
    wo: Tensor,
    albedo: Tensor,
    roughness: Tensor,
    metallic: Tensor,
    pre: PrefilteredEnv,
    backend: str = "reference",
) -> Tensor:
    """Split-sum outgoing radiance [..., 3]: (1 - m)·albedo·E(n) + Lpref(R, r)·(F0·A + B).

    normal, wo: [..., 3] unit world vectors (wo toward the viewer); albedo [..., 3]; roughness,
    metallic [...]. Differentiable w.r.t. materials and the env map behind ``pre``.

    backend: "reference" (torch ops, any float dtype, differentiable w.r.t. everything) or
    "native" (one C++/CUDA kernel forward, one backward: float32; the same values to float32
    rounding and the same gradients w.r.t. normal, materials and ``pre``'s levels and irradiance;
    ``wo`` must not require a gradient).
    """
    if backend == "native":
        return _shade_splitsum_native(normal, wo, albedo, roughness, metallic, pre)
    if backend != "reference":
        raise ValueError(f"backend: expected 'reference' or 'native', got {backend!r}")
    from .bsdf import base_reflectance

    mu = (normal * wo).sum(-1)
    refl = 2.0 * mu.unsqueeze(-1) * normal - wo
    a, b = fg_lookup(mu.clamp(0.0, 1.0), roughness)
    f0 = base_reflectance(albedo, metallic)
    spec = pre.lookup_specular(refl, roughness) * (f0 * a.unsqueeze(-1) + b.unsqueeze(-1))
    diff = (1.0 - metallic).unsqueeze(-1) * albedo * pre.lookup_diffuse(normal)
    out = diff + spec
    return torch.where((mu > 0).unsqueeze(-1), out, torch.zeros_like(out))


def _shade_splitsum_native(normal, wo, albedo, roughness, metallic, pre: PrefilteredEnv) -> Tensor:
    if not isinstance(pre, PrefilteredEnv):
        raise TypeError(f"pre must be a PrefilteredEnv, got {type(pre).__name__}")
    batch = normal.shape[:-1]
    for name, t, last in (
        ("normal", normal, 3),
        ("wo", wo, 3),
        ("albedo", albedo, 3),
        ("roughness", roughness, None),
        ("metallic", metallic, None),
    ):
        if not isinstance(t, Tensor):
            raise TypeError(f"{name} must be a tensor, got {type(t).__name__}")
        want = (*batch, last) if last else batch
        if tuple(t.shape) != tuple(want):
            raise ValueError(
                f"{name}: expected shape {list(want)} (normal is {list(normal.shape)}), got {list(t.shape)}"
            )
        if t.dtype != torch.float32:
            raise TypeError(f"{name}: the native backend takes float32 (the reference any), got {t.dtype}")
        if t.device != normal.device:
            raise ValueError(f"{name} is on {t.device}, normal on {normal.device}")
    if wo.requires_grad:
        raise ValueError("backend='native' gives no gradient w.r.t. wo; detach it or use backend='reference'")
    if pre._packed.device != normal.device or pre._packed.dtype != torch.float32:
        raise ValueError(
            f"pre's maps are {pre._packed.dtype} on {pre._packed.device}; the native backend needs float32 "
            f"on {normal.device}"
        )
    shapes = [v for lv in pre.levels for v in (lv.H, lv.W)]
    out = _SplitSumNative.apply(
        normal.reshape(-1, 3),
        wo.reshape(-1, 3),
        albedo.reshape(-1, 3),
        roughness.reshape(-1),
        metallic.reshape(-1),
        _fg_table_on(str(normal.device)),
        pre._packed.reshape(-1),
        shapes,
        pre.irradiance.data,
    )
    return out.reshape(*batch, 3)
