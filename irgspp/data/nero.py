"""NeRO GlossySynthetic layout: ``{k}.png``, ``{k}-camera.pkl``, ``{k}-depth.png`` for k = 0..N-1.

``{k}-camera.pkl`` is a pickle of ``(pose, K)``: pose [3,4] world-to-camera OpenCV, K [3,3].
``{k}-depth.png`` is uint16, depth = v / 65535 · 15 (z-depth), background where depth >= 14.5.
Images are sRGB; when they carry no alpha, the mask comes from the depth PNG. Test views are
k % 8 == 0 (NeRO's and IRGS's split), the rest are train views.

Our extension (not in the public data): ``{k}-relit_{light}.png`` relit GT, RGBA sRGB.

Security note: pickles can run code when loaded; only load camera files you trust.
"""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np

from ..camera import Camera
from . import imageio as dio
from ._common import gather_lights
from .scene import Scene, Source, check_resolution, finish_frames

__all__ = ["load_nero", "write_nero_view", "is_nero", "NERO_TEST_EVERY", "nero_order"]

# GlossySynthetic's evaluation split: every 8th view (k % 8 == 0) is a test view.
NERO_TEST_EVERY = 8


def is_nero(root: Path) -> bool:
    return any(Path(root).glob("*-camera.pkl"))


def read_nero_camera(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(pose [3,4] float64 world-to-camera OpenCV, K [3,3] float64) from a ``*-camera.pkl``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"camera file not found: {path}")
    try:
        with open(path, "rb") as f:
            obj = pickle.load(f)
    except Exception as e:  # UnpicklingError, EOFError, ValueError, ... for damaged files
        raise ValueError(
            f"{path}: could not unpickle (expected a pickled (pose [3,4], K [3,3]) tuple): {e}"
        ) from e
    if not (isinstance(obj, (tuple, list)) and len(obj) >= 2):
        raise ValueError(f"{path}: expected a pickled (pose [3,4], K [3,3]) tuple, got {type(obj).__name__}")
    try:
        pose = np.asarray(obj[0], dtype=np.float64)
        K = np.asarray(obj[1], dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{path}: pose and K must be numeric arrays: {e}") from e
    if pose.shape not in ((3, 4), (4, 4)) or K.shape != (3, 3):
        raise ValueError(f"{path}: expected pose [3,4] and K [3,3], got pose {pose.shape} and K {K.shape}")
    return pose[:3], K


def load_nero(
    root,
    resolution: int = 1,
    device="cpu",
    cache: bool = True,
    envmap_dir=None,
    test_every: int = NERO_TEST_EVERY,
) -> Scene:
    """Load a GlossySynthetic (NeRO) object folder -> Scene (train: k % 8 != 0, test: k % 8 == 0)."""
    root = Path(root)
    resolution = check_resolution(resolution)
    if not root.is_dir():
        raise FileNotFoundError(f"NeRO scene folder not found: {root}")
    ks = []
    for p in root.glob("*-camera.pkl"):
        stem = p.name[: -len("-camera.pkl")]
        if not stem.isdigit():
            raise ValueError(f"{p}: camera files must be named <number>-camera.pkl")
        ks.append(int(stem))
    if not ks:
        raise FileNotFoundError(f"{root}: no <k>-camera.pkl files (NeRO GlossySynthetic layout expected)")
    n = max(ks) + 1
    missing = sorted(set(range(n)) - set(ks))
    if missing:
        raise FileNotFoundError(
            f"missing camera file {root / f'{missing[0]}-camera.pkl'} (views 0..{n - 1} expected)"
        )
    raw: dict[str, list] = {"train": [], "test": []}
    relit: set[str] = set()
    for k in range(n):
        pose, K = read_nero_camera(root / f"{k}-camera.pkl")
        img = root / f"{k}.png"
        if not img.is_file():
            raise FileNotFoundError(f"missing image {img} (expected next to {k}-camera.pkl)")
        from PIL import Image

        with Image.open(img) as im:
            w, h = im.size
        depth = root / f"{k}-depth.png"
        try:
            cam = Camera.from_nero(pose, K, w, h, name=str(k))
        except ValueError as e:
            raise ValueError(f"{root / f'{k}-camera.pkl'}: invalid camera: {e}") from e
        sources = {"image": Source(img, "rgba_srgb", aux=depth if depth.is_file() else None)}
        if depth.is_file():
            sources["depth"] = Source(depth, "depth16_nero")
        for p in sorted(root.glob(f"{k}-relit_*.png")):
            light = p.stem[len(f"{k}-relit_") :]
            sources[f"relit:{light}"] = Source(p, "rgba_srgb")
            relit.add(light)
        split = "test" if test_every > 0 and k % test_every == 0 else "train"
        raw[split].append((str(k), cam, sources))
    raw = {s: v for s, v in raw.items() if v}
    lights, train_light, gt = gather_lights(root, relit, envmap_dir)
    frames, sizes = finish_frames(raw, resolution, device)
    return Scene(root, "nero", frames, sizes, lights, train_light, resolution, device, cache, meta=gt)


def nero_order(n_train: int, n_test: int, test_every: int = NERO_TEST_EVERY) -> list[tuple[str, int]]:
    """Global NeRO order of (split, index) pairs: test views fill the k % test_every == 0 slots
    while they last; all other slots (and any leftovers) are train views, in order."""
    order = []
    tr = te = 0
    total = n_train + n_test
    for k in range(total):
        if k % test_every == 0 and te < n_test:
            order.append(("test", te))
            te += 1
        elif tr < n_train:
            order.append(("train", tr))
            tr += 1
        else:
            order.append(("test", te))
            te += 1
    return order


def write_nero_view(root, k: int, record: dict) -> None:
    """Write view k: ``{k}.png`` (RGBA sRGB), ``{k}-camera.pkl``, ``{k}-depth.png`` when the
    record has ``depth`` / ``depth_valid``, and ``{k}-relit_{light}.png``. See
    tensoir.write_tensoir_view for the record keys."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    cam: Camera = record["camera"]
    dio.write_rgba(root / f"{k}.png", record["rgb"], record["alpha"])
    pose = cam.world_to_cam.double().cpu().numpy()[:3].astype(np.float32)
    K = cam.K.double().cpu().numpy().astype(np.float32)
    tmp = root / f".tmp_{k}-camera.pkl"
    with open(tmp, "wb") as f:
        pickle.dump((pose, K), f)
    tmp.replace(root / f"{k}-camera.pkl")
    if record.get("depth") is not None:
        dio.write_png(
            root / f"{k}-depth.png", dio.encode_depth16(record["depth"], record["depth_valid"]), bits=16
        )
    for light, (rgb, alpha) in (record.get("relit") or {}).items():
        dio.write_rgba(root / f"{k}-relit_{light}.png", rgb, alpha)
