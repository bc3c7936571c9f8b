"""Lambert + GGX microfacet BRDF, metallic workflow, in a local frame z = normal.

Conventions (DESIGN.md): roughness r in [0, 1], α = max(r², MIN_GGX_ALPHA);
F0 = 0.04(1 - m) + albedo·m; diffuse = (1 - m)·albedo/π; specular = D F G2 / (4 cos θo cos θi)
with height-correlated Smith G2 and Schlick Fresnel F = F0 + (1 - F0)(1 - ωi·h)^5. ``eval``
returns f·|cos θi| (zero when either direction is below MIN_COS); pdfs are per unit solid angle.

The height-correlated G2/(4 cos θo cos θi) is evaluated as the "visibility"
0.5 / (cos θi Λ'(ωo) + cos θo Λ'(ωi)), Λ'(ω) = sqrt(cos²θ + α² sin²θ), which is finite at
grazing angles. Twin: ``csrc/include/irgspp/bsdf.h``.

``fixed_dirs`` + ``eval_bsdf_fixed_dirs``: the same f·cos for direction pairs that are constants
(Monte Carlo samples), the direction factors computed once without autograd and the gradient to
the materials in closed form (the estimators' path: far fewer dispatched ops than autograd).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from ..constants import DIELECTRIC_F0, INV_PI, MIN_COS, MIN_GGX_ALPHA, MIN_PDF
from ..numerics import luminance
from .sampling import (
    dot3,
    ggx_d,
    pdf_cosine,
    pdf_ggx_vndf,
    sample_cosine,
    sample_ggx_vndf,
    smith_lambda_term,
    unit_z_like,
)

__all__ = [
    "ggx_alpha",
    "base_reflectance",
    "fresnel_schlick",
    "schlick_weight",
    "smith_g1",
    "smith_g2",
    "eval_diffuse",
    "eval_specular",
    "eval_bsdf",
    "FixedDirs",
    "fixed_dirs",
    "eval_bsdf_fixed_dirs",
    "spec_probability",
    "pdf_bsdf",
    "sample_bsdf",
]


def ggx_alpha(roughness: Tensor) -> Tensor:
    """GGX α = roughness², clamped >= MIN_GGX_ALPHA; [...] -> [...]."""
    return torch.clamp(roughness * roughness, min=MIN_GGX_ALPHA)


def base_reflectance(albedo: Tensor, metallic: Tensor) -> Tensor:
    """F0 = 0.04(1 - m) + albedo·m; albedo [..., 3], metallic [...] -> [..., 3]."""
    m = metallic.unsqueeze(-1)
    return DIELECTRIC_F0 * (1.0 - m) + albedo * m


def schlick_weight(cos: Tensor) -> Tensor:
    """(1 - cos)^5 for cos clamped to [0, 1]; [...]."""
    c = 1.0 - torch.clamp(cos, 0.0, 1.0)
    c2 = c * c
    return c2 * c2 * c


def fresnel_schlick(f0: Tensor, cos: Tensor) -> Tensor:
    """Schlick's Fresnel F0 + (1 - F0)(1 - cos)^5; f0 [..., 3], cos [...] -> [..., 3]."""
    w = schlick_weight(cos).unsqueeze(-1)
    return f0 + (1.0 - f0) * w


def smith_g1(w: Tensor, alpha: Tensor) -> Tensor:
    """Smith masking G1(w) = 2 cos θ / (cos θ + Λ'(w)) for local w [..., 3]; 0 below the horizon."""
    z = w[..., 2]
    lam = smith_lambda_term(w, alpha)
    ok = z > 0
    return torch.where(ok, 2.0 * z / torch.where(ok, z + lam, torch.ones_like(z)), torch.zeros_like(z))


def smith_g2(wo: Tensor, wi: Tensor, alpha: Tensor) -> Tensor:
    """Height-correlated Smith G2 = 1 / (1 + Λ(wo) + Λ(wi)); 0 if either is below the horizon."""
    zo, zi = wo[..., 2], wi[..., 2]
    den = zi * smith_lambda_term(wo, alpha) + zo * smith_lambda_term(wi, alpha)
    ok = (zo > 0) & (zi > 0) & (den > 0)
    return torch.where(ok, 2.0 * zo * zi / torch.where(ok, den, torch.ones_like(den)), torch.zeros_like(den))


def _valid(wo: Tensor, wi: Tensor) -> Tensor:
    return (wo[..., 2] >= MIN_COS) & (wi[..., 2] >= MIN_COS)


def eval_diffuse(wo: Tensor, wi: Tensor, albedo: Tensor, metallic: Tensor) -> Tensor:
    """(1 - m)·albedo/π · cos θi; [..., 3]; 0 unless both cosines >= MIN_COS."""
    ok = _valid(wo, wi)
    kd = (1.0 - metallic).unsqueeze(-1) * albedo * INV_PI
    return torch.where(ok.unsqueeze(-1), kd * wi[..., 2:3], torch.zeros_like(kd * wi[..., 2:3]))


def eval_specular(wo: Tensor, wi: Tensor, f0: Tensor, alpha: Tensor) -> Tensor:
    """GGX specular D F G2 / (4 cos θo) (= f_spec · cos θi); f0 [..., 3], alpha [...] -> [..., 3].

    Uses h = normalize(wo + wi) and F = Schlick(F0, wi·h). Finite for α >= MIN_GGX_ALPHA.
    """
    hx = wo[..., 0] + wi[..., 0]
    hy = wo[..., 1] + wi[..., 1]
    hz = wo[..., 2] + wi[..., 2]
    hn2 = hx * hx + hy * hy + hz * hz
    ok = _valid(wo, wi) & (hn2 > 0)
    hinv = torch.rsqrt(torch.where(ok, hn2, torch.ones_like(hn2)))
    h = torch.stack((hx * hinv, hy * hinv, hz * hinv), dim=-1)
    # Invalid pairs get a harmless h = +z: an unnormalised tiny h would make D's denominator
    # underflow and turn the masked-out branch's gradient into NaN.
    h = torch.where(ok.unsqueeze(-1), h, unit_z_like(h))
    d = ggx_d(h, alpha)
    zo, zi = wo[..., 2], wi[..., 2]
    den = zi * smith_lambda_term(wo, alpha) + zo * smith_lambda_term(wi, alpha)
    ok = ok & (den > 0)
    vis = 0.5 / torch.where(ok, den, torch.ones_like(den))
    f = fresnel_schlick(f0, dot3(wi, h))
    scal = torch.where(ok, d * vis * zi, torch.zeros_like(d))
    return f * scal.unsqueeze(-1)


@dataclass
class FixedDirs:
    """What f·cos needs of a batch of (wo, wi) pairs and the GGX α besides the other materials,
    computed once without autograd (``fixed_dirs``) and shared by the GGX pdf of the samples.

    zd [...]: cos θi where both cosines >= MIN_COS, else 0 (the diffuse factor); scal [...]:
    D·vis·cos θi (0 where invalid); w [...]: Schlick weight (1 - wi·h)^5; dscal [...] or None:
    d scal / d α; pdf_ggx [...] or None: pdf_ggx_vndf(wo, wi, α).
    """

    zd: Tensor
    scal: Tensor
    w: Tensor
    dscal: Tensor | None
    pdf_ggx: Tensor | None


def fixed_dirs(wo: Tensor, wi: Tensor, alpha: Tensor, with_grad: bool, with_pdf: bool = False) -> FixedDirs:
    """The direction factors of eval_diffuse / eval_specular (and pdf_ggx_vndf) for local unit
    wo, wi [..., 3] and alpha [...] (already clamped; broadcasting), no autograd. The same float32
    operations as those functions, so eval_bsdf_fixed_dirs and the pdf equal them."""
    with torch.no_grad():
        zo, zi = wo[..., 2], wi[..., 2]
        valid = (zo >= MIN_COS) & (zi >= MIN_COS)  # _valid
        hv = wo + wi
        hn2 = dot3(hv, hv)
        ok = valid & (hn2 > 0)
        hinv = torch.rsqrt(torch.where(ok, hn2, 1.0))
        h = torch.where(ok.unsqueeze(-1), hv * hinv.unsqueeze(-1), unit_z_like(hv))  # see eval_specular
        # ggx_d and smith_lambda_term, spelled out to keep their intermediates for the derivative.
        a2 = alpha * alpha
        hh = h * h
        mz, mz2 = h[..., 2], hh[..., 2]
        s2h = hh[..., 0] + hh[..., 1]
        den_d = a2 * mz2 + s2h
        okd = (mz > 0) & (den_d > 0)
        den_d = torch.where(okd, den_d, 1.0)
        d = torch.where(okd, a2 * INV_PI / (den_d * den_d), 0.0)
        wo2, wi2 = wo * wo, wi * wi
        s2o, s2i = wo2[..., 0] + wo2[..., 1], wi2[..., 0] + wi2[..., 1]
        qo, qi = wo2[..., 2] + a2 * s2o, wi2[..., 2] + a2 * s2i
        lo = torch.where(qo > 0, torch.sqrt(qo), 0.0)
        li = torch.where(qi > 0, torch.sqrt(qi), 0.0)
        den = zi * lo + zo * li
        okv = ok & (den > 0)
        vis = 0.5 / torch.where(okv, den, 1.0)
        scal = torch.where(okv, d * vis * zi, 0.0)
        pdf = None
        if with_pdf:
            # pdf_ggx_vndf: its half vector equals this one wherever both cosines are valid.
            okp = ok & (dot3(wo, h) > 0)
            pdf = d / (2.0 * torch.where(okp, zo + lo, 1.0))
            pdf = torch.where(okp & (pdf >= MIN_PDF), pdf, 0.0)
        dscal = None
        if with_grad:
            # d/d(α²): D' = (s2h - α² mz²) / (π den_d³); Λ' = s2 / (2Λ); vis' = -vis (zi Λo' + zo Λi') / den.
            dd = torch.where(okd, (s2h - a2 * mz2) * INV_PI / (den_d * den_d * den_d), 0.0)
            dlo = s2o / torch.where(qo > 0, 2.0 * lo, math.inf)
            dli = s2i / torch.where(qi > 0, 2.0 * li, math.inf)
            dvis = vis * (zi * dlo + zo * dli) / torch.where(okv, den, 1.0)
            dscal = torch.where(okv, (dd * vis - d * dvis) * zi * (2.0 * alpha), 0.0)
        return FixedDirs(torch.where(valid, zi, 0.0), scal, schlick_weight(dot3(wi, h)), dscal, pdf)


class _FixedDirsBsdf(torch.autograd.Function):
    """f·cos from FixedDirs with the materials' gradient in closed form: autograd through
    eval_diffuse + eval_specular records ~40 elementwise nodes (~100 backward ops with their
    broadcast reductions); this backward takes about 25."""

    @staticmethod
    def forward(ctx, albedo, roughness, metallic, zd, scal, w, dscal, diffuse: bool, specular: bool):
        m = metallic.unsqueeze(-1)
        f0 = base_reflectance(albedo, metallic)
        out = None
        if diffuse:
            # eval_diffuse's values: where(valid, kd · cos θi, 0), kd = (1 - m) albedo / π.
            out = (1.0 - m) * albedo * INV_PI * zd.unsqueeze(-1)
        if specular:
            # eval_specular's: (f0 + (1 - f0) w) scal.
            spec = (f0 + (1.0 - f0) * w.unsqueeze(-1)) * scal.unsqueeze(-1)
            out = spec if out is None else out + spec
        ctx.flags = (diffuse, specular)
        ctx.save_for_backward(albedo, roughness, metallic, f0, zd, scal, w, dscal)
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g):
        albedo, roughness, metallic, f0, zd, scal, w, dscal = ctx.saved_tensors
        diffuse, specular = ctx.flags
        need_a, need_r, need_m = ctx.needs_input_grad[:3]
        m = metallic.unsqueeze(-1)
        ga = gm = gr = None
        if diffuse:
            gz = g * zd.unsqueeze(-1)  # d out / d kd
            ga = gz * ((1.0 - m) * INV_PI)
            gm = (gz * albedo).sum(-1) * -INV_PI
        if specular:
            gf = g * ((1.0 - w) * scal).unsqueeze(-1)  # d out / d f0, f0 = 0.04 (1 - m) + albedo m
            ga = gf * m if ga is None else ga + gf * m
            gfm = (gf * (albedo - DIELECTRIC_F0)).sum(-1)
            gm = gfm if gm is None else gm + gfm
            if need_r and dscal is not None:
                gal = (g * (f0 + (1.0 - f0) * w.unsqueeze(-1))).sum(-1) * dscal
                # alpha = max(r², MIN_GGX_ALPHA): d alpha / d r = 2r at and above the clamp.
                gr = torch.where(roughness * roughness >= MIN_GGX_ALPHA, gal * (2.0 * roughness), 0.0)
        # zd, scal, w, dscal: constants of the directions; diffuse, specular: flags.
        return (
            ga.sum_to_size(albedo.shape) if need_a and ga is not None else None,
            gr.sum_to_size(roughness.shape) if gr is not None else None,
            gm.sum_to_size(metallic.shape) if need_m and gm is not None else None,
            *(None,) * 6,
        )


def eval_bsdf_fixed_dirs(
    dirs: FixedDirs, albedo: Tensor, roughness: Tensor, metallic: Tensor, lobes: str = "all"
) -> Tensor:
    """eval_bsdf (lobes "all"), eval_diffuse ("diffuse") or eval_specular ("specular") at the
    direction pairs of ``dirs`` (from ``fixed_dirs`` with alpha = ggx_alpha(roughness)), with a
    closed-form backward to the materials (the directions get no gradient).

    albedo [..., 3]; roughness, metallic [...]; broadcasting with the direction batch. Returns
    [..., 3]: the same float32 operations as eval_diffuse + eval_specular (equal values);
    gradients w.r.t. albedo, roughness (needs dirs.dscal), metallic equal autograd's through
    them up to rounding (tests/test_bsdf.py).
    """
    if lobes not in ("all", "diffuse", "specular"):
        raise ValueError(f"lobes must be 'all', 'diffuse' or 'specular', got {lobes!r}")
    if roughness.requires_grad and lobes != "diffuse" and dirs.dscal is None:
        raise ValueError("roughness requires grad: build dirs with fixed_dirs(..., with_grad=True)")
    return _FixedDirsBsdf.apply(
        albedo,
        roughness,
        metallic,
        dirs.zd,
        dirs.scal,
        dirs.w,
        dirs.dscal,
        lobes != "specular",
        lobes != "diffuse",
    )


def eval_bsdf(wo: Tensor, wi: Tensor, albedo: Tensor, roughness: Tensor, metallic: Tensor) -> Tensor:
    """f(wo, wi)·|cos θi| for unit local directions (z = normal); diffuse + specular.

    wo, wi: [..., 3]; albedo [..., 3]; roughness, metallic [...] (all broadcast together).
    Returns [..., 3] in the inputs' dtype; zero when wo.z or wi.z < MIN_COS. Differentiable
    w.r.t. the materials (and directions), with finite gradients at every clamp.
    """
    alpha = ggx_alpha(roughness)
    f0 = base_reflectance(albedo, metallic)
    return eval_diffuse(wo, wi, albedo, metallic) + eval_specular(wo, wi, f0, alpha)


def spec_probability(wo: Tensor, albedo: Tensor, metallic: Tensor) -> Tensor:
    """Probability of choosing the GGX lobe in ``sample_bsdf``: lum(F(cos θo)) / (lum(F) + lum(kd)),
    kd = (1 - m)·albedo; 0.5 when both are 0. [...]."""
    f = fresnel_schlick(base_reflectance(albedo, metallic), wo[..., 2])
    ls = luminance(f)
    ld = luminance((1.0 - metallic).unsqueeze(-1) * albedo)
    tot = ls + ld
    return torch.where(
        tot > 0, ls / torch.where(tot > 0, tot, torch.ones_like(tot)), torch.full_like(tot, 0.5)
    )


def pdf_bsdf(wo: Tensor, wi: Tensor, albedo: Tensor, roughness: Tensor, metallic: Tensor) -> Tensor:
    """pdf of sample_bsdf: p_s·pdf_ggx_vndf + (1 - p_s)·pdf_cosine; [...]."""
    ps = spec_probability(wo, albedo, metallic)
    alpha = ggx_alpha(roughness)
    p = ps * pdf_ggx_vndf(wo, wi, alpha) + (1.0 - ps) * pdf_cosine(wi)
    return torch.where(_valid(wo, wi) & (p >= MIN_PDF), p, torch.zeros_like(p))


def sample_bsdf(
    wo: Tensor, albedo: Tensor, roughness: Tensor, metallic: Tensor, u: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """One-sample BSDF sampling (lobe chosen with spec_probability, then cosine or GGX VNDF).

    wo: [..., 3] local; u: [..., 3] uniforms (u[..., 0] picks the lobe, u[..., 1:] the direction).
    Returns (wi [..., 3], pdf [...] = pdf_bsdf(wo, wi), weight [..., 3] = eval/pdf, 0 if invalid).
    """
    alpha = ggx_alpha(roughness)
    ps = spec_probability(wo, albedo, metallic)
    wc, _ = sample_cosine(u[..., 1:])
    wg, _ = sample_ggx_vndf(wo, alpha, u[..., 1:])
    wi = torch.where((u[..., 0] < ps).unsqueeze(-1), wg, wc)
    pdf = pdf_bsdf(wo, wi, albedo, roughness, metallic)
    val = eval_bsdf(wo, wi, albedo, roughness, metallic)
    ok = (pdf > 0).unsqueeze(-1)
    weight = torch.where(
        ok, val / torch.where(ok, pdf.unsqueeze(-1), torch.ones_like(val)), torch.zeros_like(val)
    )
    return wi, pdf, weight
