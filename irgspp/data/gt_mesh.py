"""Ground-truth geometry and materials of a scene made by ``scripts/make_scene.py``.

``load_gt_mesh(scene_dir)`` reads ``gt.json``'s objects: each ``meshes/<name>.ply`` (positions,
vertex normals, (u, v) texture coordinates) and its linear 8-bit textures
``textures/<name>_{albedo,roughness,metallic}.png``, and merges them into one ``GTMesh``:

- ``gbuffer(camera, supersample=s)``: primary rays through an s×s grid of sub-pixel centres
  (``Camera.scaled(s)``; s = 1: the pixel centres) → a ``GBuffer`` of [H·s, W·s] whose materials
  are the textures sampled at the hit's interpolated (u, v) exactly like Mitsuba's ``bitmap``
  (bilinear, texel centres at (i + 0.5)/size, repeat wrap, row 0 at v = 0) and whose normal is the
  interpolated vertex normal (Mitsuba's shading normal with ``face_normals: False``), NOT turned
  toward the camera: where it faces away, Mitsuba's one-sided BSDFs reflect nothing and so does
  our estimator (wo·n < MIN_COS); plus the object id of each hit (-1 on a miss).
- ``relight_mesh()``: the ``RelightMesh`` secondary rays hit, with the textures sampled at the
  vertices (vertex materials are all a ``RelightMesh`` holds: finer texture detail is lost at
  secondary hits only) and the PLY's vertex normals.
- ``to(device)``: the same mesh on another device (``load_gt_mesh`` reads onto the CPU); both
  methods above follow the mesh's device (on a GPU: the native CUDA BVH).

``box_downsample(x, s)`` averages s×s blocks (Mitsuba's box pixel filter over a uniform grid).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from . import imageio as dio

__all__ = ["GTObject", "GTMesh", "load_gt_mesh", "read_uv_ply", "sample_texture", "box_downsample"]

_TEXTURES = ("albedo", "roughness", "metallic")


@dataclass
class GTObject:
    """One GT object: vertices [V,3], faces [F,3] int64, uv [V,2], normals [V,3] (float32) and
    its textures: albedo [h,w,3], roughness [h,w], metallic [h,w] (float32, linear)."""

    name: str
    vertices: Tensor
    faces: Tensor
    uv: Tensor
    normals: Tensor
    albedo: Tensor
    roughness: Tensor
    metallic: Tensor


def read_uv_ply(path) -> dict[str, Tensor]:
    """A triangle PLY with x, y, z, nx, ny, nz, u, v vertex properties (make_scene's write_ply).

    Returns vertices [V,3], normals [V,3] (unit), uv [V,2] float32 and faces [F,3] int64.
    """
    from plyfile import PlyData

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"GT mesh not found: {p}")
    ply = PlyData.read(str(p))
    v = ply["vertex"].data
    need = ("x", "y", "z", "nx", "ny", "nz", "u", "v")
    missing = [k for k in need if k not in v.dtype.names]
    if missing:
        raise ValueError(
            f"{p}: vertex properties {missing} missing (need {list(need)}: make_scene.py meshes)"
        )
    col = lambda *ks: torch.from_numpy(np.stack([np.asarray(v[k], np.float32) for k in ks], -1))  # noqa: E731
    fdata = ply["face"].data
    key = "vertex_indices" if "vertex_indices" in fdata.dtype.names else fdata.dtype.names[0]
    faces = np.stack([np.asarray(x, np.int64) for x in fdata[key]])
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"{p}: faces must be triangles, got shape {faces.shape}")
    n = col("nx", "ny", "nz")
    return {
        "vertices": col("x", "y", "z"),
        "normals": n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12),
        "uv": col("u", "v"),
        "faces": torch.from_numpy(faces),
    }


def sample_texture(tex: Tensor, uv: Tensor) -> Tensor:
    """Bilinear lookup as Mitsuba 3's ``bitmap`` texture (``filter_type: bilinear``, ``wrap_mode:
    repeat``): texel (i, j) centred at ((j + 0.5)/w, (i + 0.5)/h), row 0 at v = 0.

    tex: [h,w] or [h,w,C] float; uv: [...,2] float. Returns [...] or [...,C] in tex's dtype.
    """
    if not isinstance(tex, Tensor) or tex.dim() not in (2, 3) or not tex.is_floating_point():
        raise ValueError(f"tex must be a float [h,w] or [h,w,C] tensor, got {getattr(tex, 'shape', tex)}")
    if not isinstance(uv, Tensor) or uv.shape[-1] != 2:
        raise ValueError(f"uv must be a [...,2] tensor, got {getattr(uv, 'shape', uv)}")
    t = tex if tex.dim() == 3 else tex[..., None]
    h, w = t.shape[:2]
    x = uv[..., 0].to(torch.float64) * w - 0.5
    y = uv[..., 1].to(torch.float64) * h - 0.5
    x0, y0 = torch.floor(x), torch.floor(y)
    fx, fy = (x - x0).to(t.dtype)[..., None], (y - y0).to(t.dtype)[..., None]
    xi0 = torch.remainder(x0.long(), w)
    yi0 = torch.remainder(y0.long(), h)
    xi1, yi1 = torch.remainder(xi0 + 1, w), torch.remainder(yi0 + 1, h)
    out = (t[yi0, xi0] * (1 - fx) + t[yi0, xi1] * fx) * (1 - fy) + (
        t[yi1, xi0] * (1 - fx) + t[yi1, xi1] * fx
    ) * fy
    return out if tex.dim() == 3 else out[..., 0]


def box_downsample(x: Tensor, s: int) -> Tensor:
    """Mean over s×s blocks: [H·s, W·s, ...] -> [H, W, ...]."""
    if s == 1:
        return x
    hs, ws = x.shape[:2]
    if hs % s or ws % s:
        raise ValueError(f"shape {list(x.shape[:2])} is not a multiple of supersample {s}")
    y = x.reshape(hs // s, s, ws // s, s, *x.shape[2:])
    return y.float().mean(dim=(1, 3))


class GTMesh:
    """The merged GT objects of a scene (see the module docstring).

    objects: list of GTObject. ``face_object`` [F] int64 is the object index of each merged face.
    """

    def __init__(self, objects: list[GTObject]):
        if not objects:
            raise ValueError("GTMesh needs at least one object")
        self.objects = list(objects)
        self.names = [o.name for o in objects]
        vs, fs, uvs, ns, fo = [], [], [], [], []
        base = 0
        for k, o in enumerate(objects):
            vs.append(o.vertices)
            fs.append(o.faces + base)
            uvs.append(o.uv)
            ns.append(o.normals)
            fo.append(torch.full((o.faces.shape[0],), k, dtype=torch.int64, device=o.faces.device))
            base += o.vertices.shape[0]
        self.vertices = torch.cat(vs).float().contiguous()
        self.faces = torch.cat(fs).long().contiguous()
        self.uv = torch.cat(uvs).float()
        self.normals = torch.cat(ns).float()
        self.face_object = torch.cat(fo)
        self.vertex_object = torch.cat(
            [torch.full((o.vertices.shape[0],), k, device=o.vertices.device) for k, o in enumerate(objects)]
        )
        self._tracer = None
        self._relight_mesh = None

    @property
    def device(self) -> torch.device:
        return self.vertices.device

    def to(self, device) -> GTMesh:
        """The same objects (meshes and textures) on ``device``; tracers are built there anew."""
        fields = ("vertices", "faces", "uv", "normals", "albedo", "roughness", "metallic")
        return GTMesh(
            [dataclasses.replace(o, **{f: getattr(o, f).to(device) for f in fields}) for o in self.objects]
        )

    def tracer(self):
        """MeshTracer (Embree on CPU when installed) with vertex attrs [V,5] = uv, normal."""
        if self._tracer is None:
            from ..tracing import MeshTracer

            attrs = torch.cat([self.uv, self.normals], dim=1).contiguous()
            self._tracer = MeshTracer(self.vertices, self.faces, vertex_attrs=attrs)
        return self._tracer

    def materials(self, uv: Tensor, obj: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Textures of object ``obj`` [R] (int, -1 = none) at ``uv`` [R,2]: albedo [R,3],
        roughness [R], metallic [R] (0 where obj < 0)."""
        r = uv.shape[0]
        alb = torch.zeros(r, 3, device=uv.device)
        rough = torch.zeros(r, device=uv.device)
        met = torch.zeros(r, device=uv.device)
        for k, o in enumerate(self.objects):
            sel = obj == k
            if bool(sel.any()):
                alb[sel] = sample_texture(o.albedo, uv[sel])
                rough[sel] = sample_texture(o.roughness, uv[sel])
                met[sel] = sample_texture(o.metallic, uv[sel])
        return alb, rough, met

    def sample_surface(self, n: int, generator: torch.Generator | None = None) -> dict[str, Tensor]:
        """``n`` points uniformly by area over the merged surface: points [n,3], interpolated unit
        vertex normals [n,3], the textures there: albedo [n,3], roughness [n], metallic [n]
        (float32, on the mesh's device; the draws use ``generator`` on the CPU), and ``area``, the
        surface's total area (a float)."""
        if n < 1:
            raise ValueError(f"sample_surface: n must be >= 1, got {n}")
        v, f = self.vertices.cpu(), self.faces.cpu()
        tri = v[f]  # [F,3,3]
        area = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], dim=-1).norm(dim=-1)
        face = torch.multinomial(area / area.sum(), n, replacement=True, generator=generator)
        r1, r2 = torch.rand(2, n, generator=generator)
        s1 = r1.sqrt()
        w = torch.stack([1.0 - s1, s1 * (1.0 - r2), s1 * r2], dim=-1)  # uniform barycentrics
        fi = f[face]
        dev = self.device
        interp = lambda a: (a.cpu()[fi] * w[..., None]).sum(1).to(dev)  # noqa: E731
        nrm = interp(self.normals)
        nrm = nrm / nrm.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        alb, rough, met = self.materials(interp(self.uv), self.face_object[face.to(dev)])
        return {
            "points": interp(v),
            "normals": nrm,
            "albedo": alb,
            "roughness": rough,
            "metallic": met,
            "area": 0.5 * float(area.sum()),
        }

    def surface_splats(
        self,
        n: int,
        sh_degree: int = 3,
        opacity: float = 0.9,
        generator: torch.Generator | None = None,
        metallic_logit: float | None = None,
    ):
        """``n`` splats on the surface (``sample_surface``), tangent to it, isotropic scale
        sqrt(area / n) / 2, opacity ``opacity``, SH DC and albedo / roughness / metallic from the
        textures (``metallic_logit``: one logit for all instead, e.g. a config's metallic-off
        value): an untrained, ideal surface shell of a realistic size (timing and representation
        floors; it lacks the semi-transparent layers of a trained state)."""
        from ..gaussians import Gaussians2D

        smp = self.sample_surface(n, generator)
        g = Gaussians2D.from_points(
            smp["points"],
            smp["normals"],
            colors=smp["albedo"],
            scale=0.5 * (smp["area"] / n) ** 0.5,
            opacity=opacity,
            sh_degree=sh_degree,
        )
        eps = 1e-3
        g.albedo_logits = torch.logit(smp["albedo"].clamp(eps, 1 - eps))
        g.roughness_logits = torch.logit(smp["roughness"].clamp(eps, 1 - eps))
        if metallic_logit is None:
            g.metallic_logits = torch.logit(smp["metallic"].clamp(eps, 1 - eps))
        else:
            g.metallic_logits = torch.full_like(g.metallic_logits, float(metallic_logit))
        return g

    def relight_mesh(self):
        """RelightMesh with the textures sampled at the vertices and the PLY vertex normals."""
        if self._relight_mesh is None:
            from ..render import RelightMesh

            alb, rough, met = self.materials(self.uv, self.vertex_object)
            self._relight_mesh = RelightMesh(self.vertices, self.faces, alb, rough, met, normals=self.normals)
        return self._relight_mesh

    @torch.no_grad()
    def gbuffer(self, camera, supersample: int = 1):
        """(GBuffer [H·s, W·s], object id [H·s, W·s] int64, -1 on a miss) for ``camera``, on the
        mesh's device (the camera is moved there).

        Rays through the centres of an s×s sub-pixel grid (s = supersample); alpha is 1 on hits.
        """
        from ..numerics import safe_normalize
        from ..render import GBuffer

        if not (isinstance(supersample, int) and supersample >= 1):
            raise ValueError(f"supersample must be an int >= 1, got {supersample!r}")
        cam = (camera if supersample == 1 else camera.scaled(supersample)).to(self.device)
        o, d, scale = cam.generate_rays(return_depth_scale=True)
        h, w = cam.height, cam.width
        hits = self.tracer().intersect(o.reshape(-1, 3), d.reshape(-1, 3), coherent=True)
        face = hits.face
        hit = face >= 0
        obj = torch.where(hit, self.face_object[face.clamp(min=0)], torch.full_like(face, -1))
        a = hits.attrs.float()
        alb, rough, met = self.materials(a[:, 0:2], obj)
        n = safe_normalize(a[:, 2:5])
        t = torch.where(hit, hits.t, torch.zeros_like(hits.t))
        m = hit.reshape(h, w)
        z = lambda x: torch.where(m if x.dim() == 2 else m[..., None], x, torch.zeros_like(x)).contiguous()  # noqa: E731
        gb = GBuffer(
            position=z((o + d * t.reshape(h, w, 1)).float()),
            normal=z(n.reshape(h, w, 3)),
            wo=(-d).float().contiguous(),
            albedo=z(alb.reshape(h, w, 3)),
            roughness=z(rough.reshape(h, w)),
            metallic=z(met.reshape(h, w)),
            depth=z((t.reshape(h, w) * scale).float()),
            alpha=m.float(),
            mask=m,
        )
        return gb, obj.reshape(h, w)


def load_gt_mesh(scene_dir) -> GTMesh:
    """GTMesh of a make_scene.py scene folder (gt.json ``objects``: mesh and texture paths)."""
    root = Path(scene_dir)
    gj = root / "gt.json"
    if not gj.is_file():
        raise FileNotFoundError(f"{gj} not found: GT meshes need a scene made by scripts/make_scene.py")
    gt = json.loads(gj.read_text())
    if not gt.get("objects"):
        raise ValueError(f"{gj} lists no objects")
    objects = []
    for name, ob in gt["objects"].items():
        mesh = read_uv_ply(root / ob["mesh"])
        tex = {}
        for key in _TEXTURES:
            if key not in ob.get("textures", {}):
                raise ValueError(f"{gj}: object {name!r} has no {key} texture")
            img = dio.read_png(root / ob["textures"][key])
            if key == "albedo":
                img = img[..., :3] if img.ndim == 3 else np.repeat(img[..., None], 3, -1)
            elif img.ndim == 3:
                img = img[..., 0]
            tex[key] = torch.from_numpy(np.ascontiguousarray(img, dtype=np.float32))
        objects.append(GTObject(name=name, **mesh, **tex))
    return GTMesh(objects)
