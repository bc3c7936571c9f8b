"""Ray tracing of triangle meshes: closest hit and any-hit (occlusion) queries.

One API, four backends:

- ``"cuda"``: our LBVH (Karras 2012) built on the GPU, traversed one ray per thread
  (csrc/include/irgspp/bvh.h, watertight test of Woop et al. 2013 in raytri.h). With
  ``build="sah"`` the tree's topology comes from a binned-SAH build on the CPU
  (irgspp/sah_build.h) instead; node boxes are filled on the tracer's device either way.
- ``"cpu"``: the same BVH and the same traversal code compiled for the host (OpenMP).
- ``"embree"``: Intel Embree through embreex (robust mode), rays split over a thread pool
  (embreex releases the GIL inside a query).
- ``"torch"``: brute force over all triangles (chunked), the test oracle; fp64 capable.

``"auto"`` picks the native BVH for GPU tensors, else Embree when importable, else the native CPU
BVH, else torch. Barycentrics are Embree's (u, v): weights of a face's 2nd and 3rd vertex. A ray
is ``origin + t * dir`` (``dir`` need not be unit; t is in its units) and hits at t in
[t_min, t_max] count. Rays with a NaN / infinite component or a zero direction hit nothing.

A fused CUDA kernel (the relighting renderer) traces with ``closest_hit`` / ``any_hit`` from
``irgspp/bvh.h`` on the arrays of ``MeshTracer.bvh_arrays()``.
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

import torch
from torch import Tensor

from .._native import has_native, native_op

__all__ = ["MeshTracer", "MeshHits", "intersect_reference", "occluded_reference", "BACKENDS"]

BACKENDS = ("auto", "cuda", "cpu", "embree", "torch")
# Tree builds of the native backends: "lbvh" (Morton order, on the tracer's device, 0.7 ms at 1M
# triangles on an H100) or "sah" (binned surface-area heuristic on the CPU threads, ~0.5 s at 1M on
# 16 cores: for meshes traced many times). H100, 1M-triangle torus, 4M incoherent rays: closest hit
# 759 -> 965 M rays/s, any hit 1.18 -> 1.56 G (benchmarks/results/logs/h100_2026-12-14_*).
BUILDS = ("lbvh", "sah")
# Traversal widths of the native backends (MeshTracer docstring). Width 4 on the SAH tree, same
# H100 run: closest hit 965 -> 1049 M rays/s, any hit 1.56 -> 1.36 G, primary closest 1.90 -> 2.29 G;
# on CPU cores it is 10-15% slower than width 2. Width 8: the compressed eight-wide tree of
# irgspp/bvh8q.h (96-byte nodes, 8-bit child boxes); same hits; slower on the H100 (SAH tree, 1M
# triangles, commit 52d4eb6): closest hit 712 M rays/s vs 955 (width 2) and 1114 (width 4), with
# its children sorted by distance at every visit. Its traversal now orders them by the ray's
# octant and pushes one stack entry per visit (irgspp/bvh_wide.h): not yet measured on a GPU
# (2 CPU cores: the same speed as before, 437 vs 441 ms for 200k rays on 200k triangles).
WIDTHS = (2, 4, 8)
# Query schedules of the native backends (MeshTracer docstring) and their codes in the ops.
SCHEDULES = {"grid": 0, "persistent": 1, "persistent-batch": 2}
# Relative costs of one node visit (two slab tests) and one ray-triangle test in sah_cost().
SAH_COST_NODE = 1.0
SAH_COST_TRIANGLE = 1.0

# Subtrees of at most this many triangles become one leaf (tested with contiguous loads). The
# build takes it as a parameter (1..8, MESHBVH_MAX_LEAF_LIMIT in bvh.h) so benchmarks can sweep it.
DEFAULT_MAX_LEAF = 4
# Brute-force reference: rays x triangles handled per chunk (memory ~ 30 values per pair).
_REFERENCE_PAIRS_PER_CHUNK = 1 << 22
# Embree: rays per task of the thread pool (large enough to amortise the Python call).
_EMBREE_CHUNK = 1 << 15
# Embree's rays carry float32 tfar; it treats 1e37 as "infinite" (embreex's own default).
_EMBREE_TFAR_INF = 1e37


class MeshHits(NamedTuple):
    """Closest hits of R rays.

    t: [R] float32, +inf on a miss. face: [R] int64 face index, -1 on a miss.
    bary: [R,2] float32 weights (b1, b2) of the face's 2nd and 3rd vertex (0 on a miss).
    attrs: [R,A] interpolated vertex attributes (0 on a miss), or None without ``vertex_attrs``.
    normal: [R,3] unit geometric normal of the hit face, oriented by its winding
        (cross(v1 - v0, v2 - v0)), 0 on a miss.
    """

    t: Tensor
    face: Tensor
    bary: Tensor
    attrs: Tensor | None
    normal: Tensor


# ----------------------------------------------------------------------------------------------
# validation


def _check_mesh(vertices, faces) -> tuple[Tensor, Tensor]:
    if not isinstance(vertices, Tensor) or not vertices.is_floating_point():
        raise TypeError(f"vertices must be a floating-point tensor [V,3], got {_describe(vertices)}")
    if vertices.dim() != 2 or vertices.shape[1] != 3:
        raise ValueError(f"vertices must have shape [V,3], got {list(vertices.shape)}")
    if not isinstance(faces, Tensor) or faces.is_floating_point() or faces.dtype == torch.bool:
        raise TypeError(f"faces must be an integer tensor [F,3], got {_describe(faces)}")
    if faces.dim() != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must have shape [F,3], got {list(faces.shape)}")
    if faces.shape[0] == 0 or vertices.shape[0] == 0:
        raise ValueError(
            f"empty mesh: got {vertices.shape[0]} vertices and {faces.shape[0]} faces; "
            "a tracer needs >= 1 face"
        )
    if faces.shape[0] >= 2**31 - 1:
        raise ValueError(f"faces: at most 2^31 - 2 faces are supported, got {faces.shape[0]}")
    if faces.device != vertices.device:
        raise ValueError(
            f"vertices and faces must be on one device, got {vertices.device} and {faces.device}"
        )
    bad = ~torch.isfinite(vertices).all(dim=1)
    if bool(bad.any()):
        idx = torch.nonzero(bad).flatten()[:5].tolist()
        raise ValueError(f"vertices must be finite; {int(bad.sum())} contain NaN or inf (first: {idx})")
    lo, hi = int(faces.min()), int(faces.max())
    if lo < 0 or hi >= vertices.shape[0]:
        raise ValueError(
            f"faces index vertices out of range: indices span [{lo}, {hi}], "
            f"valid is [0, {vertices.shape[0] - 1}]"
        )
    return vertices, faces


def _check_rays(origins, dirs, t_min, t_max, device: torch.device) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    for name, x in (("origins", origins), ("dirs", dirs)):
        if not isinstance(x, Tensor) or not x.is_floating_point():
            raise TypeError(f"{name} must be a floating-point tensor [R,3], got {_describe(x)}")
        if x.dim() != 2 or x.shape[1] != 3:
            raise ValueError(f"{name} must have shape [R,3], got {list(x.shape)}")
        if x.device != device:
            raise ValueError(f"{name} must be on the mesh's device {device}, got {x.device}")
    if origins.shape != dirs.shape:
        raise ValueError(
            f"origins {list(origins.shape)} and dirs {list(dirs.shape)} must have one shape [R,3]"
        )
    r = origins.shape[0]
    out = []
    for name, t in (("t_min", t_min), ("t_max", t_max)):
        if isinstance(t, Tensor):
            if t.dim() > 1 or (t.dim() == 1 and t.shape[0] not in (1, r)):
                raise ValueError(
                    f"{name} must be a number, a [1] or an [R] = [{r}] tensor, got {list(t.shape)}"
                )
            if t.device != device:
                raise ValueError(f"{name} must be on the mesh's device {device}, got {t.device}")
            t = t.reshape(-1).to(torch.float32)
        elif isinstance(t, (int, float)) and not isinstance(t, bool):
            t = torch.full((1,), float(t), dtype=torch.float32, device=device)
        else:
            raise TypeError(f"{name} must be a number or a tensor, got {type(t).__name__}")
        out.append(t)
    return origins, dirs, out[0], out[1]


def _describe(x) -> str:
    if isinstance(x, Tensor):
        return f"tensor {x.dtype} {list(x.shape)}"
    return type(x).__name__


# ----------------------------------------------------------------------------------------------
# brute-force reference


def intersect_reference(
    vertices: Tensor, faces: Tensor, origins: Tensor, dirs: Tensor, t_min=0.0, t_max=math.inf
) -> tuple[Tensor, Tensor, Tensor]:
    """Closest hits by testing every ray against every triangle (Möller–Trumbore), chunked.

    vertices [V,3], faces [F,3] int, origins / dirs [R,3], t_min / t_max numbers or [R]; computes in
    the dtype of ``vertices`` (use float64 as the oracle). Edges and vertices count as inside.
    Returns (t [R] (+inf on miss), face [R] int64 (-1), bary [R,2]) in that dtype.
    """
    vertices, faces = _check_mesh(vertices, faces)
    dev, dt = vertices.device, vertices.dtype
    origins, dirs, tmin, tmax = _check_rays(origins, dirs, t_min, t_max, dev)
    r = origins.shape[0]
    tri = vertices[faces.long()]  # [F,3,3]
    p0, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    tmin = tmin.to(dt).expand(r)
    tmax = tmax.to(dt).expand(r)
    t_out = torch.full((r,), math.inf, dtype=dt, device=dev)
    f_out = torch.full((r,), -1, dtype=torch.int64, device=dev)
    b_out = torch.zeros((r, 2), dtype=dt, device=dev)
    step = max(1, _REFERENCE_PAIRS_PER_CHUNK // faces.shape[0])
    for s in range(0, r, step):
        o = origins[s : s + step].to(dt)[:, None]
        d = dirs[s : s + step].to(dt)[:, None]
        pv = torch.linalg.cross(d.expand(-1, e2.shape[0], -1), e2[None].expand(o.shape[0], -1, -1))
        det = (e1[None] * pv).sum(-1)
        ok_det = det != 0
        inv = 1.0 / torch.where(ok_det, det, torch.ones_like(det))
        tv = o - p0[None]
        u = (tv * pv).sum(-1) * inv
        qv = torch.linalg.cross(tv, e1[None].expand_as(tv))
        v = (d * qv).sum(-1) * inv
        t = (e2[None] * qv).sum(-1) * inv
        ok = ok_det & (u >= 0) & (v >= 0) & (u + v <= 1)
        ok &= (t >= tmin[s : s + step, None]) & (t <= tmax[s : s + step, None])
        t = torch.where(ok, t, torch.full_like(t, math.inf))
        best, idx = t.min(dim=1)
        hit = torch.isfinite(best)
        t_out[s : s + step] = best
        f_out[s : s + step] = torch.where(hit, idx, torch.full_like(idx, -1))
        bu = u.gather(1, idx[:, None])[:, 0]
        bv = v.gather(1, idx[:, None])[:, 0]
        b_out[s : s + step] = torch.where(
            hit[:, None], torch.stack([bu, bv], -1), torch.zeros_like(b_out[s : s + step])
        )
    return t_out, f_out, b_out


def occluded_reference(
    vertices: Tensor, faces: Tensor, origins: Tensor, dirs: Tensor, t_min=0.0, t_max=math.inf
):
    """Any hit with t in [t_min, t_max], by brute force: bool [R] (see ``intersect_reference``)."""
    return intersect_reference(vertices, faces, origins, dirs, t_min, t_max)[1] >= 0


# ----------------------------------------------------------------------------------------------
# the tracer


def _embree_available() -> bool:
    try:
        import embreex.rtcore_scene  # noqa: F401
    except ImportError:
        return False
    return True


class MeshTracer:
    """Closest-hit and any-hit ray queries against a triangle mesh.

    vertices: [V,3] float (finite), faces: [F,3] integer indices in [0, V), F >= 1, on one device.
    backend: "auto" | "cuda" | "cpu" | "embree" | "torch" (module docstring). "cuda" needs tensors
        on a GPU; "cpu" and "embree" need CPU tensors; "torch" runs on either (in the vertices'
        dtype).
    vertex_attrs: optional [V,A] float attributes interpolated at hits (albedo, roughness, ...).
    max_leaf: BVH leaf size (1..8) of the native backends.
    num_threads: Embree worker threads (default: all cores).
    build: "lbvh" | "sah", how the native backends build their tree (BUILDS above); refit keeps
        the topology either way.
    width: 2 | 4 | 8, the native backends' traversal: the binary tree, that tree collapsed to
        four children per node (irgspp/bvh4.h), or to eight per node with 8-bit quantised child
        boxes (irgspp/bvh8q.h); both collapses are built on the CPU from the binary nodes; same hits.
        ``bvh_arrays()`` (the fused kernels' input) is the binary tree either way.
    schedule: "auto" | "grid" | "persistent" | "persistent-batch", how the native backends run
        the queries of ``intersect`` / ``occluded``: one thread per ray, or persistent lanes that
        each take a strided share of the rays and start the next one as soon as one ends
        (irgspp/bvh_lanes.h: on the GPU a warp's finished lanes then work on instead of waiting
        for its slowest ray). Same results bit for bit; widths 2 and 4 only. "persistent-batch":
        the idle lanes of a warp start their next rays only together, once half of the warp is
        idle (the set-up then runs for many lanes at once; on the CPU the same as "persistent").
        "auto" (default): ``intersect`` of incoherent rays runs "persistent-batch" on the CUDA
        backend at widths 2 and 4; ``intersect(..., coherent=True)`` (camera rays), ``occluded``
        and everything on the CPU run "grid" (``intersect_schedule``, ``coherent_schedule``,
        ``occluded_schedule`` say which). On one GPU in one call (1M-triangle torus, 4M incoherent
        rays; H100, benchmarks/results/logs/h100_2026-12-25_s27_gpu_ab.log, ..._mesh_any.log, and
        H200, ..._h200_2026-12-25_s28_ab1.log), closest hit: SAH binary grid 950-954 M rays/s,
        persistent 1015-1020 M, persistent-batch 1199-1215 M; four-wide 1074-1077 / 1015-1019 /
        1161-1190 M; LBVH binary 753-758 / - / 922-936 M; any hit, where a ray ends at its first
        hit and the warps diverge less: binary 1527 / 1103 / 1316 M, four-wide 1409-1415 / 873 /
        980 M, LBVH 1167-1185 / - / 999 M: the lanes lose there, and on 1M coherent camera rays
        (800-pixel-wide pinhole view, H200 s28) too: binary 1903 (grid) vs 1656 M (batched),
        four-wide 2174 vs 1676 M, where a warp's rays take nearly the same path. CPU cores, which
        have no lanes to keep busy, gain nothing from the lanes (they are there so that the CPU
        tests run the GPU's loop), so the CPU backend keeps "grid".
    """

    def __init__(
        self,
        vertices: Tensor,
        faces: Tensor,
        backend: str = "auto",
        vertex_attrs: Tensor | None = None,
        max_leaf: int = DEFAULT_MAX_LEAF,
        num_threads: int | None = None,
        build: str = "lbvh",
        width: int = 2,
        schedule: str = "auto",
    ) -> None:
        vertices, faces = _check_mesh(vertices, faces)
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        if isinstance(max_leaf, bool) or not isinstance(max_leaf, int) or not 1 <= max_leaf <= 8:
            raise ValueError(f"max_leaf must be an int in [1, 8], got {max_leaf!r}")
        if build not in BUILDS:
            raise ValueError(f"build must be one of {BUILDS}, got {build!r}")
        if width not in WIDTHS or isinstance(width, bool):
            raise ValueError(f"width must be one of {WIDTHS}, got {width!r}")
        if schedule != "auto" and schedule not in SCHEDULES:
            raise ValueError(f"schedule must be 'auto' or one of {tuple(SCHEDULES)}, got {schedule!r}")
        if schedule not in ("auto", "grid") and width == 8:
            raise ValueError(f"schedule {schedule!r} supports width 2 and 4, not 8")
        self.device = vertices.device
        on_cpu = self.device.type == "cpu"
        if backend == "auto":
            if not on_cpu:
                backend = "cuda"
            elif _embree_available():
                backend = "embree"
            elif has_native("meshbvh_build"):
                backend = "cpu"
            else:
                backend = "torch"
        if backend == "cuda" and on_cpu:
            raise ValueError("backend 'cuda' needs vertices and faces on a GPU; got CPU tensors (use 'cpu')")
        if backend in ("cpu", "embree") and not on_cpu:
            raise ValueError(
                f"backend {backend!r} needs CPU tensors, got {self.device}; move them with .cpu()"
            )
        if backend == "embree" and not _embree_available():
            raise RuntimeError("backend 'embree' needs the embreex package: pip install embreex")
        self.backend = backend
        self.build = build
        self.width = width
        # The schedule each query runs: "auto" takes the batched lanes for incoherent closest-hit
        # queries on the GPU and the grid for coherent (camera) rays and any-hit queries (the
        # docstring's measurements).
        self.schedule = schedule
        lanes_pay = backend == "cuda" and width in (2, 4)
        self.intersect_schedule = (
            ("persistent-batch" if lanes_pay else "grid") if schedule == "auto" else schedule
        )
        self.coherent_schedule = self.occluded_schedule = "grid" if schedule == "auto" else schedule
        self.max_leaf = max_leaf
        self.num_threads = num_threads or os.cpu_count() or 1
        self.faces = faces.to(torch.int64)
        self._faces32 = faces.to(torch.int32).contiguous()
        self.vertex_attrs = None
        self._build(vertices)
        if vertex_attrs is not None:
            self.set_vertex_attrs(vertex_attrs)

    # ---- construction ---------------------------------------------------------------------

    def _build(self, vertices: Tensor) -> None:
        self.vertices = vertices
        self._ray_bounds = None  # the vertices' box for ray_order's keys (made on first use)
        self._topology = None
        if self.backend in ("cuda", "cpu"):
            v32 = vertices.to(torch.float32).contiguous()
            if self.build == "sah":
                topo = native_op("meshbvh_sah_topology", torch.device("cpu"))(v32.cpu(), self._faces32.cpu())
                order, parents, children = (t.to(self.device) for t in topo)
                refit = native_op("meshbvh_refit", self.device)
                self._nodes, self._tris = refit(v32, self._faces32, order, parents, children, self.max_leaf)
            else:
                op = native_op("meshbvh_build", self.device)
                nodes, tris, order, parents, children = op(v32, self._faces32, self.max_leaf)
                self._nodes, self._tris = nodes, tris
            self._topology = (order, parents, children)
            self._collapse()
        elif self.backend == "embree":
            self._build_embree(vertices)

    def _collapse(self) -> None:
        """The nodes the queries traverse: the binary tree, or its four- or eight-wide collapse."""
        if self.width in (4, 8):
            name = "meshbvh_collapse4" if self.width == 4 else "meshbvh_collapse8q"
            op = native_op(name, torch.device("cpu"))
            self._query_nodes = op(self._nodes.cpu()).to(self.device)
        else:
            self._query_nodes = self._nodes

    def _build_embree(self, vertices: Tensor) -> None:
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        # Robust mode: Embree's watertight intersection (no leaks through shared edges).
        self._scene = rtcore_scene.EmbreeScene(robust=True)
        self._embree_mesh = TriangleMesh(
            self._scene,
            vertices.detach().to(torch.float32).contiguous().numpy(),
            self._faces32.numpy(),
        )
        # The first query commits the scene; do it here so pool threads never race on it.
        import numpy as np

        z = np.zeros((1, 3), np.float32)
        self._scene.run(z, np.array([[0, 0, 1]], np.float32), query="OCCLUDED")

    def refit(self, vertices: Tensor) -> None:
        """Move the vertices (same V, same faces): native backends keep the BVH topology and
        recompute boxes (quality degrades for large motions: rebuild with a new MeshTracer);
        Embree rebuilds. vertices: [V,3] float, finite, on the tracer's device."""
        vertices, _ = _check_mesh(vertices, self.faces)
        if vertices.shape != self.vertices.shape:
            raise ValueError(
                f"refit: vertices must keep shape {list(self.vertices.shape)}, got {list(vertices.shape)}"
            )
        if vertices.device != self.device:
            raise ValueError(f"refit: vertices must be on {self.device}, got {vertices.device}")
        if self.backend in ("cuda", "cpu"):
            op = native_op("meshbvh_refit", self.device)
            order, parents, children = self._topology
            v32 = vertices.to(torch.float32).contiguous()
            self._nodes, self._tris = op(v32, self._faces32, order, parents, children, self.max_leaf)
            self._collapse()
            self.vertices = vertices
            self._ray_bounds = None
        else:
            self._build(vertices)

    def set_vertex_attrs(self, vertex_attrs: Tensor | None) -> None:
        """vertex_attrs: [V,A] float on the tracer's device, or None."""
        if vertex_attrs is not None:
            if not isinstance(vertex_attrs, Tensor) or not vertex_attrs.is_floating_point():
                raise TypeError(
                    f"vertex_attrs must be a floating-point tensor [V,A], got {_describe(vertex_attrs)}"
                )
            nv = self.vertices.shape[0]
            if vertex_attrs.dim() != 2 or vertex_attrs.shape[0] != nv:
                raise ValueError(
                    f"vertex_attrs must have shape [V,A] = [{nv},A], got {list(vertex_attrs.shape)}"
                )
            if vertex_attrs.device != self.device:
                raise ValueError(f"vertex_attrs must be on {self.device}, got {vertex_attrs.device}")
        self.vertex_attrs = vertex_attrs

    def bvh_arrays(self) -> tuple[Tensor, Tensor]:
        """The native BVH for fused kernels: (nodes [M,16] int32, tris [F,12] int32) on the
        tracer's device, bit-cast float/int fields in the layout of csrc/include/irgspp/bvh.h.
        A kernel wraps them as ``MeshBvhView{(const BvhF4*)nodes, (const BvhF4*)tris, M, F}`` and
        calls ``closest_hit`` / ``any_hit``. Only for the "cuda" and "cpu" backends."""
        if self.backend not in ("cuda", "cpu"):
            raise RuntimeError(
                f"bvh_arrays: backend {self.backend!r} has no native BVH (use 'cuda' or 'cpu')"
            )
        return self._nodes, self._tris

    def query_arrays(self) -> tuple[Tensor, Tensor]:
        """(nodes, tris) that ``intersect`` / ``occluded`` traverse: nodes [M,16] (width 2),
        [M4,32] (width 4, irgspp/bvh4.h) or [M8,24] (width 8, irgspp/bvh8q.h), all accepted by the
        ``meshbvh_intersect`` / ``meshbvh_occluded`` ops. Only for the "cuda" and "cpu" backends."""
        self.bvh_arrays()  # raises for other backends
        return self._query_nodes, self._tris

    def sah_cost(self) -> float:
        """Surface-area cost of the native tree: the expected number of node visits
        (SAH_COST_NODE each) and triangle tests (SAH_COST_TRIANGLE each) of a ray that enters the
        root box uniformly at random, sum over nodes of area(node) / area(root) x cost. Lower is a
        better tree; it ranks builds of one mesh (ray distributions decide the actual speed)."""
        nodes, _ = self.bvh_arrays()
        f = nodes[:, :12].view(torch.float32).double()  # n0, n1, n2 = boxes of both children
        ints = nodes[:, 12:]
        counts = ints[:, 2:4]
        # [M,2,3] lo / hi of the left and right child (n0 = L x,y; n1 = R x,y; n2 = L z, R z)
        lo = f[:, [[0, 2, 8], [4, 6, 10]]]
        hi = f[:, [[1, 3, 9], [5, 7, 11]]]
        ext = (hi - lo).clamp(min=0)  # [M,2,3]
        area = ext[..., 0] * ext[..., 1] + ext[..., 1] * ext[..., 2] + ext[..., 2] * ext[..., 0]
        root_lo, root_hi = lo[0].amin(0), hi[0].amax(0)
        e = (root_hi - root_lo).clamp(min=0)
        root_area = float(e[0] * e[1] + e[1] * e[2] + e[2] * e[0])
        if not root_area > 0:
            return float("nan")
        leaf = counts > 0
        node_cost = torch.full_like(area, SAH_COST_NODE)
        per_child = torch.where(leaf, counts.double() * SAH_COST_TRIANGLE, node_cost)
        return SAH_COST_NODE + float((area * per_child).sum()) / root_area

    # ---- queries --------------------------------------------------------------------------

    def ray_order(self, origins: Tensor, dirs: Tensor, t_min=0.0, t_max=math.inf) -> Tensor:
        """A permutation (int64 [R]) that groups similar rays: by direction octant, then by the
        origin's 27-bit Morton code in the mesh's bounding box; rays with an empty t range (or
        non-finite values) last (native op ``meshbvh_ray_order``: one key kernel and a stable
        radix sort). What ``intersect`` / ``occluded`` trace in with ``sort_rays=True``."""
        origins, dirs, tmin, tmax = _check_rays(origins, dirs, t_min, t_max, self.device)
        if self.backend not in ("cuda", "cpu"):
            raise ValueError(f"ray_order needs a native backend ('cuda' or 'cpu'), not {self.backend!r}")
        return self._ray_order(origins, dirs, tmin, tmax)

    def _ray_order(self, origins: Tensor, dirs: Tensor, tmin: Tensor, tmax: Tensor) -> Tensor:
        if self._ray_bounds is None:
            v = self.vertices.detach().to(torch.float32)
            self._ray_bounds = torch.cat([v.amin(0), v.amax(0)]).contiguous()
        op = native_op("meshbvh_ray_order", self.device)
        return op(_f32(origins), _f32(dirs), tmin, tmax, self._ray_bounds)

    def intersect(
        self,
        origins: Tensor,
        dirs: Tensor,
        t_min=0.0,
        t_max=math.inf,
        coherent: bool = False,
        sort_rays: bool = False,
    ) -> MeshHits:
        """Closest hit of each ray with t in [t_min, t_max].

        origins, dirs: [R,3] float on the tracer's device; t_min, t_max: numbers or [R] tensors;
        coherent: a hint that neighbouring rays take nearly the same path (a camera's rays in
        pixel order), under which schedule "auto" runs the grid launch (``coherent_schedule``);
        sort_rays (native backends): trace the rays in ``ray_order`` (the kernels read each ray
        through the permutation and write its result back in place), for batches whose
        neighbouring rays are unrelated (shuffled); the hits are the same either way. Embree and
        the torch reference trace in the given order.
        Returns MeshHits (t [R], face [R] int64, bary [R,2], attrs [R,A] | None, normal [R,3]).
        """
        if not isinstance(coherent, bool):
            raise TypeError(f"coherent: expected a bool, got {coherent!r}")
        if not isinstance(sort_rays, bool):
            raise TypeError(f"sort_rays: expected a bool, got {sort_rays!r}")
        origins, dirs, tmin, tmax = _check_rays(origins, dirs, t_min, t_max, self.device)
        if origins.shape[0] == 0:
            t = torch.empty(0, dtype=torch.float32, device=self.device)
            face = torch.empty(0, dtype=torch.int64, device=self.device)
            bary = torch.empty(0, 2, dtype=torch.float32, device=self.device)
        elif self.backend in ("cuda", "cpu"):
            op = native_op("meshbvh_intersect", self.device)
            t, face, bary = op(
                self._query_nodes,
                self._tris,
                _f32(origins),
                _f32(dirs),
                tmin,
                tmax,
                SCHEDULES[self.coherent_schedule if coherent else self.intersect_schedule],
                self._ray_order(origins, dirs, tmin, tmax) if sort_rays else None,
            )
        elif self.backend == "embree":
            t, face, bary = self._embree_intersect(origins, dirs, tmin, tmax)
        else:
            t, face, bary = intersect_reference(self.vertices, self.faces, origins, dirs, tmin, tmax)
        return self._finish(t, face, bary)

    def occluded(
        self, origins: Tensor, dirs: Tensor, t_min=0.0, t_max=math.inf, sort_rays: bool = False
    ) -> Tensor:
        """Whether each ray hits anything with t in [t_min, t_max] (any-hit): bool [R].
        Arguments as ``intersect``; a shadow ray towards a point at distance L uses t_max < L."""
        if not isinstance(sort_rays, bool):
            raise TypeError(f"sort_rays: expected a bool, got {sort_rays!r}")
        origins, dirs, tmin, tmax = _check_rays(origins, dirs, t_min, t_max, self.device)
        if origins.shape[0] == 0:
            return torch.empty(0, dtype=torch.bool, device=self.device)
        if self.backend in ("cuda", "cpu"):
            op = native_op("meshbvh_occluded", self.device)
            return op(
                self._query_nodes,
                self._tris,
                _f32(origins),
                _f32(dirs),
                tmin,
                tmax,
                SCHEDULES[self.occluded_schedule],
                self._ray_order(origins, dirs, tmin, tmax) if sort_rays else None,
            )
        if self.backend == "embree":
            return self._embree_run(origins, dirs, tmin, tmax, occluded=True)
        return occluded_reference(self.vertices, self.faces, origins, dirs, tmin, tmax)

    def _finish(self, t: Tensor, face: Tensor, bary: Tensor) -> MeshHits:
        hit = face >= 0
        fidx = face.clamp(min=0)
        tri = self.faces[fidx]  # [R,3]
        v = self.vertices
        p0, p1, p2 = v[tri[:, 0]], v[tri[:, 1]], v[tri[:, 2]]
        n = torch.linalg.cross(p1 - p0, p2 - p0)
        n = n / n.norm(dim=-1, keepdim=True).clamp_min(torch.finfo(n.dtype).tiny)
        n = torch.where(hit[:, None], n, torch.zeros_like(n)).to(torch.float32)
        attrs = None
        if self.vertex_attrs is not None:
            a = self.vertex_attrs
            b = bary.to(a.dtype)
            w0 = (1 - b[:, 0] - b[:, 1])[:, None]
            attrs = w0 * a[tri[:, 0]] + b[:, :1] * a[tri[:, 1]] + b[:, 1:] * a[tri[:, 2]]
            attrs = torch.where(hit[:, None], attrs, torch.zeros_like(attrs))
        return MeshHits(t.to(torch.float32), face, bary.to(torch.float32), attrs, n)

    # ---- embree ---------------------------------------------------------------------------

    def _embree_run(self, origins: Tensor, dirs: Tensor, tmin: Tensor, tmax: Tensor, occluded: bool):
        import numpy as np

        r = origins.shape[0]
        o = origins.detach().to(torch.float64)
        d = dirs.detach().to(torch.float64)
        t0 = tmin.to(torch.float64).expand(r)
        t1 = tmax.to(torch.float64).expand(r)
        # embreex fixes tnear = 0: start each ray at t_min instead and shift t back afterwards.
        o = (o + t0[:, None] * d).to(torch.float32).numpy()
        d = d.to(torch.float32).contiguous().numpy()
        span = (t1 - t0).clamp(max=_EMBREE_TFAR_INF)
        valid = (span >= 0).numpy()
        far = span.clamp(min=0).to(torch.float32).numpy()
        chunks = [(s, min(s + _EMBREE_CHUNK, r)) for s in range(0, r, _EMBREE_CHUNK)]
        query = "OCCLUDED" if occluded else "INTERSECT"

        def run(se):
            s, e = se
            return self._scene.run(
                np.ascontiguousarray(o[s:e]),
                np.ascontiguousarray(d[s:e]),
                dists=far[s:e].copy(),
                query=query,
                output=None if occluded else 1,
            )

        if len(chunks) == 1 or self.num_threads == 1:
            parts = [run(c) for c in chunks]
        else:
            with ThreadPoolExecutor(max_workers=min(self.num_threads, len(chunks))) as pool:
                parts = list(pool.map(run, chunks))
        if occluded:
            hit = np.concatenate(parts) >= 0
            return torch.from_numpy(hit & valid)
        prim = np.concatenate([p["primID"] for p in parts]).astype(np.int64)
        tt = np.concatenate([p["tfar"] for p in parts]).astype(np.float64)
        u = np.concatenate([p["u"] for p in parts])
        v = np.concatenate([p["v"] for p in parts])
        prim[~valid] = -1
        hit = prim >= 0
        t = torch.from_numpy(np.where(hit, tt, np.inf)) + t0
        bary = torch.from_numpy(np.stack([np.where(hit, u, 0), np.where(hit, v, 0)], -1))
        return t.to(torch.float32), torch.from_numpy(prim), bary.to(torch.float32)

    def _embree_intersect(self, origins, dirs, tmin, tmax):
        return self._embree_run(origins, dirs, tmin, tmax, occluded=False)

    def __repr__(self) -> str:
        return (
            f"MeshTracer(V={self.vertices.shape[0]}, F={self.faces.shape[0]}, backend={self.backend!r}, "
            f"device={self.device})"
        )


def _f32(x: Tensor) -> Tensor:
    return x.to(torch.float32).contiguous()
