"""Figures of a run: training curves from its log and a ground-truth comparison of the test views.

    training_curves("out/demo/log.jsonl", "out/demo/figures/training.png")
    comparison_grid(panels, "out/demo/figures/comparison.png")   # panels from evaluate_model

evaluate.py writes both into ``<run>/figures/`` (``--no-figures`` skips them). They need matplotlib
(the ``bench`` and ``test`` extras); without it ``FiguresUnavailable`` says so and nothing else
changes (the metrics do not depend on the figures).
"""

from __future__ import annotations

import json
import math
import os

import numpy as np

__all__ = ["FiguresUnavailable", "training_curves", "comparison_grid", "read_log"]


class FiguresUnavailable(RuntimeError):
    """matplotlib is not installed."""


def _plt():
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise FiguresUnavailable(
            "figures need matplotlib (pip install matplotlib, or the package's [bench] extra)"
        ) from e
    return plt


def read_log(path: str) -> list[dict]:
    """The JSON records of a train.py log (log.jsonl), skipping a torn last line."""
    recs = []
    with open(path) as f:
        for line in f:
            line = line.strip()
            if not line:
                continue
            try:
                recs.append(json.loads(line))
            except json.JSONDecodeError:
                continue  # an interrupted run can leave a partial last line
    return recs


def _save(fig, out_png: str) -> str:
    os.makedirs(os.path.dirname(os.path.abspath(out_png)), exist_ok=True)
    tmp = out_png + ".tmp.png"
    fig.savefig(tmp, dpi=110, bbox_inches="tight")
    os.replace(tmp, out_png)
    return out_png


def training_curves(log_path: str, out_png: str) -> str:
    """Loss terms (log scale) of each stage, held-out PSNR and the splat count against iteration,
    one column per stage; the stage times from the log's 'done' records in the titles."""
    plt = _plt()
    recs = read_log(log_path)
    stages = sorted({r["stage"] for r in recs if "stage" in r and "iteration" in r})
    if not stages:
        raise ValueError(f"{log_path}: no iteration records")
    done = {r["stage"]: r for r in recs if r.get("done")}
    fig, axes = plt.subplots(2, len(stages), figsize=(6.5 * len(stages), 7), squeeze=False)
    skip = {"stage", "iteration", "time", "splats", "bin_exact", "bin_overflows"}
    for col, st in enumerate(stages):
        it_recs = [r for r in recs if r.get("stage") == st and "iteration" in r]
        train = [r for r in it_recs if "loss" in r]
        evals = [r for r in it_recs if any(k.startswith("psnr_test") for k in r)]
        ax = axes[0, col]
        keys = sorted(
            {k for r in train for k, v in r.items() if k not in skip and isinstance(v, (int, float))}
        )
        for k in keys:
            pts = [(r["iteration"], r[k]) for r in train if k in r and r[k] > 0 and math.isfinite(r[k])]
            if pts:
                x, y = zip(*pts, strict=True)
                ax.plot(x, y, lw=2.0 if k == "loss" else 1.0, label=k, color="k" if k == "loss" else None)
        ax.set_yscale("log")
        ax.set_xlabel("iteration")
        ax.set_ylabel("loss term")
        d = done.get(st)
        t = f", {d['seconds']:.0f} s" if d and "seconds" in d else ""
        mem = f", peak {d['peak_mb']:.0f} MB" if d and d.get("peak_mb") else ""
        ax.set_title(f"stage {st}: losses{t}{mem}")
        if keys:
            ax.legend(fontsize=7, ncol=2)
        ax = axes[1, col]
        for k in sorted({k for r in evals for k in r if k.startswith("psnr_test")}):
            pts = [(r["iteration"], r[k]) for r in evals if k in r]
            x, y = zip(*pts, strict=True)
            ax.plot(x, y, marker="o", ms=3, label=k.replace("psnr_test_", "test PSNR, "))
        ax.set_xlabel("iteration")
        ax.set_ylabel("PSNR (dB, sRGB)")
        ax.grid(alpha=0.3)
        splats = [(r["iteration"], r["splats"]) for r in train if "splats" in r]
        if splats:
            ax2 = ax.twinx()
            x, y = zip(*splats, strict=True)
            ax2.plot(x, y, color="0.6", ls="--", label="splats")
            ax2.set_ylabel("splats", color="0.4")
        if evals:
            ax.legend(fontsize=8, loc="lower right")
        ax.set_title(f"stage {st}: held-out views")
    fig.tight_layout()
    out = _save(fig, out_png)
    plt.close(fig)
    return out


def comparison_grid(rows: list[list[dict]], out_png: str, title: str | None = None) -> str:
    """Image grid: rows of panels, each {"title": str, "image": [H,W,3] or [H,W] array} with
    optional "cmap", "vmin" (default 0) and "vmax" (for error maps, shown with a colour bar).
    RGB images are in [0, 1] (already tonemapped / sRGB-encoded)."""
    plt = _plt()
    if not rows or not any(rows):
        raise ValueError("comparison_grid: no panels")
    ncol = max(len(r) for r in rows)
    h, w = np.asarray(rows[0][0]["image"]).shape[:2]
    cw = 2.6
    fig, axes = plt.subplots(
        len(rows), ncol, figsize=(cw * ncol, cw * h / max(w, 1) * len(rows) + 0.6), squeeze=False
    )
    for i, row in enumerate(rows):
        for j in range(ncol):
            ax = axes[i, j]
            ax.axis("off")
            if j >= len(row):
                continue
            p = row[j]
            img = np.asarray(p["image"], dtype=np.float32)
            if img.ndim == 2:
                vmax = p.get("vmax", float(img.max()) or 1.0)
                im = ax.imshow(img, cmap=p.get("cmap", "magma"), vmin=p.get("vmin", 0.0), vmax=vmax)
                fig.colorbar(im, ax=ax, fraction=0.046, pad=0.02)
            else:
                ax.imshow(np.clip(img, 0, 1))
            ax.set_title(p.get("title", ""), fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    out = _save(fig, out_png)
    plt.close(fig)
    return out
