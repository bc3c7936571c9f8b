#!/usr/bin/env python3
"""Write a model-only copy of a checkpoint: the same file without its optimizer state (Adam's two
moments per parameter, about 2/3 of a checkpoint's bytes), for evaluate.py, relight.py and the
analysis scripts, which never read it. Training cannot resume from the copy.

    python scripts/strip_checkpoint.py RUN/stage2_010000.pt OUT.pt
    python scripts/strip_checkpoint.py RUN OUTDIR      newest stage-1 and stage-2 checkpoints of RUN
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from irgspp.train.checkpoint import (  # noqa: E402
    CheckpointError,
    latest_checkpoint,
    load_checkpoint,
    save_checkpoint,
)


def strip(src: str, dst: str) -> str:
    ckpt = load_checkpoint(src)
    ckpt.pop("optimizer", None)
    for key in ("format", "version"):
        ckpt.pop(key)
    meta = {k: ckpt.pop(k) for k in ("stage", "iteration", "config", "state")}
    save_checkpoint(dst, **meta, model_only=True, **ckpt)
    return dst


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("src", help="a checkpoint file, or a run folder")
    ap.add_argument("dst", help="the output file (for a file) or folder (for a run folder)")
    a = ap.parse_args(argv)
    if os.path.isdir(a.src):
        pairs = []
        for stage in ("stage1", "stage2"):
            p = latest_checkpoint(a.src, stage)
            if p is not None:
                pairs.append((p, os.path.join(a.dst, os.path.basename(p))))
        if not pairs:
            print(f"{a.src}: no stage1_*.pt / stage2_*.pt checkpoint", file=sys.stderr)
            return 2
    else:
        pairs = [(a.src, a.dst)]
    for src, dst in pairs:
        try:
            strip(src, dst)
        except (FileNotFoundError, CheckpointError) as e:
            print(f"strip_checkpoint.py: error: {e}", file=sys.stderr)
            return 2
        mib = [os.path.getsize(f) / 2**20 for f in (src, dst)]
        print(f"{src} ({mib[0]:.1f} MiB) -> {dst} ({mib[1]:.1f} MiB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
