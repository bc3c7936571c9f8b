"""Unit checks of the training stages on the tiny scene (quarter resolution, a few hundred splats):
densification keeps the optimizer consistent, stage-2 gradients reach materials and light, the
2DGRT light callback shadows, switches do what the config says."""

from __future__ import annotations

import dataclasses
import math
import os

import pytest
import torch

from irgspp import native_info
from irgspp.envmap import EnvMap
from irgspp.train.common import load_train_data
from irgspp.train.config import DataConfig, Stage1Config, Stage2Config

pytestmark = pytest.mark.skipif(not native_info()["built"], reason="irgspp._C not built")


TINY = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "assets", "scenes", "tiny")


@pytest.fixture(scope="module")
def data():
    return load_train_data(DataConfig(path=TINY, resolution=4), torch.device("cpu"))


def _s1(**kw):
    base = dict(
        iterations=10, init_points=200, sh_degree=1, pbr_from=0, normal_from=0, env_height=8, env_width=16
    )
    base.update(kw)
    return Stage1Config(**base)


def test_densify_carries_adam_state(data):
    from irgspp.train.stage1 import Stage1Trainer

    # Threshold 0: every seen splat is cloned or split at iteration 2.
    tr = Stage1Trainer(_s1(densify_from=2, densify_every=2, densify_until=2, densify_grad=0.0), data, seed=0)
    n0 = tr.g.num
    tr.step()
    tr.step()
    assert tr.g.num > n0
    for group in tr.opt.param_groups:
        p = group["params"][0]
        assert p is tr._params()[group["name"]]
        st = tr.opt.state.get(p)
        if st:
            assert st["exp_avg"].shape == p.shape, group["name"]
    rec = tr.step()  # keeps training after the surgery
    assert torch.isfinite(torch.as_tensor(rec["loss"]))
    assert tr.grad_accum.shape == (tr.g.num,)


def test_stage1_metallic_switch(data):
    from irgspp.train.stage1 import Stage1Trainer

    tr = Stage1Trainer(_s1(use_metallic=False), data)
    tr.step()
    assert float(tr.g.metallic.max()) < 1e-6
    assert "metallic_logits" not in {g["name"] for g in tr.opt.param_groups}


def test_stage1_metallic_learning_rate(data):
    from irgspp.train.stage1 import Stage1Trainer

    lrs = {g["name"]: g["lr"] for g in Stage1Trainer(_s1(lr_metallic=0.05), data).opt.param_groups}
    assert lrs["metallic_logits"] == 0.05 and lrs["roughness_logits"] == _s1().lr_materials
    lrs = {g["name"]: g["lr"] for g in Stage1Trainer(_s1(), data).opt.param_groups}
    assert lrs["metallic_logits"] == _s1().lr_materials  # None: the materials' rate
    with pytest.raises(ValueError, match="lr_metallic"):
        _s1(lr_metallic=-1.0)


def test_stage1_initial_roughness_and_its_rate(data):
    from irgspp.train.stage1 import Stage1Trainer

    tr = Stage1Trainer(_s1(init_roughness=0.25, lr_roughness=0.02), data)
    torch.testing.assert_close(tr.g.roughness, torch.full_like(tr.g.roughness, 0.25))
    lrs = {g["name"]: g["lr"] for g in tr.opt.param_groups}
    assert lrs["roughness_logits"] == 0.02 and lrs["albedo_logits"] == _s1().lr_materials
    assert float(Stage1Trainer(_s1(), data).g.roughness.mean()) == pytest.approx(0.5)  # the default
    for bad in (0.0, 1.0, float("nan")):
        with pytest.raises(ValueError, match="init_roughness"):
            _s1(init_roughness=bad)
    with pytest.raises(ValueError, match="lr_roughness"):
        _s1(lr_roughness=-1.0)


def test_stage1_light_prior(data):
    from irgspp.train.losses import white_balance_light_loss
    from irgspp.train.stage1 import Stage1Trainer

    tr = Stage1Trainer(_s1(lambda_light=0.5), data, seed=0)
    # A tinted start, so the prior has something to pull toward grey.
    with torch.no_grad():
        tr.env.raw[..., 0] += 1.0
    wb = float(white_balance_light_loss(tr.env.envmap().data))
    rec = tr.step()
    assert float(rec["light"]) == pytest.approx(0.5 * wb, rel=1e-5)
    assert "light" not in Stage1Trainer(_s1(), data, seed=0).step()  # 0 (default): no term
    assert "light" not in Stage1Trainer(_s1(lambda_light=0.5, pbr_from=5), data, seed=0).step()  # no PBR yet
    with pytest.raises(ValueError, match="lambda_light"):
        _s1(lambda_light=-0.1)


def test_stage1_albedo_smoothness(data):
    """stage1.lambda_smooth_albedo: the edge-aware L_s of the rendered albedo against the sRGB
    photo (the step's own view, mask and albedo render), only while the PBR term is on, off by
    default; a negative weight is a config error."""
    from irgspp.numerics import linear_to_srgb
    from irgspp.train.common import render_gbuffer
    from irgspp.train.losses import edge_aware_smoothness
    from irgspp.train.stage1 import Stage1Trainer

    tr = Stage1Trainer(_s1(lambda_smooth_albedo=0.3), data, seed=0)
    with torch.no_grad():  # a speckled albedo, so the term is well above zero
        tr.g.albedo_logits.copy_(
            torch.randn(tr.g.albedo_logits.shape, generator=torch.Generator().manual_seed(1)) * 2.0
        )
    gen = torch.Generator()
    gen.set_state(tr.gen.get_state())
    i = int(torch.randint(len(data.train_cams), (1,), generator=gen))  # the view step() draws
    cam = data.train_cams[i]
    with torch.no_grad():
        gb = render_gbuffer(tr.g, cam, data.background, sh_degree=tr.active_sh_degree())
        want = 0.3 * edge_aware_smoothness(gb.albedo, linear_to_srgb(data.train_rgb[i]), data.train_mask[i])
    rec = tr.step()
    assert float(want) > 1e-3
    assert float(rec["smooth_albedo"]) == pytest.approx(float(want), rel=1e-4)
    assert "smooth_albedo" not in Stage1Trainer(_s1(), data, seed=0).step()  # 0 (default): no term
    assert (
        "smooth_albedo" not in Stage1Trainer(_s1(lambda_smooth_albedo=0.3, pbr_from=5), data, seed=0).step()
    )
    with pytest.raises(ValueError, match="lambda_smooth_albedo"):
        _s1(lambda_smooth_albedo=-1.0)


def test_stage2_gradients_and_switches(data):
    from irgspp.train.common import LearnedEnv
    from irgspp.train.stage1 import Stage1Trainer
    from irgspp.train.stage2 import Stage2Trainer

    s1 = Stage1Trainer(_s1(), data)
    s1.step()
    cfg = Stage2Config(num_pixels=32, counts=(2, 2, 2), env_height=8, env_width=16)
    tr = Stage2Trainer(cfg, data, s1.g, s1.env, s1.extent)
    means0 = tr.g.means.clone()
    tr.step()
    assert tr.env.raw.grad is not None and float(tr.env.raw.grad.abs().sum()) > 0
    assert tr.g.albedo_logits.grad is not None and float(tr.g.albedo_logits.grad.abs().sum()) > 0
    assert torch.equal(tr.g.means, means0)  # geometry frozen
    off = Stage2Trainer(
        dataclasses.replace(cfg, light_sampling=False, use_metallic=False),
        data,
        s1.g,
        LearnedEnv(s1.env.raw),
        1.0,
    )
    assert off.counts == (2, 2, 0)
    off.step()
    assert float(off.g.metallic.max()) < 1e-6


def test_stage2_traces_binary_when_the_tree_is_too_deep_for_four_wide(data, monkeypatch):
    """A tree the four-wide collapse refuses (deeper than its stack) is traced binary, with a
    warning, instead of stopping stage 2's set-up; other errors still raise."""
    from irgspp.train import stage2 as s2mod
    from irgspp.train.stage1 import Stage1Trainer

    s1 = Stage1Trainer(_s1(), data)
    s1.step()
    cfg = Stage2Config(num_pixels=32, counts=(2, 2, 2), env_height=8, env_width=16, trace_width=4)
    assert s2mod.Stage2Trainer(cfg, data, s1.g, s1.env, s1.extent).trace_width_used == 4
    real = s2mod.GaussianTracer

    def refusing(*args, width=2, **kw):
        if width == 4:
            raise RuntimeError("gstrace_collapse4: the tree needs 99 stack entries, more than 96")
        return real(*args, width=width, **kw)

    monkeypatch.setattr(s2mod, "GaussianTracer", refusing)
    with pytest.warns(RuntimeWarning, match="binary"):
        tr = s2mod.Stage2Trainer(cfg, data, s1.g, s1.env, s1.extent)
    assert tr.trace_width_used == 2 and tr.tracer.width == 2
    tr.step()

    def broken(*args, **kw):
        raise RuntimeError("something else")

    monkeypatch.setattr(s2mod, "GaussianTracer", broken)
    with pytest.raises(RuntimeError, match="something else"):
        s2mod.Stage2Trainer(cfg, data, s1.g, s1.env, s1.extent)


def test_stage2_light_and_albedo_init(data):
    from irgspp.train.stage1 import Stage1Trainer
    from irgspp.train.stage2 import Stage2Trainer

    s1 = Stage1Trainer(_s1(), data)
    s1.step()
    with torch.no_grad():  # a coloured, non-constant stage-1 light and albedo
        s1.env.raw += torch.linspace(-1, 1, 3)
        s1.g.albedo_logits += torch.tensor([1.0, 0.0, -1.0])
    a1 = s1.g.albedo.detach().clone()
    e1 = s1.env.envmap().data.detach().clone()
    cfg = Stage2Config(num_pixels=32, counts=(2, 2, 2), env_height=8, env_width=16)
    kept = Stage2Trainer(cfg, data, s1.g, s1.env, s1.extent)
    assert torch.allclose(kept.g.albedo, a1)
    assert float(kept.env.envmap().data.std(-1).max()) > 0.1  # still coloured
    tr = Stage2Trainer(
        dataclasses.replace(cfg, env_init="mean", albedo_init="grey"), data, s1.g, s1.env, s1.extent
    )
    env = tr.env.envmap().data
    assert env.shape == (8, 16, 3)
    assert torch.allclose(env, torch.full_like(env, float(e1.mean())), rtol=1e-5)
    a = tr.g.albedo
    assert torch.allclose(a, a1.mean(-1, keepdim=True).expand(-1, 3), atol=1e-5)
    tr.step()  # the reset logits are trained
    assert tr.g.albedo_logits.grad is not None and float(tr.g.albedo_logits.grad.abs().sum()) > 0
    with pytest.raises(ValueError, match="env_init"):
        Stage2Config(env_init="black")
    with pytest.raises(ValueError, match="albedo_init"):
        Stage2Config(albedo_init="white")
    for sched in ("grid", "persistent"):
        assert Stage2Config(trace_schedule=sched).trace_schedule == sched
    with pytest.raises(ValueError, match="trace_schedule"):
        Stage2Config(trace_schedule="warps")


def test_stage2_unbiased_pbr_loss(data):
    from irgspp.train.stage1 import Stage1Trainer
    from irgspp.train.stage2 import Stage2Trainer

    s1 = Stage1Trainer(_s1(), data)
    s1.step()
    cfg = Stage2Config(num_pixels=64, counts=(2, 2, 2), env_height=8, env_width=16)
    assert cfg.pbr_loss == "l2_unbiased"  # the default
    tr = Stage2Trainer(cfg, data, s1.g, s1.env, s1.extent)
    terms = tr.step()
    assert torch.isfinite(terms["pbr"]) and float(terms["pbr"]) != 0.0
    assert float(tr.env.raw.grad.abs().sum()) > 0 and float(tr.g.albedo_logits.grad.abs().sum()) > 0
    # The same pixels and samples as the L1 run: the halves average to its estimate.
    l1 = Stage2Trainer(dataclasses.replace(cfg, pbr_loss="l1"), data, s1.g, s1.env, s1.extent)
    from irgspp.shading.mis import mis_halves
    from irgspp.train.common import render_gbuffer

    cam = data.train_cams[0]
    gb = render_gbuffer(l1.g, cam, data.background, detach_geometry=True, with_wo=False)
    pix, _ = l1.sample_pixels(data.train_mask[0] & (gb.alpha > 0.5))
    env = l1.env.envmap()
    with torch.no_grad():
        full = l1.render_pixels(gb, cam, pix, env, seed=3)
        a, b = mis_halves(l1.render_pixels(gb, cam, pix, env, seed=3, samples=True), l1.counts)
    torch.testing.assert_close((a + b) / 2, full, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="l2_unbiased"):
        Stage2Config(counts=(4, 1, 2), pbr_loss="l2_unbiased")
    with pytest.raises(ValueError, match="pbr_loss"):
        Stage2Config(pbr_loss="l3")
    sq = Stage2Trainer(dataclasses.replace(cfg, pbr_loss="l2"), data, s1.g, s1.env, s1.extent).step()
    assert float(sq["pbr"]) > 0  # a squared error on one estimate


def test_gaussian_light_shadows():
    from irgspp.tracing.gaussian import GaussianTracer
    from irgspp.train.stage2 import gaussian_light

    # One large opaque splat in the plane z = 1 (normal +z) above the origin.
    tracer = GaussianTracer(
        torch.tensor([[0.0, 0.0, 1.0]]),
        torch.tensor([[1.0, 0.0, 0.0, 0.0]]),
        torch.tensor([[5.0, 5.0]]),
        torch.tensor([0.99]),
        sh=torch.zeros(1, 1, 3),
    )
    env = EnvMap.constant(2.0, 8, 16)
    pts = torch.zeros(1, 3)
    nrm = torch.tensor([[0.0, 0.0, 1.0]])
    light = gaussian_light(tracer, env, pts, nrm, offset=1e-3, k=4, indirect=True)
    dirs = torch.tensor([[[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]]])
    rad, vis = light(dirs)
    assert rad.shape == (1, 2, 3) and vis.shape == (1, 2)
    # Up: blocked (1 - 0.99 of the env) plus the splat's SH radiance max(0 + 0.5, 0) * 0.99.
    torch.testing.assert_close(rad[0, 0], torch.full((3,), 0.01 * 2.0 + 0.99 * 0.5), atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(rad[0, 1], torch.full((3,), 2.0))


def test_gaussian_light_stopping_transmittance():
    """stage2.trace_t_min reaches the tracer: ten stacked splats of alpha 0.5 above the point
    leave 2^-10 of the env by default (1e-4 < 2^-10: the ray is not stopped); with 0.1 the ray stops
    after four (T = 1/16) and reports alpha 1, so nothing of the env is left."""
    from irgspp.tracing.gaussian import GaussianTracer
    from irgspp.train.stage2 import gaussian_light

    m = 10
    means = torch.zeros(m, 3)
    means[:, 2] = torch.linspace(1.0, 2.0, m)
    tracer = GaussianTracer(
        means,
        torch.tensor([[1.0, 0.0, 0.0, 0.0]]).expand(m, 4).contiguous(),
        torch.full((m, 2), 5.0),
        torch.full((m,), 0.5),
        # DC c with C0·c + 0.5 = 0 (C0 = 1 / (2 sqrt(pi))): no SH radiance, only the env term is left.
        sh=torch.full((m, 1, 3), -math.sqrt(math.pi)),
    )
    env = EnvMap.constant(1.0, 8, 16)
    pts, nrm = torch.zeros(1, 3), torch.tensor([[0.0, 0.0, 1.0]])
    up = torch.tensor([[[0.0, 0.0, 1.0]]])
    rad_default, _ = gaussian_light(tracer, env, pts, nrm, offset=1e-3, k=4, indirect=True)(up)
    torch.testing.assert_close(rad_default[0, 0], torch.full((3,), 2.0**-10), atol=1e-6, rtol=1e-3)
    light = gaussian_light(tracer, env, pts, nrm, offset=1e-3, k=4, indirect=True, t_transmittance=0.1)
    rad_stopped, _ = light(up)
    torch.testing.assert_close(rad_stopped[0, 0], torch.zeros(3), atol=1e-7, rtol=0)
    with pytest.raises(ValueError, match="trace_t_min"):
        Stage2Config(trace_t_min=1.0)
    with pytest.raises(ValueError, match="trace_split"):
        Stage2Config(trace_split=0)


@pytest.mark.parametrize("backend", ["reference", "native"])
def test_gaussian_light_skips_below_horizon_exactly(backend):
    """Directions below the shading horizon are not traced (a splat under the surface would shadow
    them), and the MIS estimate and its gradients are bit-identical to tracing every direction."""
    from irgspp import native_info
    from irgspp.shading.mis import mis_estimate
    from irgspp.tracing.gaussian import GaussianTracer
    from irgspp.train.stage2 import gaussian_light

    if backend == "native" and "mis_directions" not in native_info()["ops"]:
        pytest.skip("irgspp._C without mis_directions")
    g = torch.Generator().manual_seed(0)
    n = 400
    # Opaque splats in the planes z = 1 and z = -1 around surface points near the origin.
    means = torch.cat([torch.rand(n, 3, generator=g) * 4 - 2, torch.rand(n, 3, generator=g) * 4 - 2])
    means[:n, 2], means[n:, 2] = 1.0, -1.0
    quats = torch.tensor([[1.0, 0.0, 0.0, 0.0]]).expand(2 * n, 4).contiguous()
    tracer = GaussianTracer(
        means,
        quats,
        torch.full((2 * n, 2), 0.3),
        torch.full((2 * n,), 0.9),
        sh=torch.rand(2 * n, 1, 3, generator=g),
    )
    env_data = torch.exp(torch.randn(16, 32, 3, generator=g))
    p = 64
    pts = torch.rand(p, 3, generator=g) - 0.5
    pts[:, 2] = 0.0
    nrm = torch.nn.functional.normalize(
        torch.randn(p, 3, generator=g) * 0.3 + torch.tensor([0.0, 0.0, 1.0]), dim=-1
    )
    wo = torch.nn.functional.normalize(torch.randn(p, 3, generator=g) * 0.5 + nrm, dim=-1)
    results = []
    for skip in (True, False):
        env = EnvMap(env_data.clone().requires_grad_())
        alb = torch.rand(p, 3, generator=torch.Generator().manual_seed(1)).requires_grad_()
        rough = torch.rand(p, generator=torch.Generator().manual_seed(2)).requires_grad_()
        met = torch.rand(p, generator=torch.Generator().manual_seed(3)).requires_grad_()
        light = gaussian_light(
            tracer, env, pts, nrm, 1e-3, 8, True, env_backend=backend, skip_below_horizon=skip
        )
        est = mis_estimate(
            nrm, wo, alb, rough, met, light, (8, 4, 4), 7, light_sampler=env.sampler(), backend=backend
        )
        grads = torch.autograd.grad(est.sum(), (alb, rough, met, env.data))
        results.append((est.detach(), grads))
        below = torch.tensor([[[0.0, 0.0, -1.0]]]).expand(1, 1, 3)
        rad, _ = gaussian_light(tracer, env, pts[:1], torch.tensor([[0.0, 0.0, 1.0]]), 1e-3, 8, True,
                                skip_below_horizon=skip)(below)  # fmt: skip
        unshadowed = env.lookup(below.reshape(1, 3)).detach()
        assert torch.equal(rad.detach().reshape(1, 3), unshadowed) == skip
    (a, ga), (b, gb) = results
    assert float(a.abs().sum()) > 0
    assert torch.equal(a, b)
    for x, y in zip(ga[:3], gb[:3], strict=True):
        assert torch.equal(x, y)
    # The env texels' gradient: the native lookup's backward adds by atomics in no fixed order.
    if backend == "native":
        torch.testing.assert_close(ga[3], gb[3], rtol=1e-6, atol=1e-7 * float(gb[3].abs().max()))
    else:
        assert torch.equal(ga[3], gb[3])


def test_densify_respects_budget_without_holes(data):
    from irgspp.train.stage1 import Stage1Trainer

    # Budget of 10 extra splats: exactly 10 are added net, and no split parent vanishes unreplaced.
    tr = Stage1Trainer(
        _s1(
            densify_from=1,
            densify_every=1,
            densify_until=1,
            densify_grad=0.0,
            max_splats=210,
            prune_opacity=0.0,
        ),
        data,
    )
    assert tr.g.num == 200
    tr.step()
    assert tr.g.num == 210


def test_stage1_init_orient(data):
    from irgspp.splat import quat_to_rotmat
    from irgspp.train.common import visual_hull_normals
    from irgspp.train.stage1 import Stage1Trainer

    hull = Stage1Trainer(_s1(init_orient="hull"), data, seed=3)
    again = Stage1Trainer(_s1(init_orient="hull"), data, seed=3)
    rnd = Stage1Trainer(_s1(init_orient="random"), data, seed=3)
    # Deterministic given the seed (to float rounding: two constructions in one process already
    # give centres differing by ~1e-8, with either orientation).
    torch.testing.assert_close(hull.g.quats, again.g.quats, rtol=0, atol=1e-5)
    torch.testing.assert_close(hull.g.means, rnd.g.means, rtol=0, atol=1e-6)  # same centres
    n_hull = quat_to_rotmat(hull.g.quats.detach())[:, :, 2]
    ref, ok = visual_hull_normals(data.train_cams, data.train_mask, hull.g.means.detach())
    assert float(ok.float().mean()) > 0.99
    cos = (n_hull * ref).sum(-1)[ok]
    assert float(cos.min()) > 1 - 1e-4, float(cos.min())
    # A random start agrees with the hull normal only by chance.
    cos_rnd = (quat_to_rotmat(rnd.g.quats.detach())[:, :, 2] * ref).sum(-1).abs()
    assert float(cos_rnd.mean()) < 0.7


@pytest.fixture(scope="module")
def stage2(data):
    from irgspp.train.stage1 import Stage1Trainer
    from irgspp.train.stage2 import Stage2Trainer

    s1 = Stage1Trainer(_s1(), data)
    s1.step()
    cfg = Stage2Config(num_pixels=32, counts=(2, 2, 2), env_height=8, env_width=16)
    return Stage2Trainer(cfg, data, s1.g, s1.env, s1.extent)


def test_stage2_pixel_subsets_are_uniform_without_replacement(stage2):
    from scipy import stats

    fg = torch.zeros(12, 10, dtype=torch.bool)
    fg[2:9, 1:7] = True  # 42 foreground pixels, P = 32 of them per draw
    ids = fg.reshape(-1).nonzero()[:, 0]
    hits = torch.zeros(fg.numel())
    n = 3000
    for _ in range(n):
        pix, valid = stage2.sample_pixels(fg)
        assert pix.shape == (32,) and bool(valid.all())
        assert bool(fg.reshape(-1)[pix].all()) and pix.unique().numel() == 32
        hits[pix] += 1
    # every foreground pixel is drawn with probability 32/42 per draw
    assert stats.chisquare(hits[ids].numpy()).pvalue > 1e-3
    # fewer foreground pixels than P: all of them, the other slots repeat one and are not valid
    small = torch.zeros_like(fg)
    small[4, 2:7] = True
    pix, valid = stage2.sample_pixels(small)
    assert int(valid.sum()) == 5 and set(pix[valid].tolist()) == set(
        small.reshape(-1).nonzero()[:, 0].tolist()
    )
    assert bool(small.reshape(-1)[pix].all())
    pix, valid = stage2.sample_pixels(torch.zeros_like(fg))
    assert not bool(valid.any())


def test_stage2_step_returns_device_tensors_and_resumes_pixel_stream(stage2, data):
    from irgspp.train.run import _host_record
    from irgspp.train.stage2 import Stage2Trainer

    rec = stage2.step()
    assert all(isinstance(v, torch.Tensor) and v.dim() == 0 for v in rec.values())
    host = _host_record(rec, 2, 1)
    assert isinstance(host["loss"], float) and host["loss"] == pytest.approx(
        sum(host[k] for k in rec if k != "loss")
    )
    with pytest.raises(RuntimeError, match="not finite|nan"):
        _host_record({**rec, "loss": torch.tensor(float("nan"))}, 2, 7)
    ck = {**stage2.state_dict(), "iteration": stage2.iteration}
    fg = data.train_mask[0]
    again = Stage2Trainer(stage2.cfg, data, stage2.g, stage2.env, stage2.extent, seed=5)
    again.load_state_dict(ck)
    assert torch.equal(stage2.sample_pixels(fg)[0], again.sample_pixels(fg)[0])


def test_stage2_learning_rates_decay_to_the_final_factor(data):
    from irgspp.train.stage1 import Stage1Trainer
    from irgspp.train.stage2 import Stage2Trainer

    s1 = Stage1Trainer(_s1(), data)
    s1.step()
    base = Stage2Config(num_pixels=32, counts=(2, 2, 2), env_height=8, env_width=16, iterations=3)
    const = Stage2Trainer(base, data, s1.g, s1.env, s1.extent)
    dec = Stage2Trainer(dataclasses.replace(base, lr_final_factor=0.01), data, s1.g, s1.env, s1.extent)
    seen = []
    for _ in range(3):
        const.step()
        dec.step()
        seen.append({g["name"]: g["lr"] for g in dec.opt.param_groups})
    assert {g["name"]: g["lr"] for g in const.opt.param_groups}["env"] == base.lr_env
    # first step at the full rate, the last at 1 %, geometric in between
    assert seen[0]["env"] == pytest.approx(base.lr_env)
    assert seen[1]["albedo_logits"] == pytest.approx(base.lr_albedo * 0.1)
    assert seen[2]["env"] == pytest.approx(base.lr_env * 0.01)
    # a resumed trainer continues the schedule from its iteration, not from the full rate
    ck = {**dec.state_dict(), "iteration": 2}
    again = Stage2Trainer(dec.cfg, data, dec.g, dec.env, dec.extent)
    again.load_state_dict(ck)
    again.step()
    assert {g["name"]: g["lr"] for g in again.opt.param_groups}["env"] == pytest.approx(base.lr_env * 0.01)
    for bad in (0.0, 1.5, -0.1):
        with pytest.raises(ValueError, match="lr_final_factor"):
            Stage2Config(lr_final_factor=bad)


def test_stage2_light_prior_modes(data):
    import math

    from irgspp.train.losses import white_balance_light_loss
    from irgspp.train.stage1 import Stage1Trainer
    from irgspp.train.stage2 import Stage2Trainer

    s1 = Stage1Trainer(_s1(), data)
    s1.step()
    cfg = Stage2Config(num_pixels=32, counts=(2, 2, 2), env_height=8, env_width=16, lambda_light=0.5)
    assert cfg.light_prior == "mean"
    with torch.no_grad():  # blue above, warm below: coloured by direction, grey on average
        s1.env.raw.zero_()
        h = s1.env.raw.shape[0]
        s1.env.raw[: h // 2] += torch.tensor([math.log(0.5), math.log(0.75), 0.0])
        s1.env.raw[h // 2 :] += torch.tensor([0.0, math.log(0.75), math.log(0.5)])
    rec = {}
    for mode in ("mean", "texel"):
        tr = Stage2Trainer(dataclasses.replace(cfg, light_prior=mode), data, s1.g, s1.env, s1.extent)
        want = 0.5 * float(white_balance_light_loss(tr.env.envmap().data, mode))
        rec[mode] = float(tr.step()["light"])
        assert rec[mode] == pytest.approx(want, rel=1e-5, abs=1e-7)
    assert rec["mean"] < 1e-3 * rec["texel"]
    with pytest.raises(ValueError, match="light_prior"):
        Stage2Config(light_prior="median")


def test_train_srgb_is_the_encoded_photo_cached_per_view(data):
    """TrainData.train_srgb(i): linear_to_srgb of training photo i, computed once; a copy of the
    data with other photos (dataclasses.replace) gets its own cache."""
    from irgspp.numerics import linear_to_srgb

    a = data.train_srgb(1)
    assert torch.equal(a, linear_to_srgb(data.train_rgb[1])) and data.train_srgb(1) is a
    darker = dataclasses.replace(data, train_rgb=[0.5 * r for r in data.train_rgb])
    assert torch.equal(darker.train_srgb(1), linear_to_srgb(0.5 * data.train_rgb[1]))
    assert data.train_srgb(1) is a
