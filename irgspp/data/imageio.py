"""PNG read/write with explicit sRGB / linear handling, and the small depth / normal codecs the
dataset formats use.

Every reader returns float32 numpy arrays in [0, 1] (8- or 16-bit PNG), row 0 = top. Writers
quantise with rounding and write to a temporary file in the target directory, then rename it
into place, so an interrupted run never leaves a half-written image.

Colour conventions (DESIGN.md): radiance is linear inside; ``rgba.png``-style photographs are
sRGB-encoded with straight (not premultiplied) alpha; TensoIR ``albedo.png`` is linear; normals
are stored as (n + 1) / 2; NeRO depth is uint16 with depth = v / 65535 · 15.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

__all__ = [
    "srgb_to_linear",
    "linear_to_srgb",
    "read_png",
    "write_png",
    "read_rgba",
    "write_rgba",
    "decode_normal",
    "encode_normal",
    "decode_depth16",
    "encode_depth16",
    "NERO_DEPTH_MAX",
    "NERO_DEPTH_INVALID",
]

# NeRO / GlossySynthetic depth PNGs: uint16 v, depth = v / 65535 * 15; depth >= 14.5 is background.
NERO_DEPTH_MAX = 15.0
NERO_DEPTH_INVALID = 14.5

# sRGB transfer function (IEC 61966-2-1).
_SRGB_LINEAR_CUTOFF = 0.0031308
_SRGB_ENCODED_CUTOFF = 0.04045


def srgb_to_linear(x: np.ndarray) -> np.ndarray:
    """sRGB-encoded values in [0, 1] -> linear (same shape, float32)."""
    x = np.clip(np.asarray(x, dtype=np.float32), 0.0, 1.0)
    return np.where(x <= _SRGB_ENCODED_CUTOFF, x / 12.92, ((x + 0.055) / 1.055) ** 2.4).astype(np.float32)


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    """Linear values -> sRGB-encoded in [0, 1] (clipped first; same shape, float32)."""
    x = np.clip(np.asarray(x, dtype=np.float32), 0.0, 1.0)
    return np.where(x <= _SRGB_LINEAR_CUTOFF, x * 12.92, 1.055 * np.power(x, 1.0 / 2.4) - 0.055).astype(
        np.float32
    )


def _path(path) -> Path:
    if not isinstance(path, (str, os.PathLike)):
        raise TypeError(f"path must be a str or os.PathLike, got {type(path).__name__}")
    return Path(path)


def read_png(path) -> np.ndarray:
    """Read a PNG as float32 in [0, 1]: [H, W] (grey) or [H, W, C] (C = 2, 3, 4), no colour transform.

    Raises FileNotFoundError (missing) or ValueError (not a decodable PNG) naming the path.
    """
    img, scale = _read_png_stored(path)
    return np.ascontiguousarray(img.astype(np.float32) / scale)


# sRGB decoding tables of the stored integer codes, built on first use: table[v] is
# srgb_to_linear(v / scale) computed as for a whole image, so a lookup gives the same floats.
_SRGB_TABLES: dict[int, np.ndarray] = {}


def _srgb_table(scale: float) -> np.ndarray:
    n = int(scale) + 1
    if n not in _SRGB_TABLES:
        _SRGB_TABLES[n] = srgb_to_linear(np.arange(n, dtype=np.float32) / scale)
    return _SRGB_TABLES[n]


def _read_png_stored(path) -> tuple[np.ndarray, float]:
    """A PNG's stored codes (uint8 / uint16 / bool array) and the scale that maps them to [0, 1]."""
    import imageio.v3 as iio

    p = _path(path)
    if not p.is_file():
        raise FileNotFoundError(f"image file not found: {p}")
    try:
        img = iio.imread(p)
    except Exception as e:  # imageio/pillow raise many types for truncated or foreign files
        raise ValueError(f"{p}: could not decode image (expected an 8- or 16-bit PNG): {e}") from e
    if img.dtype == np.uint8:
        scale = 255.0
    elif img.dtype == np.uint16:
        scale = 65535.0
    elif img.dtype == np.bool_:
        scale = 1.0
    else:
        raise ValueError(f"{p}: expected an 8- or 16-bit PNG, got pixel dtype {img.dtype}")
    if img.ndim not in (2, 3):
        raise ValueError(f"{p}: expected a 2D image, got array of shape {img.shape}")
    return img, scale


def _atomic_write(p: Path, arr: np.ndarray) -> None:
    import imageio.v3 as iio

    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=".tmp_", suffix=".png")
    os.close(fd)
    try:
        iio.imwrite(tmp, arr, extension=".png")
        os.replace(tmp, p)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_png(path, img: np.ndarray, bits: int = 8) -> None:
    """Write float values in [0, 1] (clipped) as an 8- or 16-bit PNG, no colour transform.

    img: [H, W] or [H, W, C] with C in (1, 3, 4). 16-bit is supported for grey images only.
    """
    p = _path(path)
    a = np.asarray(img, dtype=np.float64)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    if not (a.ndim == 2 or (a.ndim == 3 and a.shape[2] in (3, 4))):
        raise ValueError(f"img must have shape [H, W] or [H, W, 3|4], got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"img for {p} has NaN or Inf values")
    if bits == 8:
        q = np.round(np.clip(a, 0, 1) * 255.0).astype(np.uint8)
    elif bits == 16:
        if a.ndim != 2:
            raise ValueError(f"16-bit PNGs are written for grey [H, W] images only, got {a.shape}")
        q = np.round(np.clip(a, 0, 1) * 65535.0).astype(np.uint16)
    else:
        raise ValueError(f"bits must be 8 or 16, got {bits!r}")
    _atomic_write(p, q)


def read_rgba(path, srgb: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Read an RGB(A) PNG -> (rgb [H, W, 3] float32 linear, alpha [H, W] float32).

    srgb: decode the colour channels from sRGB (photographs) or keep them as stored (linear data).
    A PNG without alpha gets alpha = 1; a grey PNG is broadcast to three channels.
    """
    raw, scale = _read_png_stored(path)
    if raw.ndim == 2:
        raw = raw[..., None]
    c = raw.shape[2]
    colour = raw[..., :1] if c in (1, 2) else raw[..., :3]
    if srgb and raw.dtype != np.bool_:
        # Integer codes: a table lookup, the same floats as decoding every pixel (and ~10x faster).
        rgb = _srgb_table(scale)[colour]
    else:
        rgb = colour.astype(np.float32) / scale
        if srgb:
            rgb = srgb_to_linear(rgb)
    if rgb.shape[2] == 1:
        rgb = np.repeat(rgb, 3, axis=2)
    alpha = raw[..., -1].astype(np.float32) / scale if c in (2, 4) else np.ones(raw.shape[:2], np.float32)
    return np.ascontiguousarray(rgb, dtype=np.float32), np.ascontiguousarray(alpha, dtype=np.float32)


def write_rgba(path, rgb: np.ndarray, alpha: np.ndarray | None = None, srgb: bool = True) -> None:
    """Write linear rgb [H, W, 3] (straight alpha) and optional alpha [H, W] as an 8-bit PNG,
    sRGB-encoding the colour when ``srgb``."""
    rgb = np.asarray(rgb, dtype=np.float32)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"rgb must have shape [H, W, 3], got {rgb.shape}")
    enc = linear_to_srgb(rgb) if srgb else np.clip(rgb, 0, 1)
    if alpha is not None:
        alpha = np.asarray(alpha, dtype=np.float32)
        if alpha.shape != rgb.shape[:2]:
            raise ValueError(f"alpha must have shape {list(rgb.shape[:2])}, got {list(alpha.shape)}")
        enc = np.concatenate([enc, alpha[..., None]], axis=2)
    write_png(path, enc)


def decode_normal(img: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """(n + 1) / 2 encoded [H, W, 3] in [0, 1] -> unit normals [H, W, 3]; (near-)zero vectors stay 0."""
    n = np.asarray(img, dtype=np.float32)[..., :3] * 2.0 - 1.0
    length = np.linalg.norm(n, axis=-1, keepdims=True)
    return np.where(length > eps, n / np.maximum(length, eps), 0.0).astype(np.float32)


def encode_normal(n: np.ndarray) -> np.ndarray:
    """Unit normals [H, W, 3] -> (n + 1) / 2 in [0, 1]."""
    return np.clip((np.asarray(n, dtype=np.float32) + 1.0) * 0.5, 0.0, 1.0)


def decode_depth16(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """NeRO uint16 depth read as v/65535 in [0, 1] -> (depth [H, W] float32, valid [H, W] bool).

    depth = v · 15; pixels at depth >= 14.5 are background (depth set to 0, valid False).
    """
    v = np.asarray(v, dtype=np.float32)
    if v.ndim == 3:
        v = v[..., 0]
    d = v * NERO_DEPTH_MAX
    valid = d < NERO_DEPTH_INVALID
    return np.where(valid, d, 0.0).astype(np.float32), valid


def encode_depth16(depth: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """z-depth [H, W] and valid [H, W] bool -> values in [0, 1] for ``write_png(bits=16)``; invalid
    pixels get 1 (depth 15). Raises ValueError if a valid depth is >= 14.5 (not representable)."""
    depth = np.asarray(depth, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool)
    if valid.any() and float(depth[valid].max()) >= NERO_DEPTH_INVALID:
        raise ValueError(
            f"depth up to {float(depth[valid].max()):.3f} cannot be stored in NeRO's uint16 encoding "
            f"(valid depth must be < {NERO_DEPTH_INVALID})"
        )
    return np.where(valid, depth / NERO_DEPTH_MAX, 1.0)
