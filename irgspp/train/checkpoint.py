"""Checkpoints: atomic save, validated load, resume.

A checkpoint is a dict saved with torch.save holding ``format`` (name + version), ``stage``,
``iteration``, ``config`` (plain dict), ``state`` (tensors) and optional ``optimizer`` states.
Writes go to a temporary file in the same folder and are renamed, so an interrupted run never
leaves a half-written checkpoint and loses at most the last checkpoint interval.
"""

from __future__ import annotations

import glob
import os
import re
import tempfile

import torch

CHECKPOINT_FORMAT = "irgspp-checkpoint"
CHECKPOINT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint that cannot be used: corrupt, foreign, incompatible or non-finite."""


def save_checkpoint(path: str, *, stage: str, iteration: int, config: dict, state: dict, **extra) -> str:
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    payload = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "stage": stage,
        "iteration": int(iteration),
        "config": config,
        "state": {k: (v.detach().cpu() if torch.is_tensor(v) else v) for k, v in state.items()},
        **extra,
    }
    fd, tmp = tempfile.mkstemp(dir=d, prefix=".ckpt-", suffix=".tmp")
    os.close(fd)
    try:
        torch.save(payload, tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def load_checkpoint(
    path: str, *, stage: str | None = None, map_location="cpu", check_finite: bool = True
) -> dict:
    """Load and validate a checkpoint; raises FileNotFoundError / CheckpointError with the path."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=False)
    except Exception as e:  # truncated zip, pickle errors, ...
        raise CheckpointError(f"{path}: not a readable checkpoint ({type(e).__name__}: {e})") from e
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: not an irgspp checkpoint (no '{CHECKPOINT_FORMAT}' header)")
    if ckpt.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(
            f"{path}: checkpoint version {ckpt.get('version')} is not supported (this irgspp reads "
            f"version {CHECKPOINT_VERSION}); retrain or convert it"
        )
    if stage is not None and ckpt.get("stage") != stage:
        raise CheckpointError(f"{path}: expected a '{stage}' checkpoint, got '{ckpt.get('stage')}'")
    if check_finite:
        for k, v in ckpt.get("state", {}).items():
            if torch.is_tensor(v) and v.is_floating_point() and not torch.isfinite(v).all():
                bad = int((~torch.isfinite(v)).sum())
                raise CheckpointError(
                    f"{path}: tensor '{k}' has {bad} non-finite values (NaN/Inf); the run diverged before "
                    "this save — resume from an earlier checkpoint or lower the learning rates"
                )
    return ckpt


def latest_checkpoint(folder: str, stage: str) -> str | None:
    """Path of ``{stage}_{iteration:06d}.pt`` with the largest iteration in ``folder``, or None."""
    best, best_it = None, -1
    for p in glob.glob(os.path.join(folder, f"{stage}_*.pt")):
        m = re.fullmatch(rf"{re.escape(stage)}_(\d+)\.pt", os.path.basename(p))
        if m and int(m.group(1)) > best_it:
            best, best_it = p, int(m.group(1))
    return best


def resolve_checkpoint(path: str, stages: tuple[str, ...] = ("stage2", "stage1")) -> str:
    """A checkpoint file as given, or a run folder's latest checkpoint of the first of ``stages``
    that has one (FileNotFoundError if none has)."""
    if not os.path.isdir(path):
        return path
    for stage in stages:
        p = latest_checkpoint(path, stage)
        if p is not None:
            return p
    names = " / ".join(f"{s}_*.pt" for s in stages)
    raise FileNotFoundError(f"{path}: no {names} checkpoint in this folder")


def checkpoint_path(folder: str, stage: str, iteration: int) -> str:
    return os.path.join(folder, f"{stage}_{iteration:06d}.pt")
