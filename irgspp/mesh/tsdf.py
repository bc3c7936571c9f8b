"""TSDF fusion of per-view depth maps and marching-cubes mesh extraction.

The 2DGS recipe: render z-depth for every training view, fuse it into a truncated signed distance
field with voxel = depth_trunc / 512 and sdf_trunc = 5 voxels, mask the background, extract the
zero level set with marching cubes and keep the largest connected component.

Two backends:

- ``"torch"``: a dense voxel grid on the device of the depth maps (GPU or CPU). Every voxel centre
  is projected into each view; where the view sees a surface (depth > 0, < depth_trunc, inside
  the mask) and the voxel is in front of it or at most sdf_trunc behind it, the truncated value
  min(1, (depth - z) / sdf_trunc) enters a running average with weight 1 (Open3D's rule).
  Marching cubes is scikit-image's, on observed voxels only.
- ``"open3d"``: Open3D's ``UniformTSDFVolume`` (``open3d==0.19.0``; 0.20's ScalableTSDFVolume
  returns empty meshes), for comparison.

Depth here is camera-space z (distance along the optical axis), as ``Camera.project`` returns.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from ..camera import Camera

__all__ = [
    "TSDFVolume",
    "TriMesh",
    "fuse_depth_maps",
    "keep_largest_component",
    "recipe_voxel_size",
    "VOXELS_PER_DEPTH_TRUNC",
    "SDF_TRUNC_VOXELS",
]

# 2DGS mesh extraction (render.py, "--voxel_size -1"): voxel = depth_trunc / 512 resolves the
# object at about 1/512 of the working depth range, and a truncation band of 5 voxels is wide
# enough for depth noise of a few voxels yet thin enough not to merge nearby surfaces.
VOXELS_PER_DEPTH_TRUNC = 512
SDF_TRUNC_VOXELS = 5.0
# Voxels processed per step of the torch backend (bounds the memory of one view's update).
_VOXEL_CHUNK = 1 << 23
# The default bounds (from the unprojected depth) are padded by this many sdf_trunc.
_BOUNDS_PAD_TRUNCS = 1.5
# Marching cubes needs at least 2 voxels along each axis.
_MIN_DIM = 2


class TriMesh(NamedTuple):
    """vertices [V,3] float32, faces [F,3] int64, colors [V,3] float32 in [0,1] or None."""

    vertices: Tensor
    faces: Tensor
    colors: Tensor | None


def recipe_voxel_size(depth_trunc: float) -> tuple[float, float]:
    """(voxel_size, sdf_trunc) of the 2DGS recipe for a depth truncation distance."""
    if not (isinstance(depth_trunc, (int, float)) and math.isfinite(depth_trunc) and depth_trunc > 0):
        raise ValueError(f"depth_trunc must be a finite number > 0, got {depth_trunc!r}")
    voxel = float(depth_trunc) / VOXELS_PER_DEPTH_TRUNC
    return voxel, SDF_TRUNC_VOXELS * voxel


def _check_view(depth, camera, mask, color) -> tuple[Tensor, Tensor | None, Tensor | None]:
    if not isinstance(camera, Camera):
        raise TypeError(f"camera must be an irgspp.camera.Camera, got {type(camera).__name__}")
    H, W = camera.height, camera.width
    if not isinstance(depth, Tensor) or not depth.is_floating_point():
        raise TypeError(f"depth must be a float tensor [H,W] = [{H},{W}], got {type(depth).__name__}")
    if depth.dim() == 3 and depth.shape[-1] == 1:
        depth = depth[..., 0]
    if tuple(depth.shape) != (H, W):
        raise ValueError(
            f"depth must have shape [H,W] = [{H},{W}] (the camera's size), got {list(depth.shape)}"
        )
    if mask is not None:
        if not isinstance(mask, Tensor) or tuple(mask.shape[:2]) != (H, W) or mask.dim() not in (2, 3):
            raise ValueError(f"mask must be a [H,W] = [{H},{W}] tensor, got {getattr(mask, 'shape', mask)}")
        mask = (mask[..., 0] if mask.dim() == 3 else mask).to(depth.device)
        mask = mask if mask.dtype == torch.bool else mask > 0.5
    if color is not None:
        if not isinstance(color, Tensor) or tuple(color.shape) != (H, W, 3):
            raise ValueError(
                f"color must be a [H,W,3] = [{H},{W},3] tensor, got {getattr(color, 'shape', color)}"
            )
        color = color.to(depth.device, torch.float32)
    return depth, mask, color


class TSDFVolume:
    """Dense TSDF grid over the box [bounds_min, bounds_max] (torch backend).

    bounds_min, bounds_max: [3] world box; voxel_size: edge length; sdf_trunc: truncation band
    (default SDF_TRUNC_VOXELS voxels); depth_trunc: depths at or beyond it are ignored;
    with_color: also average per-view colours. Storage is [X,Y,Z] float32 tsdf / weight
    (+ [X,Y,Z,3] colour) on ``device``; voxel (i, j, k) has its centre at
    bounds_min + (i + 0.5, j + 0.5, k + 0.5) * voxel_size.
    """

    def __init__(
        self,
        bounds_min,
        bounds_max,
        voxel_size: float,
        sdf_trunc: float | None = None,
        depth_trunc: float = math.inf,
        with_color: bool = False,
        device: torch.device | str = "cpu",
    ) -> None:
        lo = torch.as_tensor(bounds_min, dtype=torch.float64).flatten().cpu()
        hi = torch.as_tensor(bounds_max, dtype=torch.float64).flatten().cpu()
        if (
            lo.shape != (3,)
            or hi.shape != (3,)
            or not bool(torch.isfinite(lo).all() & torch.isfinite(hi).all())
        ):
            raise ValueError(f"bounds_min / bounds_max must be finite [3], got {lo.tolist()} / {hi.tolist()}")
        if not bool((hi > lo).all()):
            raise ValueError(
                f"bounds_max must exceed bounds_min on every axis, got {lo.tolist()} / {hi.tolist()}"
            )
        if not (isinstance(voxel_size, (int, float)) and math.isfinite(voxel_size) and voxel_size > 0):
            raise ValueError(f"voxel_size must be a finite number > 0, got {voxel_size!r}")
        sdf_trunc = SDF_TRUNC_VOXELS * voxel_size if sdf_trunc is None else sdf_trunc
        if not (isinstance(sdf_trunc, (int, float)) and math.isfinite(sdf_trunc) and sdf_trunc > 0):
            raise ValueError(f"sdf_trunc must be a finite number > 0, got {sdf_trunc!r}")
        dims = torch.ceil((hi - lo) / voxel_size).long().clamp(min=_MIN_DIM)
        n = int(dims.prod())
        if n > 2**31:
            raise ValueError(
                f"TSDF grid {dims.tolist()} has {n} voxels (> 2^31); "
                "use a larger voxel_size or tighter bounds"
            )
        self.origin = lo.to(torch.float32)
        self.voxel_size = float(voxel_size)
        self.sdf_trunc = float(sdf_trunc)
        self.depth_trunc = float(depth_trunc)
        self.dims = tuple(int(d) for d in dims)
        self.device = torch.device(device)
        self.tsdf = torch.ones(self.dims, dtype=torch.float32, device=self.device)
        self.weight = torch.zeros(self.dims, dtype=torch.float32, device=self.device)
        self.color = (
            torch.zeros((*self.dims, 3), dtype=torch.float32, device=self.device) if with_color else None
        )

    def _centres(self, start: int, stop: int) -> Tensor:
        """World centres [n,3] of flat voxel indices [start, stop) (cached for one-chunk grids)."""
        if (
            start == 0
            and getattr(self, "_centre_cache", None) is not None
            and self._centre_cache.shape[0] == stop
        ):
            return self._centre_cache
        X, Y, Z = self.dims
        idx = torch.arange(start, stop, device=self.device)
        k = idx % Z
        j = (idx // Z) % Y
        i = idx // (Y * Z)
        ijk = torch.stack([i, j, k], -1).to(torch.float32) + 0.5
        out = self.origin.to(self.device) + ijk * self.voxel_size
        if start == 0 and stop == self.tsdf.numel():
            self._centre_cache = out
        return out

    @torch.no_grad()
    def integrate(
        self, depth: Tensor, camera: Camera, mask: Tensor | None = None, color: Tensor | None = None
    ):
        """Fuse one view. depth: [H,W] float camera-space z (<= 0 or non-finite = no surface);
        mask: optional [H,W] bool (False = background, ignored); color: optional [H,W,3] in [0,1]
        (needs with_color=True)."""
        depth, mask, color = _check_view(depth, camera, mask, color)
        if color is not None and self.color is None:
            raise ValueError("color given but the volume was made with with_color=False")
        depth = depth.to(self.device, torch.float32)
        cam = camera.to(self.device)
        R, t, K = cam.rotation, cam.translation, cam.K
        H, W = cam.height, cam.width
        valid_px = torch.isfinite(depth) & (depth > 0) & (depth < self.depth_trunc)
        if mask is not None:
            valid_px &= mask.to(self.device)
        dflat = torch.where(valid_px, depth, torch.zeros_like(depth)).reshape(-1)
        cflat = color.to(self.device).reshape(-1, 3) if color is not None else None
        tsdf, weight = self.tsdf.view(-1), self.weight.view(-1)
        col = self.color.view(-1, 3) if self.color is not None else None
        n = tsdf.numel()
        for s in range(0, n, _VOXEL_CHUNK):
            e = min(s + _VOXEL_CHUNK, n)
            pc = self._centres(s, e) @ R.T + t
            z = pc[:, 2]
            zs = torch.where(z > 0, z, torch.ones_like(z))
            yn = pc[:, 1] / zs
            u = K[0, 0] * (pc[:, 0] / zs) + K[0, 1] * yn + K[0, 2]
            v = K[1, 1] * yn + K[1, 2]
            iu = torch.floor(u)
            iv = torch.floor(v)
            inside = (z > 0) & (iu >= 0) & (iu < W) & (iv >= 0) & (iv < H)
            pix = torch.where(inside, iv * W + iu, torch.zeros_like(iu)).long()
            d = dflat[pix]
            sdf = d - z
            upd = inside & (d > 0) & (sdf >= -self.sdf_trunc)
            val = torch.clamp(sdf / self.sdf_trunc, max=1.0)
            w_old = weight[s:e]
            w_new = w_old + upd.to(torch.float32)
            w_div = torch.where(upd, w_new, torch.ones_like(w_new))
            tsdf[s:e] = torch.where(upd, (tsdf[s:e] * w_old + val) / w_div, tsdf[s:e])
            if col is not None and cflat is not None:
                c = cflat[pix]
                col[s:e] = torch.where(
                    upd[:, None], (col[s:e] * w_old[:, None] + c) / w_div[:, None], col[s:e]
                )
            weight[s:e] = w_new

    @torch.no_grad()
    def extract_mesh(self, keep_largest: bool = True) -> TriMesh:
        """Marching cubes of the zero level set over observed voxels (scikit-image).

        Faces are wound so normals point outwards (towards positive TSDF, the observed free
        space). Returns TriMesh on the volume's device; raises RuntimeError if nothing was seen.
        """
        from skimage.measure import marching_cubes

        observed = (self.weight > 0).cpu().numpy()
        vol = self.tsdf.cpu().numpy()
        if not observed.any() or vol[observed].min() > 0 or vol[observed].max() < 0:
            raise RuntimeError(
                "TSDF has no zero crossing: no view saw a surface inside the bounds (check the depth "
                "units, depth_trunc, masks and bounds)"
            )
        # scikit-image's default winding ("descent") orients faces towards decreasing values...
        # of -tsdf; with our sign (positive outside) its faces already point outwards.
        verts, faces, _, _ = marching_cubes(vol, level=0.0, mask=observed, allow_degenerate=False)
        colors = None
        if self.color is not None:
            colors = _sample_grid(self.color, verts)
        verts_t = torch.from_numpy(verts.astype(np.float32))
        mesh = TriMesh(
            (verts_t + 0.5) * self.voxel_size + self.origin,
            torch.from_numpy(faces.astype(np.int64)),
            colors,
        )
        if keep_largest:
            mesh = keep_largest_component(mesh)
        return TriMesh(
            mesh.vertices.to(self.device),
            mesh.faces.to(self.device),
            None if mesh.colors is None else mesh.colors.to(self.device),
        )


def _sample_grid(grid: Tensor, ijk: np.ndarray) -> Tensor:
    """Trilinear samples [V,C] of grid [X,Y,Z,C] at continuous voxel-index coordinates [V,3]."""
    X, Y, Z, C = grid.shape
    vol = grid.permute(3, 0, 1, 2)[None].cpu()  # [1,C,D=X,H=Y,W=Z]
    p = torch.from_numpy(ijk.astype(np.float32))
    scale = torch.tensor([max(Z - 1, 1), max(Y - 1, 1), max(X - 1, 1)], dtype=torch.float32)
    g = p[:, [2, 1, 0]] / scale * 2 - 1  # grid_sample wants (W, H, D) order
    out = torch.nn.functional.grid_sample(vol, g.view(1, -1, 1, 1, 3), align_corners=True)
    return out.view(C, -1).T.contiguous()


def keep_largest_component(mesh: TriMesh) -> TriMesh:
    """The connected component (through shared vertices) with the most faces; unused vertices
    are dropped and faces re-indexed."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    f = mesh.faces.cpu().numpy()
    nv = mesh.vertices.shape[0]
    if f.shape[0] == 0:
        return mesh
    rows = np.concatenate([f[:, 0], f[:, 1], f[:, 2]])
    cols = np.concatenate([f[:, 1], f[:, 2], f[:, 0]])
    graph = coo_matrix((np.ones(rows.shape[0], np.int8), (rows, cols)), shape=(nv, nv))
    _, label = connected_components(graph, directed=False)
    face_label = label[f[:, 0]]
    best = np.bincount(face_label).argmax()
    keep_f = face_label == best
    used = np.zeros(nv, bool)
    used[f[keep_f].reshape(-1)] = True
    remap = -np.ones(nv, np.int64)
    remap[used] = np.arange(int(used.sum()))
    faces = torch.from_numpy(remap[f[keep_f]])
    keep_v = torch.from_numpy(used)
    colors = None if mesh.colors is None else mesh.colors.cpu()[keep_v]
    return TriMesh(mesh.vertices.cpu()[keep_v], faces, colors)


def _depth_bounds(depths, cameras, masks, depth_trunc) -> tuple[Tensor, Tensor]:
    lo = torch.full((3,), math.inf, dtype=torch.float64)
    hi = torch.full((3,), -math.inf, dtype=torch.float64)
    for i, (d, cam) in enumerate(zip(depths, cameras, strict=True)):
        m = masks[i] if masks is not None else None
        d, m, _ = _check_view(d, cam, m, None)
        ok = torch.isfinite(d) & (d > 0) & (d < depth_trunc)
        if m is not None:
            ok &= m
        if not bool(ok.any()):
            continue
        cam = cam.to(d.device)
        pix = torch.nonzero(ok).flip(-1).to(torch.float32) + 0.5
        pts = cam.unproject(pix, d[ok])
        lo = torch.minimum(lo, pts.amin(0).double().cpu())
        hi = torch.maximum(hi, pts.amax(0).double().cpu())
    if not bool(torch.isfinite(lo).all()):
        raise ValueError("no valid depth in any view (all <= 0, non-finite, masked or >= depth_trunc)")
    return lo, hi


def fuse_depth_maps(
    depths: Sequence[Tensor],
    cameras: Sequence[Camera],
    masks: Sequence[Tensor] | None = None,
    colors: Sequence[Tensor] | None = None,
    depth_trunc: float | None = None,
    voxel_size: float | None = None,
    sdf_trunc: float | None = None,
    bounds: tuple | None = None,
    backend: str = "torch",
    keep_largest: bool = True,
    progress: bool = False,
) -> TriMesh:
    """TSDF-fuse C views and extract a mesh (2DGS recipe by default).

    depths: C tensors [H,W] float camera-space z (<= 0 / non-finite = background); cameras: C
    Cameras; masks: optional C [H,W] bool (False = background); colors: optional C [H,W,3] in
    [0,1] (vertex colours are then returned). depth_trunc: depths >= it are ignored (default:
    1.01 x the largest valid depth); voxel_size / sdf_trunc default to the recipe
    (depth_trunc / 512, 5 voxels). bounds: (min [3], max [3]) of the grid, default the box of all
    unprojected valid depths padded by 1.5 sdf_trunc. backend: "torch" (grid on the device of
    depths[0]) or "open3d". Returns TriMesh (vertices on the depths' device).
    """
    if backend not in ("torch", "open3d"):
        raise ValueError(f"backend must be 'torch' or 'open3d', got {backend!r}")
    depths, cameras = list(depths), list(cameras)
    if len(depths) == 0 or len(depths) != len(cameras):
        raise ValueError(
            f"need one camera per depth map and >= 1 view, got {len(depths)} depths, {len(cameras)} cameras"
        )
    for name, seq in (("masks", masks), ("colors", colors)):
        if seq is not None and len(seq) != len(depths):
            raise ValueError(f"{name}: expected {len(depths)} entries (one per view), got {len(seq)}")
    if depth_trunc is None:
        dmax = 0.0
        for i, d in enumerate(depths):
            ok = torch.isfinite(d) & (d > 0)
            if masks is not None:
                ok &= masks[i].to(d.device).bool().reshape(ok.shape)
            if bool(ok.any()):
                dmax = max(dmax, float(d[ok].max()))
        if dmax <= 0:
            raise ValueError("no valid depth in any view (all <= 0, non-finite or masked)")
        depth_trunc = 1.01 * dmax
    rv, rt = recipe_voxel_size(depth_trunc)
    voxel_size = rv if voxel_size is None else voxel_size
    sdf_trunc = SDF_TRUNC_VOXELS * voxel_size if sdf_trunc is None else sdf_trunc
    if bounds is None:
        lo, hi = _depth_bounds(depths, cameras, masks, depth_trunc)
        pad = _BOUNDS_PAD_TRUNCS * sdf_trunc
        bounds = (lo - pad, hi + pad)
    if backend == "open3d":
        from .open3d_backend import fuse_open3d

        return fuse_open3d(
            depths, cameras, masks, colors, depth_trunc, voxel_size, sdf_trunc, bounds, keep_largest
        )
    vol = TSDFVolume(
        bounds[0],
        bounds[1],
        voxel_size,
        sdf_trunc,
        depth_trunc,
        with_color=colors is not None,
        device=depths[0].device,
    )
    views = range(len(depths))
    if progress:
        from tqdm import tqdm

        views = tqdm(views, desc="TSDF fusion")
    for i in views:
        vol.integrate(
            depths[i], cameras[i], None if masks is None else masks[i], None if colors is None else colors[i]
        )
    return vol.extract_mesh(keep_largest=keep_largest)
