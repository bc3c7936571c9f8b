"""TensoIR-synthetic layout: one folder per view, ``train_XXX/`` and ``test_XXX/``.

Each folder holds ``metadata.json`` (``imw``, ``imh``, ``cam_angle_x`` radians, ``cam_transform_mat``
= Blender camera-to-world as a comma-separated row-major 4x4 string), ``rgba.png`` (sRGB, straight
alpha) and, in TensoIR's test views, ``albedo.png`` (linear), ``normal.png`` (world normal as
(n + 1) / 2) and ``rgba_{light}.png`` relit GT. Scenes made by scripts/make_scene.py add
``roughness.png``, ``metallic.png`` (linear grey) and ``depth.png`` (uint16, NeRO encoding:
z-depth = v / 65535 · 15, background at 15) and a scene-level ``gt.json``. Env maps live
elsewhere: pass ``envmap_dir`` (e.g. TensoIR's ``Environment_Maps/high_res_envmaps_1k``).
"""

from __future__ import annotations

import math
from pathlib import Path

from ..camera import Camera
from . import imageio as dio
from ._common import as_matrix, gather_lights, read_json, require_key, view_index, write_json
from .scene import Scene, Source, check_resolution, finish_frames

__all__ = ["load_tensoir", "write_tensoir_view", "is_tensoir"]

SPLITS = ("train", "test")
_EXTRA = {
    "albedo": ("albedo.png", "rgb_linear"),
    "normal": ("normal.png", "normal_png"),
    "roughness": ("roughness.png", "grey_linear"),
    "metallic": ("metallic.png", "grey_linear"),
    "depth": ("depth.png", "depth16_nero"),
}


def is_tensoir(root: Path) -> bool:
    return any(p.is_dir() and (p / "metadata.json").is_file() for p in Path(root).glob("train_*"))


def _view_dirs(root: Path, split: str) -> list[Path]:
    dirs = [p for p in root.glob(f"{split}_*") if p.is_dir()]
    idx = {view_index(p.name, f"{split}_", p): p for p in dirs}
    if not idx:
        return []
    width = len(min(idx.values(), key=lambda p: len(p.name)).name) - len(split) - 1
    for k in range(max(idx) + 1):
        if k not in idx:
            raise FileNotFoundError(
                f"missing view folder {root / f'{split}_{k:0{width}d}'} (views {split}_0..{max(idx)} must be "
                "numbered without gaps)"
            )
    return [idx[k] for k in range(max(idx) + 1)]


def load_tensoir(
    root,
    resolution: int = 1,
    device="cpu",
    cache: bool = True,
    envmap_dir=None,
) -> Scene:
    """Load a TensoIR-synthetic scene folder (see module docstring) -> Scene."""
    root = Path(root)
    resolution = check_resolution(resolution)
    if not root.is_dir():
        raise FileNotFoundError(f"TensoIR scene folder not found: {root}")
    raw = {}
    relit_names: set[str] = set()
    for split in SPLITS:
        items = []
        for d in _view_dirs(root, split):
            mp = d / "metadata.json"
            meta = read_json(mp, "TensoIR view metadata (imw, imh, cam_angle_x, cam_transform_mat)")
            w = int(require_key(meta, "imw", mp, "image width in pixels"))
            h = int(require_key(meta, "imh", mp, "image height in pixels"))
            fov = float(require_key(meta, "cam_angle_x", mp, "horizontal field of view in radians"))
            c2w = as_matrix(
                require_key(meta, "cam_transform_mat", mp, "Blender camera-to-world 4x4"),
                (4, 4),
                mp,
                "cam_transform_mat",
            )
            try:
                cam = Camera.from_blender(c2w, w, h, fov_x=fov, name=d.name)
            except ValueError as e:
                raise ValueError(f"{mp}: invalid camera: {e}") from e
            img = d / "rgba.png"
            if not img.is_file():
                raise FileNotFoundError(f"missing image {img} (every TensoIR view folder needs rgba.png)")
            sources = {"image": Source(img, "rgba_srgb")}
            for key, (fname, codec) in _EXTRA.items():
                if (d / fname).is_file():
                    sources[key] = Source(d / fname, codec)
            for p in sorted(d.glob("rgba_*.png")):
                light = p.stem[len("rgba_") :]
                sources[f"relit:{light}"] = Source(p, "rgba_srgb")
                relit_names.add(light)
            items.append((d.name, cam, sources))
        if items:
            raw[split] = items
    if "train" not in raw:
        raise FileNotFoundError(f"{root}: no train_XXX/metadata.json view folders (TensoIR layout expected)")
    lights, train_light, gt = gather_lights(root, relit_names, envmap_dir)
    frames, sizes = finish_frames(raw, resolution, device)
    return Scene(root, "tensoir", frames, sizes, lights, train_light, resolution, device, cache, meta=gt)


def write_tensoir_view(root, split: str, index: int, record: dict, digits: int = 3) -> Path:
    """Write one view in TensoIR layout; returns its folder.

    record: ``camera`` (Camera, full size), ``rgb`` [H,W,3] linear straight alpha, ``alpha`` [H,W];
    optional ``albedo`` [H,W,3], ``normal`` [H,W,3] unit world, ``roughness`` [H,W], ``metallic``
    [H,W], ``depth`` [H,W] z-depth with ``depth_valid`` [H,W] bool, ``relit`` {light: (rgb, alpha)}.
    """
    cam: Camera = record["camera"]
    d = Path(root) / f"{split}_{index:0{digits}d}"
    d.mkdir(parents=True, exist_ok=True)
    c2w = cam.to_blender_c2w().double().cpu().numpy()
    meta = {
        "imw": cam.width,
        "imh": cam.height,
        "cam_angle_x": 2.0 * math.atan(0.5 * cam.width / float(cam.K[0, 0])),
        "cam_transform_mat": ",".join(repr(float(v)) for v in c2w.reshape(-1)),
    }
    meta.update(record.get("metadata", {}))
    write_json(d / "metadata.json", meta)
    dio.write_rgba(d / "rgba.png", record["rgb"], record["alpha"])
    if record.get("albedo") is not None:
        dio.write_png(d / "albedo.png", record["albedo"])
    if record.get("normal") is not None:
        dio.write_png(d / "normal.png", dio.encode_normal(record["normal"]))
    for key in ("roughness", "metallic"):
        if record.get(key) is not None:
            dio.write_png(d / f"{key}.png", record[key])
    if record.get("depth") is not None:
        dio.write_png(d / "depth.png", dio.encode_depth16(record["depth"], record["depth_valid"]), bits=16)
    for light, (rgb, alpha) in (record.get("relit") or {}).items():
        dio.write_rgba(d / f"rgba_{light}.png", rgb, alpha)
    return d
