"""Relighting renderer (paper §3.4): G-buffer → MIS samples → ONE mesh query per sample →
split-sum shading at secondary hits → cross-bilateral denoising.

Per foreground pixel with G-buffer point x, unit normal n, view direction ωo and materials, and
S = n_cos + n_ggx + n_light balance-heuristic MIS samples ωi (``irgspp.shading.mis``, same RNG
stream): a ray x + RAY_OFFSET·n + t·ωi is traced against the mesh (closest hit).

- miss: incident light L_env(ωi), visibility 1 → **direct** term;
- hit: the vertex attributes (albedo, roughness, metallic, normal) are interpolated with the
  barycentrics, the normal is oriented toward the ray origin (two-sided: baked normals of TSDF or
  open meshes may face away) and the hit is shaded by split-sum under the same map,
  (1 - m)·albedo·E(n_h) + Lpref(reflect(-ωi, n_h), r_h)·(F0·A + B), no recursion → **indirect**.

Both terms use ``mis_contribution_from`` (f·cos·L·weight), summed over samples; ``diffuse`` is the
diffuse-lobe part of the sum (eval_diffuse instead of eval_bsdf) and ``direct_diffuse`` that of the
direct term. Two sample-free split-sum factors of the G-buffer point are written for the denoiser:
``specular_albedo`` F0·A + B and ``specular_prefiltered`` Lpref(reflect(ωo, n), r).

Denoising (``finish``, default ``denoise_mode="split"``): three layers filtered in one packed
cascade (``irgspp.denoise.denoise_layers``), each demodulated by what it is proportional to:
the diffuse lobe by (1 - m)·albedo; the direct specular by the unoccluded split-sum prediction
(F0·A + B)·Lpref — what is left is a visibility-like ratio, smooth even where the reflections of
the map are sharp —; the indirect specular (light from the mesh, which the map's prediction does
not know) by F0·A + B alone. Measured with benchmarks/denoise_gap.py (16 spp, sRGB PSNR against
the converged image): 38.1 / 40.7 / 42.4 / 43.3 dB at 128² / 256² / 400² / 800², against 35.4 /
36.0 / 37.8 / 37.8 dB for the previous default (albedo demodulation, fixed-fraction footprint) and
40.5 dB for the raw 512-spp render at every size.

Backends: ``"native"``: one fused C++ kernel (OpenMP over pixels) / CUDA kernel (one thread per
pixel, 8×8 blocks), csrc/relight; ``"torch"``: the torch MIS estimator with a light callback that
traces with any ``MeshTracer`` backend (Embree on CPU) and shades with
``irgspp.shading.splitsum``, chunked over pixels so memory stays bounded (previews);
``"auto"``: native when built for the inputs' device, else torch. Both draw the same samples, so
they agree per pixel up to float32 rounding (and BVH vs Embree edge decisions).

Light: the map is rotated about +Z by ``rotation`` (``EnvMap.rotated``: content at d moves to
R_z(φ)d) before building its sampler and split-sum chain (``RelightEnv``: build it once and
reuse it across frames); ``exposure`` scales all radiance outputs linearly.
"""

from __future__ import annotations

import functools
import inspect
import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from .._native import has_native, native_op
from ..camera import Camera
from ..envmap import EnvMap
from ..numerics import safe_normalize
from ..shading.mis import check_counts, mis_samples, stratified_estimate
from ..shading.sampling import strata_grid
from ..shading.splitsum import PrefilteredEnv, fg_table, shade_splitsum

__all__ = [
    "GBuffer",
    "RelightEnv",
    "RelightMesh",
    "RelightResult",
    "gbuffer_from_gaussians",
    "gbuffer_from_mesh",
    "shade_gbuffer",
    "finish",
    "relight",
    "relight_gbuffer",
    "RAY_OFFSET_REL",
    "MIN_ALPHA",
    "VERTEX_ATTRS",
    "DENOISE_FOOTPRINT_K",
    "DENOISE_REFERENCE_SPP",
    "DENOISE_SPP_EXPONENT",
    "default_denoise_iterations",
]

# Secondary rays start at x + offset·n with offset = RAY_OFFSET_REL × the mesh's bounding-box
# diagonal: a splat surface lies within about half a TSDF voxel of the extracted mesh (voxels are
# ~1/512 of the depth range), so a smaller offset lets rays from the G-buffer hit the mesh they
# sit on; much larger ones leak light into contact shadows.
RAY_OFFSET_REL = 2e-3
# A pixel is shaded when its rasterized alpha exceeds this (materials are normalised by alpha,
# meaningless below); the shaded radiance is composited with that alpha over the background.
MIN_ALPHA = 1e-3
# Vertex attribute layout of the mesh (RELIGHT_VERTEX_ATTRS in csrc/relight/relight.h).
VERTEX_ATTRS = 8
# Torch path: rays per chunk (pixels per chunk = this / S): ~15 MB of temporaries, which stay in
# cache; 8x larger chunks ran 6x slower on CPU (measured at 128², 16 spp).
_TORCH_RAYS_PER_CHUNK = 1 << 14
_BACKENDS = ("auto", "native", "torch")
# Native shading schedules (csrc/relight/relight.h): one fused kernel, or a trace pass storing each
# sample's closest hit and a shading pass reading it (same results bit for bit).
SCHEDULES = {"fused": 0, "two-pass": 1}
# Outputs of shade_gbuffer.
_SHADED = ("direct", "indirect", "diffuse", "direct_diffuse")
# Sample-free split-sum factors of the G-buffer point (for the denoiser).
_FACTORS = ("specular_albedo", "specular_prefiltered")


# ----------------------------------------------------------------------------------------------
# inputs


@dataclass
class GBuffer:
    """Primary-visibility maps of one view (H×W, float32 unless noted, on one device).

    position [H,W,3] world points; normal [H,W,3] unit world normals facing the camera; wo
    [H,W,3] unit directions toward the camera; albedo [H,W,3]; roughness, metallic [H,W];
    depth [H,W] camera z (0 = background); alpha [H,W] coverage in [0,1]; mask [H,W] bool
    (pixels to shade).
    """

    position: Tensor
    normal: Tensor
    wo: Tensor
    albedo: Tensor
    roughness: Tensor
    metallic: Tensor
    depth: Tensor
    alpha: Tensor
    mask: Tensor

    @property
    def shape(self) -> tuple[int, int]:
        return int(self.depth.shape[0]), int(self.depth.shape[1])

    @property
    def device(self) -> torch.device:
        return self.depth.device

    def validate(self) -> None:
        h, w = self.shape
        for name in ("position", "normal", "wo", "albedo"):
            _check(getattr(self, name), f"gbuffer.{name}", (h, w, 3), self.device)
        for name in ("roughness", "metallic", "depth", "alpha"):
            _check(getattr(self, name), f"gbuffer.{name}", (h, w), self.device)
        if (
            not isinstance(self.mask, Tensor)
            or self.mask.dtype != torch.bool
            or tuple(self.mask.shape) != (h, w)
        ):
            raise ValueError(
                f"gbuffer.mask must be a bool [H,W] = [{h},{w}] tensor, got {_describe(self.mask)}"
            )
        if self.mask.device != self.device:
            raise ValueError(f"gbuffer.mask is on {self.mask.device} but depth is on {self.device}")


def _describe(x) -> str:
    if isinstance(x, Tensor):
        return f"tensor {list(x.shape)} {x.dtype} on {x.device}"
    return type(x).__name__


def _check(t, name: str, shape: tuple, device) -> None:
    if not isinstance(t, Tensor) or not t.is_floating_point():
        raise TypeError(f"{name} must be a float tensor {list(shape)}, got {_describe(t)}")
    if tuple(t.shape) != tuple(shape):
        raise ValueError(f"{name} must have shape {list(shape)}, got {list(t.shape)}")
    if t.device != device:
        raise ValueError(f"{name} is on {t.device}, expected {device}")


class RelightEnv:
    """A light prepared for relighting: the (rotated) map, its importance-sampling tables and its
    split-sum chain (FG table, GGX-prefiltered levels, irradiance), packed for the kernel.

    envmap: EnvMap [H,W,3]; rotation: radians about +Z; levels, max_height: PrefilteredEnv
    parameters (levels ≤ 16). Build once per (map, rotation) and reuse across frames.
    """

    def __init__(self, envmap: EnvMap, rotation: float = 0.0, levels: int = 6, max_height: int = 32):
        if not isinstance(envmap, EnvMap):
            raise TypeError(f"envmap must be an EnvMap, got {type(envmap).__name__}")
        if not (isinstance(rotation, (int, float)) and math.isfinite(rotation)):
            raise ValueError(f"rotation must be a finite number (radians), got {rotation!r}")
        if not (isinstance(levels, int) and 2 <= levels <= 16):
            raise ValueError(f"levels must be an int in [2, 16], got {levels!r}")
        with torch.no_grad():
            m = EnvMap(envmap.data.detach().to(torch.float32))
            if rotation != 0.0:
                m = m.rotated(float(rotation))
            self.map = m
            self.rotation = float(rotation)
            self.sampler = m.sampler()
            self.prefiltered = PrefilteredEnv(m, levels=levels, max_height=max_height)
            self.fg = fg_table(device=m.device, dtype=torch.float32).contiguous()
            lv = self.prefiltered.levels
            self.level_shapes = [v for lev in lv for v in (lev.H, lev.W)]
            self.levels_packed = torch.cat([lev.data.reshape(-1) for lev in lv]).contiguous()
            self.irradiance = self.prefiltered.irradiance.data.contiguous()

    @property
    def device(self) -> torch.device:
        return self.map.device


class RelightMesh:
    """The mesh seen by secondary rays, with per-vertex materials.

    vertices [V,3] float, faces [F,3] int (F ≥ 1); albedo [V,3], roughness [V], metallic [V];
    normals [V,3] (default: area-weighted vertex normals). ``tracer(kind)`` builds (and caches)
    MeshTracers with vertex_attrs [V,8] = albedo, roughness, metallic, normal. bvh_build: the
    native BVH's build, "lbvh" or "sah" (MeshTracer's ``build``), or "auto" (the default): "sah" for
    the native BVH on either device. Measured: 16-spp shading of 1.32M triangles at 800² on an H100
    7.37 ms on the LBVH, 6.25 ms on the SAH tree (bench_relight, commit 52d4eb6), 703 -> 559 ms at
    256² on 2 CPU cores; the build costs ~0.4-1.3 s more, once per mesh. bvh_width: 2 (default),
    4 (the kernel traverses the four-wide collapse of that tree) or 8 (the compressed eight-wide
    tree, irgspp/bvh8q.h). Both are slower in this kernel on the H100: 7.46 and 17.5 ms (in
    bench_mesh's closest-hit kernel the four-wide tree is 17% faster, the eight-wide one 25% slower;
    the eight-wide traversal measured there sorted children by distance, its octant-ordered
    successor is not measured on a GPU yet). Same hits either way.
    """

    def __init__(
        self,
        vertices: Tensor,
        faces: Tensor,
        albedo: Tensor,
        roughness: Tensor,
        metallic: Tensor,
        normals: Tensor | None = None,
        bvh_build: str = "auto",
        bvh_width: int = 2,
    ):
        from ..mesh import vertex_normals
        from ..tracing.mesh import BUILDS, WIDTHS

        if bvh_build not in (*BUILDS, "auto"):
            raise ValueError(f"bvh_build must be 'auto' or one of {BUILDS}, got {bvh_build!r}")
        if bvh_width not in WIDTHS or isinstance(bvh_width, bool):
            raise ValueError(f"bvh_width must be one of {WIDTHS}, got {bvh_width!r}")
        self.bvh_build = bvh_build
        self.bvh_width = bvh_width

        if not isinstance(vertices, Tensor) or vertices.dim() != 2 or vertices.shape[1] != 3:
            raise ValueError(f"vertices must be a [V,3] tensor, got {_describe(vertices)}")
        if not isinstance(faces, Tensor) or faces.dim() != 2 or faces.shape[1] != 3 or faces.shape[0] < 1:
            raise ValueError(f"faces must be a [F,3] integer tensor with F >= 1, got {_describe(faces)}")
        v = vertices.shape[0]
        dev = vertices.device
        if int(faces.min()) < 0 or int(faces.max()) >= v:
            raise ValueError(
                f"faces must index vertices in [0, {v}), got range [{int(faces.min())}, {int(faces.max())}]"
            )
        _check(albedo, "albedo", (v, 3), dev)
        _check(roughness, "roughness", (v,), dev)
        _check(metallic, "metallic", (v,), dev)
        if normals is None:
            normals = vertex_normals(vertices.float(), faces.long())
        _check(normals, "normals", (v, 3), dev)
        self.vertices = vertices.detach().float().contiguous()
        self.faces = faces.detach().to(torch.int64)
        self.attrs = (
            torch.cat(
                [albedo.float(), roughness.float()[:, None], metallic.float()[:, None], normals.float()],
                dim=1,
            )
            .detach()
            .contiguous()
        )
        self._tracers: dict[str, object] = {}

    @classmethod
    def from_ply(cls, mesh: dict) -> RelightMesh:
        """From ``irgspp.mesh.load_mesh_ply``'s dict (vertices, faces, albedo, roughness, metallic,
        normals; "normal" is accepted too)."""
        missing = [k for k in ("vertices", "faces", "albedo", "roughness", "metallic") if k not in mesh]
        if missing:
            raise ValueError(f"mesh dict lacks {missing}: bake materials (irgspp.mesh.bake_from_*) first")
        return cls(
            mesh["vertices"],
            mesh["faces"],
            mesh["albedo"],
            mesh["roughness"],
            mesh["metallic"],
            mesh.get("normals", mesh.get("normal")),
        )

    @classmethod
    def from_tracer(cls, tracer) -> RelightMesh:
        """From a MeshTracer whose vertex_attrs are [V,8] in the layout above."""
        a = tracer.vertex_attrs
        if a is None or a.dim() != 2 or a.shape[1] != VERTEX_ATTRS:
            raise ValueError(
                "tracer.vertex_attrs must be [V,8] = albedo(3), roughness, metallic, normal(3); "
                f"got {_describe(a)}"
            )
        out = cls(tracer.vertices, tracer.faces, a[:, 0:3], a[:, 3], a[:, 4], a[:, 5:8])
        out._tracers["native" if tracer.backend in ("cuda", "cpu") else "query"] = tracer
        return out

    @property
    def device(self) -> torch.device:
        return self.vertices.device

    def diagonal(self) -> float:
        """Bounding-box diagonal (cached: it sets the default ray offset, and a device sync per
        frame would cost more than the reduction)."""
        if "_diag" not in self.__dict__:
            self._diag = float((self.vertices.max(0).values - self.vertices.min(0).values).norm())
        return self._diag

    def tracer(self, kind: str):
        """The MeshTracer for ``kind``: "native" (the "cuda" / "cpu" BVH the fused kernel reads) or
        "query" (MeshTracer's "auto": the CUDA BVH on a GPU, Embree on CPU when installed), built
        once per backend. Setting ``_tracers["query"]`` overrides the query tracer."""
        from ..tracing import MeshTracer

        if kind not in ("native", "query"):
            raise ValueError(f"kind must be 'native' or 'query', got {kind!r}")
        if kind in self._tracers:
            return self._tracers[kind]
        gpu = self.device.type != "cpu"
        backend = ("cuda" if gpu else "cpu") if kind == "native" else ("cuda" if gpu else None)
        if backend is None:
            try:
                import embreex.rtcore_scene  # noqa: F401

                backend = "embree"
            except ImportError:
                backend = "cpu"
        width = self.bvh_width if kind == "native" else 2
        other = self._tracers.get("query" if kind == "native" else "native")
        # A query tracer may traverse either width (same hits); the kernel's must have bvh_width.
        if other is not None and other.backend == backend and (kind == "query" or other.width == width):
            self._tracers[kind] = other
        else:
            build = "sah" if self.bvh_build == "auto" else self.bvh_build  # only native backends use it
            self._tracers[kind] = MeshTracer(
                self.vertices, self.faces, backend=backend, vertex_attrs=self.attrs, build=build, width=width
            )
        return self._tracers[kind]

    def native_arrays(self) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """(nodes [M,16] (bvh_width 2), [M4,32] (4) or [M8,24] (8) int32, tris [F,12] int32,
        faces [F,3] int32, attrs [V,8] float32)."""
        if "_arrays" not in self.__dict__:
            nodes, tris = self.tracer("native").query_arrays()
            self._arrays = (
                nodes.contiguous(),
                tris.contiguous(),
                self.faces.to(torch.int32).contiguous(),
                self.attrs,
            )
        return self._arrays


def _as_mesh(mesh) -> RelightMesh | None:
    from ..tracing import MeshTracer

    if mesh is None or isinstance(mesh, RelightMesh):
        return mesh
    if isinstance(mesh, MeshTracer):
        return RelightMesh.from_tracer(mesh)
    if isinstance(mesh, dict):
        return RelightMesh.from_ply(mesh)
    raise TypeError(
        "mesh must be a RelightMesh, a MeshTracer with [V,8] vertex_attrs, a load_mesh_ply dict or None, "
        f"got {type(mesh).__name__}"
    )


def _as_env(env, rotation: float) -> RelightEnv:
    if isinstance(env, RelightEnv):
        if rotation != 0.0:
            raise ValueError(
                "rotation must be 0 when env is a prepared RelightEnv (it carries its own rotation)"
            )
        return env
    if isinstance(env, EnvMap):
        return RelightEnv(env, rotation=rotation)
    raise TypeError(f"env must be an EnvMap or a RelightEnv, got {type(env).__name__}")


# ----------------------------------------------------------------------------------------------
# G-buffers


@torch.no_grad()
def gbuffer_from_gaussians(gaussians, camera: Camera, min_alpha: float = MIN_ALPHA) -> GBuffer:
    """Rasterize the primary G-buffer of ``gaussians`` (Gaussians2D) seen by ``camera``.

    Materials and normals are the alpha-normalised blends of the rasterizer (Eq. 3); position is
    the camera ray at the expected depth. Pixels with alpha > min_alpha are shaded.
    """
    from ..raster import rasterize

    if not isinstance(camera, Camera):
        raise TypeError(f"camera must be an irgspp.camera.Camera, got {type(camera).__name__}")
    out = rasterize(**gaussians.raster_args(), cameras=camera, features=gaussians.materials())
    feat = out.features[0]
    depth = out.depth[0, ..., 0]
    alpha = out.alpha[0, ..., 0]
    mask = (alpha > min_alpha) & (depth > 0)
    # Unit pixel rays and 1/|K^-1 p| from the camera's cached grid: the point at camera z `depth`
    # is centre + dirs·depth/inv_len (= unproject(pixel_centers(), depth) to float32 rounding, in
    # ~30 fewer dispatched ops).
    dirs, inv_len = camera._grid_dirs()
    position = camera.center + dirs * (depth / inv_len)[..., None]
    normal = safe_normalize(out.normal[0])
    fg = mask[..., None]
    return GBuffer(
        position=torch.where(fg, position, 0.0),
        normal=torch.where(fg, normal, 0.0),
        wo=-dirs,
        albedo=feat[..., 0:3].contiguous(),
        roughness=feat[..., 3].contiguous(),
        metallic=feat[..., 4].contiguous(),
        depth=torch.where(mask, depth, 0.0),
        alpha=torch.where(mask, alpha, 0.0),
        mask=mask,
    )


@torch.no_grad()
def gbuffer_from_mesh(mesh, camera: Camera, smooth_normals: bool = False) -> GBuffer:
    """G-buffer from primary rays against the mesh (GT geometry and per-vertex materials), one ray
    through each pixel centre. Normals: the face normal (default) or the interpolated vertex
    normal, flipped to face the camera. alpha is 1 on hits, 0 elsewhere."""
    mesh = _as_mesh(mesh)
    if mesh is None:
        raise ValueError("gbuffer_from_mesh needs a mesh")
    o, d, scale = camera.generate_rays(return_depth_scale=True)
    h, w = camera.height, camera.width
    tr = mesh.tracer("query")
    hits = tr.intersect(o.reshape(-1, 3), d.reshape(-1, 3), coherent=True)
    hit = (hits.face >= 0).reshape(h, w)
    t = torch.where(hits.face >= 0, hits.t, torch.zeros_like(hits.t)).reshape(h, w)
    a = hits.attrs.reshape(h, w, VERTEX_ATTRS).float()
    n = safe_normalize(a[..., 5:8]) if smooth_normals else hits.normal.reshape(h, w, 3)
    n = torch.where(((n * d).sum(-1) > 0)[..., None], -n, n)
    fg = hit[..., None]
    z = lambda x: torch.where(fg if x.dim() == 3 else hit, x, torch.zeros_like(x)).contiguous()  # noqa: E731
    return GBuffer(
        position=z(o + d * t[..., None]),
        normal=z(n),
        wo=(-d).contiguous(),
        albedo=z(a[..., 0:3]),
        roughness=z(a[..., 3]),
        metallic=z(a[..., 4]),
        depth=z(t * scale),
        alpha=hit.float(),
        mask=hit,
    )


# ----------------------------------------------------------------------------------------------
# shading


def _ray_offset(mesh: RelightMesh | None, ray_offset: float | None) -> float:
    if ray_offset is not None:
        if not (isinstance(ray_offset, (int, float)) and math.isfinite(ray_offset) and ray_offset >= 0):
            raise ValueError(f"ray_offset must be a finite number >= 0, got {ray_offset!r}")
        return float(ray_offset)
    return 0.0 if mesh is None else RAY_OFFSET_REL * mesh.diagonal()


def _resolve_backend(backend: str, device: torch.device) -> str:
    if backend not in _BACKENDS:
        raise ValueError(f"backend must be one of {_BACKENDS}, got {backend!r}")
    if backend == "auto":
        return "native" if has_native("relight", device) else "torch"
    return backend


def _spp(spp, stratified: int | None) -> tuple[tuple[int, int, int], int]:
    if stratified is not None:
        strata_grid(stratified)
        return (0, 0, 0), int(stratified)
    if isinstance(spp, int) and not isinstance(spp, bool):
        # One integer: split like the paper's 8/4/4 (half cosine, a quarter GGX, a quarter light).
        if spp < 1:
            raise ValueError(f"spp must be >= 1, got {spp}")
        ng = spp // 4
        nl = spp // 4
        return (spp - ng - nl, ng, nl), 0
    return check_counts(spp), 0


@torch.no_grad()
def shade_gbuffer(
    gbuffer: GBuffer,
    mesh,
    env: RelightEnv | EnvMap,
    spp: int | Sequence[int] = (8, 4, 4),
    seed: int = 0,
    ray_offset: float | None = None,
    stratified: int | None = None,
    backend: str = "auto",
    pixel_offset: int = 0,
    schedule: str = "fused",
) -> dict[str, Tensor]:
    """Monte Carlo shading of a G-buffer (no exposure, no denoising, no compositing).

    spp: (n_cos, n_ggx, n_light) or one integer (split n - 2⌊n/4⌋, ⌊n/4⌋, ⌊n/4⌋); stratified: n
    for the stratified uniform-hemisphere baseline instead of MIS; ray_offset: world units (default
    RAY_OFFSET_REL × mesh diagonal). Returns ``direct``, ``indirect``, ``diffuse`` (diffuse-lobe part
    of their sum), ``direct_diffuse`` (diffuse-lobe part of direct), ``specular_albedo`` (F0·A + B)
    and ``specular_prefiltered`` (Lpref(reflect(ωo, n), r)), each [H,W,3] float32, 0 outside the
    mask and where n·ωo < MIN_COS (the stratified baseline fills direct and indirect, and the
    two factors). schedule (native backend, MIS): "fused" (one kernel: sampling, tracing, shading)
    or "two-pass" (a tracing pass that stores every sample's closest hit, then a shading pass that
    draws the same samples again; bands of rows keep the store under 2^24 samples); both give the
    same outputs bit for bit. The torch backend ignores it.
    """
    gbuffer.validate()
    mesh = _as_mesh(mesh)
    env = _as_env(env, 0.0)
    dev = gbuffer.device
    if env.device != dev or (mesh is not None and mesh.device != dev):
        raise ValueError(
            f"gbuffer ({dev}), env ({env.device}) and mesh "
            f"({None if mesh is None else mesh.device}) must share a device"
        )
    if not (isinstance(seed, int) and 0 <= seed < 2**32):
        raise ValueError(f"seed must be an int in [0, 2^32), got {seed!r}")
    if schedule not in SCHEDULES:
        raise ValueError(f"schedule must be one of {tuple(SCHEDULES)}, got {schedule!r}")
    counts, n_strat = _spp(spp, stratified)
    if n_strat and schedule != "fused":
        raise ValueError("the two-pass schedule shades MIS samples only; the stratified baseline runs fused")
    off = _ray_offset(mesh, ray_offset)
    backend = _resolve_backend(backend, dev)
    if backend == "native":
        code = SCHEDULES[schedule]
        return _shade_native(gbuffer, mesh, env, counts, n_strat, seed, off, pixel_offset, code)
    return _shade_torch(gbuffer, mesh, env, counts, n_strat, seed, off, pixel_offset)


def _shade_native(gb, mesh, env, counts, n_strat, seed, off, pixel_offset, schedule=0):
    dev = gb.device
    if mesh is None:
        nodes = torch.zeros(0, 16, dtype=torch.int32, device=dev)
        tris = torch.zeros(0, 12, dtype=torch.int32, device=dev)
        faces = torch.zeros(0, 3, dtype=torch.int32, device=dev)
        attrs = torch.zeros(0, VERTEX_ATTRS, dtype=torch.float32, device=dev)
    else:
        nodes, tris, faces, attrs = mesh.native_arrays()
    if n_strat:
        nt, npf = strata_grid(n_strat)
        w = 2.0 * math.pi / n_strat
    else:
        nt, npf, w = 0, 0, 0.0
    c = lambda x: x.detach().to(torch.float32).contiguous()  # noqa: E731
    d, i, f, dd, sa, sp = native_op("relight", dev)(
        c(gb.position), c(gb.normal), c(gb.wo), c(gb.albedo), c(gb.roughness), c(gb.metallic),
        gb.mask.contiguous(), nodes, tris, faces, attrs, env.map.data.contiguous(),
        env.sampler.marginal_cdf.contiguous(), env.sampler.conditional_cdf.contiguous(),
        env.sampler.cell_table, bool(env.sampler.is_uniform), env.fg, env.levels_packed, env.level_shapes,
        env.irradiance,
        counts[0], counts[1], counts[2], n_strat, nt, npf, w, seed, pixel_offset, off, schedule,
    )  # fmt: skip
    return {
        "direct": d,
        "indirect": i,
        "diffuse": f,
        "direct_diffuse": dd,
        "specular_albedo": sa,
        "specular_prefiltered": sp,
    }


def _trace_light(mesh: RelightMesh | None, env: RelightEnv, origin: Tensor, store: dict):
    """Light callback for the torch estimators: one closest hit per direction."""

    def light(dirs: Tensor) -> tuple[Tensor, Tensor]:
        shp = dirs.shape[:-1]
        d = dirs.reshape(-1, 3)
        radiance = env.map.lookup(d)
        hit = torch.zeros(d.shape[0], dtype=torch.bool, device=d.device)
        if mesh is not None:
            o = origin.unsqueeze(-2).expand(dirs.shape).reshape(-1, 3)
            hits = mesh.tracer("query").intersect(o, d)
            hit = hits.face >= 0
            if bool(hit.any()):
                a = hits.attrs[hit].float()
                wo_h = -d[hit]
                n = safe_normalize(a[:, 5:8])
                n = torch.where(((n * wo_h).sum(-1) < 0)[:, None], -n, n)
                lh = shade_splitsum(n, wo_h, a[:, 0:3], a[:, 3], a[:, 4], env.prefiltered)
                radiance = radiance.clone()
                radiance[hit] = lh.to(radiance.dtype)
        store["hit"] = hit.reshape(shp)
        store["radiance"] = radiance.reshape(*shp, 3)
        return store["radiance"], torch.ones(shp, dtype=dirs.dtype, device=dirs.device)

    return light


def _const_light(values: tuple[Tensor, Tensor]):
    """A callback returning stored (radiance, visibility) for the directions drawn again with the
    same seed (no second trace)."""
    return lambda _dirs: values


def _specular_factors(gb: GBuffer, env: RelightEnv) -> dict[str, Tensor]:
    """F0·A + B and Lpref(reflect(ωo, n), r) per shaded pixel (the lookups of shade_splitsum), 0
    elsewhere — the fused kernel's relight_specular_factors."""
    from ..constants import MIN_COS
    from ..shading.bsdf import base_reflectance
    from ..shading.splitsum import fg_lookup

    n = safe_normalize(gb.normal.float())
    v = safe_normalize(gb.wo.float())
    mu = (n * v).sum(-1)
    keep = (gb.mask & (mu >= MIN_COS))[..., None]
    rough = gb.roughness.float()
    a, b = fg_lookup(mu.clamp(0.0, 1.0), rough, env.fg)
    f0 = base_reflectance(gb.albedo.float(), gb.metallic.float())
    sa = f0 * a[..., None] + b[..., None]
    sp = env.prefiltered.lookup_specular(n * (2.0 * mu[..., None]) - v, rough)
    zero = torch.zeros_like(sa)
    return {
        "specular_albedo": torch.where(keep, sa, zero),
        "specular_prefiltered": torch.where(keep, sp, zero),
    }


def _shade_torch(gb, mesh, env, counts, n_strat, seed, off, pixel_offset):
    out = _shade_torch_samples(gb, mesh, env, counts, n_strat, seed, off, pixel_offset)
    out.update(_specular_factors(gb, env))
    return out


def _shade_torch_samples(gb, mesh, env, counts, n_strat, seed, off, pixel_offset):
    h, w = gb.shape
    dev = gb.device
    out = {k: torch.zeros(h * w, 3, dtype=torch.float32, device=dev) for k in _SHADED}
    idx = gb.mask.reshape(-1).nonzero().squeeze(-1)
    s = n_strat or sum(counts)
    chunk = max(1, _TORCH_RAYS_PER_CHUNK // s)
    flat = lambda x: x.reshape(h * w, *x.shape[2:]).float()  # noqa: E731
    pos, nrm, wo, alb, rough, met = (
        flat(x) for x in (gb.position, gb.normal, gb.wo, gb.albedo, gb.roughness, gb.metallic)
    )
    for k in range(0, idx.numel(), chunk):
        p = idx[k : k + chunk]
        n_unit = safe_normalize(nrm[p])
        origin = pos[p] + n_unit * off
        store: dict[str, Tensor] = {}
        light = _trace_light(mesh, env, origin, store)
        args = (nrm[p], wo[p], alb[p], rough[p], met[p])
        pix = p + pixel_offset
        if n_strat:
            # stratified_estimate returns the sum only: trace once per call, split by the stored hits.
            tot = stratified_estimate(*args, light, n_strat, seed, pixel=pix)
            miss = (
                store["radiance"] * (~store["hit"])[..., None],
                torch.ones(store["hit"].shape, device=dev),
            )
            direct = stratified_estimate(*args, _const_light(miss), n_strat, seed, pixel=pix)
            out["direct"][p] = direct
            out["indirect"][p] = tot - direct
            continue
        smp = mis_samples(*args, light, counts, seed, light_sampler=env.sampler, pixel=pix)
        contrib = smp["contrib"]
        hit = store["hit"][..., None]
        out["direct"][p] = torch.where(hit, torch.zeros_like(contrib), contrib).sum(-2)
        out["indirect"][p] = torch.where(hit, contrib, torch.zeros_like(contrib)).sum(-2)
        cached = (store["radiance"], torch.ones(store["hit"].shape, dtype=torch.float32, device=dev))
        diff = mis_samples(
            *args, _const_light(cached), counts, seed, light_sampler=env.sampler, pixel=pix, lobes="diffuse"
        )
        dc = diff["contrib"]
        out["diffuse"][p] = dc.sum(-2)
        out["direct_diffuse"][p] = torch.where(hit, torch.zeros_like(dc), dc).sum(-2)
    return {k: v.reshape(h, w, 3) for k, v in out.items()}


# ----------------------------------------------------------------------------------------------
# finishing


@dataclass
class RelightResult:
    """Outputs of ``relight`` / ``relight_gbuffer`` (all [H,W,·] float32 on the input device).

    image [H,W,3]: final linear HDR image, alpha-composited over the background; radiance [H,W,3]:
    shaded (and denoised if requested) radiance before compositing, 0 outside the mask; direct,
    indirect [H,W,3]: the two terms before denoising (× exposure); albedo [H,W,3], roughness,
    metallic [H,W], normal [H,W,3], depth [H,W], alpha [H,W], mask [H,W] bool: the G-buffer.
    """

    image: Tensor
    radiance: Tensor
    direct: Tensor
    indirect: Tensor
    albedo: Tensor
    roughness: Tensor
    metallic: Tensor
    normal: Tensor
    depth: Tensor
    alpha: Tensor
    mask: Tensor

    def as_dict(self) -> dict[str, Tensor]:
        return dict(self.__dict__)


_DENOISE_MODES = ("split", "demodulate", "plain")
_DENOISE_KEYS = frozenset(("mode", "iterations", "radius", "sigma_spatial", "sigma_z", "sigma_n"))
# Default à-trous depth: n passes reach a half-width of 2·(2^n - 1) px. Per-pixel MC noise does not
# depend on resolution while the image gets smoother per pixel, so the MSE-optimal footprint grows
# slower than the image: for a smooth signal (bias ∝ (r/res)², variance ∝ 1/r²) it is
# r ∝ res^(2/3). The half-width is matched to DENOISE_FOOTPRINT_K·min(H, W)^(2/3) px, calibrated on
# benchmarks/denoise_gap.py ("split" mode, 16 spp, PSNR vs the converged image): best depths 3 at
# 128², 256² and 400², 4 at 800² (43.3 dB vs 43.1 with 3 and 42.3 with 5); 128² and 400² sit near
# the rounding boundaries (2 passes -0.6 dB at 128², 4 passes -0.15 dB at 400²). The previous rule
# (a fixed fraction of the image) gave 5 at 800² and 4 at 256², both over-blurred.
DENOISE_FOOTPRINT_K = 0.37
# More samples per pixel, less noise: the best depth falls with spp. Above DENOISE_REFERENCE_SPP the
# half-width is scaled by (DENOISE_REFERENCE_SPP / spp)^DENOISE_SPP_EXPONENT; measured optima (same
# study): 256²: 3 passes at 16-32 spp, 2-3 at 64, 2 at 128, 1 at 512; 800²: 4 at 16, 3 at 32-64, 1 at
# 512 (48.1 dB vs 44.5 with 4 passes). The exponent is far above the smooth-signal 1/6: the bias that
# limits is that of sharp shading features (highlights, contact shadows), which grows fast with the
# footprint. At and below 16 spp the rule is left at its 16-spp value (4-8 spp preferred the same or
# one more pass).
DENOISE_REFERENCE_SPP = 16
DENOISE_SPP_EXPONENT = 0.65
# Other filter settings: irgspp.denoise's defaults (σ_z = 1, σ_n = 128). Measured in "split" mode:
# σ_z = 2 +0.1-0.2 dB at 128-400² with 3 passes but -0.3 dB at 800² with 4; σ_n = 64 or 256 -0.1 to
# -0.3 dB at 256².
DENOISE_OPTIONS: dict = {}


def default_denoise_iterations(height: int, width: int, spp: int | None = None) -> int:
    """À-trous passes n with 2·(2^n - 1) ≈ DENOISE_FOOTPRINT_K·min(H, W)^(2/3), times
    (DENOISE_REFERENCE_SPP / spp)^DENOISE_SPP_EXPONENT above DENOISE_REFERENCE_SPP samples per pixel,
    clamped to [1, 5]. At ≤ 16 spp (or spp None): min(H, W) 32-126 px: 2, 127-416: 3, 417-1264: 4,
    larger: 5; at 512 spp: 1 up to ~1400 px."""
    half_width = DENOISE_FOOTPRINT_K * min(height, width) ** (2.0 / 3.0)
    if spp is not None and spp > DENOISE_REFERENCE_SPP:
        half_width *= (DENOISE_REFERENCE_SPP / spp) ** DENOISE_SPP_EXPONENT
    n = round(math.log2(0.5 * half_width + 1.0))
    return int(min(max(n, 1), 5))


def _background(background, h: int, w: int, dev) -> Tensor:
    """finish's background as an [H,W,3] float32 tensor (a view where it is broadcast)."""
    bg = torch.as_tensor(background, dtype=torch.float32, device=dev)
    if bg.dim() == 0 or tuple(bg.shape) == (3,):
        bg = bg.reshape(-1).expand(3) if bg.dim() == 0 else bg
        return bg.reshape(1, 1, 3).expand(h, w, 3)
    if tuple(bg.shape) != (h, w, 3):
        raise ValueError(f"background must be a scalar, [3] or [H,W,3] = [{h},{w},3], got {list(bg.shape)}")
    return bg


def _check_split_inputs(shaded: dict) -> None:
    """denoise_mode="split" reads these of shade_gbuffer's outputs (besides direct / indirect)."""
    missing = [k for k in _FACTORS + ("direct_diffuse", "diffuse") if k not in shaded]
    if missing:
        raise ValueError(
            f"denoise_mode='split' needs shaded[{missing}] (shade_gbuffer's outputs); "
            "use denoise_mode='demodulate' or 'plain' for other inputs"
        )


@functools.cache
def _filter_defaults() -> dict:
    """denoise_layers' own defaults of the filter settings finish passes on (read once)."""
    from ..denoise import denoise_layers

    params = inspect.signature(denoise_layers).parameters
    return {k: params[k].default for k in sorted(_DENOISE_KEYS)}


def _finish_fused(gbuffer, shaded, e: float, opts: dict, background) -> RelightResult:
    """finish() for denoise_mode="split" with the two native glue ops (same arithmetic)."""
    from ..denoise import _filter_kwargs, denoise_guides, filter_radiance

    _check_split_inputs(shaded)
    h, w = gbuffer.shape
    dev = gbuffer.device
    bg = _background(background, h, w, dev)
    c = lambda t: t.float().contiguous()  # noqa: E731
    ins = [c(shaded[k]) for k in ("direct", "indirect", "diffuse", "direct_diffuse")]
    ins += [
        c(shaded["specular_albedo"]),
        c(shaded["specular_prefiltered"]),
        c(gbuffer.albedo),
        c(gbuffer.metallic),
    ]
    mask = gbuffer.mask.contiguous()
    guide, slope = denoise_guides(c(gbuffer.depth)[None], c(gbuffer.normal)[None], mask[None])
    packed = native_op("relight_finish_pack", dev)(*ins, e)
    # The filter settings denoise_layers would use: opts over its own defaults.
    kw = _filter_kwargs(backend="native", **{**_filter_defaults(), **opts})
    y = filter_radiance(packed[None], guide, slope, **kw)[0]
    radiance, image = native_op("relight_finish_unpack", dev)(
        y.contiguous(), *ins, e, guide[0].contiguous(), mask, c(gbuffer.alpha), bg.contiguous()
    )
    return _result(gbuffer, image, radiance, ins[0] * e, ins[1] * e)


def _result(gbuffer, image, radiance, direct, indirect) -> RelightResult:
    """A RelightResult of finish's images and the G-buffer's maps."""
    return RelightResult(
        image=image,
        radiance=radiance,
        direct=direct,
        indirect=indirect,
        albedo=gbuffer.albedo,
        roughness=gbuffer.roughness,
        metallic=gbuffer.metallic,
        normal=gbuffer.normal,
        depth=gbuffer.depth,
        alpha=gbuffer.alpha,
        mask=gbuffer.mask,
    )


def _denoise_layers(gbuffer, shaded, denoise_mode, e, direct, indirect, total):
    """(radiance, factor) layers of ``finish``'s denoise_mode (module docstring)."""
    if denoise_mode == "plain":
        return [(total, None)]
    diff = shaded["diffuse"] * e
    if denoise_mode == "demodulate":
        return [(diff, gbuffer.albedo.float()), (total - diff, None)]
    _check_split_inputs(shaded)
    dd = shaded["direct_diffuse"] * e
    sa = shaded["specular_albedo"]
    diffuse_factor = (1.0 - gbuffer.metallic.float())[..., None] * gbuffer.albedo.float()
    return [
        (diff, diffuse_factor),
        (direct - dd, sa * shaded["specular_prefiltered"]),
        (indirect - (diff - dd), sa),
    ]


@torch.no_grad()
def finish(
    gbuffer: GBuffer,
    shaded: dict[str, Tensor],
    denoise: bool = True,
    denoise_mode: str = "split",
    exposure: float = 1.0,
    background: float | Sequence[float] | Tensor = 0.0,
    denoise_options: dict | None = None,
    spp: int | None = None,
    backend: str = "auto",
) -> RelightResult:
    """Exposure, denoising and compositing of ``shade_gbuffer``'s output.

    denoise_mode: "split" (default: diffuse / direct specular / indirect specular layers, each
    demodulated by its split-sum factor, one packed cascade — see the module docstring; needs
    ``shaded``'s ``specular_albedo`` and ``specular_prefiltered``), "demodulate" (the diffuse lobe
    / albedo plus the specular part as is) or "plain" (the sum filtered as one). background:
    scalar, [3] or [H,W,3] radiance behind the object (left untouched). denoise_options: keyword
    arguments for the filter (mode, iterations, radius, sigma_spatial, sigma_z, sigma_n); default
    DENOISE_OPTIONS, with ``iterations`` from ``default_denoise_iterations`` (scaled with the
    resolution and, when ``spp`` — the samples per pixel ``shaded`` was rendered with — is given,
    lighter for more samples) unless given. backend: for denoise_mode="split", "native" packs the
    three layers for the filter and unpacks and composites its output in two fused ops
    (``relight_finish_pack`` / ``relight_finish_unpack``, csrc/relight_finish; ~110 fewer dispatched
    torch ops per frame), "torch" runs the same arithmetic as torch ops, "auto" (default) the
    native ops where built. Both give the same image (bit for bit on the CPU).
    """
    from ..denoise import denoise_layers

    opts = dict(DENOISE_OPTIONS)
    if denoise_options is not None:
        if not isinstance(denoise_options, dict) or not set(denoise_options) <= _DENOISE_KEYS:
            raise ValueError(
                f"denoise_options must be a dict with keys in {sorted(_DENOISE_KEYS)}, "
                f"got {denoise_options!r}"
            )
        opts.update(denoise_options)
    h, w = gbuffer.shape
    if spp is not None and not (isinstance(spp, int) and not isinstance(spp, bool) and spp >= 1):
        raise ValueError(f"spp must be None or an int >= 1, got {spp!r}")
    opts.setdefault("iterations", default_denoise_iterations(h, w, spp))

    if denoise_mode not in _DENOISE_MODES:
        raise ValueError(f"denoise_mode must be one of {_DENOISE_MODES}, got {denoise_mode!r}")
    if not (isinstance(exposure, (int, float)) and math.isfinite(exposure) and exposure >= 0):
        raise ValueError(f"exposure must be a finite number >= 0, got {exposure!r}")
    if backend not in ("auto", "native", "torch"):
        raise ValueError(f"backend must be 'auto', 'native' or 'torch', got {backend!r}")
    dev = gbuffer.device
    e = float(exposure)
    fused = denoise and denoise_mode == "split" and backend != "torch"
    if fused and not has_native("relight_finish_pack", dev):
        if backend == "native":
            native_op("relight_finish_pack", dev)  # raises, naming what is missing
        fused = False
    if fused:
        return _finish_fused(gbuffer, shaded, e, opts, background)
    direct = shaded["direct"] * e
    indirect = shaded["indirect"] * e
    total = direct + indirect
    if denoise:
        depth = gbuffer.depth.float().contiguous()
        normal = gbuffer.normal.float().contiguous()
        layers = _denoise_layers(gbuffer, shaded, denoise_mode, e, direct, indirect, total)
        radiance = denoise_layers(layers, depth, normal, gbuffer.mask, **opts)
        radiance = torch.where(gbuffer.mask[..., None], radiance, torch.zeros_like(radiance))
    else:
        radiance = total
    bg = _background(background, h, w, dev)
    a = gbuffer.alpha.float()[..., None]
    image = torch.where(gbuffer.mask[..., None], a * radiance + (1.0 - a) * bg, bg)
    return _result(gbuffer, image, radiance, direct, indirect)


@torch.no_grad()
def relight_gbuffer(
    gbuffer: GBuffer,
    mesh,
    env: RelightEnv | EnvMap,
    spp: int | Sequence[int] = (8, 4, 4),
    denoise: bool = True,
    rotation: float = 0.0,
    exposure: float = 1.0,
    seed: int = 0,
    background: float | Sequence[float] | Tensor = 0.0,
    backend: str = "auto",
    ray_offset: float | None = None,
    denoise_mode: str = "split",
    stratified: int | None = None,
    denoise_options: dict | None = None,
) -> RelightResult:
    """Relight a given G-buffer (e.g. ``gbuffer_from_mesh`` for GT geometry): shade_gbuffer +
    finish. mesh: RelightMesh | MeshTracer ([V,8] vertex_attrs) | load_mesh_ply dict | None (no
    occluders: env-only MIS). Other arguments: ``relight``."""
    env = _as_env(env, rotation)
    shaded = shade_gbuffer(gbuffer, mesh, env, spp, seed, ray_offset, stratified, backend)
    counts, n_strat = _spp(spp, stratified)
    n = n_strat or sum(counts)
    return finish(gbuffer, shaded, denoise, denoise_mode, exposure, background, denoise_options, n)


@torch.no_grad()
def relight(
    gaussians,
    mesh_or_tracer,
    envmap: EnvMap | RelightEnv,
    camera: Camera,
    spp: int | Sequence[int] = (8, 4, 4),
    denoise: bool = True,
    rotation: float = 0.0,
    exposure: float = 1.0,
    seed: int = 0,
    background: float | Sequence[float] | Tensor = 0.0,
    backend: str = "auto",
    ray_offset: float | None = None,
    denoise_mode: str = "split",
    denoise_options: dict | None = None,
) -> RelightResult:
    """Relight reconstructed Gaussians under a new environment map.

    gaussians: Gaussians2D (G-buffer by rasterization); mesh_or_tracer: RelightMesh, MeshTracer
    with [V,8] vertex_attrs, a ``load_mesh_ply`` dict, or None; envmap: EnvMap or a prepared
    RelightEnv (reuse it across frames); camera: Camera on the splats' device; spp: (n_cos, n_ggx,
    n_light) MIS counts or one integer; denoise: cross-bilateral filter of the shaded radiance
    (background untouched); rotation: radians about +Z; exposure: linear scale of the radiance;
    seed: RNG seed in [0, 2^32); background: radiance behind the object; backend: "auto" |
    "native" | "torch"; ray_offset: world units (default RAY_OFFSET_REL × mesh diagonal);
    denoise_mode, denoise_options: see ``finish``. Returns a RelightResult (image, radiance,
    direct, indirect and the material maps).
    """
    gb = gbuffer_from_gaussians(gaussians, camera)
    return relight_gbuffer(
        gb,
        mesh_or_tracer,
        envmap,
        spp,
        denoise,
        rotation,
        exposure,
        seed,
        background,
        backend,
        ray_offset,
        denoise_mode,
        None,
        denoise_options,
    )
