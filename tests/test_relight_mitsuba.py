"""Direct lighting of the relighting renderer vs Mitsuba 3 on GT geometry.

A Lambertian sphere over a Lambertian ground quad (per-vertex albedo, constant per shape) under a
sky map. Mitsuba renders it with the ``direct`` integrator (emitter + BSDF sampling, one bounce)
and ``diffuse`` BSDFs; ours shades a G-buffer from primary mesh rays and we compare its
``direct_diffuse`` output (the diffuse lobe's direct term: Lambert is identical in both). Both
estimate the same integral, so they must agree within their Monte Carlo noise: we estimate each
side's per-pixel variance from independent seeds and check

- the mean squared difference over interior pixels ≈ the summed variances (ratio < 1.5; pixels at
  silhouettes are excluded since Mitsuba integrates the pixel's area and we shade its centre);
- the mean signed difference is within 4 standard errors (+0.5% for the pixel-footprint bias).

Conventions (DESIGN.md, "Mitsuba 3 facts"): envmap to_world = ENV_TO_WORLD with the map
resampled to 2H+1 rows; sensor to_world = Blender c2w @ diag(-1, 1, -1, 1).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from relight_helpers import icosphere, look_camera, sky_sun_env

from irgspp._native import has_native
from irgspp.mesh import save_mesh_ply
from irgspp.render.relight import RelightEnv, RelightMesh, gbuffer_from_mesh, shade_gbuffer

mi = pytest.importorskip("mitsuba")
pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not has_native("relight"), reason="native extension not built"),
]

ENV_TO_WORLD = [[0, 0, 1, 0], [1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 1]]
SENSOR_FLIP = np.diag([-1.0, 1.0, -1.0, 1.0])
SPHERE_ALBEDO = (0.8, 0.5, 0.3)
PLANE_ALBEDO = (0.3, 0.45, 0.6)


def _mitsuba_rows(data: np.ndarray) -> np.ndarray:
    """[H,W,3] -> [2H+1,W,3]: rows at v = j/(2H) hold our bilinear lookup (clamped at the poles),
    which is what Mitsuba's row placement v = j/(rows-1) needs to reproduce EnvMap.lookup."""
    h = data.shape[0]
    out = np.empty((2 * h + 1, *data.shape[1:]), dtype=np.float32)
    out[1::2] = data
    out[2:-1:2] = 0.5 * (data[:-1] + data[1:])
    out[0] = data[0]
    out[-1] = data[-1]
    return out


def _variant():
    for v in ("llvm_ad_rgb", "scalar_rgb"):
        try:
            mi.set_variant(v)
            return v
        except Exception:  # llvm needs libllvm; scalar always works
            continue
    pytest.skip("no usable mitsuba variant")


def _scene(tmp_path):
    vs, fs = icosphere(4)
    vs = vs.float()
    vp = torch.tensor([[-4.0, -4, -1], [4, -4, -1], [4, 4, -1], [-4, 4, -1]])
    fp = torch.tensor([[0, 1, 2], [0, 2, 3]])
    np_ = torch.tensor([0.0, 0.0, 1.0]).expand(4, 3)
    save_mesh_ply(str(tmp_path / "sphere.ply"), vs, fs, normals=vs)
    save_mesh_ply(str(tmp_path / "plane.ply"), vp, fp, normals=np_)
    v = torch.cat([vs, vp])
    f = torch.cat([fs, fp + vs.shape[0]])
    n = torch.cat([vs, np_])
    alb = torch.cat(
        [torch.tensor(SPHERE_ALBEDO).expand(vs.shape[0], 3), torch.tensor(PLANE_ALBEDO).expand(4, 3)]
    )
    ones = torch.ones(v.shape[0])
    mesh = RelightMesh(v, f, alb, ones, 0 * ones, normals=n)
    shape_id = torch.cat([torch.zeros(fs.shape[0]), torch.ones(2)])
    return mesh, shape_id


def _mitsuba_render(tmp_path, env, cam, spp, seed):
    c2w = cam.to_blender_c2w().double().numpy()
    scene = mi.load_dict(
        {
            "type": "scene",
            "integrator": {"type": "direct", "hide_emitters": True},
            "env": {
                "type": "envmap",
                "bitmap": mi.Bitmap(_mitsuba_rows(env.map.data.numpy())),
                "to_world": mi.ScalarTransform4f(ENV_TO_WORLD),
            },
            "sphere": {
                "type": "ply",
                "filename": str(tmp_path / "sphere.ply"),
                "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": list(SPHERE_ALBEDO)}},
            },
            "plane": {
                "type": "ply",
                "filename": str(tmp_path / "plane.ply"),
                "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": list(PLANE_ALBEDO)}},
            },
            "sensor": {
                "type": "perspective",
                "fov": math.degrees(cam.fov_x),
                "fov_axis": "x",
                "near_clip": 1e-3,
                "far_clip": 1e4,
                "to_world": mi.ScalarTransform4f((c2w @ SENSOR_FLIP).tolist()),
                "film": {
                    "type": "hdrfilm",
                    "width": cam.width,
                    "height": cam.height,
                    "pixel_format": "rgb",
                    "rfilter": {"type": "box"},
                },
                "sampler": {"type": "independent", "sample_count": spp},
            },
        }
    )
    return torch.from_numpy(np.array(mi.render(scene, seed=seed), dtype=np.float32)[..., :3])


def _interior(gb, mesh, shape_id, cam):
    """Pixels whose 3x3 neighbourhood hits the same shape (no silhouettes / shape boundaries)."""
    o, d = cam.generate_rays()
    hits = mesh.tracer("query").intersect(o.reshape(-1, 3), d.reshape(-1, 3))
    sid = torch.where(hits.face >= 0, shape_id[hits.face.clamp(min=0)], torch.full_like(hits.t, -1.0))
    sid = sid.reshape(gb.mask.shape)
    ok = gb.mask.clone()
    pad = torch.nn.functional.pad(sid[None, None], (1, 1, 1, 1), value=-2.0)[0, 0]
    h, w = sid.shape
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            ok &= pad[1 + dy : 1 + dy + h, 1 + dx : 1 + dx + w] == sid
    return ok


def test_direct_lighting_matches_mitsuba(tmp_path):
    _variant()
    mi.set_log_level(mi.LogLevel.Error)
    mesh, shape_id = _scene(tmp_path)
    env = RelightEnv(sky_sun_env(16, sun=0.0))
    cam = look_camera(48, 36, eye=(3.0, -3.4, 1.6), target=(0.0, 0.0, -0.4))
    gb = gbuffer_from_mesh(mesh, cam, smooth_normals=True)

    ours = torch.stack(
        [
            shade_gbuffer(gb, mesh, env, (32, 16, 16), seed=s, backend="native")["direct_diffuse"]
            for s in range(6)
        ]
    )
    theirs = torch.stack([_mitsuba_render(tmp_path, env, cam, 256, seed=s) for s in range(3)])
    m = _interior(gb, mesh, shape_id, cam)
    assert int(m.sum()) > 300, "too few interior pixels"

    mo, mt = ours.mean(0)[m], theirs.mean(0)[m]
    var_o = ours.var(0)[m] / ours.shape[0]  # variance of each side's mean image
    var_t = theirs.var(0)[m] / theirs.shape[0]
    diff = mo - mt
    ratio = float((diff**2).mean() / (var_o + var_t).mean())
    bias = float(diff.mean())
    se = float(((var_o + var_t).mean() / diff.numel()).sqrt())
    rel = bias / float(mt.mean())
    msg = (
        f"mean ours {float(mo.mean()):.5f} mitsuba {float(mt.mean()):.5f} bias {bias:.2e} (rel {rel:.2e}, "
        f"SE {se:.2e}); mean sq diff / noise var = {ratio:.3f}; pixels {int(m.sum())}"
    )
    print(msg)
    assert ratio < 1.5, msg
    assert abs(bias) < 4 * se + 5e-3 * float(mt.mean()), msg
