"""Per-vertex material baking (from views, from points) and PLY I/O with vertex attributes."""

from __future__ import annotations

import pytest
import torch
from _mesh_factories import orbit_cameras, sphere_depth

from irgspp.mesh import bake_from_points, bake_from_views, load_mesh_ply, save_mesh_ply, vertex_normals

trimesh = pytest.importorskip("trimesh")


def _sphere(subdiv=3, r=0.5):
    m = trimesh.creation.icosphere(subdivisions=subdiv, radius=r)
    return torch.tensor(m.vertices, dtype=torch.float32), torch.tensor(m.faces, dtype=torch.int64)


def _material(p: torch.Tensor) -> torch.Tensor:
    """A smooth analytic material field [.., 5]: albedo(3), roughness, metallic."""
    return torch.stack(
        [
            0.5 + 0.4 * p[..., 0],
            0.5 + 0.4 * p[..., 1],
            0.5 + 0.4 * p[..., 2],
            0.3 + 0.2 * p[..., 2],
            (p[..., 0] > 0).float(),
        ],
        -1,
    )


def test_bake_from_views_recovers_analytic_field():
    r = 0.5
    v, f = _sphere(3, r)
    cams = orbit_cameras(16, 2.5, 96, 96)
    depths, maps = [], []
    for c in cams:
        d = sphere_depth(c, r)
        o, dirs, scale = c.generate_rays(return_depth_scale=True)
        p = o + dirs * (d / scale)[..., None]
        maps.append(torch.where((d > 0)[..., None], _material(p), torch.zeros(96, 96, 5)))
        depths.append(d)
    n = vertex_normals(v, f)
    attrs, w = bake_from_views(v * 0.999, n, cams, maps, depths)  # slightly inside: visibility tolerance
    assert bool((w > 0).all()), "every vertex of a sphere seen from 16 views should be covered"
    truth = _material(v)
    err = (attrs - truth).abs()
    # Smooth channels to about the pixel footprint (~0.02 world units x 0.4 slope); metallic is a
    # step, so only the bulk must match.
    assert err[:, :4].max().item() < 0.03
    assert (err[:, 4] < 0.5).double().mean().item() > 0.97
    # An occluded vertex (inside the sphere) is never "visible".
    _, w_in = bake_from_views(torch.zeros(1, 3), None, cams, maps, depths, fill_unseen=False)
    assert float(w_in[0]) == 0.0


def test_bake_from_points_knn():
    v, _ = _sphere(2)
    g = torch.Generator().manual_seed(0)
    pts = torch.nn.functional.normalize(torch.randn(5000, 3, generator=g), dim=-1) * 0.5
    vals = _material(pts)
    out = bake_from_points(v, pts, vals, k=8)
    assert out.shape == (v.shape[0], 5)
    assert (out[:, :4] - _material(v)[:, :4]).abs().max().item() < 0.03
    # A single point: every vertex takes its value.
    one = bake_from_points(v, pts[:1], vals[:1], k=8)
    assert torch.allclose(one, vals[:1].expand_as(one))
    with pytest.raises(ValueError, match="attrs"):
        bake_from_points(v, pts, vals[:10])


def test_ply_roundtrip_and_trimesh(tmp_path):
    v, f = _sphere(2)
    n = vertex_normals(v, f)
    # Area weighting on a coarse icosphere tilts normals by up to ~0.03.
    assert torch.allclose(n, torch.nn.functional.normalize(v, dim=-1), atol=5e-2)
    mat = _material(v).clamp(0, 1)
    path = str(tmp_path / "sub" / "mesh.ply")
    save_mesh_ply(path, v, f, normals=n, albedo=mat[:, :3], roughness=mat[:, 3], metallic=mat[:, 4:5])
    back = load_mesh_ply(path)
    assert torch.equal(back["vertices"], v) and torch.equal(back["faces"], f)
    assert torch.equal(back["albedo"], mat[:, :3]) and torch.equal(back["roughness"], mat[:, 3])
    assert torch.equal(back["metallic"], mat[:, 4]) and torch.allclose(back["normals"], n)
    tm = trimesh.load(path, process=False)
    assert tm.vertices.shape == (v.shape[0], 3) and tm.faces.shape == (f.shape[0], 3)
    assert tm.visual.vertex_colors.shape[0] == v.shape[0]
    assert not any(p.name.endswith(".tmp") or ".tmp" in p.name for p in (tmp_path / "sub").iterdir())
    with pytest.raises(ValueError, match="albedo"):
        save_mesh_ply(path, v, f, albedo=mat[:10, :3])
    with pytest.raises(FileNotFoundError):
        load_mesh_ply(str(tmp_path / "missing.ply"))
