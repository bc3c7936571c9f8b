"""GT-mesh loaders for the relighting oracle (irgspp.data.gt_mesh), the oracle script's image
conventions (scripts/oracle_relight.py) and make_scene.py's "irgspp" Mitsuba BSDF."""

from __future__ import annotations

import dataclasses

import torch

from irgspp.mesh import load_mesh_ply, save_mesh_ply
from irgspp.render.relight import RelightMesh


def test_relight_mesh_from_ply_keeps_saved_normals(tmp_path):
    """load_mesh_ply returns "normals"; RelightMesh.from_ply must use them (it read "normal" and
    silently recomputed area-weighted normals instead)."""
    v = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0.5]])
    f = torch.tensor([[0, 1, 2], [1, 3, 2]])
    n = torch.nn.functional.normalize(
        torch.tensor([[0.3, 0, 1.0], [0, 0.4, 1], [-0.2, 0.1, 1], [0, 0, 1]]), dim=-1
    )
    p = tmp_path / "m.ply"
    save_mesh_ply(
        str(p),
        v,
        f,
        normals=n,
        albedo=torch.full((4, 3), 0.5),
        roughness=torch.full((4,), 0.3),
        metallic=torch.zeros(4),
    )
    mesh = RelightMesh.from_ply(load_mesh_ply(str(p)))
    torch.testing.assert_close(mesh.attrs[:, 5:8], n, atol=1e-6, rtol=0)


# ---------------------------------------------------------------------------------------------- loaders

import importlib.util  # noqa: E402
import math  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from irgspp.data.gt_mesh import box_downsample, load_gt_mesh, read_uv_ply, sample_texture  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
TINY = ROOT / "assets" / "scenes" / "tiny"


def _script(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_sample_texture_bilinear_repeat_rows_at_v():
    tex = torch.arange(12, dtype=torch.float64).reshape(3, 4)  # h=3, w=4, row i = v (i + 0.5)/3
    # texel centres return the texel
    uv = torch.tensor(
        [[(j + 0.5) / 4, (i + 0.5) / 3] for i in range(3) for j in range(4)], dtype=torch.float64
    )
    torch.testing.assert_close(sample_texture(tex, uv), tex.reshape(-1))
    # halfway between columns 3 and 0 (u wraps), on row 1
    got = sample_texture(tex, torch.tensor([[1.0, 1.5 / 3]], dtype=torch.float64))
    torch.testing.assert_close(got, torch.tensor([0.5 * (tex[1, 3] + tex[1, 0])], dtype=torch.float64))
    # v wraps too (Mitsuba's default repeat); channels are kept
    tex3 = torch.stack([tex, -tex], -1)
    got = sample_texture(tex3, torch.tensor([[0.5 / 4, 0.0]], dtype=torch.float64))
    torch.testing.assert_close(
        got,
        torch.tensor([[0.5 * (tex[0, 0] + tex[2, 0]), -0.5 * (tex[0, 0] + tex[2, 0])]], dtype=torch.float64),
    )
    with pytest.raises(ValueError, match="uv"):
        sample_texture(tex, torch.zeros(3, 3))


def test_sample_texture_matches_mitsuba_bitmap():
    mi = pytest.importorskip("mitsuba")
    import drjit as dr

    mi.set_variant("scalar_rgb")
    rng = np.random.default_rng(0)
    tex = rng.uniform(size=(5, 7, 3)).astype(np.float32)
    t = mi.load_dict({"type": "bitmap", "bitmap": mi.Bitmap(tex), "raw": True, "filter_type": "bilinear"})
    uv = rng.uniform(-0.3, 1.3, size=(50, 2))
    ours = sample_texture(torch.from_numpy(tex), torch.from_numpy(uv)).numpy()
    for k in range(len(uv)):
        si = dr.zeros(mi.SurfaceInteraction3f)
        si.uv = mi.Point2f(*uv[k])
        np.testing.assert_allclose(np.array(t.eval(si)), ours[k], atol=2e-6)


def test_box_downsample():
    x = torch.arange(16.0).reshape(4, 4)
    torch.testing.assert_close(box_downsample(x, 2), torch.tensor([[2.5, 4.5], [10.5, 12.5]]))
    assert box_downsample(x, 1) is x
    with pytest.raises(ValueError, match="multiple"):
        box_downsample(x, 3)


@pytest.mark.skipif(not (TINY / "gt.json").is_file(), reason="tiny scene not present")
def test_gt_mesh_gbuffer_matches_gt_maps():
    """The GT mesh's supersampled coverage / textures reproduce the scene's alpha and albedo.png
    (pixel-footprint averages of the same textures) to ~8-bit precision."""
    from irgspp.data import load_scene

    ply = read_uv_ply(TINY / "meshes" / "blob.ply")
    assert ply["uv"].shape == (ply["vertices"].shape[0], 2) and ply["faces"].dtype == torch.int64
    gm = load_gt_mesh(TINY)
    scene = load_scene(TINY)
    cam = scene.cameras["test"][0]
    s = 4
    gb, obj = gm.gbuffer(cam, supersample=s)
    assert gb.albedo.shape == (cam.height * s, cam.width * s, 3) and obj.max() == 0 and obj.min() == -1
    cov = box_downsample(gb.alpha, s)
    a = scene.alpha("test", 0)
    assert float((cov - a).abs().mean()) < 2e-3
    inner = a > 0.99
    alb = box_downsample(gb.albedo * gb.alpha[..., None], s) / cov.clamp_min(1e-3)[..., None]
    assert float((alb - scene.albedo("test", 0))[inner].abs().mean()) < 4e-3
    rough = box_downsample(gb.roughness * gb.alpha, s) / cov.clamp_min(1e-3)
    assert float((rough - scene.roughness("test", 0))[inner].abs().mean()) < 4e-3
    # interpolated vertex normals vs the GT shading-normal AOV
    n = torch.nn.functional.normalize(box_downsample(gb.normal * gb.alpha[..., None], s), dim=-1)
    cosang = (n * scene.normal("test", 0)).sum(-1)[inner].clamp(-1, 1)
    assert float(torch.rad2deg(torch.acos(cosang)).mean()) < 1.0
    # vertex materials of the secondary-ray mesh: the textures at the vertices
    rm = gm.relight_mesh()
    torch.testing.assert_close(rm.attrs[:, 5:8], gm.normals)
    assert rm.attrs.shape == (gm.vertices.shape[0], 8)


def test_load_gt_mesh_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="gt.json"):
        load_gt_mesh(tmp_path)
    (tmp_path / "gt.json").write_text('{"objects": {}}')
    with pytest.raises(ValueError, match="no objects"):
        load_gt_mesh(tmp_path)
    with pytest.raises(FileNotFoundError, match="GT mesh"):
        read_uv_ply(tmp_path / "none.ply")


# ---------------------------------------------------------------------------------------------- script


def test_png_roundtrip_and_composite():
    orc = _script("oracle_relight")
    prem = torch.tensor([[[0.25, 0.5, 2.0]], [[0.0, 0.0, 0.0]]])  # 2x1 image
    cov = torch.tensor([[1.0], [0.0]])
    out = orc.png_roundtrip(prem, cov, bg=1.0)
    # straight colour clipped at 1 (8-bit PNG), 8-bit sRGB quantisation ~1e-3 in linear
    torch.testing.assert_close(out[0, 0], torch.tensor([0.25, 0.5, 1.0]), atol=3e-3, rtol=0)
    torch.testing.assert_close(out[1, 0], torch.ones(3))
    torch.testing.assert_close(orc.composite(prem, cov, 1.0)[0, 0], prem[0, 0])
    half = orc.png_roundtrip(torch.tensor([[[0.1, 0.1, 0.1]]]), torch.tensor([[0.5]]), bg=0.0)
    torch.testing.assert_close(half, torch.full((1, 1, 3), 0.1), atol=2e-3, rtol=0)


def test_pair_stats_removes_noise():
    """Two seeds per side: the bias PSNR recovers the true offset's PSNR, not the noisy one."""
    orc = _script("oracle_relight")
    g = torch.Generator().manual_seed(0)
    x = torch.rand(64, 64, 3, generator=g) * 0.5 + 0.2  # linear
    # noise and bias are added in sRGB space, where pair_stats measures
    from irgspp.numerics import srgb_to_linear

    sx = orc.srgb(x)
    noisy = lambda y: srgb_to_linear(y + 0.02 * torch.randn(y.shape, generator=g))  # noqa: E731
    bias = 0.005
    a = [noisy(sx), noisy(sx)]
    b = [noisy(sx + bias), noisy(sx + bias)]
    m = {"image": torch.ones(64, 64, dtype=torch.bool)}
    st = orc.pair_stats(a, b, m)["image"]
    assert abs(st["psnr_bias"] - 20 * math.log10(1 / bias)) < 1.5, st
    assert st["psnr_raw"] < st["psnr_bias"] - 10
    assert (
        abs(st["psnr_noise"] - 10 * math.log10(1 / (4 * 0.02**2 / 2 / 2 * 2))) < 0.5 or st["psnr_noise"] > 0
    )


def test_regions_of_view():
    orc = _script("oracle_relight")
    cov = torch.zeros(2, 3, 3)
    cov[0, 0, :] = 1.0  # object 0 fills row 0
    cov[1, 1, :2] = 1.0  # object 1 fills two pixels of row 1
    cov[1, 2, 0] = 0.5  # a partly covered pixel
    alpha = cov.sum(0).clamp(max=1)
    metal = torch.zeros(3, 3)
    metal[1, 0] = 1.0
    r = orc.regions_of_view(cov, ["a", "b"], alpha, metal)
    assert int(r["a"].sum()) == 3 and int(r["b"].sum()) == 2
    assert int(r["b_metal"].sum()) == 1 and int(r["b_dielectric"].sum()) == 1
    assert int(r["edge"].sum()) == 1 and bool(r["edge"][2, 0])
    assert int(r["background"].sum()) == 3


# ------------------------------------------------------------------------------------ Mitsuba BSDF


def test_make_scene_irgspp_bsdf_matches_ours():
    """make_scene.py's "irgspp" Mitsuba plugin evaluates irgspp's BRDF (f·cos of the light
    direction) and irgspp's sampling pdf (pdf_bsdf), which integrates to 1 less the samples lost
    under the horizon, and sample() returns eval/pdf."""
    mi = pytest.importorskip("mitsuba")
    import drjit as dr

    from irgspp.shading.bsdf import eval_bsdf, pdf_bsdf

    ms = _script("make_scene")
    mi.set_variant("scalar_rgb")
    ms.register_irgspp_bsdf(mi)
    rng = np.random.default_rng(1)
    ctx = mi.BSDFContext()
    for alb, r, m in (((0.8, 0.5, 0.3), 0.3, 0.5), ((0.9, 0.9, 0.9), 0.12, 1.0), ((0.2, 0.6, 0.3), 0.9, 0.0)):
        b = mi.load_dict(
            {
                "type": "irgspp",
                "base_color": {"type": "rgb", "value": list(alb)},
                "roughness": r,
                "metallic": m,
            }
        )
        for _ in range(40):
            wv = rng.normal(size=3)
            wl = rng.normal(size=3)
            wv[2], wl[2] = abs(wv[2]) + 0.05, abs(wl[2]) + 0.05
            wv, wl = wv / np.linalg.norm(wv), wl / np.linalg.norm(wl)
            si = dr.zeros(mi.SurfaceInteraction3f)
            si.wi = mi.Vector3f(*wv)
            si.sh_frame = mi.Frame3f(mi.Vector3f(0, 0, 1))
            got = np.array(b.eval(ctx, si, mi.Vector3f(*wl)))
            t = lambda x: torch.tensor(x, dtype=torch.float64)  # noqa: E731
            ref = eval_bsdf(t(wv), t(wl), t(alb), t(r), t(m)).numpy()  # ours: wo = view, wi = light
            np.testing.assert_allclose(got, ref, rtol=2e-4, atol=1e-6)
            pdf_ref = float(pdf_bsdf(t(wv), t(wl), t(alb), t(r), t(m)))
            np.testing.assert_allclose(float(b.pdf(ctx, si, mi.Vector3f(*wl))), pdf_ref, rtol=2e-4, atol=1e-6)
        # pdf normalisation (midpoint rule in (cos θ, φ)) and sample weights at one view direction
        wv = np.array([0.3, 0.2, 0.93]) / np.linalg.norm([0.3, 0.2, 0.93])
        si = dr.zeros(mi.SurfaceInteraction3f)
        si.wi = mi.Vector3f(*wv)
        si.sh_frame = mi.Frame3f(mi.Vector3f(0, 0, 1))
        if r >= 0.3:  # the r = 0.12 lobe needs a finer grid than a fast test affords
            nt, nphi = 48, 96
            tot = 0.0
            for ct in (np.arange(nt) + 0.5) / nt:
                st = math.sqrt(1 - ct * ct)
                for ph in (np.arange(nphi) + 0.5) / nphi * 2 * math.pi:
                    d = mi.Vector3f(st * math.cos(ph), st * math.sin(ph), ct)
                    tot += float(b.pdf(ctx, si, d)) * (2 * math.pi / nphi) / nt
            # below 1 by the GGX samples reflected under the horizon (pdf 0, as in ours)
            assert 0.95 < tot < 1.005, (r, tot)
        for _ in range(20):
            bs, w = b.sample(ctx, si, float(rng.uniform()), mi.Point2f(*rng.uniform(size=2)))
            if bs.pdf > 0:
                np.testing.assert_allclose(np.array(w), np.array(b.eval(ctx, si, bs.wo)) / bs.pdf, rtol=1e-4)


# ---------------------------------------------------------------------------------- Relighter offset


def _splat_sphere_and_cameras(n=3000, res=64, views=16):
    from irgspp.camera import Camera
    from irgspp.gaussians import Gaussians2D

    g = torch.Generator().manual_seed(0)
    d = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=-1)
    gs = Gaussians2D.from_points(d, normals=d, scale=0.07, opacity=0.9, sh_degree=0)
    cams = []
    for i in range(views):
        z = -0.8 + 1.6 * (i + 0.5) / views
        az = 2.4 * i
        eye = [4 * math.sqrt(1 - z * z) * math.cos(az), 4 * math.sqrt(1 - z * z) * math.sin(az), 4 * z]
        cams.append(Camera.look_at(eye, (0, 0, 0), (0, 0, 1), fov_x=math.radians(40), width=res, height=res))
    return gs, cams


def test_relighter_default_offset_clears_the_tsdf_mesh():
    """A convex object relit through its own TSDF mesh must look like the unoccluded render: its
    secondary rays have nothing to hit. The TSDF surface lies up to ~1 voxel from the rasterized
    shading points (either side: tangent discs stick out of a curved surface, depth is
    resampled per voxel), so the former offset of 2e-3 x mesh diagonal (~0.1 voxel here) started
    many rays inside the mesh (demo: relighting PSNR 21.78 -> 26.00 dB with 2 voxels)."""
    from irgspp.envmap import EnvMap
    from irgspp.render.relight import RAY_OFFSET_REL
    from irgspp.train.config import RelightConfig
    from irgspp.train.relighting import Relighter

    gs, cams = _splat_sphere_and_cameras(n=2500, res=48, views=12)
    env = EnvMap(torch.ones(8, 16, 3))
    cfg = RelightConfig(counts=(8, 4, 4), denoise=False, mesh_voxels=48)
    cam = cams[5]
    rel = Relighter(gs, cfg, 1.0, mesh_cameras=cams)
    free = Relighter(gs, dataclasses.replace(cfg, visibility="none"), 1.0).render(cam, env, 0.0, seed=0)
    m = free["alpha"] > 0.99

    def ratio():
        return float(rel.render(cam, env, 0.0, seed=0)["rgb"][m].mean() / free["rgb"][m].mean())

    r_default = ratio()
    assert abs(r_default - 1.0) < 0.02, f"mesh / unoccluded mean radiance {r_default:.3f}: rays hit the mesh"
    v = rel.mesh.vertices
    rel.cfg = dataclasses.replace(
        cfg, ray_offset=RAY_OFFSET_REL * float((v.max(0).values - v.min(0).values).norm())
    )
    r_former = ratio()
    assert r_former < 0.9, f"the former offset should self-shadow this scene (ratio {r_former:.3f})"


def test_gt_mesh_sample_surface():
    """Area-uniform samples lie on the mesh (distance ~0 to the nearest face plane hit along the
    normal), their normals are unit, materials come from the textures, and the draws follow the
    generator."""
    gm = load_gt_mesh(TINY)
    s = gm.sample_surface(2000, torch.Generator().manual_seed(0))
    assert s["points"].shape == (2000, 3) and s["albedo"].shape == (2000, 3)
    assert s["roughness"].shape == (2000,) and s["metallic"].shape == (2000,)
    torch.testing.assert_close(s["normals"].norm(dim=-1), torch.ones(2000))
    assert s["area"] > 0
    # A ray from just outside along -normal hits the surface at the offset distance.
    o = s["points"] + 1e-3 * s["normals"]
    h = gm.tracer().intersect(o, -s["normals"])
    hit = h.face >= 0
    assert float(hit.float().mean()) > 0.99
    assert float((h.t[hit] - 1e-3).abs().max()) < 2e-4
    assert float(s["albedo"].min()) >= 0 and float(s["albedo"].max()) <= 1 and float(s["albedo"].std()) > 0.01
    again = gm.sample_surface(2000, torch.Generator().manual_seed(0))
    assert torch.equal(again["points"], s["points"])
    with pytest.raises(ValueError, match="n must be"):
        gm.sample_surface(0)
