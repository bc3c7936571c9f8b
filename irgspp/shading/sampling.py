"""Direction samplers with exact pdfs (per unit solid angle), in a local frame z = normal.

Twins of ``csrc/include/irgspp/sampling.h``: the same formulas in the same order of float32
operations, so that the torch and native paths agree per sample to float32 rounding. Every
sampler takes uniform numbers ``u`` [..., 2] in [0, 1) (from ``rng.uniform``), returns unit
directions and the pdf of the returned direction; an invalid sample has pdf 0 (never NaN).

- ``frame_from_normal``: branchless orthonormal basis (Duff et al. 2017, "Building an
  Orthonormal Basis, Revisited").
- ``sample_cosine``: cosine-weighted hemisphere (Malley's method, polar mapping), pdf cos θ/π.
- ``sample_ggx_vndf``: GGX distribution of visible normals (Heitz 2018, "Sampling the GGX
  Distribution of Visible Normals"), reflected about the sampled microfacet normal; pdf
  D_v(m)/(4 ωo·m) = G1(ωo) D(m) / (4 cos θo) = D(m) / (2 (cos θo + Λ'(ωo))) with
  Λ'(ω) = sqrt(cos²θ + α² sin²θ) (no division by cos θo).
- ``sample_uniform_hemisphere`` / ``stratified_uniform_hemisphere``: the IRGS-style baseline.
"""

from __future__ import annotations

import functools

import torch
from torch import Tensor

from ..constants import INV_PI, INV_TWO_PI, MIN_COS, MIN_PDF, TWO_PI
from ..numerics import safe_sqrt

__all__ = [
    "frame_from_normal",
    "to_local",
    "to_world",
    "dot3",
    "unit_z_like",
    "sample_cosine",
    "cosine_dir",
    "pdf_cosine",
    "sample_ggx_vndf_normal",
    "sample_ggx_vndf",
    "ggx_vndf_dir",
    "pdf_ggx_vndf",
    "ggx_d",
    "smith_lambda_term",
    "reflect",
    "sample_uniform_hemisphere",
    "pdf_uniform_hemisphere",
    "stratified_uniform_hemisphere",
    "strata_grid",
]


@functools.lru_cache(maxsize=16)
def _unit_z_on(device: str, dtype: torch.dtype) -> Tensor:
    with torch.inference_mode(False):
        return torch.tensor([0.0, 0.0, 1.0], dtype=dtype, device=device)


def unit_z_like(x: Tensor) -> Tensor:
    """The +z axis [3] in x's dtype on x's device, made once per device and dtype: the fallback
    direction of guarded normalisations, without a host-to-device copy per call."""
    return _unit_z_on(str(x.device), x.dtype)


def dot3(a: Tensor, b: Tensor) -> Tensor:
    """a·b over the last axis (size 3), summed x, y, z left to right as in vec.h's dot."""
    p = a * b
    return p[..., 0] + p[..., 1] + p[..., 2]


def _sqrt0(x: Tensor) -> Tensor:
    """safe_sqrt's values (sqrt of x > 0, else 0); without autograd in two fewer ops."""
    if x.requires_grad:
        return safe_sqrt(x)
    return torch.where(x > 0, torch.sqrt(x), 0.0)


def _stack(x: Tensor, y: Tensor, z: Tensor) -> Tensor:
    return torch.stack(torch.broadcast_tensors(x, y, z), dim=-1)


def frame_from_normal(n: Tensor) -> tuple[Tensor, Tensor]:
    """Tangent t and bitangent b with (t, b, n) right-handed orthonormal, for unit n [..., 3].

    Duff et al.'s branchless basis; the sign is +1 for n.z >= 0 (also for n.z = -0.0), as in
    sampling.h. Returns (t, b), each [..., 3] in n's dtype; continuous except across n.z = 0.
    """
    x, y, z = n.unbind(-1)
    sign = torch.where(z >= 0, torch.ones_like(z), -torch.ones_like(z))
    a = -1.0 / (sign + z)
    bb = x * y * a
    t = _stack(1.0 + sign * x * x * a, sign * bb, -sign * x)
    b = _stack(bb, sign + y * y * a, -y)
    return t, b


def to_local(v: Tensor, t: Tensor, b: Tensor, n: Tensor) -> Tensor:
    """World vector(s) v [..., 3] into the frame (t, b, n) (broadcasting)."""
    return _stack(dot3(v, t), dot3(v, b), dot3(v, n))


def to_world(v: Tensor, t: Tensor, b: Tensor, n: Tensor) -> Tensor:
    """Local vector(s) v [..., 3] (z along n) into world space: t·x + b·y + n·z."""
    x, y, z = v[..., 0:1], v[..., 1:2], v[..., 2:3]
    return t * x + b * y + n * z


def reflect(wo: Tensor, m: Tensor) -> Tensor:
    """Mirror of wo about the unit normal m: 2(wo·m)m - wo; [..., 3]."""
    return (2.0 * dot3(wo, m)).unsqueeze(-1) * m - wo


# --------------------------------------------------------------------------- cosine


def sample_cosine(u: Tensor) -> tuple[Tensor, Tensor]:
    """Cosine-weighted hemisphere sample around +z. u: [..., 2] in [0, 1).

    Returns (wi [..., 3] unit, pdf [...] = cos θ/π, 0 when cos θ < MIN_COS).
    """
    wi = cosine_dir(u)
    return wi, pdf_cosine(wi)


def cosine_dir(u: Tensor) -> Tensor:
    """The direction of ``sample_cosine`` alone (no pdf), [..., 3]."""
    r = torch.sqrt(u[..., 0])
    phi = TWO_PI * u[..., 1]
    z = _sqrt0(1.0 - u[..., 0])
    return _stack(r * torch.cos(phi), r * torch.sin(phi), z)


def pdf_cosine(wi: Tensor) -> Tensor:
    """pdf of sample_cosine at local direction wi [..., 3]: cos θ/π, 0 below MIN_COS."""
    z = wi[..., 2]
    return torch.where(z >= MIN_COS, z * INV_PI, torch.zeros_like(z))


# --------------------------------------------------------------------------- GGX


def ggx_d(m: Tensor, alpha: Tensor) -> Tensor:
    """Isotropic GGX NDF D(m) for a unit local microfacet normal m [..., 3], alpha [...].

    Written as α² / (π (α² cos²θ + sin²θ)²) with sin²θ = x² + y², which keeps full float32
    precision at α ~ 1e-4 where the textbook (cos²θ (α² - 1) + 1) cancels catastrophically.
    0 for m.z <= 0.
    """
    a2 = alpha * alpha
    mz = m[..., 2]
    s2 = m[..., 0] * m[..., 0] + m[..., 1] * m[..., 1]
    den = a2 * (mz * mz) + s2
    ok = (mz > 0) & (den > 0)
    den = torch.where(ok, den, torch.ones_like(den))
    return torch.where(ok, a2 * INV_PI / (den * den), torch.zeros_like(den))


def smith_lambda_term(w: Tensor, alpha: Tensor) -> Tensor:
    """Λ'(w) = sqrt(cos²θ + α² sin²θ) = |cos θ| (1 + 2Λ(w)); [...]. Smith G1 = 2 cosθ/(cosθ + Λ')."""
    a2 = alpha * alpha
    s2 = w[..., 0] * w[..., 0] + w[..., 1] * w[..., 1]
    return _sqrt0(w[..., 2] * w[..., 2] + a2 * s2)


def sample_ggx_vndf_normal(wo: Tensor, alpha: Tensor, u: Tensor) -> Tensor:
    """Visible microfacet normal m [..., 3] for local view wo [..., 3] (wo.z > 0), alpha [...].

    Heitz 2018, Listing 1, for isotropic α. u: [..., 2] in [0, 1).
    """
    ax = alpha * wo[..., 0]
    ay = alpha * wo[..., 1]
    vz = wo[..., 2]
    vn2 = ax * ax + ay * ay + vz * vz
    vinv = torch.rsqrt(torch.where(vn2 > 0, vn2, torch.ones_like(vn2)))
    vx, vy, vz = ax * vinv, ay * vinv, vz * vinv
    lensq = vx * vx + vy * vy
    has = lensq > 0
    linv = torch.rsqrt(torch.where(has, lensq, torch.ones_like(lensq)))
    t1x = torch.where(has, -vy * linv, torch.ones_like(vx))
    t1y = torch.where(has, vx * linv, torch.zeros_like(vx))
    # T2 = cross(V, T1) with T1.z = 0.
    t2x = -vz * t1y
    t2y = vz * t1x
    t2z = vx * t1y - vy * t1x
    r = torch.sqrt(u[..., 0])
    phi = TWO_PI * u[..., 1]
    p1 = r * torch.cos(phi)
    p2 = r * torch.sin(phi)
    s = 0.5 * (1.0 + vz)
    p2 = (1.0 - s) * _sqrt0(1.0 - p1 * p1) + s * p2
    pz = _sqrt0(1.0 - p1 * p1 - p2 * p2)
    nx = p1 * t1x + p2 * t2x + pz * vx
    ny = p1 * t1y + p2 * t2y + pz * vy
    nz = p2 * t2z + pz * vz
    mx = alpha * nx
    my = alpha * ny
    mz = torch.clamp(nz, min=0.0)
    mn2 = mx * mx + my * my + mz * mz
    minv = torch.rsqrt(torch.where(mn2 > 0, mn2, torch.ones_like(mn2)))
    ok = mn2 > 0
    return _stack(
        torch.where(ok, mx * minv, torch.zeros_like(mx)),
        torch.where(ok, my * minv, torch.zeros_like(my)),
        torch.where(ok, mz * minv, torch.ones_like(mz)),
    )


def pdf_ggx_vndf(wo: Tensor, wi: Tensor, alpha: Tensor) -> Tensor:
    """pdf per solid angle of sample_ggx_vndf producing local wi from local wo; [...].

    D_v(h)/(4 wo·h) = D(h) / (2 (wo.z + Λ'(wo))), h = normalize(wo + wi); 0 when wo.z or wi.z
    < MIN_COS, wo·h <= 0, or the pdf is below MIN_PDF.
    """
    hx = wo[..., 0] + wi[..., 0]
    hy = wo[..., 1] + wi[..., 1]
    hz = wo[..., 2] + wi[..., 2]
    hn2 = hx * hx + hy * hy + hz * hz
    okh = hn2 > 0
    hinv = torch.rsqrt(torch.where(okh, hn2, torch.ones_like(hn2)))
    h = _stack(hx * hinv, hy * hinv, hz * hinv)
    h = torch.where(okh.unsqueeze(-1), h, unit_z_like(h))
    d = ggx_d(h, alpha)
    lam = smith_lambda_term(wo, alpha)
    ok = okh & (wo[..., 2] >= MIN_COS) & (wi[..., 2] >= MIN_COS) & (dot3(wo, h) > 0)
    pdf = d / (2.0 * torch.where(ok, wo[..., 2] + lam, torch.ones_like(lam)))
    return torch.where(ok & (pdf >= MIN_PDF), pdf, torch.zeros_like(pdf))


def sample_ggx_vndf(wo: Tensor, alpha: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
    """Reflect wo about a GGX visible normal: (wi [..., 3], pdf [...] = pdf_ggx_vndf(wo, wi)).

    wo: [..., 3] local unit view direction; alpha: [...] (already clamped); u: [..., 2].
    Samples below the horizon (or wo.z < MIN_COS) get pdf 0.
    """
    wi = ggx_vndf_dir(wo, alpha, u)
    return wi, pdf_ggx_vndf(wo, wi, alpha)


def ggx_vndf_dir(wo: Tensor, alpha: Tensor, u: Tensor) -> Tensor:
    """The direction of ``sample_ggx_vndf`` alone (no pdf), [..., 3]."""
    m = sample_ggx_vndf_normal(wo, alpha, u)
    # Below the horizon the visible-normal construction is ill-conditioned (and every sample is
    # invalid anyway): mirror about +z instead, a direction below the horizon with pdf 0, so the
    # torch and native paths agree exactly. (The mirror is about m = +z: only its z is set.)
    up = wo[..., 2:3] >= MIN_COS
    m = torch.where(up, m, unit_z_like(m))
    return reflect(wo, m)


# --------------------------------------------------------------------------- uniform / stratified


def sample_uniform_hemisphere(u: Tensor) -> tuple[Tensor, Tensor]:
    """Uniform hemisphere around +z: cos θ = u0, φ = 2π u1; (wi [..., 3], pdf [...] = 1/(2π))."""
    z = u[..., 0]
    r = _sqrt0(1.0 - z * z)
    phi = TWO_PI * u[..., 1]
    wi = _stack(r * torch.cos(phi), r * torch.sin(phi), z)
    return wi, pdf_uniform_hemisphere(wi)


def pdf_uniform_hemisphere(wi: Tensor) -> Tensor:
    """1/(2π) for wi.z >= MIN_COS, else 0; [...]."""
    z = wi[..., 2]
    return torch.where(z >= MIN_COS, torch.full_like(z, INV_TWO_PI), torch.zeros_like(z))


def strata_grid(n: int) -> tuple[int, int]:
    """(n_theta, n_phi) with n_theta · n_phi = n, n_theta the largest divisor of n <= sqrt(n)."""
    if not isinstance(n, int) or n < 1:
        raise ValueError(f"n must be an integer >= 1, got {n!r}")
    a = int(n**0.5)
    while n % a:
        a -= 1
    return a, n // a


def stratified_uniform_hemisphere(sample: Tensor, n: int, u: Tensor) -> tuple[Tensor, Tensor]:
    """Stratified uniform hemisphere (IRGS-style baseline): sample index s of n in a
    (n_theta × n_phi) grid over (cos θ, φ), jittered by u.

    sample: integer tensor of sample indices in [0, n) broadcasting with u[..., 0]; u: [..., 2].
    Returns (wi [..., 3], pdf [...] = 1/(2π)); the strata cover the hemisphere once per n samples.
    """
    nt, nphi = strata_grid(n)
    it = (sample // nphi).to(u.dtype)
    ip = (sample % nphi).to(u.dtype)
    uu = torch.stack(torch.broadcast_tensors((it + u[..., 0]) / nt, (ip + u[..., 1]) / nphi), dim=-1)
    return sample_uniform_hemisphere(uu)
