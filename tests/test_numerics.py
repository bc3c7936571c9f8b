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
