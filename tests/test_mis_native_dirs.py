"""mis_samples(backend="native"): the sampling block (directions, pdfs, balance weights) from the
``mis_directions`` kernel against the torch block, per sample; the estimate and its gradients
(materials and the light callback's env) with arbitrary pixel ids; error paths."""

import os

import pytest
import torch
from shading_helpers import random_gbuffer

from irgspp import native_info
from irgspp.envmap import EnvMap
from irgspp.shading.mis import env_light, mis_estimate, mis_samples

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
needs_native = pytest.mark.skipif(
    "mis_directions" not in native_info()["ops"], reason="irgspp._C without mis_directions"
)


@pytest.fixture(scope="module")
def sun_env():
    return EnvMap.from_file(os.path.join(ROOT, "assets", "envmaps", "sunrise.exr")).resampled(32, 64)


def _inputs(p, seed, device="cpu"):
    gb = random_gbuffer(p, seed, backfacing=0.1)
    gb["roughness"][:4] = torch.tensor([0.0, 1.0, 1e-4, 0.5])  # the GGX clamp and ends
    # Sparse, repeated and large pixel ids (stage 2's random foreground pixels).
    pix = torch.randint(0, 2**40, (p,), generator=torch.Generator().manual_seed(seed))
    pix[1] = pix[0]
    return {k: v.to(device) for k, v in gb.items()}, pix.to(device)


def _agree(a: torch.Tensor, b: torch.Tensor, frac: float, rtol: float = 1e-4, atol: float = 1e-6) -> None:
    ok = torch.isclose(a, b, rtol=rtol, atol=atol)
    ok = ok.all(-1) if ok.dim() > 2 else ok
    got = float(ok.double().mean())
    assert got >= frac, f"only {got:.5f} agree"


@needs_native
@pytest.mark.parametrize("counts", [(8, 4, 4), (0, 8, 0), (0, 0, 6), (5, 0, 0)])
def test_native_samples_match_reference(sun_env, counts):
    gb, pix = _inputs(3000, 1)
    sampler = sun_env.sampler()
    kw = dict(light=env_light(sun_env), counts=counts, seed=77, light_sampler=sampler, pixel=pix)
    ref = mis_samples(**gb, **kw)
    nat = mis_samples(**gb, **kw, backend="native")
    for k in ("dir", "local", "pdf", "fcos", "radiance", "contrib"):
        assert nat[k].shape == ref[k].shape, k
        # Rare 1-ulp differences of transcendental functions may move a sample into another
        # env texel (radiance, light pdf); every other sample agrees to float32 rounding.
        _agree(nat[k], ref[k], 0.999)
    _agree(nat["weight"], ref["weight"], 0.999, atol=1e-9)
    assert float(((nat["weight"] == 0) == (ref["weight"] == 0)).double().mean()) >= 0.999
    nl = counts[2]
    if nl:  # same pixel id, same uniforms: the same env samples (world directions)
        assert torch.equal(nat["dir"][0, -nl:], nat["dir"][1, -nl:])


@needs_native
def test_kernel_direction_factors_equal_fixed_dirs(sun_env):
    from irgspp.shading.bsdf import fixed_dirs, ggx_alpha

    gb, pix = _inputs(4000, 7)
    s = sun_env.sampler()
    d, loc, pdf, w, wo_l, fac = torch.ops.irgspp.mis_directions(
        gb["normal"], gb["wo"], gb["roughness"], sun_env.data, s.marginal_cdf, s.conditional_cdf,
        s.cell_table, s.uniform_flag, 8, 4, 4, 11, pix,
    )  # fmt: skip
    ref = fixed_dirs(wo_l[:, None], loc, ggx_alpha(gb["roughness"])[:, None], with_grad=True)
    for k, name in enumerate(("zd", "scal", "w", "dscal")):
        got, exp = fac[..., k], getattr(ref, name)
        scale = float(exp.abs().max())
        # D at small alpha is stiff (|dscal| up to ~1e9): compare relative to each value's size.
        bad = (got - exp).abs() > 1e-5 * exp.abs() + 1e-6 * scale
        assert float(bad.double().mean()) <= 1e-3, (name, int(bad.sum()))
        assert torch.isfinite(got).all(), name


@needs_native
def test_native_estimate_and_gradients(sun_env):
    gb, pix = _inputs(2000, 2)
    sampler = sun_env.sampler()
    w = torch.randn(2000, 3, generator=torch.Generator().manual_seed(3))

    def run(backend):
        mats = {k: gb[k].clone().requires_grad_() for k in ("albedo", "roughness", "metallic")}
        env = EnvMap(sun_env.data.clone().requires_grad_())
        est = mis_estimate(
            gb["normal"], gb["wo"], **mats, light=env_light(env), counts=(8, 4, 4), seed=5,
            light_sampler=sampler, pixel=pix, backend=backend,
        )  # fmt: skip
        grads = torch.autograd.grad((est * w).sum(), [*mats.values(), env.data])
        return est.detach(), grads

    e_ref, g_ref = run("reference")
    e_nat, g_nat = run("native")
    _agree(e_nat, e_ref, 0.999, rtol=2e-4, atol=1e-5)
    for a, b in zip(g_nat, g_ref, strict=True):
        assert torch.isfinite(a).all()
        rel = float((a - b).norm() / b.norm())
        assert rel < 2e-4, rel  # 2e-6 measured; a sample that changed texel moves a sum slightly


@needs_native
def test_native_errors(sun_env):
    gb, pix = _inputs(10, 4)
    kw = dict(light=env_light(sun_env), counts=(2, 2, 2), seed=1, pixel=pix, backend="native")
    with pytest.raises(TypeError, match="EnvSampler"):
        mis_samples(**gb, **kw, light_sampler=object())
    with pytest.raises(TypeError, match="float32"):
        mis_samples(**{**gb, "roughness": gb["roughness"].double()}, **kw, light_sampler=sun_env.sampler())
    with pytest.raises(ValueError, match="backend"):
        mis_samples(**gb, **{**kw, "backend": "fast"}, light_sampler=sun_env.sampler())


@pytest.mark.cuda
@needs_native
def test_native_cuda_matches_cpu(sun_env):
    if not native_info()["cuda"]:
        pytest.skip("built without CUDA kernels")
    gb, pix = _inputs(20000, 6)
    kw = dict(counts=(8, 4, 4), seed=9, backend="native")
    cpu = mis_samples(**gb, light=env_light(sun_env), light_sampler=sun_env.sampler(), pixel=pix, **kw)
    dev = torch.device("cuda")
    env_d = sun_env.to(dev)
    gbd = {k: v.to(dev) for k, v in gb.items()}
    gpu = mis_samples(**gbd, light=env_light(env_d), light_sampler=env_d.sampler(), pixel=pix.to(dev), **kw)
    for k in ("dir", "local", "pdf", "contrib"):
        _agree(gpu[k].cpu(), cpu[k], 0.999)
    _agree(gpu["weight"].cpu(), cpu["weight"], 0.999, atol=1e-9)
