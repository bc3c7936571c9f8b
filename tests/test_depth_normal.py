"""depth_to_normal: the native op (CPU, CUDA) against the torch oracle reference.depth_to_normal
(float64), forward and backward, with skewed intrinsics, several cameras, non-square images; the
degenerate cases (background at depth 0, images under 3 pixels, extreme depths) and bad input."""

from __future__ import annotations

import math

import pytest
import torch

from irgspp.camera import Camera
from irgspp.raster import depth_to_normal, reference
from irgspp.raster.scenes import orbit_cameras


def _skewed(cam: Camera) -> Camera:
    K = cam.K.clone()
    K[0, 1] = 0.07 * K[0, 0]
    K[0, 2] += 3.3
    return Camera(K, cam.world_to_cam, cam.width, cam.height)


def _depth(cams, seed, background=True):
    """Smooth positive depth (a tilted wavy plane) with a zero-depth background block."""
    g = torch.Generator().manual_seed(seed)
    h, w = cams[0].height, cams[0].width
    ys, xs = torch.meshgrid(torch.linspace(-1, 1, h), torch.linspace(-1, 1, w), indexing="ij")
    out = []
    for _ in cams:
        a, b, c = (torch.rand(3, generator=g) - 0.5).tolist()
        d = 3.0 + a * xs + b * ys + 0.2 * torch.sin(4 * xs + c) * torch.cos(3 * ys)
        if background:
            d[: h // 4, : w // 3] = 0.0
        out.append(d)
    return torch.stack(out)[..., None]


def _cams(n=3, w=47, h=31, seed=0):
    return [_skewed(c) for c in orbit_cameras(n, w, h, seed=seed)]


def test_native_forward_matches_reference_fp64():
    cams = _cams()
    d = _depth(cams, 1)
    ref = reference.depth_to_normal(d.double(), cams)
    out = depth_to_normal(d, cams)
    assert out.dtype == torch.float32 and out.shape == (3, 31, 47, 3)
    torch.testing.assert_close(out.double(), ref, atol=2e-5, rtol=0)
    # Border zero, background (all points at the camera centre) takes the +z fallback.
    assert out[:, 0].abs().max() == 0 and out[:, :, -1].abs().max() == 0
    torch.testing.assert_close(out[:, 3, 3], torch.tensor([0.0, 0.0, 1.0]).expand(3, 3))
    n = out[:, 10:-2, 18:-2].norm(dim=-1)
    torch.testing.assert_close(n, torch.ones_like(n), atol=1e-5, rtol=0)


def test_native_backward_matches_reference_fp64():
    cams = _cams(2, 40, 29, seed=3)
    d = _depth(cams, 2)
    g = torch.randn(*d.shape[:3], 3, generator=torch.Generator().manual_seed(5))
    d64 = d.double().requires_grad_(True)
    (reference.depth_to_normal(d64, cams) * g.double()).sum().backward()
    d32 = d.clone().requires_grad_(True)
    (depth_to_normal(d32, cams) * g).sum().backward()
    scale = d64.grad.abs().max().item()
    assert scale > 0
    torch.testing.assert_close(d32.grad.double(), d64.grad, atol=1e-4 * scale, rtol=1e-4)
    # Background pixels and their neighbours' fallback normals carry no gradient.
    assert d32.grad[:, 1 : 31 // 4 - 2, 1 : 40 // 3 - 2].abs().max() == 0


def test_reference_gradcheck_fp64():
    cams = _cams(1, 9, 7, seed=4)
    d = _depth(cams, 3, background=False).double().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: reference.depth_to_normal(x, cams), (d,))


@pytest.mark.parametrize("size", [(1, 1), (2, 5), (5, 2), (3, 3)])
def test_tiny_images(size):
    w, h = size
    cams = [Camera.look_at((0.0, -3.0, 0.0), (0.0, 0.0, 0.0), fov_x=0.8, width=w, height=h)]
    d = torch.full((1, h, w, 1), 2.0, requires_grad=True)
    out = depth_to_normal(d, cams)
    ref = reference.depth_to_normal(d.detach().double(), cams)
    torch.testing.assert_close(out.double(), ref, atol=1e-6, rtol=0)
    out.sum().backward()
    assert torch.isfinite(d.grad).all()


def test_extreme_depths_finite():
    cams = _cams(1, 24, 20, seed=6)
    d = _depth(cams, 4, background=False)
    d[0, 5:9, 5:9, 0] = 1e-6  # almost at the camera centre
    d[0, 12:16, 12:16, 0] = 1e6  # far
    d.requires_grad_(True)
    out = depth_to_normal(d, cams)
    assert torch.isfinite(out).all()
    n = out[0, 1:-1, 1:-1].norm(dim=-1)
    assert torch.allclose(n, torch.ones_like(n), atol=1e-4)
    out.sum().backward()
    assert torch.isfinite(d.grad).all()


def test_bad_inputs():
    cams = _cams(2, 16, 12)
    d = torch.ones(2, 12, 16, 1)
    with pytest.raises(ValueError, match="C = 2"):
        depth_to_normal(d[:1], cams)
    with pytest.raises(ValueError, match="camera 0 is 16x12"):
        depth_to_normal(torch.ones(2, 13, 16, 1), cams)
    with pytest.raises(TypeError, match="float32"):
        depth_to_normal(d.double(), cams)
    with pytest.raises(ValueError, match="backend"):
        depth_to_normal(d, cams, backend="fast")
    assert depth_to_normal(d.double(), cams, backend="reference").dtype == torch.float64


@pytest.mark.cuda
def test_cuda_matches_cpu():
    cams = _cams(3, 83, 61, seed=8)
    d = _depth(cams, 9)
    g = torch.randn(*d.shape[:3], 3, generator=torch.Generator().manual_seed(1))
    dc = d.clone().requires_grad_(True)
    out_c = depth_to_normal(dc, cams)
    (out_c * g).sum().backward()
    dg = d.cuda().requires_grad_(True)
    out_g = depth_to_normal(dg, [c.to("cuda") for c in cams])
    (out_g * g.cuda()).sum().backward()
    assert out_g.is_cuda and dg.grad.is_cuda
    torch.testing.assert_close(out_g.cpu(), out_c, atol=1e-5, rtol=0)
    scale = dc.grad.abs().max().item()
    torch.testing.assert_close(dg.grad.cpu(), dc.grad, atol=1e-5 * scale, rtol=1e-4)
    assert math.isfinite(scale) and scale > 0
