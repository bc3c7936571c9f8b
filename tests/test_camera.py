"""Tests for irgspp.camera: conventions (OpenCV pose, half-pixel centres, Blender/NeRO), round trips,
rays, scaling and input validation."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from irgspp.camera import Camera, intrinsics_from_fov, scaled_size, stack_cameras

# A NeRF-synthetic transform_matrix (lego-style: camera on a sphere of radius ~4.03 looking at
# the origin, +Z up), with its camera_angle_x.
NERF_C2W = [
    [-0.9999021887779236, 0.004192245192825794, -0.013345719315111637, -0.05379832163453102],
    [-0.013988681137561798, -0.2996590733528137, 0.95394366979599, 3.845470428466797],
    [-4.656612873077393e-10, 0.9540371894836426, 0.29968830943107605, 1.2080823183059692],
    [0.0, 0.0, 0.0, 1.0],
]
NERF_FOV_X = 0.6911112070083618


def random_rotation(gen: torch.Generator) -> torch.Tensor:
    """[3,3] float64 uniform random proper rotation (QR of a Gaussian matrix)."""
    q, r = torch.linalg.qr(torch.randn(3, 3, generator=gen, dtype=torch.float64))
    q = q * torch.sign(torch.diagonal(r))
    if torch.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def random_camera(seed: int, width: int = 640, height: int = 360, skew: float = 0.0) -> Camera:
    """Random pose, non-square image, off-centre principal point, fx != fy."""
    gen = torch.Generator().manual_seed(seed)
    w2c = torch.eye(4, dtype=torch.float64)
    w2c[:3, :3] = random_rotation(gen)
    w2c[:3, 3] = torch.randn(3, generator=gen, dtype=torch.float64) * 2.0
    K = torch.tensor(
        [[500.0, skew, 0.43 * width], [0.0, 470.0, 0.58 * height], [0.0, 0.0, 1.0]], dtype=torch.float64
    )
    return Camera(K, w2c, width, height, name=f"rand{seed}")


def random_points_in_view(cam: Camera, n: int, seed: int) -> torch.Tensor:
    """[n,3] float32 world points that project inside the image at depth in [0.5, 10]."""
    gen = torch.Generator().manual_seed(seed)
    px = torch.rand(n, 2, generator=gen) * torch.tensor([cam.width, cam.height], dtype=torch.float32)
    depth = 0.5 + 9.5 * torch.rand(n, generator=gen)
    return cam.unproject(px, depth)


# ---------------------------------------------------------------------------------------------
# round trips


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("skew", [0.0, 3.0])
def test_project_unproject_round_trip(seed, skew):
    cam = random_camera(seed, skew=skew)
    gen = torch.Generator().manual_seed(100 + seed)
    px = torch.rand(1000, 2, generator=gen) * torch.tensor([cam.width, cam.height], dtype=torch.float32)
    depth = 0.5 + 9.5 * torch.rand(1000, generator=gen)
    pts = cam.unproject(px, depth)
    px2, depth2 = cam.project(pts)
    # fp32: world coordinates ~10 carry ~1e-6 absolute error; times f/z <= 500/0.5 = 1000 pixels
    # per unit that is ~1e-3 px at worst, and depth keeps ~1e-6 relative.
    torch.testing.assert_close(px2, px, rtol=0, atol=2e-3)
    torch.testing.assert_close(depth2, depth, rtol=1e-5, atol=1e-5)

    # and the other way: random points in front of the camera
    pts = random_points_in_view(cam, 500, seed + 7)
    px, depth = cam.project(pts)
    assert bool((depth > 0).all())
    torch.testing.assert_close(cam.unproject(px, depth), pts, rtol=1e-5, atol=1e-5)


def test_project_float64_and_gradcheck():
    cam = random_camera(3)
    pts = random_points_in_view(cam, 8, 3).double().requires_grad_(True)
    px, depth = cam.project(pts)
    assert px.dtype == torch.float64 and depth.dtype == torch.float64
    assert torch.autograd.gradcheck(lambda p: cam.project(p)[0], (pts,))


def test_to_blender_c2w_round_trip():
    gen = torch.Generator().manual_seed(5)
    for _ in range(5):
        c2w = torch.eye(4, dtype=torch.float64)
        c2w[:3, :3] = random_rotation(gen)
        c2w[:3, 3] = torch.randn(3, generator=gen, dtype=torch.float64) * 4
        cam = Camera.from_blender(c2w, 100, 80, fov_x=0.7)
        # float32 storage: ~1e-7 relative, translations ~4 -> ~1e-6 absolute
        torch.testing.assert_close(cam.to_blender_c2w().double(), c2w, rtol=0, atol=5e-6)
        again = Camera.from_blender(cam.to_blender_c2w(), 100, 80, fov_x=0.7)
        torch.testing.assert_close(again.world_to_cam, cam.world_to_cam, rtol=0, atol=5e-6)


def test_cam_to_world_center_axes():
    cam = random_camera(11)
    eye4 = cam.cam_to_world @ cam.world_to_cam
    torch.testing.assert_close(eye4, torch.eye(4), rtol=0, atol=1e-5)
    torch.testing.assert_close(cam.center, cam.cam_to_world[:3, 3])
    # the centre is the camera-space origin, forward is camera +z
    torch.testing.assert_close(cam.world_to_camera(cam.center), torch.zeros(3), rtol=0, atol=1e-5)
    p = cam.world_to_camera(cam.center + 2.0 * cam.forward)
    torch.testing.assert_close(p, torch.tensor([0.0, 0.0, 2.0]), rtol=0, atol=1e-5)
    torch.testing.assert_close(torch.linalg.cross(cam.right, cam.down), cam.forward, rtol=0, atol=1e-6)


# ---------------------------------------------------------------------------------------------
# known cases


def test_optical_axis_lands_on_centre():
    cam = Camera.look_at(eye=(1.0, -2.0, 0.5), target=(0.2, 0.3, 0.1), fov_x=0.8, width=101, height=64)
    for t in (0.5, 1.0, 7.0):
        px, depth = cam.project(cam.center + t * cam.forward)
        torch.testing.assert_close(px, torch.tensor([50.5, 32.0]), rtol=0, atol=1e-4)
        assert abs(float(depth) - t) < 1e-5


def test_hand_computed_projection():
    # R = rotation by +90 degrees about world z (camera x = world y, camera y = -world x,
    # camera z = world z), t = (1, 2, 3); p_cam = R p + t.
    R = [[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    pose = [R[0] + [1.0], R[1] + [2.0], R[2] + [3.0]]
    K = [[100.0, 0.0, 30.0], [0.0, 200.0, 40.0], [0.0, 0.0, 1.0]]
    cam = Camera.from_nero(np.array(pose), np.array(K), 64, 80)
    # world (0.5, -1, 1) -> cam (-1 + 1, -0.5 + 2, 1 + 3) = (0, 1.5, 4)
    # -> u = 100 * 0 / 4 + 30 = 30, v = 200 * 1.5 / 4 + 40 = 115
    px, depth = cam.project(torch.tensor([0.5, -1.0, 1.0]))
    torch.testing.assert_close(px, torch.tensor([30.0, 115.0]))
    assert float(depth) == 4.0
    # world (2, 3, -1): cam (3 + 1, -2 + 2, -1 + 3) = (4, 0, 2) -> (100 * 2 + 30, 40)
    px, depth = cam.project(torch.tensor([2.0, 3.0, -1.0]))
    torch.testing.assert_close(px, torch.tensor([230.0, 40.0]))
    assert float(depth) == 2.0
    torch.testing.assert_close(cam.center, -torch.tensor(R).T @ torch.tensor([1.0, 2.0, 3.0]))


def test_nero_pose_is_stored_as_given():
    cam = random_camera(4)
    pose34 = cam.world_to_cam[:3].numpy().astype(np.float64)
    again = Camera.from_nero(pose34, cam.K.numpy(), cam.width, cam.height)
    assert torch.equal(again.world_to_cam, cam.world_to_cam) and torch.equal(again.K, cam.K)


def test_blender_identity_pose():
    # c2w = I: camera at the origin looking down world -Z, world +Y up in the image.
    # fov_x = 90 degrees, W = 100 -> f = 50, centre (50, 50).
    cam = Camera.from_blender(torch.eye(4), 100, 100, fov_x=math.pi / 2)
    assert abs(cam.fx - 50.0) < 1e-5 and abs(cam.fy - 50.0) < 1e-5
    px, depth = cam.project(torch.tensor([[0.0, 0.0, -1.0], [0.0, 1.0, -1.0], [1.0, 0.0, -1.0]]))
    torch.testing.assert_close(depth, torch.ones(3))
    torch.testing.assert_close(px[0], torch.tensor([50.0, 50.0]))
    torch.testing.assert_close(px[1], torch.tensor([50.0, 0.0]), rtol=0, atol=1e-4)  # up -> smaller y
    torch.testing.assert_close(px[2], torch.tensor([100.0, 50.0]), rtol=0, atol=1e-4)  # right -> larger x
    torch.testing.assert_close(cam.forward, torch.tensor([0.0, 0.0, -1.0]))
    assert abs(cam.fov_x - math.pi / 2) < 1e-6


def test_blender_nerf_synthetic_pose():
    cam = Camera.from_blender(NERF_C2W, 800, 800, fov_x=NERF_FOV_X)
    px, depth = cam.project(torch.zeros(3))
    # this pose looks at the origin to ~1e-7 rad; 1111 px focal -> well under 0.01 px
    torch.testing.assert_close(px, torch.tensor([400.0, 400.0]), rtol=0, atol=1e-2)
    torch.testing.assert_close(cam.center, torch.tensor(NERF_C2W)[:3, 3])
    assert abs(float(depth) - float(torch.tensor(NERF_C2W)[:3, 3].norm())) < 1e-4
    # world +Z (up) appears above the centre
    px_up, _ = cam.project(torch.tensor([0.0, 0.0, 0.5]))
    assert float(px_up[1]) < 400.0 - 100.0 and abs(float(px_up[0]) - 400.0) < 5.0
    # synthetic look-at poses on the sphere agree with from_blender of the same pose
    for theta, phi in [(0.3, 1.0), (2.0, 0.4), (-1.2, 1.4)]:
        pos = 4.0 * torch.tensor(
            [math.cos(theta) * math.sin(phi), math.sin(theta) * math.sin(phi), math.cos(phi)]
        )
        back = pos / pos.norm()
        right = torch.linalg.cross(torch.tensor([0.0, 0.0, 1.0]), back)
        right = right / right.norm()
        upv = torch.linalg.cross(back, right)
        c2w = torch.eye(4)
        c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, upv, back, pos
        cb = Camera.from_blender(c2w, 800, 600, fov_x=NERF_FOV_X)
        cl = Camera.look_at(pos, (0.0, 0.0, 0.0), fov_x=NERF_FOV_X, width=800, height=600)
        torch.testing.assert_close(cb.world_to_cam, cl.world_to_cam, rtol=0, atol=1e-5)
        px, _ = cb.project(torch.zeros(3))
        torch.testing.assert_close(px, torch.tensor([400.0, 300.0]), rtol=0, atol=1e-3)


def test_look_at_up_is_up():
    cam = Camera.look_at((3.0, 0.0, 0.0), (0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0), fov_x=1.0, width=64, height=48)
    px, _ = cam.project(torch.tensor([[0.0, 0.0, 0.5], [0.0, 0.5, 0.0]]))
    assert float(px[0, 1]) < 24.0  # world +Z above centre
    # looking down -X with Z up, right = forward x up = (-X) x Z = +Y: world +Y is on the right
    assert float(px[1, 0]) > 32.0


def test_from_fov_and_intrinsics():
    K = intrinsics_from_fov(200, 100, fov_x=1.0)
    assert abs(float(K[0, 0]) - 100.0 / math.tan(0.5)) < 1e-3
    assert float(K[0, 0]) == float(K[1, 1]) and float(K[0, 2]) == 100.0 and float(K[1, 2]) == 50.0
    cam = Camera.from_fov(torch.eye(4), 200, 100, fov_x=1.0, fov_y=0.4)
    assert abs(cam.fov_x - 1.0) < 1e-6 and abs(cam.fov_y - 0.4) < 1e-6
    cam = Camera.from_blender(torch.eye(4), 200, 100, fov_y=0.4)
    assert abs(cam.fov_y - 0.4) < 1e-6 and cam.fx == cam.fy


# ---------------------------------------------------------------------------------------------
# rays


@pytest.mark.parametrize("seed", [0, 1])
def test_rays_pass_through_unprojected_pixel_centres(seed):
    cam = random_camera(seed, width=37, height=23, skew=1.5)  # odd, non-square, off-centre
    origins, dirs = cam.generate_rays()
    assert origins.shape == (23, 37, 3) and dirs.shape == (23, 37, 3)
    torch.testing.assert_close(dirs.norm(dim=-1), torch.ones(23, 37), rtol=0, atol=1e-6)
    torch.testing.assert_close(origins, cam.center.expand(23, 37, 3))
    ys, xs = torch.meshgrid(torch.arange(23.0), torch.arange(37.0), indexing="ij")
    centres = torch.stack([xs + 0.5, ys + 0.5], dim=-1)
    p1 = cam.unproject(centres, 1.0)
    expected = (p1 - origins) / (p1 - origins).norm(dim=-1, keepdim=True)
    # fp32 difference of points ~|center| apart: ~1e-6 relative
    torch.testing.assert_close(dirs, expected, rtol=0, atol=1e-5)
    # rays at given pixel coordinates [R,2] -> [R,3] match the full grid
    sel = torch.tensor([[0, 0], [36, 22], [10, 5]])
    o, d = cam.generate_rays(sel.float() + 0.5)
    assert o.shape == (3, 3) and d.shape == (3, 3)
    torch.testing.assert_close(d, dirs[sel[:, 1], sel[:, 0]])
    # the projection of a point on the ray is the pixel it was generated from
    px, _ = cam.project(o + 3.0 * d)
    torch.testing.assert_close(px, sel.float() + 0.5, rtol=0, atol=1e-3)


def test_depth_scale_converts_distance_to_z():
    cam = random_camera(6)
    gen = torch.Generator().manual_seed(6)
    px = torch.rand(200, 2, generator=gen) * torch.tensor([cam.width, cam.height], dtype=torch.float32)
    dist = 0.5 + 5 * torch.rand(200, generator=gen)
    _, d, scale = cam.generate_rays(px, return_depth_scale=True)
    torch.testing.assert_close(scale, cam.ray_to_depth_scale(px))
    # scale = cos(ray, optical axis)
    torch.testing.assert_close(scale, d @ cam.forward, rtol=0, atol=1e-6)
    p_dist = cam.unproject_distance(px, dist)
    torch.testing.assert_close(p_dist, cam.unproject(px, dist * scale), rtol=1e-5, atol=1e-5)
    _, z = cam.project(p_dist)
    torch.testing.assert_close(z, dist * scale, rtol=1e-5, atol=1e-5)
    full = cam.ray_to_depth_scale()
    assert full.shape == (cam.height, cam.width) and float(full.max()) <= 1.0


def test_in_image_and_pixel_centres():
    cam = random_camera(0, width=5, height=3)
    c = cam.pixel_centers()
    assert c.shape == (3, 5, 2)
    torch.testing.assert_close(c[2, 4], torch.tensor([4.5, 2.5]))
    assert bool(cam.in_image(c).all())
    px = torch.tensor([[-0.01, 1.0], [5.0, 1.0], [4.99, 2.99], [0.0, 0.0]])
    assert cam.in_image(px).tolist() == [False, False, True, True]
    assert cam.in_image(px, torch.tensor([1.0, 1.0, -1.0, 1.0])).tolist() == [False, False, False, True]


# ---------------------------------------------------------------------------------------------
# scaling and batching


@pytest.mark.parametrize("factor", [0.5, 0.25, 1.0 / 3.0, 2.0])
def test_scaled_keeps_projection_consistent(factor):
    cam = random_camera(8, width=801, height=601)
    small = cam.scaled(factor)
    assert (small.width, small.height) == scaled_size(801, 601, factor)
    sx, sy = small.width / cam.width, small.height / cam.height
    pts = random_points_in_view(cam, 300, 9)
    px, z = cam.project(pts)
    px_s, z_s = small.project(pts)
    torch.testing.assert_close(px_s, px * torch.tensor([sx, sy]), rtol=1e-5, atol=1e-3)
    torch.testing.assert_close(z_s, z)
    # image corners map onto image corners (the half-pixel-consistent convention)
    corner = cam.unproject(torch.tensor([float(cam.width), float(cam.height)]), 2.0)
    torch.testing.assert_close(
        small.project(corner)[0], torch.tensor([float(small.width), float(small.height)]), rtol=0, atol=1e-3
    )
    assert torch.equal(small.world_to_cam, cam.world_to_cam)


def test_scaled_size_rounding():
    assert scaled_size(800, 800, 0.5) == (400, 400)
    assert scaled_size(900, 600, 1.0 / 3.0) == (300, 200)  # 900 * (1/3) = 299.99999999999994
    assert scaled_size(801, 601, 0.5) == (400, 300)
    cam = Camera.from_blender(torch.eye(4), 800, 800, fov_x=0.69).scaled(0.5)
    assert (cam.width, cam.height) == (400, 400) and abs(cam.cx - 200.0) < 1e-5


def test_stack_cameras():
    cams = [random_camera(i, width=64 + i, height=32) for i in range(3)]
    b = stack_cameras(cams)
    assert b["K"].shape == (3, 3, 3) and b["world_to_cam"].shape == (3, 4, 4)
    assert b["cam_to_world"].shape == (3, 4, 4)
    assert b["widths"].tolist() == [64, 65, 66] and b["heights"].tolist() == [32, 32, 32]
    assert b["widths"].dtype == torch.int64
    for i, c in enumerate(cams):
        assert torch.equal(b["K"][i], c.K) and torch.equal(b["world_to_cam"][i], c.world_to_cam)
        torch.testing.assert_close(b["cam_to_world"][i], c.cam_to_world)


def test_to_follows_device_and_stores_float32():
    cam = random_camera(0)
    assert cam.K.dtype == torch.float32 and cam.world_to_cam.dtype == torch.float32
    moved = cam.to("cpu")
    assert moved.device == torch.device("cpu") and moved.name == cam.name
    assert "640x360" in repr(cam)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    cam = random_camera(0)
    gpu = cam.to("cuda")
    assert gpu.K.is_cuda and gpu.world_to_cam.is_cuda
    o, d = gpu.generate_rays()
    assert o.is_cuda and d.is_cuda
    o_c, d_c = cam.generate_rays()
    torch.testing.assert_close(d.cpu(), d_c, rtol=0, atol=1e-6)  # same fp32 ops, maybe FMA
    pts = random_points_in_view(cam, 100, 0)
    px, z = gpu.project(pts.cuda())
    px_c, z_c = cam.project(pts)
    torch.testing.assert_close(px.cpu(), px_c, rtol=1e-6, atol=1e-3)
    assert stack_cameras([gpu, gpu])["widths"].is_cuda


# ---------------------------------------------------------------------------------------------
# bad inputs

GOOD_K = [[100.0, 0.0, 50.0], [0.0, 100.0, 50.0], [0.0, 0.0, 1.0]]


@pytest.mark.parametrize(
    "kwargs, exc, match",
    [
        (dict(K=[[0.0, 0, 50], [0, 100, 50], [0, 0, 1]]), ValueError, "positive focal"),
        (dict(K=[[100.0, 0, 50], [0, -1, 50], [0, 0, 1]]), ValueError, "positive focal"),
        (dict(K=[[100.0, 0, float("nan")], [0, 100, 50], [0, 0, 1]]), ValueError, "K must be finite"),
        (dict(K=[[100.0, 0, 50], [0, 100, 50], [0, 0, 2]]), ValueError, "upper triangular"),
        (dict(K=torch.eye(4)), ValueError, r"K must have shape \[3,3\], got \[4, 4\]"),
        (dict(K="K"), TypeError, "K must be a tensor"),
        (dict(world_to_cam=torch.eye(3)), ValueError, r"world_to_cam must have shape \[4,4\] or \[3,4\]"),
        (dict(world_to_cam=torch.diag(torch.tensor([2.0, 2, 2, 1]))), ValueError, "rigid"),
        (dict(world_to_cam=torch.diag(torch.tensor([1.0, 1, -1, 1]))), ValueError, "reflecting"),
        (dict(world_to_cam=torch.diag(torch.tensor([1.0, 1, 0, 1]))), ValueError, "not invertible"),
        (dict(width=0), ValueError, "width must be >= 1"),
        (dict(height=10.5), TypeError, "height must be an int"),
        (dict(name=3), TypeError, "name must be a str"),
    ],
)
def test_constructor_rejects_bad_input(kwargs, exc, match):
    args = dict(K=GOOD_K, world_to_cam=torch.eye(4), width=100, height=100)
    args.update(kwargs)
    with pytest.raises(exc, match=match):
        Camera(**args)


def test_bad_conversions_raise():
    singular = torch.eye(4)
    singular[2, 2] = 0.0
    with pytest.raises(ValueError, match="c2w is not invertible"):
        Camera.from_blender(singular, 10, 10, fov_x=1.0)
    nan = torch.eye(4)
    nan[0, 3] = float("nan")
    with pytest.raises(ValueError, match="c2w must be finite"):
        Camera.from_blender(nan, 10, 10, fov_x=1.0)
    bad_bottom = torch.eye(4)
    bad_bottom[3, 0] = 1.0
    with pytest.raises(ValueError, match="bottom row"):
        Camera.from_blender(bad_bottom, 10, 10, fov_x=1.0)
    with pytest.raises(ValueError, match="fov_x"):
        Camera.from_blender(torch.eye(4), 10, 10, fov_x=4.0)
    with pytest.raises(ValueError, match="give fov_x"):
        Camera.from_blender(torch.eye(4), 10, 10)
    with pytest.raises(ValueError, match="not both"):
        Camera.from_blender(torch.eye(4), 10, 10, fov_x=1.0, K=GOOD_K)
    with pytest.raises(ValueError, match=r"pose must have shape \[3,4\] or \[4,4\]"):
        Camera.from_nero(torch.eye(3), GOOD_K, 10, 10)
    with pytest.raises(ValueError, match="parallel"):
        Camera.look_at((0, 0, 1), (0, 0, 0), up=(0, 0, 1), fov_x=1.0, width=10, height=10)
    with pytest.raises(ValueError, match="coincide"):
        Camera.look_at((1, 0, 0), (1, 0, 0), fov_x=1.0, width=10, height=10)
    with pytest.raises(ValueError, match="width and height"):
        Camera.look_at((1, 0, 0), (0, 0, 0), fov_x=1.0)


def test_bad_call_arguments_raise():
    cam = random_camera(0)
    with pytest.raises(TypeError, match="floating-point continuous"):
        cam.generate_rays(torch.zeros(4, 2, dtype=torch.int64))
    with pytest.raises(ValueError, match=r"pixels must have shape \[..., 2\]"):
        cam.generate_rays(torch.zeros(4, 3))
    with pytest.raises(ValueError, match=r"points must have shape \[..., 3\]"):
        cam.project(torch.zeros(4, 2))
    with pytest.raises(TypeError, match="points must be a float tensor"):
        cam.project([0.0, 0.0, 1.0])
    with pytest.raises(ValueError, match="does not broadcast"):
        cam.unproject(torch.zeros(4, 2), torch.ones(5))
    with pytest.raises(TypeError, match="distance must be a tensor"):
        cam.unproject_distance(torch.zeros(4, 2), "1")
    with pytest.raises(ValueError, match="factor must be a finite number > 0"):
        cam.scaled(0.0)
    with pytest.raises(ValueError, match="shrinks"):
        cam.scaled(1e-4)
    with pytest.raises(ValueError, match="at least one"):
        stack_cameras([])
    with pytest.raises(TypeError, match=r"cameras\[1\] must be a Camera"):
        stack_cameras([cam, "cam"])
    with pytest.raises(TypeError, match="single Camera"):
        stack_cameras(cam)


def test_all_pixel_rays_fast_path_equals_per_pixel_formulas():
    from irgspp.raster.scenes import orbit_cameras

    base = orbit_cameras(1, 40, 30, radius=3.0, fov_x=0.8, device="cpu", seed=0)[0]
    K = base.K.clone()
    K[0, 1] = 0.7  # skew honoured
    cam = Camera(K, base.world_to_cam.clone(), 40, 30)
    for _ in range(2):  # the second pass: cached matrix, after an in-place pose change
        o, d, sc = cam.generate_rays(return_depth_scale=True)
        o2, d2, sc2 = cam.generate_rays(cam.pixel_centers(), return_depth_scale=True)
        torch.testing.assert_close(d, d2, rtol=0, atol=1e-6)
        torch.testing.assert_close(sc, sc2, rtol=0, atol=1e-6)
        torch.testing.assert_close(o, o2, rtol=0, atol=0)
        with torch.no_grad():
            cam.world_to_cam[:3, :3] = cam.world_to_cam[:3, :3][[1, 2, 0]]  # another rotation
            cam.world_to_cam[2, 3] += 0.3
    torch.testing.assert_close(cam.pixel_directions(), cam.generate_rays()[1], rtol=0, atol=1e-6)
    # Camera gradients: the per-pixel path, differentiable.
    Kg = K.clone().requires_grad_()
    camg = Camera._unchecked(Kg, base.world_to_cam, 40, 30, None)
    camg.generate_rays()[1].sum().backward()
    assert Kg.grad is not None and torch.isfinite(Kg.grad).all()
