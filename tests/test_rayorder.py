"""irgspp.tracing.rayorder: Morton codes, the coherent ray order, and stage 2's light callback
traced in that order (the same values as in the pixels' order)."""

from __future__ import annotations

import pytest
import torch
from gstrace_scenes import random_scene

from irgspp import has_native
from irgspp.envmap import EnvMap
from irgspp.tracing.gaussian import GaussianTracer
from irgspp.tracing.rayorder import coherent_order, morton3
from irgspp.train.stage2 import gaussian_light

needs_native = pytest.mark.skipif(not has_native("gstrace_forward"), reason="native extension not built")


def test_morton_codes_interleave_the_cells():
    lo, hi = torch.zeros(3), torch.full((3,), 1024.0)
    cells = torch.tensor(
        [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [3, 5, 6], [1023, 1023, 1023]], dtype=torch.float32
    )
    got = morton3(cells + 0.5, lo, hi).tolist()
    # (3, 5, 6) = x 011, y 101, z 110: level i holds bits (x_i, y_i, z_i) at 3i, 3i+1, 3i+2, so
    # level 0 = 0b011, level 1 = 0b101, level 2 = 0b110.
    assert got == [0, 1, 2, 4, 0b110_101_011, (1 << 30) - 1]
    # Outside the box and non-finite values clamp instead of wrapping: x -5 -> cell 0, x 2000 ->
    # 1023, y 2 -> cell 2 (bit 1 of y: code bit 4), NaN -> 0.
    pts = torch.tensor([[-5.0, 2.0, float("nan")], [2000.0, 2.0, 0.0]])
    x_all = sum(1 << (3 * i) for i in range(10))
    assert morton3(pts, lo, hi).tolist() == [16, x_all + 16]
    # A flat axis (the points' own bounds) maps to cell 0.
    assert morton3(torch.tensor([[0.0, 1.0, 1.0], [1.0, 1.0, 1.0]])).tolist() == [0, x_all]
    assert morton3(torch.zeros(0, 3)).shape == (0,)
    with pytest.raises(ValueError, match=r"\[N,3\]"):
        morton3(torch.zeros(4, 2))


def test_coherent_order_is_a_permutation_by_octant_then_origin_with_inactive_last():
    g = torch.Generator().manual_seed(0)
    o = torch.rand(5000, 3, generator=g)
    d = torch.randn(5000, 3, generator=g)
    active = torch.rand(5000, generator=g) > 0.3
    perm = coherent_order(o, d, active)
    assert torch.equal(torch.sort(perm).values, torch.arange(5000))
    oct_ = ((d[:, 0] < 0).long() | ((d[:, 1] < 0).long() << 1) | ((d[:, 2] < 0).long() << 2))[perm]
    act = active[perm]
    n_act = int(active.sum())
    assert act[:n_act].all() and not act[n_act:].any()
    assert (oct_[:n_act].diff() >= 0).all()  # octant-major among the traced rays
    codes = morton3(o)[perm][:n_act]
    same = oct_[:n_act].diff() == 0
    assert (codes.diff()[same] >= 0).all()  # then by the origin's code
    # Neighbours in the order are near in space: far closer than random pairs.
    step = (o[perm][1:n_act] - o[perm][: n_act - 1]).norm(dim=-1)[same].median()
    assert step < 0.25 * (o[1:] - o[:-1]).norm(dim=-1).median()
    with pytest.raises(ValueError, match="active"):
        coherent_order(o, d, active[:10])
    with pytest.raises(ValueError, match="origins, dirs"):
        coherent_order(o, d[:10])


@needs_native
def test_light_traced_in_coherent_order_equals_the_pixels_order():
    """gaussian_light(order="coherent") gives the same radiance and visibility, bit for bit, as
    the pixels' order, with and without the below-horizon skip, and the same gradients w.r.t. the
    directions (the env term)."""
    sc = random_scene(800, 3, sh_degree=1)
    tracer = GaussianTracer(sc.means, sc.quats, sc.scales, sc.opacity, sc.sh)
    g = torch.Generator().manual_seed(4)
    env = EnvMap(torch.rand(16, 32, 3, generator=g) + 0.1)
    pts = (torch.rand(300, 3, generator=g) * 2 - 1) * 0.8
    nrm = torch.nn.functional.normalize(torch.randn(300, 3, generator=g), dim=-1)
    dirs0 = torch.nn.functional.normalize(torch.randn(300, 12, 3, generator=g), dim=-1)
    for skip in (True, False):
        res = []
        for order in ("pixels", "coherent"):
            dirs = dirs0.clone().requires_grad_(True)
            light = gaussian_light(tracer, env, pts, nrm, 1e-3, 8, True, skip_below_horizon=skip, order=order)
            rad, vis = light(dirs)
            rad.sum().backward()
            res.append((rad.detach(), vis, dirs.grad))
        (ra, va, ga), (rb, vb, gb) = res
        assert torch.equal(ra, rb) and torch.equal(va, vb) and torch.equal(ga, gb), skip
        assert (ra != env.lookup(dirs0)).any()  # the tracer did occlude and add radiance
    with pytest.raises(ValueError, match="order"):
        gaussian_light(tracer, env, pts, nrm, 1e-3, 8, True, order="morton")


@pytest.mark.cuda
def test_light_traced_in_coherent_order_equals_the_pixels_order_cuda():
    """The same on the GPU, at stage 2's size (tens of thousands of rays, thousands of splats): the
    sort, gather and scatter run on the device, each ray is traced by one thread whatever its place,
    so radiance and visibility are equal bit for bit; the direction gradients are per ray too."""
    sc = random_scene(4000, 5, sh_degree=1).to("cuda")
    tracer = GaussianTracer(sc.means, sc.quats, sc.scales, sc.opacity, sc.sh)
    g = torch.Generator().manual_seed(6)
    env = EnvMap((torch.rand(32, 64, 3, generator=g) + 0.1).cuda())
    pts = ((torch.rand(6000, 3, generator=g) * 2 - 1) * 0.8).cuda()
    nrm = torch.nn.functional.normalize(torch.randn(6000, 3, generator=g), dim=-1).cuda()
    dirs0 = torch.nn.functional.normalize(torch.randn(6000, 16, 3, generator=g), dim=-1).cuda()
    res = []
    for order in ("pixels", "coherent"):
        dirs = dirs0.clone().requires_grad_(True)
        rad, vis = gaussian_light(tracer, env, pts, nrm, 1e-3, 16, True, order=order)(dirs)
        rad.sum().backward()
        res.append((rad.detach(), vis, dirs.grad))
    (ra, va, ga), (rb, vb, gb) = res
    assert torch.equal(ra, rb) and torch.equal(va, vb)
    torch.testing.assert_close(ga, gb, rtol=0, atol=0)
    assert (ra != env.lookup(dirs0)).any()
