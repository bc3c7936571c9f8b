"""MIS estimator: closed forms, convergence to a brute-force reference under real HDR maps,
the paper's goal vs the stratified baseline, stiff cases, detached weights, light callback."""

import math
import os

import pytest
import torch
from mis_stats import bootstrap, expected_variance, material_subsets, mis_counts, rmse_ratio
from shading_helpers import random_gbuffer

from irgspp.envmap import EnvMap, uv_to_dir
from irgspp.numerics import luminance, safe_normalize
from irgspp.shading.bsdf import base_reflectance, ggx_alpha
from irgspp.shading.mis import env_light, mis_estimate, mis_samples, stratified_estimate
from irgspp.shading.native import shade_env_mis, shade_env_stratified
from irgspp.shading.sampling import frame_from_normal, pdf_cosine, pdf_ggx_vndf, to_local
from irgspp.shading.splitsum import fg_lookup

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _env(name, h=64):
    return EnvMap.from_file(os.path.join(ROOT, "assets", "envmaps", f"{name}.exr")).resampled(h, 2 * h)


def _seeds(fn, k):
    est = torch.stack([fn(s) for s in range(k)])
    return est.mean(0), est.std(0) / k**0.5


def test_lambert_constant_env_closed_form():
    gb = random_gbuffer(256, 0)
    env = EnvMap.constant(2.5, 8, 16)
    # Cosine sampling of Lambert under a constant env is exact per sample.
    out = mis_estimate(**gb, light=env_light(env), counts=(16, 0, 0), seed=0, lobes="diffuse")
    exp = (1 - gb["metallic"])[:, None] * gb["albedo"] * 2.5
    torch.testing.assert_close(out, exp, rtol=1e-5, atol=1e-6)
    # With all three strategies: unbiased, within 4σ (σ from 16 seeds).
    s = env.sampler()
    m, sd = _seeds(
        lambda k: mis_estimate(
            **gb, light=env_light(env), counts=(8, 4, 4), seed=k, light_sampler=s, lobes="diffuse"
        ),
        16,
    )
    z = ((m - exp) / (sd + 1e-7)).abs()
    assert float(z.max()) < 5 and float((z**2).mean()) < 2


def test_full_brdf_constant_env_matches_fg_table():
    # L · ((1-m)·albedo + F0·A + B): the specular part is the white-furnace energy of our BRDF.
    gb = random_gbuffer(128, 1, rough=(0.2, 1.0))
    env = EnvMap.constant(1.0, 8, 16)
    s = env.sampler()
    m, sd = _seeds(
        lambda k: mis_estimate(**gb, light=env_light(env), counts=(32, 16, 16), seed=k, light_sampler=s), 16
    )
    mu = (gb["normal"] * gb["wo"]).sum(-1)
    a, b = fg_lookup(mu, gb["roughness"])
    exp = (
        (1 - gb["metallic"])[:, None] * gb["albedo"]
        + base_reflectance(gb["albedo"], gb["metallic"]) * a[:, None]
        + b[:, None]
    )
    # Table interpolation error ~1e-3 on top of MC noise.
    z = ((m - exp).abs() - 2e-3).clamp_min(0) / (sd + 1e-7)
    assert float(z.max()) < 5, float(z.max())


def _converge(env_name, p, k, counts, ref_n, h):
    env = _env(env_name, h)
    s = env.sampler()
    gb = random_gbuffer(p, 7, rough=(0.25, 1.0))
    light = env_light(env)
    # Brute force: stratified uniform hemisphere, ref_n strata per pixel, 4 independent seeds.
    refs = torch.stack(
        [stratified_estimate(**gb, light=light, n_samples=ref_n // 4, seed=100 + i) for i in range(4)]
    )
    ref, ref_sd = refs.mean(0), refs.std(0) / 2
    m, sd = _seeds(lambda i: mis_estimate(**gb, light=light, counts=counts, seed=i, light_sampler=s), k)
    z = (m - ref).abs() / (sd**2 + ref_sd**2).sqrt().clamp_min(1e-6)
    return z


@pytest.mark.parametrize("env_name", ["sunrise", "courtyard"])
def test_converges_to_brute_force_reference(env_name):
    z = _converge(env_name, p=32, k=16, counts=(16, 8, 8), ref_n=65536, h=32)
    assert float(z.max()) < 5 and float((z**2).mean()) < 2.5, (float(z.max()), float((z**2).mean()))


@pytest.mark.slow
@pytest.mark.parametrize("env_name", ["sunrise", "courtyard", "city", "forest"])
def test_converges_to_brute_force_reference_1e6(env_name):
    z = _converge(env_name, p=64, k=32, counts=(64, 32, 32), ref_n=1_048_576, h=128)
    assert float(z.max()) < 5 and float((z**2).mean()) < 2.0, (float(z.max()), float((z**2).mean()))


def test_balance_weight_is_one_over_count_weighted_pdf_sum():
    # Eq. 6 with m_i = n_i p_i / Σ_k n_k p_k: every sample, whichever strategy drew it, is
    # weighted 1 / Σ_k n_k p_k with ALL three strategies' pdfs at its direction (multi-sample MIS,
    # not one-sample MIS with a strategy-selection probability).
    env = _env("sunrise", 32)
    s = env.sampler()
    gb = random_gbuffer(64, 12, rough=(0.0, 0.3))
    counts = (5, 3, 2)
    out = mis_samples(**gb, light=env_light(env), counts=counts, seed=3, light_sampler=s)
    n, v = safe_normalize(gb["normal"]), safe_normalize(gb["wo"])  # as mis.py's shading frame
    t, b = frame_from_normal(n)
    wo = to_local(v, t, b, n).unsqueeze(1)
    wi = out["local"]
    p = torch.stack(
        (pdf_cosine(wi), pdf_ggx_vndf(wo, wi, ggx_alpha(gb["roughness"]).unsqueeze(-1)), s.pdf(out["dir"])),
        -1,
    )
    torch.testing.assert_close(out["pdf"], p, rtol=1e-5, atol=0)
    den = 5 * p[..., 0] + 3 * p[..., 1] + 2 * p[..., 2]
    own = torch.cat((p[:, :5, 0], p[:, 5:8, 1], p[:, 8:, 2]), dim=1)
    w = torch.where(own > 0, 1 / den, torch.zeros_like(den))
    torch.testing.assert_close(out["weight"], w, rtol=1e-5, atol=0)
    assert float((out["weight"] > 0).double().mean()) > 0.9


def test_env_sampler_sun_mass_matches_map():
    # The light strategy must put the sun's share of the map's power on the sun: the probability
    # of each texel around the sun equals that texel's share of ∫ lum(lookup(ω)) dω (the bilinear
    # lookup spreads a one-texel sun over its 3x3 neighbourhood), by 16x16 sub-texel quadrature.
    env = _env("sunrise", 128)
    s = env.sampler()
    h, w = env.H, env.W
    k = 16
    prob = s.texel_probabilities()
    i0, j0 = divmod(int(prob.argmax()), w)
    f = (torch.arange(k, dtype=torch.float64) + 0.5) / k
    di, dj = torch.meshgrid(torch.arange(-3, 4), torch.arange(-3, 4), indexing="ij")
    vv = ((i0 + di)[..., None, None] + f[:, None]) / h  # [7, 7, k, 1]
    uu = ((j0 + dj)[..., None, None] + f[None, :]) / w  # [7, 7, 1, k]
    vv, uu = torch.broadcast_tensors(vv, uu)
    d = uv_to_dir(torch.stack((uu, vv), -1)).float()
    lum = luminance(env.lookup(d).double())
    dom = torch.sin(math.pi * vv) * (2 * math.pi / (w * k)) * (math.pi / (h * k))
    local = (lum * dom).sum((-1, -2))
    # Total ∫ lum dω of the map by the texel rule of the sampler's own tables.
    total = float(s.integral) * 2 * math.pi * math.pi
    share = local / total
    got = prob[i0 - 3 : i0 + 4, j0 - 3 : j0 + 4]
    print("sun 3x3 share: map", float(share[2:5, 2:5].sum()), "sampler", float(got[2:5, 2:5].sum()))
    assert float(share[2:5, 2:5].sum()) > 0.5  # sunrise really is sun-dominated
    torch.testing.assert_close(got, share, rtol=0.02, atol=2e-5)


def test_expected_variance_formulas_match_repetitions():
    # tests/mis_stats.py's per-pixel variances (closed forms estimated with an MIS probe) against
    # the empirical variance over R independent seeds, on pixels whose errors are light-tailed
    # (diffuse-sky map, low gloss), for MIS, cosine-only and stratified at square and non-square
    # strata grids. σ of the pooled empirical variance ~ sqrt(2/R) ≈ 2%; probe noise ~ 3%.
    env = _env("courtyard", 64)
    s = env.sampler()
    gb = random_gbuffer(48, 21, rough=(0.4, 1.0), metal=(0.0, 0.3))
    nrs = [8, 16]
    ev = expected_variance(gb, env, s, nrs, probe=(1024, 512, 512))
    R = 1500
    rep = {k: v.repeat(R, *([1] * (v.dim() - 1))) for k, v in gb.items()}
    for i, n in enumerate(nrs):
        runs = {
            "MIS": shade_env_mis(**rep, envmap=env, counts=mis_counts(n), seed=5, sampler=s),
            "cosine": shade_env_mis(**rep, envmap=env, counts=(n, 0, 0), seed=5, sampler=s),
            "stratified": shade_env_stratified(**rep, envmap=env, n_samples=n, seed=5),
        }
        for name, x in runs.items():
            emp = x.double().reshape(R, 48, 3).var(0).mean(-1)
            r = float(ev[name][i].sum() / emp.sum())
            print(name, n, "expected / empirical variance", r)
            assert abs(r - 1) < 0.12, (name, n, r)


def test_expected_variance_of_mis_on_sun_reflecting_pixels():
    # The pixels that dominate the goal's MIS error: glossy lobes 0.5-5 degrees from the sun of
    # the sunrise map. MIS is light-tailed there (its per-sample terms are bounded), so R seeds
    # pin its variance down and must agree with the closed form.
    env = _env("sunrise", 128)
    s = env.sampler()
    i, j = divmod(int(s.texel_probabilities().argmax()), env.W)
    sun = uv_to_dir(torch.tensor([(j + 0.5) / env.W, (i + 0.5) / env.H], dtype=torch.float64))
    g = torch.Generator().manual_seed(8)
    p = 24
    delta = torch.deg2rad(torch.linspace(0.5, 5.0, p, dtype=torch.float64))
    axis = torch.nn.functional.normalize(
        torch.linalg.cross(sun.expand(p, 3), torch.randn(p, 3, generator=g, dtype=torch.float64)), dim=-1
    )
    # the reflected direction: the sun rotated by delta about a random axis orthogonal to it
    refl = (
        sun * torch.cos(delta)[:, None]
        + torch.linalg.cross(axis, sun.expand(p, 3)) * torch.sin(delta)[:, None]
    )
    wo = torch.nn.functional.normalize(torch.randn(p, 3, generator=g, dtype=torch.float64), dim=-1)
    wo = torch.where((wo @ sun)[:, None] < -0.3, -wo, wo)
    gb = {
        "normal": torch.nn.functional.normalize(refl + wo, dim=-1).float(),
        "wo": wo.float(),
        "albedo": torch.rand(p, 3, generator=g),
        "roughness": 0.05 + 0.15 * torch.rand(p, generator=g),
        "metallic": torch.rand(p, generator=g),
    }
    ev = expected_variance(gb, env, s, [16], probe=(1024, 512, 512))
    R = 1500
    rep = {k: v.repeat(R, *([1] * (v.dim() - 1))) for k, v in gb.items()}
    x = shade_env_mis(**rep, envmap=env, counts=mis_counts(16), seed=9, sampler=s)
    emp = x.double().reshape(R, p, 3).var(0).mean(-1)
    r = float(ev["MIS"][0].sum() / emp.sum())
    print("sun-reflecting pixels: MIS expected / empirical variance", r, "sd", emp.sqrt().tolist())
    assert abs(r - 1) < 0.12, r


GOAL_NRS = (4, 16, 64)


def _goal_population(p: int, seed: int, probe=(128, 64, 64)):
    env = _env("sunrise", 128)
    gb = random_gbuffer(p, seed, rough=(0.0, 0.2))
    return gb, expected_variance(gb, env, env.sampler(), GOAL_NRS, probe=probe)


@pytest.fixture(scope="module")
def goal_population():
    return _goal_population(2048, 2024)


def _goal_check(name, vm, vs, mask=None):
    """Criterion of the goal test (see its docstring) on the pixels in mask (default: all);
    prints the numbers, returns the upper bounds."""
    mask = torch.ones(vm.shape[1], dtype=torch.bool) if mask is None else mask
    point, lo, hi = bootstrap(rmse_ratio, [vm, vs], mask=mask)
    keep = mask & (vs[1] < torch.quantile(vs[1][mask], 0.99))
    tp, tlo, thi = bootstrap(rmse_ratio, [vm, vs], mask=keep)
    for i, n in enumerate(GOAL_NRS):
        print(
            f"{name} ({int(mask.sum())} px) Nr={n}: RMSE MIS {float(vm[i][mask].mean().sqrt()):.4g} "
            f"strat {float(vs[i][mask].mean().sqrt()):.4g} ratio {float(point[i]):.4f} [{float(lo[i]):.4f}, "
            f"{float(hi[i]):.4f}]; without the top 1%: {float(tp[i]):.4f} "
            f"[{float(tlo[i]):.4f}, {float(thi[i]):.4f}]"
        )
    return hi, thi


def test_goal_mis_quarter_of_stratified_rmse_glossy_sun(goal_population):
    """Goal of issue 5, with a stated statistical criterion.

    Population: shading points with normals uniform on the sphere, view directions uniform over
    the hemisphere the normal faces, roughness U(0, 0.2), metallic U(0, 1), albedo U(0, 1)^3,
    under the sun-dominated "sunrise" map (56% of its power in one 128x256 texel). For each of
    P = 2048 pixels the exact expected squared error of MIS (Nr split 2:1:1) and of the
    stratified baseline (Nr strata) comes from tests/mis_stats.py (closed forms over an MIS
    probe, checked against repetitions above): in effect infinitely many seeds per pixel, so the
    only randomness left is which pixels were drawn. Criterion, at Nr = 4, 16 and 64: the upper
    end of the 95% percentile-bootstrap interval (2000 pixel resamples) of RMSE(MIS) /
    RMSE(stratified) = sqrt(Σ_p Var_MIS / Σ_p Var_strat) is <= 1/4, and so is the same ratio
    with the 1% of pixels of largest stratified variance removed (a statistic that does not rest
    on the handful of sun-reflecting pixels where the baseline is catastrophic).
    """
    gb, ev = goal_population
    hi, thi = _goal_check("r in [0, 0.2]", ev["MIS"], ev["stratified"])
    assert (hi <= 0.25).all() and (thi <= 0.25).all(), (hi, thi)


def test_goal_holds_per_roughness_band(goal_population):
    # The same criterion on each roughness band of the goal population (~500-1000 px each).
    gb, ev = goal_population
    r = gb["roughness"]
    for lo, hi_r in ((0.0, 0.05), (0.05, 0.1), (0.1, 0.2)):
        m = (r >= lo) & (r < hi_r)
        hi, thi = _goal_check(f"r in [{lo}, {hi_r})", ev["MIS"], ev["stratified"], m)
        assert (hi <= 0.25).all() and (thi <= 0.25).all(), (lo, hi_r, hi, thi)


@pytest.mark.slow
def test_goal_large_population_subsets():
    # 16384 px and a finer probe; the criterion on every subset a reviewer might suspect.
    gb, ev = _goal_population(16384, 77, probe=(256, 128, 128))
    env = _env("sunrise", 128)
    i, j = divmod(int(env.sampler().texel_probabilities().argmax()), env.W)
    sun = uv_to_dir(torch.tensor([(j + 0.5) / env.W, (i + 0.5) / env.H])).float()
    subsets = material_subsets(gb, sun)
    for name, mask in subsets.items():
        hi, thi = _goal_check(name, ev["MIS"], ev["stratified"], mask)
        assert (hi <= 0.25).all() and (thi <= 0.25).all(), (name, hi, thi)


@pytest.mark.parametrize("case", ["rough_min", "rough_max", "grazing_v", "metal0", "metal1", "sun", "black"])
def test_stiff_cases_finite_values_and_gradients(case):
    p = 64
    gb = random_gbuffer(p, 3)
    env_data = torch.full((16, 32, 3), 0.5)
    if case == "sun":
        env_data[3, 7] = 0.5e5
    if case == "black":
        env_data.zero_()
    env_data.requires_grad_(True)
    env = EnvMap(env_data)
    if case == "rough_min":
        gb["roughness"] = torch.full((p,), 1e-4)
    if case == "rough_max":
        gb["roughness"] = torch.ones(p)
    if case == "grazing_v":
        n = gb["normal"]
        tang = torch.nn.functional.normalize(torch.linalg.cross(n, torch.randn(p, 3)), dim=-1)
        eps = torch.logspace(-9, -1, p)[:, None]
        gb["wo"] = torch.nn.functional.normalize(tang + eps * n, dim=-1)
    if case in ("metal0", "metal1"):
        gb["metallic"] = torch.full((p,), float(case[-1]))
    leaves = {k: gb[k].clone().requires_grad_(True) for k in ("albedo", "roughness", "metallic")}
    gb.update(leaves)
    out = mis_estimate(**gb, light=env_light(env), counts=(8, 4, 4), seed=0, light_sampler=env.sampler())
    assert torch.isfinite(out).all()
    out.sum().backward()
    for k, v in leaves.items():
        assert v.grad is not None and torch.isfinite(v.grad).all(), k
    assert torch.isfinite(env_data.grad).all()
    if case == "black":
        assert float(out.abs().max()) == 0.0


def test_grazing_light_and_weights_detached():
    gb = random_gbuffer(32, 4)
    gb["roughness"] = gb["roughness"].clone().requires_grad_(True)
    env = EnvMap.constant(1.0, 8, 16)
    out = mis_samples(**gb, light=env_light(env), counts=(4, 4, 4), seed=0, light_sampler=env.sampler())
    assert out["weight"].grad_fn is None and out["pdf"].grad_fn is None and out["dir"].grad_fn is None
    assert out["contrib"].grad_fn is not None
    assert torch.isfinite(out["contrib"]).all() and (out["weight"] >= 0).all()


def test_light_callback_visibility():
    gb = random_gbuffer(64, 5)
    env = EnvMap.constant(1.0, 8, 16)
    s = env.sampler()

    def occluded_below(dirs):  # an infinite ground plane z < 0 that is black
        return env.lookup(dirs), (dirs[..., 2] > 0).to(dirs.dtype)

    full = mis_estimate(**gb, light=env_light(env), counts=(8, 4, 4), seed=0, light_sampler=s)
    occ = mis_estimate(**gb, light=occluded_below, counts=(8, 4, 4), seed=0, light_sampler=s)
    assert torch.isfinite(occ).all() and (occ <= full + 1e-6).all()
    with pytest.raises(ValueError, match="light"):
        mis_estimate(**gb, light=lambda d: (d, d), counts=(1, 1, 1), seed=0, light_sampler=s)
    with pytest.raises(ValueError, match="light_sampler"):
        mis_estimate(**gb, light=env_light(env), counts=(1, 1, 1), seed=0)
