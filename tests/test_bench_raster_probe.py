"""The float-sensitivity probe of benchmarks/bench_raster.py (which pixels of the comparison with
gsplat two float32 implementations of one definition may disagree on): two overlapping splats
with exactly tied centre depths are always caught (deterministic ordering renders), splats at
clearly different depths are not, and the rectangle of an edge-on splat is left out."""

from __future__ import annotations

import math
import os
import sys

import pytest
import torch

from irgspp.camera import Camera

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks"))

br = pytest.importorskip("bench_raster")


def _camera():
    # Looking down -z at the origin from z = 3: a splat in the xy-plane faces it.
    return Camera.look_at(eye=(0.0, 0.0, 3.0), target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0),
                          fov_x=math.radians(30.0), width=64, height=48)  # fmt: skip


def _scene(means, quats, colours, opacity=0.8, scale=0.15):
    n = len(means)
    sh = torch.zeros(n, 16, 3)
    sh[:, 0] = (torch.tensor(colours, dtype=torch.float32) - 0.5) / 0.28209479177387814
    return {
        "means": torch.tensor(means, dtype=torch.float32),
        "quats": torch.tensor(quats, dtype=torch.float32),
        "scales": torch.full((n, 2), scale),
        "opacities": torch.full((n,), opacity),
        "sh_coeffs": sh.contiguous(),
    }


FACING = (1.0, 0.0, 0.0, 0.0)
RED_BLUE = [(1.0, 0.0, 0.0), (0.0, 0.0, 1.0)]
EDGE_ON = (math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4), 0.0)  # normal along x


def test_tied_depths_are_masked():
    cam = _camera()
    # Same z: the centre depths are the same float, so the blending order is only the index order.
    scene = _scene([(-0.03, 0.0, 0.0), (0.03, 0.0, 0.0)], [FACING, FACING], RED_BLUE)
    stats, mask = br.order_sensitivity(scene, [cam], torch.device("cpu"))
    assert stats["order_renders"] == 2
    assert stats["tile_interior_rgb_change"]["max"] > 0.05  # the swap moves RGB a lot
    assert bool(mask[0, 24, 32])  # the overlap at the image centre


def test_separated_depths_are_not_masked():
    cam = _camera()
    scene = _scene([(-0.03, 0.0, 0.0), (0.03, 0.0, 0.2)], [FACING, FACING], RED_BLUE)
    stats, mask = br.order_sensitivity(scene, [cam], torch.device("cpu"))
    assert stats["tile_interior_rgb_change"]["max"] == 0.0
    assert stats["grazing_tile_interior_fraction"] == 0.0
    assert not bool(mask[0, 24, 32])


def test_edge_on_splat_rectangle_is_masked():
    cam = _camera()
    scene = _scene([(0.0, 0.0, 0.0), (0.3, 0.2, -0.1)], [EDGE_ON, FACING], [(1.0, 1.0, 1.0), (0.5, 0.5, 0.5)])
    Hm, c2, depth, rect, rgb, normal = br._preprocess(scene, scene["opacities"], [cam], torch.device("cpu"))
    g = br._grazing_mask(scene["means"], normal, rect, [cam], 48, 64)
    x0, y0, x1, y1 = rect[0, 0].tolist()
    assert x1 > x0 and y1 > y0  # the edge-on splat is visible (its low-pass footprint)
    assert bool(g[0, y0:y1, x0:x1].all())
    # exactly its rectangle: the facing splat adds nothing
    assert int(g.sum()) == (x1 - x0) * (y1 - y0)
