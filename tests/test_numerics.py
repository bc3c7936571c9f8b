"""Safe numerics: finite values and gradients at the clamp points."""

import torch

from irgspp.numerics import linear_to_srgb, safe_acos, safe_div, safe_normalize, safe_sqrt, srgb_to_linear


def _grad(fn, x):
    x = x.clone().requires_grad_(True)
    fn(x).sum().backward()
    return x.grad


def test_safe_sqrt_finite_grad():
    x = torch.tensor([-1e-7, 0.0, 1e-30, 4.0], dtype=torch.float64)
    assert torch.equal(safe_sqrt(x)[:2], torch.zeros(2, dtype=torch.float64))
    assert safe_sqrt(x)[3] == 2.0
    assert torch.isfinite(_grad(safe_sqrt, x)).all()


def test_safe_acos_clamps():
    x = torch.tensor([1.0 + 1e-6, -1.0 - 1e-6, 0.5])
    y = safe_acos(x)
    assert torch.isfinite(y).all() and y[0] == 0.0
    assert torch.isfinite(_grad(safe_acos, x)).all()


def test_safe_normalize_degenerate_and_grad():
    v = torch.tensor([[0.0, 0.0, 0.0], [3.0, 0.0, 4.0], [1e-12, 0, 0]])
    n = safe_normalize(v)
    assert torch.allclose(n[1], torch.tensor([0.6, 0.0, 0.8]))
    assert torch.equal(n[0], torch.tensor([0.0, 0.0, 1.0])) and torch.equal(n[2], n[0])
    g = _grad(lambda t: safe_normalize(t)[..., 0], v)
    assert torch.isfinite(g).all() and torch.equal(g[0], torch.zeros(3))


def test_safe_div_signs():
    assert safe_div(torch.tensor(1.0), torch.tensor(-0.0)).isfinite()
    assert safe_div(torch.tensor(2.0), torch.tensor(-4.0)) == -0.5


def test_srgb_round_trip_and_grad_at_zero():
    x = torch.linspace(0, 1, 1001, dtype=torch.float64)
    torch.testing.assert_close(srgb_to_linear(linear_to_srgb(x)), x, atol=1e-12, rtol=0)
    assert torch.isfinite(_grad(linear_to_srgb, torch.zeros(3))).all()


def test_srgb_closed_form_backward_matches_autograd():
    from irgspp.numerics import _srgb_encode

    for dt in (torch.float64, torch.float32):
        edges = torch.tensor([0.0, 0.0031308, 1.0, 1e-9, 0.9999999], dtype=dt)
        x = torch.cat((torch.linspace(-0.5, 1.5, 4001, dtype=dt), edges))
        a = x.clone().requires_grad_()
        b = x.clone().requires_grad_()
        ya, yb = linear_to_srgb(a), _srgb_encode(b)
        assert torch.equal(ya.detach(), yb.detach())
        g = torch.rand(x.shape, generator=torch.Generator().manual_seed(1), dtype=dt)
        (ga,) = torch.autograd.grad(ya, a, g)
        (gb,) = torch.autograd.grad(yb, b, g)
        tol = 1e-12 if dt == torch.float64 else 2e-6
        torch.testing.assert_close(ga, gb, rtol=tol, atol=tol)
    xg = torch.rand(50, dtype=torch.float64, generator=torch.Generator().manual_seed(2)) * 0.9 + 0.05
    assert torch.autograd.gradcheck(linear_to_srgb, (xg.requires_grad_(),))
    with torch.no_grad():  # no autograd record without a gradient
        assert linear_to_srgb(xg).grad_fn is None
