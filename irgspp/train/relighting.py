"""Relighting used by relight.py and evaluate.py: trained splats -> relit image.

``Relighter`` prepares the geometry secondary rays see, once per model, then renders views:

- ``visibility="mesh"`` (paper Sec. 3.4, default): the splats' rendered depth of the training views
  is TSDF-fused into a mesh (``extract_mesh``; runs only when relighting is asked for) and the
  G-buffer materials are baked onto its vertices; ``irgspp.render.relight_gbuffer`` then does
  MIS at every foreground pixel with ONE mesh query per sample (miss: env; hit: split-sum
  radiance of the hit under the same env) and the cross-bilateral denoiser;
- ``"none"``: the same renderer without occluders (unshadowed env lighting);
- ``"gaussians"``: the pipeline's own torch path: MIS with 2DGRT visibility through the splats
  and no indirect term (their SH radiance belongs to the training light), denoised likewise.

``renderer_name()`` names the path; evaluate.py records it.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..camera import Camera
from ..envmap import EnvMap
from ..gaussians import Gaussians2D
from ..shading.mis import mis_estimate
from .common import render_gbuffer
from .config import GAUSSIAN_RAY_OFFSET, MESH_RAY_OFFSET_VOXELS

__all__ = ["extract_mesh", "relight_view", "renderer_name", "Relighter"]


def renderer_name(visibility: str = "mesh") -> str:
    if visibility == "gaussians":
        return "irgspp.train.relighting (torch MIS, 2DGRT visibility only, no indirect term)"
    return f"irgspp.render.relight_gbuffer (backend auto; secondary rays: {visibility})"


@torch.no_grad()
def extract_mesh(g: Gaussians2D, cameras: list[Camera], voxel_size: float | None = None):
    """TSDF mesh of the splats from their rendered depth in ``cameras``, with baked materials.

    voxel_size: TSDF voxel (default: the 2DGS recipe, depth range / 512).
    Returns (TriMesh, vertex_attrs [V,5] albedo|roughness|metallic).
    """
    from ..mesh import bake_from_views, fuse_depth_maps
    from ..mesh.bake import vertex_normals

    depths, masks, mats = [], [], []
    for cam in cameras:
        gb = render_gbuffer(g, cam, 0.0)
        m = gb.alpha > 0.5
        depths.append(torch.where(m, gb.depth, torch.zeros_like(gb.depth)))
        masks.append(m)
        mats.append(torch.cat([gb.albedo, gb.roughness[..., None], gb.metallic[..., None]], -1))
    mesh = fuse_depth_maps(depths, cameras, masks=masks, voxel_size=voxel_size)
    vn = vertex_normals(mesh.vertices, mesh.faces)
    attrs, _ = bake_from_views(mesh.vertices, vn, cameras, mats, depths)
    return mesh, attrs


class Relighter:
    """Holds the geometry for secondary rays (mesh or splat tracer) for repeated relighting."""

    def __init__(self, g: Gaussians2D, cfg, extent: float, mesh_cameras: list[Camera] | None = None):
        self.g, self.cfg, self.extent = g, cfg, float(extent)
        self.splat_tracer = None
        self._meshes: dict = {}
        self._envs: dict = {}
        if cfg.visibility == "mesh":
            if not mesh_cameras:
                raise ValueError("relight.visibility='mesh' needs cameras to fuse the mesh from")
            mesh, attrs = extract_mesh(g, mesh_cameras, voxel_size=2.0 * self.extent / cfg.mesh_voxels)
            if mesh.faces.shape[0] == 0:
                raise RuntimeError("TSDF fusion produced an empty mesh (is the model trained?)")
            self.mesh, self.mesh_attrs = mesh, attrs
        elif cfg.visibility == "gaussians":
            from ..tracing.gaussian import GaussianTracer

            self.splat_tracer = GaussianTracer(
                g.means.detach(), g.quats.detach(), g.scales.detach(), g.opacities.detach()
            )

    def ray_offset(self) -> float | None:
        """World-space offset of the secondary rays of the mesh / "none" paths: cfg.ray_offset x
        extent when set; else, with a TSDF mesh, MESH_RAY_OFFSET_VOXELS voxels (2 x extent /
        mesh_voxels each), at least the renderer's RAY_OFFSET_REL x mesh diagonal; None (the
        renderer's default) without one."""
        from ..render.relight import RAY_OFFSET_REL

        cfg = self.cfg
        if cfg.ray_offset is not None:
            return cfg.ray_offset * self.extent
        if cfg.visibility != "mesh":
            return None
        voxel = 2.0 * self.extent / cfg.mesh_voxels
        v = self.mesh.vertices
        diag = float((v.max(0).values - v.min(0).values).norm())
        return max(MESH_RAY_OFFSET_VOXELS * voxel, RAY_OFFSET_REL * diag)

    def _relight_mesh(self, albedo_scale: Tensor | None):
        """RelightMesh with the baked materials (albedo scaled like the G-buffer's)."""
        from ..render import RelightMesh

        key = None if albedo_scale is None else tuple(float(v) for v in albedo_scale)
        if key not in self._meshes:
            a = self.mesh_attrs
            alb = a[:, :3] if albedo_scale is None else (a[:, :3] * albedo_scale).clamp(0, 1)
            self._meshes[key] = RelightMesh(self.mesh.vertices, self.mesh.faces, alb, a[:, 3], a[:, 4])
        return self._meshes[key]

    def _render_with_irgspp_render(self, cam, env, background, albedo_scale, seed):
        import dataclasses

        from ..render import gbuffer_from_gaussians

        gb = gbuffer_from_gaussians(self.g, cam)
        if albedo_scale is not None:
            gb = dataclasses.replace(gb, albedo=(gb.albedo * albedo_scale).clamp(0, 1).contiguous())
        return self.relight_gbuffer(gb, env, background, albedo_scale, seed)

    def relight_gbuffer(self, gb, env: EnvMap, background: float, albedo_scale: Tensor | None, seed: int):
        """The mesh / "none" paths' relit image of a primary G-buffer whose albedo is final
        (already scaled: albedo_scale only selects the mesh's baked materials). Same outputs as
        render(); scripts/relight_budget.py passes G-buffers with GT maps swapped in."""
        from ..render import RelightEnv, relight_gbuffer

        cfg = self.cfg
        key = id(env)
        if key not in self._envs:
            self._envs = {key: (env, RelightEnv(env))}  # keep one prepared light (and env alive)
        renv = self._envs[key][1]
        mesh = self._relight_mesh(albedo_scale) if cfg.visibility == "mesh" else None
        off = self.ray_offset()
        r = relight_gbuffer(
            gb,
            mesh,
            renv,
            spp=tuple(cfg.counts),
            denoise=cfg.denoise,
            seed=seed,
            background=background,
            ray_offset=off,
        )
        a = r.alpha[..., None]
        noisy = torch.where(r.mask[..., None], a * (r.direct + r.indirect) + (1 - a) * background, r.image)
        return {
            "rgb": r.image,
            "rgb_noisy": noisy,
            "alpha": r.alpha,
            "albedo": r.albedo,
            "roughness": r.roughness,
            "metallic": r.metallic,
            "normal": r.normal,
        }

    def _light(self, env: EnvMap, points: Tensor, normal: Tensor):
        off = (GAUSSIAN_RAY_OFFSET if self.cfg.ray_offset is None else self.cfg.ray_offset) * self.extent

        def light(dirs: Tensor):
            p, s = dirs.shape[:2]
            o = (points + off * normal).unsqueeze(1).expand(p, s, 3).reshape(-1, 3).contiguous()
            d = dirs.reshape(-1, 3).contiguous()
            rad = env.lookup(d)
            if self.splat_tracer is not None:
                tr = self.splat_tracer.trace(o, d)
                rad = rad * (1.0 - tr["alpha"])[:, None]
            return rad.reshape(p, s, 3), torch.ones(p, s, dtype=dirs.dtype, device=dirs.device)

        return light

    @torch.no_grad()
    def render(
        self,
        cam: Camera,
        env: EnvMap,
        background: float = 1.0,
        albedo_scale: Tensor | None = None,
        seed: int = 0,
    ) -> dict[str, Tensor]:
        """Relit image of one camera. Returns [H,W,·] maps: rgb (linear, on background), alpha,
        albedo, roughness, metallic, normal, and rgb_noisy (before denoising)."""
        cfg = self.cfg
        if cfg.visibility in ("mesh", "none"):
            return self._render_with_irgspp_render(cam, env, background, albedo_scale, seed)
        gb = render_gbuffer(self.g, cam, background, albedo_scale=albedo_scale)
        h, w = gb.alpha.shape
        fg = (gb.alpha.reshape(-1) > 0).nonzero()[:, 0]
        rad = torch.zeros(h * w, 3, device=gb.alpha.device)
        sampler = env.sampler() if cfg.counts[2] > 0 else None
        for s in range(0, fg.numel(), cfg.chunk):
            pix = fg[s : s + cfg.chunk]
            xy = torch.stack([pix % w, pix // w], -1).to(torch.float32) + 0.5
            pts = cam.unproject(xy, gb.depth.reshape(-1)[pix])
            n = gb.normal.reshape(-1, 3)[pix]
            rad[pix] = mis_estimate(
                n,
                gb.wo.reshape(-1, 3)[pix],
                gb.albedo.reshape(-1, 3)[pix],
                gb.roughness.reshape(-1)[pix],
                gb.metallic.reshape(-1)[pix],
                self._light(env, pts, n),
                cfg.counts,
                seed,
                light_sampler=sampler,
                pixel=pix,
            )
        rad = rad.reshape(h, w, 3)
        noisy = rad
        if cfg.denoise:
            from ..denoise import denoise

            mask = gb.alpha > 0.5
            rad = denoise(
                rad, torch.where(mask, gb.depth, torch.zeros_like(gb.depth)), gb.normal, gb.albedo, mask
            )
        a = gb.alpha[..., None]
        return {
            "rgb": rad * a + (1 - a) * background,
            "rgb_noisy": noisy * a + (1 - a) * background,
            "alpha": gb.alpha,
            "albedo": gb.albedo,
            "roughness": gb.roughness,
            "metallic": gb.metallic,
            "normal": gb.normal,
        }


def relight_view(g, cfg, extent, cam, env, mesh_cameras=None, **kw) -> dict[str, Tensor]:
    """One-shot convenience: build a Relighter and render one view (see Relighter.render)."""
    return Relighter(g, cfg, extent, mesh_cameras).render(cam, env, **kw)
