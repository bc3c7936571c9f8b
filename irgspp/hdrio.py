"""HDR image I/O: OpenEXR (via the ``OpenEXR`` 3.x package) and Radiance RGBE ``.hdr``.

Every reader returns a C-contiguous ``np.ndarray`` of shape [H, W, 3], dtype float32, linear
radiance, row 0 at the top of the image. Every writer writes to a temporary file in the target
directory and renames it into place (``os.replace``), so a crash never leaves a half-written
image behind.

Errors: a missing file raises ``FileNotFoundError``; a truncated, corrupt or foreign file raises
``ValueError`` naming the path and what was expected; NaN/Inf pixels raise ``ValueError`` unless
``allow_nonfinite=True``.
"""

from __future__ import annotations

import math
import os
import re
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

__all__ = [
    "read_exr",
    "write_exr",
    "read_hdr",
    "write_hdr",
    "read_hdr_image",
    "write_hdr_image",
    "EXR_COMPRESSIONS",
]

# Only lossless codecs are offered: a written float32 image must read back bit-exactly.
EXR_COMPRESSIONS = ("none", "zip", "zips", "piz", "rle")
_EXR_MAGIC = b"\x76\x2f\x31\x01"

# Radiance's run-length encoding only applies to scanlines of this width range
# (the 4-byte scanline marker stores the width in 15 bits; shorter lines gain nothing).
_RLE_MIN_WIDTH = 8
_RLE_MAX_WIDTH = 0x7FFF
# A run shorter than this is cheaper as literal bytes (Radiance's MINRUN).
_RLE_MIN_RUN = 4
# Run chunks store length + 128 in one byte (max 127); literal chunks store length (max 128).
_RLE_MAX_RUN = 127
_RLE_MAX_LITERAL = 128


# --------------------------------------------------------------------------- helpers


def _path(path: str | os.PathLike) -> Path:
    if not isinstance(path, (str, os.PathLike)):
        raise TypeError(f"path must be a str or os.PathLike, got {type(path).__name__}")
    return Path(path)


def _require_file(path: Path, kind: str) -> None:
    if not path.exists():
        raise FileNotFoundError(f"{kind} file not found: {path}")
    if not path.is_file():
        raise ValueError(f"{path}: expected a {kind} file, found a directory or special file")


def _check_finite(img: np.ndarray, path: Path | str, allow_nonfinite: bool, what: str) -> None:
    if allow_nonfinite:
        return
    bad = ~np.isfinite(img)
    if bad.any():
        raise ValueError(
            f"{path}: {what} has {int(bad.sum())} non-finite values (NaN/Inf); "
            "fix the source image or pass allow_nonfinite=True"
        )


def _as_image(img, name: str = "img") -> np.ndarray:
    """np.ndarray or torch.Tensor [H, W, 3] -> np.ndarray [H, W, 3] float32 (CPU copy if needed)."""
    if hasattr(img, "detach") and hasattr(img, "cpu"):  # torch.Tensor, without importing torch here
        img = img.detach().cpu().numpy()
    if not isinstance(img, np.ndarray):
        raise TypeError(f"{name} must be a numpy array or torch tensor [H, W, 3], got {type(img).__name__}")
    if img.ndim != 3 or img.shape[2] != 3 or img.shape[0] < 1 or img.shape[1] < 1:
        raise ValueError(f"{name} must have shape [H, W, 3] with H, W >= 1, got {tuple(img.shape)}")
    if not np.issubdtype(img.dtype, np.floating):
        raise TypeError(f"{name} must be a floating-point image (float16/32/64), got dtype {img.dtype}")
    return np.ascontiguousarray(img, dtype=np.float32)


def _atomic_write(path: Path, write: Callable[[str], None]) -> None:
    """Call ``write(tmp_path)`` on a temp file beside ``path``, then rename it onto ``path``."""
    directory = path.parent if str(path.parent) else Path(".")
    if not directory.is_dir():
        raise FileNotFoundError(f"output directory does not exist: {directory} (for {path})")
    fd, tmp = tempfile.mkstemp(dir=directory, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


# --------------------------------------------------------------------------- OpenEXR


def _pick_rgb(channels: dict, path: Path) -> list:
    """Choose the pixel arrays to return as R, G, B from an EXR part's channel dict.

    Order of preference: R,G,B; r,g,b; one layer's ``<layer>.R/G/B``; a single Y (or any single)
    channel broadcast to grey. Alpha and other channels are ignored.
    """
    names = list(channels)
    if all(c in channels for c in "RGB"):
        return [channels[c] for c in "RGB"]
    if all(c in channels for c in "rgb"):
        return [channels[c] for c in "rgb"]
    layers = sorted({n.rsplit(".", 1)[0] for n in names if "." in n})
    full = [lay for lay in layers if all(f"{lay}.{c}" in channels for c in "RGB")]
    if len(full) == 1:
        return [channels[f"{full[0]}.{c}"] for c in "RGB"]
    if len(full) > 1:
        raise ValueError(f"{path}: EXR has several RGB layers {full}; expected one (channels: {names})")
    grey = "Y" if "Y" in channels else (names[0] if len(names) == 1 else None)
    if grey is not None:
        return [channels[grey]] * 3
    raise ValueError(f"{path}: expected EXR channels R,G,B (or a single Y channel), found {names}")


def read_exr(path: str | os.PathLike, allow_nonfinite: bool = False) -> np.ndarray:
    """Read an OpenEXR image (first part) as linear RGB.

    HALF and FLOAT channels are returned as float32 (FLOAT bits unchanged). Channels are chosen
    as R,G,B (any alpha or extra channel is ignored), else ``<layer>.R/G/B`` of a single layer,
    else a single-channel (Y) image is broadcast to three equal channels.

    Returns: np.ndarray [H, W, 3] float32, row 0 = top of the data window.
    Raises: FileNotFoundError (missing), ValueError (not an EXR, truncated/corrupt, no usable
    channels, UINT pixels, subsampled channels, or NaN/Inf unless ``allow_nonfinite``).
    """
    import OpenEXR

    p = _path(path)
    _require_file(p, "EXR")
    with open(p, "rb") as f:
        magic = f.read(4)
    if magic != _EXR_MAGIC:
        raise ValueError(f"{p}: not an OpenEXR file (expected magic bytes 76 2f 31 01, got {magic.hex(' ')})")
    try:
        exr = OpenEXR.File(str(p), separate_channels=True)
        part = exr.parts[0]
        channels = {name: ch.pixels for name, ch in part.channels.items()}
    except Exception as e:  # OpenEXR raises RuntimeError/ValueError with a C-level message
        raise ValueError(
            f"{p}: could not decode OpenEXR image (expected a complete, uncorrupted scanline or "
            f"tiled EXR file; it may be truncated): {e}"
        ) from e
    if not channels:
        raise ValueError(f"{p}: EXR file has no channels (expected R,G,B)")
    picked = _pick_rgb(channels, p)
    for a in picked:
        if a is None or a.ndim != 2:
            raise ValueError(
                f"{p}: expected flat (non-deep) 2D EXR channels, got {None if a is None else a.shape}"
            )
        if a.dtype not in (np.float16, np.float32):
            raise ValueError(f"{p}: expected HALF or FLOAT colour channels, got dtype {a.dtype}")
        if a.shape != picked[0].shape:
            raise ValueError(f"{p}: colour channels differ in size (subsampled channels are not supported)")
    img = np.stack([a.astype(np.float32, copy=False) for a in picked], axis=-1)
    _check_finite(img, p, allow_nonfinite, "EXR image")
    return np.ascontiguousarray(img)


def write_exr(path: str | os.PathLike, img, compression: str = "zip", allow_nonfinite: bool = False) -> None:
    """Write ``img`` as a single-part scanline EXR with FLOAT channels R, G, B.

    img: np.ndarray or torch.Tensor [H, W, 3], any float dtype (stored as float32; float32 input
    round-trips bit-exactly). compression: one of ``EXR_COMPRESSIONS`` (all lossless).
    The write is atomic (temp file + rename). Raises ValueError on NaN/Inf unless
    ``allow_nonfinite``.
    """
    import OpenEXR

    p = _path(path)
    data = _as_image(img)
    if compression not in EXR_COMPRESSIONS:
        raise ValueError(f"compression must be one of {EXR_COMPRESSIONS}, got {compression!r}")
    _check_finite(data, p, allow_nonfinite, "image to write")
    codec = {
        "none": OpenEXR.NO_COMPRESSION,
        "zip": OpenEXR.ZIP_COMPRESSION,
        "zips": OpenEXR.ZIPS_COMPRESSION,
        "piz": OpenEXR.PIZ_COMPRESSION,
        "rle": OpenEXR.RLE_COMPRESSION,
    }[compression]
    header = {"compression": codec, "type": OpenEXR.scanlineimage}
    chans = {c: np.ascontiguousarray(data[..., k]) for k, c in enumerate("RGB")}

    def write(tmp: str) -> None:
        OpenEXR.File(header, chans).write(tmp)

    _atomic_write(p, write)


# --------------------------------------------------------------------------- Radiance RGBE


def _parse_hdr_header(buf: bytes, p: Path) -> tuple[int, int, bool, bool, float, int]:
    """Returns (H, W, flip_y, flip_x, exposure, data_offset)."""
    if not buf.startswith(b"#?"):
        raise ValueError(f"{p}: not a Radiance HDR file (expected it to start with '#?RADIANCE')")
    end = buf.find(b"\n\n")
    if end < 0:
        raise ValueError(f"{p}: truncated Radiance header (expected a blank line ending the header)")
    exposure = 1.0
    for line in buf[:end].split(b"\n")[1:]:
        line = line.strip()
        if line.startswith(b"FORMAT="):
            fmt = line[7:].strip()
            if fmt != b"32-bit_rle_rgbe":
                raise ValueError(
                    f"{p}: unsupported Radiance FORMAT {fmt.decode(errors='replace')!r} "
                    "(expected 32-bit_rle_rgbe)"
                )
        elif line.startswith(b"EXPOSURE="):
            try:
                exposure *= float(line[9:])
            except ValueError:
                raise ValueError(f"{p}: bad EXPOSURE line {line.decode(errors='replace')!r}") from None
    nl = buf.find(b"\n", end + 2)
    if nl < 0:
        raise ValueError(f"{p}: truncated Radiance file (expected a resolution line like '-Y 512 +X 1024')")
    res = buf[end + 2 : nl].decode("ascii", errors="replace").strip()
    m = re.fullmatch(r"([+-])Y\s+(\d+)\s+([+-])X\s+(\d+)", res)
    if m is None:
        raise ValueError(f"{p}: unsupported Radiance resolution line {res!r} (expected '-Y H +X W')")
    h, w = int(m.group(2)), int(m.group(4))
    if h < 1 or w < 1:
        raise ValueError(f"{p}: Radiance image has empty size {res!r}")
    return h, w, m.group(1) == "+", m.group(3) == "-", exposure, nl + 1


def _decode_rle_line(buf: bytes, pos: int, w: int, p: Path, row: int) -> tuple[np.ndarray, int]:
    """Decode one new-style RLE scanline starting after its 4-byte marker -> ([W, 4] uint8, pos)."""
    line = np.empty((4, w), dtype=np.uint8)
    n = len(buf)
    for c in range(4):
        x = 0
        dst = line[c]
        while x < w:
            if pos >= n:
                raise ValueError(f"{p}: truncated Radiance pixel data in scanline {row}")
            count = buf[pos]
            pos += 1
            if count > 128:  # run of one byte
                count -= 128
                if pos >= n:
                    raise ValueError(f"{p}: truncated Radiance pixel data in scanline {row}")
                if x + count > w:
                    raise ValueError(
                        f"{p}: corrupt run-length data in scanline {row} (run overflows the line)"
                    )
                dst[x : x + count] = buf[pos]
                pos += 1
            else:  # literal bytes
                if count == 0 or x + count > w:
                    raise ValueError(f"{p}: corrupt run-length data in scanline {row} (bad literal count)")
                if pos + count > n:
                    raise ValueError(f"{p}: truncated Radiance pixel data in scanline {row}")
                dst[x : x + count] = np.frombuffer(buf, np.uint8, count, pos)
                pos += count
            x += count
    return line.T, pos


def _rgbe_to_float(rgbe: np.ndarray) -> np.ndarray:
    """[..., 4] uint8 -> [..., 3] float32. (m + 0.5)·2^(e-136), Radiance's centred decoding that
    pairs with its truncating encoder; e == 0 is black."""
    e = rgbe[..., 3].astype(np.int32)
    scale = np.where(e > 0, np.ldexp(np.float32(1.0), e - 136), np.float32(0.0)).astype(np.float32)
    return ((rgbe[..., :3].astype(np.float32) + 0.5) * scale[..., None]).astype(np.float32)


def _float_to_rgbe(img: np.ndarray) -> np.ndarray:
    """[H, W, 3] float32 (>= 0) -> [H, W, 4] uint8, Radiance's truncating encoder."""
    img = img.astype(np.float64)
    m = img.max(axis=-1)
    mant, ex = np.frexp(m)  # m = mant·2^ex, mant in [0.5, 1)
    tiny = m < 1e-32
    safe_m = np.where(tiny, 1.0, m)
    scale = mant * 256.0 / safe_m
    rgb = np.clip(np.floor(img * scale[..., None]), 0, 255)
    out = np.empty(img.shape[:-1] + (4,), dtype=np.uint8)
    out[..., :3] = np.where(tiny[..., None], 0, rgb).astype(np.uint8)
    out[..., 3] = np.where(tiny, 0, np.clip(ex + 128, 0, 255)).astype(np.uint8)
    return out


def read_hdr(
    path: str | os.PathLike, allow_nonfinite: bool = False, apply_exposure: bool = False
) -> np.ndarray:
    """Read a Radiance RGBE ``.hdr`` image (FORMAT=32-bit_rle_rgbe).

    Scanlines may be flat or new-style run-length encoded (mixed per line). Old-style (pre-1991)
    RLE with (1,1,1,n) repeat pixels is not decoded: such pixels read as near-black colours.
    Resolution lines ``-Y H +X W`` (standard) and the ``+Y``/``-X`` mirrored variants are
    accepted; the result is always top row first, left column first. ``EXPOSURE=`` lines are
    ignored by default, as stb_image, OpenCV and FreeImage do (the stored values are the
    radiance the file's writer meant); with ``apply_exposure=True`` the pixels are divided by
    the product of all EXPOSURE values, recovering Radiance's "original" values.

    Returns: np.ndarray [H, W, 3] float32. Raises FileNotFoundError / ValueError as read_exr.
    """
    p = _path(path)
    _require_file(p, "Radiance HDR")
    buf = p.read_bytes()
    h, w, flip_y, flip_x, exposure, pos = _parse_hdr_header(buf, p)
    rgbe = np.empty((h, w, 4), dtype=np.uint8)
    n = len(buf)
    rle_ok = _RLE_MIN_WIDTH <= w <= _RLE_MAX_WIDTH
    for row in range(h):
        if rle_ok and pos + 4 <= n and buf[pos] == 2 and buf[pos + 1] == 2 and buf[pos + 2] < 128:
            line_w = (buf[pos + 2] << 8) | buf[pos + 3]
            if line_w != w:
                raise ValueError(f"{p}: scanline {row} declares width {line_w}, expected {w}")
            rgbe[row], pos = _decode_rle_line(buf, pos + 4, w, p, row)
        else:
            if pos + 4 * w > n:
                raise ValueError(f"{p}: truncated Radiance pixel data in scanline {row} of {h}")
            rgbe[row] = np.frombuffer(buf, np.uint8, 4 * w, pos).reshape(w, 4)
            pos += 4 * w
    img = _rgbe_to_float(rgbe)
    if flip_y:
        img = img[::-1]
    if flip_x:
        img = img[:, ::-1]
    if apply_exposure:
        if not (math.isfinite(exposure) and exposure > 0):
            raise ValueError(f"{p}: EXPOSURE product {exposure} is not a positive finite number")
        img = img / np.float32(exposure)
    img = np.ascontiguousarray(img, dtype=np.float32)
    _check_finite(img, p, allow_nonfinite, "Radiance image")
    return img


def _encode_rle_channel(b: np.ndarray, out: bytearray) -> None:
    """Append Radiance new-style RLE of one channel of one scanline (b: [W] uint8) to out."""
    w = b.shape[0]
    starts = np.flatnonzero(np.concatenate(([True], b[1:] != b[:-1])))
    lengths = np.diff(np.append(starts, w))
    lit_start = 0  # start of pending literal bytes
    for s, length in zip(starts.tolist(), lengths.tolist(), strict=True):
        if length < _RLE_MIN_RUN:
            continue
        # flush literals before this run
        x = lit_start
        while x < s:
            k = min(_RLE_MAX_LITERAL, s - x)
            out.append(k)
            out += b[x : x + k].tobytes()
            x += k
        val = int(b[s])
        while length > 0:
            k = min(_RLE_MAX_RUN, length)
            out.append(128 + k)
            out.append(val)
            length -= k
            s += k
        lit_start = s
    x = lit_start
    while x < w:
        k = min(_RLE_MAX_LITERAL, w - x)
        out.append(k)
        out += b[x : x + k].tobytes()
        x += k


def write_hdr(path: str | os.PathLike, img, rle: bool = True, allow_nonfinite: bool = False) -> None:
    """Write ``img`` as a Radiance RGBE ``.hdr`` (``-Y H +X W``, FORMAT=32-bit_rle_rgbe).

    img: np.ndarray or torch.Tensor [H, W, 3] float. RGBE has no sign: negative values are
    stored as 0. Precision: each pixel keeps 8 mantissa bits relative to its largest channel
    (relative error <= 2^-8 for that channel). rle: new-style run-length encoding (used only for
    widths in [8, 32767], as the format requires); else flat 4-byte pixels. Atomic write.
    """
    p = _path(path)
    data = _as_image(img)
    _check_finite(data, p, allow_nonfinite, "image to write")
    h, w, _ = data.shape
    rgbe = _float_to_rgbe(np.maximum(data, 0.0))
    out = bytearray(b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n")
    out += f"-Y {h} +X {w}\n".encode("ascii")
    if rle and _RLE_MIN_WIDTH <= w <= _RLE_MAX_WIDTH:
        marker = bytes((2, 2, w >> 8, w & 0xFF))
        for row in range(h):
            out += marker
            for c in range(4):
                _encode_rle_channel(rgbe[row, :, c], out)
    else:
        out += rgbe.tobytes()

    def write(tmp: str) -> None:
        with open(tmp, "wb") as f:
            f.write(out)

    _atomic_write(p, write)


# --------------------------------------------------------------------------- dispatch

_HDR_SUFFIXES = (".hdr", ".pic", ".rgbe")


def read_hdr_image(path: str | os.PathLike, allow_nonfinite: bool = False) -> np.ndarray:
    """Read ``.exr`` (read_exr) or ``.hdr``/``.pic``/``.rgbe`` (read_hdr) by extension.

    Returns: np.ndarray [H, W, 3] float32.
    """
    p = _path(path)
    suffix = p.suffix.lower()
    if suffix == ".exr":
        return read_exr(p, allow_nonfinite=allow_nonfinite)
    if suffix in _HDR_SUFFIXES:
        return read_hdr(p, allow_nonfinite=allow_nonfinite)
    raise ValueError(f"{p}: unknown HDR image extension {suffix!r} (expected .exr or .hdr)")


def write_hdr_image(path: str | os.PathLike, img, allow_nonfinite: bool = False) -> None:
    """Write ``img`` [H, W, 3] float as ``.exr`` (zip, float32) or ``.hdr`` (RLE) by extension."""
    p = _path(path)
    suffix = p.suffix.lower()
    if suffix == ".exr":
        write_exr(p, img, allow_nonfinite=allow_nonfinite)
    elif suffix in _HDR_SUFFIXES:
        write_hdr(p, img, allow_nonfinite=allow_nonfinite)
    else:
        raise ValueError(f"{p}: unknown HDR image extension {suffix!r} (expected .exr or .hdr)")
