"""Native shading ops vs the torch estimator, per sample and per pixel, with the same RNG stream."""

import math
import os
import re

import pytest
import torch
from shading_helpers import random_gbuffer

from irgspp import envmap as envmod
from irgspp.envmap import EnvMap
from irgspp.shading import native
from irgspp.shading.mis import env_light, mis_estimate, mis_samples, stratified_estimate

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def sun_env():
    return EnvMap.from_file(os.path.join(ROOT, "assets", "envmaps", "sunrise.exr")).resampled(64, 128)


def _gb(p, seed, device="cpu"):
    gb = random_gbuffer(p, seed, backfacing=0.1)
    return {k: v.to(device) for k, v in gb.items()}


def _compare_samples(t, n, valid_frac=0.999):
    # Samples agree to float32 rounding except where transcendental functions (sin, cos, atan2
    # differ by 1 ulp between libm and torch's vector code) flip a discrete texel choice; those
    # are rare and counted. Invalid samples (weight 0) contribute exactly 0 on both sides.
    close = torch.ones(t["weight"].shape, dtype=torch.bool)
    for k in ("dir", "pdf", "fcos", "radiance", "contrib"):
        ok = torch.isclose(n[k], t[k], rtol=1e-4, atol=1e-6).all(-1)
        close &= ok
    close &= torch.isclose(n["weight"], t["weight"], rtol=1e-4, atol=1e-9)
    frac = float(close.double().mean())
    assert frac >= valid_frac, f"only {frac:.5f} of samples agree"
    both_zero = (t["weight"] == 0) == (n["weight"] == 0)
    assert float(both_zero.double().mean()) >= valid_frac


@pytest.mark.parametrize("counts", [(8, 4, 4), (16, 0, 0), (0, 8, 0), (0, 0, 8), (3, 5, 7)])
def test_cpu_matches_torch_per_sample(sun_env, counts):
    gb = _gb(512, 1)
    s = sun_env.sampler()
    t = mis_samples(
        **gb, light=env_light(sun_env), counts=counts, seed=9, light_sampler=s, pixel=torch.arange(512) + 1000
    )
    n = native.mis_sample_debug(**gb, envmap=sun_env, counts=counts, seed=9, sampler=s, pixel_offset=1000)
    _compare_samples(t, n)


def test_cpu_matches_torch_per_pixel(sun_env):
    gb = _gb(2048, 2)
    s = sun_env.sampler()
    for counts in ((8, 4, 4), (16, 8, 8)):
        t = mis_estimate(**gb, light=env_light(sun_env), counts=counts, seed=3, light_sampler=s)
        n = native.shade_env_mis(**gb, envmap=sun_env, counts=counts, seed=3, sampler=s)
        # fp32 summation order (pairwise in torch, sequential in C++) and rare texel flips.
        close = torch.isclose(n, t, rtol=2e-4, atol=1e-5).all(-1)
        assert float(close.double().mean()) >= 0.998, float(close.double().mean())
        assert torch.isfinite(n).all()
    t = stratified_estimate(**gb, light=env_light(sun_env), n_samples=16, seed=3)
    n = native.shade_env_stratified(**gb, envmap=sun_env, n_samples=16, seed=3)
    torch.testing.assert_close(n, t, rtol=2e-4, atol=1e-5)


def test_uniform_and_black_env():
    gb = _gb(256, 3)
    for env in (EnvMap.constant(0.0, 8, 16), EnvMap.constant(1.5, 8, 16)):
        s = env.sampler()
        t = mis_samples(**gb, light=env_light(env), counts=(4, 4, 4), seed=1, light_sampler=s)
        n = native.mis_sample_debug(**gb, envmap=env, counts=(4, 4, 4), seed=1, sampler=s)
        _compare_samples(t, n)
        assert torch.isfinite(n["contrib"]).all()


def test_env_constants_mirror_python():
    # Constants of env_sampling.h that mirror private values of irgspp/envmap.py.
    text = open(os.path.join(ROOT, "csrc", "include", "irgspp", "env_sampling.h")).read()
    one = float(re.search(r"ENV_ONE_MINUS_EPS = ([0-9.e+-]+)f;", text).group(1))
    assert torch.tensor(one, dtype=torch.float32).item() == envmod._ONE_MINUS_EPS
    two_pi_sq = float(re.search(r"ENV_TWO_PI_SQ = ([0-9.e+-]+)f;", text).group(1))
    assert torch.tensor(two_pi_sq, dtype=torch.float32).item() == torch.tensor(2.0 * math.pi**2).item()


def test_native_env_samples_chi2(sun_env):
    # Light-only samples binned by texel against the sampler's exact texel probabilities.
    from scipy import stats

    env = sun_env.resampled(16, 32)
    s = env.sampler()
    p = 40000
    gb = _gb(p, 4)
    out = native.mis_sample_debug(**gb, envmap=env, counts=(0, 0, 4), seed=2, sampler=s)
    d = out["dir"].reshape(-1, 3)
    uv = envmod.dir_to_uv(d)
    j = (uv[:, 0] * env.W).long().clamp(0, env.W - 1)
    i = (uv[:, 1] * env.H).long().clamp(0, env.H - 1)
    obs = torch.bincount(i * env.W + j, minlength=env.H * env.W).double()
    exp = s.texel_probabilities().reshape(-1) * len(d)
    keep = exp > 5
    o, e = obs[keep], exp[keep]
    o = torch.cat((o, obs[~keep].sum()[None]))
    e = torch.cat((e, exp[~keep].sum()[None]))
    e[-1] += o.sum() - e.sum()
    assert stats.chisquare(o.numpy(), e.numpy()).pvalue > 1e-3


def test_bad_inputs(sun_env):
    gb = _gb(8, 5)
    with pytest.raises(ValueError, match="roughness"):
        native.shade_env_mis(**{**gb, "roughness": torch.zeros(7)}, envmap=sun_env, counts=(1, 1, 1), seed=0)
    with pytest.raises(TypeError, match="float32"):
        native.shade_env_mis(
            **{**gb, "albedo": gb["albedo"].double()}, envmap=sun_env, counts=(1, 1, 1), seed=0
        )
    with pytest.raises(ValueError, match="counts"):
        native.shade_env_mis(**gb, envmap=sun_env, counts=(0, 0, 0), seed=0)
    with pytest.raises(ValueError, match="seed"):
        native.shade_env_mis(**gb, envmap=sun_env, counts=(1, 1, 1), seed=-1)


@pytest.mark.cuda
@pytest.mark.parametrize("counts", [(8, 4, 4), (256, 128, 128)])
def test_cuda_matches_cpu_and_torch(sun_env, counts):
    import irgspp

    assert irgspp.native_info()["cuda"], "CUDA kernels were not built"
    gb = _gb(4096, 6)
    s = sun_env.sampler()
    cpu = native.shade_env_mis(**gb, envmap=sun_env, counts=counts, seed=5, sampler=s)
    envc = sun_env.to("cuda")
    sc = envc.sampler()
    gbc = {k: v.cuda() for k, v in gb.items()}
    gpu = native.shade_env_mis(**gbc, envmap=envc, counts=counts, seed=5, sampler=sc).cpu()
    # CUDA contracts a*b+c into FMAs and its sinf/cosf/atan2f differ by ~1-2 ulp: per-pixel
    # agreement to ~1e-4 relative, except rare texel flips.
    close = torch.isclose(gpu, cpu, rtol=5e-4, atol=1e-5).all(-1)
    bad = (~close).nonzero().flatten()[:5]
    print("mismatching pixels", bad.tolist(), gpu[bad], cpu[bad])
    assert float(close.double().mean()) >= 0.995
    # Per sample on a small subset (debug op), CUDA vs torch on CPU.
    small = {k: v[:256] for k, v in gb.items()}
    t = mis_samples(**small, light=env_light(sun_env), counts=(8, 4, 4), seed=5, light_sampler=s)
    n = native.mis_sample_debug(
        **{k: v.cuda() for k, v in small.items()}, envmap=envc, counts=(8, 4, 4), seed=5, sampler=sc
    )
    _compare_samples(t, {k: v.cpu() for k, v in n.items()}, valid_frac=0.995)
    st_c = native.shade_env_stratified(**gbc, envmap=envc, n_samples=32, seed=5).cpu()
    st = native.shade_env_stratified(**gb, envmap=sun_env, n_samples=32, seed=5)
    torch.testing.assert_close(st_c, st, rtol=5e-4, atol=1e-5)
