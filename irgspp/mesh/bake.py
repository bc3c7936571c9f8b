"""Per-vertex materials and mesh PLY I/O.

Materials (albedo [3], roughness, metallic, normal, ...) are baked at mesh vertices either

- from rasterized material maps (``bake_from_views``): every vertex is projected into each view;
  where it is visible (its depth agrees with the view's depth map) the map value at its pixel
  enters a weighted average, weight = cosine between the vertex normal and the direction to the
  camera (grazing views are blurry in the maps) — or
- from the Gaussians (``bake_from_points``): a Gaussian-kernel average over the k nearest splat
  centres.

``save_mesh_ply`` writes vertex positions, normals, albedo (float, plus an 8-bit sRGB copy as
red/green/blue so viewers and trimesh show colour), roughness and metallic; ``load_mesh_ply``
reads them back.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

from ..camera import Camera

__all__ = ["vertex_normals", "bake_from_views", "bake_from_points", "save_mesh_ply", "load_mesh_ply"]

# Default visibility tolerance of bake_from_views, relative to the vertex depth: a mesh from TSDF
# fusion lies within ~1 voxel (depth_trunc/512 ~ 0.2% of the depth range) of the rendered depth.
DEPTH_TOL_REL = 0.01
# Views seeing a vertex at a cosine below this are skipped (the map is smeared there).
MIN_VIEW_COS = 0.05


def _check_vf(vertices, faces=None):
    if not isinstance(vertices, Tensor) or not vertices.is_floating_point() or vertices.dim() != 2:
        raise TypeError(
            f"vertices must be a float tensor [V,3], got {getattr(vertices, 'shape', type(vertices))}"
        )
    if vertices.shape[1] != 3 or vertices.shape[0] == 0:
        raise ValueError(f"vertices must have shape [V,3] with V >= 1, got {list(vertices.shape)}")
    if faces is not None:
        if (
            not isinstance(faces, Tensor)
            or faces.is_floating_point()
            or faces.dim() != 2
            or faces.shape[1] != 3
        ):
            raise ValueError(
                f"faces must be an integer tensor [F,3], got {getattr(faces, 'shape', type(faces))}"
            )
        if faces.numel() and (int(faces.min()) < 0 or int(faces.max()) >= vertices.shape[0]):
            raise ValueError(f"faces index out of range [0, {vertices.shape[0] - 1}]")


def vertex_normals(vertices: Tensor, faces: Tensor) -> Tensor:
    """Area-weighted unit vertex normals [V,3] of a mesh (vertices [V,3], faces [F,3]); 0 for
    vertices in no face."""
    _check_vf(vertices, faces)
    f = faces.long()
    v = vertices
    fn = torch.linalg.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # length = 2 area
    n = torch.zeros_like(v)
    for c in range(3):
        n.index_add_(0, f[:, c], fn)
    return n / n.norm(dim=-1, keepdim=True).clamp_min(1e-30)


@torch.no_grad()
def bake_from_views(
    vertices: Tensor,
    normals: Tensor | None,
    cameras: Sequence[Camera],
    maps: Sequence[Tensor],
    depths: Sequence[Tensor],
    depth_tol: float | None = None,
    fill_unseen: bool = True,
) -> tuple[Tensor, Tensor]:
    """Average per-view material maps at the vertices that each view sees.

    vertices: [V,3]; normals: [V,3] unit vertex normals (None: weight 1 for every visible view);
    cameras: C Cameras; maps: C tensors [H,W,A] (e.g. albedo|roughness|metallic stacked);
    depths: C [H,W] camera-space z of the same renders (<= 0 = background); depth_tol: absolute
    visibility tolerance (default DEPTH_TOL_REL x the vertex depth). fill_unseen: vertices seen
    by no view take the value of the nearest seen vertex.
    Returns (attrs [V,A] float32, weight [V] float32 = summed view weights, 0 where unseen).
    """
    _check_vf(vertices)
    if not (len(cameras) == len(maps) == len(depths)) or len(cameras) == 0:
        raise ValueError(
            f"need C >= 1 cameras, maps and depths, got {len(cameras)}, {len(maps)}, {len(depths)}"
        )
    dev = vertices.device
    A = maps[0].shape[-1]
    acc = torch.zeros(vertices.shape[0], A, dtype=torch.float32, device=dev)
    wsum = torch.zeros(vertices.shape[0], dtype=torch.float32, device=dev)
    for cam, m, d in zip(cameras, maps, depths, strict=True):
        H, W = cam.height, cam.width
        if m.dim() != 3 or tuple(m.shape[:2]) != (H, W) or m.shape[2] != A:
            raise ValueError(f"maps must be [H,W,A] = [{H},{W},{A}] for every view, got {list(m.shape)}")
        if tuple(d.shape[-2:]) != (H, W):
            raise ValueError(f"depths must be [H,W] = [{H},{W}], got {list(d.shape)}")
        cam = cam.to(dev)
        pix, z = cam.project(vertices.float())
        iu, iv = torch.floor(pix[:, 0]).long(), torch.floor(pix[:, 1]).long()
        inside = (z > 0) & (iu >= 0) & (iu < W) & (iv >= 0) & (iv < H)
        flat = torch.where(inside, iv * W + iu, torch.zeros_like(iu))
        dz = d.to(dev, torch.float32).reshape(-1)[flat]
        tol = depth_tol if depth_tol is not None else DEPTH_TOL_REL * z.abs()
        vis = inside & (dz > 0) & ((dz - z).abs() <= tol)
        w = vis.to(torch.float32)
        if normals is not None:
            to_cam = cam.center[None] - vertices.float()
            cos = (normals.float() * to_cam).sum(-1) / to_cam.norm(dim=-1).clamp_min(1e-30)
            w = torch.where(cos > MIN_VIEW_COS, w * cos, torch.zeros_like(w))
        vals = m.to(dev, torch.float32).reshape(-1, A)[flat]
        acc += w[:, None] * vals
        wsum += w
    out = acc / wsum.clamp_min(1e-30)[:, None]
    seen = wsum > 0
    if fill_unseen and bool(seen.any()) and not bool(seen.all()):
        out = _fill_nearest(vertices, out, seen)
    return out, wsum


def _fill_nearest(vertices: Tensor, values: Tensor, known: Tensor) -> Tensor:
    from scipy.spatial import cKDTree

    v = vertices.detach().cpu().double().numpy()
    k = known.cpu().numpy()
    _, idx = cKDTree(v[k]).query(v[~k])
    src = torch.from_numpy(np.nonzero(k)[0][idx]).to(values.device)
    out = values.clone()
    out[~known] = values[src]
    return out


@torch.no_grad()
def bake_from_points(
    vertices: Tensor, points: Tensor, attrs: Tensor, k: int = 8, sigma: float | None = None
) -> Tensor:
    """Per-vertex attributes from nearby points (Gaussian centres) by a kernel-weighted kNN mean.

    vertices: [V,3]; points: [N,3] splat centres; attrs: [N,A] their values (albedo, roughness,
    ...; activated, not logits); k: neighbours (capped at N); sigma: kernel width (default: the
    median distance from a vertex to its nearest point, which adapts to the splat density).
    Returns [V,A] float32 on the vertices' device. Weights exp(-d^2 / (2 sigma^2)) are
    normalised per vertex; the nearest point always gets weight >= exp(-1/2)-relative, so no
    vertex is left undefined.
    """
    from scipy.spatial import cKDTree

    _check_vf(vertices)
    if not isinstance(points, Tensor) or points.dim() != 2 or points.shape[1] != 3 or points.shape[0] == 0:
        raise ValueError(
            f"points must be a non-empty [N,3] tensor, got {getattr(points, 'shape', type(points))}"
        )
    if not isinstance(attrs, Tensor) or attrs.dim() != 2 or attrs.shape[0] != points.shape[0]:
        raise ValueError(
            f"attrs must be [N,A] with N = {points.shape[0]}, got {getattr(attrs, 'shape', type(attrs))}"
        )
    if isinstance(k, bool) or not isinstance(k, int) or k < 1:
        raise ValueError(f"k must be an int >= 1, got {k!r}")
    k = min(k, points.shape[0])
    tree = cKDTree(points.detach().cpu().double().numpy())
    dist, idx = tree.query(vertices.detach().cpu().double().numpy(), k=k)
    dist = np.asarray(dist).reshape(vertices.shape[0], k)
    idx = np.asarray(idx).reshape(vertices.shape[0], k)
    s = float(np.median(dist[:, 0])) if sigma is None else float(sigma)
    s = max(s, 1e-12)
    # Relative to the nearest neighbour, so far-away vertices still get finite weights.
    w = np.exp(-(dist**2 - dist[:, :1] ** 2) / (2 * s * s))
    w /= w.sum(1, keepdims=True)
    a = attrs.detach().cpu().double().numpy()
    out = (w[..., None] * a[idx]).sum(1)
    return torch.from_numpy(out).to(vertices.device, torch.float32)


# ----------------------------------------------------------------------------------------------
# PLY I/O


def _srgb8(linear: np.ndarray) -> np.ndarray:
    x = np.clip(linear, 0.0, 1.0)
    s = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    return np.round(s * 255).astype(np.uint8)


def save_mesh_ply(
    path: str,
    vertices: Tensor,
    faces: Tensor,
    normals: Tensor | None = None,
    albedo: Tensor | None = None,
    roughness: Tensor | None = None,
    metallic: Tensor | None = None,
    binary: bool = True,
) -> None:
    """Write a triangle mesh with per-vertex attributes as PLY (atomically: temp file + rename).

    vertices [V,3], faces [F,3] int, normals [V,3], albedo [V,3] linear in [0,1] (also written as
    8-bit sRGB red/green/blue), roughness [V] or [V,1], metallic [V] or [V,1].
    """
    from plyfile import PlyData, PlyElement

    _check_vf(vertices, faces)
    V = vertices.shape[0]
    fields = [("x", "f4"), ("y", "f4"), ("z", "f4")]
    cols = {"x": vertices[:, 0], "y": vertices[:, 1], "z": vertices[:, 2]}

    def _attr(name, t, width):
        if t is None:
            return None
        if not isinstance(t, Tensor):
            raise TypeError(f"{name} must be a tensor, got {type(t).__name__}")
        t = t.reshape(V, -1) if t.numel() == V * width else t
        if tuple(t.shape) != (V, width):
            raise ValueError(f"{name} must have shape [V,{width}] = [{V},{width}], got {list(t.shape)}")
        if not bool(torch.isfinite(t).all()):
            raise ValueError(f"{name} contains NaN or inf")
        return t.detach().cpu().float().numpy()

    n = _attr("normals", normals, 3)
    a = _attr("albedo", albedo, 3)
    r = _attr("roughness", roughness, 1)
    m = _attr("metallic", metallic, 1)
    if n is not None:
        fields += [("nx", "f4"), ("ny", "f4"), ("nz", "f4")]
        cols.update(nx=n[:, 0], ny=n[:, 1], nz=n[:, 2])
    if a is not None:
        rgb = _srgb8(a)
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
        fields += [("albedo_r", "f4"), ("albedo_g", "f4"), ("albedo_b", "f4")]
        cols.update(
            red=rgb[:, 0],
            green=rgb[:, 1],
            blue=rgb[:, 2],
            albedo_r=a[:, 0],
            albedo_g=a[:, 1],
            albedo_b=a[:, 2],
        )
    if r is not None:
        fields.append(("roughness", "f4"))
        cols["roughness"] = r[:, 0]
    if m is not None:
        fields.append(("metallic", "f4"))
        cols["metallic"] = m[:, 0]
    vert = np.empty(V, dtype=fields)
    for k, v in cols.items():
        vert[k] = v.detach().cpu().numpy() if isinstance(v, Tensor) else v
    f = faces.detach().cpu().numpy().astype(np.int32)
    face = np.empty(f.shape[0], dtype=[("vertex_indices", "i4", (3,))])
    face["vertex_indices"] = f
    data = PlyData([PlyElement.describe(vert, "vertex"), PlyElement.describe(face, "face")], text=not binary)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = f"{path}.tmp{os.getpid()}"
    try:
        data.write(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def load_mesh_ply(path: str) -> dict[str, Tensor]:
    """Read a PLY written by ``save_mesh_ply`` (or any triangle PLY).

    Returns a dict with "vertices" [V,3] float32, "faces" [F,3] int64 and, when present,
    "normals" [V,3], "albedo" [V,3], "roughness" [V], "metallic" [V] (float32).
    """
    from plyfile import PlyData

    if not os.path.exists(path):
        raise FileNotFoundError(f"no mesh at {path}")
    ply = PlyData.read(path)
    v = ply["vertex"].data
    names = set(v.dtype.names)
    out = {"vertices": torch.from_numpy(np.stack([v["x"], v["y"], v["z"]], -1).astype(np.float32))}
    fdata = ply["face"].data
    key = "vertex_indices" if "vertex_indices" in fdata.dtype.names else fdata.dtype.names[0]
    out["faces"] = torch.from_numpy(np.stack([np.asarray(x, np.int64) for x in fdata[key]]).reshape(-1, 3))
    if {"nx", "ny", "nz"} <= names:
        out["normals"] = torch.from_numpy(np.stack([v["nx"], v["ny"], v["nz"]], -1).astype(np.float32))
    if {"albedo_r", "albedo_g", "albedo_b"} <= names:
        out["albedo"] = torch.from_numpy(
            np.stack([v["albedo_r"], v["albedo_g"], v["albedo_b"]], -1).astype(np.float32)
        )
    for k in ("roughness", "metallic"):
        if k in names:
            out[k] = torch.from_numpy(np.ascontiguousarray(v[k], dtype=np.float32))
    return out
