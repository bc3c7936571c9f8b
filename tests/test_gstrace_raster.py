"""A pinhole camera's rays through the 2D Gaussian tracer reproduce the 2DGS rasterizer's image.

One ray per pixel centre from ``Camera.generate_rays`` (unit directions) is traced with
``GaussianTracer``; the same splats are rasterized with ``irgspp.raster.rasterize`` for the same
camera (CPU ops here, CUDA ops in the ``cuda`` tests). Both blend the same per-pixel hits (the
rasterizer's 2DGS intersection of the pixel's two planes is the exact ray-plane hit at the pixel
centre) with the same α = min(0.99, o·G), the same 1/255 skip, the same SH colour rule and the
same camera-facing normal. Compared per pixel, premultiplied (Σ w x): alpha, rgb, depth (camera
z: the tracer's depth is the distance along the unit ray, times the ray's cosine to the optical
axis; the rasterizer's ``depth_sum``), normal and features (the rasterizer's normal/features are
divided by alpha, the tracer's are not).

What differs by design (raster_math.h vs gstrace_ray.h):

1. Order. The rasterizer blends by the camera depth of splat centres, the tracer by the hit
   distance along the ray. They agree when hit-depth order equals centre-depth order; on a
   surface of overlapping tilted splats they often do not, and swapping neighbours i, j changes
   a premultiplied channel by T α_i α_j (x_i − x_j): small when overlapping neighbours have
   similar values (normals, colours, depths of a smooth surface). Alpha is unchanged.
2. Low-pass filter. The rasterizer uses G = max(exp(−ρ_3d/2), exp(−|p − c|²)) (2DGS's screen-space
   filter, LP = 2/px²) and the centre depth where the filter wins. It wins for footprints
   narrower than ~1/√2 px (splats seen edge-on: a surface's silhouette, small far splats) and in
   a tiny disc around c, the centre of the image of the 1σ circle, which perspective shifts off
   the projected mean (by <= 0.03 px in the layered scene). The tracer has no filter.
   ``lowpass_pixels`` finds the pixels where the filter changes the float64 reference
   rasterizer's output by more than a threshold (reference run with and without the filter).
3. Early stop. The rasterizer drops the splat that would take T below T_min = 1e-4 and stops
   (T_r in [1e-4, 1e-4/(1 − α_max)), alpha 1 − T_r); the tracer blends that splat too, then
   reports alpha 1 and channels divided by Σw: alpha differs by T_r, normalised channels by
   <= T_r·spread/(1 − T_r).
4. View direction of SH. The rasterizer evaluates SH at the direction camera → splat mean (3DGS:
   one colour per splat), the tracer at the ray direction. Identical for degree 0; otherwise
   they differ by ~|∇c|·(angle between the ray and the direction of the mean).

Not differences: the tracer's k-buffer re-fills from the last processed hit, so its blended
sequence is the exact t order for any k (the sphere test uses k = 4, ~10 hits per ray); the
rasterizer's pixel rectangle contains the u² + v² <= 2 ln(255 o) ellipse, which is exactly where
the tracer's α >= 1/255 holds. No convention mismatch was found (pixel centres at +0.5, normal
sign, SH direction sign, depth definition all agree to float32 rounding).

Tolerances (measured on CPU; summary in docs/pipeline.md):

- ``layered_scene``: depth-separated layers of tilted splats that never overlap within a layer,
  footprints >= 1 px, T > T_min, so 1, 2 and 3 vanish (order identical; pixels where the filter
  changes anything by > 1e-5 are excluded and must be < 0.5%: there are none for the seeds
  used). With SH degree 0 the two agree to float32 rounding: the rasterizer intersects in
  homogeneous pixel coordinates (entries in the hundreds, cancellation in l1 × l2), the tracer
  in world coordinates. Measured max abs error over 10
  seeds <= 5e-6 (alpha, rgb, normal, features) and 2.2e-5 (depth, z <= 6); we allow 5e-5 and
  2e-4 (``LAYERED_TOL``, 10x). Negative control: rays half a pixel off the centres miss by
  ~0.2 (1.2 in depth), >= 1000x the tolerance.
- SH degree 3 on the layered scene (coefficients ~0.15): difference 4 alone; the ray-to-mean
  angle is <= footprint radius / f ≈ 6.5 px / 80 px. Measured over 8 seeds: max 9.5e-3, mean
  (all pixels) 1.4e-3; we allow 2e-2 / 3e-3 (``SH3_TOL``), and the opposite convention (SH at
  −d) must be >= 10x worse in the mean (measured 40x).
- ``stop_scene``: difference 3 alone, checked against its exact bound above.
- ``smooth_sphere_scene`` (500 splats on the unit sphere, n σ² ≈ 2, smooth attributes: a fitted
  surface) has 1 and 2 (SH degree 0, and no ray reaches T_min). On pixels where both
  alphas exceed 0.5 and the filter changes < 1e-3 (~80% of the image) the normalised channels
  (x / alpha) differ by the order effect; measured max over seeds 0-9: alpha 1e-3 (the filter's
  residual), rgb 2.7e-2, depth 7.6e-3, normal 6.6e-2, features 4.7e-2. The mean abs error of the
  premultiplied channels over the whole image (silhouette and filter pixels included): alpha
  5.3e-3, rgb 3.8e-3, depth 1.1e-2, normal 8.3e-3, features 5.4e-3. We allow about twice
  (``SPHERE_TOL``, ``SPHERE_MEAN_TOL``). Including the filter pixels the max errors reach
  alpha 0.29, normal 0.67 (silhouette splats seen edge-on): that is the 2DGS filter, not an error.
"""

from __future__ import annotations

import math
from unittest import mock

import pytest
import torch
from gstrace_scenes import Scene, layered_scene, smooth_sphere_scene, stop_scene

from irgspp import has_native
from irgspp.camera import Camera
from irgspp.raster import rasterize
from irgspp.raster import reference as raster_ref
from irgspp.sh import SH_C0, SH_OFFSET
from irgspp.tracing.gaussian import GaussianTracer

pytestmark = pytest.mark.skipif(
    not (has_native("gstrace_forward") and has_native("raster_render")), reason="native extension not built"
)

CHANNELS = ("alpha", "rgb", "depth", "normal", "features")
# Tolerances: see the module docstring for where each comes from.
SH3_TOL = (2e-2, 3e-3)  # SH degree 3 on the layered scene: max, mean abs rgb error
# Sphere: normalised channels where both alphas > 0.5 and the low-pass filter changes < 1e-3 ...
SPHERE_TOL = {"alpha": 2.5e-3, "rgb": 5e-2, "depth": 1.5e-2, "normal": 1.2e-1, "features": 1e-1}
# ... and the mean abs error of the premultiplied channels over the whole image.
SPHERE_MEAN_TOL = {"alpha": 1.2e-2, "rgb": 8e-3, "depth": 2.5e-2, "normal": 1.7e-2, "features": 1.2e-2}


def layered_camera() -> Camera:
    # 80x60, fx = fy = 80 px, corners 32° off axis (what layered_scene's bounds assume).
    return Camera.look_at(
        (0.4, -3.0, 0.6), (0.0, 0.0, 0.2), fov_x=2 * math.atan(40 / 80), width=80, height=60
    )


def sphere_camera(width: int = 48, height: int = 40) -> Camera:
    # 1.4 .. 2.4 from the unit sphere: σ = 0.065 splats are ~2-3 px; the sphere fills ~87% of the image.
    return Camera.look_at(
        (0.4, -2.4, 0.6), (0.0, 0.0, 0.0), fov_x=math.radians(40), width=width, height=height
    )


def _premultiplied(out) -> dict[str, torch.Tensor]:
    a = out.alpha[0]
    return {
        "alpha": a,
        "rgb": out.rgb[0],
        "depth": out.depth_sum[0],
        "normal": out.normal[0] * a,
        "features": out.features[0] * a,
    }


def render_both(scene: Scene, cam: Camera, device, sh_degree: int, k: int = 16, shift: float = 0.0):
    """Rasterize and trace ``scene`` for ``cam`` on ``device``.

    Returns (raster, tracer, info): dicts of premultiplied maps [H,W,C] float64 on the CPU
    (alpha; rgb = Σ w c; depth = Σ w z with z the camera depth; normal = Σ w n; features = Σ w f)
    and the tracer's extras (num_hits [H,W]). ``shift`` moves the traced rays off the pixel
    centres by that many pixels in x and y (a negative control)."""
    sc = scene.to(device)
    cam = cam.to(device)
    out = rasterize(
        sc.means, sc.quats, sc.scales, sc.opacity, sc.sh, cam, features=sc.features, sh_degree=sh_degree
    )
    o, d, cos_axis = cam.generate_rays(cam.pixel_centers() + shift, return_depth_scale=True)
    tracer = GaussianTracer(
        sc.means, sc.quats, sc.scales, sc.opacity, sc.sh, sc.features, sh_degree=sh_degree
    )
    res = tracer.trace(o.reshape(-1, 3).contiguous(), d.reshape(-1, 3).contiguous(), k=k)
    h, w = cam.height, cam.width
    raster = _premultiplied(out)
    trace = {
        "alpha": res["alpha"].reshape(h, w, 1),
        "rgb": res["rgb"].reshape(h, w, 3),
        "depth": (res["depth"].reshape(h, w) * cos_axis)[..., None],
        "normal": res["normal"].reshape(h, w, 3),
        "features": res["features"].reshape(h, w, -1),
    }

    def cpu(dct):
        return {key: v.detach().cpu().double() for key, v in dct.items()}

    return cpu(raster), cpu(trace), {"num_hits": res["num_hits"].reshape(h, w).cpu()}


def lowpass_pixels(scene: Scene, cam: Camera, sh_degree: int, threshold: float) -> torch.Tensor:
    """[H,W] bool: pixels where the rasterizer's low-pass filter changes some premultiplied channel
    by more than ``threshold``: the float64 reference rasterizer with and without the filter
    (SPLAT_LOWPASS_INV_SQ made huge, so its term exp(-LP·|p - c|²/2) never wins)."""
    sc = scene.to("cpu", torch.float64)
    cam = cam.to("cpu")

    def ref():
        out = rasterize(
            sc.means, sc.quats, sc.scales, sc.opacity, sc.sh, cam,
            features=sc.features, sh_degree=sh_degree, backend="reference",
        )  # fmt: skip
        return _premultiplied(out)

    with torch.no_grad():
        with_filter = ref()
        with mock.patch.object(raster_ref, "SPLAT_LOWPASS_INV_SQ", 1e12):
            without = ref()
    diff = torch.stack([(with_filter[k] - without[k]).abs().amax(-1) for k in CHANNELS])
    return diff.amax(0) > threshold


def _errors(a: dict, b: dict, mask: torch.Tensor) -> dict[str, float]:
    """Max abs difference per channel over the pixels in ``mask`` [H,W] (0 for an empty mask)."""
    out = {}
    for key in CHANNELS:
        e = (a[key] - b[key]).abs().amax(-1)[mask]
        out[key] = e.max().item() if e.numel() else 0.0
    return out


def _fmt(errs: dict) -> str:
    return "  ".join(f"{k} {v:.2e}" for k, v in errs.items())


# ---- the layered scene: the two compute the same function up to float32 rounding -------------

LAYERED_TOL = {"alpha": 5e-5, "rgb": 5e-5, "depth": 2e-4, "normal": 5e-5, "features": 5e-5}


def check_layered(device, seed: int) -> None:
    cam = layered_camera()
    scene = layered_scene(cam, seed)
    rast, trac, info = render_both(scene, cam, device, sh_degree=0)
    ok = ~lowpass_pixels(scene, cam, 0, threshold=1e-5)
    e = _errors(rast, trac, ok)
    a = trac["alpha"][..., 0]
    print(f"\n[{device} seed {seed}] layered: {scene.means.shape[0]} splats, {cam.width}x{cam.height}, "
          f"{info['num_hits'].float().mean():.2f} hits/ray, alpha > 0.1 on {(a > 0.1).float().mean():.0%}, "
          f"low-pass pixels {int((~ok).sum())}")  # fmt: skip
    print(f"  max abs err (premultiplied): {_fmt(e)}")
    # The construction's preconditions: several layers hit per ray on average, a good part of the
    # image covered, no early stop, (almost) no pixel where the low-pass filter matters.
    assert info["num_hits"].float().mean() > 1.5 and (a > 0.1).float().mean() > 0.3
    assert (a < 1.0).all(), "a ray terminated: the scene no longer keeps T above T_min"
    assert (~ok).float().mean() < 5e-3, f"{int((~ok).sum())} pixels where the low-pass filter matters"
    for key in CHANNELS:
        assert e[key] <= LAYERED_TOL[key], f"{key}: max abs err {e[key]:.3g} > {LAYERED_TOL[key]}"
    # Negative control: rays half a pixel off the centres disagree far beyond the tolerance.
    _, shifted, _ = render_both(scene, cam, device, sh_degree=0, shift=0.5)
    e_sh = _errors(rast, shifted, ok)
    print(f"  half-pixel-shifted rays: {_fmt(e_sh)}")
    assert all(e_sh[key] > 100 * LAYERED_TOL[key] for key in CHANNELS)


def check_layered_view_dependent(device, seed: int) -> None:
    cam = layered_camera()
    scene = layered_scene(cam, seed, sh_degree=3)
    rast, trac, _ = render_both(scene, cam, device, sh_degree=3)
    ok = ~lowpass_pixels(scene, cam, 3, threshold=1e-5)
    err = (rast["rgb"] - trac["rgb"]).abs().amax(-1)[ok]
    # The opposite convention (SH at −d, i.e. odd bands negated) must be much worse.
    flipped = Scene(*scene.tensors())
    flipped.sh = scene.sh.clone()
    flipped.sh[:, 1:4] *= -1
    flipped.sh[:, 9:16] *= -1
    _, trac_f, _ = render_both(flipped, cam, device, sh_degree=3)
    err_f = (rast["rgb"] - trac_f["rgb"]).abs().amax(-1)[ok]
    print(f"\n[{device} seed {seed}] layered, SH degree 3: rgb max {err.max():.2e} mean {err.mean():.2e}; "
          f"SH at -d: max {err_f.max():.2e} mean {err_f.mean():.2e}")  # fmt: skip
    assert err.max() <= SH3_TOL[0] and err.mean() <= SH3_TOL[1]
    assert err_f.mean() > 10 * err.mean()


@pytest.mark.parametrize("seed", [0, 1])
def test_layered_scene_matches_rasterizer_cpu(seed):
    check_layered("cpu", seed)


def test_view_dependent_sh_matches_rasterizer_cpu():
    check_layered_view_dependent("cpu", 2)


# ---- the early stop: the one splat the rasterizer drops and the tracer blends -----------------


def check_early_stop(device) -> None:
    cam = layered_camera()
    scene = stop_scene(cam)
    rast, trac, info = render_both(scene, cam, device, sh_degree=0)
    term = trac["alpha"][..., 0] == 1.0
    t_r = 1.0 - rast["alpha"][..., 0]  # the rasterizer's final transmittance
    print(f"\n[{device}] early stop: {int(term.sum())} terminated rays, rasterizer T there in "
          f"[{t_r[term].min():.2e}, {t_r[term].max():.2e}]")  # fmt: skip
    assert term.sum() > 20
    # Where the tracer terminated, the rasterizer stopped one splat earlier, with T_r in
    # [T_min, T_min / (1 − α_max)): alpha differs by T_r, and a normalised channel (a convex
    # combination of the splats' values) by w_extra·|x_extra − x_r| / (1 − T_r) <= T_r·spread/(1 − T_r).
    # (T_r is read back from the float32 alpha = 1 − T_r: ~1e-7 absolute rounding.)
    assert (t_r[term] >= 1e-4 - 1e-7).all() and (t_r[term] < 1e-4 / (1 - 0.97)).all()
    colours = (SH_C0 * scene.sh[:, 0] + SH_OFFSET).clamp_min(0.0)
    depths = cam.world_to_camera(scene.means)[:, 2]
    spread = {
        "rgb": (colours.max() - colours.min()).item(),
        "depth": (depths.max() - depths.min()).item(),
        "normal": 0.0,  # all four face the camera
        "features": (scene.features.max() - scene.features.min()).item(),
    }
    for key in CHANNELS[1:]:
        diff = (rast[key][term] / rast["alpha"][term] - trac[key][term]).abs()
        bound = t_r[term][:, None] * spread[key] / (1.0 - t_r[term][:, None]) + LAYERED_TOL[key]
        assert (diff <= bound).all(), f"{key}: {diff.max():.3g} (bound {bound.max():.3g})"
    # Everywhere else both blended the same splats: float32 agreement.
    e = _errors(rast, trac, ~term)
    assert all(e[key] <= LAYERED_TOL[key] for key in CHANNELS), _fmt(e)


def test_early_stop_differs_by_one_splat_cpu():
    check_early_stop("cpu")


# ---- a surface: every difference present, bounded by the smoothness of the attributes --------


def check_sphere(device, seed: int, n: int = 500, sigma: float = 0.065, cam: Camera | None = None) -> None:
    cam = cam or sphere_camera()
    scene = smooth_sphere_scene(n, seed, sigma)
    rast, trac, info = render_both(scene, cam, device, sh_degree=0, k=4)
    lp = lowpass_pixels(scene, cam, 0, threshold=1e-3)
    both = (rast["alpha"][..., 0] > 0.5) & (trac["alpha"][..., 0] > 0.5)
    mask = both & ~lp

    def normalised(m):
        inv = 1.0 / m["alpha"].clamp_min(1e-12)
        return {key: (m[key] if key == "alpha" else m[key] * inv) for key in CHANNELS}

    e_max = _errors(normalised(rast), normalised(trac), mask)
    e_mean = {key: (rast[key] - trac[key]).abs().mean().item() for key in CHANNELS}
    hits = info["num_hits"].float().mean()
    cover, filt = both.float().mean(), lp.float().mean()
    print(f"\n[{device} seed {seed}] sphere: {n} splats, {cam.width}x{cam.height}, {hits:.1f} hits/ray, "
          f"alpha > 0.5 in both on {cover:.0%}, low-pass filter matters on {filt:.0%}")  # fmt: skip
    print(f"  max abs err (normalised; both alpha > 0.5, filter off): {_fmt(e_max)}")
    print(f"  mean abs err (premultiplied, all pixels): {_fmt(e_mean)}")
    assert mask.float().mean() > 0.4 and hits > 4  # k = 4 re-fills the buffer
    for key in CHANNELS:
        assert e_max[key] <= SPHERE_TOL[key], f"{key}: max abs err {e_max[key]:.3g} > {SPHERE_TOL[key]}"
        assert e_mean[key] <= SPHERE_MEAN_TOL[key], f"{key}: mean abs err {e_mean[key]:.3g}"


@pytest.mark.parametrize("seed", [0, 1])
def test_sphere_surface_matches_rasterizer_cpu(seed):
    check_sphere("cpu", seed)


# ---- CUDA: the same checks with the CUDA tracer and the CUDA rasterizer (run on the device) --


@pytest.mark.cuda
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_layered_scene_matches_rasterizer_cuda(seed):
    check_layered("cuda", seed)


@pytest.mark.cuda
def test_view_dependent_sh_matches_rasterizer_cuda():
    check_layered_view_dependent("cuda", 2)


@pytest.mark.cuda
def test_early_stop_differs_by_one_splat_cuda():
    check_early_stop("cuda")


@pytest.mark.cuda
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_sphere_surface_matches_rasterizer_cuda(seed):
    check_sphere("cuda", seed)
