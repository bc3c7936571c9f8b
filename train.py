#!/usr/bin/env python3
"""Train IRGS++ on a scene: stage 1 (geometry), stage 2 (materials + light), or both.

    python train.py --config configs/lowgloss.yaml --out out/lego data.path=/data/lego
    python train.py --config configs/demo_cpu.yaml --out out/demo --resume stage2.iterations=500
    python train.py --config configs/full_gpu.yaml --out out/x --device cuda data.path=...

Overrides are dotted ``key=value`` pairs checked against the config schema (irgspp/train/config.py).
Writes config.yaml, log.jsonl, checkpoints and PLY/EXR outputs into --out (irgspp/train/run.py).
"""

from __future__ import annotations

import argparse
import os
import sys

ROOT = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, ROOT)


def main(argv: list[str] | None = None) -> int:
    import torch

    from irgspp.config import ConfigError, load_config
    from irgspp.train.checkpoint import CheckpointError
    from irgspp.train.config import TrainConfig
    from irgspp.train.run import train

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default=os.path.join(ROOT, "configs", "default.yaml"), help="YAML config")
    ap.add_argument("--out", required=True, help="output folder (checkpoints, log, config)")
    ap.add_argument("--stage", default="all", choices=["all", "1", "2"])
    ap.add_argument("--resume", action="store_true", help="continue from the latest checkpoints in --out")
    ap.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda")
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    ap.add_argument("overrides", nargs="*", help="key=value config overrides")
    a = ap.parse_args(argv)
    try:
        cfg = load_config(TrainConfig, a.config, a.overrides)
        res = train(cfg, a.out, torch.device(a.device), stages=a.stage, resume=a.resume, quiet=a.quiet)
    except (ConfigError, CheckpointError, FileNotFoundError, FileExistsError, ImportError) as e:
        print(f"train.py: error: {e}", file=sys.stderr)
        return 2
    times = ", ".join(f"{k} {v:.1f}" for k, v in res.items() if k.endswith(("_s", "_mb")) and v is not None)
    print(f"done: {times}; checkpoint {res.get('checkpoint')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
