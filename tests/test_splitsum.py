"""Split-sum: FG table sanity, prefiltered chain and irradiance on closed forms, gradients."""

import pytest
import torch
from shading_helpers import random_gbuffer

from irgspp.envmap import EnvMap
from irgspp.shading.splitsum import PrefilteredEnv, fg_lookup, fg_table, shade_splitsum


def test_fg_table_range():
    t = fg_table()
    assert t.shape == (32, 32, 2) and torch.isfinite(t).all()
    assert (t >= -1e-6).all() and (t.sum(-1) <= 1.0 + 1e-3).all()
    # Near-mirror at normal incidence: no energy lost.
    a, b = fg_lookup(torch.tensor(1.0), torch.tensor(0.0))
    assert float(a + b) == pytest.approx(1.0, abs=2e-3)


def test_constant_env_levels_and_irradiance_exact():
    env = EnvMap.constant(2.0, 16, 32)
    pre = PrefilteredEnv(env, max_height=16)
    for lv in pre.levels:
        torch.testing.assert_close(lv.data, torch.full_like(lv.data, 2.0), rtol=1e-5, atol=0)
    torch.testing.assert_close(
        pre.irradiance.data, torch.full_like(pre.irradiance.data, 2.0), rtol=1e-5, atol=0
    )
    gb = random_gbuffer(64, 0)
    out = shade_splitsum(**gb, pre=pre)
    assert torch.isfinite(out).all() and (out >= 0).all()


def test_irradiance_linear_env_closed_form():
    # L(l) = 1 + l_z: E(n)/π-normalised = 1 + (2/3) n_z.
    e0 = EnvMap.constant(0.0, 64, 128)
    d = e0.texel_directions()
    env = EnvMap((1.0 + d[..., 2:3]).expand(64, 128, 3).contiguous())
    pre = PrefilteredEnv(env, max_height=8, irradiance_height=16)
    n = torch.nn.functional.normalize(torch.randn(200, 3), dim=-1)
    exp = (1.0 + 2.0 / 3.0 * n[:, 2:3]).expand(200, 3)
    torch.testing.assert_close(pre.lookup_diffuse(n), exp, atol=2e-2, rtol=0)


def test_differentiable_wrt_env():
    data = torch.rand(16, 32, 3, requires_grad=True)
    pre = PrefilteredEnv(EnvMap(data), max_height=8, irradiance_height=8)
    gb = random_gbuffer(64, 1)
    out = shade_splitsum(**gb, pre=pre)
    out.sum().backward()
    assert data.grad is not None and torch.isfinite(data.grad).all() and float(data.grad.abs().sum()) > 0


def test_lookup_specular_two_levels_equal_every_level():
    g = torch.Generator().manual_seed(40)
    env = EnvMap(torch.exp(torch.randn(16, 32, 3, generator=g)).requires_grad_())
    pre = PrefilteredEnv(env, levels=6)
    d = torch.nn.functional.normalize(torch.randn(4000, 3, generator=g), dim=-1)
    d[:3] = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [1e-9, 0.0, 1.0]])  # poles
    d.requires_grad_()
    r = torch.rand(4000, generator=g)
    r[:6] = torch.tensor([0.0, 1.0, 0.2, 0.4, 1 - 1e-6, 1.5])  # level nodes, the top, clamped
    got = pre.lookup_specular(d, r)
    # every level looked up, then the two of each direction blended (the former path)
    n = len(pre.levels)
    t = (r.clamp(0, 1) * (n - 1)).unsqueeze(-1)
    k0 = torch.floor(t).clamp(max=n - 2)
    vals = torch.stack([lv.lookup(d) for lv in pre.levels])
    idx = k0.long().unsqueeze(0).expand(1, *vals.shape[1:])
    ref = torch.gather(vals, 0, idx)[0] * (1 - (t - k0)) + torch.gather(vals, 0, idx + 1)[0] * (t - k0)
    assert torch.equal(got, ref)
    w = torch.randn(got.shape, generator=g)
    ga = torch.autograd.grad((got * w).sum(), (env.data, d), retain_graph=True)
    gb = torch.autograd.grad((ref * w).sum(), (env.data, d))
    for x, y in zip(ga, gb, strict=True):
        torch.testing.assert_close(x, y, rtol=1e-5, atol=1e-6 * float(y.abs().max()))
