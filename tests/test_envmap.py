"""EnvMap: lat-long convention, lookup, rotation, resampling, importance sampling (pdf, χ²)."""

import math
import os

import numpy as np
import pytest
import torch
from scipy import stats

from irgspp.envmap import ENV_MIN_SIN_THETA, EnvMap, EnvSampler, _find_interval, dir_to_uv, uv_to_dir
from irgspp.hdrio import read_exr
from irgspp.numerics import luminance

ASSETS = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "assets", "envmaps")
TWO_PI_SQ = 2.0 * math.pi**2


def random_dirs(n, seed, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(n, 3, generator=g, dtype=torch.float64)
    return (d / d.norm(dim=-1, keepdim=True)).to(dtype)


def random_map(h, w, seed, lo=0.0, hi=1.0):
    g = torch.Generator().manual_seed(seed)
    return EnvMap(lo + (hi - lo) * torch.rand(h, w, 3, generator=g))


def sun_map(h=64, w=128, row=20, col=40, sun=1e5, sky=1.0):
    data = torch.full((h, w, 3), sky)
    data[row, col] = sun
    return EnvMap(data)


@pytest.fixture(scope="module")
def city():
    """The bundled Poly Haven 'city' map (a small, very bright sun), area-downsampled to 64x128."""
    return EnvMap.from_file(os.path.join(ASSETS, "city.exr")).resampled(64, 128)


def rot_z(phi, d):
    c, s = math.cos(phi), math.sin(phi)
    x, y, z = d.unbind(-1)
    return torch.stack((c * x - s * y, s * x + c * y, z), dim=-1)


# --------------------------------------------------------------------------- convention


def test_dir_uv_roundtrip():
    d = random_dirs(20_000, seed=0)
    torch.testing.assert_close(uv_to_dir(dir_to_uv(d)), d, atol=1e-5, rtol=0)
    uv = dir_to_uv(d)
    assert (uv[..., 0] >= 0).all() and (uv[..., 0] < 1).all()
    assert (uv[..., 1] >= 0).all() and (uv[..., 1] <= 1).all()
    # dir_to_uv normalises internally
    torch.testing.assert_close(dir_to_uv(d * 7.5), uv, atol=1e-6, rtol=0)


def test_axes_convention():
    axes = torch.tensor([[1.0, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]])
    uv = dir_to_uv(axes)
    expect = torch.tensor([[0.5, 0.5], [0.25, 0.5], [0.0, 0.5], [0.75, 0.5], [0.5, 0.0], [0.5, 1.0]])
    torch.testing.assert_close(uv, expect, atol=1e-7, rtol=0)
    # -X with y = -0.0 gives atan2 = -π, i.e. u = 1, which must wrap to 0
    assert dir_to_uv(torch.tensor([-1.0, -0.0, 0.0]))[0] == 0.0
    # texel view: an odd width has a true centre column
    h, w = 8, 9
    data = torch.zeros(h, w, 3)
    data[:, 4] = 1.0  # centre column, u = 0.5
    data[0, :, 1] = 2.0  # top row
    data[-1, :, 2] = 3.0  # bottom row
    env = EnvMap(data)
    assert env.lookup(torch.tensor([1.0, 0.0, 0.0]))[0] == pytest.approx(1.0, abs=1e-5)
    assert env.lookup(torch.tensor([0.0, 0.0, 1.0]))[1] == 2.0
    assert env.lookup(torch.tensor([0.0, 0.0, -1.0]))[2] == 3.0
    # u = 0.25 looks toward +Y
    data = torch.zeros(4, 8, 3)
    data[:, 1] = 5.0  # centre u = 1.5/8
    data[:, 2] = 5.0  # centre u = 2.5/8 -> +Y (u = 0.25) is between them
    assert EnvMap(data).lookup(torch.tensor([0.0, 1.0, 0.0]))[0] == pytest.approx(5.0, abs=1e-5)


def test_lookup_texel_centres_return_texels():
    env = random_map(16, 32, seed=1)
    out = env.lookup(env.texel_directions())
    torch.testing.assert_close(out, env.data, atol=1e-5, rtol=0)  # centres round-trip to ~1e-6 texel


def test_u_wrap_continuity_across_seam():
    env = random_map(16, 32, seed=2)
    theta = (3 + 0.5) * math.pi / 16  # a row centre
    eps = 1e-4
    u = torch.tensor([1.0 - eps, 0.0, eps], dtype=torch.float64)
    d = uv_to_dir(torch.stack((u, torch.full_like(u, theta / math.pi)), -1)).float()
    out = env.lookup(d)
    seam = 0.5 * (env.data[3, 0] + env.data[3, -1])
    torch.testing.assert_close(out[1], seam, atol=1e-5, rtol=0)
    # within eps of the seam the value changes by O(eps * W * max|ΔL|)
    assert (out[0] - out[2]).abs().max() < 4 * eps * 32


def test_lookup_is_differentiable_wrt_data():
    data = torch.rand(6, 10, 3, dtype=torch.float64, requires_grad=True)
    dirs = random_dirs(50, seed=3, dtype=torch.float64)
    torch.autograd.gradcheck(lambda x: EnvMap(x).lookup(dirs), (data,))
    out = EnvMap(data).lookup(dirs).sum()
    out.backward()
    # bilinear weights of each lookup sum to 1 per channel
    assert data.grad.sum().item() == pytest.approx(50 * 3)


# --------------------------------------------------------------------------- rotation / resampling


def test_rotation_integer_shift_is_exact_and_matches_rotated_lookup():
    env = random_map(16, 32, seed=4)
    k = 5
    phi = 2 * math.pi * k / 32
    rot = env.rotated(phi)
    assert torch.equal(rot.data, torch.roll(env.data, -k, dims=1))
    d = random_dirs(5000, seed=5)
    # Convention: rotating the environment by φ moves content at d to R_z(φ)d, so
    # rotated(φ).lookup(d) == lookup(R_z(-φ) d): u shifts by -φ/(2π).
    torch.testing.assert_close(rot.lookup(d), env.lookup(rot_z(-phi, d)), atol=2e-4, rtol=0)
    # sign: content at +X (u = 0.5) moves to +Y (u = 0.25) under φ = π/2
    data = torch.zeros(8, 32, 3)
    data[:, 15:17] = 1.0  # around u = 0.5
    rot = EnvMap(data).rotated(math.pi / 2)
    assert rot.lookup(torch.tensor([0.0, 1.0, 0.0]))[0] == pytest.approx(1.0)
    assert rot.lookup(torch.tensor([1.0, 0.0, 0.0]))[0] == pytest.approx(0.0)
    # full turn is the identity
    assert torch.equal(env.rotated(2 * math.pi).data, env.data)


def test_rotation_fractional_shift_on_smooth_map():
    h, w = 32, 64
    base = EnvMap(torch.zeros(h, w, 3))
    d = base.texel_directions()
    data = 1.0 + 0.5 * d[..., :1] + 0.3 * d[..., 1:2] * d[..., 2:3] + torch.zeros(h, w, 3)
    env = EnvMap(data)
    phi = 0.7321  # 7.46 texels
    q = random_dirs(4000, seed=6)
    # two linear interpolations vs one: error O(h_u² L'') with h_u = 2π/64
    torch.testing.assert_close(env.rotated(phi).lookup(q), env.lookup(rot_z(-phi, q)), atol=3e-3, rtol=0)
    # rotation conserves power exactly (a convex combination of rolls)
    torch.testing.assert_close(env.rotated(phi).total_power(), env.total_power(), rtol=1e-6, atol=0)


def test_resample_conserves_power():
    full = EnvMap.from_file(os.path.join(ASSETS, "sunrise.exr"))
    p0 = full.total_power()
    for h, w in [(64, 128), (48, 100), (130, 250)]:
        torch.testing.assert_close(full.resampled(h, w).total_power(), p0, rtol=1e-3, atol=0)
    small = full.resampled(32, 64)
    torch.testing.assert_close(small.resampled(96, 160).total_power(), small.total_power(), rtol=1e-3, atol=0)
    const = EnvMap.constant([1.0, 2.0, 3.0], 16, 32).resampled(7, 11)
    torch.testing.assert_close(const.data, torch.tensor([1.0, 2.0, 3.0]).expand(7, 11, 3), rtol=1e-6, atol=0)


@pytest.mark.parametrize("out_hw", [(64, 128), (60, 100)])
def test_resample_does_not_alias_one_texel_sun(out_hw):
    src = sun_map(h=256, w=512, row=77, col=301, sun=1e5, sky=1.0)
    sun_power = (1e5 - 1.0) * src.texel_solid_angle()[77].item()
    out = src.resampled(*out_hw)
    torch.testing.assert_close(out.total_power(), src.total_power(), rtol=1e-3, atol=0)
    h, w = out_hw
    # the sun's footprint: rows/cols of the output that overlap source texel (77, 301)
    i0, i1 = math.floor(77 * h / 256), math.ceil(78 * h / 256)
    j0, j1 = math.floor(301 * w / 512), math.ceil(302 * w / 512)
    omega = out.texel_solid_angle()[:, None]
    excess = (out.data[..., 0] - 1.0) * omega
    in_footprint = excess[i0:i1, j0:j1].sum().item()
    assert in_footprint == pytest.approx(sun_power, rel=2e-3)
    assert excess.sum().item() == pytest.approx(sun_power, rel=2e-3)  # nothing leaks outside


def test_constant_scaled_power_to():
    env = EnvMap.constant(2.0, 64, 128)
    torch.testing.assert_close(env.total_power(), torch.full((3,), 8 * math.pi), rtol=2e-4, atol=0)
    torch.testing.assert_close(env.lookup(random_dirs(100, 7)), torch.full((100, 3), 2.0))
    s = env.scaled([1.0, 0.5, 0.0])
    torch.testing.assert_close(s.total_power(), torch.tensor([8.0, 4.0, 0.0]) * math.pi, rtol=2e-4, atol=0)
    assert env.to("cpu").data.device.type == "cpu"


def test_from_file_scale_and_save_roundtrip(tmp_path):
    path = os.path.join(ASSETS, "studio.exr")
    raw = read_exr(path)
    env = EnvMap.from_file(path, scale=2.0)
    assert env.data.dtype == torch.float32 and env.data.shape == (512, 1024, 3)
    torch.testing.assert_close(env.data, 2.0 * torch.from_numpy(raw).clamp_min(0))
    small = env.resampled(16, 32)
    small.save(tmp_path / "s.exr")
    assert torch.equal(EnvMap.from_file(tmp_path / "s.exr").data, small.data)
    small.save(tmp_path / "s.hdr")
    back = EnvMap.from_file(tmp_path / "s.hdr").data
    assert ((back - small.data).abs() <= small.data.amax(-1, keepdim=True) * 2.0**-8).all()


def test_input_validation():
    with pytest.raises(ValueError, match=r"\[H, W, 3\]"):
        EnvMap(torch.zeros(4, 8))
    with pytest.raises(TypeError, match="floating"):
        EnvMap(torch.zeros(4, 8, 3, dtype=torch.int32))
    env = EnvMap.constant(1.0, 4, 8)
    with pytest.raises(ValueError, match=r"dirs must have shape \[\.\.\., 3\], got \(5, 2\)"):
        env.lookup(torch.zeros(5, 2))
    with pytest.raises(TypeError, match="dirs must be a torch.Tensor"):
        env.lookup(np.zeros((5, 3)))
    with pytest.raises(ValueError, match="u2"):
        env.sampler().sample(torch.zeros(5, 3))
    with pytest.raises(ValueError, match="NaN"):
        EnvSampler(EnvMap(torch.full((4, 8, 3), float("nan"))))
    with pytest.raises(ValueError, match="phi"):
        env.rotated(float("inf"))
    with pytest.raises(ValueError, match="filter"):
        env.sampler(filter="box")
    with pytest.raises(ValueError, match="scale"):
        EnvMap.from_file(os.path.join(ASSETS, "studio.exr"), scale=-1.0)


# --------------------------------------------------------------------------- sampling


def test_find_interval_matches_searchsorted():
    g = torch.Generator().manual_seed(8)
    f = torch.rand(37, generator=g)
    f[torch.rand(37, generator=g) < 0.4] = 0.0  # zero-probability cells
    cdf = torch.cat((torch.zeros(1), torch.cumsum(f, 0) / f.sum()))
    cdf[-1] = 1.0
    # sample() clamps ξ to [0, 1 - 2^-24]; ξ = 1 itself is outside the domain
    xi = torch.cat((torch.rand(5000, generator=g), cdf[:-1], torch.tensor([0.0, 1.0]))).clamp(max=1 - 2**-24)
    ref = (torch.searchsorted(cdf, xi, right=True) - 1).clamp(0, 36)
    got = _find_interval(cdf, torch.zeros_like(xi, dtype=torch.long), 37, xi)
    assert torch.equal(got, ref)
    assert (f[got] > 0).all()  # never lands in an empty cell


def _grid_integral(sampler, sub=4):
    """Σ pdf(d(u,v)) · 2π² sin θ du dv on a sub×sub grid of points inside every texel."""
    h, w = sampler.H, sampler.W
    vs = (torch.arange(h * sub, dtype=torch.float64) + 0.5) / (h * sub)
    us = (torch.arange(w * sub, dtype=torch.float64) + 0.5) / (w * sub)
    vv, uu = torch.meshgrid(vs, us, indexing="ij")
    d = uv_to_dir(torch.stack((uu, vv), -1))
    pdf = sampler.pdf(d.float()).double()
    return (pdf * TWO_PI_SQ * torch.sin(math.pi * vv)).sum().item() / (h * w * sub * sub)


def test_pdf_integrates_to_one(city):
    # pdf_uv is bilinear on cells whose edges (texel centres, and v = 1/(2H) next to the poles)
    # are lines of the even sub-grid, so the midpoint rule is exact on each sub-square and the sin θ
    # of the Jacobian cancels point by point: the grid sum is exact up to float32 rounding (~1e-6).
    for env in (
        city,
        sun_map(),
        random_map(13, 29, seed=9),
        random_map(1, 1, seed=3),
        random_map(2, 3, seed=4),
    ):
        s = env.sampler()
        assert abs(s.texel_probabilities().sum().item() - 1.0) < 1e-6
        assert _grid_integral(s) == pytest.approx(1.0, abs=1e-4)
    # independent check with uniform sphere samples: E[4π pdf] = 1; 5σ of the MC estimate
    s = random_map(13, 29, seed=9, lo=0.5).sampler()
    vals = 4 * math.pi * s.pdf(random_dirs(200_000, seed=10)).double()
    assert abs(vals.mean().item() - 1.0) < 5 * vals.std().item() / math.sqrt(vals.numel())


def test_sample_pdf_consistency(city):
    s = city.sampler()
    u2 = torch.rand(100_000, 2, generator=torch.Generator().manual_seed(11))
    d, pdf, rad = s.sample(u2)
    assert d.shape == (100_000, 3) and pdf.shape == (100_000,) and rad.shape == (100_000, 3)
    torch.testing.assert_close(d.norm(dim=-1), torch.ones(100_000), atol=1e-5, rtol=0)
    torch.testing.assert_close(s.pdf(d), pdf, rtol=1e-4, atol=0)
    torch.testing.assert_close(rad, city.lookup(d))
    assert torch.isfinite(pdf).all() and (pdf > 0).all()
    # batch shape is preserved
    d2, p2, r2 = s.sample(u2.reshape(100, 1000, 2))
    assert d2.shape == (100, 1000, 3) and p2.shape == (100, 1000) and r2.shape == (100, 1000, 3)
    # edge inputs: exactly 0 and exactly 1 stay in range
    de, pe, _ = s.sample(torch.tensor([[0.0, 0.0], [1.0, 1.0], [0.0, 1.0]]))
    assert torch.isfinite(de).all() and torch.isfinite(pe).all()


def _chi2_pvalue(counts, expected, min_expected=5.0):
    """Pearson χ² with all bins of expected count < min_expected pooled into one bin."""
    counts, expected = counts.ravel(), expected.ravel()
    low = expected < min_expected
    obs = np.append(counts[~low], counts[low].sum())
    exp = np.append(expected[~low], expected[low].sum())
    keep = exp > 0
    assert obs[~keep].sum() == 0, "samples landed in zero-probability bins"
    obs, exp = obs[keep], exp[keep]
    chi2 = ((obs - exp) ** 2 / exp).sum()
    return stats.chi2.sf(chi2, df=len(obs) - 1)


def test_chi2_samples_match_pdf_on_real_map(city):
    s = city.sampler()
    n = 400_000
    d, _, _ = s.sample(torch.rand(n, 2, generator=torch.Generator().manual_seed(12)))
    uv = dir_to_uv(d)
    # bins of 2x2 texels (32x64): coarse enough for ~200 samples per bin on average
    bh, bw = 32, 64
    bi = torch.clamp((uv[:, 1] * bh).long(), 0, bh - 1)
    bj = torch.clamp((uv[:, 0] * bw).long(), 0, bw - 1)
    counts = torch.bincount(bi * bw + bj, minlength=bh * bw).numpy().astype(np.float64)
    prob = s.texel_probabilities().reshape(bh, 2, bw, 2).sum(dim=(1, 3))
    p = _chi2_pvalue(counts, n * prob.numpy())
    assert p > 1e-3, p


def test_chi2_uniform_fallback_and_black_map():
    s = EnvMap.constant(0.0, 16, 32).sampler()
    assert s.is_uniform
    n = 100_000
    d, pdf, rad = s.sample(torch.rand(n, 2, generator=torch.Generator().manual_seed(13)))
    assert torch.isfinite(d).all() and (rad == 0).all()
    torch.testing.assert_close(pdf, torch.full((n,), 1 / (4 * math.pi)))
    torch.testing.assert_close(s.pdf(random_dirs(10, 14)), torch.full((10,), 1 / (4 * math.pi)))
    uv = dir_to_uv(d)
    bi = torch.clamp((uv[:, 1] * 16).long(), 0, 15)
    bj = torch.clamp((uv[:, 0] * 32).long(), 0, 31)
    counts = torch.bincount(bi * 32 + bj, minlength=512).numpy().astype(np.float64)
    assert _chi2_pvalue(counts, n * s.texel_probabilities().numpy()) > 1e-3
    # a constant pdf does not cancel sin θ: midpoint-rule error (π/(4·16))²/24 ≈ 1e-4
    assert _grid_integral(s) == pytest.approx(1.0, abs=3e-4)


def test_sun_1e5_brighter_than_sky():
    env = sun_map(row=20, col=40, sun=1e5, sky=1.0)
    s = env.sampler()
    n = 200_000
    d, pdf, rad = s.sample(torch.rand(n, 2, generator=torch.Generator().manual_seed(15)))
    assert torch.isfinite(pdf).all() and (pdf > 0).all()
    w = rad / pdf[:, None]
    assert torch.isfinite(w).all()
    uv = dir_to_uv(d)
    i = (uv[:, 1] * 64).long().clamp(0, 63)
    j = (uv[:, 0] * 128).long().clamp(0, 127)
    near = ((i - 20).abs() <= 1) & ((j - 40).abs() <= 1)
    probs = s.texel_probabilities()
    expect = probs[19:22, 39:42].sum().item()
    # sun share of the bilinear luminance·sinθ mass: the sun's hat has mass (1e5 - 1)·s20/(HW); the
    # constant sky's is the trapezoid rule over the node rows, Σ_k s_k - (s_0 + s_63)/4 per column
    # (the pole half-rows weigh the first and last texel row by 3/4). The 3x3 texels also hold
    # ~1e-4 of sky mass.
    sin_t = torch.sin((torch.arange(64, dtype=torch.float64) + 0.5) * math.pi / 64)
    sky = 128 * (sin_t.sum() - 0.25 * (sin_t[0] + sin_t[-1]))
    share = (1e5 - 1) * sin_t[20] / ((1e5 - 1) * sin_t[20] + sky)
    assert expect == pytest.approx(share.item(), rel=2e-4)
    frac = near.double().mean().item()
    assert abs(frac - expect) < 5 * math.sqrt(expect * (1 - expect) / n)
    est = w[:, 0].double()
    rel_sd = (est.std() / est.mean()).item()
    # pdf ∝ the bilinear luminance up to sin θ's variation between node rows (here < 1.3%), so
    # L/pdf is almost constant: the light-only estimate of ∫ L dω has a tiny spread and the mean
    # matches the map's power to the midpoint rule's O((π/H)²/24) and the MC error (~1e-4).
    print("relative s.d. of L/pdf", rel_sd)
    assert rel_sd < 0.05
    torch.testing.assert_close(est.mean(), env.total_power()[0].double(), rtol=1e-3, atol=0)


def test_pdf_proportional_to_bilinear_lookup(city):
    # pdf · 2π² · integral / lum(lookup) = bilinear(lum · s) / (bilinear(lum) · sin θ), a weighted
    # mean of the cell's two node-row sines over sin θ: inside [s_lo, s_hi] / sin θ in interior
    # cells; s_1 · 2Hv / sin(πv) ≈ 1 in the pole half-rows (density ∝ v there).
    for env in (city, random_map(16, 32, seed=21)):
        s = env.sampler()
        h, w = env.H, env.W
        sub = 8
        vs = (torch.arange(h * sub, dtype=torch.float64) + 0.5) / (h * sub)
        us = (torch.arange(w * sub, dtype=torch.float64) + 0.5) / (w * sub)
        vv, uu = torch.meshgrid(vs, us, indexing="ij")
        d = uv_to_dir(torch.stack((uu, vv), -1)).float()
        lum = luminance(env.lookup(d).double())
        ok = lum > 1e-6 * lum.max()
        ratio = s.pdf(d).double() * TWO_PI_SQ * float(s.integral) / lum
        sin_v = torch.sin(math.pi * vv)
        node = torch.sin((torch.arange(h, dtype=torch.float64) + 0.5) * math.pi / h)
        y = vv * h - 0.5
        r = torch.floor(y).long() + 1  # cell row; 0 and h: pole half-rows
        pole = (r <= 0) | (r >= h)
        lo = torch.minimum(node[(r - 1).clamp(0, h - 1)], node[r.clamp(0, h - 1)]) / sin_v
        hi = torch.maximum(node[(r - 1).clamp(0, h - 1)], node[r.clamp(0, h - 1)]) / sin_v
        tol = 2e-4  # float32 tables and lookups
        inner = ok & ~pole
        assert (ratio[inner] >= lo[inner] * (1 - tol)).all() and (ratio[inner] <= hi[inner] * (1 + tol)).all()
        t = torch.where(r <= 0, 2 * h * vv, 2 * h * (1 - vv))
        exp_pole = node[0] * t / sin_v
        torch.testing.assert_close(ratio[ok & pole], exp_pole[ok & pole], rtol=tol, atol=0)
        mid = ok & (vv > 0.25) & (vv < 0.75)
        dev = (ratio[mid] - 1).abs().max().item()
        lo_r, hi_r = ratio[ok].min().item(), ratio[ok].max().item()
        print(f"{h}x{w}: max |ratio - 1| for 45-135 deg: {dev:.4f}; overall {lo_r:.3f}..{hi_r:.3f}")
        assert dev <= 2 * math.pi / h  # |s_hi/s_lo - 1| <= (π/H) cot θ <= π/H there


def test_sampler_small_maps_chi2():
    # 1x1, 1xW and 2xW maps: only pole half-rows (H = 1) or no interior cell row of full height
    # between them (H = 2); exact texel probabilities against samples.
    for h, w, seed in ((1, 1, 1), (1, 5, 2), (2, 3, 3), (3, 1, 4)):
        env = random_map(h, w, seed=seed, lo=0.0)
        s = env.sampler()
        n = 40_000
        d, pdf, _ = s.sample(torch.rand(n, 2, generator=torch.Generator().manual_seed(seed)))
        assert torch.isfinite(pdf).all() and (pdf > 0).all()
        torch.testing.assert_close(s.pdf(d), pdf, rtol=1e-4, atol=0)
        uv = dir_to_uv(d)
        i = (uv[:, 1] * h).long().clamp(0, h - 1)
        j = (uv[:, 0] * w).long().clamp(0, w - 1)
        counts = torch.bincount(i * w + j, minlength=h * w).numpy().astype(np.float64)
        if h * w > 1:
            assert _chi2_pvalue(counts, n * s.texel_probabilities().numpy()) > 1e-3
        assert _grid_integral(s) == pytest.approx(1.0, abs=1e-4)


def test_pdf_positive_wherever_lookup_is_positive():
    data = torch.zeros(16, 32, 3)
    data[5, 7] = 10.0
    data[0, 3] = 1.0
    data[15, 31] = 2.0
    env = EnvMap(data)
    d = random_dirs(200_000, seed=16)
    lit = env.lookup(d).sum(-1) > 0
    assert lit.any()
    # the density is bilinear on the same cells as the lookup: it covers the interpolated
    # footprint of every bright texel, including the pole half-rows and the u wrap
    assert (env.sampler().pdf(d)[lit] > 0).all()
    # and vanishes where the lookup does (nothing is wasted on black cells)
    assert (env.sampler().pdf(d)[~lit] == 0).all()


def test_pdf_at_poles_and_degenerate_dirs_is_zero_not_nan(city):
    s = city.sampler()
    dirs = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [0.0, 0.0, 0.0], [1e-9, 0.0, 1.0]])
    p = s.pdf(dirs)
    assert torch.equal(p, torch.zeros(4))
    assert ENV_MIN_SIN_THETA > 1e-9
    near = torch.tensor([[1e-5, 0.0, 1.0]])
    assert torch.isfinite(s.pdf(near)).all() and s.pdf(near).item() > 0


@pytest.mark.cuda
def test_cuda_matches_cpu(city):
    u2 = torch.rand(50_000, 2, generator=torch.Generator().manual_seed(17))
    dc, pc, rc = city.sampler().sample(u2)
    gpu = city.to("cuda")
    dg, pg, rg = gpu.sampler().sample(u2.to("cuda"))
    # identical tables and bisection; only transcendental ulps differ between devices
    torch.testing.assert_close(dg.cpu(), dc, atol=1e-5, rtol=0)
    torch.testing.assert_close(pg.cpu(), pc, rtol=1e-4, atol=0)
    # radiance is a bilinear lookup at the sampled direction: a 1e-5 direction difference moves the
    # texel weights, so values near a bright texel edge differ by ~1e-4 relative (H100: max 3.4e-4)
    torch.testing.assert_close(rg.cpu(), rc, rtol=1e-3, atol=1e-5)
    torch.testing.assert_close(
        gpu.lookup(random_dirs(1000, 18).cuda()).cpu(), city.lookup(random_dirs(1000, 18))
    )


# --------------------------------------------------------------------------- table-driven sampler


def _reference_sample_pdf(s: EnvSampler, u2, dirs):
    """The sampler's inversion and pdf written per sample as the C++ twin does it (bisection over
    the tables, the four corners gathered one by one, the uniform fallback as a branch): what the
    table-driven searchsorted / one-gather path must reproduce bit for bit."""
    h, w = s.H, s.W
    g = s.node_weight.reshape(-1)
    m, cc = s.marginal_cdf, s.conditional_cdf.reshape(-1)

    def corners(r, c):
        c1 = (c + 1) % w
        return g[r * w + c], g[r * w + c1], g[(r + 1) * w + c], g[(r + 1) * w + c1]

    def span(r):
        return torch.where((r == 0) | (r == h), 0.5, 1.0)

    xi = u2.float().clamp(0.0, 1.0 - 2.0**-24)
    xi1, xi2 = xi[..., 0], xi[..., 1]
    if s.is_uniform:
        z = 1.0 - 2.0 * xi1
        rr = torch.sqrt((1.0 - z * z).clamp_min(0.0))
        phi = 2 * math.pi * xi2
        d = torch.stack((rr * torch.cos(phi), rr * torch.sin(phi), z), dim=-1)
    else:
        r = _find_interval(m, torch.zeros_like(xi1, dtype=torch.long), h + 1, xi1)
        e1 = EnvSampler._offset(xi1, m[r], m[r + 1])
        row = r * (w + 1)
        c = _find_interval(cc, row, w, xi2)
        e2 = EnvSampler._offset(xi2, cc[row + c], cc[row + c + 1])
        g00, g01, g10, g11 = corners(r, c)
        t = EnvSampler._lin(e1, g00 + g01, g10 + g11)
        fw = EnvSampler._lin(e2, g00 * (1.0 - t) + g10 * t, g01 * (1.0 - t) + g11 * t)
        lo = torch.where(r == 0, 0.0, torch.where(r == h, h - 0.5, r.float() - 0.5))
        d = uv_to_dir(torch.stack(((c.float() + 0.5 + fw) / w, (lo + t * span(r)) / h), dim=-1))
    x, y, z = dirs.unbind(-1)
    norm = torch.sqrt(x * x + y * y + z * z)
    if s.is_uniform:
        return d, torch.where(norm > 0, 1.0 / (4 * math.pi), 0.0)
    uv = dir_to_uv(dirs)
    xs = uv[..., 0] * w - 0.5
    xf = torch.floor(xs)
    fw = (xs - xf).clamp(0.0, 1.0)
    c = xf.long() % w
    ys = uv[..., 1] * h - 0.5
    yf = torch.floor(ys)
    top = ys < 0
    r = torch.where(top, 0.0, (yf + 1).clamp(max=h)).long()
    t = torch.where(top, uv[..., 1] * float(2 * h), torch.where(r == h, (ys - float(h - 1)) * 2.0, ys - yf))
    t = t.clamp(0.0, 1.0)
    g00, g01, g10, g11 = corners(r, c)
    val = (g00 * (1.0 - fw) + g01 * fw) * (1.0 - t) + (g10 * (1.0 - fw) + g11 * fw) * t
    mean = ((g00 + g01) + (g10 + g11)) * 0.25
    q = torch.where(mean > 0, val / torch.where(mean > 0, mean, 1.0), 1.0)
    base = r * (w + 1) + c
    pdf_uv = (m[r + 1] - m[r]) * (cc[base + 1] - cc[base]) * q * float(h * w) / span(r)
    sin_t = torch.sqrt(x * x + y * y) / torch.where(norm > 0, norm, 1.0)
    ok = sin_t > ENV_MIN_SIN_THETA
    pdf = pdf_uv / (2.0 * math.pi * math.pi * torch.where(ok, sin_t, 1.0))
    return d, torch.where(ok & (pdf >= 1e-12), pdf, 0.0)


def _maps_for_tables():
    g = torch.Generator().manual_seed(21)
    rows = torch.rand(32, 64, 3, generator=g)
    rows[3:7] = 0.0  # zero-mass cell rows: uniform conditional rows
    cols = torch.rand(16, 32, 3, generator=g)
    cols[:, 5:9] = 0.0  # zero-mass cells inside rows
    return {
        "random": EnvMap(torch.exp(2.0 * torch.randn(64, 128, 3, generator=g))),
        "sun": sun_map(h=13, w=29, row=5, col=7, sun=1e5, sky=0.5),
        "zero rows": EnvMap(rows),
        "zero cells": EnvMap(cols),
        "black": EnvMap.constant(0.0, 8, 16),
    }


@pytest.mark.parametrize("name", list(_maps_for_tables()))
@pytest.mark.parametrize("check_finite", [True, False])
def test_table_driven_sampler_equals_per_sample_reference(name, check_finite):
    env = _maps_for_tables()[name]
    s = EnvSampler(env, check_finite=check_finite)
    g = torch.Generator().manual_seed(22)
    u2 = torch.rand(50_000, 2, generator=g)
    # the ends of the domain, and -0 (its float bits carry the sign)
    u2[:4] = torch.tensor([[0.0, 0.0], [1.0 - 2.0**-24, 1.0 - 2.0**-24], [-0.0, -0.0], [1.0, 0.5]])
    # uniforms exactly on table entries: the search must pick the same side of a tie
    k = torch.randint(0, s.conditional_cdf.numel(), (2000,), generator=g)
    u2[4:2004, 0] = s.marginal_cdf[torch.randint(0, s.H + 1, (2000,), generator=g)].clamp(max=1 - 2**-24)
    u2[4:2004, 1] = s.conditional_cdf.reshape(-1)[k].clamp(max=1 - 2**-24)
    d = s.sample_dirs(u2)
    probe = torch.cat((d, random_dirs(20_000, seed=23), torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, -2.0]])))
    p = s.pdf(probe)  # before anything reads is_uniform: without checks, via the device-side flag
    d_ref, p_ref = _reference_sample_pdf(s, u2, probe)
    assert torch.equal(d, d_ref)
    assert torch.equal(p, p_ref)
    dd, pp, rad = s.sample(u2)
    assert torch.equal(dd, d) and torch.equal(pp, s.pdf(d)) and torch.equal(rad, env.lookup(d))
    assert s.is_uniform == (name == "black")


def test_sampler_without_checks_builds_the_same_tables():
    env = random_map(16, 32, seed=24, lo=0.1)
    a, b = EnvSampler(env), EnvSampler(env, check_finite=False)
    for key in ("node_weight", "row_integral", "integral", "marginal_cdf", "conditional_cdf"):
        assert torch.equal(getattr(a, key), getattr(b, key)), key
    assert b._uniform_host is None and b.is_uniform is False  # read lazily from the device flag
    bad = env.data.clone()
    bad[3, 4, 1] = math.nan
    with pytest.raises(ValueError, match="NaN"):
        EnvSampler(EnvMap(bad))
    EnvSampler(EnvMap(bad), check_finite=False)  # no check, no error (the training loop watches its loss)


def test_lookup_one_gather_matches_bilinear_formula():
    env = random_map(9, 20, seed=25)
    d = torch.cat((random_dirs(5000, seed=26), torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]])))
    uv = dir_to_uv(d)
    x = uv[:, 0] * env.W - 0.5
    y = (uv[:, 1] * env.H - 0.5).clamp(0.0, env.H - 1.0)
    x0, y0 = torch.floor(x), torch.floor(y).clamp(max=env.H - 1)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    j0 = x0.long() % env.W
    j1 = (j0 + 1) % env.W
    i0 = y0.long()
    i1 = (i0 + 1).clamp(max=env.H - 1)
    t = env.data
    ref = (t[i0, j0] * (1 - fx) + t[i0, j1] * fx) * (1 - fy) + (t[i1, j0] * (1 - fx) + t[i1, j1] * fx) * fy
    assert torch.equal(env.lookup(d), ref)
