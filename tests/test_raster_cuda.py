"""2DGS rasterizer on CUDA: CUDA vs CPU (same fp32 math, different summation order / FMA) and CUDA
vs the float64 reference, forward and every gradient, on random scenes with N >= 1000, several
cameras and non-square images whose sizes are not multiples of the tile edge (8 or 16); stiff cases."""

from __future__ import annotations

import pytest
import torch
from test_raster import MAPS, _run, _stiff_scene, assert_mostly_close, in_plane_pixels

from irgspp.raster import rasterize
from irgspp.raster.scenes import orbit_cameras, random_scene, sphere_scene

pytestmark = pytest.mark.cuda
DEV = "cuda"


def _to(scene, device):
    return {k: (v.to(device) if v is not None else None) for k, v in scene.items()}


_NORMALISED = ("depth", "normal", "features")  # Σ w v / alpha


def _compare(a_out, a_g, b_out, b_g, label, atol_map, grad_tol, bad_frac):
    alpha = b_out.alpha.detach().double().cpu()
    for name in MAPS:
        a, b = getattr(a_out, name), getattr(b_out, name)
        if a is None:
            assert b is None
            continue
        if name in _NORMALISED:
            # A flipped threshold decision (one splat at alpha ~1/255) moves Σ w v by ~1/255 but the
            # normalised map by ~1/(255·alpha): bound the outliers of alpha·map, not of the map.
            assert_mostly_close(a, b, f"{label} {name}", atol=atol_map, max_bad_frac=bad_frac)
            err = ((a.detach().double().cpu() - b.detach().double().cpu()).abs() * alpha).max().item()
            assert err <= 5e-2, f"{label} {name}: max alpha-weighted error {err:.3e}"
        else:
            assert_mostly_close(a, b, f"{label} {name}", atol=atol_map, max_bad_frac=bad_frac, max_abs=5e-2)
    assert torch.equal(a_out.visible.cpu(), b_out.visible.cpu()), f"{label}: visibility differs"
    _compare_grads(a_g, b_g, label, grad_tol)


def _compare_grads(a_g, b_g, label, grad_tol):
    for name, gb in b_g.items():
        ga = a_g[name]
        scale = gb.abs().max().item()
        err = (ga.double().cpu() - gb.double().cpu()).abs().max()
        print(f"{label} grad {name}: max|ref| {scale:.3e} max err {err:.3e}")
        assert scale > 0, f"{label}: reference gradient of {name} is zero"
        assert_mostly_close(
            ga, gb, f"{label} grad {name}", atol=grad_tol * scale, rtol=2e-3, max_bad_frac=1e-2
        )


@pytest.mark.parametrize(
    "seed,lowpass,scales",
    [(0, "area", (0.02, 0.2)), (1, "area", (0.02, 0.2)), (0, "max", (0.02, 0.2)), (2, "area", (0.003, 0.03))],
)
def test_cuda_matches_cpu(seed, lowpass, scales):
    # The last case: 0.05-0.5 px splats, where the area weight k < 1 decides most low-pass hits.
    scene = random_scene(3000, seed=seed, sh_degree=3, num_features=5, scale_range=scales)
    cams = orbit_cameras(3, 150, 101, seed=seed)
    out_c, g_c = _run(scene, cams, "native", torch.float32, seed=seed, lowpass=lowpass)
    out_g, g_g = _run(
        _to(scene, DEV), [c.to(DEV) for c in cams], "native", torch.float32, seed=seed, lowpass=lowpass
    )
    assert out_g.rgb.is_cuda and out_g.means2d.grad.is_cuda
    # Same float32 code; differences come from FMA contraction and atomic summation order, and
    # rarely flip a threshold decision (handled by the small outlier fraction).
    _compare(out_g, g_g, out_c, g_c, "cuda-vs-cpu", atol_map=1e-5, grad_tol=1e-4, bad_frac=1e-3)


def test_cuda_matches_reference_fp64():
    scene = random_scene(1000, seed=7, sh_degree=3, num_features=4)
    cams = [c.to(DEV) for c in orbit_cameras(3, 61, 45, seed=3)]
    out_g, g_g = _run(_to(scene, DEV), cams, "native", torch.float32, seed=3)
    out_r, g_r = _run(_to(scene, DEV), cams, "reference", torch.float64, seed=3)
    _compare(out_g, g_g, out_r, g_r, "cuda-vs-ref", atol_map=3e-5, grad_tol=3e-4, bad_frac=3e-3)


@pytest.mark.parametrize("num_features", [0, 9, 20, 58])
def test_cuda_channel_counts(num_features):
    # 6 + F blended channels exercise every kernel instantiation (<= 8, 16, 32, 64).
    scene = random_scene(1200, seed=num_features, sh_degree=1, num_features=num_features)
    cams = orbit_cameras(2, 70, 33, seed=5)
    out_c, g_c = _run(scene, cams, "native", torch.float32, seed=1)
    out_g, g_g = _run(_to(scene, DEV), [c.to(DEV) for c in cams], "native", torch.float32, seed=1)
    _compare(out_g, g_g, out_c, g_c, f"F={num_features}", atol_map=1e-5, grad_tol=1e-4, bad_frac=1e-3)


def test_cuda_stiff_cases():
    scene, cams = _stiff_scene()
    out_g, g_g = _run(_to(scene, DEV), [c.to(DEV) for c in cams], "native", torch.float32, seed=2)
    for name in MAPS:
        assert torch.isfinite(getattr(out_g, name)).all(), name
    for name, t in g_g.items():
        assert torch.isfinite(t).all(), f"grad {name}"
    # CUDA vs CPU everywhere except the one pixel row whose rays lie in an exactly edge-on splat's
    # plane (0/0 hit, decided by rounding: measured on an H200, CUDA read it as a faint hit in 24
    # of its 33 pixels, max rgb difference 0.2). Those pixels are left out of the loss and of the
    # map comparison.
    keep = ~in_plane_pixels(scene, cams[0])
    w = keep[None].float()
    out_c, g_c = _run(scene, cams, "native", torch.float32, seed=2, pixel_weight=w)
    out_g, g_g = _run(
        _to(scene, DEV), [c.to(DEV) for c in cams], "native", torch.float32, seed=2, pixel_weight=w.to(DEV)
    )
    for name in MAPS:
        a, b = getattr(out_g, name), getattr(out_c, name)
        if a is None:
            continue
        assert_mostly_close(
            a[:, keep], b[:, keep], f"stiff {name}", atol=1e-5, max_bad_frac=5e-3, max_abs=5e-2
        )
    _compare_grads(g_g, g_c, "stiff", grad_tol=1e-3)


def test_cuda_empty_and_culled():
    cams = [c.to(DEV) for c in orbit_cameras(2, 33, 17)]
    for n in (0, 4):
        scene = _to(random_scene(n, seed=1, num_features=2), DEV)
        if n:
            scene["means"] = scene["means"] + 1000.0
        out, g = _run(scene, cams, "native", torch.float32)
        assert float(out.alpha.detach().abs().sum()) == 0.0
        for t in g.values():
            assert t is None or (torch.isfinite(t).all() and float(t.abs().sum()) == 0.0)


def test_cuda_needs_input_grad():
    scene = _to(random_scene(1000, seed=2, num_features=3), DEV)
    cams = [c.to(DEV) for c in orbit_cameras(2, 64, 48)]
    scene["features"].requires_grad_(True)
    out = rasterize(**scene, cameras=cams)
    out.features.sum().backward()
    assert scene["features"].grad.abs().sum() > 0
    assert scene["means"].grad is None and scene["sh_coeffs"].grad is None


def test_cuda_channels_only_backward_matches_cpu():
    """Frozen geometry (stage 2): only the feature channels need gradients, which takes the
    weight-only CUDA backward; it must equal the CPU gradient and the full backward's."""
    base = random_scene(3000, seed=4, sh_degree=2, num_features=5)
    cams = orbit_cameras(2, 97, 70, seed=4)
    g = torch.Generator().manual_seed(9)
    wts = torch.randn(len(cams), 70, 97, 5, generator=g)

    def feat_grad(scene, cams, wts, all_grads):
        s = {k: v.detach().clone().requires_grad_(all_grads or k == "features") for k, v in scene.items()}
        out = rasterize(**s, cameras=cams)
        (out.features * wts).sum().backward()
        return s["features"].grad

    g_cpu = feat_grad(base, cams, wts, False)
    dev_args = (_to(base, DEV), [c.to(DEV) for c in cams], wts.to(DEV))
    g_only = feat_grad(*dev_args, False).cpu()
    g_full = feat_grad(*dev_args, True).cpu()
    scale = g_cpu.abs().max().item()
    assert scale > 0
    tol = dict(atol=1e-5 * scale, rtol=1e-4, max_bad_frac=1e-3)
    assert_mostly_close(g_only, g_cpu, "features grad (channels only) vs cpu", **tol)
    # Same walk and weights, other atomic order: agreement to float32 summation noise.
    tol = dict(atol=2e-6 * scale, rtol=1e-5, max_bad_frac=1e-4)
    assert_mostly_close(g_only, g_full, "features grad channels only vs full backward", **tol)


@pytest.mark.slow
def test_cuda_sphere_800_matches_cpu_crop():
    # The benchmark's scene at full size: CUDA vs CPU forward on a 100k-splat sphere.
    scene = sphere_scene(100_000, seed=0)
    cams = orbit_cameras(1, 800, 800, radius=3.0, fov_x=0.8)
    with torch.no_grad():
        out_c = rasterize(**scene, cameras=cams)
        out_g = rasterize(**_to(scene, DEV), cameras=[c.to(DEV) for c in cams])
    for name in ("rgb", "alpha", "depth", "normal"):
        assert_mostly_close(getattr(out_g, name), getattr(out_c, name), name, atol=1e-5, max_bad_frac=1e-3)
