"""Helpers shared by the two training stages, relighting and evaluation.

- ``TrainData``: the training / test views of a Scene as tensors on one device (photos composited
  on the config's background, masks), loaded once.
- ``visual_hull_points``: initial splat centres inside the visual hull of the training masks.
- ``visual_hull_normals``: outward normals of that hull's surface near given points (initial
  splat orientations).
- ``LearnedEnv``: a lat-long environment map stored as log-radiance (positive by construction).
- ``render_gbuffer``: one rasterization pass returning the maps every stage uses.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

import torch
from torch import Tensor

from ..camera import Camera
from ..envmap import EnvMap
from ..gaussians import Gaussians2D
from ..numerics import linear_to_srgb, safe_normalize
from ..raster import RasterOutput, rasterize
from ..shading.sampling import unit_z_like

__all__ = [
    "TrainData",
    "load_train_data",
    "visual_hull_points",
    "visual_hull_normals",
    "random_quats_about",
    "LearnedEnv",
    "GBuffer",
    "render_gbuffer",
    "scene_extent",
    "METALLIC_OFF_LOGIT",
]

# Metallic logit used when a config switches metallic off: sigmoid(-20) ~ 2e-9, i.e. dielectric.
METALLIC_OFF_LOGIT = -20.0
# Visual-hull sampling: candidate batches drawn before giving up on reaching init_points.
_HULL_MAX_ROUNDS = 50
_HULL_BATCH = 50_000
# visual_hull_points drops the candidates rejected so far after every this many views.
_HULL_COMPACT_EVERY = 4
# Hull normals: the signed silhouette distance of each mask is blurred by a Gaussian of this sigma
# (pixels) so that its gradient turns smoothly along the pixel staircase of a low-res silhouette;
# the soft-min temperature over views is in units of the point's mean pixel footprint: near
# a hull edge the nearest silhouette cones of two views are blended instead of jumping between them.
# Both measured on the demo's 6000 shell-init splats vs the nearest GT face normal (median angle):
# blur 0.5 / 1 / 2 / 3 px at soft-min 0.5: 4.5 / 3.9 / 4.1 / 5.1 deg; soft-min 0.05 / 0.15 / 0.3 /
# 0.5 / 2 / 8 at blur 1: 4.6 / 3.7 / 3.6 / 3.9 / 6.2 / 9.5 deg (a wide soft-min blends in cones
# that are not the nearest; a hard min follows the staircase of one view).
_HULL_NORMAL_BLUR_PX = 1.0
_HULL_NORMAL_SOFTMIN_PX = 0.3
# Points per chunk in visual_hull_normals: it holds C x chunk distances and gradients (C views).
_HULL_NORMAL_CHUNK = 16_384
# Masks whose distance transforms are held at a time (two float32 maps each, then blurred).
_EDT_CHUNK = 32


@dataclass
class TrainData:
    """Views of one scene on ``device``: cameras, photos on the background, masks.

    train_rgb / test_rgb: lists of [H,W,3] float32 linear, composited on ``background``;
    train_mask / test_mask: lists of [H,W] bool (alpha > 0.5); train_alpha: [H,W] float coverage.
    """

    scene: object
    background: float
    train_cams: list[Camera]
    train_rgb: list[Tensor]
    train_mask: list[Tensor]
    train_alpha: list[Tensor]
    test_cams: list[Camera]
    test_rgb: list[Tensor]
    test_mask: list[Tensor]
    _cache: dict = field(default_factory=dict, init=False, repr=False, compare=False)  # per-view derived maps

    @property
    def device(self) -> torch.device:
        return self.train_rgb[0].device

    def train_mask_float(self, i: int) -> Tensor:
        """Mask of training view ``i`` as float32 0/1 [H,W], computed once per view."""
        t = self._cache.get(("mask", i))
        if t is None:
            t = self._cache[("mask", i)] = self.train_mask[i].to(torch.float32)
        return t

    def train_srgb(self, i: int) -> Tensor:
        """Training photo ``i`` sRGB-encoded (linear_to_srgb of train_rgb[i]), computed once per view:
        both stages compare renders with it every iteration (the encode is ~14 ops). The cache
        holds one more copy of the training photos."""
        t = self._cache.get(("srgb", i))
        if t is None:
            with torch.no_grad():
                t = self._cache[("srgb", i)] = linear_to_srgb(self.train_rgb[i])
        return t


def load_train_data(data_cfg, device: torch.device) -> TrainData:
    """Load the scene of ``data_cfg`` (a DataConfig) onto ``device``; clear error when it is missing."""
    import os

    from ..data import load_scene

    if not os.path.isdir(data_cfg.path):
        raise FileNotFoundError(
            f"data.path: scene folder {data_cfg.path!r} does not exist; point data.path=... at a "
            "TensoIR / Blender / NeRO / COLMAP scene (the built-in ones are under assets/scenes/)"
        )
    kw = {"envmap_dir": data_cfg.envmap_dir} if data_cfg.envmap_dir else {}
    scene = load_scene(
        data_cfg.path, format=data_cfg.format, resolution=data_cfg.resolution, device=device, **kw
    )
    if not scene.frames.get("train"):
        raise ValueError(f"{data_cfg.path}: the scene has no training views")
    bg = float(data_cfg.background)
    for name in ("train", "test"):
        scene.preload(name)  # the photos decoded by a thread pool (100 views at 800²: seconds)

    def split(name):
        cams = list(scene.cameras.get(name, []))
        rgb = [scene.rgb_on(name, i, bg) for i in range(len(cams))]
        mask = [scene.mask(name, i) for i in range(len(cams))]
        return cams, rgb, mask

    tc, tr, tm = split("train")
    ta = [scene.alpha("train", i) for i in range(len(tc))]
    ec, er, em = split("test")
    return TrainData(scene, bg, tc, tr, tm, ta, ec, er, em)


def visual_hull_points(
    cameras: list[Camera],
    masks: list[Tensor],
    n: int,
    generator: torch.Generator,
    images: list[Tensor] | None = None,
    shell: float = 0.0,
) -> tuple[Tensor, Tensor]:
    """n points inside the visual hull of the masks (inside the mask of every view that sees them).

    cameras: C Cameras; masks: C [H,W] bool; images: optional C [H,W,3] for initial colours.
    shell: 0 = anywhere in the hull; > 0 = only within this distance (scene units) of the hull's
    surface, estimated per point as min over views of (pixel distance to the mask's background) ×
    depth / focal length (the distance to that view's silhouette cone, to first order); the shell
    is at least half a pixel footprint (depth / focal length / 2) of the view, since the masks
    cannot resolve a thinner one.
    The search box is centred on the point closest to all optical axes, half size the smallest
    camera distance to it times tan(fov_x / 2); a point must fall inside at least half the images.
    Returns (points [n,3], colours [n,3]) on the masks' device.
    Raises ValueError when the masks admit no point (empty or inconsistent masks).
    """
    dev = masks[0].device
    c = torch.stack([cam.center.to(dev, torch.float32) for cam in cameras])
    f = torch.stack([cam.forward.to(dev, torch.float32) for cam in cameras])
    # Least-squares point nearest to all optical axes: sum (I - f f^T) p = sum (I - f f^T) c.
    eye = torch.eye(3, device=dev)
    proj = eye[None] - f[:, :, None] * f[:, None, :]
    centre = torch.linalg.lstsq(proj.sum(0), (proj @ c[:, :, None]).sum(0)).solution[:, 0]
    # Anything every view sees whole lies within distance·tan(fov/2) of the centre.
    dist = (c - centre).norm(dim=-1)
    half = min(float(d) * math.tan(0.5 * cam.fov_x) for d, cam in zip(dist, cameras, strict=True))
    if shell < 0:
        raise ValueError(f"shell: expected a distance >= 0 (scene units), got {shell}")
    edt = _mask_edt(masks) if shell > 0 else None
    pts, cols = [], []
    have = 0
    # Objects fill a few percent of the box: ~30 candidates per wanted point.
    batch = int(min(max(30 * n, 4096), _HULL_BATCH))
    for _ in range(_HULL_MAX_ROUNDS):
        cand = centre + (torch.rand(batch, 3, generator=generator, device="cpu").to(dev) * 2 - 1) * half
        keep = torch.ones(cand.shape[0], dtype=torch.bool, device=dev)
        n_in = torch.zeros(cand.shape[0], device=dev)
        col = torch.zeros(cand.shape[0], 3, device=dev)
        seen = torch.zeros(cand.shape[0], device=dev)
        near = torch.full((cand.shape[0],), math.inf, device=dev)
        for i, (cam, m) in enumerate(zip(cameras, masks, strict=True)):
            if i and i % _HULL_COMPACT_EVERY == 0:
                # Drop the candidates a view has already rejected (most of the box, after the first
                # few views): the survivors' sums and minima are unchanged, element by element.
                idx = keep.nonzero()[:, 0]
                cand, keep, n_in, col, seen, near = (t[idx] for t in (cand, keep, n_in, col, seen, near))
            pix, z = cam.project(cand)
            iu, iv = torch.floor(pix[:, 0]).long(), torch.floor(pix[:, 1]).long()
            inside = (z > 0) & (iu >= 0) & (iu < cam.width) & (iv >= 0) & (iv < cam.height)
            flat = torch.where(inside, iv * cam.width + iu, torch.zeros_like(iu))
            in_mask = m.reshape(-1)[flat]
            keep &= ~inside | in_mask
            n_in += inside.float()
            if edt is not None:
                # Distance beyond the allowed shell in this view; the mask's half-pixel
                # quantisation makes a shell thinner than half a pixel footprint unresolvable.
                foot = z.clamp(min=0) / min(cam.fx, cam.fy)
                dist = edt[i].reshape(-1)[flat] * foot - torch.clamp(0.5 * foot, min=shell)
                near = torch.minimum(near, torch.where(inside, dist, torch.full_like(dist, math.inf)))
            if images is not None:
                v = (inside & in_mask).float()
                col += v[:, None] * images[i].reshape(-1, 3)[flat]
                seen += v
        # A point must be inside the image of at least half the views (else it is unconstrained).
        keep &= n_in >= 0.5 * len(cameras)
        if edt is not None:
            keep &= near <= 0
        if images is not None:
            col = col / seen.clamp(min=1)[:, None]
        pts.append(cand[keep])
        cols.append(col[keep])
        have += int(keep.sum())
        if have >= n:
            break
    if have == 0:
        raise ValueError(
            "visual hull is empty: no point projects inside the mask of every training view "
            "(check the masks / alpha channel and the camera convention of the dataset)"
        )
    p = torch.cat(pts)[:n]
    q = torch.cat(cols)[:n].clamp(0, 1)
    return p, q


def visual_hull_normals(cameras: list[Camera], masks: list[Tensor], points: Tensor) -> tuple[Tensor, Tensor]:
    """Outward unit normals of the visual hull's surface near ``points``.

    cameras: C Cameras; masks: C [H,W] bool; points: [N,3] float (typically visual_hull_points).
    The hull's signed distance is estimated as in visual_hull_points' shell, smoothly: per view,
    the signed pixel distance to the mask's boundary (+ inside, - outside; a Gaussian blur of
    _HULL_NORMAL_BLUR_PX), bilinearly sampled at the projection and times depth / focal length
    (the distance to that view's silhouette cone, to first order); over the views a soft-min of
    temperature _HULL_NORMAL_SOFTMIN_PX pixel footprints. The normal is minus its gradient, i.e.
    the direction away from the nearest hull-surface point. Why this and not the alternatives,
    measured on the demo's 6000 shell-init splats against the nearest GT face normal (median):
    3.6 deg here; PCA of the k nearest shell points 16.0 / 7.9 / 4.9 deg at k = 8 / 16 / 32 (the
    shell is several splat spacings thick, the sign is left open, it needs a k-NN search and means
    nothing for a volume init, where this still gives 4.3 deg); random rotations 60 deg. A blurred
    occupancy's gradient would vanish deeper inside the hull than the blur.
    Views that do not see a point, and masks without background, do not constrain it.
    Returns (normals [N,3] float32, valid [N] bool): valid is False where no view constrains the
    point (normal 0 there). Deterministic; follows the device of ``points``.
    """
    if not isinstance(points, Tensor) or points.dim() != 2 or points.shape[1] != 3:
        got = list(points.shape) if isinstance(points, Tensor) else type(points).__name__
        raise ValueError(f"points: expected a [N,3] tensor, got {got}")
    if len(cameras) != len(masks) or not cameras:
        raise ValueError(
            f"cameras, masks: expected equal non-zero counts, got {len(cameras)} and {len(masks)}"
        )
    dev = points.device
    other = [m.device for m in masks if m.device != dev]
    if other:
        raise ValueError(f"masks: expected on the device of points ({dev}), got {other[0]}")
    sdf = _signed_mask_distance(masks, _HULL_NORMAL_BLUR_PX)
    n = points.shape[0]
    normals = torch.zeros(n, 3, device=dev, dtype=torch.float32)
    valid = torch.zeros(n, dtype=torch.bool, device=dev)
    for s in range(0, n, _HULL_NORMAL_CHUNK):
        p = points[s : s + _HULL_NORMAL_CHUNK].detach().to(torch.float32)
        m = p.shape[0]
        vals, grads, foots = [], [], []
        for cam, d_img in zip(cameras, sdf, strict=True):
            if d_img is None:
                continue
            q = p.clone().requires_grad_(True)
            with torch.enable_grad():
                pix, z = cam.project(q)
                foot = z / min(cam.fx, cam.fy)
                grid = torch.stack([2 * pix[:, 0] / cam.width - 1, 2 * pix[:, 1] / cam.height - 1], -1)
                d_px = torch.nn.functional.grid_sample(
                    d_img[None, None], grid[None, None], padding_mode="border", align_corners=False
                )[0, 0, 0]
                d = d_px * foot
                (g,) = torch.autograd.grad(d.sum(), q)
            seen = (z > 0) & (pix[:, 0] >= 0) & (pix[:, 0] <= cam.width) & (pix[:, 1] >= 0)
            seen &= pix[:, 1] <= cam.height
            vals.append(torch.where(seen, d.detach(), torch.full_like(d, math.inf)))
            grads.append(g)
            foots.append(torch.where(seen, foot.detach(), torch.zeros_like(foot)))
        if not vals:
            continue
        vals_t, foots_t = torch.stack(vals), torch.stack(foots)  # [C', m]
        seen_t = torch.isfinite(vals_t)
        tau = _HULL_NORMAL_SOFTMIN_PX * foots_t.sum(0) / seen_t.sum(0).clamp(min=1)
        e = -vals_t / tau.clamp(min=torch.finfo(torch.float32).tiny)
        e = e - torch.where(seen_t, e, torch.full_like(e, -math.inf)).amax(0).clamp(min=-3e38)
        w = torch.where(seen_t, torch.exp(e), torch.zeros_like(e))
        wsum = w.sum(0)
        gsum = (w[..., None] * torch.stack(grads)).sum(0)
        grad = gsum / wsum.clamp(min=torch.finfo(torch.float32).tiny)[:, None]
        length = grad.norm(dim=-1)
        ok = (wsum > 0) & (length > 0)
        normals[s : s + m] = torch.where(ok[:, None], -grad / length.clamp(min=1e-30)[:, None], 0.0)
        valid[s : s + m] = ok
    return normals, valid


def random_quats_about(normals: Tensor, generator: torch.Generator) -> Tensor:
    """Unit quaternions (w, x, y, z) [N,4] whose rotation maps +z (a splat's normal, irgspp.splat)
    onto the unit ``normals`` [N,3], with a uniformly random turn about it (the tangent axes).

    Random numbers come from ``generator`` (a CPU generator) and follow the device of ``normals``.
    """
    if normals.dim() != 2 or normals.shape[1] != 3:
        raise ValueError(f"normals: expected [N,3], got {list(normals.shape)}")
    dev = normals.device
    nrm = safe_normalize(normals.to(torch.float32))
    # Shortest arc z -> n: q = (1 + n.z, z x n) normalised; n = -z takes a half-turn about x.
    w = 1.0 + nrm[:, 2]
    arc = torch.stack([w, -nrm[:, 1], nrm[:, 0], torch.zeros_like(w)], -1)
    flip = w < 1e-6
    arc = torch.where(flip[:, None], torch.tensor([0.0, 1.0, 0.0, 0.0], device=dev), arc)
    arc = safe_normalize(arc)
    half = torch.rand(nrm.shape[0], generator=generator, device="cpu").to(dev) * math.pi
    spin = torch.stack([torch.cos(half), torch.zeros_like(half), torch.zeros_like(half), torch.sin(half)], -1)
    # Hamilton product arc * spin: R(arc) R(spin), so the spin turns the tangents about +z first.
    a0, a1, a2, a3 = arc.unbind(-1)
    b0, b1, b2, b3 = spin.unbind(-1)
    return torch.stack(
        [
            a0 * b0 - a1 * b1 - a2 * b2 - a3 * b3,
            a0 * b1 + a1 * b0 + a2 * b3 - a3 * b2,
            a0 * b2 - a1 * b3 + a2 * b0 + a3 * b1,
            a0 * b3 + a1 * b2 - a2 * b1 + a3 * b0,
        ],
        -1,
    )


def _signed_mask_distance(masks: list[Tensor], blur_px: float) -> list[Tensor | None]:
    """Per mask [H,W] bool: float32 [H,W] signed distance (pixels) of each pixel centre to the
    mask's boundary (+ inside, - outside), Gaussian-blurred by ``blur_px``; None for a mask without
    background (it constrains nothing) or without foreground."""
    r = max(1, int(math.ceil(3 * blur_px)))
    x = torch.arange(-r, r + 1, dtype=torch.float32)
    k = torch.exp(-0.5 * (x / blur_px) ** 2)
    k = k / k.sum()
    cpu = [m.detach().cpu() for m in masks]
    use = [bool(c.any()) and not bool(c.all()) for c in cpu]
    # Boundary halfway between pixel centres: inside +(edt - 1/2), outside -(edt - 1/2); a chunk's
    # transforms in one thread pool, the blur on the masks' device.
    out: list[Tensor | None] = []
    for s in range(0, len(masks), _EDT_CHUNK):  # a chunk's transforms at a time (host memory)
        both = [
            x
            for c, u in zip(cpu[s : s + _EDT_CHUNK], use[s : s + _EDT_CHUNK], strict=True)
            if u
            for x in (c, ~c)
        ]
        edts = iter(_mask_edt(both))
        for m, u in zip(masks[s : s + _EDT_CHUNK], use[s : s + _EDT_CHUNK], strict=True):
            if not u:
                out.append(None)
                continue
            out.append(_blurred_difference(next(edts), next(edts), k, r, m.device))
    return out


def _blurred_difference(inside: Tensor, outside: Tensor, k: Tensor, r: int, device) -> Tensor:
    """(inside - outside) on ``device``, blurred by the separable kernel k of radius r."""
    d = (inside - outside).to(device)
    h, w = d.shape
    img = torch.nn.functional.pad(d[None, None], (r, r, r, r), mode="replicate")[0, 0]
    # Shifted slices, weighted and summed in tap order (one pass per axis): the same sums on every
    # device, and on a CPU ~10x faster than conv2d with a 1 x (2r+1) kernel.
    taps = [float(x) for x in k]
    rows = sum(t * img[:, j : j + w] for j, t in enumerate(taps))
    return sum(t * rows[j : j + h, :] for j, t in enumerate(taps)).contiguous()


def _mask_edt(masks: list[Tensor], workers: int | None = None) -> list[Tensor]:
    """Per mask [H,W] bool: float32 [H,W] Euclidean distance (pixels) of each pixel centre to the
    nearest background pixel centre, minus half a pixel (0 on background and at the boundary).
    The exact transforms (scipy) run in ``workers`` threads (default: the CPU count, at most 16;
    scipy releases the GIL in them)."""
    from concurrent.futures import ThreadPoolExecutor

    from scipy.ndimage import distance_transform_edt

    if not masks:
        return []
    n = workers or min(16, os.cpu_count() or 1)

    def one(m: Tensor) -> Tensor:
        d = distance_transform_edt(m.detach().cpu().numpy())
        return torch.from_numpy(d).float().sub_(0.5).clamp_(min=0)

    with ThreadPoolExecutor(max_workers=max(1, min(n, len(masks)))) as ex:
        dists = list(ex.map(one, masks))
    return [d.to(m.device) for d, m in zip(dists, masks, strict=True)]


def scene_extent(points: Tensor) -> float:
    """Radius of the point cloud around its mean (3DGS's 'cameras_extent' role for objects)."""
    return float((points - points.mean(0)).norm(dim=-1).max()) * 1.1


class LearnedEnv:
    """A learnable lat-long environment: ``raw`` [H,W,3] log-radiance, radiance = exp(raw)."""

    def __init__(self, raw: Tensor):
        if raw.dim() != 3 or raw.shape[2] != 3 or raw.shape[1] != 2 * raw.shape[0]:
            raise ValueError(f"raw: expected [H,2H,3], got {list(raw.shape)}")
        self.raw = raw

    @classmethod
    def constant(cls, value: float, H: int, W: int, device) -> LearnedEnv:
        return cls(torch.full((H, W, 3), math.log(value), device=device, dtype=torch.float32))

    @classmethod
    def from_envmap(cls, env: EnvMap, H: int, W: int) -> LearnedEnv:
        d = env.resampled(H, W).data if (env.H, env.W) != (H, W) else env.data
        return cls(torch.log(d.detach().clamp(min=1e-6)).float().contiguous())

    def envmap(self) -> EnvMap:
        """The radiance map (differentiable in ``raw``)."""
        return EnvMap(torch.exp(self.raw))


@dataclass
class GBuffer:
    """Per-pixel maps of one camera (H×W): see ``render_gbuffer``."""

    out: RasterOutput
    rgb: Tensor  # [H,W,3] SH radiance composited on the background
    alpha: Tensor  # [H,W]
    normal: Tensor  # [H,W,3] unit world normal (facing the camera)
    depth: Tensor  # [H,W] expected camera z
    albedo: Tensor  # [H,W,3]
    roughness: Tensor  # [H,W]
    metallic: Tensor  # [H,W]
    wo: Tensor | None  # [H,W,3] unit direction toward the camera (None: render_gbuffer(with_wo=False))
    # [H,W,5] albedo, roughness, metallic in one tensor (the three fields above are views of it):
    # one gather or one loss over all materials gives one backward op instead of three.
    materials: Tensor


def render_gbuffer(
    g: Gaussians2D,
    cam: Camera,
    background: float,
    sh_degree: int | None = None,
    detach_geometry: bool = False,
    albedo_scale: Tensor | None = None,
    with_wo: bool = True,
    binning=None,
) -> GBuffer:
    """Rasterize splats ``g`` for one camera with the materials as features.

    detach_geometry: stop gradients into means/quats/scales/opacities (stage 2). albedo_scale [3]
    optional multiplier (evaluation's scale alignment). with_wo: False skips the per-pixel view
    directions (``wo`` None), for callers that shade a few pixels. binning: a
    ``raster.BinCapacity`` for training steps (``out.bin_complete`` says whether the lists were
    complete); None: exact lists. Maps are normalised by alpha (Eq. 3).
    """
    args = g.raster_args()
    if detach_geometry:
        args = {k: (v if k == "sh_coeffs" else v.detach()) for k, v in args.items()}
    out = rasterize(**args, cameras=cam, features=g.materials(), sh_degree=sh_degree, binning=binning)
    # One camera: squeeze the batch (and channel) dims. Views whose backward is a view too; an
    # index [0] records a SelectBackward that allocates and fills a zero gradient (two kernels).
    alpha4 = out.alpha.squeeze(0)
    alpha = alpha4.squeeze(-1)
    rgb = out.rgb.squeeze(0) + (1.0 - alpha4) * background
    mat = out.features.squeeze(0)
    if albedo_scale is not None:
        mat = torch.cat(((mat[..., :3] * albedo_scale).clamp(0, 1), mat[..., 3:]), dim=-1)
    wo = -cam.pixel_directions().to(alpha.device) if with_wo else None
    return GBuffer(
        out=out,
        rgb=rgb,
        alpha=alpha,
        normal=safe_normalize(out.normal.squeeze(0), unit_z_like(alpha)),
        depth=out.depth.squeeze(0).squeeze(-1),
        albedo=mat[..., :3],
        roughness=mat[..., 3],
        metallic=mat[..., 4],
        wo=wo,
        materials=mat,
    )
