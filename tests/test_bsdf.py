"""BRDF: reciprocity, white furnace (Lambert exact, GGX loses only multiple scattering),
gradients (fp64 gradcheck) and stiff cases."""

import math

import pytest
import torch

from irgspp.shading import rng
from irgspp.shading.bsdf import (
    base_reflectance,
    eval_bsdf,
    eval_bsdf_fixed_dirs,
    eval_diffuse,
    eval_specular,
    fixed_dirs,
    ggx_alpha,
    pdf_bsdf,
    sample_bsdf,
)
from irgspp.shading.sampling import pdf_ggx_vndf
from irgspp.shading.splitsum import fg_lookup


def _dirs(n, seed, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    d = torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=dtype), dim=-1)
    return torch.where(d[..., 2:3] < 0, d * torch.tensor([1, 1, -1.0], dtype=dtype), d)


def _hemi(k=1000, dtype=torch.float64):
    c = (torch.arange(k, dtype=dtype) + 0.5) / k
    p = (torch.arange(2 * k, dtype=dtype) + 0.5) / (2 * k) * 2 * math.pi
    C, P = torch.meshgrid(c, p, indexing="ij")
    s = torch.sqrt(1 - C * C)
    return torch.stack((s * torch.cos(P), s * torch.sin(P), C), -1).reshape(-1, 3), (1.0 / k) * (math.pi / k)


def test_reciprocity_and_positivity():
    wo, wi = _dirs(2000, 0), _dirs(2000, 1)
    g = torch.Generator().manual_seed(2)
    a, r, m = (
        torch.rand(2000, 3, generator=g, dtype=torch.float64),
        torch.rand(2000, generator=g, dtype=torch.float64),
        torch.rand(2000, generator=g, dtype=torch.float64),
    )
    f1 = eval_bsdf(wo, wi, a, r, m) / wi[:, 2:3]
    f2 = eval_bsdf(wi, wo, a, r, m) / wo[:, 2:3]
    torch.testing.assert_close(f1, f2, rtol=1e-9, atol=1e-12)
    assert (f1 >= 0).all()
    below = wi * torch.tensor([1, 1, -1.0], dtype=torch.float64)
    assert torch.equal(eval_bsdf(wo, below, a, r, m), torch.zeros(2000, 3, dtype=torch.float64))


def test_lambert_white_furnace():
    w, dw = _hemi(400)
    wo = torch.tensor([0.3, 0.1, 0.9487], dtype=torch.float64)
    wo = wo / wo.norm()
    e = (
        eval_diffuse(
            wo.expand_as(w), w, torch.ones(1, 3, dtype=torch.float64), torch.zeros(1, dtype=torch.float64)
        ).sum(0)
        * dw
    )
    torch.testing.assert_close(e, torch.ones(3, dtype=torch.float64), rtol=1e-5, atol=0)


@pytest.mark.parametrize("rough", [0.3, 0.5, 0.7, 1.0])
@pytest.mark.parametrize("mu", [0.2, 0.6, 0.95])
def test_ggx_furnace_single_scattering_albedo(rough, mu):
    # E(μ, α) by brute-force quadrature over the hemisphere, F = 1: <= 1, loses exactly the
    # multiple-scattering energy, matches our split-sum table (independent VNDF integration).
    w, dw = _hemi(1200)
    wo = torch.tensor([math.sqrt(1 - mu * mu), 0.0, mu], dtype=torch.float64)
    alpha = torch.tensor(rough * rough, dtype=torch.float64)
    e = float(
        (eval_specular(wo.expand_as(w), w, torch.ones(1, 3, dtype=torch.float64), alpha)[:, 0] * dw).sum()
    )
    a, b = fg_lookup(torch.tensor(mu, dtype=torch.float64), torch.tensor(rough, dtype=torch.float64))
    assert e <= 1.0
    assert e == pytest.approx(float(a + b), abs=4e-3), (e, float(a + b))


def test_ggx_alpha1_normal_incidence_closed_form():
    # α = 1: D = 1/π, Λ(ωi) = (1/cos θi - 1)/2, Λ(ωo) = 0 at μ = 1, so
    # E = (1/4π) ∫ 2c/(1 + c) dω = 1 - ln 2 (the rest is multiple scattering).
    import math as _m

    w, dw = _hemi(1500)
    wo = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    e = float(
        (
            eval_specular(
                wo.expand_as(w),
                w,
                torch.ones(1, 3, dtype=torch.float64),
                torch.tensor(1.0, dtype=torch.float64),
            )[:, 0]
            * dw
        ).sum()
    )
    assert e == pytest.approx(1.0 - _m.log(2.0), abs=1e-5)


def test_gradcheck_fp64():
    wo, wi = _dirs(6, 3), _dirs(6, 4)
    g = torch.Generator().manual_seed(5)
    a = torch.rand(6, 3, generator=g, dtype=torch.float64).requires_grad_()
    r = (0.2 + 0.7 * torch.rand(6, generator=g, dtype=torch.float64)).requires_grad_()
    m = torch.rand(6, generator=g, dtype=torch.float64).requires_grad_()
    assert torch.autograd.gradcheck(lambda a, r, m: eval_bsdf(wo, wi, a, r, m), (a, r, m))


@pytest.mark.parametrize("rough", [1e-4, 1e-2, 1.0])
@pytest.mark.parametrize("metal", [0.0, 1.0])
def test_stiff_finite_values_and_grads(rough, metal):
    n = 512
    wo = _dirs(n, 6, torch.float32)
    wo[:64, 2] = torch.logspace(-9, -1, 64)
    wo = torch.nn.functional.normalize(wo, dim=-1)
    wi = _dirs(n, 7, torch.float32)
    wi[64:128] = wo[64:128] * torch.tensor([-1, -1, 1.0])  # exact mirror: the D peak
    wi[128:192, 2] = torch.logspace(-9, -1, 64)
    wi = torch.nn.functional.normalize(wi, dim=-1)
    a = torch.rand(n, 3).requires_grad_()
    r = torch.full((n,), rough).requires_grad_()
    m = torch.full((n,), metal).requires_grad_()
    f = eval_bsdf(wo, wi, a, r, m)
    assert torch.isfinite(f).all()
    f.sum().backward()
    for t in (a, r, m):
        assert torch.isfinite(t.grad).all()


def test_sample_bsdf_consistency():
    n = 20000
    wo = torch.tensor([0.5, 0.0, 0.866]).expand(n, 3)
    p = torch.arange(n)
    u = torch.stack([rng.uniform(0, p, 0, d) for d in range(3)], -1)
    a, r, m = torch.full((n, 3), 0.6), torch.full((n,), 0.4), torch.full((n,), 0.3)
    wi, pdf, wgt = sample_bsdf(wo, a, r, m, u)
    torch.testing.assert_close(pdf, pdf_bsdf(wo, wi, a, r, m))
    assert torch.isfinite(wgt).all()
    # E[weight] = directional albedo: cross-check against the FG table + diffuse.
    aa, bb = fg_lookup(torch.tensor(0.866), torch.tensor(0.4))
    f0 = 0.04 * 0.7 + 0.6 * 0.3
    exp = 0.7 * 0.6 + f0 * float(aa) + float(bb)
    assert float(wgt[:, 0].mean()) == pytest.approx(exp, abs=1e-2)


# --------------------------------------------------------------------------- fixed directions


def _fixed(wo, wi, a, r, m, lobes="all", pdf=False):
    fd = fixed_dirs(wo, wi, ggx_alpha(r.detach()), with_grad=r.requires_grad, with_pdf=pdf)
    return eval_bsdf_fixed_dirs(fd, a, r, m, lobes), fd


def _autograd(wo, wi, a, r, m, lobes):
    if lobes == "diffuse":
        return eval_diffuse(wo, wi, a, m)
    spec = eval_specular(wo, wi, base_reflectance(a, m), ggx_alpha(r))
    return spec if lobes == "specular" else eval_diffuse(wo, wi, a, m) + spec


def _pixel_batch(p, s, rough=None, dtype=torch.float32, seed=30):
    """[P,1,3] views and [P,S,3] sampled directions (as mis_samples has them), [P,1] materials;
    grazing views, exact mirrors, below-horizon and wi = -wo pairs included."""
    wo = _dirs(p, seed, torch.float32).reshape(p, 1, 3)
    k = min(8, p)
    wo[:k, 0, 2] = torch.logspace(-9, -1, k)
    wo = torch.nn.functional.normalize(wo, dim=-1)
    wi = torch.nn.functional.normalize(
        torch.randn(p, s, 3, generator=torch.Generator().manual_seed(seed + 1)), dim=-1
    )
    wi[:, 0] = wo[:, 0] * torch.tensor([-1, -1, 1.0])  # mirror: the D peak
    wi[:, 1] = -wo[:, 0]
    g = torch.Generator().manual_seed(seed + 2)
    a = torch.rand(p, 1, 3, generator=g, dtype=dtype).requires_grad_()
    r = torch.rand(p, 1, generator=g, dtype=dtype)
    if rough is not None:
        r = torch.full_like(r, rough)
    m = torch.rand(p, 1, generator=g, dtype=dtype).requires_grad_()
    return wo, wi, a, r.requires_grad_(), m


@pytest.mark.parametrize("lobes", ["all", "diffuse", "specular"])
@pytest.mark.parametrize("rough", [None, 0.0, 1e-2, 1.0])
def test_fixed_dirs_equals_eval_and_autograd(lobes, rough):
    wo, wi, a, r, m = _pixel_batch(64, 16, rough)
    out, fd = _fixed(wo, wi, a, r, m, lobes, pdf=True)
    ref = _autograd(wo, wi, a, r, m, lobes)
    assert torch.equal(out, ref)  # the same float32 operations
    assert torch.equal(fd.pdf_ggx, pdf_ggx_vndf(wo, wi, ggx_alpha(r.detach())))
    gw = torch.randn(out.shape, generator=torch.Generator().manual_seed(31))
    got = torch.autograd.grad((out * gw).sum(), (a, r, m), allow_unused=True)
    exp = torch.autograd.grad((ref * gw).sum(), (a, r, m), allow_unused=True)
    # float64 truth: at roughness 0 the mirror samples make f·cos ~1e11 and the sums over samples
    # cancel, so both float32 gradients are only as good as their rounding; the closed form must
    # be as accurate as autograd's.
    a64, r64, m64 = (t.detach().double().requires_grad_() for t in (a, r, m))
    ref64 = _autograd(wo.double(), wi.double(), a64, r64, m64, lobes)
    true = torch.autograd.grad((ref64 * gw.double()).sum(), (a64, r64, m64), allow_unused=True)
    for name, x, y, z in zip(("albedo", "roughness", "metallic"), got, exp, true, strict=True):
        if y is None:  # roughness does not enter the diffuse lobe
            assert x is None or not x.any(), name
            continue
        assert torch.isfinite(x).all(), name
        err, err_autograd = float((x.double() - z).abs().max()), float((y.double() - z).abs().max())
        assert err <= 4 * err_autograd + 1e-6 * float(z.abs().max()), (name, err, err_autograd)


@pytest.mark.parametrize("lobes", ["all", "specular"])
def test_fixed_dirs_gradcheck_fp64(lobes):
    wo, wi, a, r, m = _pixel_batch(5, 4, dtype=torch.float64)
    wo, wi = wo.double(), wi.double()
    r = (0.05 + 0.9 * r.detach()).requires_grad_()  # away from the α clamp's kink
    assert torch.autograd.gradcheck(lambda a, r, m: _fixed(wo, wi, a, r, m, lobes)[0], (a, r, m))
    with pytest.raises(ValueError, match="with_grad"):
        fd = fixed_dirs(wo, wi, ggx_alpha(r.detach()), with_grad=False)
        eval_bsdf_fixed_dirs(fd, a, r, m)
