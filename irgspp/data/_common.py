"""Helpers shared by the loaders: strict JSON reading, light discovery, per-view records."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np

from .scene import EnvLight

GT_JSON = "gt.json"
ENVMAP_EXTS = (".exr", ".hdr")


def read_json(path: Path, what: str) -> dict:
    """Parse a JSON object, raising errors that name the file and what it should contain."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} not found: {path}")
    try:
        with open(path) as f:
            data = json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: malformed JSON (expected {what}): {e}") from e
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a JSON object ({what}), got {type(data).__name__}")
    return data


def write_json(path: Path, data: dict) -> None:
    """Write JSON atomically (temp file + rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp_", suffix=".json")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(data, f, indent=1)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def require_key(d: dict, key: str, path: Path, expected: str):
    if key not in d:
        raise ValueError(f"{path}: missing key {key!r} (expected {expected}); keys present: {sorted(d)}")
    return d[key]


def as_matrix(value, shape: tuple[int, ...], path: Path, key: str) -> np.ndarray:
    """A nested list or comma/space separated string -> float64 array of ``shape``."""
    try:
        if isinstance(value, str):
            arr = np.array([float(t) for t in value.replace(",", " ").split()], dtype=np.float64)
        else:
            arr = np.asarray(value, dtype=np.float64)
        arr = arr.reshape(shape)
    except (ValueError, TypeError) as e:
        raise ValueError(
            f"{path}: {key!r} must hold {int(np.prod(shape))} numbers (a {shape} matrix, row-major), got "
            f"{str(value)[:120]!r}"
        ) from e
    if not np.isfinite(arr).all():
        raise ValueError(f"{path}: {key!r} has NaN or Inf entries")
    return arr


def find_envmap(name: str, dirs: list[Path]) -> Path | None:
    for d in dirs:
        for ext in ENVMAP_EXTS:
            p = Path(d) / f"{name}{ext}"
            if p.is_file():
                return p
    return None


def gather_lights(
    root: Path, names: set[str], envmap_dir=None
) -> tuple[dict[str, EnvLight], str | None, dict]:
    """Lights of a scene: from ``gt.json`` (generator output: files + scales) when present, plus
    every relit light ``names`` found as <envmap_dir>/<name>.{exr,hdr}. Returns (lights,
    train_light, gt_meta)."""
    lights: dict[str, EnvLight] = {}
    train_light = None
    meta: dict = {}
    gt_path = Path(root) / GT_JSON
    if gt_path.is_file():
        meta = read_json(gt_path, "the generator's scene description (gt.json)")
        for name, spec in (meta.get("lights") or {}).items():
            if not isinstance(spec, dict) or "file" not in spec:
                raise ValueError(f"{gt_path}: lights[{name!r}] must be an object with 'file' and 'scale'")
            p = (gt_path.parent / spec["file"]).resolve()
            lights[name] = EnvLight(name, p if p.is_file() else None, float(spec.get("scale", 1.0)))
        train_light = meta.get("train_light")
    dirs = [Path(envmap_dir)] if envmap_dir is not None else []
    for name in sorted(names):
        if name in lights and lights[name].path is not None:
            continue
        lights[name] = EnvLight(name, find_envmap(name, dirs), lights[name].scale if name in lights else 1.0)
    return lights, train_light, meta


def view_index(name: str, prefix: str, path: Path) -> int:
    tail = name[len(prefix) :]
    if not tail.isdigit():
        raise ValueError(f"{path}: folder name {name!r} must be {prefix}<number>")
    return int(tail)
