"""The one scene type every loader returns.

A ``Scene`` holds, per split ("train", "test"), a list of ``Frame`` (a Camera plus the files its
images come from). Images are decoded lazily on first access, downscaled by the scene's
``resolution`` factor, moved to the scene's device and (by default) cached there.

Tensor conventions of every accessor (float32 on ``scene.device``; H, W of the scaled camera):

- ``rgb``        [H, W, 3] linear radiance, straight (not premultiplied) alpha.
- ``alpha``      [H, W] coverage in [0, 1]; ``mask`` = alpha > 0.5 (bool [H, W]).
- ``albedo``     [H, W, 3] linear base colour (0 outside the object).
- ``normal``     [H, W, 3] unit world-space normal (0 outside the object).
- ``roughness``  [H, W], ``metallic`` [H, W] in [0, 1].
- ``depth``      [H, W] camera-space z (distance along the optical axis); 0 where unknown.
- ``relit(split, i, light)`` -> (rgb [H, W, 3], alpha [H, W]) of the view under env ``light``.

Downscaling (resolution r) is an area average over r x r blocks (``F.interpolate(mode="area")``
when the size is not divisible): colour, albedo, roughness and metallic are averaged weighted by
alpha (premultiplied), normals are averaged then renormalised, depth is averaged over valid
pixels only. Cameras are ``Camera.scaled(1 / r)``, which matches area downsampling exactly.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from ..camera import Camera, scaled_size
from . import imageio as dio

__all__ = ["Scene", "Frame", "Source", "EnvLight", "CHANNELS", "MASK_THRESHOLD"]

# A pixel belongs to the foreground when its coverage exceeds one half (the usual convention of
# the TensoIR / NeRO evaluation scripts; the exact value only matters on anti-aliased edges).
MASK_THRESHOLD = 0.5
# Weights below this (coverage, valid-depth fraction) count as empty when un-premultiplying.
_WEIGHT_EPS = 1e-6

# The GT channels a frame may carry, besides "image" and "relit:<light>".
CHANNELS = ("albedo", "normal", "roughness", "metallic", "depth")

# How a source file is decoded: codec name -> function(path) -> dict of numpy arrays.
_CODECS: dict[str, Callable[[Path, Path | None], dict[str, np.ndarray]]] = {}


def _codec(name: str):
    def deco(fn):
        _CODECS[name] = fn
        return fn

    return deco


@_codec("rgba_srgb")
def _read_rgba_srgb(p: Path, aux: Path | None = None) -> dict[str, np.ndarray]:
    rgb, alpha = dio.read_rgba(p, srgb=True)
    if aux is not None and not _has_alpha(p):
        # NeRO: images without alpha take their mask from the depth PNG (depth < 14.5).
        _, valid = dio.decode_depth16(dio.read_png(aux))
        if valid.shape != alpha.shape:
            raise ValueError(f"{aux}: depth is {valid.shape[::-1]} (WxH), image {p} is {alpha.shape[::-1]}")
        alpha = valid.astype(np.float32)
    return {"rgb": rgb, "alpha": alpha}


def _has_alpha(p: Path) -> bool:
    from PIL import Image

    with Image.open(p) as im:
        return im.mode in ("RGBA", "LA", "PA") or "transparency" in im.info


@_codec("rgb_linear")
def _read_rgb_linear(p: Path, aux: Path | None = None) -> dict[str, np.ndarray]:
    rgb, alpha = dio.read_rgba(p, srgb=False)
    return {"value": rgb, "alpha": alpha}


@_codec("grey_linear")
def _read_grey(p: Path, aux: Path | None = None) -> dict[str, np.ndarray]:
    img = dio.read_png(p)
    return {"value": img if img.ndim == 2 else img[..., 0]}


@_codec("normal_png")
def _read_normal(p: Path, aux: Path | None = None) -> dict[str, np.ndarray]:
    img = dio.read_png(p)
    if img.ndim != 3 or img.shape[2] < 3:
        raise ValueError(f"{p}: expected an RGB normal map encoded as (n + 1) / 2, got shape {img.shape}")
    return {"value": dio.decode_normal(img)}


@_codec("depth16_nero")
def _read_depth16(p: Path, aux: Path | None = None) -> dict[str, np.ndarray]:
    img = dio.read_png(p)
    d, valid = dio.decode_depth16(img)
    return {"value": d, "valid": valid.astype(np.float32)}


@dataclass(frozen=True)
class Source:
    """One file of a frame and how to decode it (codec: one of rgba_srgb, rgb_linear, grey_linear,
    normal_png, depth16_nero)."""

    path: Path
    codec: str
    aux: Path | None = None

    def __post_init__(self) -> None:
        if self.codec not in _CODECS:
            raise ValueError(f"unknown codec {self.codec!r}; expected one of {sorted(_CODECS)}")

    def read(self) -> dict[str, np.ndarray]:
        return _CODECS[self.codec](Path(self.path), None if self.aux is None else Path(self.aux))


@dataclass
class Frame:
    """A view: its (scaled, on-device) camera and its sources.

    sources keys: "image" (required), "albedo", "normal", "roughness", "metallic", "depth",
    "relit:<light>".
    """

    name: str
    camera: Camera
    sources: dict[str, Source] = field(default_factory=dict)


@dataclass(frozen=True)
class EnvLight:
    """A named environment light: its lat-long map file and the radiance scale the scene uses.

    path: .exr / .hdr file or None when the dataset names a light whose map is not available.
    scale: radiance multiplier (the generator's exposure choice); the light is ``scale · map``.
    """

    name: str
    path: Path | None
    scale: float = 1.0

    def load(self, device: torch.device | str = "cpu"):
        """The map as an ``irgspp.envmap.EnvMap`` (radiance × scale) on ``device``."""
        from ..envmap import EnvMap

        if self.path is None:
            raise FileNotFoundError(
                f"environment map of light {self.name!r} is not available; pass envmap_dir= to "
                "load_scene pointing at a folder with <name>.hdr or <name>.exr"
            )
        return EnvMap.from_file(self.path, scale=self.scale, device=device)


def _box_down(x: Tensor, w: Tensor | None, size: tuple[int, int]) -> Tensor:
    """Area-average x [H, W, C] to size (H', W'), weighted by w [H, W, 1] when given."""
    h, wd = size
    xc = x.permute(2, 0, 1)[None]
    if w is None:
        return F.interpolate(xc, size=(h, wd), mode="area")[0].permute(1, 2, 0)
    wc = w.permute(2, 0, 1)[None]
    num = F.interpolate(xc * wc, size=(h, wd), mode="area")
    den = F.interpolate(wc, size=(h, wd), mode="area")
    out = torch.where(den > _WEIGHT_EPS, num / den.clamp_min(_WEIGHT_EPS), torch.zeros_like(num))
    return out[0].permute(1, 2, 0)


class Scene:
    """Cameras and (lazily loaded) images of one dataset scene; see the module docstring.

    Attributes:
        root: dataset folder. format: "blender" | "tensoir" | "nero" | "colmap".
        frames: {split: [Frame]}; cameras: {split: [Camera]} (scaled, on ``device``).
        lights: {name: EnvLight} (env maps known for the scene; may be empty).
        train_light: name of the light the training images were captured under, or None.
        resolution: integer downscale factor r (1, 2, 4, ...). device: where tensors go.
        points: optional [P, 3] float32 sparse points (COLMAP), colors [P, 3] in [0, 1].
        meta: free-form dict (e.g. the generator's gt.json).
    """

    def __init__(
        self,
        root,
        format: str,
        frames: dict[str, list[Frame]],
        native_size: dict[str, list[tuple[int, int]]],
        lights: dict[str, EnvLight] | None = None,
        train_light: str | None = None,
        resolution: int = 1,
        device: torch.device | str = "cpu",
        cache: bool = True,
        points: Tensor | None = None,
        colors: Tensor | None = None,
        meta: dict | None = None,
    ):
        self.root = Path(root)
        self.format = format
        self.frames = frames
        self._native_size = native_size
        self.lights = dict(lights or {})
        self.train_light = train_light
        self.resolution = resolution
        self.device = torch.device(device)
        self.cache = cache
        self.points = points
        self.colors = colors
        self.meta = dict(meta or {})
        self._cache: dict[tuple[str, int, str], dict[str, Tensor]] = {}

    # ---- structure --------------------------------------------------------------------------

    @property
    def splits(self) -> tuple[str, ...]:
        return tuple(self.frames)

    @property
    def cameras(self) -> dict[str, list[Camera]]:
        return {s: [f.camera for f in fr] for s, fr in self.frames.items()}

    @property
    def relight_names(self) -> tuple[str, ...]:
        """Lights with relit GT in the test split (sorted)."""
        names = set()
        for f in self.frames.get("test", []):
            names.update(k.split(":", 1)[1] for k in f.sources if k.startswith("relit:"))
        return tuple(sorted(names))

    def __len__(self) -> int:
        return sum(len(v) for v in self.frames.values())

    def __repr__(self) -> str:
        counts = ", ".join(f"{s}={len(v)}" for s, v in self.frames.items())
        extra = [c for c in CHANNELS if self.has(c)]
        return (
            f"Scene({self.format}, {self.root}, {counts}, resolution=1/{self.resolution}, "
            f"gt={extra}, relit={list(self.relight_names)}, device={self.device})"
        )

    def has(self, key: str, split: str = "test") -> bool:
        """True if every frame of ``split`` has channel ``key`` (e.g. "albedo", "relit:city")."""
        fr = self.frames.get(split, [])
        return bool(fr) and all(key in f.sources for f in fr)

    def _frame(self, split: str, i: int) -> Frame:
        if split not in self.frames:
            raise KeyError(f"split {split!r} not in this scene; splits: {list(self.frames)}")
        fr = self.frames[split]
        if not (isinstance(i, int) and -len(fr) <= i < len(fr)):
            raise IndexError(f"{split} view index {i!r} out of range for {len(fr)} views")
        return fr[i]

    # ---- decoding ---------------------------------------------------------------------------

    def preload(self, split: str, keys: tuple[str, ...] = ("image",), workers: int | None = None) -> None:
        """Decode channels ``keys`` of every view of ``split`` into the cache, the files read and
        decoded by ``workers`` threads (default: the CPU count, at most 16; PNG inflation, the sRGB
        table lookup and the copies release the GIL). The same tensors as loading them one by one;
        only with the cache on (else a no-op). A view without one of the keys raises as the
        accessors do."""
        if not self.cache or split not in self.frames:
            return
        todo = [
            (i, k) for i in range(len(self.frames[split])) for k in keys if (split, i, k) not in self._cache
        ]
        for i, k in todo:  # the accessors' error for a missing channel, before any work
            if k not in self.frames[split][i].sources:
                self._load(split, i, k)
        if not todo:
            return
        from concurrent.futures import ThreadPoolExecutor

        n = max(1, workers or min(16, os.cpu_count() or 1))
        chunk = 2 * n  # decoded host arrays held at once: a few per thread, not the whole split
        with ThreadPoolExecutor(max_workers=n) as ex:
            for s in range(0, len(todo), chunk):
                part = todo[s : s + chunk]
                arrays = list(ex.map(lambda ik: self.frames[split][ik[0]].sources[ik[1]].read(), part))
                for (i, k), a in zip(part, arrays, strict=True):
                    self._load(split, i, k, arrays=a)

    def _load(
        self, split: str, i: int, key: str, arrays: dict[str, np.ndarray] | None = None
    ) -> dict[str, Tensor]:
        frame = self._frame(split, i)
        i = i % len(self.frames[split])
        ck = (split, i, key)
        if ck in self._cache:
            return self._cache[ck]
        if key not in frame.sources:
            have = sorted(frame.sources)
            raise KeyError(f"{split} view {frame.name!r} has no {key!r}; it has {have} (check scene.has)")
        src = frame.sources[key]
        if arrays is None:
            arrays = src.read()
        native_w, native_h = self._native_size[split][i]
        out = {}
        for name, a in arrays.items():
            if a.shape[:2] != (native_h, native_w):
                raise ValueError(
                    f"{src.path}: image is {a.shape[1]}x{a.shape[0]} (WxH), expected {native_w}x{native_h} "
                    "from the camera metadata"
                )
            t = torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))
            out[name] = t[..., None] if t.dim() == 2 else t
        out = self._downscale(key, out, native_w, native_h)
        out = {k: (v[..., 0] if v.shape[-1] == 1 else v).to(self.device) for k, v in out.items()}
        if self.cache:
            self._cache[ck] = out
        return out

    def _downscale(self, key: str, d: dict[str, Tensor], w: int, h: int) -> dict[str, Tensor]:
        r = self.resolution
        if r == 1:
            return d
        nw, nh = scaled_size(w, h, 1.0 / r)
        size = (nh, nw)
        out = {}
        if "alpha" in d:
            out["alpha"] = _box_down(d["alpha"], None, size)
        if "rgb" in d:
            out["rgb"] = _box_down(d["rgb"], d["alpha"], size)
        if "value" in d:
            v = d["value"]
            if key == "depth":
                out["valid"] = _box_down(d["valid"], None, size)
                out["value"] = _box_down(v, d["valid"], size)
                out["valid"] = (out["valid"] > MASK_THRESHOLD).float()
            elif key == "normal":
                valid = (v.norm(dim=-1, keepdim=True) > 0).float()
                n = _box_down(v, valid, size)
                out["value"] = F.normalize(n, dim=-1, eps=_WEIGHT_EPS)
            else:
                out["value"] = _box_down(v, d.get("alpha"), size)
        return out

    # ---- accessors --------------------------------------------------------------------------

    def rgb(self, split: str, i: int) -> Tensor:
        """[H, W, 3] float32 linear colour (straight alpha) of view i."""
        return self._load(split, i, "image")["rgb"]

    def alpha(self, split: str, i: int) -> Tensor:
        """[H, W] float32 coverage of view i."""
        return self._load(split, i, "image")["alpha"]

    def mask(self, split: str, i: int) -> Tensor:
        """[H, W] bool foreground (alpha > 0.5)."""
        return self.alpha(split, i) > MASK_THRESHOLD

    def rgb_on(self, split: str, i: int, background: float | Tensor = 0.0) -> Tensor:
        """[H, W, 3] colour composited over ``background`` (a number or [3])."""
        d = self._load(split, i, "image")
        a = d["alpha"][..., None]
        bg = torch.as_tensor(background, dtype=torch.float32, device=self.device)
        return d["rgb"] * a + bg * (1 - a)

    def albedo(self, split: str, i: int) -> Tensor:
        """[H, W, 3] float32 GT linear albedo."""
        return self._load(split, i, "albedo")["value"]

    def normal(self, split: str, i: int) -> Tensor:
        """[H, W, 3] float32 GT unit world normal (0 in the background)."""
        return self._load(split, i, "normal")["value"]

    def roughness(self, split: str, i: int) -> Tensor:
        """[H, W] float32 GT roughness."""
        return self._load(split, i, "roughness")["value"]

    def metallic(self, split: str, i: int) -> Tensor:
        """[H, W] float32 GT metallic."""
        return self._load(split, i, "metallic")["value"]

    def depth(self, split: str, i: int) -> Tensor:
        """[H, W] float32 GT z-depth (0 where unknown/background)."""
        d = self._load(split, i, "depth")
        return d["value"] * (d["valid"] > MASK_THRESHOLD) if "valid" in d else d["value"]

    def relit(self, split: str, i: int, light: str) -> tuple[Tensor, Tensor]:
        """(rgb [H, W, 3] linear straight-alpha, alpha [H, W]) of view i relit under ``light``."""
        key = f"relit:{light}"
        if key not in self._frame(split, i).sources:
            raise KeyError(
                f"{split} view {self._frame(split, i).name!r} has no relit image for light {light!r}; "
                f"lights with relit GT: {list(self.relight_names)}"
            )
        d = self._load(split, i, key)
        return d["rgb"], d["alpha"]

    def stack(self, split: str, what: str = "rgb") -> Tensor:
        """All views of a split stacked: [C, H, W, ...] (needs equal sizes)."""
        fn = getattr(self, what, None)
        if what not in ("rgb", "alpha", "mask", *CHANNELS) or fn is None:
            raise ValueError(f"what must be rgb, alpha, mask or one of {CHANNELS}, got {what!r}")
        return torch.stack([fn(split, i) for i in range(len(self.frames[split]))])

    def clear_cache(self) -> None:
        self._cache.clear()


def check_resolution(resolution) -> int:
    """Validate the integer downscale factor (1, 2, 4, ...)."""
    if isinstance(resolution, bool) or not isinstance(resolution, (int, np.integer)):
        if isinstance(resolution, float) and resolution.is_integer():
            resolution = int(resolution)
        else:
            raise TypeError(f"resolution must be an integer downscale factor (1, 2, 4), got {resolution!r}")
    resolution = int(resolution)
    if resolution < 1:
        raise ValueError(f"resolution must be >= 1 (1 = full size, 2 = half, ...), got {resolution}")
    return resolution


def finish_frames(
    raw: dict[str, list[tuple[str, Camera, dict[str, Source]]]], resolution: int, device
) -> tuple[dict[str, list[Frame]], dict[str, list[tuple[int, int]]]]:
    """Scale and move the full-size cameras of each (name, camera, sources) triple."""
    frames: dict[str, list[Frame]] = {}
    sizes: dict[str, list[tuple[int, int]]] = {}
    for split, items in raw.items():
        frames[split] = []
        sizes[split] = []
        for name, cam, sources in items:
            sizes[split].append((cam.width, cam.height))
            c = cam if resolution == 1 else cam.scaled(1.0 / resolution)
            frames[split].append(Frame(name, c.to(device), sources))
    return frames, sizes
