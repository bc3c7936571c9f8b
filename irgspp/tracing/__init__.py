"""Ray tracing: triangle meshes (``mesh``: CUDA BVH | native CPU BVH | Embree | torch reference)."""

from .mesh import BACKENDS, MeshHits, MeshTracer, intersect_reference, occluded_reference

__all__ = ["BACKENDS", "MeshHits", "MeshTracer", "intersect_reference", "occluded_reference"]
