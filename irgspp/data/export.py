"""Write a loaded Scene in another dataset layout (tests, format conversion).

``export_scene(scene, out, "nero" | "blender" | "colmap" | "tensoir")`` re-encodes the images
(8-bit sRGB PNG, so a round trip is exact up to one quantisation step) and writes the cameras
exactly. NeRO order: ``nero_order`` puts test views on the k % 8 == 0 slots.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ._common import GT_JSON, write_json
from .scene import Scene

__all__ = ["export_scene", "scene_record"]


def scene_record(scene: Scene, split: str, i: int) -> dict:
    """The record dict (numpy arrays, full-size camera at the scene's resolution) of one view."""
    f = scene.frames[split][i]
    rec = {"camera": f.camera.to("cpu"), "name": f.name}
    rec["rgb"] = scene.rgb(split, i).cpu().numpy()
    rec["alpha"] = scene.alpha(split, i).cpu().numpy()
    for key in ("albedo", "normal", "roughness", "metallic"):
        if key in f.sources:
            rec[key] = getattr(scene, key)(split, i).cpu().numpy()
    if "depth" in f.sources:
        d = scene.depth(split, i).cpu().numpy()
        rec["depth"], rec["depth_valid"] = d, d > 0
    rec["relit"] = {}
    for key in f.sources:
        if key.startswith("relit:"):
            light = key.split(":", 1)[1]
            rgb, a = scene.relit(split, i, light)
            rec["relit"][light] = (rgb.cpu().numpy(), a.cpu().numpy())
    return rec


def _copy_gt(scene: Scene, out: Path, extra: dict) -> None:
    if not scene.meta and not extra:
        return
    meta = dict(scene.meta)
    lights = {}
    for name, lt in scene.lights.items():
        if lt.path is not None:
            lights[name] = {"file": str(Path(lt.path).resolve()), "scale": lt.scale}
    meta["lights"] = lights
    meta.update(extra)
    write_json(out / GT_JSON, meta)


def export_scene(scene: Scene, out, format: str) -> Path:
    """Write ``scene`` to folder ``out`` in ``format``; returns ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if format == "tensoir":
        from .tensoir import write_tensoir_view

        for split in scene.splits:
            for i in range(len(scene.frames[split])):
                write_tensoir_view(out, split, i, scene_record(scene, split, i))
        _copy_gt(scene, out, {})
    elif format == "nero":
        from .nero import nero_order, write_nero_view

        order = nero_order(len(scene.frames.get("train", [])), len(scene.frames.get("test", [])))
        names = []
        for k, (split, i) in enumerate(order):
            write_nero_view(out, k, scene_record(scene, split, i))
            names.append(scene.frames[split][i].name)
        _copy_gt(scene, out, {"nero_views": names})
    elif format == "blender":
        from .blender import write_blender

        for split in scene.splits:
            write_blender(
                out, split, [scene_record(scene, split, i) for i in range(len(scene.frames[split]))]
            )
        _copy_gt(scene, out, {})
    elif format in ("colmap", "colmap_bin"):
        from . import imageio as dio
        from .colmap import ColmapCamera, ColmapImage, rotmat_to_qvec, write_model

        cams, imgs = {}, {}
        k = 0
        for split in scene.splits:
            for i, f in enumerate(scene.frames[split]):
                k += 1
                c = f.camera.to("cpu")
                K = c.K.double().numpy()
                cams[k] = ColmapCamera(
                    k, "PINHOLE", c.width, c.height, np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
                )
                w2c = c.world_to_cam.double().numpy()
                name = f"{split}_{f.name}.png"
                imgs[k] = ColmapImage(k, rotmat_to_qvec(w2c[:3, :3]), w2c[:3, 3], k, name)
                rgb = scene.rgb_on(split, i, 0.0).cpu().numpy()
                dio.write_rgba(out / "images" / name, rgb)
        write_model(out / "sparse" / "0", cams, imgs, binary=format == "colmap_bin")
    else:
        raise ValueError(f"format must be tensoir, nero, blender, colmap or colmap_bin, got {format!r}")
    return out
