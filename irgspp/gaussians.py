"""2D Gaussian surfels with PBR materials: parameters, activations, PLY I/O.

``Gaussians2D`` holds the raw (unconstrained, optimisable) parameters; properties give the
activated values the renderers take:

- means [N,3] world positions (raw = activated)
- quats [N,4] rotations (w, x, y, z), raw; normalised by the renderers
- scales [N,2] = exp(log_scales) tangent scales (world units)
- opacities [N] = sigmoid(opacity_logits)
- sh [N,K,3] SH coefficients (3DGS basis; K = (degree+1)^2), raw
- albedo [N,3] = sigmoid(albedo_logits), roughness [N] = sigmoid(roughness_logits),
  metallic [N] = sigmoid(metallic_logits)

PLY layout (binary little-endian, one ``vertex`` element, float32; the common 2DGS layout plus
materials): x, y, z, nx, ny, nz (zeros, as 3DGS/2DGS write them), f_dc_0..2, f_rest_* (3DGS order:
channel-major, i.e. sh[:, 1:, :].transpose(1, 2) flattened), opacity (logit), scale_0, scale_1
(log), rot_0..3 (raw quaternion w, x, y, z), then albedo_0..2, roughness, metallic (logits).
Files without the material fields (plain 2DGS output) load with the defaults below.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, fields

import numpy as np
import torch
from torch import Tensor

# Material logits for PLY files that carry none: albedo and roughness 0.5 (the midpoint, no
# preference), metallic 0.01 (most objects are mostly dielectric; exactly 0 has no logit).
DEFAULT_ALBEDO_LOGIT = 0.0
DEFAULT_ROUGHNESS_LOGIT = 0.0
DEFAULT_METALLIC_LOGIT = math.log(0.01 / 0.99)

_PLY_TYPES = {
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
    "uchar": "u1",
    "uint8": "u1",
    "char": "i1",
    "int8": "i1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
}


@dataclass
class Gaussians2D:
    """Raw parameters of N surfels (see the module docstring); all on one device, float32."""

    means: Tensor
    quats: Tensor
    log_scales: Tensor
    opacity_logits: Tensor
    sh: Tensor
    albedo_logits: Tensor
    roughness_logits: Tensor
    metallic_logits: Tensor

    def __post_init__(self) -> None:
        if not isinstance(self.means, Tensor) or self.means.dim() != 2 or self.means.shape[1] != 3:
            raise ValueError(f"means: expected [N,3], got {getattr(self.means, 'shape', type(self.means))}")
        n = self.means.shape[0]
        want = {
            "quats": (n, 4),
            "log_scales": (n, 2),
            "opacity_logits": (n,),
            "albedo_logits": (n, 3),
            "roughness_logits": (n,),
            "metallic_logits": (n,),
        }
        for name, shape in want.items():
            t = getattr(self, name)
            if not isinstance(t, Tensor) or tuple(t.shape) != shape:
                raise ValueError(f"{name}: expected {list(shape)}, got {list(getattr(t, 'shape', []))}")
        if (
            not isinstance(self.sh, Tensor)
            or self.sh.dim() != 3
            or self.sh.shape[0] != n
            or self.sh.shape[2] != 3
        ):
            raise ValueError(f"sh: expected [N,K,3] with N = {n}, got {list(getattr(self.sh, 'shape', []))}")
        if self.sh.shape[1] not in (1, 4, 9, 16):
            raise ValueError(f"sh: K must be (degree+1)^2 for degree 0..3, got {self.sh.shape[1]}")
        devs = {getattr(self, f.name).device for f in fields(self)}
        if len(devs) != 1:
            raise ValueError(f"Gaussians2D: all parameters must be on one device, got {devs}")

    # ---- construction ------------------------------------------------------------------------

    @classmethod
    def from_points(
        cls,
        points: Tensor,
        normals: Tensor | None = None,
        colors: Tensor | None = None,
        scale: float | Tensor = 0.01,
        opacity: float = 0.1,
        sh_degree: int = 3,
    ) -> Gaussians2D:
        """Surfels at points [N,3], tangent to planes with the given normals [N,3] (random
        orientation when None), colours [N,3] in [0,1] (grey when None), isotropic scale."""
        from .sh import num_sh_coeffs, rgb_to_sh_dc

        n = points.shape[0]
        dev, dt = points.device, torch.float32
        if normals is None:
            quats = torch.randn(n, 4, device=dev, dtype=dt)
        else:
            quats = _quat_from_z(normals.to(dt))
        sh = torch.zeros(n, num_sh_coeffs(sh_degree), 3, device=dev, dtype=dt)
        if colors is not None:
            sh[:, 0] = rgb_to_sh_dc(colors.to(dt))
        s = torch.as_tensor(scale, dtype=dt, device=dev).expand(n).reshape(n, 1).expand(n, 2)
        lo = math.log(opacity / (1.0 - opacity))
        return cls(
            means=points.to(dt).clone(),
            quats=quats,
            log_scales=torch.log(s).clone(),
            opacity_logits=torch.full((n,), lo, device=dev, dtype=dt),
            sh=sh,
            albedo_logits=torch.full((n, 3), DEFAULT_ALBEDO_LOGIT, device=dev, dtype=dt),
            roughness_logits=torch.full((n,), DEFAULT_ROUGHNESS_LOGIT, device=dev, dtype=dt),
            metallic_logits=torch.full((n,), DEFAULT_METALLIC_LOGIT, device=dev, dtype=dt),
        )

    # ---- activated values -------------------------------------------------------------------

    @property
    def num(self) -> int:
        return self.means.shape[0]

    @property
    def device(self) -> torch.device:
        return self.means.device

    @property
    def sh_degree(self) -> int:
        return round(self.sh.shape[1] ** 0.5) - 1

    @property
    def scales(self) -> Tensor:
        return torch.exp(self.log_scales)

    @property
    def opacities(self) -> Tensor:
        return torch.sigmoid(self.opacity_logits)

    @property
    def albedo(self) -> Tensor:
        return torch.sigmoid(self.albedo_logits)

    @property
    def roughness(self) -> Tensor:
        return torch.sigmoid(self.roughness_logits)

    @property
    def metallic(self) -> Tensor:
        return torch.sigmoid(self.metallic_logits)

    def materials(self) -> Tensor:
        """[N,5] albedo (3), roughness, metallic: the ``features`` to rasterize for a G-buffer."""
        return torch.cat([self.albedo, self.roughness[:, None], self.metallic[:, None]], dim=-1)

    def raster_args(self) -> dict[str, Tensor]:
        """Keyword arguments means, quats, scales, opacities, sh_coeffs for ``irgspp.raster.rasterize``."""
        return {
            "means": self.means,
            "quats": self.quats,
            "scales": self.scales,
            "opacities": self.opacities,
            "sh_coeffs": self.sh,
        }

    def parameters(self) -> dict[str, Tensor]:
        """Raw parameter tensors by name (hand them to an optimizer; the model owns none)."""
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def requires_grad_(self, flag: bool = True) -> Gaussians2D:
        for t in self.parameters().values():
            t.requires_grad_(flag)
        return self

    def to(self, device: torch.device | str) -> Gaussians2D:
        return Gaussians2D(**{k: v.detach().to(device) for k, v in self.parameters().items()})

    # ---- PLY ----------------------------------------------------------------------------------

    def _ply_columns(self) -> list[tuple[str, np.ndarray]]:
        p = {k: v.detach().to("cpu", torch.float32).numpy() for k, v in self.parameters().items()}
        n = self.num
        cols = [("x", p["means"][:, 0]), ("y", p["means"][:, 1]), ("z", p["means"][:, 2])]
        cols += [(k, np.zeros(n, np.float32)) for k in ("nx", "ny", "nz")]
        cols += [(f"f_dc_{i}", p["sh"][:, 0, i]) for i in range(3)]
        rest = p["sh"][:, 1:, :].transpose(0, 2, 1).reshape(n, -1)
        cols += [(f"f_rest_{i}", rest[:, i]) for i in range(rest.shape[1])]
        cols += [
            ("opacity", p["opacity_logits"]),
            ("scale_0", p["log_scales"][:, 0]),
            ("scale_1", p["log_scales"][:, 1]),
        ]
        cols += [(f"rot_{i}", p["quats"][:, i]) for i in range(4)]
        cols += [(f"albedo_{i}", p["albedo_logits"][:, i]) for i in range(3)]
        cols += [("roughness", p["roughness_logits"]), ("metallic", p["metallic_logits"])]
        return cols

    def save_ply(self, path: str | os.PathLike) -> None:
        """Write the binary PLY (layout in the module docstring) atomically (temp file + rename)."""
        cols = self._ply_columns()
        arr = np.empty(self.num, dtype=[(k, "<f4") for k, _ in cols])
        for k, v in cols:
            arr[k] = v
        header = "ply\nformat binary_little_endian 1.0\n"
        header += f"element vertex {self.num}\n"
        header += "".join(f"property float {k}\n" for k, _ in cols) + "end_header\n"
        path = os.fspath(path)
        tmp = path + ".tmp"
        with open(tmp, "wb") as f:
            f.write(header.encode("ascii"))
            f.write(arr.tobytes())
        os.replace(tmp, path)

    @classmethod
    def load_ply(cls, path: str | os.PathLike, device: torch.device | str = "cpu") -> Gaussians2D:
        """Read a 2DGS / irgspp PLY (binary little- or big-endian). Raises ValueError on a bad
        header, missing fields, or NaN/inf values (naming the field and the count)."""
        path = os.fspath(path)
        if not os.path.isfile(path):
            raise FileNotFoundError(f"load_ply: no such file {path!r}")
        with open(path, "rb") as f:
            data = f.read()
        end = data.find(b"end_header\n")
        if not data.startswith(b"ply") or end < 0:
            raise ValueError(f"load_ply: {path!r} is not a PLY file (no 'ply' magic / end_header)")
        lines = data[:end].decode("ascii", errors="replace").splitlines()
        body = data[end + len(b"end_header\n") :]
        fmt, n, props, in_vertex, offset_before = None, None, [], False, 0
        for ln in lines[1:]:
            tok = ln.split()
            if not tok or tok[0] in ("comment", "obj_info"):
                continue
            if tok[0] == "format":
                fmt = tok[1]
            elif tok[0] == "element":
                in_vertex = tok[1] == "vertex"
                if in_vertex:
                    n = int(tok[2])
                elif n is None:
                    raise ValueError(f"load_ply: {path!r}: elements before 'vertex' are not supported")
            elif tok[0] == "property" and in_vertex:
                if tok[1] == "list":
                    raise ValueError(f"load_ply: {path!r}: list properties in 'vertex' are not supported")
                if tok[1] not in _PLY_TYPES:
                    raise ValueError(f"load_ply: {path!r}: unknown property type {tok[1]!r}")
                props.append((tok[2], _PLY_TYPES[tok[1]]))
        del offset_before
        if fmt not in ("binary_little_endian", "binary_big_endian"):
            raise ValueError(f"load_ply: {path!r}: format {fmt!r} not supported (binary PLY expected)")
        if n is None:
            raise ValueError(f"load_ply: {path!r}: no 'vertex' element")
        endian = "<" if fmt == "binary_little_endian" else ">"
        dt = np.dtype([(k, endian + t) for k, t in props])
        if len(body) < n * dt.itemsize:
            raise ValueError(
                f"load_ply: {path!r} is truncated: {n} vertices need {n * dt.itemsize} bytes, got {len(body)}"
            )
        arr = np.frombuffer(body, dtype=dt, count=n)
        names = set(arr.dtype.names)

        def col(k: str, default: float | None = None) -> np.ndarray:
            if k not in names:
                if default is None:
                    raise ValueError(f"load_ply: {path!r} has no property {k!r} (fields: {sorted(names)})")
                return np.full(n, default, np.float32)
            v = arr[k].astype(np.float32)
            bad = ~np.isfinite(v)
            if bad.any():
                raise ValueError(
                    f"load_ply: {path!r}: property {k!r} has {int(bad.sum())} NaN/inf values of {n}; "
                    "the checkpoint is corrupt (re-export it or prune those splats)"
                )
            return v

        n_rest = sum(1 for k in names if k.startswith("f_rest_"))
        if n_rest % 3 or (n_rest // 3 + 1) not in (1, 4, 9, 16):
            raise ValueError(f"load_ply: {path!r}: {n_rest} f_rest_* fields do not form SH of degree 0..3")
        k_sh = n_rest // 3 + 1
        sh = np.zeros((n, k_sh, 3), np.float32)
        for i in range(3):
            sh[:, 0, i] = col(f"f_dc_{i}")
        if n_rest:
            rest = np.stack([col(f"f_rest_{i}") for i in range(n_rest)], axis=1).reshape(n, 3, k_sh - 1)
            sh[:, 1:, :] = rest.transpose(0, 2, 1)

        def t(x):
            return torch.from_numpy(np.ascontiguousarray(x)).to(device)

        return cls(
            means=t(np.stack([col("x"), col("y"), col("z")], 1)),
            quats=t(np.stack([col(f"rot_{i}") for i in range(4)], 1)),
            log_scales=t(np.stack([col("scale_0"), col("scale_1")], 1)),
            opacity_logits=t(col("opacity")),
            sh=t(sh),
            albedo_logits=t(np.stack([col(f"albedo_{i}", DEFAULT_ALBEDO_LOGIT) for i in range(3)], 1)),
            roughness_logits=t(col("roughness", DEFAULT_ROUGHNESS_LOGIT)),
            metallic_logits=t(col("metallic", DEFAULT_METALLIC_LOGIT)),
        )


def _quat_from_z(normals: Tensor) -> Tensor:
    """Quaternions (w, x, y, z) [N,4] rotating +z onto the unit normals [N,3] (shortest arc)."""
    from .numerics import safe_normalize

    n = safe_normalize(normals)
    z = torch.zeros_like(n)
    z[:, 2] = 1.0
    w = 1.0 + n[:, 2]
    axis = torch.linalg.cross(z, n, dim=-1)
    q = torch.cat([w[:, None], axis], dim=-1)
    # n = -z: any half-turn about an axis in the xy plane.
    flip = w < 1e-6
    q[flip] = torch.tensor([0.0, 1.0, 0.0, 0.0], dtype=q.dtype, device=q.device)
    return safe_normalize(q)
