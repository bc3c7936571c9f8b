"""Relighting renderer: native C++ vs torch path per pixel, env-only limit, convergence with spp,
stiff cases (mirror metal, a 1e5 sun), API behaviour (exposure, rotation, background, validation).

The Mitsuba comparison lives in test_relight_mitsuba.py and the GPU one in test_relight_cuda.py.
"""

from __future__ import annotations

import math

import pytest
import torch
from relight_helpers import look_camera, sky_sun_env, sphere_on_plane, vertex_materials

from irgspp._native import has_native
from irgspp.render.relight import (
    GBuffer,
    RelightEnv,
    RelightMesh,
    default_denoise_iterations,
    finish,
    gbuffer_from_mesh,
    relight_gbuffer,
    shade_gbuffer,
)
from irgspp.shading.mis import mis_estimate

native = pytest.mark.skipif(not has_native("relight"), reason="native extension not built")


def _scene(w=32, h=24, subdiv=2, cells=2, sun=0.0, env_h=16, metallic=None, roughness=None):
    v, f, s = sphere_on_plane(subdiv, cells)
    alb, r, m = vertex_materials(v, s)
    if metallic is not None:
        m = torch.full_like(m, metallic)
    if roughness is not None:
        r = torch.full_like(r, roughness)
    mesh = RelightMesh(v, f, alb, r, m)
    cam = look_camera(w, h)
    gb = gbuffer_from_mesh(mesh, cam, smooth_normals=True)
    env = RelightEnv(sky_sun_env(env_h, sun=sun))
    return mesh, gb, env


def _query_cpu_bvh(mesh: RelightMesh) -> RelightMesh:
    """Make the torch path trace with the same native CPU BVH as the fused kernel (Embree can decide
    edge hits differently), so the two paths see identical hits."""
    mesh._tracers["query"] = mesh.tracer("native")
    return mesh


@native
def test_native_matches_torch_per_pixel():
    mesh, gb, env = _scene()
    _query_cpu_bvh(mesh)
    a = shade_gbuffer(gb, mesh, env, (4, 2, 2), seed=3, backend="native")
    b = shade_gbuffer(gb, mesh, env, (4, 2, 2), seed=3, backend="torch")
    for k in a:
        d = (a[k] - b[k]).abs()
        scale = b[k].abs().max()
        # Same samples and hits; float32 rounding of directions, pdfs and the split-sum lookups
        # (different operation grouping in torch) differ by a few ulps (measured: max 3.5e-6 of
        # the image maximum). A sample whose direction lands on a BVH box/triangle edge could flip
        # hit/miss, so we bound the per-pixel error for 99.5% of pixels and the mean tightly.
        tol = 2e-5 * scale + 1e-7
        frac = (d.amax(-1) <= tol).float().mean()
        assert frac >= 0.995, (
            f"{k}: only {float(frac):.4f} of pixels within {float(tol):.2e}, max {float(d.max())}"
        )
        assert float(d.mean()) <= 1e-5 * float(scale) + 1e-7, f"{k}: mean |diff| {float(d.mean())}"
    assert float(a["indirect"].abs().sum()) > 0, "scene should show inter-reflections"


@native
@pytest.mark.parametrize("width,row", [(4, 32), (8, 24)])
def test_wide_tree_gives_the_same_image(width, row):
    # The kernel traversing the four-wide (or compressed eight-wide) collapse finds the same closest
    # hits as on the binary tree.
    mesh2, gb, env = _scene(sun=30.0)
    v, f, s = sphere_on_plane(2, 2)
    alb, r, m = vertex_materials(v, s)
    mesh_w = RelightMesh(v, f, alb, r, m, bvh_width=width)
    assert mesh_w.native_arrays()[0].shape[1] == row and mesh2.native_arrays()[0].shape[1] == 16
    a = shade_gbuffer(gb, mesh2, env, (8, 4, 4), seed=5, backend="native")
    b = shade_gbuffer(gb, mesh_w, env, (8, 4, 4), seed=5, backend="native")
    assert float(a["indirect"].abs().sum()) > 0
    for k in a:
        assert torch.equal(a[k], b[k]), k
    with pytest.raises(ValueError, match="bvh_width"):
        RelightMesh(v, f, alb, r, m, bvh_width=3)


@native
@pytest.mark.parametrize("width", [2, 4, 8])
@pytest.mark.parametrize("counts", [(8, 4, 4), (6, 2, 0)])
@pytest.mark.parametrize("slots", [None, 2000])
def test_two_pass_schedule_is_the_fused_kernel(width, counts, slots, monkeypatch):
    # Tracing every sample first (hits stored) and shading from the store gives the fused kernel's
    # outputs bit for bit; slots=2000 cuts the 40x24 image into bands of 8 rows (the last 8 of 24
    # is a full band; 40 columns x 8 rows x S samples > 2000 forces the minimum band).
    mesh2, gb, env = _scene(w=40, h=24, sun=30.0)
    v, f, s = sphere_on_plane(2, 2)
    alb, r, m = vertex_materials(v, s)
    mesh = mesh2 if width == 2 else RelightMesh(v, f, alb, r, m, bvh_width=width)
    if slots is not None:
        monkeypatch.setenv("IRGSPP_RELIGHT_TWO_PASS_SLOTS", str(slots))
    a = shade_gbuffer(gb, mesh, env, counts, seed=7, backend="native")
    b = shade_gbuffer(gb, mesh, env, counts, seed=7, backend="native", schedule="two-pass")
    assert float(a["indirect"].abs().sum()) > 0 and float(a["direct"].abs().sum()) > 0
    for k in a:
        assert torch.equal(a[k], b[k]), k
    c = shade_gbuffer(gb, None, env, counts, seed=7, backend="native", schedule="two-pass")
    assert torch.equal(c["direct"], shade_gbuffer(gb, None, env, counts, seed=7, backend="native")["direct"])
    with pytest.raises(ValueError, match="schedule"):
        shade_gbuffer(gb, mesh, env, counts, seed=7, backend="native", schedule="wavefront")
    with pytest.raises(ValueError, match="two-pass"):
        shade_gbuffer(gb, mesh, env, stratified=4, seed=7, backend="native", schedule="two-pass")


@native
def test_native_matches_torch_with_embree():
    pytest.importorskip("embreex")
    mesh, gb, env = _scene()
    a = shade_gbuffer(gb, mesh, env, (4, 2, 2), seed=5, backend="native")
    b = shade_gbuffer(gb, mesh, env, (4, 2, 2), seed=5, backend="torch")
    assert mesh.tracer("query").backend == "embree"
    tot_a = a["direct"] + a["indirect"]
    tot_b = b["direct"] + b["indirect"]
    d = (tot_a - tot_b).abs().amax(-1)
    # Embree vs our BVH: identical except for rays grazing edges (a handful of samples).
    frac = (d <= 1e-4 * tot_b.max() + 1e-6).float().mean()
    assert frac >= 0.99, f"{float(frac)}"
    assert abs(float(tot_a.mean() - tot_b.mean())) <= 1e-3 * float(tot_b.mean())


@pytest.mark.parametrize("backend", ["torch", pytest.param("native", marks=native)])
def test_env_only_limit(backend):
    """No mesh (and a mesh far away behind the camera) -> direct = irgspp.shading's env-only MIS
    estimate with the same seed, indirect = 0."""
    _, gb, env = _scene()
    counts = (4, 2, 2)
    m = gb.mask
    pix = torch.arange(gb.mask.numel()).reshape(gb.mask.shape)[m]
    ref = mis_estimate(gb.normal[m], gb.wo[m], gb.albedo[m], gb.roughness[m], gb.metallic[m],
                       _env_light(env), counts, 7, light_sampler=env.sampler, pixel=pix)  # fmt: skip
    v = torch.tensor([[100.0, 100, 100], [100.1, 100, 100], [100, 100.1, 100]])
    f = torch.tensor([[0, 1, 2]])
    far = RelightMesh(v, f, torch.ones(3, 3), torch.ones(3), torch.zeros(3))
    for mesh in (None, far):
        out = shade_gbuffer(gb, mesh, env, counts, seed=7, backend=backend)
        torch.testing.assert_close(out["direct"][m], ref, rtol=2e-5, atol=1e-6)
        assert float(out["indirect"].abs().max()) == 0.0
        assert float(out["direct"][~m].abs().max()) == 0.0


def _env_light(env):
    from irgspp.shading.mis import env_light

    return env_light(env.map)


@native
def test_convergence_one_over_sqrt_spp():
    """RMS error against a high-spp render falls like spp^-1/2 (log-log slope in [-0.65, -0.35])."""
    mesh, gb, env = _scene(w=32, h=24)
    ref = sum(
        _total(shade_gbuffer(gb, mesh, env, (32, 16, 16), seed=100 + k, backend="native")) for k in range(16)
    )
    ref = ref / 16
    m = gb.mask
    spps, errs = [], []
    for n in (4, 16, 64):
        counts = (n // 2, n // 4, n // 4)
        e2 = []
        for seed in range(4):
            est = _total(shade_gbuffer(gb, mesh, env, counts, seed=seed, backend="native"))
            e2.append(((est - ref)[m] ** 2).mean())
        spps.append(n)
        errs.append(float(torch.stack(e2).mean().sqrt()))
    slope = (math.log(errs[-1]) - math.log(errs[0])) / (math.log(spps[-1]) - math.log(spps[0]))
    assert -0.65 <= slope <= -0.35, f"errors {errs} at spp {spps}: slope {slope:.3f}"


def _total(o):
    return o["direct"] + o["indirect"]


@pytest.mark.parametrize("backend", ["torch", pytest.param("native", marks=native)])
def test_stiff_mirror_and_sun(backend):
    """Mirror-like metal (r = 0.02) under a sun 1e5 x the sky: finite, non-negative, and no
    fireflies beyond the estimator's own bound. Each MIS sample contributes
    f·cos·L/Σ n_k p_k ≤ L·(albedo/n_cos + 1/n_ggx) (cosine: f_d cos/p_cos = albedo·(1-m); GGX VNDF:
    f_s cos/p = F·G2/G1 ≤ 1), and L ≤ max(map) on a miss, ≤ max split-sum radiance on a hit ≤
    max(map)·(1 + 1) (diffuse irradiance / π and prefiltered radiance are averages of the map)."""
    for metal, rough in ((1.0, 0.02), (0.0, 0.02), (0.0, 1.0)):
        mesh, gb, env = _scene(sun=1e5, metallic=metal, roughness=rough)
        counts = (4, 2, 2)
        out = shade_gbuffer(gb, mesh, env, counts, seed=1, backend=backend)
        tot = _total(out)
        assert torch.isfinite(tot).all() and (tot >= 0).all()
        lmax = float(env.map.data.max()) * 2.0
        per_sample = lmax * (float(gb.albedo.max()) / counts[0] + 1.0 / counts[1])
        bound = sum(counts) * per_sample
        assert float(tot.max()) <= bound, f"m={metal} r={rough}: max {float(tot.max())} > bound {bound}"
        # A 1e5 sun must not make most pixels fireflies: the median stays near the sky level.
        med = float(tot[gb.mask].median())
        assert med < 0.05 * bound


@native
def test_stiff_sun_converges_diffuse():
    """A diffuse scene under a 1e5 sun: light sampling finds the sun, so 16 spp is within a few
    percent of 1024 spp on average (no rare huge samples dominating)."""
    mesh, gb, env = _scene(sun=1e5, metallic=0.0, roughness=1.0)
    ref = (
        sum(
            _total(shade_gbuffer(gb, mesh, env, (32, 16, 16), seed=50 + k, backend="native"))
            for k in range(16)
        )
        / 16
    )
    est = _total(shade_gbuffer(gb, mesh, env, (8, 4, 4), seed=0, backend="native"))
    m = gb.mask
    rel = float((est[m].mean() - ref[m].mean()).abs() / ref[m].mean())
    assert rel < 0.05, rel
    ratio = est[m].amax(-1) / ref[m].amax(-1).clamp_min(1e-6)
    assert float((ratio > 10).float().mean()) < 0.002, (
        "fireflies: >0.2% of pixels 10x brighter than converged"
    )


def test_finish_exposure_background_and_denoise():
    mesh, gb, env = _scene()
    out = shade_gbuffer(gb, mesh, env, (4, 2, 2), seed=0, backend="torch")
    bg = torch.tensor([0.1, 0.2, 0.3])
    r1 = finish(gb, out, denoise=False, exposure=1.0, background=bg)
    r2 = finish(gb, out, denoise=False, exposure=2.0, background=bg)
    m = gb.mask
    torch.testing.assert_close(r2.radiance[m], 2 * r1.radiance[m])
    assert torch.equal(r1.image[~m], bg.expand(int((~m).sum()), 3))
    if has_native("denoise_filter"):
        for mode in ("split", "demodulate", "plain"):
            rd = finish(gb, out, denoise=True, denoise_mode=mode, background=bg)
            assert torch.equal(rd.image[~m], r1.image[~m]), "background must stay untouched"
            assert torch.isfinite(rd.image).all()
            # The filter smooths: the foreground's pixel-to-pixel variation drops.
            assert float(rd.radiance[m].std()) <= float(r1.radiance[m].std()) * 1.01


def test_finish_split_layers_exact_for_proportional_signals():
    """Each split layer is demodulated by what it is proportional to: layers that are exactly factor x
    constant come back unchanged through the filter (the wiring of the three layers to their factors).
    The albedo-only mode blurs the same input (its specular layer is not demodulated)."""
    if not has_native("denoise_filter"):
        pytest.skip("native denoiser not built")
    mesh, gb, env = _scene(w=48, h=36)
    sh = shade_gbuffer(gb, mesh, env, (2, 1, 1), seed=0, backend="torch")
    fd = (1.0 - gb.metallic)[..., None] * gb.albedo
    sa, sp = sh["specular_albedo"], sh["specular_prefiltered"]
    assert float(sa[gb.mask].min()) > 0 and float(sp[gb.mask].min()) > 0
    dd = fd * torch.tensor([0.7, 0.8, 0.9])
    ds = sa * sp * torch.tensor([0.5, 0.4, 0.3])
    idf = fd * torch.tensor([0.2, 0.1, 0.3])
    isp = sa * torch.tensor([0.05, 0.06, 0.07])
    m = gb.mask[..., None]
    z = lambda x: torch.where(m, x, torch.zeros_like(x))  # noqa: E731
    shaded = {"direct": z(dd + ds), "indirect": z(idf + isp), "diffuse": z(dd + idf),
              "direct_diffuse": z(dd), "specular_albedo": sa, "specular_prefiltered": sp}  # fmt: skip
    want = z(dd + ds + idf + isp)
    opts = {"iterations": 3}
    got = finish(gb, shaded, denoise=True, denoise_options=opts).radiance
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-7)
    old = finish(gb, shaded, denoise=True, denoise_mode="demodulate", denoise_options=opts).radiance
    assert float((old - want).abs().max()) > 1e-3 * float(want.max())
    with pytest.raises(ValueError, match="specular_albedo"):
        finish(gb, {k: shaded[k] for k in ("direct", "indirect", "diffuse", "direct_diffuse")}, denoise=True)


def test_default_denoise_iterations_rule():
    # The calibrated points of benchmarks/denoise_gap.py (16 spp: 3 passes at 128-400 px, 4 at 800;
    # 512 spp: 1), monotone in resolution (up) and in spp (down), clamped to [1, 5].
    d = default_denoise_iterations
    assert [d(r, r) for r in (128, 256, 400, 800)] == [3, 3, 3, 4]
    assert d(800, 800, 16) == d(800, 800) == d(800, 800, 4) and d(800, 800, 32) == 3
    assert d(800, 800, 512) == 1 and d(256, 256, 512) == 1
    sizes, spps = (8, 32, 100, 200, 500, 1000, 3000, 10**5), (1, 16, 17, 64, 512, 10**6)
    for s in spps:
        got = [d(r, r, s) for r in sizes]
        assert got == sorted(got) and 1 <= min(got) and max(got) <= 5, (s, got)
    for r in sizes:
        got = [d(r, r, s) for s in spps]
        assert got == sorted(got, reverse=True), (r, got)
    assert d(200, 900) == d(200, 200)  # the shorter side
    mesh, gb, env = _scene()
    out = shade_gbuffer(gb, mesh, env, (2, 1, 1), seed=0, backend="torch")
    with pytest.raises(ValueError, match="spp"):
        finish(gb, out, spp=0)


@pytest.mark.parametrize("backend", ["torch", pytest.param("native", marks=native)])
def test_rotation_matches_rotated_map(backend):
    """rotation=φ equals passing the map rotated by φ (and differs from no rotation)."""
    mesh, gb, _ = _scene()
    em = sky_sun_env(16)
    phi = 2 * math.pi * 5 / em.W  # exact roll
    a = relight_gbuffer(gb, mesh, em, (2, 1, 1), denoise=False, rotation=phi, seed=2, backend=backend)
    b = relight_gbuffer(
        gb, mesh, RelightEnv(em.rotated(phi)), (2, 1, 1), denoise=False, seed=2, backend=backend
    )
    c = relight_gbuffer(gb, mesh, em, (2, 1, 1), denoise=False, seed=2, backend=backend)
    torch.testing.assert_close(a.image, b.image)
    assert float((a.image - c.image).abs().max()) > 1e-3


def test_validation_errors():
    mesh, gb, env = _scene(w=8, h=6)
    with pytest.raises(ValueError, match="spp|counts"):
        shade_gbuffer(gb, mesh, env, (0, 0, 0), backend="torch")
    with pytest.raises(ValueError, match="seed"):
        shade_gbuffer(gb, mesh, env, 4, seed=-1, backend="torch")
    with pytest.raises(ValueError, match="backend"):
        shade_gbuffer(gb, mesh, env, 4, backend="gpu")
    bad = GBuffer(**{**gb.__dict__, "roughness": gb.roughness[:, :-1]})
    with pytest.raises(ValueError, match="gbuffer.roughness"):
        shade_gbuffer(bad, mesh, env, 4, backend="torch")
    with pytest.raises(TypeError, match="env"):
        shade_gbuffer(gb, mesh, "sky.exr", 4, backend="torch")
    with pytest.raises(ValueError, match="faces"):
        RelightMesh(
            torch.zeros(3, 3), torch.tensor([[0, 1, 3]]), torch.ones(3, 3), torch.ones(3), torch.zeros(3)
        )
    with pytest.raises(ValueError, match="denoise_options"):
        finish(gb, shade_gbuffer(gb, mesh, env, 4, backend="torch"), denoise_options={"sigma": 1.0})
    with pytest.raises(ValueError, match="exposure"):
        finish(gb, shade_gbuffer(gb, mesh, env, 4, backend="torch"), denoise=False, exposure=float("nan"))


@native
def test_relight_from_gaussians_end_to_end():
    """Splats sampled on the scene's surface -> relight() runs through raster, shading, denoising."""
    from irgspp.gaussians import Gaussians2D
    from irgspp.render import relight

    if not has_native("raster_render"):
        pytest.skip("native rasterizer not built")
    mesh, _, env = _scene()
    v, n = mesh.vertices, mesh.attrs[:, 5:8]
    g = Gaussians2D.from_points(v, n, scale=0.15, opacity=0.9, sh_degree=0)
    cam = look_camera(40, 30)
    res = relight(g, mesh, env, cam, spp=(4, 2, 2), denoise=True, background=0.5)
    assert res.image.shape == (30, 40, 3) and torch.isfinite(res.image).all()
    assert bool(res.mask.any()) and bool((~res.mask).any())
    assert torch.equal(res.image[~res.mask], torch.full_like(res.image[~res.mask], 0.5))
    for k in ("albedo", "normal", "direct", "indirect"):
        assert getattr(res, k).shape == (30, 40, 3)
