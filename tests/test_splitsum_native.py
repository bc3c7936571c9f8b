"""Fused split-sum op (csrc/splitsum) against the torch reference of shade_splitsum: values and
gradients (normal, materials, env map through the prefiltered chain), the stiff cases (poles,
grazing and back-facing views, roughness and metallic at and beyond their ends), error paths; and
PrefilteredEnv's one-matmul build against its per-level build."""

import pytest
import torch
from shading_helpers import random_gbuffer

from irgspp import native_info
from irgspp.envmap import EnvMap
from irgspp.shading import splitsum
from irgspp.shading.splitsum import PrefilteredEnv, shade_splitsum

needs_native = pytest.mark.skipif(
    "splitsum_shade" not in native_info()["ops"], reason="irgspp._C without splitsum_shade"
)


def _stiff_gbuffer(p: int, seed: int) -> dict:
    gb = random_gbuffer(p, seed, rough=(-0.1, 1.2), backfacing=0.05)
    n, wo = gb["normal"], gb["wo"]
    z = torch.tensor([0.0, 0.0, 1.0])
    # Normals at both poles (the diffuse lookup's azimuth is undefined there) ...
    n[5], wo[5] = z, torch.nn.functional.normalize(torch.tensor([0.3, 0.1, 1.0]), dim=0)
    n[6], wo[6] = -z, torch.nn.functional.normalize(torch.tensor([0.2, -0.4, -1.0]), dim=0)
    # ... view along the normal (mu = 1, reflection at a pole) ...
    n[7], wo[7] = z, z.clone()
    n[8] = torch.nn.functional.normalize(torch.tensor([0.3, -0.2, 0.9]), dim=0)
    wo[8] = n[8].clone()
    # ... grazing (mu ~ 1e-7 and exactly 0) and back-facing.
    t = torch.nn.functional.normalize(torch.tensor([1.0, 2.0, 0.0]), dim=0)
    n[9], wo[9] = z, torch.nn.functional.normalize(t + 1e-7 * z, dim=0)
    n[10], wo[10] = z, t
    n[11], wo[11] = z, -z
    r, m = gb["roughness"], gb["metallic"]
    r[12:20] = torch.tensor([0.0, 1.0, 0.2, 0.4, 1 - 1e-6, 1.5, -0.3, 0.6])
    m[12:16] = torch.tensor([0.0, 1.0, 0.0, 1.0])
    return gb


def _env(seed: int, h: int = 32) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    # A bright sun-like texel on a log-normal background: large, unequal texel gradients.
    d = torch.exp(torch.randn(h, 2 * h, 3, generator=g))
    d[h // 4, h // 3] *= 50.0
    return d


def _grads(backend: str, gb: dict, raw: torch.Tensor, w: torch.Tensor, levels: int = 6):
    leaves = {k: v.clone().requires_grad_(k != "wo") for k, v in gb.items()}
    env_raw = raw.clone().requires_grad_()
    pre = PrefilteredEnv(EnvMap(torch.exp(env_raw)), levels=levels)
    out = shade_splitsum(**leaves, pre=pre, backend=backend)
    names = ["normal", "albedo", "roughness", "metallic"]
    grads = torch.autograd.grad((out * w).sum(), [leaves[k] for k in names] + [env_raw])
    return out.detach(), dict(zip(names + ["env"], grads, strict=True))


def _close(a: torch.Tensor, b: torch.Tensor, rel: float = 2e-5, name: str = "") -> None:
    scale = float(b.abs().max()) + 1e-30
    err = float((a - b).abs().max())
    assert err <= rel * scale, f"{name}: max abs difference {err:.3g} vs scale {scale:.3g}"


@needs_native
@pytest.mark.parametrize("seed", [0, 1])
def test_native_matches_reference_values_and_gradients(seed):
    gb = _stiff_gbuffer(3000, seed)
    raw = torch.log(_env(seed))
    w = torch.randn(3000, 3, generator=torch.Generator().manual_seed(seed + 10))
    v_ref, g_ref = _grads("reference", gb, raw, w)
    v_nat, g_nat = _grads("native", gb, raw, w)
    _close(v_nat, v_ref, 1e-5, "value")  # float32 rounding (atan2f vs torch) ~ 2e-6
    assert torch.equal(v_nat[10:12], torch.zeros(2, 3))  # mu = 0 and back-facing shade to 0
    for k in g_ref:
        assert torch.isfinite(g_nat[k]).all(), k
        _close(g_nat[k], g_ref[k], 2e-5, k)
    # Where the reference gives no gradient, neither does the op (back-facing, grazing at 0).
    for k in ("normal", "albedo", "roughness", "metallic"):
        assert torch.equal(g_nat[k][10:12], torch.zeros_like(g_nat[k][10:12])), k


@needs_native
def test_native_batch_shapes_and_strided_inputs():
    gb = random_gbuffer(6 * 7, 3)
    pre = PrefilteredEnv(EnvMap(_env(3, 16)), max_height=16)
    mats = torch.cat([gb["albedo"], gb["roughness"][:, None], gb["metallic"][:, None]], -1).reshape(6, 7, 5)
    n, wo = gb["normal"].reshape(6, 7, 3), gb["wo"].reshape(6, 7, 3)
    # albedo / roughness / metallic as strided views of one materials tensor (the G-buffer's layout)
    got = shade_splitsum(n, wo, mats[..., 0:3], mats[..., 3], mats[..., 4], pre, backend="native")
    ref = shade_splitsum(n, wo, mats[..., 0:3], mats[..., 3], mats[..., 4], pre)
    assert got.shape == (6, 7, 3)
    _close(got, ref, 1e-5)


@needs_native
def test_native_errors():
    gb = random_gbuffer(10, 4)
    pre = PrefilteredEnv(EnvMap(_env(4, 16)), max_height=16)
    with pytest.raises(ValueError, match="backend"):
        shade_splitsum(**gb, pre=pre, backend="fast")
    with pytest.raises(TypeError, match="float32"):
        shade_splitsum(**{**gb, "albedo": gb["albedo"].double()}, pre=pre, backend="native")
    with pytest.raises(ValueError, match="roughness: expected shape"):
        shade_splitsum(**{**gb, "roughness": gb["roughness"][:5]}, pre=pre, backend="native")
    with pytest.raises(ValueError, match="no gradient w.r.t. wo"):
        shade_splitsum(**{**gb, "wo": gb["wo"].clone().requires_grad_()}, pre=pre, backend="native")
    pre64 = PrefilteredEnv(EnvMap(_env(4, 16).double()), max_height=16)
    with pytest.raises(ValueError, match="float32"):
        shade_splitsum(**gb, pre=pre64, backend="native")
    with pytest.raises(RuntimeError, match="level_shapes"):
        torch.ops.irgspp.splitsum_shade(
            gb["normal"], gb["wo"], gb["albedo"], gb["roughness"], gb["metallic"],
            splitsum.fg_table(), pre._packed.reshape(-1), [16, 32], pre.irradiance.data,
        )  # fmt: skip


@pytest.mark.parametrize("h", [32, 24, 64])
def test_prefiltered_one_matmul_equals_per_level(h, monkeypatch):
    # h = 32: the map is the common source; 24: resampled up first (grids still nest); 64: down.
    raw = torch.log(_env(7, h))
    d = torch.nn.functional.normalize(torch.randn(500, 3, generator=torch.Generator().manual_seed(7)), dim=-1)
    r = torch.rand(500, generator=torch.Generator().manual_seed(8))

    def run():
        x = raw.clone().requires_grad_()
        pre = PrefilteredEnv(EnvMap(torch.exp(x)), levels=6)
        val = pre.lookup_specular(d, r) + pre.lookup_diffuse(d)
        (g,) = torch.autograd.grad(val.sum(), x)
        return pre, val.detach(), g

    pre_one, v_one, g_one = run()
    monkeypatch.setattr(splitsum, "_MAX_COMBINED_WEIGHTS", 0)
    pre_lv, v_lv, g_lv = run()
    maps_one = pre_one.levels[1:] + [pre_one.irradiance]
    for a, b in zip(maps_one, pre_lv.levels[1:] + [pre_lv.irradiance], strict=True):
        assert a.data.shape == b.data.shape
        _close(a.data.detach(), b.data.detach(), 2e-6)
    _close(v_one, v_lv, 2e-6)
    _close(g_one, g_lv, 2e-5)


@pytest.mark.cuda
@needs_native
def test_native_cuda_matches_cpu_and_reference():
    if not native_info()["cuda"]:
        pytest.skip("built without CUDA kernels")
    gb = _stiff_gbuffer(20000, 5)
    raw = torch.log(_env(5))
    w = torch.randn(20000, 3, generator=torch.Generator().manual_seed(15))
    v_cpu, g_cpu = _grads("native", gb, raw, w)
    dev = torch.device("cuda")
    gbd = {k: v.to(dev) for k, v in gb.items()}
    v_gpu, g_gpu = _grads("native", gbd, raw.to(dev), w.to(dev))
    v_ref, g_ref = _grads("reference", gbd, raw.to(dev), w.to(dev))
    _close(v_gpu.cpu(), v_cpu, 1e-5, "value vs CPU")
    _close(v_gpu, v_ref, 1e-5, "value vs reference")
    for k in g_cpu:
        # Per-pixel gradients: same arithmetic; texel sums: atomics in another order.
        _close(g_gpu[k].cpu(), g_cpu[k], 1e-5, f"{k} vs CPU")
        _close(g_gpu[k], g_ref[k], 2e-5, f"{k} vs reference")


@needs_native
def test_stage1_pbr_loss_gradients_equal_across_backends():
    # The whole PBR term of a stage-1 state (raster -> G-buffer -> prefiltered learned env ->
    # split-sum -> sRGB L_c): every parameter's gradient is the same with either backend.
    import dataclasses
    import os

    from irgspp.config import load_config
    from irgspp.numerics import linear_to_srgb
    from irgspp.train.common import load_train_data
    from irgspp.train.config import TrainConfig
    from irgspp.train.losses import reconstruction_loss
    from irgspp.train.stage1 import Stage1Trainer

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    over = [f"data.path={os.path.join(root, 'assets', 'scenes', 'tiny')}", "data.resolution=2",
            "stage1.init_points=2000", "stage1.pbr_from=0", "stage1.densify_from=1000"]  # fmt: skip
    cfg = load_config(TrainConfig, os.path.join(root, "configs", "demo_cpu.yaml"), over)
    data = load_train_data(cfg.data, torch.device("cpu"))
    tr = Stage1Trainer(cfg.stage1, data, seed=0)
    for _ in range(30):
        tr.step()
    cam, gt = data.train_cams[1], data.train_rgb[1]
    grads = {}
    for b in ("reference", "native"):
        tr.cfg = dataclasses.replace(cfg.stage1, splitsum_backend=b)
        params = {k: p for k, p in tr._params().items() if p.requires_grad}
        pbr = tr.render(cam, tr.active_sh_degree(), pbr=True)["pbr"]
        loss = reconstruction_loss(linear_to_srgb(pbr), linear_to_srgb(gt), cfg.stage1.dssim)
        grads[b] = dict(
            zip(params, torch.autograd.grad(loss, list(params.values()), allow_unused=True), strict=True)
        )
    for k, ref in grads["reference"].items():
        nat = grads["native"][k]
        if ref is None:
            assert nat is None, k
            continue
        rel = float((nat - ref).norm() / ref.norm().clamp_min(1e-30))
        assert rel < 1e-4, (k, rel)  # ~1e-6 measured on the demo scene
