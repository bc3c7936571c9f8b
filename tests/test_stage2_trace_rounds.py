"""Helpers of benchmarks/stage2_trace_cost.py and GTMesh.surface_splats: the traversal count of
the k-buffer march (gstrace_march: refilled until a round finds fewer than k hits or the ray
stops) and the warp maximum; splats placed on the GT surface."""

import os
import sys

import pytest
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))

from stage2_trace_cost import trace_rounds  # noqa: E402

from irgspp.data.gt_mesh import load_gt_mesh  # noqa: E402
from irgspp.splat import quat_to_rotmat  # noqa: E402


def test_trace_rounds_counts_refills_and_stops():
    hits = torch.tensor([0, 3, 16, 17, 32, 40, 5])
    stopped = torch.tensor([False, False, False, True, True, False, False])
    traced = torch.tensor([True, True, True, True, True, True, False])
    rounds, warp = trace_rounds(hits, stopped, traced, k=16, warp=4)
    # 16 hits without a stop: the second round finds none and ends it; a stop at hit 32 ends round 2.
    assert rounds.tolist() == [1, 1, 2, 2, 2, 3, 0]
    assert warp.tolist() == [2, 3]  # rays 0-3 and 4-6 (+ one padding ray)


def test_surface_splats_lie_on_the_gt_surface():
    mesh = load_gt_mesh(os.path.join(ROOT, "assets", "scenes", "tiny"))
    g = mesh.surface_splats(500, sh_degree=1, generator=torch.Generator().manual_seed(0), metallic_logit=-7.0)
    again = mesh.surface_splats(500, sh_degree=1, generator=torch.Generator().manual_seed(0))
    smp = mesh.sample_surface(500, torch.Generator().manual_seed(0))
    assert g.means.shape == (500, 3) and g.sh.shape == (500, 4, 3)
    torch.testing.assert_close(g.means, smp["points"])
    # Tangent to the surface: the splat's third axis is the surface normal (either sign).
    z = quat_to_rotmat(torch.nn.functional.normalize(g.quats, dim=-1))[..., 2]
    assert (z * smp["normals"]).sum(-1).abs().min() > 1 - 1e-4
    torch.testing.assert_close(g.opacities, torch.full((500,), 0.9), rtol=1e-5, atol=1e-6)
    s = g.scales
    torch.testing.assert_close(s, torch.full_like(s, 0.5 * (smp["area"] / 500) ** 0.5), rtol=1e-5, atol=1e-7)
    assert (g.metallic_logits == -7.0).all()
    met = smp["metallic"].clamp(1e-3, 1 - 1e-3)
    torch.testing.assert_close(torch.sigmoid(again.metallic_logits).flatten(), met)
    torch.testing.assert_close(torch.sigmoid(g.albedo_logits), smp["albedo"].clamp(1e-3, 1 - 1e-3))


def test_surface_splats_rejects_an_empty_count():
    mesh = load_gt_mesh(os.path.join(ROOT, "assets", "scenes", "tiny"))
    with pytest.raises(ValueError, match="n must be >= 1"):
        mesh.surface_splats(0)
