"""Mesh extraction and per-vertex materials.

``tsdf``: TSDF fusion of per-view depth maps + marching cubes (torch dense grid on GPU/CPU, or
Open3D). ``bake``: per-vertex albedo / roughness / metallic / normal from rasterized material maps
or from the Gaussians, and PLY I/O with those vertex attributes.
"""

from .bake import bake_from_points, bake_from_views, load_mesh_ply, save_mesh_ply, vertex_normals
from .tsdf import (
    SDF_TRUNC_VOXELS,
    VOXELS_PER_DEPTH_TRUNC,
    TriMesh,
    TSDFVolume,
    fuse_depth_maps,
    keep_largest_component,
    recipe_voxel_size,
)

__all__ = [
    "SDF_TRUNC_VOXELS",
    "VOXELS_PER_DEPTH_TRUNC",
    "TriMesh",
    "TSDFVolume",
    "bake_from_points",
    "bake_from_views",
    "fuse_depth_maps",
    "keep_largest_component",
    "load_mesh_ply",
    "recipe_voxel_size",
    "save_mesh_ply",
    "vertex_normals",
]
