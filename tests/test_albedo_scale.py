"""Regression tests for the albedo-scale and stage-2 shading-bias fixes (issue 10).

- Stage 1 starts from a light consistent with the photos: the initial albedo does not depend on
  the photos' exposure (it used to be the raw photo colour under a fixed 0.5 light, which left the
  demo's albedo 4x too dark after training: light and albedo share a scale ambiguity that the
  optimisation hardly moves along).
- Stage 2's secondary rays clear the splat shell of a stage-1-like surface: with the old offset
  (0.01 x extent) 2DGRT reported 26% of the cosine lobe occluded where the GT mesh sees 5%, so the
  stage-2 render was 12-24% darker than the split-sum render of the same model on the demo scene.
"""

from __future__ import annotations

import dataclasses
import math
import os

import pytest
import torch

from irgspp import native_info
from irgspp.train.common import load_train_data
from irgspp.train.config import DataConfig, Stage1Config, Stage2Config

pytestmark = pytest.mark.skipif(not native_info()["built"], reason="irgspp._C not built")

TINY = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "assets", "scenes", "tiny")


@pytest.fixture(scope="module")
def data():
    return load_train_data(DataConfig(path=TINY, resolution=4), torch.device("cpu"))


def _s1(**kw):
    base = dict(iterations=10, init_points=300, sh_degree=0, pbr_from=0, env_height=8, env_width=16)
    base.update(kw)
    return Stage1Config(**base)


def _scaled(data, k: float):
    """The same views with every photo's radiance multiplied by k (another exposure)."""
    return dataclasses.replace(data, train_rgb=[r * k for r in data.train_rgb])


def test_initial_env_radiance_is_mean_foreground_over_prior(data):
    from irgspp.train.stage1 import INIT_ALBEDO_MEAN, initial_env_radiance

    fg = torch.cat([r[m] for r, m in zip(data.train_rgb, data.train_mask, strict=True)])
    want = float(fg.double().mean()) / INIT_ALBEDO_MEAN
    assert initial_env_radiance(data) == pytest.approx(want, rel=1e-6)
    assert initial_env_radiance(_scaled(data, 0.0)) > 0  # black photos: still a valid log-light


def test_initial_albedo_does_not_depend_on_exposure(data):
    from irgspp.train.stage1 import INIT_ALBEDO_MEAN, Stage1Trainer

    a = Stage1Trainer(_s1(), data, seed=3)
    b = Stage1Trainer(_s1(), _scaled(data, 0.25), seed=3)
    torch.testing.assert_close(b.env.envmap().data, 0.25 * a.env.envmap().data, rtol=1e-5, atol=0)
    torch.testing.assert_close(b.g.albedo, a.g.albedo, rtol=1e-4, atol=1e-5)
    # The scale prior: the mean initial albedo is ~INIT_ALBEDO_MEAN (up to the [0.05, 0.95] clamp
    # and the hull colours being averages over views rather than the photos' pixel mean).
    assert abs(float(a.g.albedo.mean()) - INIT_ALBEDO_MEAN) < 0.15, float(a.g.albedo.mean())


def test_explicit_env_init_gives_consistent_albedo(data):
    from irgspp.train.stage1 import Stage1Trainer

    tr = Stage1Trainer(_s1(env_init=2.0), data, seed=0)
    torch.testing.assert_close(tr.env.envmap().data, torch.full_like(tr.env.envmap().data, 2.0))
    # albedo x light = the hull colour (SH DC holds the colour): colour / 2 for unclamped splats.
    from irgspp.sh import SH_C0

    col = tr.g.sh[:, 0] * SH_C0 + 0.5
    ok = (col / 2.0 > 0.06) & (col / 2.0 < 0.94)
    assert bool(ok.any())
    torch.testing.assert_close(tr.g.albedo[ok], (col / 2.0)[ok], rtol=1e-4, atol=1e-5)


def test_env_init_validation():
    with pytest.raises(ValueError, match="env_init"):
        Stage1Config(env_init=0.0)
    assert Stage1Config().env_init is None  # default: from the photos


def _cosine_dirs(normal: torch.Tensor, s: int, gen: torch.Generator) -> torch.Tensor:
    """[P,S,3] cosine-distributed unit directions about unit normals [P,3]."""
    u = torch.rand(normal.shape[0], s, 2, generator=gen)
    r, phi = u[..., 0].sqrt(), 2 * math.pi * u[..., 1]
    loc = torch.stack([r * phi.cos(), r * phi.sin(), (1 - u[..., 0]).clamp(min=0).sqrt()], -1)
    helper = torch.where(normal[:, :1].abs() < 0.9, torch.tensor([[1.0, 0, 0]]), torch.tensor([[0.0, 1, 0]]))
    t = torch.nn.functional.normalize(torch.linalg.cross(normal, helper), dim=-1)
    b = torch.linalg.cross(normal, t)
    return loc[..., :1] * t[:, None] + loc[..., 1:2] * b[:, None] + loc[..., 2:] * normal[:, None]


def test_stage2_secondary_rays_clear_a_splat_shell():
    """A convex sphere whose surface is a two-layer splat shell 5% of the radius thick (stage-1
    geometry is a fuzzy layer, not one sheet: on the demo scene the expected-depth point sits
    ~0.055 behind the true surface). Nothing but the sphere itself is there, so the true
    visibility over the cosine lobe is 1; the default offset must see >= 0.95 of it."""
    from irgspp.camera import Camera
    from irgspp.envmap import EnvMap
    from irgspp.gaussians import Gaussians2D
    from irgspp.tracing.gaussian import GaussianTracer
    from irgspp.train.common import render_gbuffer, scene_extent
    from irgspp.train.stage2 import gaussian_light

    gen = torch.Generator().manual_seed(0)
    n = 2000
    d = torch.nn.functional.normalize(torch.randn(2 * n, 3, generator=gen), dim=-1)
    radius = torch.cat([torch.ones(n), torch.full((n,), 0.95)])[:, None]
    g = Gaussians2D.from_points(d * radius, normals=d, scale=0.08, opacity=0.7, sh_degree=0)
    extent = scene_extent(g.means)
    cam = Camera.look_at([3.0, 0.5, 1.0], [0, 0, 0], (0, 0, 1), fov_x=0.7, width=24, height=24)
    with torch.no_grad():
        gb = render_gbuffer(g, cam, 1.0)
        fg = (gb.alpha > 0.5).reshape(-1).nonzero()[:, 0]
        assert fg.numel() > 100
        xy = torch.stack([fg % cam.width, fg // cam.width], -1).float() + 0.5
        pts = cam.unproject(xy, gb.depth.reshape(-1)[fg])
        nrm = gb.normal.reshape(-1, 3)[fg]
        dirs = _cosine_dirs(nrm, 16, gen)
        tracer = GaussianTracer(g.means, g.quats, g.scales, g.opacities, sh=g.sh)
        env = EnvMap.constant(1.0, 8, 16)
        cfg = Stage2Config()

        def visibility(offset: float) -> float:
            light = gaussian_light(tracer, env, pts, nrm, offset * extent, cfg.trace_k, indirect=False)
            return float(light(dirs)[0][..., 0].mean())

        vis = visibility(cfg.ray_offset)
        old = visibility(0.01)
    assert vis >= 0.95, f"default ray_offset {cfg.ray_offset}: visibility {vis:.3f} of a convex object"
    assert old < 0.9, f"the shell should self-shadow at the old offset 0.01 (got {old:.3f})"
