"""TSDF fusion + marching cubes on analytic shapes (exact z-depth by ray casting).

Chamfer distances are measured against the analytic surface: mesh vertices -> |SDF| and dense
surface samples -> nearest mesh vertex; both within one voxel (issue 7).
"""

from __future__ import annotations

import math

import pytest
import torch
from _mesh_factories import orbit_cameras, sphere_depth, torus_depth, torus_sdf

from irgspp.mesh import TSDFVolume, fuse_depth_maps, keep_largest_component, recipe_voxel_size
from irgspp.mesh.tsdf import TriMesh

VOXEL = 0.03  # coarse grid: keeps the CPU test fast; the tolerance scales with it
SIZE = 64


def _chamfer(mesh: TriMesh, sdf, surface_pts: torch.Tensor) -> tuple[float, float]:
    from scipy.spatial import cKDTree

    acc = sdf(mesh.vertices.double()).abs().mean().item()
    d, _ = cKDTree(mesh.vertices.double().numpy()).query(surface_pts.numpy())
    return acc, float(d.mean())


def _sphere_samples(r: float, n: int = 4000) -> torch.Tensor:
    g = torch.Generator().manual_seed(0)
    p = torch.randn(n, 3, generator=g, dtype=torch.float64)
    return r * p / p.norm(dim=-1, keepdim=True)


def test_recipe():
    voxel, trunc = recipe_voxel_size(5.12)
    assert voxel == pytest.approx(0.01) and trunc == pytest.approx(0.05)
    with pytest.raises(ValueError, match="depth_trunc"):
        recipe_voxel_size(-1.0)


def test_sphere_within_one_voxel():
    r = 0.5
    cams = orbit_cameras(20, 2.5, SIZE, SIZE)
    mesh = fuse_depth_maps([sphere_depth(c, r) for c in cams], cams, depth_trunc=4.0, voxel_size=VOXEL)
    acc, comp = _chamfer(mesh, lambda p: p.norm(dim=-1) - r, _sphere_samples(r))
    print(f"sphere: accuracy {acc:.4g}, completeness {comp:.4g}, voxel {VOXEL}")
    assert acc + comp < VOXEL
    # Closed, outward-wound.
    v, f = mesh.vertices, mesh.faces
    n = torch.linalg.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    assert ((n * v[f].mean(1)).sum(-1) > 0).double().mean() > 0.999
    edges = torch.cat([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]).sort(dim=1).values
    _, counts = torch.unique(edges, dim=0, return_counts=True)
    assert bool((counts == 2).all()), "marching-cubes sphere is not watertight"


def test_torus_with_masks_and_colour():
    R, r = 0.6, 0.25
    cams = orbit_cameras(24, 2.5, SIZE, SIZE)
    depths = [torus_depth(c, R, r) for c in cams]
    masks = [d > 0 for d in depths]
    # Background garbage outside the mask must be ignored.
    noisy = [torch.where(m, d, torch.full_like(d, 1.0)) for d, m in zip(depths, masks, strict=True)]
    colors = [torch.ones(SIZE, SIZE, 3) * torch.tensor([0.2, 0.5, 0.8]) for _ in cams]
    mesh = fuse_depth_maps(noisy, cams, masks=masks, colors=colors, depth_trunc=4.0, voxel_size=VOXEL)
    u = torch.rand(6000, generator=torch.Generator().manual_seed(1), dtype=torch.float64) * 2 * math.pi
    w = torch.rand(6000, generator=torch.Generator().manual_seed(2), dtype=torch.float64) * 2 * math.pi
    pts = torch.stack(
        [(R + r * torch.cos(w)) * torch.cos(u), (R + r * torch.cos(w)) * torch.sin(u), r * torch.sin(w)], -1
    )
    acc, comp = _chamfer(mesh, lambda p: torus_sdf(p, R, r), pts)
    print(f"torus: accuracy {acc:.4g}, completeness {comp:.4g}, voxel {VOXEL}")
    assert acc + comp < VOXEL
    assert torch.allclose(mesh.colors, torch.tensor([0.2, 0.5, 0.8]).expand_as(mesh.colors), atol=1e-4)


def test_keep_largest_component_and_errors():
    a = TriMesh(torch.rand(3, 3), torch.tensor([[0, 1, 2]]), None)
    big_v = torch.rand(4, 3) + 5
    both = TriMesh(torch.cat([a.vertices, big_v]), torch.tensor([[0, 1, 2], [3, 4, 5], [3, 5, 6]]), None)
    kept = keep_largest_component(both)
    assert kept.faces.shape == (2, 3) and torch.equal(kept.vertices, big_v)
    cams = orbit_cameras(2, 2.5, 16, 16)
    with pytest.raises(ValueError, match="no valid depth"):
        fuse_depth_maps([torch.zeros(16, 16)] * 2, cams)
    with pytest.raises(ValueError, match=r"\[H,W\]"):
        fuse_depth_maps([torch.ones(8, 8)] * 2, cams)
    with pytest.raises(ValueError, match="one camera per depth"):
        fuse_depth_maps([torch.ones(16, 16)], cams)
    vol = TSDFVolume([-1, -1, -1], [1, 1, 1], 0.1)
    with pytest.raises(RuntimeError, match="zero crossing"):
        vol.extract_mesh()


def test_open3d_agrees_with_torch():
    pytest.importorskip("open3d")
    r = 0.5
    cams = orbit_cameras(24, 2.5, SIZE, SIZE)
    depths = [sphere_depth(c, r) for c in cams]
    kw = dict(depth_trunc=4.0, voxel_size=VOXEL, bounds=([-0.7] * 3, [0.7] * 3))
    m_t = fuse_depth_maps(depths, cams, **kw)
    m_o = fuse_depth_maps(depths, cams, backend="open3d", **kw)
    acc_o, comp_o = _chamfer(m_o, lambda p: p.norm(dim=-1) - r, _sphere_samples(r))
    print(f"open3d sphere: accuracy {acc_o:.4g}, completeness {comp_o:.4g}")
    assert acc_o + comp_o < VOXEL
    from scipy.spatial import cKDTree

    d, _ = cKDTree(m_t.vertices.double().numpy()).query(m_o.vertices.double().numpy())
    assert float(d.mean()) < 0.5 * VOXEL, f"open3d vs torch mean vertex distance {d.mean():.3g}"


@pytest.mark.cuda
def test_cuda_tsdf_matches_cpu():
    r = 0.5
    cams = orbit_cameras(24, 2.5, 128, 128)
    depths = [sphere_depth(c, r) for c in cams]
    kw = dict(depth_trunc=4.0, voxel_size=0.015, bounds=([-0.7] * 3, [0.7] * 3))
    m_c = fuse_depth_maps(depths, cams, **kw)
    m_g = fuse_depth_maps([d.cuda() for d in depths], cams, **kw)
    assert m_g.vertices.is_cuda
    acc, comp = _chamfer(
        TriMesh(m_g.vertices.cpu(), m_g.faces.cpu(), None), lambda p: p.norm(dim=-1) - r, _sphere_samples(r)
    )
    assert acc + comp < 0.015
    assert abs(m_c.faces.shape[0] - m_g.faces.shape[0]) <= 0.001 * m_c.faces.shape[0]
