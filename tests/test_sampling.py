"""Samplers: frames, χ² of every sampler against its pdf, pdfs integrate to 1, sample -> pdf
consistency, stratification."""

import math

import pytest
import torch
from shading_helpers import cone_chi2

from irgspp.shading import rng
from irgspp.shading.bsdf import ggx_alpha
from irgspp.shading.sampling import (
    frame_from_normal,
    ggx_d,
    pdf_cosine,
    pdf_ggx_vndf,
    pdf_uniform_hemisphere,
    sample_cosine,
    sample_ggx_vndf,
    sample_uniform_hemisphere,
    strata_grid,
    stratified_uniform_hemisphere,
    to_local,
    to_world,
)

N = 200_000


def _u(n, seed=0):
    p = torch.arange(n)
    return torch.stack((rng.uniform(seed, p, 0, 0), rng.uniform(seed, p, 0, 1)), dim=-1)


def _hemi_grid(k=600, dtype=torch.float64):
    """Midpoint quadrature over the upper hemisphere in (cos θ, φ): directions [k,2k,3], dω."""
    c = (torch.arange(k, dtype=dtype) + 0.5) / k
    p = (torch.arange(2 * k, dtype=dtype) + 0.5) / (2 * k) * 2 * math.pi
    C, P = torch.meshgrid(c, p, indexing="ij")
    s = torch.sqrt(1 - C * C)
    return torch.stack((s * torch.cos(P), s * torch.sin(P), C), -1), (1.0 / k) * (math.pi / k)


def test_frame_orthonormal_right_handed():
    g = torch.Generator().manual_seed(0)
    n = torch.nn.functional.normalize(torch.randn(5000, 3, generator=g), dim=-1)
    n = torch.cat((n, torch.tensor([[0, 0, 1.0], [0, 0, -1.0], [1, 0, -0.0], [0, 1, 0.0], [0, 0.6, -0.8]])))
    t, b = frame_from_normal(n)
    one = torch.ones(len(n))
    for a, c in ((t, t), (b, b)):
        torch.testing.assert_close((a * c).sum(-1), one, atol=1e-5, rtol=0)
    for a, c in ((t, b), (t, n), (b, n)):
        torch.testing.assert_close((a * c).sum(-1), 0 * one, atol=1e-5, rtol=0)
    torch.testing.assert_close(torch.linalg.cross(t, b), n, atol=1e-5, rtol=0)
    v = torch.randn(len(n), 3, generator=g)
    torch.testing.assert_close(to_world(to_local(v, t, b, n), t, b, n), v, atol=1e-5, rtol=1e-5)
    assert torch.isfinite(t).all() and torch.isfinite(b).all()


def test_cosine_chi2_and_normalisation():
    wi, pdf = sample_cosine(_u(N))
    assert torch.isfinite(wi).all() and (pdf >= 0).all()
    torch.testing.assert_close(wi.norm(dim=-1), torch.ones(N), atol=1e-5, rtol=0)
    torch.testing.assert_close(pdf, pdf_cosine(wi))
    p, mass = cone_chi2(wi, pdf_cosine, [0, 0, 1], math.pi / 2)
    assert p > 1e-3, p
    assert mass == pytest.approx(1.0, abs=1e-3)


def test_uniform_and_stratified():
    wi, pdf = sample_uniform_hemisphere(_u(N))
    p, mass = cone_chi2(wi, pdf_uniform_hemisphere, [0, 0, 1], math.pi / 2)
    assert p > 1e-3 and mass == pytest.approx(1.0, abs=1e-3)
    assert strata_grid(8) == (2, 4) and strata_grid(16) == (4, 4) and strata_grid(7) == (1, 7)
    n = 32
    nt, nphi = strata_grid(n)
    s = torch.arange(n)
    u = _u(n * 500).reshape(500, n, 2)
    wi, pdf = stratified_uniform_hemisphere(s, n, u)
    # Each sample index stays in its stratum, and all strata are covered.
    it = torch.clamp((wi[..., 2] * nt).long(), max=nt - 1)
    ip = torch.clamp(
        ((torch.atan2(wi[..., 1], wi[..., 0]) % (2 * math.pi)) / (2 * math.pi) * nphi).long(), max=nphi - 1
    )
    assert torch.equal(it * nphi + ip, s.expand(500, n))
    p, _ = cone_chi2(wi.reshape(-1, 3), pdf_uniform_hemisphere, [0, 0, 1], math.pi / 2)
    assert p > 1e-3


def _chi2_cone(wo, alpha):
    """Bins around the mirror direction for a narrow lobe; for a wide one, the hemisphere around
    the normal, so that bin edges follow the horizon where the pdf is discontinuous."""
    theta = 60.0 * float(alpha) + 0.05
    room = math.pi / 2 - math.acos(float(wo[2]))  # mirror direction's height above the horizon
    if theta >= 3.0 * room and alpha > 0.01:
        return torch.tensor([0.0, 0.0, 1.0]), math.pi / 2
    return torch.tensor([-wo[0], -wo[1], wo[2]]), min(theta, 0.9 * room)


@pytest.mark.parametrize("rough", [0.05, 0.3, 0.6, 1.0])
@pytest.mark.parametrize("theta_o", [0.0, 0.7, 1.45])
def test_ggx_vndf_chi2(rough, theta_o):
    alpha = ggx_alpha(torch.tensor(rough, dtype=torch.float64))
    wo = torch.tensor([math.sin(theta_o), 0.0, math.cos(theta_o)], dtype=torch.float64)
    wi, pdf = sample_ggx_vndf(wo.expand(N, 3), alpha.expand(N), _u(N, seed=int(rough * 100)).double())
    assert torch.isfinite(wi).all() and torch.isfinite(pdf).all() and (pdf >= 0).all()
    torch.testing.assert_close(pdf, pdf_ggx_vndf(wo.expand(N, 3), wi, alpha.expand(N)))
    # Bin around the mirror direction, within a cone that holds the lobe.
    axis, theta_max = _chi2_cone(wo, alpha)
    p, mass = cone_chi2(wi, lambda w: pdf_ggx_vndf(wo.expand_as(w), w, alpha), axis, theta_max, valid=pdf > 0)
    assert p > 1e-3, (p, mass)


@pytest.mark.parametrize("rough", [0.05, 0.3, 1.0])
def test_ggx_pdf_integrates_to_valid_fraction(rough):
    # pdf_ggx_vndf is the density of the REFLECTED direction. The visible-normal density
    # integrates to 1 over the visible hemisphere of m, but a fraction of the reflections of wo
    # about those normals points below the horizon; such samples are invalid (pdf 0) and the pdf
    # is 0 there, so ∫_{upper hemisphere} pdf = P(sample valid) < 1 at grazing views (e.g. 0.970 at
    # θo = 1.5, r = 0.3: a 3% loss that is expected, not a bug). The test compares the integral
    # over a cone with the fraction of valid samples inside it (σ <= 5e-4 at N = 2e5).
    alpha = ggx_alpha(torch.tensor(rough, dtype=torch.float64))
    u = _u(N, 5).double()
    for theta_o in (0.0, 1.0, 1.45, 1.5):
        wo = torch.tensor([math.sin(theta_o), 0.0, math.cos(theta_o)], dtype=torch.float64)
        wi, pdf = sample_ggx_vndf(wo.expand(N, 3), alpha.expand(N), u)
        axis, theta_max = _chi2_cone(wo, alpha)
        # At grazing views the reflected lobe is squeezed against the horizon (dωi = 4 |wo·h| dωh,
        # wo·h ~ cos θo): the default 32x32 sub-cells per bin (Δγ ≈ 0.008 rad there) under-resolve
        # it, which is what made θo = 1.5, r = 0.3 read 0.960 instead of 0.970 (valid fraction
        # 0.9698 ± 0.0004). 64 is within 2e-4 of the converged value (96, 128 and 512 agree to 3e-6).
        sub = 64 if theta_o >= 1.5 else 32
        _, mass = cone_chi2(
            wi,
            lambda w, wo=wo: pdf_ggx_vndf(wo.expand_as(w), w, alpha),
            axis,
            theta_max,
            valid=pdf > 0,
            sub=sub,
        )
        # Fraction of samples that are valid and inside the integration cone.
        inside = (wi @ axis.double()) >= math.cos(theta_max)
        frac = float(((pdf > 0) & inside).double().mean())
        assert mass <= 1.0 + 2e-3
        assert mass == pytest.approx(frac, abs=4e-3), (theta_o, mass, frac)


@pytest.mark.parametrize("rough", [0.05, 0.3, 1.0])
def test_ggx_ndf_normalised(rough):
    # ∫ D(m) cos θm dm = 1 (projected-area normalisation).
    alpha = ggx_alpha(torch.tensor(rough, dtype=torch.float64))
    k = 4000
    # Integrate in t = tan²θ-like substitution: cos θ grid dense near 1 for narrow lobes.
    x = (torch.arange(k, dtype=torch.float64) + 0.5) / k
    theta = torch.atan(float(alpha) * torch.tan(x * math.pi / 2))  # maps the lobe evenly
    dtheta = (
        float(alpha)
        * (math.pi / 2)
        / k
        / (torch.cos(x * math.pi / 2) ** 2)
        / (1 + (float(alpha) * torch.tan(x * math.pi / 2)) ** 2)
    )
    m = torch.stack((torch.sin(theta), torch.zeros_like(theta), torch.cos(theta)), -1)
    val = (ggx_d(m, alpha) * torch.cos(theta) * torch.sin(theta) * dtheta).sum() * 2 * math.pi
    assert float(val) == pytest.approx(1.0, abs=1e-4)


def test_invalid_samples_have_zero_pdf_not_nan():
    u = _u(1000)
    wo = torch.tensor([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1e-9]]).repeat_interleave(1000, 0)
    wi, pdf = sample_ggx_vndf(wo, torch.full((3000,), 0.1), u.repeat(3, 1))
    assert torch.isfinite(wi).all() and torch.equal(pdf, torch.zeros(3000))
    # u exactly 0 and just below 1.
    u2 = torch.tensor([[0.0, 0.0], [1 - 2**-24, 1 - 2**-24], [0.0, 1 - 2**-24]])
    for fn in (sample_cosine, sample_uniform_hemisphere):
        w, p = fn(u2)
        assert torch.isfinite(w).all() and torch.isfinite(p).all()
    w, p = sample_ggx_vndf(torch.tensor([[0.3, 0.0, 0.95]]).expand(3, 3), torch.full((3,), 1e-4), u2)
    assert torch.isfinite(w).all() and torch.isfinite(p).all()
