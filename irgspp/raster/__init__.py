"""2D Gaussian splatting rasterizer (2DGS, Huang et al. 2024): G-buffers for training and relighting.

``rasterize`` renders 2D Gaussian surfels seen by one or more cameras into image-space maps. The
native path (CPU C++ or CUDA, following the inputs' device) is tile based: per (camera, splat) a
preprocess computes the 2DGS homogeneous transform H, splats are binned into square tiles
(TILE_SIZE pixels, 8 by default) and depth-sorted per tile (native op raster_bin: (tile, depth)
keys, radix-sorted on CUDA; its oracle is ``reference.bin_tiles``), and each pixel blends its
tile's list front to back; the backward pass walks the lists back to front from the stored
final transmittance and last-contributor position. ``irgspp.raster.reference`` is the dense
pure-torch oracle (float64 capable) computing the same function.

Definitions (per pixel p; splats ordered by centre depth; T_i = Π_{j<i} (1 - α_i)):

- Splat i has centre μ, tangents t_u = s_u R[:,0], t_v = s_v R[:,1], normal R[:,2]. H = [K R_c t_u |
  K R_c t_v | K (R_c μ + t_c)] maps splat coordinates (u, v, 1) to homogeneous pixels. The hit
  (u, v) at pixel centre p = (x, y) intersects the planes x·h_z = h_x and y·h_z = h_y (2DGS).
- G = max(exp(-(u²+v²)/2), k·exp(-SPLAT_LOWPASS_INV_SQ·|p - c|²/2)) with c the centre of the image
  of the splat's 1-sigma circle. ``lowpass="max"`` is 2DGS/gsplat (k = 1: the exponent is
  min(ρ_3d, ρ_2d)); ``lowpass="area"`` (the default) weights the low-pass term by
  k = min(1, LP·|det H| / z³), the splat's 1-sigma ellipse area on screen (|det| of d(pixel)/d(u,v)
  at its centre) over the low-pass Gaussian's (1 / LP), so it never carries more opacity than the
  splat covers. With k = 1 every sub-pixel or edge-on splat is seen at full opacity over about a
  pixel: a dense surface of small splats renders 1-1.6 px wider than its silhouette, and training
  pulls the surface inward to compensate (docs/pipeline.md, "Low-pass dilation"). The hit depth z
  is the camera z of the hit, or the centre depth where the low-pass term wins (as 2DGS).
- α_i = min(SPLAT_MAX_ALPHA, o_i·G); hits with α < SPLAT_MIN_ALPHA are skipped; blending stops at
  the first splat that would bring T below SPLAT_T_MIN (that splat does not contribute, as
  3DGS/2DGS/gsplat). Weights w_i = T_i α_i.
- Culling: a splat is dropped for a camera unless o > SPLAT_MIN_ALPHA, near < centre depth < far,
  and its disc of radius max(r, 1) (r the opacity cutoff radius) lies entirely in front of the
  camera (so its image is a bounded ellipse). Splats crossing the camera plane are dropped.
- Only pixels inside the exact bounding box of the cutoff ellipse (u²+v² ≤ r²) united with the
  low-pass disc are evaluated (the same rectangle in every backend).

Outputs (``RasterOutput``; C cameras, H×W images, channels last):

- ``rgb`` [C,H,W,3]: Σ w_i c_i, premultiplied SH radiance (c_i = max(SH(d_i) + 0.5, 0), d_i the unit
  direction camera centre -> μ_i, 3DGS). Composite over a background b as rgb + (1 - alpha)·b;
  Eq. 3's normalised colour is rgb / alpha.
- ``alpha`` [C,H,W,1]: 1 - T_final = Σ w_i.
- ``depth`` [C,H,W,1]: expected depth Σ w_i z_i / alpha (normalised, Eq. 3; 0 where alpha = 0).
- ``median_depth`` [C,H,W,1]: z of the last contributing splat with T_i > SPLAT_MEDIAN_T, i.e. where
  transmittance falls through 0.5 (or the last contributor if it never does); 0 if none (2DGS).
- ``normal`` [C,H,W,3]: world-space Σ w_i n_i / alpha (Eq. 3), n_i the splat normal flipped to face
  the camera; its length is ≤ 1: normalise (numerics.safe_normalize) for shading.
- ``features`` [C,H,W,F] or None: Σ w_i f_i / alpha for the extra per-splat channels (Eq. 3).
- ``distortion`` [C,H,W,1]: 2DGS depth distortion Σ_i Σ_{j<i} w_i w_j (m_i - m_j)² with
  m = far/(far-near)·(1 - near/z) (2DGS's implementation, squared differences), computed exactly
  as alpha·Σw m² - (Σ w m)².
- ``means2d`` [C,N,2]: projected centres (pixels). When gradients are on it is a leaf whose
  ``.grad`` after backward is dL/dδ for a screen-space translation δ of each splat's footprint (its
  H and low-pass centre), in loss per pixel: accumulate its norm over views for densification.
  (3DGS thresholds are in NDC units: |dL/dδ_ndc| = |dL/dδ_pix|·W/2.)
- ``visible`` [C,N] bool: the splat survived culling and touches the image.
- ``depth_sum`` [C,H,W,1]: Σ w_i z_i (2DGS's unnormalised depth), for users who want it.

Gradients flow to means, quats, scales, opacities, sh_coeffs and features (not to cameras).
"""

from __future__ import annotations

import weakref
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from .._native import native_op
from ..camera import Camera, cached_per_camera
from ..constants import SPLAT_FAR_PLANE, SPLAT_NEAR_PLANE
from . import reference
from ._op import TILE_SIZE, native_raster
from .binning import BinCapacity

__all__ = [
    "BinCapacity",
    "RasterOutput",
    "rasterize",
    "depth_to_normal",
    "normal_consistency",
    "TILE_SIZE",
    "LOWPASS_MODES",
    "get_lowpass",
    "set_lowpass",
]

# Low-pass modes (module docstring) and their native codes (RASTER_LOWPASS_*, constants.h).
LOWPASS_MODES = {"max": 0, "area": 1}
_lowpass_default = "area"


def get_lowpass() -> str:
    """The low-pass mode ``rasterize`` uses when its ``lowpass`` argument is None."""
    return _lowpass_default


def set_lowpass(mode: str) -> str:
    """Set the default low-pass mode ("area" or "max") of ``rasterize``; returns the previous one.
    A trained model's mode is part of its checkpoint (``irgspp.train.run.load_trained`` sets it)."""
    global _lowpass_default
    if mode not in LOWPASS_MODES:
        raise ValueError(f"lowpass: expected one of {sorted(LOWPASS_MODES)}, got {mode!r}")
    prev, _lowpass_default = _lowpass_default, mode
    return prev


@dataclass
class RasterOutput:
    """Maps from ``rasterize`` (see the module docstring for exact definitions)."""

    rgb: Tensor
    alpha: Tensor
    depth: Tensor
    median_depth: Tensor
    normal: Tensor
    features: Tensor | None
    distortion: Tensor
    depth_sum: Tensor
    means2d: Tensor
    visible: Tensor
    # rasterize(binning=...): 0-d bool on the device, False when the tile lists overflowed their
    # capacity (the image misses splats; see irgspp.raster.binning); None for exact lists.
    bin_complete: Tensor | None = None


def _check(t, name: str, shape: tuple, n: int | None, dtypes) -> Tensor:
    if not isinstance(t, Tensor):
        raise TypeError(f"{name}: expected a tensor {list(shape)}, got {type(t).__name__}")
    if t.dtype not in dtypes:
        raise TypeError(f"{name}: expected dtype in {[str(d) for d in dtypes]}, got {t.dtype}")
    ok = t.dim() == len(shape) and all(s is None or t.shape[i] == s for i, s in enumerate(shape))
    if not ok or (n is not None and t.shape[0] != n):
        want = (
            "["
            + ",".join("N" if i == 0 else ("*" if s is None else str(s)) for i, s in enumerate(shape))
            + "]"
        )
        raise ValueError(f"{name}: expected shape {want} with N = {n}, got {list(t.shape)}")
    return t


def rasterize(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    sh_coeffs: Tensor,
    cameras: Camera | Sequence[Camera],
    *,
    features: Tensor | None = None,
    sh_degree: int | None = None,
    near_plane: float = SPLAT_NEAR_PLANE,
    far_plane: float = SPLAT_FAR_PLANE,
    backend: str = "native",
    binning: BinCapacity | None = None,
    lowpass: str | None = None,
) -> RasterOutput:
    """Rasterize 2D Gaussian splats into image-space maps for each camera.

    means [N,3] world centres; quats [N,4] rotations (w, x, y, z; normalised inside); scales [N,2]
    activated tangent scales (world units); opacities [N] in [0, 1]; sh_coeffs [N,K,3] SH
    coefficients (3DGS basis, K = (degree+1)² or more); cameras: one Camera or a sequence of
    Cameras of one size W×H on the device of the splats. features [N,F] optional extra channels
    (albedo, roughness, metallic, ...), F ≤ 58. sh_degree: active degree (default: from K).
    near_plane / far_plane: culling planes (centre depth) and the depth-distortion mapping.
    backend: "native" (C++/CUDA op for the inputs' device; raises if not built) or "reference"
    (dense pure torch, small scenes only, float64 capable). Tensors must be float32 for "native"
    (float32 or float64 for "reference") and on one device. binning: an
    ``irgspp.raster.binning.BinCapacity`` kept across renders ("native" only): tile lists sized
    without a host sync; check ``RasterOutput.bin_complete``. lowpass: "area" or "max" (module
    docstring; None: ``get_lowpass()``, "area" unless set).
    Returns a RasterOutput (every map [C,H,W,·] float; see the module docstring).
    """
    if backend not in ("native", "reference"):
        raise ValueError(f"backend: expected 'native' or 'reference', got {backend!r}")
    if lowpass is None:
        lowpass = _lowpass_default
    if lowpass not in LOWPASS_MODES:
        raise ValueError(f"lowpass: expected one of {sorted(LOWPASS_MODES)}, got {lowpass!r}")
    if binning is not None:
        if not isinstance(binning, BinCapacity):
            raise TypeError(f"binning: expected a BinCapacity or None, got {type(binning).__name__}")
        if backend != "native":
            raise ValueError("binning: applies to the native backend only")
    dts = (torch.float32,) if backend == "native" else (torch.float32, torch.float64)
    _check(means, "means", (None, 3), None, dts)
    n = means.shape[0]
    _check(quats, "quats", (None, 4), n, dts)
    _check(scales, "scales", (None, 2), n, dts)
    _check(opacities, "opacities", (None,), n, dts)
    _check(sh_coeffs, "sh_coeffs", (None, None, 3), n, dts)
    if features is not None:
        _check(features, "features", (None, None), n, dts)
        if features.shape[1] > 58:
            raise ValueError(f"features: at most 58 channels, got {features.shape[1]}")
    k = sh_coeffs.shape[1]
    if sh_degree is None:
        sh_degree = {1: 0, 4: 1, 9: 2, 16: 3}.get(k, min(3, int(k**0.5) - 1))
    if not (isinstance(sh_degree, int) and 0 <= sh_degree <= 3 and k >= (sh_degree + 1) ** 2):
        raise ValueError(f"sh_degree: expected 0..3 with (degree+1)^2 <= K = {k}, got {sh_degree}")
    tensors = [means, quats, scales, opacities, sh_coeffs] + ([features] if features is not None else [])
    if len({t.dtype for t in tensors}) != 1 or len({t.device for t in tensors}) != 1:
        raise TypeError(
            "means, quats, scales, opacities, sh_coeffs, features must share dtype and device, got "
            f"{[(str(t.dtype), str(t.device)) for t in tensors]}"
        )
    if not (0.0 < near_plane < far_plane):
        raise ValueError(f"near_plane, far_plane: expected 0 < near < far, got {near_plane}, {far_plane}")
    cams = [cameras] if isinstance(cameras, Camera) else list(cameras)
    if not cams or not all(isinstance(c, Camera) for c in cams):
        raise TypeError(f"cameras: expected a Camera or a non-empty sequence of Cameras, got {cameras!r}")
    width, height = cams[0].width, cams[0].height
    if any(c.width != width or c.height != height for c in cams):
        raise ValueError(f"cameras: all must have one size, got {[(c.width, c.height) for c in cams]}")
    if any(c.device != means.device for c in cams):
        raise ValueError(f"cameras are on {[str(c.device) for c in cams]}, splats on {means.device}")
    viewmats, Ks, campos = _camera_tensors(cams, means.dtype)

    if backend == "native":
        acc, aux, meta = native_raster(
            means,
            quats,
            scales,
            opacities,
            sh_coeffs,
            sh_degree,
            viewmats,
            Ks,
            campos,
            features,
            width,
            height,
            float(near_plane),
            float(far_plane),
            binning,
            LOWPASS_MODES[lowpass],
        )
    else:
        pre = reference.preprocess(
            means,
            quats,
            scales,
            opacities,
            sh_coeffs,
            sh_degree,
            viewmats,
            Ks,
            width,
            height,
            float(near_plane),
            float(far_plane),
        )
        Hm = pre["H"].detach()
        means2d = torch.stack([Hm[..., 2] / Hm[..., 8], Hm[..., 5] / Hm[..., 8]], dim=-1)
        means2d = torch.nan_to_num(means2d, nan=0.0, posinf=0.0, neginf=0.0)
        if torch.is_grad_enabled() and pre["H"].requires_grad:
            means2d.requires_grad_(True)
            pre = dict(pre)
            z = torch.zeros_like(means2d)
            shift = means2d - means2d.detach() + z  # zero-valued, carries d/dδ to the leaf
            Hm3 = pre["H"].reshape(*Hm.shape[:2], 3, 3)
            Hm3 = torch.cat(
                [Hm3[..., :2, :] + shift[..., :, None] * Hm3[..., 2:3, :], Hm3[..., 2:3, :]], dim=-2
            )
            pre["H"] = Hm3.reshape(*Hm.shape[:2], 9)
            pre["c2"] = pre["c2"] + shift
        parts = [pre["rgb"], pre["normal"]]
        if features is not None:
            parts.append(features.unsqueeze(0).expand(len(cams), -1, -1))
        acc, aux = reference.composite(
            pre, opacities, torch.cat(parts, -1), width, height, float(near_plane), float(far_plane), lowpass
        )
        meta = {"means2d": means2d, "visible": pre["visible"]}
    return _finish(acc, aux, meta, features is not None)


# Per-camera viewmats / Ks / centre of single-camera calls (training renders one view per step, two
# calls each): keyed by the camera object, valid while its K and pose tensors are unchanged
# (their in-place version counters) and nothing asks for camera gradients.
_CAMERA_CACHE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _camera_tensors(cams: list[Camera], dt: torch.dtype) -> tuple[Tensor, Tensor, Tensor]:
    """viewmats [C,4,4], Ks [C,3,3], camera centres [C,3] in dtype dt, without host syncs."""
    if len(cams) != 1:
        return _camera_tensors_of(cams, dt)
    cam = cams[0]
    if cam.K.requires_grad or cam.world_to_cam.requires_grad:
        return _camera_tensors_of(cams, dt)
    return cached_per_camera(_CAMERA_CACHE, cam, (dt,), lambda: _camera_tensors_of(cams, dt))


def _camera_tensors_of(cams: list[Camera], dt: torch.dtype) -> tuple[Tensor, Tensor, Tensor]:
    if len(cams) == 1:  # views, no copies
        viewmats, Ks = cams[0].world_to_cam[None].to(dt), cams[0].K[None].to(dt)
    else:
        viewmats = torch.stack([c.world_to_cam for c in cams]).to(dt)
        Ks = torch.stack([c.K for c in cams]).to(dt)
    # Centre -R^T t as the row vector t^T R, negated.
    campos = -(viewmats[:, None, :3, 3] @ viewmats[:, :3, :3])[:, 0]
    return viewmats.contiguous(), Ks.contiguous(), campos.contiguous()


class _Finish(torch.autograd.Function):
    """acc [C,H,W,D], aux [C,H,W,5] -> the maps of RasterOutput, with one backward node (the maps
    are slices and ratios of the two buffers; unfused, each slice is a backward node that writes
    a zero buffer of the full size)."""

    @staticmethod
    def forward(ctx, acc, aux, has_features):
        alpha = aux[..., 0:1]
        # alpha is 0 or >= SPLAT_MIN_ALPHA (a contributing splat has alpha >= 1/255), so the
        # division is well conditioned wherever it is taken; where alpha = 0 every sum is 0.
        inv = 1.0 / torch.where(alpha > 0, alpha, torch.ones_like(alpha))
        m1, m2 = aux[..., 2:3], aux[..., 3:4]
        depth = aux[..., 1:2] * inv
        normal = acc[..., 3:6] * inv
        features = acc[..., 6:] * inv if has_features else None
        distortion = alpha * m2 - m1 * m1
        # Inputs only (the outputs may be modified in place by the caller).
        ctx.save_for_backward(acc, aux, inv)
        ctx.set_materialize_grads(False)
        ctx.d = acc.shape[-1]
        # Copies, not views: views returned by a multi-output autograd node refuse in-place ops.
        rgb, median, depth_sum = acc[..., 0:3].clone(), aux[..., 4:5].clone(), aux[..., 1:2].clone()
        return rgb, alpha.clone(), depth, median, normal, features, distortion, depth_sum

    @staticmethod
    def backward(ctx, g_rgb, g_alpha, g_depth, g_median, g_normal, g_feat, g_dist, g_dsum):
        acc, aux, inv = ctx.saved_tensors
        z = aux.new_zeros(())
        g = lambda t: z if t is None else t  # noqa: E731
        shape = aux.shape[:-1]
        g_acc = None
        if ctx.needs_input_grad[0]:
            parts = [g(g_rgb).expand(*shape, 3), (g(g_normal) * inv).expand(*shape, 3)]
            if ctx.d > 6:
                parts.append((g(g_feat) * inv).expand(*shape, ctx.d - 6))
            g_acc = torch.cat(parts, -1)
        g_aux = None
        if ctx.needs_input_grad[1]:
            alpha, m1, m2 = aux[..., 0:1], aux[..., 2:3], aux[..., 3:4]
            # d(v / alpha)/d alpha = -(v / alpha) / alpha for depth, normal and features, i.e.
            # -inv² Σ g·(unnormalised sum).
            s = g(g_depth) * aux[..., 1:2]
            if g_normal is not None:
                s = s + (g_normal * acc[..., 3:6]).sum(-1, keepdim=True)
            if g_feat is not None:
                s = s + (g_feat * acc[..., 6:]).sum(-1, keepdim=True)
            g0 = g(g_alpha) - s * (inv * inv)
            g1 = g(g_depth) * inv + g(g_dsum)
            if g_dist is not None:
                g0 = g0 + g_dist * m2
                g2, g3 = -2.0 * m1 * g_dist, alpha * g_dist
            else:
                g2 = g3 = z
            g_aux = torch.cat([t.expand(*shape, 1) for t in (g0, g1, g2, g3, g(g_median))], -1)
        return g_acc, g_aux, None


def _finish(acc: Tensor, aux: Tensor, meta: dict, has_features: bool) -> RasterOutput:
    rgb, alpha, depth, median, normal, features, distortion, depth_sum = _Finish.apply(acc, aux, has_features)
    return RasterOutput(
        rgb=rgb,
        alpha=alpha,
        depth=depth,
        median_depth=median,
        normal=normal,
        features=features,
        distortion=distortion,
        depth_sum=depth_sum,
        means2d=meta["means2d"],
        visible=meta["visible"],
        bin_complete=meta.get("complete"),
    )


class _DepthNormal(torch.autograd.Function):
    @staticmethod
    def forward(ctx, depth, Ks, viewmats):
        ctx.save_for_backward(depth, Ks, viewmats)
        return native_op("depth_normal", depth.device)(depth, Ks, viewmats)

    @staticmethod
    def backward(ctx, g):
        depth, Ks, viewmats = ctx.saved_tensors
        if not ctx.needs_input_grad[0]:
            return None, None, None
        return native_op("depth_normal_bwd", depth.device)(depth, Ks, viewmats, g.contiguous()), None, None


def depth_to_normal(depth: Tensor, cameras: Camera | Sequence[Camera], backend: str = "native") -> Tensor:
    """World normals from a depth map by central differences of back-projected points (2DGS).

    depth [C,H,W,1] camera z per pixel (e.g. ``out.depth`` or 2DGS's blend of expected and median
    depth). Returns [C,H,W,3] unit normals facing the camera; the one-pixel border is 0.
    Differentiable w.r.t. depth. backend: "native" (one C++/CUDA kernel each way; float32) or
    "reference" (torch ops, ``reference.depth_to_normal``; float32 or float64).
    """
    cams = [cameras] if isinstance(cameras, Camera) else list(cameras)
    if (
        not isinstance(depth, Tensor)
        or depth.dim() != 4
        or depth.shape[-1] != 1
        or depth.shape[0] != len(cams)
    ):
        raise ValueError(
            f"depth: expected [C,H,W,1] with C = {len(cams)}, got {getattr(depth, 'shape', None)}"
        )
    for c, cam in enumerate(cams):
        if (cam.height, cam.width) != tuple(depth.shape[1:3]):
            raise ValueError(f"depth: camera {c} is {cam.width}x{cam.height}, depth is {list(depth.shape)}")
    if backend == "reference":
        return reference.depth_to_normal(depth, cams)
    if backend != "native":
        raise ValueError(f"backend: expected 'native' or 'reference', got {backend!r}")
    if depth.dtype != torch.float32:
        raise TypeError(f"depth: the native backend takes float32 (the reference any), got {depth.dtype}")
    viewmats, Ks, _ = _camera_tensors(cams, depth.dtype)
    if viewmats.device != depth.device:
        raise ValueError(f"cameras are on {viewmats.device}, depth on {depth.device}")
    return _DepthNormal.apply(depth[..., 0].contiguous(), Ks, viewmats)


def normal_consistency(normal: Tensor, depth_normal: Tensor, alpha: Tensor) -> Tensor:
    """2DGS normal-consistency map 1 - alpha·(n · n_d) per pixel, [C,H,W,1].

    normal [C,H,W,3] rendered normal (``out.normal``, Eq. 3 blend), depth_normal [C,H,W,3] from
    ``depth_to_normal`` (2DGS detaches it from nothing: both sides get gradients), alpha
    [C,H,W,1] (used detached, as 2DGS weights its depth normal by the detached alpha; with
    2DGS's unnormalised rendered normal Σ w n = alpha·normal the product is alpha²·(n·n_d)
    in 2DGS vs alpha·(n·n_d) here). Average it over pixels for the loss.
    """
    for name, t, d in (("normal", normal, 3), ("depth_normal", depth_normal, 3), ("alpha", alpha, 1)):
        if not isinstance(t, Tensor) or t.dim() != 4 or t.shape[-1] != d:
            raise ValueError(f"{name}: expected [C,H,W,{d}], got {getattr(t, 'shape', None)}")
    return 1.0 - alpha.detach() * (normal * depth_normal).sum(-1, keepdim=True)
