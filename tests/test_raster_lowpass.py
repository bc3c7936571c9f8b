"""The rasterizer's two low-pass modes ("area", the default, and 2DGS's "max"): native CPU vs the
float64 reference forward and backward on sub-pixel and edge-on splats (where the area weight
k < 1 is active), fp64 gradcheck of the weighted term, the silhouette of a dense sphere of small
splats (2DGS's max term dilates it by more than half a pixel, the area weight does not), and the
mode's bookkeeping in configs and checkpoints."""

from __future__ import annotations

import math

import pytest
import torch
from test_raster import MAPS, _as, _run, assert_mostly_close, gradcheck_reference

from irgspp._native import has_native
from irgspp.camera import Camera
from irgspp.raster import LOWPASS_MODES, get_lowpass, rasterize, set_lowpass
from irgspp.raster.scenes import orbit_cameras, random_scene, sphere_scene

native = pytest.mark.skipif(not has_native("raster_render"), reason="native extension not built")


def _small_scene():
    # 0.1-1 px splats (footprint ~0.064 world units per pixel at 45 px, fov 0.9, distance 3),
    # random orientations: many low-pass hits, many with k < 1 (small or seen edge-on).
    return random_scene(300, seed=7, sh_degree=1, num_features=3, scale_range=(0.006, 0.06))


def _lowpass_weights(scene, cam) -> torch.Tensor:
    """k = min(1, LP·|det H| / z³) per splat, from the reference preprocess (float64)."""
    from irgspp.constants import SPLAT_LOWPASS_INV_SQ
    from irgspp.raster import _camera_tensors, reference

    s = _as(scene, torch.float64)
    vm, K, _ = _camera_tensors([cam], torch.float64)
    pre = reference.preprocess(
        s["means"],
        s["quats"],
        s["scales"],
        s["opacities"],
        s["sh_coeffs"],
        1,
        vm,
        K,
        cam.width,
        cam.height,
        0.2,
        100.0,
    )
    H = pre["H"][0].reshape(-1, 3, 3)
    k = SPLAT_LOWPASS_INV_SQ * torch.linalg.det(H).abs() / H[:, 2, 2] ** 3
    return k.clamp(max=1.0)[pre["visible"][0]]


def test_small_scene_exercises_the_weight():
    scene = _small_scene()
    cams = orbit_cameras(2, 45, 37, seed=1)
    k = _lowpass_weights(scene, cams[0])
    assert (k < 0.5).float().mean() > 0.3 and (k == 1).any(), (
        "test scene should mix weighted and unweighted splats"
    )
    area = rasterize(**_as(scene, torch.float64), cameras=cams, backend="reference", lowpass="area")
    mx = rasterize(**_as(scene, torch.float64), cameras=cams, backend="reference", lowpass="max")
    # The weight lowers coverage where it is active; it never raises it.
    assert (area.alpha <= mx.alpha + 1e-12).all()
    assert float((mx.alpha - area.alpha).abs().max()) > 0.2


@native
@pytest.mark.parametrize("lowpass", ["area", "max"])
def test_forward_and_backward_cpu_match_reference(lowpass):
    scene = _small_scene()
    cams = orbit_cameras(2, 45, 37, seed=1)
    out, g = _run(scene, cams, "native", torch.float32, seed=5, lowpass=lowpass)
    ref, gr = _run(scene, cams, "reference", torch.float64, seed=5, lowpass=lowpass)
    assert ref.alpha.max() > 0.3
    for name in MAPS:
        if getattr(ref, name) is not None:
            assert_mostly_close(getattr(out, name), getattr(ref, name), name, atol=2e-5, max_abs=3e-2)
    for name in gr:
        scale = gr[name].abs().max().item()
        assert scale > 0, f"{name}: reference gradient is zero"
        assert_mostly_close(
            g[name], gr[name], f"grad {name}", atol=2e-4 * scale, rtol=2e-3, max_bad_frac=1e-2
        )


def test_gradcheck_reference_area_weight_fp64():
    # Four splats of ~0.3-0.6 px on a 11x9 image: the low-pass term (weighted) wins at most pixels.
    scene = random_scene(4, seed=11, sh_degree=1, num_features=2, extent=0.2, scale_range=(0.01, 0.02))
    cams = orbit_cameras(1, 11, 9, seed=2, fov_x=0.5)
    assert (_lowpass_weights(scene, cams[0]) < 1).all()
    assert gradcheck_reference(scene, cams, lowpass="area")


@native
def test_dense_small_splats_keep_the_silhouette():
    # A unit sphere of 60k splats of ~0.2-0.3 px seen from distance 4 at 64x64: the effective
    # radius of the alpha > 0.5 disc against the analytic one (f·R / sqrt(D² - R²)).
    scene = sphere_scene(60000, seed=0, sh_degree=0, bump=0.0)
    scene["opacities"] = torch.full_like(scene["opacities"], 0.95)
    cam = Camera.look_at((4.0, 0.0, 0.0), (0.0, 0.0, 0.0), fov_x=0.8, width=64, height=64)
    r_true = cam.fx * 1.0 / math.sqrt(4.0**2 - 1.0)
    off = {}
    for mode in ("max", "area"):
        a = rasterize(**scene, cameras=cam, lowpass=mode).alpha[0, ..., 0]
        off[mode] = math.sqrt(float((a > 0.5).sum()) / math.pi) - r_true
    assert off["max"] > 0.7, off  # 2DGS's term: every edge-on splat at the limb counts in full
    assert abs(off["area"]) < 0.4, off


def test_default_and_validation():
    assert get_lowpass() == "area" and set(LOWPASS_MODES) == {"area", "max"}
    prev = set_lowpass("max")
    try:
        assert prev == "area" and get_lowpass() == "max"
    finally:
        set_lowpass(prev)
    with pytest.raises(ValueError, match="lowpass"):
        set_lowpass("box")
    scene = random_scene(5, seed=0, sh_degree=0, num_features=0)
    with pytest.raises(ValueError, match="lowpass"):
        rasterize(**scene, cameras=orbit_cameras(1, 8, 8), backend="reference", lowpass="box")


@native
def test_native_op_rejects_unknown_mode():
    from irgspp._native import native_op

    H = torch.zeros(1, 1, 9)
    with pytest.raises(RuntimeError, match="lowpass"):
        native_op("raster_render", H.device)(
            torch.zeros(2, dtype=torch.int32),
            torch.zeros(0, dtype=torch.int32),
            H,
            torch.zeros(1, 1, 2),
            torch.ones(1),
            torch.zeros(1, 1, 4, dtype=torch.int32),
            torch.zeros(1, 1, 3),
            8,
            8,
            0.2,
            100.0,
            7,
        )


def test_config_and_checkpoint_modes(tmp_path):
    from irgspp.config import load_config
    from irgspp.train.config import TrainConfig
    from irgspp.train.run import checkpoint_lowpass

    assert load_config(TrainConfig, None, []).lowpass == "area"
    assert load_config(TrainConfig, None, ["lowpass=max"]).lowpass == "max"
    with pytest.raises(ValueError, match="lowpass"):
        load_config(TrainConfig, None, ["lowpass=box"])
    assert checkpoint_lowpass({"config": {"seed": 0}}) == "max"  # written before the key existed
    assert checkpoint_lowpass({"config": {"lowpass": "area"}}) == "area"
