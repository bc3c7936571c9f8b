"""2DGS rasterizer on CPU: native C++ vs the dense float64 torch reference, forward and every
gradient; fp64 gradcheck of the reference; stiff cases; helpers; Gaussians2D PLY I/O."""

from __future__ import annotations

import math

import pytest
import torch

from irgspp.camera import Camera
from irgspp.gaussians import Gaussians2D
from irgspp.raster import depth_to_normal, normal_consistency, rasterize
from irgspp.raster.scenes import orbit_cameras, random_scene
from irgspp.sh import sh_basis

MAPS = ("rgb", "alpha", "depth", "median_depth", "normal", "features", "distortion", "depth_sum")
PARAMS = ("means", "quats", "scales", "opacities", "sh_coeffs", "features")


def _as(scene, dtype):
    return {k: (v.to(dtype) if v is not None else None) for k, v in scene.items()}


def _loss(out, seed, pixel_weight=None):
    """A random linear functional of every output map (+ means2d through its grad); pixel_weight
    [C,H,W] (or None) multiplies each map's weights per pixel."""
    g = torch.Generator().manual_seed(seed)
    total = 0.0
    for name in MAPS:
        t = getattr(out, name)
        if t is None:
            continue
        w = torch.randn(t.shape, generator=g).to(t)
        if pixel_weight is not None:
            pw = pixel_weight.to(t)
            w = w * pw.reshape(*pw.shape, *([1] * (t.dim() - pw.dim())))
        total = total + (w * t).sum()
    return total


def _run(scene, cams, backend, dtype, seed=0, pixel_weight=None, **kw):
    s = {
        k: (v.detach().clone().to(dtype).requires_grad_(True) if v is not None else None)
        for k, v in scene.items()
    }
    out = rasterize(**s, cameras=cams, backend=backend, **kw)
    _loss(out, seed, pixel_weight).backward()
    grads = {k: s[k].grad for k in PARAMS if s[k] is not None}
    grads["means2d"] = out.means2d.grad
    return out, grads


def assert_mostly_close(a, b, name, atol, rtol=1e-3, max_bad_frac=2e-3, max_abs=None):
    """Elementwise close except a tiny fraction: fp32 vs fp64 may flip a discrete decision
    (alpha at the 1/255 threshold, the 3D vs low-pass branch, a rectangle edge) for a few
    pixel-splat pairs, which changes those pixels by up to ~1/255."""
    a = a.detach().double().cpu()
    b = b.detach().double().cpu()
    assert a.shape == b.shape, (name, a.shape, b.shape)
    assert torch.isfinite(a).all(), f"{name}: non-finite values"
    err = (a - b).abs()
    tol = atol + rtol * b.abs()
    bad = err > tol
    frac = bad.double().mean().item() if bad.numel() else 0.0
    msg = (
        f"{name}: {int(bad.sum())}/{bad.numel()} beyond tol (frac {frac:.2e}), "
        f"max err {err.max().item():.3e}, "
        f"max |ref| {b.abs().max().item():.3e}"
    )
    assert frac <= max_bad_frac, msg
    if max_abs is not None:
        assert err.max().item() <= max_abs, msg


@pytest.fixture(scope="module")
def cpu_case():
    scene = random_scene(160, seed=3, sh_degree=3, num_features=4)
    cams = orbit_cameras(3, 45, 37, seed=1)
    return scene, cams


def test_forward_cpu_matches_reference(cpu_case):
    scene, cams = cpu_case
    out = rasterize(**scene, cameras=cams)
    ref = rasterize(**_as(scene, torch.float64), cameras=cams, backend="reference")
    assert out.rgb.shape == (3, 37, 45, 3) and out.features.shape == (3, 37, 45, 4)
    assert out.alpha.max() > 0.5, "scene should cover the images"
    for name in MAPS:
        assert_mostly_close(getattr(out, name), getattr(ref, name), name, atol=2e-5, max_abs=3e-2)
    assert torch.equal(out.visible, ref.visible)
    assert_mostly_close(out.means2d, ref.means2d, "means2d", atol=1e-3)


@pytest.fixture(scope="module")
def cpu_grads(cpu_case):
    scene, cams = cpu_case
    _, g = _run(scene, cams, "native", torch.float32, seed=5)
    _, gr = _run(scene, cams, "reference", torch.float64, seed=5)
    return g, gr


def test_backward_cpu_matches_reference(cpu_grads):
    g, gr = cpu_grads
    for name in gr:
        scale = gr[name].abs().max().item()
        assert scale > 0, f"{name}: reference gradient is zero"
        # Per-entry tolerance relative to the largest gradient of that parameter.
        assert_mostly_close(
            g[name], gr[name], f"grad {name}", atol=2e-4 * scale, rtol=2e-3, max_bad_frac=1e-2
        )


def gradcheck_reference(scene, cams, **kw) -> bool:
    """fp64 gradcheck of every output map of the reference rasterizer w.r.t. every parameter."""
    s = _as(scene, torch.float64)
    names = list(PARAMS)

    def f(*xs):
        out = rasterize(**dict(zip(names, xs, strict=True)), cameras=cams, backend="reference", **kw)
        return tuple(getattr(out, m) for m in MAPS)

    inputs = tuple(s[k].clone().requires_grad_(True) for k in names)
    return torch.autograd.gradcheck(f, inputs, eps=1e-7, atol=1e-5, rtol=1e-4, fast_mode=True)


def test_gradcheck_reference_fp64():
    scene = random_scene(4, seed=11, sh_degree=1, num_features=2, extent=0.2, scale_range=(0.2, 0.4))
    assert gradcheck_reference(scene, orbit_cameras(1, 11, 9, seed=2, fov_x=0.5))


def test_needs_input_grad_honoured(cpu_case):
    scene, cams = cpu_case
    s = {k: (v.clone() if v is not None else None) for k, v in scene.items()}
    s["features"].requires_grad_(True)
    out = rasterize(**s, cameras=cams)
    assert not out.means2d.requires_grad  # no geometry gradient requested
    out.features.sum().backward()
    assert s["features"].grad is not None and s["features"].grad.abs().sum() > 0
    for k in ("means", "quats", "scales", "opacities", "sh_coeffs"):
        assert s[k].grad is None
    # Only opacities: the render op returns None for the geometry / channels.
    s2 = {k: (v.clone() if v is not None else None) for k, v in scene.items()}
    s2["opacities"].requires_grad_(True)
    out = rasterize(**s2, cameras=cams)
    out.alpha.sum().backward()
    assert s2["opacities"].grad.abs().sum() > 0
    with torch.no_grad():
        out = rasterize(**scene, cameras=cams)
    assert not out.rgb.requires_grad


def _stiff_scene():
    """Edge-on, behind-camera, zero-scale, opaque and 80-fold overlapping splats."""
    cam = Camera.look_at([0.0, -3.0, 0.0], [0.0, 0.0, 0.0], fov_x=0.8, width=33, height=21)
    n_stack = 80
    means = [
        [0.0, 0.0, 0.0],
        [0.2, 0.0, 0.1],
        [0.0, -4.0, 0.0],
        [0.0, -3.0, 0.0],
        [-0.3, 0.0, -0.1],
        [0.3, 0.5, 0.2],
    ]
    # quats: edge-on = normal perpendicular to the view direction (+y): rotate z onto x.
    s2 = math.sqrt(0.5)
    quats = [[1, 0, 0, 0], [s2, 0, s2, 0], [1, 0, 0, 0], [1, 0, 0, 0], [s2, s2, 0, 0], [0, 0, 0, 0]]
    scales = [[0.3, 0.3], [0.3, 0.2], [0.2, 0.2], [0.2, 0.2], [1e-9, 1e-9], [0.2, 1e-12]]
    opac = [0.9999, 0.7, 0.9, 0.9, 0.9, 0.999999]
    g = torch.Generator().manual_seed(0)
    for i in range(n_stack):
        means.append([0.01 * i / n_stack, 0.5 + 0.001 * i, 0.0])
        quats.append([1.0, 0.3, 0.0, 0.0])
        scales.append([0.25, 0.25])
        opac.append(0.1 + 0.05 * float(torch.rand(1, generator=g)))
    n = len(means)
    return {
        "means": torch.tensor(means),
        "quats": torch.tensor(quats, dtype=torch.float32),
        "scales": torch.tensor(scales),
        "opacities": torch.tensor(opac),
        "sh_coeffs": torch.randn(n, 4, 3, generator=g),
        "features": torch.rand(n, 2, generator=g),
    }, [cam]


def in_plane_pixels(scene, cam, tol=1e-4):
    """[H,W] bool: pixels whose centre ray lies in the plane of a splat whose plane contains the
    camera centre (an exactly edge-on splat, seen as a line). There the ray-splat hit is 0/0 and
    the result is decided by rounding: the CPU path's exactly cancelling products give no hit
    (the low-pass value), CUDA's fused multiply-adds leave noise that can read as a faint hit."""
    from irgspp.splat import quat_to_rotmat

    n = quat_to_rotmat(scene["quats"].double())[..., :, 2]  # splat normals [N,3]
    o = cam.center.double()
    through = (n * (o - scene["means"].double())).sum(-1).abs() < tol
    _, dirs = cam.generate_rays(cam.pixel_centers().double())
    hit = torch.zeros(cam.height, cam.width, dtype=torch.bool)
    for i in torch.nonzero(through).flatten().tolist():
        hit |= (dirs @ n[i]).abs() < tol
    return hit


def test_in_plane_pixels_of_stiff_scene():
    # The stiff scene's splat 0 (plane z = 0, camera at z = 0) is the one exactly edge-on splat:
    # its plane holds the centre rays of pixel row 10 (y = 10.5 = cy) and of no other row.
    scene, (cam,) = _stiff_scene()
    m = in_plane_pixels(scene, cam)
    assert m[10].all() and int(m.sum()) == cam.width


@pytest.mark.parametrize("backend", ["native", "reference"])
def test_stiff_cases_finite(backend):
    scene, cams = _stiff_scene()
    out, g = _run(scene, cams, backend, torch.float32, seed=2)
    for name in MAPS:
        assert torch.isfinite(getattr(out, name)).all(), name
    for name, t in g.items():
        assert torch.isfinite(t).all(), f"grad {name}"
    assert not out.visible[0, 2] and not out.visible[0, 3], "behind / at the camera: culled"
    assert out.visible[0, 4], "zero-scale splat still shows through the low-pass filter"
    assert out.alpha.max() > 0.99 and out.alpha.max() <= 1.0


def test_stiff_cases_native_matches_reference():
    scene, cams = _stiff_scene()
    out, g = _run(scene, cams, "native", torch.float32, seed=4)
    ref, gr = _run(scene, cams, "reference", torch.float64, seed=4)
    for name in MAPS:
        assert_mostly_close(getattr(out, name), getattr(ref, name), name, atol=1e-4, max_bad_frac=5e-3)
    for name in ("means", "opacities", "sh_coeffs", "features"):
        scale = gr[name].abs().max().item()
        assert_mostly_close(
            g[name], gr[name], f"grad {name}", atol=1e-3 * scale + 1e-6, rtol=1e-2, max_bad_frac=2e-2
        )


@pytest.mark.parametrize("n", [0, 5])
def test_empty_scene(n):
    cams = orbit_cameras(2, 20, 17)
    scene = random_scene(n, seed=1, num_features=3)
    if n:
        scene["means"] = scene["means"] + 100.0  # all behind or beyond the far plane of some camera
        scene["means"][:, 2] += 1000.0
    out, g = _run(scene, cams, "native", torch.float32)
    assert float(out.alpha.detach().abs().sum()) == 0.0
    for name in MAPS:
        assert torch.isfinite(getattr(out, name)).all()
    for t in g.values():
        assert t is None or (torch.isfinite(t).all() and float(t.abs().sum()) == 0.0)


def test_opaque_plane_depth_normal_and_consistency():
    # A large opaque splat facing the camera: depth = plane depth, normal = -forward, consistent.
    cam = Camera.look_at([0.0, -2.0, 0.0], [0.0, 0.0, 0.0], fov_x=0.6, width=40, height=30)
    s2 = math.sqrt(0.5)
    scene = {
        "means": torch.tensor([[0.0, 0.0, 0.0]]),
        "quats": torch.tensor([[s2, s2, 0.0, 0.0]]),  # z -> -y: faces the camera (flip makes it so anyway)
        "scales": torch.tensor([[5.0, 5.0]]),
        "opacities": torch.tensor([0.98]),
        "sh_coeffs": torch.zeros(1, 1, 3),
    }
    out = rasterize(**scene, cameras=cam)
    torch.testing.assert_close(out.depth[0, 5:-5, 5:-5], torch.full_like(out.depth[0, 5:-5, 5:-5], 2.0))
    torch.testing.assert_close(out.median_depth, out.depth)
    nrm = out.normal[0, 15, 20]
    torch.testing.assert_close(nrm, torch.tensor([0.0, -1.0, 0.0]), atol=1e-5, rtol=0)
    torch.testing.assert_close(out.rgb[0, 15, 20], 0.5 * out.alpha[0, 15, 20].expand(3))
    assert float(out.alpha[0, 15, 20]) > 0.979
    dn = depth_to_normal(out.depth, [cam])
    torch.testing.assert_close(dn[0, 10, 10], torch.tensor([0.0, -1.0, 0.0]), atol=1e-4, rtol=0)
    nc = normal_consistency(out.normal, dn, out.alpha)
    assert abs(float(nc[0, 10, 10]) - (1 - float(out.alpha[0, 10, 10]))) < 1e-4
    assert float(out.distortion.abs().max()) < 1e-6  # one splat: no distortion


def test_means2d_grad_matches_reference(cpu_grads):
    # dL/dδ of the screen-space footprint shift (densification statistic), native vs reference.
    g, gr = cpu_grads
    scale = gr["means2d"].abs().max().item()
    assert scale > 0
    assert_mostly_close(
        g["means2d"], gr["means2d"], "means2d.grad", atol=2e-4 * scale, rtol=2e-3, max_bad_frac=1e-2
    )


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
def test_sh_basis_grad_header_matches_autograd(degree):
    from irgspp._native import native_op

    g = torch.Generator().manual_seed(degree)
    d = torch.randn(64, 3, generator=g, dtype=torch.float64)
    d = d / d.norm(dim=-1, keepdim=True)
    out = native_op("raster_sh_basis_grad", "cpu")(d.float(), degree).double()
    k = (degree + 1) ** 2
    torch.testing.assert_close(out[:, 0, :k], sh_basis(d, degree), atol=1e-6, rtol=1e-5)
    # Jacobian of the torch basis w.r.t. the (unconstrained) direction components.
    jac = torch.autograd.functional.jacobian(lambda x: sh_basis(x, degree).sum(0), d)  # [k, 64, 3]
    torch.testing.assert_close(out[:, 1:4, :k], jac.permute(1, 2, 0), atol=1e-5, rtol=1e-5)


def test_validation_errors(cpu_case):
    scene, cams = cpu_case
    bad = dict(scene)
    bad["means"] = scene["means"][:, :2]
    with pytest.raises(ValueError, match="means"):
        rasterize(**bad, cameras=cams)
    bad = dict(scene)
    bad["opacities"] = scene["opacities"][:-1]
    with pytest.raises(ValueError, match="opacities"):
        rasterize(**bad, cameras=cams)
    with pytest.raises(TypeError, match="means"):
        rasterize(**_as(scene, torch.float64), cameras=cams)  # native is float32 only
    with pytest.raises(ValueError, match="backend"):
        rasterize(**scene, cameras=cams, backend="gsplat")
    mixed = orbit_cameras(1, 20, 20) + orbit_cameras(1, 21, 20)
    with pytest.raises(ValueError, match="one size"):
        rasterize(**scene, cameras=mixed)


def test_gaussians_ply_roundtrip(tmp_path):
    pts = torch.randn(50, 3)
    gs = Gaussians2D.from_points(pts, normals=torch.randn(50, 3), colors=torch.rand(50, 3), sh_degree=2)
    gs.sh.normal_()
    gs.albedo_logits.normal_()
    path = tmp_path / "g.ply"
    gs.save_ply(path)
    back = Gaussians2D.load_ply(path)
    for k, v in gs.parameters().items():
        torch.testing.assert_close(getattr(back, k), v, msg=k)
    # Activations and the raster arguments.
    assert torch.all((gs.opacities > 0) & (gs.opacities < 1)) and torch.all(gs.scales > 0)
    out = rasterize(**gs.raster_args(), cameras=orbit_cameras(1, 24, 16), features=gs.materials())
    assert out.features.shape[-1] == 5
    # Plain 2DGS files (no material fields) load with defaults; NaN is rejected with the field name.
    text = path.read_bytes()
    assert b"metallic" in text
    gs.means[3, 1] = float("nan")
    gs.save_ply(path)
    with pytest.raises(ValueError, match="'y'"):
        Gaussians2D.load_ply(path)
    with pytest.raises(FileNotFoundError):
        Gaussians2D.load_ply(tmp_path / "missing.ply")


def test_normal_faces_camera_and_sh_direction():
    # One splat seen from two opposite cameras: the normal flips to face each camera, and the
    # colour follows SH degree 1 evaluated in the camera -> mean direction.
    cams = [
        Camera.look_at([0.0, -3.0, 0.0], [0.0, 0.0, 0.0], fov_x=0.6, width=16, height=16),
        Camera.look_at([0.0, 3.0, 0.0], [0.0, 0.0, 0.0], fov_x=0.6, width=16, height=16),
    ]
    s2 = math.sqrt(0.5)
    sh = torch.zeros(1, 4, 3)
    sh[0, 1] = torch.tensor([0.4, 0.0, 0.0])  # basis -C1·y: red = 0.5 - 0.4·C1·y
    out = rasterize(
        torch.zeros(1, 3),
        torch.tensor([[s2, s2, 0.0, 0.0]]),
        torch.tensor([[2.0, 2.0]]),
        torch.tensor([0.98]),
        sh,
        cams,
    )
    torch.testing.assert_close(out.normal[0, 8, 8], torch.tensor([0.0, -1.0, 0.0]), atol=1e-5, rtol=0)
    torch.testing.assert_close(out.normal[1, 8, 8], torch.tensor([0.0, 1.0, 0.0]), atol=1e-5, rtol=0)
    c1 = 0.4886025119029199
    colour = out.rgb / out.alpha
    assert abs(float(colour[0, 8, 8, 0]) - (0.5 - 0.4 * c1)) < 1e-5
    assert abs(float(colour[1, 8, 8, 0]) - (0.5 + 0.4 * c1)) < 1e-5


def test_outputs_allow_in_place_ops_under_autograd():
    # The maps come from one fused autograd node; they are tensors of their own, so a user may
    # modify them in place (e.g. clamp) and still backpropagate.
    base = random_scene(300, seed=5)
    scene = {k: (v.requires_grad_(True) if v is not None else None) for k, v in base.items()}
    out = rasterize(**scene, cameras=orbit_cameras(1, 40, 30))
    for t in (out.rgb, out.alpha, out.depth, out.median_depth, out.normal, out.depth_sum):
        t.mul_(1.0)
    (out.rgb.sum() + out.alpha.sum() + out.median_depth.sum()).backward()
    assert scene["means"].grad is not None and torch.isfinite(scene["means"].grad).all()


def test_camera_tensor_cache_follows_in_place_changes_and_modes():
    from irgspp.raster import _camera_tensors

    cam = orbit_cameras(1, 16, 12, radius=3.0, fov_x=0.8, device="cpu", seed=0)[0]
    vm, K, c = _camera_tensors([cam], torch.float32)
    assert _camera_tensors([cam], torch.float32)[0] is vm  # cached
    torch.testing.assert_close(c[0], cam.center)
    with torch.no_grad():
        cam.world_to_cam[0, 3] += 0.5  # in place: the cache must notice
    vm2, _, c2 = _camera_tensors([cam], torch.float32)
    assert vm2 is not vm
    torch.testing.assert_close(c2[0], cam.center)
    assert _camera_tensors([cam], torch.float64)[0].dtype == torch.float64
    # Made under inference mode, still usable where autograd saves it.
    cam2 = orbit_cameras(1, 16, 12, radius=3.0, fov_x=0.8, device="cpu", seed=1)[0]
    with torch.inference_mode():
        vm3 = _camera_tensors([cam2], torch.float32)[0]
    assert not vm3.is_inference()
    w = torch.ones(4, 4, requires_grad=True)
    (w * vm3[0]).sum().backward()
    # Camera gradients are never cached away.
    K = cam2.K.clone().requires_grad_()
    cam3 = Camera._unchecked(K, cam2.world_to_cam, cam2.width, cam2.height, None)
    assert _camera_tensors([cam3], torch.float32)[1].requires_grad
