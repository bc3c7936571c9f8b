"""A small reader (and writer, for tests) of COLMAP sparse models, text and binary:
``cameras``, ``images``, ``points3D`` (.txt or .bin), for undistorted PINHOLE / SIMPLE_PINHOLE
cameras (run ``colmap image_undistorter`` first for other models).

COLMAP poses are world-to-camera OpenCV (qw qx qy qz, tx ty tz), and its pixel convention puts
the centre of the top-left pixel at (0.5, 0.5) — both identical to irgspp.camera, so no
conversion is needed. Scene folder: ``images/`` plus ``sparse/0/`` (or ``sparse/``).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..camera import Camera
from .scene import Scene, Source, check_resolution, finish_frames

__all__ = [
    "ColmapCamera",
    "ColmapImage",
    "read_model",
    "write_model",
    "load_colmap",
    "is_colmap",
    "qvec_to_rotmat",
    "rotmat_to_qvec",
]

# model id -> (name, number of parameters), as in COLMAP's src/colmap/sensor/models.h
CAMERA_MODELS = {
    0: ("SIMPLE_PINHOLE", 3),
    1: ("PINHOLE", 4),
    2: ("SIMPLE_RADIAL", 4),
    3: ("RADIAL", 5),
    4: ("OPENCV", 8),
    5: ("OPENCV_FISHEYE", 8),
    6: ("FULL_OPENCV", 12),
    7: ("FOV", 5),
    8: ("SIMPLE_RADIAL_FISHEYE", 4),
    9: ("RADIAL_FISHEYE", 5),
    10: ("THIN_PRISM_FISHEYE", 12),
}
_MODEL_IDS = {name: (i, n) for i, (name, n) in CAMERA_MODELS.items()}
# COLMAP's test split convention for LLFF-style captures: every 8th image (sorted by name).
COLMAP_TEST_EVERY = 8


@dataclass
class ColmapCamera:
    id: int
    model: str
    width: int
    height: int
    params: np.ndarray

    def K(self, path: Path | str = "cameras") -> np.ndarray:
        p = self.params
        if self.model == "SIMPLE_PINHOLE":
            f, cx, cy = p
            fx = fy = f
        elif self.model == "PINHOLE":
            fx, fy, cx, cy = p
        else:
            raise ValueError(
                f"{path}: camera {self.id} uses model {self.model}; only undistorted PINHOLE / "
                "SIMPLE_PINHOLE "
                "are supported (run `colmap image_undistorter` first)"
            )
        return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)


@dataclass
class ColmapImage:
    id: int
    qvec: np.ndarray  # [4] w, x, y, z
    tvec: np.ndarray  # [3]
    camera_id: int
    name: str
    xys: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    point3d_ids: np.ndarray = field(default_factory=lambda: np.zeros((0,), np.int64))

    def world_to_cam(self) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3] = qvec_to_rotmat(self.qvec)
        m[:3, 3] = self.tvec
        return m


def qvec_to_rotmat(q) -> np.ndarray:
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotmat_to_qvec(R) -> np.ndarray:
    """Rotation [3,3] -> unit quaternion (w, x, y, z) with w >= 0 (Shepperd's method)."""
    R = np.asarray(R, dtype=np.float64)
    t = np.trace(R)
    if t > 0:
        s = 2 * np.sqrt(1 + t)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2 * np.sqrt(1 + R[i, i] - R[j, j] - R[k, k])
        q = [0.0] * 4
        q[0] = (R[k, j] - R[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (R[j, i] + R[i, j]) / s
        q[1 + k] = (R[k, i] + R[i, k]) / s
    q = np.array(q)
    return q if q[0] >= 0 else -q


# ------------------------------------------------------------------------------- text


def _lines(path: Path):
    with open(path) as f:
        for n, line in enumerate(f, 1):
            s = line.strip()
            if s and not s.startswith("#"):
                yield n, s


def _text_error(path: Path, n: int, expected: str, line: str) -> ValueError:
    return ValueError(f"{path}:{n}: expected {expected}, got {line[:120]!r}")


def _read_cameras_txt(path: Path) -> dict[int, ColmapCamera]:
    cams = {}
    for n, s in _lines(path):
        t = s.split()
        try:
            cid, model, w, h = int(t[0]), t[1], int(t[2]), int(t[3])
            params = np.array([float(x) for x in t[4:]])
        except (ValueError, IndexError) as e:
            raise _text_error(path, n, "CAMERA_ID MODEL WIDTH HEIGHT PARAMS...", s) from e
        if model in _MODEL_IDS and len(params) != _MODEL_IDS[model][1]:
            raise _text_error(path, n, f"{_MODEL_IDS[model][1]} parameters for {model}", s)
        cams[cid] = ColmapCamera(cid, model, w, h, params)
    return cams


def _read_images_txt(path: Path) -> dict[int, ColmapImage]:
    imgs = {}
    lines = list(_lines_keep_empty(path))
    for k in range(0, len(lines) - 1, 2):
        n, s = lines[k]
        t = s.split()
        try:
            iid = int(t[0])
            q = np.array([float(x) for x in t[1:5]])
            tv = np.array([float(x) for x in t[5:8]])
            cid = int(t[8])
            name = " ".join(t[9:])
            if not name:
                raise ValueError("no name")
        except (ValueError, IndexError) as e:
            raise _text_error(path, n, "IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME", s) from e
        n2, s2 = lines[k + 1]
        try:
            p = np.array([float(x) for x in s2.split()]).reshape(-1, 3) if s2 else np.zeros((0, 3))
        except ValueError as e:
            raise _text_error(path, n2, "POINTS2D[] as (X, Y, POINT3D_ID) triples", s2) from e
        imgs[iid] = ColmapImage(iid, q, tv, cid, name, p[:, :2], p[:, 2].astype(np.int64))
    if len(lines) % 2:
        raise _text_error(path, lines[-1][0], "a POINTS2D line after each image line", lines[-1][1])
    return imgs


def _lines_keep_empty(path: Path):
    """Non-comment lines, keeping empty POINTS2D lines (images.txt has two lines per image)."""
    with open(path) as f:
        for n, line in enumerate(f, 1):
            if line.startswith("#"):
                continue
            yield n, line.strip()
    # a trailing empty line at EOF is not a POINTS2D line of its own: handled by pairing


def _read_points_txt(path: Path) -> tuple[np.ndarray, np.ndarray]:
    xyz, rgb = [], []
    for n, s in _lines(path):
        t = s.split()
        try:
            xyz.append([float(x) for x in t[1:4]])
            rgb.append([int(x) for x in t[4:7]])
        except (ValueError, IndexError) as e:
            raise _text_error(path, n, "POINT3D_ID X Y Z R G B ERROR TRACK...", s) from e
    return np.array(xyz, dtype=np.float64).reshape(-1, 3), np.array(rgb, dtype=np.uint8).reshape(-1, 3)


# ------------------------------------------------------------------------------- binary


class _Reader:
    def __init__(self, path: Path):
        self.path = path
        self.buf = path.read_bytes()
        self.pos = 0

    def read(self, fmt: str):
        size = struct.calcsize("<" + fmt)
        if self.pos + size > len(self.buf):
            raise ValueError(
                f"{self.path}: truncated COLMAP binary file (needed {size} more bytes at offset {self.pos})"
            )
        v = struct.unpack_from("<" + fmt, self.buf, self.pos)
        self.pos += size
        return v

    def cstring(self) -> str:
        end = self.buf.find(b"\0", self.pos)
        if end < 0:
            raise ValueError(f"{self.path}: truncated COLMAP binary file (unterminated image name)")
        s = self.buf[self.pos : end].decode("utf-8")
        self.pos = end + 1
        return s


def _read_cameras_bin(path: Path) -> dict[int, ColmapCamera]:
    r = _Reader(path)
    (num,) = r.read("Q")
    cams = {}
    for _ in range(num):
        cid, mid, w, h = r.read("iiQQ")
        if mid not in CAMERA_MODELS:
            raise ValueError(f"{path}: unknown camera model id {mid} for camera {cid}")
        name, npar = CAMERA_MODELS[mid]
        cams[cid] = ColmapCamera(cid, name, w, h, np.array(r.read("d" * npar)))
    return cams


def _read_images_bin(path: Path) -> dict[int, ColmapImage]:
    r = _Reader(path)
    (num,) = r.read("Q")
    imgs = {}
    for _ in range(num):
        vals = r.read("idddddddi")
        name = r.cstring()
        (npts,) = r.read("Q")
        pts = np.array(r.read("ddq" * npts), dtype=np.float64).reshape(-1, 3) if npts else np.zeros((0, 3))
        imgs[vals[0]] = ColmapImage(
            vals[0],
            np.array(vals[1:5]),
            np.array(vals[5:8]),
            vals[8],
            name,
            pts[:, :2],
            pts[:, 2].astype(np.int64),
        )
    return imgs


def _read_points_bin(path: Path) -> tuple[np.ndarray, np.ndarray]:
    r = _Reader(path)
    (num,) = r.read("Q")
    xyz = np.zeros((num, 3))
    rgb = np.zeros((num, 3), np.uint8)
    for i in range(num):
        v = r.read("QdddBBBd")
        xyz[i] = v[1:4]
        rgb[i] = v[4:7]
        (tl,) = r.read("Q")
        r.pos += 8 * tl
        if r.pos > len(r.buf):
            raise ValueError(f"{path}: truncated COLMAP binary file (track of point {v[0]})")
    return xyz, rgb


def read_model(sparse_dir) -> tuple[dict[int, ColmapCamera], dict[int, ColmapImage], np.ndarray, np.ndarray]:
    """(cameras, images, points xyz [P,3], colors uint8 [P,3]) from a sparse model folder;
    prefers .bin when both .bin and .txt exist. points3D is optional (empty arrays)."""
    d = Path(sparse_dir)
    out = []
    for stem, rtxt, rbin in (
        ("cameras", _read_cameras_txt, _read_cameras_bin),
        ("images", _read_images_txt, _read_images_bin),
    ):
        b, t = d / f"{stem}.bin", d / f"{stem}.txt"
        if b.is_file():
            out.append(rbin(b))
        elif t.is_file():
            out.append(rtxt(t))
        else:
            raise FileNotFoundError(f"COLMAP model file not found: {b} or {t}")
    if (d / "points3D.bin").is_file():
        xyz, rgb = _read_points_bin(d / "points3D.bin")
    elif (d / "points3D.txt").is_file():
        xyz, rgb = _read_points_txt(d / "points3D.txt")
    else:
        xyz, rgb = np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
    return out[0], out[1], xyz, rgb


def write_model(sparse_dir, cameras: dict, images: dict, xyz=None, rgb=None, binary: bool = False) -> None:
    """Write a sparse model (tracks and 2D points are written empty)."""
    d = Path(sparse_dir)
    d.mkdir(parents=True, exist_ok=True)
    xyz = np.zeros((0, 3)) if xyz is None else np.asarray(xyz, np.float64)
    rgb = np.zeros((len(xyz), 3), np.uint8) if rgb is None else np.asarray(rgb, np.uint8)
    if binary:
        with open(d / "cameras.bin", "wb") as f:
            f.write(struct.pack("<Q", len(cameras)))
            for c in cameras.values():
                f.write(struct.pack("<iiQQ", c.id, _MODEL_IDS[c.model][0], c.width, c.height))
                f.write(struct.pack("<" + "d" * len(c.params), *c.params))
        with open(d / "images.bin", "wb") as f:
            f.write(struct.pack("<Q", len(images)))
            for im in images.values():
                f.write(struct.pack("<idddddddi", im.id, *im.qvec, *im.tvec, im.camera_id))
                f.write(im.name.encode() + b"\0" + struct.pack("<Q", 0))
        with open(d / "points3D.bin", "wb") as f:
            f.write(struct.pack("<Q", len(xyz)))
            for i, (p, c) in enumerate(zip(xyz, rgb, strict=True)):
                f.write(struct.pack("<QdddBBBdQ", i + 1, *p, *c, 0.0, 0))
        return
    with open(d / "cameras.txt", "w") as f:
        f.write("# CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n")
        for c in cameras.values():
            f.write(
                f"{c.id} {c.model} {c.width} {c.height} " + " ".join(repr(float(x)) for x in c.params) + "\n"
            )
    with open(d / "images.txt", "w") as f:
        f.write(
            "# IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n# POINTS2D[] as (X, Y, POINT3D_ID)\n"
        )
        for im in images.values():
            vals = " ".join(repr(float(x)) for x in (*im.qvec, *im.tvec))
            f.write(f"{im.id} {vals} {im.camera_id} {im.name}\n\n")
    with open(d / "points3D.txt", "w") as f:
        f.write("# POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n")
        for i, (p, c) in enumerate(zip(xyz, rgb, strict=True)):
            f.write(
                f"{i + 1} {float(p[0])!r} {float(p[1])!r} {float(p[2])!r} "
                f"{int(c[0])} {int(c[1])} {int(c[2])} 0.0\n"
            )


# ------------------------------------------------------------------------------- loader


def _sparse_dir(root: Path) -> Path | None:
    for d in (root / "sparse" / "0", root / "sparse"):
        if (d / "cameras.bin").is_file() or (d / "cameras.txt").is_file():
            return d
    return None


def is_colmap(root: Path) -> bool:
    return _sparse_dir(Path(root)) is not None


def load_colmap(
    root,
    resolution: int = 1,
    device="cpu",
    cache: bool = True,
    images: str = "images",
    test_every: int = COLMAP_TEST_EVERY,
) -> Scene:
    """Load ``root/images`` + ``root/sparse/0`` -> Scene. Images sorted by name; every
    ``test_every``-th (0 = none) is a test view. ``scene.points`` / ``scene.colors`` hold the
    sparse points ([P,3] float32, colours in [0, 1])."""
    root = Path(root)
    resolution = check_resolution(resolution)
    sd = _sparse_dir(root)
    if sd is None:
        raise FileNotFoundError(f"{root}: no COLMAP model (expected sparse/0/cameras.bin or cameras.txt)")
    cams, imgs, xyz, rgb = read_model(sd)
    raw: dict[str, list] = {"train": [], "test": []}
    for j, im in enumerate(sorted(imgs.values(), key=lambda x: x.name)):
        if im.camera_id not in cams:
            raise ValueError(
                f"{sd}: image {im.name!r} refers to camera {im.camera_id}, not in the cameras file"
            )
        c = cams[im.camera_id]
        K = c.K(sd / "cameras")
        p = root / images / im.name
        if not p.is_file():
            raise FileNotFoundError(f"missing image {p} (listed in {sd}/images)")
        try:
            cam = Camera(K, im.world_to_cam(), c.width, c.height, Path(im.name).stem)
        except ValueError as e:
            raise ValueError(f"{sd}: image {im.name!r}: invalid pose: {e}") from e
        split = "test" if test_every > 0 and j % test_every == 0 else "train"
        raw[split].append((Path(im.name).stem, cam, {"image": Source(p, "rgba_srgb")}))
    raw = {s: v for s, v in raw.items() if v}
    frames, sizes = finish_frames(raw, resolution, device)
    pts = torch.from_numpy(xyz.astype(np.float32)).to(device)
    col = torch.from_numpy(rgb.astype(np.float32) / 255.0).to(device)
    return Scene(root, "colmap", frames, sizes, {}, None, resolution, device, cache, points=pts, colors=col)
