"""The 2DGRT forward pass's persistent lanes (GaussianTracer.trace(schedule="lanes" / "lanes-batch"),
csrc/gstrace/gstrace_ray.h gstrace_forward_lanes): the grid launch's outputs bit for bit.

Each lane runs every lanes-th ray through one loop of BVH node visits, with the rounds of a ray's
k-buffer march (blend, next round, outputs) between visits; a ray's own march is the grid launch's,
so every output must be equal, not close. The scenes make rays take several rounds (more hits than
k), terminate (opacity near 1), miss everything, or have zero-length directions, and the ray counts
cover fewer rays than lanes, one, and several rays per lane (the CPU runs 1024 lanes).
"""

from __future__ import annotations

import pytest
import torch
from gstrace_scenes import random_rays, random_scene, surface_rays

from irgspp import has_native
from irgspp.tracing.gaussian import GaussianTracer

pytestmark = pytest.mark.skipif(not has_native("gstrace_forward"), reason="native extension not built")

OUTS = ("rgb", "features", "normal", "depth", "alpha", "transmittance", "num_hits")


def _scene_and_rays(n_rays: int, seed: int):
    scene = random_scene(600, seed)
    with torch.no_grad():
        scene.opacity[:150] = 0.999  # alpha clamps at 0.99: some rays terminate
        scene.scales[150:160] = 0.0  # degenerate splats
    o1, d1 = surface_rays(scene, max(1, n_rays // 2), seed + 1)
    o2, d2 = random_rays(max(1, n_rays - n_rays // 2), seed + 2)
    o, d = torch.cat([o1, o2])[:n_rays].contiguous(), torch.cat([d1, d2])[:n_rays].contiguous()
    if n_rays > 10:
        d[3] = 0.0  # a zero-length direction: no hits, T = 1
        d[7] = torch.tensor([1.0, 0.0, 0.0])  # axis-aligned (infinite inverse components)
        o[9] = torch.tensor([0.0, 0.0, 50.0])  # far above the scene, pointing away: misses
        d[9] = torch.tensor([0.0, 0.0, 1.0])
    return scene, o, d


def _assert_same(a: dict, b: dict, label) -> None:
    for key in OUTS:
        assert (key in a) == (key in b), (label, key)
        if key in a:
            assert torch.equal(a[key], b[key]), (
                label,
                key,
                float((a[key].float() - b[key].float()).abs().max()),
            )


def _check_lanes(device: str, n_rays: int, seed: int) -> dict:
    scene, o, d = _scene_and_rays(n_rays, seed)
    sc = scene.to(device)
    o, d = o.to(device), d.to(device)
    tmax = torch.full((n_rays,), 1e10, device=device)
    tmax[::5] = 2.5  # per-ray t ranges
    grid = None
    for build, width in (("lbvh", 2), ("sah", 2), ("sah", 4), ("sah_split", 2), ("sah_split", 4)):
        tr = GaussianTracer(*sc.tensors(), build=build, width=width)
        for kbuf, k, cull in (
            ("local", 16, False),
            ("local", 3, True),
            ("registers", 5, False),
            ("local", 40, False),
        ):
            if kbuf == "registers" and width == 4:
                continue  # the four-wide tree traces with the local layout either way
            kw = dict(t_min=1e-3, t_max=tmax, k=k, kbuffer=kbuf, pop_cull=cull)
            grid = tr.trace(o, d, schedule="grid", **kw)
            for schedule in ("lanes", "lanes-batch"):
                _assert_same(
                    grid, tr.trace(o, d, schedule=schedule, **kw), (build, width, kbuf, k, cull, schedule)
                )
            if n_rays > 100 and k == 3:
                # The march must have run several rounds and stopped rays early for the test to mean much.
                assert (grid["num_hits"] > 3 * k).any(), (build, width)
                assert (grid["alpha"] == 1.0).any()
                assert (grid["num_hits"] == 0).any()
    return grid


@pytest.mark.parametrize("n_rays", [1, 37, 5000])
def test_lanes_match_grid_cpu(n_rays):
    _check_lanes("cpu", n_rays, 40 + n_rays % 7)


def test_lanes_empty_scene_and_no_sh_cpu():
    o, d = random_rays(300, 5)
    empty = random_scene(0, 6)
    tr = GaussianTracer(*empty.tensors())
    _assert_same(tr.trace(o, d), tr.trace(o, d, schedule="lanes"), "empty")
    scene = random_scene(200, 7, sh_degree=3, nfeat=0)
    for sh in (scene.sh, None):
        tr = GaussianTracer(scene.means, scene.quats, scene.scales, scene.opacity, sh)
        _assert_same(tr.trace(o, d, k=4), tr.trace(o, d, k=4, schedule="lanes-batch"), ("sh", sh is None))


def _grads_match(device: str, n_rays: int, seed: int) -> None:
    """Backward under the lanes: the grid launch's gradients, to the order of the atomic sums."""
    scene, o, d = _scene_and_rays(n_rays, seed)
    sc = scene.to(device)
    o, d = o.to(device), d.to(device)
    for build, width, kbuf in (
        ("sah", 2, "local"),
        ("sah", 4, "local"),
        ("sah_split", 2, "local"),
        ("lbvh", 2, "registers"),
    ):
        grads = []
        for schedule in ("grid", "lanes", "lanes-batch", "grid"):
            params = [t.clone().requires_grad_(True) for t in sc.tensors()]
            oo, dd = o.clone().requires_grad_(True), d.clone().requires_grad_(True)
            tr = GaussianTracer(*params, build=build, width=width)
            out = tr.trace(oo, dd, t_min=1e-3, k=4, kbuffer=kbuf, schedule=schedule)
            (out["rgb"].sum() + out["depth"].sum() + out["features"].sum() + out["alpha"].sum()).backward()
            grads.append([p.grad for p in params] + [oo.grad, dd.grad])
        names = ("means", "quats", "scales", "opacity", "sh", "features", "origins", "dirs")
        for other, label in zip(grads[1:], ("lanes", "lanes-batch", "grid again"), strict=True):
            for name, x, y in zip(names, grads[0], other, strict=True):
                if name in ("origins", "dirs"):  # per ray, no atomics: bit for bit
                    assert torch.equal(x, y), (build, width, label, name)
                    continue
                scale = float(x.abs().max())
                torch.testing.assert_close(
                    y, x, rtol=1e-4, atol=5e-5 * scale, msg=f"{build} {width} {label} {name}"
                )


def test_lanes_backward_matches_grid_cpu():
    _grads_match("cpu", 800, 3)


def test_lanes_schedule_validation():
    scene = random_scene(20, 8)
    o, d = random_rays(10, 9)
    tr = GaussianTracer(*scene.tensors())
    with pytest.raises(ValueError, match="schedule"):
        tr.trace(o, d, schedule="lane")
    t = tr._traced
    r = o.shape[0]
    args = (t.nodes, t.splats, tr.sh, tr.features, o, d, torch.zeros(r), torch.full((r,), 1e10), 16, 1e-4, 1)
    for kbuf in (4 | 16, 16 | 32, 64):
        with pytest.raises(RuntimeError, match="schedule|kbuf"):
            torch.ops.irgspp.gstrace_forward(*args, kbuf)
    assert torch.ops.irgspp.gstrace_forward(*args, 16)[4].shape == (r,)


@pytest.mark.cuda
@pytest.mark.parametrize("n_rays", [37, 4000, 200_000])
def test_lanes_match_grid_cuda(n_rays):
    """On the GPU (resident lanes, ballots in "lanes-batch"): the grid launch's outputs bit for bit,
    and (4000 rays) its gradients to the order of the atomic sums."""
    grid = _check_lanes("cuda", n_rays, 50 + n_rays % 7)
    assert grid["num_hits"].float().mean() > 1
    if n_rays == 4000:
        _grads_match("cuda", n_rays, 60)
