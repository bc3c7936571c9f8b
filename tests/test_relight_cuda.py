"""Fused relighting kernel on the GPU vs the same kernel on the CPU (same header code, same RNG
stream): per pixel and in the mean, for MIS and the stratified baseline, plus the full
relight() pipeline (raster -> shade -> denoise) on CUDA."""

from __future__ import annotations

import pytest
import torch
from relight_helpers import look_camera, sky_sun_env, sphere_on_plane, vertex_materials

from irgspp._native import has_native
from irgspp.render.relight import GBuffer, RelightEnv, RelightMesh, gbuffer_from_mesh, relight, shade_gbuffer

pytestmark = pytest.mark.cuda


def _scene(device, w=96, h=72, sun=0.0, width=2):
    v, f, s = sphere_on_plane(3, 4, bumps=0.05)
    alb, r, m = vertex_materials(v, s)
    mesh_cpu = RelightMesh(v, f, alb, r, m)
    cam = look_camera(w, h)
    gb_cpu = gbuffer_from_mesh(mesh_cpu, cam, smooth_normals=True)
    env_cpu = RelightEnv(sky_sun_env(32, sun=sun))
    mesh_gpu = RelightMesh(v.to(device), f.to(device), alb.to(device), r.to(device), m.to(device),
                           normals=mesh_cpu.attrs[:, 5:8].to(device), bvh_width=width)  # fmt: skip
    gb_gpu = GBuffer(**{k: t.to(device) for k, t in gb_cpu.__dict__.items()})
    env_gpu = RelightEnv(sky_sun_env(32, sun=sun).to(device))
    return (mesh_cpu, gb_cpu, env_cpu), (mesh_gpu, gb_gpu, env_gpu), cam


def _compare(a: dict, b: dict, noise: torch.Tensor, mask: torch.Tensor, what: str):
    for k in a:
        x, y = a[k].cpu(), b[k]
        d = (x - y).abs().amax(-1)
        scale = float(y.abs().max()) + 1e-12
        # CUDA contracts a*b+c into FMAs and uses its own sinf/cosf/atan2f: directions differ by
        # ~1e-7 relative, which moves env lookups and hit points by as much. Rarely a sample flips
        # hit/miss at an edge (a big but isolated difference), hence the 99.5% quantile bound.
        frac = float((d <= 1e-4 * scale + 1e-6).float().mean())
        mean_diff = float((x - y)[mask].mean(0).abs().max())
        print(f"{what}/{k}: max {float(d.max()):.3e} (scale {scale:.3e}), within tol {frac:.5f}, "
              f"mean diff {mean_diff:.3e}, MC noise of the mean {float(noise):.3e}")  # fmt: skip
        assert frac >= 0.995, f"{what}/{k}: only {frac:.4f} of pixels agree"
        assert torch.isfinite(x).all()
        assert mean_diff <= 0.05 * float(noise) + 1e-6, f"{what}/{k}: mean image difference not << MC noise"


@pytest.mark.skipif(
    not torch.cuda.is_available() or not has_native("relight", "cuda"), reason="needs CUDA build"
)
@pytest.mark.parametrize("sun,width", [(0.0, 2), (1e5, 2), (1e5, 4), (1e5, 8)])
def test_cuda_matches_cpu_mis(sun, width):
    # width 4 / 8: the GPU kernel on the four-wide / compressed eight-wide tree against the CPU kernel
    # on the binary one.
    (mc, gc, ec), (mg, gg, eg), _ = _scene("cuda", sun=sun, width=width)
    counts = (8, 4, 4)
    a = shade_gbuffer(gg, mg, eg, counts, seed=11, backend="native")
    b = shade_gbuffer(gc, mc, ec, counts, seed=11, backend="native")
    # MC noise of the image mean from 4 other seeds on the GPU.
    reps = torch.stack([shade_gbuffer(gg, mg, eg, counts, seed=s, backend="native")["direct"][gg.mask].mean(0)
                        for s in range(20, 24)])  # fmt: skip
    noise = reps.std(0).max()
    _compare(a, b, noise, gc.mask, f"mis sun={sun} width={width}")


@pytest.mark.skipif(
    not torch.cuda.is_available() or not has_native("relight", "cuda"), reason="needs CUDA build"
)
@pytest.mark.parametrize("width", [2, 4, 8])
@pytest.mark.parametrize("blocks", ["0", "8", "16"])
def test_cuda_register_variant_is_the_same_kernel(width, blocks, monkeypatch):
    """IRGSPP_RELIGHT_MINBLOCKS=0 / 8 / 16 (registers left to ptxas, or the kernel compiled for at
    least 8 / 16 resident blocks; the binary tree's default is 16) gives the same outputs bit for
    bit: only the register allocation differs."""
    _, (mg, gg, eg), _ = _scene("cuda", sun=1e5, width=width)
    a = shade_gbuffer(gg, mg, eg, (8, 4, 4), seed=3, backend="native")
    monkeypatch.setenv("IRGSPP_RELIGHT_MINBLOCKS", blocks)
    b = shade_gbuffer(gg, mg, eg, (8, 4, 4), seed=3, backend="native")
    for k in a:
        assert torch.equal(a[k], b[k]), k


@pytest.mark.skipif(
    not torch.cuda.is_available() or not has_native("relight", "cuda"), reason="needs CUDA build"
)
@pytest.mark.parametrize("width", [2, 4, 8])
@pytest.mark.parametrize("slots", [None, "3000"])
def test_cuda_two_pass_is_the_fused_kernel(width, slots, monkeypatch):
    """The two-pass schedule (trace pass storing hits, shading pass reading them) gives the fused
    kernel's outputs bit for bit on the GPU, in one band or in bands of 8 rows."""
    if slots is not None:
        monkeypatch.setenv("IRGSPP_RELIGHT_TWO_PASS_SLOTS", slots)
    _, (mg, gg, eg), _ = _scene("cuda", sun=1e5, width=width)
    for counts in ((8, 4, 4), (6, 2, 0)):
        a = shade_gbuffer(gg, mg, eg, counts, seed=9, backend="native")
        b = shade_gbuffer(gg, mg, eg, counts, seed=9, backend="native", schedule="two-pass")
        assert float(a["indirect"].abs().sum()) > 0
        for k in a:
            assert torch.equal(a[k], b[k]), (counts, k)


@pytest.mark.skipif(
    not torch.cuda.is_available() or not has_native("relight", "cuda"), reason="needs CUDA build"
)
def test_cuda_matches_cpu_stratified_and_no_mesh():
    (mc, gc, ec), (mg, gg, eg), _ = _scene("cuda")
    a = shade_gbuffer(gg, mg, eg, stratified=16, seed=4, backend="native")
    b = shade_gbuffer(gc, mc, ec, stratified=16, seed=4, backend="native")
    _compare({k: a[k] for k in ("direct", "indirect")}, {k: b[k] for k in ("direct", "indirect")},
             torch.tensor(1e-2), gc.mask, "stratified")  # fmt: skip
    a = shade_gbuffer(gg, None, eg, (8, 4, 4), seed=4, backend="native")
    b = shade_gbuffer(gc, None, ec, (8, 4, 4), seed=4, backend="native")
    _compare(a, b, torch.tensor(1e-2), gc.mask, "no mesh")


@pytest.mark.skipif(
    not torch.cuda.is_available() or not has_native("relight", "cuda"), reason="needs CUDA build"
)
def test_cuda_relight_pipeline():
    from irgspp.gaussians import Gaussians2D

    (mc, _, ec), (mg, _, eg), cam = _scene("cuda")
    g = Gaussians2D.from_points(mg.vertices, mg.attrs[:, 5:8], scale=0.06, opacity=0.9, sh_degree=0)
    res = relight(g, mg, eg, cam.to("cuda"), spp=(8, 4, 4), denoise=True, background=0.25)
    assert res.image.is_cuda and torch.isfinite(res.image).all()
    bgpix = res.image[~res.mask]
    assert torch.equal(bgpix, torch.full_like(bgpix, 0.25))
    res_cpu = relight(g.to("cpu"), mc, ec, cam, spp=(8, 4, 4), denoise=True, background=0.25)
    # Raster and denoiser differ by float rounding only; compare image means.
    ma, mb = float(res.image.mean()), float(res_cpu.image.mean())
    assert abs(ma - mb) <= 2e-3 * abs(mb) + 1e-5, (ma, mb)
