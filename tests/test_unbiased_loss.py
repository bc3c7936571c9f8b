"""Stage 2's unbiased PBR loss: the MIS estimate split into two independent halves
(shading.mis.mis_halves) and the product loss on them (train.losses.unbiased_l2)."""

from __future__ import annotations

import os

import pytest
import torch
from shading_helpers import random_gbuffer

from irgspp.envmap import EnvMap
from irgspp.shading.mis import env_light, mis_estimate, mis_halves, mis_samples
from irgspp.train.losses import srgb_slope_sq, unbiased_l2

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _env(h=32):
    return EnvMap.from_file(os.path.join(ROOT, "assets", "envmaps", "sunrise.exr")).resampled(h, 2 * h)


def test_halves_average_to_the_full_estimate_with_even_counts():
    env = _env()
    gb = random_gbuffer(128, 1)
    kw = dict(light=env_light(env), counts=(4, 2, 2), seed=5, light_sampler=env.sampler())
    contrib = mis_samples(**gb, **kw)["contrib"]
    a, b = mis_halves(contrib, (4, 2, 2))
    torch.testing.assert_close((a + b) / 2, mis_estimate(**gb, **kw), rtol=1e-5, atol=1e-6)
    assert float((a - b).abs().max()) > 1e-3  # two different estimates, not one copied


@pytest.mark.parametrize("counts", [(4, 2, 2), (3, 2, 0), (0, 5, 2)])
def test_each_half_is_unbiased(counts):
    # Each half alone (odd counts: unequal halves, scaled by n_t / share) has the mean of the full
    # estimator: the mean over 96 seeds of a half against that of the full estimate, within 5 sigma.
    env = _env()
    gb = random_gbuffer(64, 2, rough=(0.05, 1.0))
    sampler = env.sampler()
    halves, full = [], []
    for s in range(96):
        c = mis_samples(**gb, light=env_light(env), counts=counts, seed=s, light_sampler=sampler)["contrib"]
        halves.append(torch.stack(mis_halves(c, counts)))
        full.append(c.sum(-2))
    h, f = torch.stack(halves).double(), torch.stack(full).double()
    ref = f.mean(0)
    for k in (0, 1):
        err = h[:, k].mean(0) - ref
        sd = (h[:, k] - f).std(0) / len(h) ** 0.5
        z = (err / (sd + 1e-9)).abs()
        assert float(z.max()) < 5.5 and float((z**2).mean()) < 2.0, (counts, k)


def test_halves_are_independent():
    # The two halves draw disjoint samples: their errors are uncorrelated across seeds.
    env = _env()
    gb = random_gbuffer(32, 3)
    sampler = env.sampler()
    a, b = [], []
    for s in range(128):
        c = mis_samples(**gb, light=env_light(env), counts=(4, 2, 2), seed=s, light_sampler=sampler)[
            "contrib"
        ]
        x, y = mis_halves(c, (4, 2, 2))
        a.append(x)
        b.append(y)
    a, b = torch.stack(a).double(), torch.stack(b).double()
    a, b = a - a.mean(0), b - b.mean(0)
    corr = (a * b).mean(0) / (a.std(0) * b.std(0) + 1e-12)
    assert float(corr.mean().abs()) < 0.05  # 3072 pixel-channels x 128 seeds: noise ~0.02 / sqrt


def test_halves_reject_single_sample_techniques_and_bad_shapes():
    c = torch.zeros(4, 7, 3)
    with pytest.raises(ValueError, match=">= 2 samples"):
        mis_halves(c, (4, 2, 1))
    with pytest.raises(ValueError, match="samples"):
        mis_halves(c, (4, 2, 2))


def test_product_loss_is_the_squared_error_of_the_mean_not_of_a_sample():
    # Two independent noisy estimates with mean mu, sd sigma of a target y: the product loss has
    # expectation (mu - y)^2, a squared error on one estimate (mu - y)^2 + sigma^2.
    g = torch.Generator().manual_seed(0)
    n, mu, sigma, y = 200_000, 0.3, 0.2, 0.25
    a = mu + sigma * torch.randn(n, 3, generator=g, dtype=torch.float64)
    b = mu + sigma * torch.randn(n, 3, generator=g, dtype=torch.float64)
    t = torch.full_like(a, y)
    w = torch.ones_like(a)
    assert float(unbiased_l2(a, b, t, w)) == pytest.approx((mu - y) ** 2, abs=4e-4)
    assert float(unbiased_l2(a, a, t, w)) == pytest.approx((mu - y) ** 2 + sigma**2, rel=0.02)
    # Its gradient in mu (through both estimates) is unbiased: 2 (mu - y).
    m = torch.tensor(mu, dtype=torch.float64, requires_grad=True)
    unbiased_l2(a - mu + m, b - mu + m, t, w).backward()
    assert float(m.grad) == pytest.approx(2 * (mu - y), abs=2e-3)


def test_product_loss_mask_weight_and_errors():
    a = torch.tensor([[1.0, 1.0, 1.0], [5.0, 5.0, 5.0]])
    t = torch.zeros(2, 3)
    w = torch.full((2, 3), 2.0, requires_grad=True)
    assert float(unbiased_l2(a, a, t, w, torch.tensor([True, False]))) == pytest.approx(2.0)
    assert float(unbiased_l2(a, a, t, w, torch.tensor([False, False]))) == 0.0
    unbiased_l2(a.requires_grad_(), a, t, w).backward()
    assert w.grad is None  # the weight is a constant
    with pytest.raises(ValueError, match="must match"):
        unbiased_l2(a, a[:1], t, w)


def test_srgb_slope_weight():
    x = torch.tensor([0.0, 0.02, 0.2, 1.0, 3.0])
    w = srgb_slope_sq(x)
    d = 1e-4  # the sRGB encoding's numerical slope
    from irgspp.numerics import linear_to_srgb

    for v, wv in zip([0.02, 0.2, 1.0 - d], w[1:4].tolist(), strict=True):
        slope = float((linear_to_srgb(torch.tensor(v + d)) - linear_to_srgb(torch.tensor(v - d))) / (2 * d))
        assert wv == pytest.approx(slope**2, rel=2e-3)
    assert float(w[0]) == float(w[1])  # the floor
    assert float(w[4]) == float(w[3])  # clipped highlights weigh as white
    assert torch.isfinite(w).all()
