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


def test_split_piece_boxes_cover_the_ellipse_box_and_count_hits():
    """benchmarks/gstrace_split_bounds.py: the pieces' boxes lie inside the splat's tight ellipse
    box and together reach its extremes; a ray through the centre crosses the splat once, and a
    ray through the corner of the tight box (outside the ellipse) crosses that box but none of a
    4 x 4 split's pieces."""
    import math

    import numpy as np
    from gstrace_split_bounds import crossed, hit_count, piece_boxes, splat_frames

    from irgspp.gaussians import Gaussians2D

    g = Gaussians2D.from_points(
        torch.tensor([[0.0, 0.0, 0.0]]), torch.tensor([[0.0, 0.0, 1.0]]), scale=0.1, opacity=0.9, sh_degree=0
    )
    f = splat_frames(g)
    ext = np.sqrt(f["a0"] ** 2 + f["a1"] ** 2)
    tight = np.stack([f["mu"] - ext, f["mu"] + ext], axis=1)
    boxes, owner = piece_boxes(f, 4)
    assert boxes.shape == (1, 16, 2, 3) and (owner == 0).all()
    finite = np.isfinite(boxes[0, :, 0, 0])
    assert (boxes[0, finite, 0] >= tight[0, 0] - 1e-9).all() and (
        boxes[0, finite, 1] <= tight[0, 1] + 1e-9
    ).all()
    np.testing.assert_allclose(boxes[0, finite, 0].min(0)[:2], tight[0, 0][:2], rtol=0, atol=1e-9)
    np.testing.assert_allclose(boxes[0, finite, 1].max(0)[:2], tight[0, 1][:2], rtol=0, atol=1e-9)
    down = np.array([0.0, 0.0, -1.0])
    assert hit_count(f, np.array([0.0, 0.0, 1.0]), down, math.inf) == 1
    corner = np.array([0.97 * ext[0, 0], 0.97 * ext[0, 1], 1.0])
    assert crossed(tight, corner, down, math.inf).all()
    assert hit_count(f, corner, down, math.inf) == 0
    assert not crossed(boxes.reshape(-1, 2, 3), corner, down, math.inf).any()
