"""Mitsuba 3 agrees with irgspp's conventions (DESIGN.md) as scripts/make_scene.py uses it:
env-map orientation and row placement, sensor pose, depth AOV. Small scalar_rgb renders
(< 1 s each)."""

import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest
import torch

mi = pytest.importorskip("mitsuba")

from irgspp.camera import Camera  # noqa: E402
from irgspp.envmap import EnvMap  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
_spec = importlib.util.spec_from_file_location("make_scene", ROOT / "scripts" / "make_scene.py")
ms = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(ms)


@pytest.fixture(scope="module", autouse=True)
def variant():
    mi.set_variant("scalar_rgb")
    mi.set_log_level(mi.LogLevel.Error)


def _mitsuba_env_eval(arr: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    import drjit as dr

    em = mi.load_dict(
        {
            "type": "envmap",
            "bitmap": mi.Bitmap(np.ascontiguousarray(arr, np.float32)),
            "to_world": mi.ScalarTransform4f(ms.ENV_TO_WORLD),
        }
    )
    out = []
    for d in dirs:
        si = dr.zeros(mi.SurfaceInteraction3f)
        si.wi = mi.Vector3f(*(-d))  # eval looks along -wi
        out.append(np.array(em.eval(si)))
    return np.array(out).reshape(-1, 3)


def test_envmap_lookup_matches_ours():
    """Mitsuba's envmap of the 2H+1-row map == EnvMap.lookup (bilinear) of the original, at
    random directions; the raw map would be up to half a texel off in v."""
    rng = np.random.default_rng(0)
    data = rng.random((8, 16, 3)).astype(np.float32)
    d = torch.nn.functional.normalize(
        torch.randn(500, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(1)), dim=-1
    )
    ours = EnvMap(torch.from_numpy(data).double()).lookup(d).numpy()
    theirs = _mitsuba_env_eval(ms.mitsuba_envmap_rows(data), d.numpy())
    np.testing.assert_allclose(theirs, ours, atol=2e-5)  # float32 inside Mitsuba
    raw = _mitsuba_env_eval(data, d.numpy())
    assert np.abs(raw - ours).max() > 0.05, "row placement differs without the resampling"


def test_envmap_coloured_spots_seen_by_sensor():
    """Bright spots at known directions (+X red, +Y green, +Z blue) seen by a Mitsuba sensor
    built from a Blender c2w: each spot lands in the pixel irgspp.camera predicts."""
    H, W = 64, 128
    data = np.full((H, W, 3), 0.01, np.float32)
    spots = {(1.0, 0.0, 0.0): 0, (0.0, 1.0, 0.0): 1, (0.0, 0.6, 0.8): 2}
    env = EnvMap(torch.from_numpy(data))
    for d, ch in spots.items():
        uv = __import__("irgspp.envmap", fromlist=["dir_to_uv"]).dir_to_uv(torch.tensor(d))
        i, j = int(uv[1] * H), int(uv[0] * W) % W
        data[max(i - 1, 0) : i + 2, j - 1 : j + 2, ch] = 50.0
    del env
    for d, ch in spots.items():
        d = np.array(d)
        cam = Camera.look_at(
            [0, 0, 0],
            d,
            up=(0.0, 0.0, 1.0) if abs(d[2]) < 0.9 else (1.0, 0.0, 0.0),
            fov_x=math.radians(60),
            width=48,
            height=32,
        )
        scene = mi.load_dict(
            {
                "type": "scene",
                "integrator": {"type": "direct"},
                "env": {
                    "type": "envmap",
                    "bitmap": mi.Bitmap(ms.mitsuba_envmap_rows(data)),
                    "to_world": mi.ScalarTransform4f(ms.ENV_TO_WORLD),
                },
            }
        )
        img = np.array(mi.render(scene, sensor=ms._sensor(mi, cam, 4)))[..., ch]
        ys, xs = np.nonzero(img > 5.0)
        assert len(xs) > 0, f"spot {d} not visible"
        c = np.array([xs.mean() + 0.5, ys.mean() + 0.5])
        np.testing.assert_allclose(c, [cam.width / 2, cam.height / 2], atol=2.5)  # spot ~3 texels wide


def test_sensor_projects_point_where_camera_predicts():
    """A small emissive sphere at P appears at cam.project(P) (sub-pixel, centroid)."""
    cam = Camera.look_at([3.0, -2.0, 1.5], [0.2, 0.1, 0.0], fov_x=0.9, width=64, height=48)
    for P in ([0.5, -0.3, 0.4], [-0.4, 0.6, -0.2]):
        scene = mi.load_dict(
            {
                "type": "scene",
                "integrator": {"type": "direct"},
                "s": {
                    "type": "sphere",
                    "center": P,
                    "radius": 0.03,
                    "emitter": {"type": "area", "radiance": {"type": "rgb", "value": 1.0}},
                },
            }
        )
        img = np.array(mi.render(scene, sensor=ms._sensor(mi, cam, 64)))[..., 0]
        ys, xs = np.mgrid[0 : cam.height, 0 : cam.width]
        c = np.array([(img * (xs + 0.5)).sum(), (img * (ys + 0.5)).sum()]) / img.sum()
        px, z = cam.project(torch.tensor(P, dtype=torch.float64))
        assert float(z) > 0
        np.testing.assert_allclose(c, px.numpy(), atol=0.15)


def test_depth_aov_is_ray_distance_from_near_plane():
    """Mitsuba 3.9.1's depth AOV is t' = ray distance - near_clip / cos θ (rays start on the
    near plane), not z-depth; make_scene converts with z = t' cos θ + near_clip."""
    cam = Camera.look_at([1.0, -0.8, 3.0], [0.2, 0.1, 0.0], fov_x=0.9, width=32, height=24)
    near = 0.2
    sensor = mi.load_dict(
        {
            "type": "perspective",
            "fov": math.degrees(cam.fov_x),
            "fov_axis": "x",
            "near_clip": near,
            "to_world": mi.ScalarTransform4f(
                (cam.to_blender_c2w().double().numpy() @ ms.SENSOR_FLIP).tolist()
            ),
            "film": {"type": "hdrfilm", "width": 32, "height": 24, "rfilter": {"type": "box"}},
            "sampler": {"type": "independent", "sample_count": 64},
        }
    )
    scene = mi.load_dict(
        {
            "type": "scene",
            "integrator": {"type": "aov", "aovs": "dd:depth"},
            "plane": {"type": "rectangle", "to_world": mi.ScalarTransform4f().scale(20)},
        }
    )
    t = np.array(mi.render(scene, sensor=sensor))[..., 0]
    o, d, cos = cam.generate_rays(return_depth_scale=True)
    dist = (-o[..., 2] / d[..., 2]).double().numpy()  # plane z = 0
    cos = cos.double().numpy()
    hit = (o + d * torch.from_numpy(dist)[..., None].float()).double().numpy()
    ok = (dist > 0) & (np.abs(hit[..., :2]).max(-1) < 8.0)  # well inside the 40 x 40 plane
    assert ok.mean() > 0.5
    t, dist, cos = t[ok], dist[ok], cos[ok]
    np.testing.assert_allclose(t, dist - near / cos, rtol=5e-3)  # pixel-footprint average vs centre
    z = t * cos + near
    np.testing.assert_allclose(z, dist * cos, rtol=5e-3)
    assert np.abs(t - dist * cos).max() > 0.1, "the AOV is not z-depth"


def test_mitsuba_rows_resampling_exact():
    data = np.random.default_rng(2).random((5, 7, 3))
    r = ms.mitsuba_envmap_rows(data)
    assert r.shape == (11, 7, 3)
    np.testing.assert_array_equal(r[1::2], data)
    np.testing.assert_allclose(r[2:-1:2], 0.5 * (data[1:] + data[:-1]))
    np.testing.assert_array_equal(r[0], data[0])
    np.testing.assert_array_equal(r[-1], data[-1])


def test_generated_meshes_face_outward():
    for v, f, _, n in (ms.make_blob(16, 32), ms.make_torus(32, 16, 0.6, 0.2, (0.1, 0.2, 0.0), 30)):
        fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        nf = n[f].mean(1)
        assert float(((fn * nf).sum(1) > 0).mean()) > 0.99
        assert np.allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-6)
    v, *_ = ms.make_blob(16, 32)
    assert np.ptp(v[:33], axis=0).max() < 1e-12 and np.ptp(v[-33:], axis=0).max() < 1e-12, "pinched pole"


def test_texture_rows_follow_v():
    """gt.json says texture PNG row 0 is v = 0 in Mitsuba's uv lookup: the albedo AOV of a
    textured mesh equals the texture sampled at the uv AOV with row = v·H (not (1 - v)·H)."""
    tex = ms.make_textures("blob", 64, 128, 0)
    v, f, uv, n = ms.make_blob(24, 48)
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        ply = Path(d) / "b.ply"
        ms.write_ply(ply, v, f, uv, n)
        objs = {"blob": {"ply": ply, "tex": tex}}
        scene = mi.load_dict(
            ms._scene_dict(mi, objs, "albedo", {"type": "aov", "aovs": "aa:albedo,uv:uv"}, None)
        )
        cam = Camera.look_at([4, 0, 1], [0, 0, 0], fov_x=0.7, width=64, height=48)
        im = np.array(mi.render(scene, sensor=ms._sensor(mi, cam, 1)))
    alb, uvs = im[..., :3], im[..., 3:5]
    m = alb.sum(-1) > 0
    A = tex["albedo"]
    H, W = A.shape[:2]
    u, vv = uvs[m][:, 0], uvs[m][:, 1]

    def nearest(rows):
        x = np.round((u * W - 0.5) % W).astype(int) % W
        y = np.round(np.clip(rows * H - 0.5, 0, H - 1)).astype(int)
        return A[y, x]

    assert np.median(np.abs(nearest(vv) - alb[m])) < 0.02
    assert np.median(np.abs(nearest(1 - vv) - alb[m])) > 0.05


@pytest.mark.slow
def test_generator_end_to_end(tmp_path):
    """make_scene.py -> TensoIR + NeRO folders that load, with GT cameras (about 20-60 s)."""
    out = tmp_path / "scene"
    ms.main(
        [
            "--preset",
            "tiny",
            "--out",
            str(out),
            "--n-train",
            "3",
            "--n-test",
            "2",
            "--spp",
            "4",
            "--aov-spp",
            "2",
            "--formats",
            "tensoir,nero",
            "--variant",
            "scalar_rgb",
        ]
    )
    from irgspp.data import load_scene

    s = load_scene(out)
    n = load_scene(out / "nero")
    assert len(s.frames["train"]) == 3 and len(s.frames["test"]) == 2
    assert len(n) == 5 and s.relight_names == ("city", "forest")
    assert not (tmp_path / "scene.partial").exists()


def test_patch_textures_are_piecewise_constant():
    """The lowgloss preset's "patches" textures: 8 x 6 constant cells of the palette, dielectric,
    rough; the two objects' seeds give different layouts; an unknown kind is an error."""
    t = ms.make_textures("patches", 64, 128, 0)
    a, r, m = (t[k].astype(np.float64) for k in ("albedo", "roughness", "metallic"))
    assert a.shape == (64, 128, 3) and r.shape == (64, 128) and not m.any()
    v_cell = np.floor((np.arange(64) + 0.5) / 64 * 6).astype(int)
    u_cell = np.floor((np.arange(128) + 0.5) / 128 * 8).astype(int)
    for cv in range(6):
        for cu in range(8):
            block = a[v_cell == cv][:, u_cell == cu]
            assert np.ptp(block.reshape(-1, 3), axis=0).max() == 0.0
            assert np.ptp(r[v_cell == cv][:, u_cell == cu]) == 0.0
    colours = np.unique(a.reshape(-1, 3), axis=0)
    assert 3 <= len(colours) <= len(ms.PATCH_PALETTE)
    assert np.abs(colours[:, None] - ms.PATCH_PALETTE[None]).max(-1).min(1).max() < 1 / 255 + 1e-9
    assert 0.45 - 1 / 255 <= r.min() and r.max() <= 0.8 + 1 / 255
    assert not np.array_equal(ms.make_textures("patches", 64, 128, 17)["albedo"], t["albedo"])
    with pytest.raises(ValueError, match="unknown texture kind"):
        ms.make_textures("marble", 8, 8, 0)


def test_glossy_patch_textures():
    """The glossy preset's "glossy_patches": 8 x 6 constant cells, metal cells (metallic 1, a metal
    palette colour, roughness 0.06-0.25) and dielectric ones (palette, 0.08-0.3), none rough."""
    t = ms.make_textures("glossy_patches", 64, 128, 3)
    a, r, m = (t[k].astype(np.float64) for k in ("albedo", "roughness", "metallic"))
    v_cell = np.floor((np.arange(64) + 0.5) / 64 * 6).astype(int)
    u_cell = np.floor((np.arange(128) + 0.5) / 128 * 8).astype(int)
    metal_cells = 0
    for cv in range(6):
        for cu in range(8):
            sel = (v_cell == cv)[:, None] & (u_cell == cu)[None, :]
            assert np.ptp(a[sel], axis=0).max() == 0.0 and np.ptp(r[sel]) == 0.0 and np.ptp(m[sel]) == 0.0
            colour, rough, metal = a[sel][0], r[sel][0], m[sel][0]
            palette = ms.METAL_PALETTE if metal == 1.0 else ms.PATCH_PALETTE
            assert metal in (0.0, 1.0)
            assert np.abs(palette - colour).max(-1).min() < 1 / 255 + 1e-9
            lo, hi = (0.06, 0.25) if metal == 1.0 else (0.08, 0.3)
            assert lo - 1 / 255 <= rough <= hi + 1 / 255
            metal_cells += int(metal == 1.0)
    assert 4 <= metal_cells <= 32  # about a third of the 48 cells
