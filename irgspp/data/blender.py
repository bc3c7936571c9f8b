"""NeRF-synthetic / Blender layout: ``transforms_{train,val,test}.json`` with ``camera_angle_x``
(radians) and ``frames`` of ``file_path`` (relative, usually without ``.png``) and
``transform_matrix`` (camera-to-world, OpenGL axes). Images are RGBA sRGB PNGs."""

from __future__ import annotations

from pathlib import Path

from ..camera import Camera
from . import imageio as dio
from ._common import as_matrix, gather_lights, read_json, require_key, write_json
from .scene import Scene, Source, check_resolution, finish_frames

__all__ = ["load_blender", "is_blender", "write_blender"]

SPLITS = ("train", "val", "test")


def is_blender(root: Path) -> bool:
    return (Path(root) / "transforms_train.json").is_file()


def _image_path(root: Path, file_path: str, jp: Path) -> Path:
    p = (root / file_path).resolve() if not Path(file_path).is_absolute() else Path(file_path)
    if p.suffix.lower() != ".png" and not p.is_file():
        p = p.with_name(p.name + ".png")
    if not p.is_file():
        raise FileNotFoundError(f"missing image {p} (listed as file_path {file_path!r} in {jp})")
    return p


def load_blender(root, resolution: int = 1, device="cpu", cache: bool = True, envmap_dir=None) -> Scene:
    """Load a NeRF-synthetic scene folder -> Scene (splits present among train/val/test)."""
    root = Path(root)
    resolution = check_resolution(resolution)
    if not root.is_dir():
        raise FileNotFoundError(f"Blender scene folder not found: {root}")
    raw = {}
    for split in SPLITS:
        jp = root / f"transforms_{split}.json"
        if not jp.is_file():
            if split == "train":
                raise FileNotFoundError(f"{jp} not found (NeRF-synthetic layout needs transforms_train.json)")
            continue
        meta = read_json(jp, "NeRF-synthetic transforms (camera_angle_x, frames)")
        fov = float(require_key(meta, "camera_angle_x", jp, "horizontal field of view in radians"))
        frames = require_key(meta, "frames", jp, "a list of {file_path, transform_matrix}")
        if not isinstance(frames, list) or not frames:
            raise ValueError(f"{jp}: 'frames' must be a non-empty list of {{file_path, transform_matrix}}")
        items = []
        for j, fr in enumerate(frames):
            if not isinstance(fr, dict):
                raise ValueError(f"{jp}: frames[{j}] must be an object, got {type(fr).__name__}")
            fp = require_key(fr, "file_path", jp, f"frames[{j}].file_path")
            c2w = as_matrix(
                require_key(fr, "transform_matrix", jp, f"frames[{j}] 4x4 c2w"),
                (4, 4),
                jp,
                f"frames[{j}].transform_matrix",
            )
            img = _image_path(root, fp, jp)
            if "w" in meta and "h" in meta:
                w, h = int(meta["w"]), int(meta["h"])
            else:
                from PIL import Image

                with Image.open(img) as im:
                    w, h = im.size
            try:
                cam = Camera.from_blender(c2w, w, h, fov_x=fov, name=Path(fp).stem)
            except ValueError as e:
                raise ValueError(f"{jp}: frames[{j}]: invalid camera: {e}") from e
            items.append((Path(fp).stem, cam, {"image": Source(img, "rgba_srgb")}))
        raw[split] = items
    lights, train_light, gt = gather_lights(root, set(), envmap_dir)
    frames, sizes = finish_frames(raw, resolution, device)
    return Scene(root, "blender", frames, sizes, lights, train_light, resolution, device, cache, meta=gt)


def write_blender(root, split: str, records: list[dict]) -> None:
    """Write ``transforms_{split}.json`` and ``{split}/r_{i}.png`` (RGBA sRGB) from records with
    ``camera`` (equal fov_x for all), ``rgb`` and ``alpha``."""
    root = Path(root)
    fovs = {round(r["camera"].fov_x, 9) for r in records}
    if len(fovs) != 1:
        raise ValueError(f"NeRF-synthetic stores one camera_angle_x per split; got {sorted(fovs)}")
    frames = []
    for i, r in enumerate(records):
        dio.write_rgba(root / split / f"r_{i}.png", r["rgb"], r["alpha"])
        frames.append(
            {
                "file_path": f"./{split}/r_{i}",
                "transform_matrix": r["camera"].to_blender_c2w().double().cpu().numpy().tolist(),
            }
        )
    write_json(
        root / f"transforms_{split}.json", {"camera_angle_x": records[0]["camera"].fov_x, "frames": frames}
    )
