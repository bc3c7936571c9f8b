"""Pinhole cameras: intrinsics K plus an OpenCV world-to-camera pose, rays and projections.

Conventions (DESIGN.md):

- Camera space is OpenCV: x right, y down, z forward. ``world_to_cam`` maps homogeneous world
  points to camera space; depth is camera-space z (distance along the optical axis).
- Pixel coordinates are continuous (x = column, y = row) with the image covering
  [0, W] x [0, H]: pixel (col i, row j) spans [i, i+1) x [j, j+1) and its centre is at
  (i + 0.5, j + 0.5). ``project`` returns these coordinates, so the pixel containing a projected
  point is ``floor(pixels)``.
- Blender / NeRF ``transform_matrix`` is camera-to-world OpenGL (looks down -Z, +Y up); it becomes
  OpenCV by flipping the Y and Z columns (``c2w @ diag(1, -1, -1, 1)``).
- NeRO ``*-camera.pkl`` holds (pose [3,4] world-to-camera OpenCV, K [3,3]) and needs no flip.
- Field-of-view angles are in radians (Blender's ``camera_angle_x`` already is).

A ``Camera`` lives on the device of its tensors; ``cam.to(device)`` moves it.
"""

from __future__ import annotations

import functools
import math
import operator
import weakref
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from .numerics import safe_div

__all__ = [
    "Camera",
    "intrinsics_from_fov",
    "scaled_size",
    "stack_cameras",
]

# The rotation block of a world-to-camera matrix must be orthonormal to this (max abs entry of
# R R^T - I): poses stored as float32 text (NeRF-synthetic) are orthonormal to ~1e-7, so 1e-4
# accepts every real dataset while rejecting scaled or sheared matrices, for which "depth" and
# "unit ray" would silently mean something else.
ROTATION_ORTHO_TOL = 1e-4
# |det| of a camera-to-world rotation block below this is treated as singular (no inverse).
SINGULAR_DET_TOL = 1e-8
# Entries of K's last row / lower triangle must be 0 or 1 to this (they are exact in real data).
K_STRUCTURE_TOL = 1e-6
# W * factor within this below an integer counts as that integer: 900 * (1/3) is 299.99999999999994
# in float64, and int() alone would truncate it to 299.
_SIZE_ROUND_EPS = 1e-6

# Blender/OpenGL camera axes (x right, y up, z back) -> OpenCV (x right, y down, z forward).
_GL_TO_CV = (1.0, -1.0, -1.0, 1.0)


# ----------------------------------------------------------------------------------------------
# input helpers


def _as_tensor(x, name: str) -> Tensor:
    """Tensor / numpy array / nested sequence -> floating tensor (keeps a tensor's device)."""
    if isinstance(x, Tensor):
        t = x
    elif isinstance(x, (np.ndarray, Sequence, float, int, np.floating, np.integer)) and not isinstance(
        x, (str, bytes)
    ):
        try:
            t = torch.as_tensor(np.asarray(x, dtype=np.float64))
        except (TypeError, ValueError) as e:
            raise TypeError(f"{name} must be a tensor or array of numbers, got {type(x).__name__}") from e
    else:
        raise TypeError(f"{name} must be a tensor or array of numbers, got {type(x).__name__}")
    if t.dtype == torch.bool or t.is_complex():
        raise TypeError(f"{name} must be real floating point, got dtype {t.dtype}")
    if not t.is_floating_point():
        t = t.to(torch.float64)
    return t


def _as_matrix(x, name: str, shapes: Sequence[tuple[int, ...]]) -> Tensor:
    t = _as_tensor(x, name)
    if tuple(t.shape) not in [tuple(s) for s in shapes]:
        want = " or ".join("[" + ",".join(str(d) for d in s) + "]" for s in shapes)
        raise ValueError(f"{name} must have shape {want}, got {list(t.shape)}")
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name} must be finite, got NaN or inf in {t.detach().cpu().tolist()}")
    return t


def _to_4x4(m: Tensor, name: str) -> Tensor:
    """[3,4] or [4,4] -> [4,4] float64 with the bottom row checked or appended."""
    m = m.to(torch.float64)
    if m.shape[0] == 3:
        bottom = torch.tensor([[0.0, 0.0, 0.0, 1.0]], dtype=m.dtype, device=m.device)
        return torch.cat([m, bottom], dim=0)
    bottom = m[3].detach().cpu()
    if not torch.allclose(
        bottom, torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=bottom.dtype), atol=K_STRUCTURE_TOL
    ):
        raise ValueError(f"{name} must be an affine pose with bottom row [0, 0, 0, 1], got {bottom.tolist()}")
    return m


def _as_size(x, name: str) -> int:
    if isinstance(x, bool):
        raise TypeError(f"{name} must be an int, got bool")
    try:
        v = operator.index(x)
    except TypeError as e:
        raise TypeError(f"{name} must be an int, got {type(x).__name__} {x!r}") from e
    if v < 1:
        raise ValueError(f"{name} must be >= 1, got {v}")
    return v


def _as_angle(x, name: str) -> float:
    if isinstance(x, Tensor):
        if x.numel() != 1:
            raise ValueError(f"{name} must be a scalar angle in radians, got shape {list(x.shape)}")
        x = x.item()
    try:
        v = float(x)
    except (TypeError, ValueError) as e:
        raise TypeError(f"{name} must be a number (radians), got {type(x).__name__}") from e
    if not (math.isfinite(v) and 0.0 < v < math.pi):
        raise ValueError(f"{name} must be a field of view in radians in (0, pi), got {v}")
    return v


def _check_pixels(pixels, name: str = "pixels") -> Tensor:
    if not isinstance(pixels, Tensor):
        raise TypeError(f"{name} must be a float tensor [..., 2], got {type(pixels).__name__}")
    if not pixels.is_floating_point():
        raise TypeError(
            f"{name} must be floating-point continuous coordinates [..., 2] (pixel (i, j) has its centre "
            f"at (i + 0.5, j + 0.5)), got dtype {pixels.dtype}; for integer indices pass idx.float() + 0.5"
        )
    if pixels.dim() < 1 or pixels.shape[-1] != 2:
        raise ValueError(f"{name} must have shape [..., 2] (x = column, y = row), got {list(pixels.shape)}")
    return pixels


def _work_dtype(*ts: Tensor) -> torch.dtype:
    """float32 unless an input is float64 (then float64, e.g. for gradcheck)."""
    dt = torch.float32
    for t in ts:
        dt = torch.promote_types(dt, t.dtype)
    return dt


# ----------------------------------------------------------------------------------------------
# intrinsics helpers


def intrinsics_from_fov(
    width: int,
    height: int,
    fov_x: float | None = None,
    fov_y: float | None = None,
) -> Tensor:
    """K [3,3] float32 (CPU) of a centred pinhole camera.

    f = 0.5·W / tan(0.5·fov_x) (resp. H and fov_y); with only one angle given, pixels are square
    (fx = fy). The principal point is the image centre (W/2, H/2) in the continuous pixel
    convention, i.e. between the two middle pixels of an even-sized image.
    """
    width = _as_size(width, "width")
    height = _as_size(height, "height")
    if fov_x is None and fov_y is None:
        raise ValueError("intrinsics_from_fov: give fov_x and/or fov_y (radians), got neither")
    fx = fy = None
    if fov_x is not None:
        fx = 0.5 * width / math.tan(0.5 * _as_angle(fov_x, "fov_x"))
    if fov_y is not None:
        fy = 0.5 * height / math.tan(0.5 * _as_angle(fov_y, "fov_y"))
    fx = fy if fx is None else fx
    fy = fx if fy is None else fy
    return torch.tensor(
        [[fx, 0.0, 0.5 * width], [0.0, fy, 0.5 * height], [0.0, 0.0, 1.0]], dtype=torch.float32
    )


def scaled_size(width: int, height: int, factor: float) -> tuple[int, int]:
    """(int(W·factor), int(H·factor)), robust to float error (900·(1/3) gives 300, not 299).

    Data loaders that resize images should use this so image and camera sizes agree.
    """
    width = _as_size(width, "width")
    height = _as_size(height, "height")
    try:
        f = float(factor)
    except (TypeError, ValueError) as e:
        raise TypeError(f"factor must be a number, got {type(factor).__name__}") from e
    if not (math.isfinite(f) and f > 0.0):
        raise ValueError(f"factor must be a finite number > 0, got {f}")
    new_w = int(math.floor(width * f + _SIZE_ROUND_EPS))
    new_h = int(math.floor(height * f + _SIZE_ROUND_EPS))
    if new_w < 1 or new_h < 1:
        raise ValueError(f"factor {f} shrinks a {width}x{height} image to {new_w}x{new_h}; need >= 1x1")
    return new_w, new_h


# ----------------------------------------------------------------------------------------------
# Camera


@dataclass(frozen=True, eq=False, repr=False)
class Camera:
    """A pinhole camera.

    K: [3,3] float32 intrinsics [[fx, s, cx], [0, fy, cy], [0, 0, 1]] in pixels (fx, fy > 0; the
        skew s is normally 0 and is honoured everywhere if not).
    world_to_cam: [4,4] float32 rigid OpenCV world-to-camera pose (rotation block orthonormal
        with det +1, bottom row [0, 0, 0, 1]); a [3,4] input gets the bottom row appended.
    width, height: image size W, H in pixels.
    name: optional label (image file stem, ...).

    Inputs may be tensors, numpy arrays or nested lists of any float dtype; they are stored as
    float32 on the device of the given tensors (K and world_to_cam must share it). Construction
    validates and raises ValueError / TypeError naming the bad argument.
    """

    K: Tensor
    world_to_cam: Tensor
    width: int
    height: int
    name: str | None = None

    def __post_init__(self) -> None:
        K = _as_matrix(self.K, "K", [(3, 3)])
        w2c = _as_matrix(self.world_to_cam, "world_to_cam", [(4, 4), (3, 4)])
        if K.device != w2c.device:
            raise ValueError(f"K and world_to_cam must be on one device, got {K.device} and {w2c.device}")
        w2c = _to_4x4(w2c, "world_to_cam")
        width = _as_size(self.width, "width")
        height = _as_size(self.height, "height")
        if self.name is not None and not isinstance(self.name, str):
            raise TypeError(f"name must be a str or None, got {type(self.name).__name__}")
        _validate_K(K)
        _validate_rigid(w2c[:3, :3], "world_to_cam")
        object.__setattr__(self, "K", K.to(torch.float32))
        object.__setattr__(self, "world_to_cam", w2c.to(torch.float32))
        object.__setattr__(self, "width", width)
        object.__setattr__(self, "height", height)

    @classmethod
    def _unchecked(cls, K: Tensor, world_to_cam: Tensor, width: int, height: int, name: str | None) -> Camera:
        """Build from already-validated float32 tensors (no host sync)."""
        cam = object.__new__(cls)
        object.__setattr__(cam, "K", K)
        object.__setattr__(cam, "world_to_cam", world_to_cam)
        object.__setattr__(cam, "width", width)
        object.__setattr__(cam, "height", height)
        object.__setattr__(cam, "name", name)
        return cam

    # ---- constructors -------------------------------------------------------------------------

    @classmethod
    def from_blender(
        cls,
        c2w,
        width: int,
        height: int,
        fov_x: float | None = None,
        fov_y: float | None = None,
        K=None,
        name: str | None = None,
    ) -> Camera:
        """From a Blender / NeRF ``transform_matrix`` (camera-to-world, OpenGL axes).

        c2w: [4,4] (or [3,4]) camera-to-world, camera looking down its -Z with +Y up.
        fov_x / fov_y: radians (``camera_angle_x``); focal = 0.5·W / tan(0.5·fov_x), principal
            point (W/2, H/2). Give either angles or ``K`` [3,3], not both.
        """
        c2w = _to_4x4(_as_matrix(c2w, "c2w", [(4, 4), (3, 4)]), "c2w")
        if K is None:
            if fov_x is None and fov_y is None:
                raise ValueError("Camera.from_blender: give fov_x (camera_angle_x, radians), fov_y or K")
            K = intrinsics_from_fov(width, height, fov_x=fov_x, fov_y=fov_y).to(c2w.device)
        elif fov_x is not None or fov_y is not None:
            raise ValueError("Camera.from_blender: give either K or fov_x/fov_y, not both")
        flip = torch.tensor(_GL_TO_CV, dtype=c2w.dtype, device=c2w.device)
        c2w_cv = c2w * flip  # scales columns: c2w @ diag(1, -1, -1, 1)
        _validate_rigid(c2w_cv[:3, :3], "c2w")
        return cls(K, _rigid_inverse(c2w_cv), width, height, name)

    @classmethod
    def from_nero(cls, pose, K, width: int, height: int, name: str | None = None) -> Camera:
        """From a NeRO / GlossySynthetic ``*-camera.pkl`` entry.

        pose: [3,4] (or [4,4]) world-to-camera, OpenCV axes. K: [3,3] intrinsics in pixels.
        """
        pose = _to_4x4(_as_matrix(pose, "pose", [(3, 4), (4, 4)]), "pose")
        K = _as_matrix(K, "K", [(3, 3)])
        return cls(K.to(pose.device), pose, width, height, name)

    @classmethod
    def from_fov(
        cls,
        world_to_cam,
        width: int,
        height: int,
        fov_x: float | None = None,
        fov_y: float | None = None,
        name: str | None = None,
    ) -> Camera:
        """From an OpenCV world-to-camera pose [4,4] or [3,4] and field-of-view angles (radians);
        see ``intrinsics_from_fov``."""
        w2c = _as_matrix(world_to_cam, "world_to_cam", [(4, 4), (3, 4)])
        K = intrinsics_from_fov(width, height, fov_x=fov_x, fov_y=fov_y).to(w2c.device)
        return cls(K, w2c, width, height, name)

    @classmethod
    def look_at(
        cls,
        eye,
        target,
        up=(0.0, 0.0, 1.0),
        fov_x: float | None = None,
        width: int | None = None,
        height: int | None = None,
        fov_y: float | None = None,
        name: str | None = None,
    ) -> Camera:
        """A camera at ``eye`` [3] looking at ``target`` [3]; ``up`` [3] (default world +Z) appears
        up in the image (it need not be orthogonal to the view direction, only not parallel).
        fov_x and/or fov_y (radians), width and height are required."""
        if width is None or height is None:
            raise ValueError(f"look_at: width and height are required, got width={width}, height={height}")
        eye = _as_matrix(eye, "eye", [(3,)]).to(torch.float64)
        target = _as_matrix(target, "target", [(3,)]).to(eye)
        up = _as_matrix(up, "up", [(3,)]).to(eye)
        fwd = target - eye
        if float(fwd.norm()) < 1e-12:
            raise ValueError(f"look_at: eye and target coincide ({eye.tolist()})")
        fwd = fwd / fwd.norm()
        right = torch.linalg.cross(fwd, up)
        if float(right.norm()) < 1e-9 * max(float(up.norm()), 1e-30):
            raise ValueError(f"look_at: up {up.tolist()} is parallel to the view direction {fwd.tolist()}")
        right = right / right.norm()
        down = torch.linalg.cross(fwd, right)
        R = torch.stack([right, down, fwd], dim=0)  # rows: camera axes in world coordinates
        w2c = torch.eye(4, dtype=eye.dtype, device=eye.device)
        w2c[:3, :3] = R
        w2c[:3, 3] = -R @ eye
        if fov_x is None and fov_y is None:
            raise ValueError("look_at: give fov_x and/or fov_y (radians)")
        return cls.from_fov(w2c, width, height, fov_x=fov_x, fov_y=fov_y, name=name)

    # ---- conversions --------------------------------------------------------------------------

    def to(self, device: torch.device | str) -> Camera:
        """The same camera with its tensors on ``device``."""
        return Camera._unchecked(
            self.K.to(device), self.world_to_cam.to(device), self.width, self.height, self.name
        )

    def to_blender_c2w(self) -> Tensor:
        """[4,4] float32 Blender/NeRF camera-to-world (OpenGL axes); inverse of ``from_blender``."""
        c2w = _rigid_inverse(self.world_to_cam.to(torch.float64))
        flip = torch.tensor(_GL_TO_CV, dtype=c2w.dtype, device=c2w.device)
        return (c2w * flip).to(torch.float32)

    def scaled(self, factor: float) -> Camera:
        """The camera for the image resized by ``factor`` (0.5, 0.25, ..., or > 1).

        Size is ``scaled_size(W, H, factor)``. fx, s, cx are multiplied by the exact ratio
        W'/W and fy, cy by H'/H (not by ``factor``): in the continuous convention the image spans
        [0, W] x [0, H], so this maps the old image rectangle exactly onto the new one, and pixel
        centres stay at +0.5 in both. This matches area / box downsampling (each new pixel
        averages the old pixels it covers).
        """
        new_w, new_h = scaled_size(self.width, self.height, factor)
        return self.resized(new_w, new_h)

    def resized(self, width: int, height: int) -> Camera:
        """The camera for the image resampled to ``width`` x ``height``; see ``scaled``."""
        width = _as_size(width, "width")
        height = _as_size(height, "height")
        sx = width / self.width
        sy = height / self.height
        scale = torch.tensor([[sx], [sy], [1.0]], dtype=self.K.dtype, device=self.K.device)
        return Camera._unchecked(self.K * scale, self.world_to_cam, width, height, self.name)

    # ---- properties ---------------------------------------------------------------------------

    @property
    def device(self) -> torch.device:
        return self.K.device

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    @property
    def fov_x(self) -> float:
        """2·atan(W / (2 fx)), radians (nominal: ignores an off-centre principal point)."""
        return 2.0 * math.atan(0.5 * self.width / self.fx)

    @property
    def fov_y(self) -> float:
        """2·atan(H / (2 fy)), radians."""
        return 2.0 * math.atan(0.5 * self.height / self.fy)

    @property
    def rotation(self) -> Tensor:
        """[3,3] float32 world-to-camera rotation R (rows: camera x, y, z axes in world)."""
        return self.world_to_cam[:3, :3]

    @property
    def translation(self) -> Tensor:
        """[3] float32 world-to-camera translation t (p_cam = R p_world + t)."""
        return self.world_to_cam[:3, 3]

    @property
    def cam_to_world(self) -> Tensor:
        """[4,4] float32 OpenCV camera-to-world (the rigid inverse of ``world_to_cam``)."""
        return _rigid_inverse(self.world_to_cam)

    @property
    def center(self) -> Tensor:
        """[3] float32 camera centre in world space, -R^T t."""
        return -(self.rotation.T @ self.translation)

    @property
    def forward(self) -> Tensor:
        """[3] float32 unit optical axis (camera +z) in world space."""
        return self.rotation[2]

    @property
    def right(self) -> Tensor:
        """[3] float32 unit image-right axis (camera +x) in world space."""
        return self.rotation[0]

    @property
    def down(self) -> Tensor:
        """[3] float32 unit image-down axis (camera +y) in world space."""
        return self.rotation[1]

    def __repr__(self) -> str:
        c = [round(v, 4) for v in self.center.detach().cpu().tolist()]
        return (
            f"Camera(name={self.name!r}, {self.width}x{self.height}, fx={self.fx:.4g}, fy={self.fy:.4g}, "
            f"cx={self.cx:.4g}, cy={self.cy:.4g}, center={c}, device={self.device})"
        )

    # ---- pixels and rays ----------------------------------------------------------------------

    def pixel_centers(self) -> Tensor:
        """[H,W,2] float32 continuous coordinates (x, y) = (i + 0.5, j + 0.5) of every pixel."""
        xs = torch.arange(self.width, dtype=torch.float32, device=self.device) + 0.5
        ys = torch.arange(self.height, dtype=torch.float32, device=self.device) + 0.5
        yy, xx = torch.meshgrid(ys, xs, indexing="ij")
        return torch.stack([xx, yy], dim=-1)

    def _cam_dirs(self, pixels: Tensor) -> Tensor:
        """[..., 2] pixels -> [..., 3] camera-space directions (xn, yn, 1) (not unit)."""
        dt = _work_dtype(pixels)
        K = self.K.to(dt)
        p = pixels.to(dt)
        yn = (p[..., 1] - K[1, 2]) / K[1, 1]
        xn = (p[..., 0] - K[0, 2] - K[0, 1] * yn) / K[0, 0]
        return torch.stack([xn, yn, torch.ones_like(xn)], dim=-1)

    def generate_rays(
        self, pixels: Tensor | None = None, return_depth_scale: bool = False
    ) -> tuple[Tensor, Tensor] | tuple[Tensor, Tensor, Tensor]:
        """World-space rays through pixels.

        pixels: None for every pixel centre (rays [H,W,3]), or float [..., 2] continuous
            coordinates (x = column, y = row; centre of pixel (i, j) at (i + 0.5, j + 0.5)),
            e.g. [R,2] -> rays [R,3].
        Returns (origins, directions[, depth_scale]): origins [..., 3] (the camera centre,
        materialised), unit directions [..., 3], both float32 (float64 if pixels are), and with
        ``return_depth_scale`` the cosine to the optical axis [...] (see ``ray_to_depth_scale``).
        """
        if pixels is None:
            if not (self.K.requires_grad or self.world_to_cam.requires_grad):
                return self._all_pixel_rays(return_depth_scale)
            pixels = self.pixel_centers()
        else:
            pixels = _check_pixels(pixels)
        d_cam = self._cam_dirs(pixels)
        inv_len = torch.rsqrt((d_cam * d_cam).sum(-1))  # finite: |d_cam| >= 1 as its z is 1
        R = self.rotation.to(d_cam.dtype)
        dirs = (d_cam * inv_len[..., None]) @ R  # R^T d for row vectors
        origins = self.center.to(d_cam.dtype).expand_as(dirs).contiguous()
        if return_depth_scale:
            return origins, dirs, inv_len
        return origins, dirs

    def pixel_directions(self) -> Tensor:
        """[H,W,3] float32 unit world directions through every pixel centre: ``generate_rays()[1]``
        without materialising the origins (differentiable w.r.t. K and the pose like it)."""
        if self.K.requires_grad or self.world_to_cam.requires_grad:
            return self.generate_rays()[1]
        return self._grid_dirs()[0]

    def _grid_dirs(self) -> tuple[Tensor, Tensor]:
        """Unit world directions [H,W,3] and 1/|K^-1 p| [H,W] of every pixel centre in a few ops:
        the cached homogeneous pixel grid times one per-camera 3x3 matrix (K^-1 then R^T, cached
        while K and the pose are unchanged), normalised. The same rays as the per-pixel formulas
        to float32 rounding (a training step renders one view: ~45 fewer dispatched ops per call)."""
        grid = _pixel_grid(self.width, self.height, str(self.device))  # [H*W, 3]
        d_world = grid @ _ray_matrix(self)  # (K^-1 p)^T R = R^T K^-1 p as a row
        inv_len = torch.rsqrt((d_world * d_world).sum(-1))
        dirs = (d_world * inv_len[:, None]).reshape(self.height, self.width, 3)
        return dirs, inv_len.reshape(self.height, self.width)

    def _all_pixel_rays(self, return_depth_scale: bool):
        """generate_rays() for every pixel centre (see _grid_dirs)."""
        dirs, inv_len = self._grid_dirs()
        origins = self.center.expand_as(dirs).contiguous()
        if return_depth_scale:
            return origins, dirs, inv_len
        return origins, dirs

    def ray_to_depth_scale(self, pixels: Tensor | None = None) -> Tensor:
        """cos(angle between the ray and the optical axis) = z-depth / ray distance.

        pixels: None (-> [H,W]) or float [..., 2] (-> [...]). z_depth = distance · scale,
        distance = z_depth / scale; the scale is in (0, 1], 1 on the optical axis.
        """
        pixels = self.pixel_centers() if pixels is None else _check_pixels(pixels)
        d_cam = self._cam_dirs(pixels)
        return torch.rsqrt((d_cam * d_cam).sum(-1))

    # ---- projection ---------------------------------------------------------------------------

    def world_to_camera(self, points: Tensor) -> Tensor:
        """[..., 3] world points -> [..., 3] OpenCV camera-space points (float32 or float64)."""
        points = _check_points(points)
        dt = _work_dtype(points)
        R = self.rotation.to(dt)
        t = self.translation.to(dt)
        return points.to(dt) @ R.T + t

    def project(self, points: Tensor) -> tuple[Tensor, Tensor]:
        """Project world points.

        points: [..., 3] float. Returns (pixels [..., 2], depth [...]): continuous pixel
        coordinates (centre of pixel (i, j) at (i + 0.5, j + 0.5)) and camera-space z. Points with
        depth <= 0 are behind the camera: their pixels are finite but meaningless (z is clamped
        away from 0); mask them with ``depth > 0``. Differentiable in ``points``.
        """
        p = self.world_to_camera(points)
        z = p[..., 2]
        xn = safe_div(p[..., 0], z)
        yn = safe_div(p[..., 1], z)
        K = self.K.to(p.dtype)
        u = K[0, 0] * xn + K[0, 1] * yn + K[0, 2]
        v = K[1, 1] * yn + K[1, 2]
        return torch.stack([u, v], dim=-1), z

    def unproject(self, pixels: Tensor, depth: Tensor | float) -> Tensor:
        """Lift pixels to world points at camera-space z ``depth``.

        pixels: float [..., 2] continuous coordinates; depth: [...] (broadcastable) or a number.
        Returns [..., 3] world points; inverse of ``project``.
        """
        pixels, depth = _check_pixels_depth(pixels, depth, "depth")
        d_cam = self._cam_dirs(pixels)
        p_cam = d_cam * depth.to(d_cam.dtype)[..., None]
        return self._cam_to_world_points(p_cam)

    def unproject_distance(self, pixels: Tensor, distance: Tensor | float) -> Tensor:
        """Lift pixels to world points at ray distance ``distance`` from the camera centre.

        pixels: float [..., 2]; distance: [...] (broadcastable) or a number. Returns [..., 3]
        = origin + distance · direction of ``generate_rays(pixels)``.
        """
        pixels, distance = _check_pixels_depth(pixels, distance, "distance")
        origins, dirs = self.generate_rays(pixels)
        return origins + dirs * distance.to(dirs.dtype)[..., None]

    def in_image(self, pixels: Tensor, depth: Tensor | None = None) -> Tensor:
        """bool [...]: pixels [..., 2] inside [0, W) x [0, H) (and depth [...] > 0 if given)."""
        pixels = _check_pixels(pixels)
        ok = (pixels[..., 0] >= 0) & (pixels[..., 0] < self.width)
        ok = ok & (pixels[..., 1] >= 0) & (pixels[..., 1] < self.height)
        if depth is not None:
            ok = ok & (depth > 0)
        return ok

    def _cam_to_world_points(self, p_cam: Tensor) -> Tensor:
        R = self.rotation.to(p_cam.dtype)
        t = self.translation.to(p_cam.dtype)
        return (p_cam - t) @ R  # R^T (p - t) for row vectors


# ----------------------------------------------------------------------------------------------
# batching


def stack_cameras(cameras: Sequence[Camera]) -> dict[str, Tensor]:
    """Batch cameras for batched kernels.

    Returns a dict of tensors on the cameras' (common) device: ``K`` [C,3,3] float32,
    ``world_to_cam`` [C,4,4] float32, ``cam_to_world`` [C,4,4] float32, ``widths`` [C] int64,
    ``heights`` [C] int64.
    """
    if isinstance(cameras, Camera):
        raise TypeError("stack_cameras expects a sequence of Camera, got a single Camera; wrap it in a list")
    cameras = list(cameras)
    if not cameras:
        raise ValueError("stack_cameras: need at least one Camera, got an empty sequence")
    for i, c in enumerate(cameras):
        if not isinstance(c, Camera):
            raise TypeError(f"stack_cameras: cameras[{i}] must be a Camera, got {type(c).__name__}")
    device = cameras[0].device
    for i, c in enumerate(cameras):
        if c.device != device:
            raise ValueError(f"stack_cameras: cameras[{i}] is on {c.device}, cameras[0] on {device}")
    w2c = torch.stack([c.world_to_cam for c in cameras])
    return {
        "K": torch.stack([c.K for c in cameras]),
        "world_to_cam": w2c,
        "cam_to_world": _rigid_inverse(w2c),
        "widths": torch.tensor([c.width for c in cameras], dtype=torch.int64, device=device),
        "heights": torch.tensor([c.height for c in cameras], dtype=torch.int64, device=device),
    }


# ----------------------------------------------------------------------------------------------
# private helpers


def _validate_K(K: Tensor) -> None:
    Kc = K.detach().to("cpu", torch.float64)
    fx, fy = float(Kc[0, 0]), float(Kc[1, 1])
    if not (fx > 0 and fy > 0):
        raise ValueError(
            f"K must have positive focal lengths K[0,0] = fx and K[1,1] = fy, got fx={fx}, fy={fy}"
        )
    lower = [float(Kc[1, 0]), float(Kc[2, 0]), float(Kc[2, 1])]
    if max(abs(v) for v in lower) > K_STRUCTURE_TOL or abs(float(Kc[2, 2]) - 1.0) > K_STRUCTURE_TOL:
        raise ValueError(
            "K must be upper triangular with K[2] = [0, 0, 1] ([[fx, s, cx], [0, fy, cy], [0, 0, 1]]), "
            f"got {Kc.tolist()}"
        )


def _validate_rigid(R: Tensor, name: str) -> None:
    """R [3,3]: orthonormal with det +1 (a proper rotation), else ValueError naming ``name``."""
    Rc = R.detach().to("cpu", torch.float64)
    det = float(torch.linalg.det(Rc))
    if abs(det) < SINGULAR_DET_TOL:
        raise ValueError(f"{name} is not invertible (det of its 3x3 block is {det:.3g}): {Rc.tolist()}")
    err = float((Rc @ Rc.T - torch.eye(3, dtype=Rc.dtype)).abs().max())
    if err > ROTATION_ORTHO_TOL:
        raise ValueError(
            f"{name} must be a rigid pose: its 3x3 block must be orthonormal (max |R R^T - I| <= "
            f"{ROTATION_ORTHO_TOL}), got {err:.3g} (scaled or sheared matrix?): {Rc.tolist()}"
        )
    if det < 0:
        raise ValueError(
            f"{name} has a reflecting rotation block (det {det:.3g} < 0): a left-handed frame; "
            "check the OpenGL/OpenCV axis convention of the input"
        )


def _rigid_inverse(m: Tensor) -> Tensor:
    """[..., 4, 4] rigid transforms -> their inverses (R^T, -R^T t)."""
    R = m[..., :3, :3]
    t = m[..., :3, 3:]
    Rt = R.transpose(-1, -2)
    out = torch.zeros_like(m)
    out[..., :3, :3] = Rt
    out[..., :3, 3:] = -(Rt @ t)
    out[..., 3, 3] = 1.0
    return out


def _check_points(points) -> Tensor:
    if not isinstance(points, Tensor):
        raise TypeError(f"points must be a float tensor [..., 3], got {type(points).__name__}")
    if not points.is_floating_point():
        raise TypeError(f"points must be floating point [..., 3], got dtype {points.dtype}")
    if points.dim() < 1 or points.shape[-1] != 3:
        raise ValueError(f"points must have shape [..., 3], got {list(points.shape)}")
    return points


def _check_pixels_depth(pixels, depth, name: str) -> tuple[Tensor, Tensor]:
    pixels = _check_pixels(pixels)
    if not isinstance(depth, Tensor):
        if isinstance(depth, bool) or not isinstance(depth, (int, float)):
            raise TypeError(f"{name} must be a tensor [...] or a number, got {type(depth).__name__}")
        depth = torch.tensor(float(depth), dtype=pixels.dtype, device=pixels.device)
    if not depth.is_floating_point():
        depth = depth.to(pixels.dtype)
    try:
        shape = torch.broadcast_shapes(pixels.shape[:-1], depth.shape)
    except RuntimeError as e:
        raise ValueError(
            f"{name} shape {list(depth.shape)} does not broadcast with pixels [..., 2] of shape "
            f"{list(pixels.shape)}"
        ) from e
    return pixels.expand(*shape, 2), depth.expand(shape)


@functools.lru_cache(maxsize=8)
def _pixel_grid(width: int, height: int, device: str) -> Tensor:
    """[H*W, 3] float32 (x + 0.5, y + 0.5, 1) of every pixel centre, row-major (made once)."""
    with torch.inference_mode(False), torch.no_grad():
        xs = torch.arange(width, dtype=torch.float32, device=device) + 0.5
        ys = torch.arange(height, dtype=torch.float32, device=device) + 0.5
        yy, xx = torch.meshgrid(ys, xs, indexing="ij")
        return torch.stack([xx, yy, torch.ones_like(xx)], dim=-1).reshape(-1, 3)


_RAY_MATRICES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def cached_per_camera(store: weakref.WeakKeyDictionary, cam: Camera, key: tuple, make):
    """``make()`` for ``cam``, cached in ``store`` while K and the pose are unchanged (their
    in-place version counters) and ``key`` is the same; made outside inference mode without
    autograd (a cached inference tensor could not be saved for a later backward). Callers that
    need camera gradients must not use it."""
    full = (cam.K._version, cam.world_to_cam._version, *key)
    hit = store.get(cam)
    if hit is not None and hit[0] == full:
        return hit[1]
    with torch.inference_mode(False), torch.no_grad():
        val = make()
    store[cam] = (full, val)
    return val


def _ray_matrix(cam: Camera) -> Tensor:
    """Per camera: the [3,3] matrix (R^T K^-1)^T = K^-T R, cached."""
    return cached_per_camera(_RAY_MATRICES, cam, (), lambda: _make_ray_matrix(cam))


def _make_ray_matrix(cam: Camera) -> Tensor:
    K = cam.K.double()
    fx, s, cx, fy, cy = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
    # K^-1 of the upper-triangular pinhole matrix in closed form (float64, then float32).
    kinv = torch.zeros(3, 3, dtype=torch.float64, device=K.device)
    kinv[0, 0], kinv[0, 1], kinv[0, 2] = 1.0 / fx, -s / (fx * fy), (s * cy - cx * fy) / (fx * fy)
    kinv[1, 1], kinv[1, 2] = 1.0 / fy, -cy / fy
    kinv[2, 2] = 1.0
    return (kinv.T @ cam.rotation.double()).to(torch.float32)
