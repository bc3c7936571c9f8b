"""SH basis and splat geometry helpers (torch side)."""

import math

import pytest
import torch

from irgspp.sh import eval_sh, num_sh_coeffs, rgb_to_sh_dc, sh_basis, sh_to_radiance
from irgspp.splat import MAX_CUTOFF_RADIUS, quat_to_rotmat, splat_axes, splat_cutoff_radius


def _dirs(n, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=torch.float64), dim=-1)


def test_sh_orthonormal():
    # Real SH are orthonormal over the sphere: MC estimate of ∫ b_i b_j dω ≈ δ_ij.
    d = _dirs(400_000)
    b = sh_basis(d, 3)
    gram = (b.T @ b) * (4 * math.pi / d.shape[0])
    torch.testing.assert_close(gram, torch.eye(16, dtype=torch.float64), atol=0.02, rtol=0)


def test_dc_gives_constant_colour_and_clamp():
    rgb = torch.tensor([0.2, 0.5, 0.9], dtype=torch.float64)
    coeffs = torch.zeros(5, 16, 3, dtype=torch.float64)
    coeffs[:, 0] = rgb_to_sh_dc(rgb)
    torch.testing.assert_close(sh_to_radiance(coeffs, _dirs(5)), rgb.expand(5, 3))
    coeffs[:, 0] = -10.0
    assert (sh_to_radiance(coeffs, _dirs(5)) == 0).all()


def test_eval_sh_ignores_extra_coeffs_and_validates():
    d = _dirs(7)
    c = torch.randn(7, 16, 3, dtype=torch.float64)
    torch.testing.assert_close(eval_sh(c, d, 1), eval_sh(c[:, :4], d))
    with pytest.raises(ValueError):
        eval_sh(c[:, :3], d, 1)
    with pytest.raises(ValueError):
        num_sh_coeffs(4)


def test_rotmat_orthonormal_and_axes():
    g = torch.Generator().manual_seed(1)
    q = torch.randn(100, 4, generator=g, dtype=torch.float64)
    r = quat_to_rotmat(q)
    torch.testing.assert_close(r @ r.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand(100, 3, 3))
    torch.testing.assert_close(torch.linalg.det(r), torch.ones(100, dtype=torch.float64))
    tu, tv, n = splat_axes(q, torch.tensor([2.0, 3.0], dtype=torch.float64).expand(100, 2))
    torch.testing.assert_close(tu.norm(dim=-1), torch.full((100,), 2.0, dtype=torch.float64))
    torch.testing.assert_close(torch.cross(tu / 2, tv / 3, dim=-1), n)
    assert torch.equal(quat_to_rotmat(torch.zeros(4)), torch.eye(3))


def test_cutoff_radius():
    o = torch.tensor([1.0, 0.5, 1 / 255, 1e-3])
    r = splat_cutoff_radius(o)
    assert r[0] == pytest.approx(MAX_CUTOFF_RADIUS)
    assert (o[:2] * torch.exp(-0.5 * r[:2] ** 2)).sub(1 / 255).abs().max() < 1e-6
    assert r[2] == 0 and r[3] == 0
