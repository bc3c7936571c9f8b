"""Open3D TSDF backend (``open3d==0.19.0``, optional): ``UniformTSDFVolume`` + its marching cubes.

Open3D 0.20.0's ``ScalableTSDFVolume`` returns empty meshes; the uniform volume is used here and
pinned to 0.19. Open3D's pixel centres sit at integer coordinates while ours sit at i + 0.5, so
the principal point is shifted by half a pixel.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from .tsdf import TriMesh, _check_view, keep_largest_component


def _o3d():
    try:
        import open3d as o3d
    except ImportError as e:
        raise ImportError(
            "the 'open3d' TSDF backend needs open3d==0.19.0 (pip install open3d==0.19.0); "
            "or use backend='torch'"
        ) from e
    return o3d


def fuse_open3d(
    depths, cameras, masks, colors, depth_trunc, voxel_size, sdf_trunc, bounds, keep_largest
) -> TriMesh:
    """See ``fuse_depth_maps``; the grid is the cube of side max(bounds extent) at bounds[0]."""
    o3d = _o3d()
    lo = torch.as_tensor(bounds[0], dtype=torch.float64).cpu()
    hi = torch.as_tensor(bounds[1], dtype=torch.float64).cpu()
    length = float((hi - lo).max())
    res = max(2, math.ceil(length / voxel_size))
    color_type = (
        o3d.pipelines.integration.TSDFVolumeColorType.RGB8
        if colors is not None
        else o3d.pipelines.integration.TSDFVolumeColorType.NoColor
    )
    vol = o3d.pipelines.integration.UniformTSDFVolume(
        length=res * voxel_size, resolution=res, sdf_trunc=sdf_trunc, color_type=color_type, origin=lo.numpy()
    )
    for i, cam in enumerate(cameras):
        d, m, c = _check_view(
            depths[i], cam, None if masks is None else masks[i], None if colors is None else colors[i]
        )
        d = d.detach().float().cpu()
        ok = torch.isfinite(d) & (d > 0)
        if m is not None:
            ok &= m.cpu()
        d = torch.where(ok, d, torch.zeros_like(d)).numpy()
        H, W = cam.height, cam.width
        rgb = (
            np.zeros((H, W, 3), np.uint8) if c is None else (c.cpu().clamp(0, 1) * 255).round().byte().numpy()
        )
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(rgb)),
            o3d.geometry.Image(np.ascontiguousarray(d.astype(np.float32))),
            depth_scale=1.0,
            depth_trunc=float(depth_trunc),
            convert_rgb_to_intensity=False,
        )
        K = cam.K.double().cpu()
        intr = o3d.camera.PinholeCameraIntrinsic(
            W, H, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]) - 0.5, float(K[1, 2]) - 0.5
        )
        vol.integrate(rgbd, intr, cam.world_to_cam.double().cpu().numpy())
    mesh = vol.extract_triangle_mesh()
    verts = torch.from_numpy(np.asarray(mesh.vertices, dtype=np.float32))
    faces = torch.from_numpy(np.asarray(mesh.triangles, dtype=np.int64))
    if faces.shape[0] == 0:
        raise RuntimeError(
            "Open3D TSDF extraction returned an empty mesh (check depth units, depth_trunc, bounds)"
        )
    cols = torch.from_numpy(np.asarray(mesh.vertex_colors, dtype=np.float32)) if colors is not None else None
    out = TriMesh(verts, faces, cols)
    if keep_largest:
        out = keep_largest_component(out)
    dev = depths[0].device
    return TriMesh(
        out.vertices.to(dev), out.faces.to(dev), None if out.colors is None else out.colors.to(dev)
    )
