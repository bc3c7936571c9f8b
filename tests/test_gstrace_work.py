"""benchmarks/gstrace_work.py's traversal re-walk: it must enter the box of every splat the
native tracer hits, and nothing for a ray that misses the scene."""

import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "benchmarks"))

from gstrace_scenes import bumpy_sphere_scene  # noqa: E402
from gstrace_work import walk  # noqa: E402

from irgspp.tracing.gaussian import GaussianTracer  # noqa: E402


def test_walk_enters_every_hit_box():
    scene = bumpy_sphere_scene(3000, seed=3)
    tr = GaussianTracer(scene.means, scene.quats, scene.scales, scene.opacity, scene.sh)
    g = torch.Generator().manual_seed(0)
    o = torch.randn(64, 3, generator=g) * 0.2 + torch.tensor([0.0, -3.0, 0.0])
    d = torch.nn.functional.normalize(-o + torch.randn(64, 3, generator=g) * 0.3, dim=-1)
    hits = tr.trace(o, d, t_min=0.0, k=16)["num_hits"]
    nodes = tr._tree.nodes.numpy()
    work = [walk(nodes, o[i].double().numpy(), d[i].double().numpy(), 0.0) for i in range(64)]
    assert hits.sum() > 64  # the rays do cross the sphere
    for (visited, leaves), h in zip(work, hits.tolist(), strict=True):
        assert leaves >= h
        assert visited >= 1


def test_walk_of_a_ray_that_misses_everything():
    scene = bumpy_sphere_scene(500, seed=4)
    tr = GaussianTracer(scene.means, scene.quats, scene.scales, scene.opacity, scene.sh)
    nodes = tr._tree.nodes.numpy()
    visited, leaves = walk(nodes, np.array([0.0, 0.0, 10.0]), np.array([0.0, 0.0, 1.0]), 0.0)
    assert (visited, leaves) == (1, 0)
