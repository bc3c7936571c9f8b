#!/usr/bin/env python3
"""Evaluate a trained run on its scene's ground truth; JSON + markdown table (paper Tables 1-3).

    python evaluate.py --run out/demo                       # latest checkpoint in the folder
    python evaluate.py --run out/demo/stage2_010000.pt --views 4 --no-relight
    python evaluate.py --run out/x --device cuda relight.counts=[16,8,8]

Metrics are defined in irgspp/train/evaluation.py. Overrides (``relight.*``, ``data.*``) change the
run's stored config for this evaluation only. Figures (matplotlib; ``--no-figures`` skips them):
``figures/training.png`` beside the metrics JSON (loss terms, held-out PSNR and splats against iteration, from
log.jsonl) and ``comparison.png`` (the first ``--figure-views`` test views: photo / render / error,
albedo, normals and their angular error, each relit light against its ground truth) and
``envmap.png`` (the training light, the learned map after the scale alignment, their log2 ratio).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

ROOT = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, ROOT)


def main(argv: list[str] | None = None) -> int:
    import torch

    from irgspp.config import ConfigError, from_dict, merge, parse_overrides, to_dict
    from irgspp.train.checkpoint import CheckpointError
    from irgspp.train.common import load_train_data
    from irgspp.train.config import TrainConfig
    from irgspp.train.evaluation import evaluate_model, markdown_table
    from irgspp.train.run import load_trained

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", required=True, help="run folder or checkpoint file")
    ap.add_argument("--out", default=None, help="metrics JSON (default <run folder>/metrics.json)")
    ap.add_argument("--views", type=int, default=None, help="first N test views only")
    ap.add_argument("--no-relight", action="store_true", help="skip mesh extraction and relighting")
    ap.add_argument("--device", default="cpu")
    ap.add_argument(
        "--no-figures", action="store_true", help="skip training.png / comparison.png / envmap.png"
    )
    ap.add_argument("--figure-views", type=int, default=3, help="test views in comparison.png")
    ap.add_argument("overrides", nargs="*", help="key=value overrides of the run's config")
    a = ap.parse_args(argv)
    try:
        dev = torch.device(a.device)
        model = load_trained(a.run, dev)
        cfg = model.config
        if a.overrides:
            cfg = from_dict(TrainConfig, merge(to_dict(cfg), parse_overrides(a.overrides)))
        data = load_train_data(cfg.data, dev)
        panels: list | None = None if a.no_figures else []
        env_panels: list | None = None if a.no_figures else []
        res = evaluate_model(
            model,
            data,
            cfg.relight,
            views=a.views,
            relight=not a.no_relight,
            seed=cfg.seed,
            panels=panels,
            panel_views=a.figure_views,
            env_panels=env_panels,
        )
    except (ConfigError, CheckpointError, FileNotFoundError) as e:
        print(f"evaluate.py: error: {e}", file=sys.stderr)
        return 2
    run_dir = a.run if os.path.isdir(a.run) else os.path.dirname(os.path.abspath(a.run))
    out = a.out or os.path.join(run_dir, "metrics.json")
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    with open(out + ".tmp", "w") as f:
        json.dump(res, f, indent=1)
    os.replace(out + ".tmp", out)
    table = markdown_table(res)
    with open(os.path.splitext(out)[0] + ".md", "w") as f:
        f.write(table + "\n")
    print(table)
    print(f"wrote {out}")
    if panels is not None:
        fig_dir = os.path.join(os.path.dirname(os.path.abspath(out)), "figures")
        _figures(run_dir, fig_dir, panels, env_panels or [], res)
    return 0


def _figures(run_dir: str, fig_dir: str, panels: list, env_panels: list, res: dict) -> None:
    """training.png, comparison.png and envmap.png in fig_dir (beside the metrics JSON); a missing matplotlib
    or log is reported, not fatal (the metrics are written already)."""
    from irgspp.train.figures import FiguresUnavailable, comparison_grid, training_curves

    try:
        log = os.path.join(run_dir, "log.jsonl")
        if os.path.isfile(log):
            print(f"wrote {training_curves(log, os.path.join(fig_dir, 'training.png'))}")
        else:
            print(f"figures: no {log}, training.png skipped")
        if panels:
            title = f"{res.get('checkpoint', '')} ({res.get('stage', '')})"
            print(f"wrote {comparison_grid(panels, os.path.join(fig_dir, 'comparison.png'), title)}")
        if env_panels:
            print(f"wrote {comparison_grid(env_panels, os.path.join(fig_dir, 'envmap.png'))}")
    except (FiguresUnavailable, ValueError) as e:
        print(f"figures skipped: {e}")


if __name__ == "__main__":
    raise SystemExit(main())
