"""How much of a secondary ray's 2DGRT work tighter splat bounds could save (analysis, any device).

The tracer bounds each splat by the tight axis-aligned box of its α ≥ 1/255 ellipse
(``raysplat_prepare``). On a trained model a stage-2 ray enters ~4x as many of those boxes as
on splats placed on the GT surface, for fewer hits (benchmarks/stage2_trace_cost.py). This
script counts, for the rays of a few recorded stage-2 iterations, brute force over all splats:

- ``boxes``: splat boxes the ray crosses in t > 0 (what a perfect tree would still enter),
- ``split g``: the same with each ellipse cut into a g×g grid of pieces in its own plane, each
  piece bounded by its own box (box references of one splat; a splat counts once per ray if any
  of its pieces is crossed), i.e. what a BVH over split references would enter,
- ``hits``: splats whose ellipse the ray actually crosses with α ≥ 1/255 in t > 0.

Boxes of pieces are the extremes of dense samples of the piece (interior grid and boundary),
so they are a close, slightly inner, estimate of the exact piece boxes: counts for splits are a
lower bound of what exact split boxes would enter (by well under a percent of the box sizes).

    python benchmarks/gstrace_split_bounds.py --run out/demo --gt-splats \
        --out benchmarks/results/gstrace_split_bounds_cpu.json
"""

from __future__ import annotations

import math
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from common import parser, write_results  # noqa: E402
from stage2_trace_cost import _checkpoint, _traced, load_models, record_rays  # noqa: E402

from irgspp.constants import SPLAT_MIN_ALPHA  # noqa: E402
from irgspp.gaussians import Gaussians2D  # noqa: E402
from irgspp.splat import quat_to_rotmat  # noqa: E402
from irgspp.train.stage2 import Stage2Trainer  # noqa: E402


def splat_frames(g: Gaussians2D) -> dict[str, np.ndarray]:
    """Centre, in-plane axes scaled to the α ≥ 1/255 ellipse's semi-axes, normal, opacity."""
    op = g.opacities.detach().double()
    cut = torch.sqrt(2.0 * torch.log((op / SPLAT_MIN_ALPHA).clamp_min(1.0)))
    r = quat_to_rotmat(torch.nn.functional.normalize(g.quats.detach().double(), dim=-1))
    s = g.scales.detach().double()
    return {
        "mu": g.means.detach().double().numpy(),
        "a0": (r[..., 0] * (cut * s[:, 0])[:, None]).numpy(),
        "a1": (r[..., 1] * (cut * s[:, 1])[:, None]).numpy(),
        "s0": s[:, 0].numpy(),
        "s1": s[:, 1].numpy(),
        "r": r.numpy(),
        "op": op.numpy(),
        "cut": cut.numpy(),
    }


def piece_boxes(f: dict[str, np.ndarray], g: int, samples: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """Boxes [N, P, 2, 3] of the g×g pieces of each ellipse (P ≤ g², pieces outside the disc get an
    empty box: lo = +inf, hi = -inf) and the splat index of each piece [N, P]."""
    n = f["mu"].shape[0]
    # Samples of the unit disc in (u, v): an interior grid plus the boundary circle.
    lin = np.linspace(-1.0, 1.0, samples + 1)
    uu, vv = np.meshgrid(lin, lin, indexing="ij")
    inside = uu**2 + vv**2 <= 1.0
    ang = np.linspace(0.0, 2 * math.pi, 8 * samples, endpoint=False)
    u = np.concatenate([uu[inside], np.cos(ang)])
    v = np.concatenate([vv[inside], np.sin(ang)])
    # Piece of each sample; samples on a cut line go to both sides (so pieces share the cut).
    edges = np.linspace(-1.0, 1.0, g + 1)
    lo = np.full((n, g * g, 3), np.inf)
    hi = np.full((n, g * g, 3), -np.inf)
    for i in range(g):
        for j in range(g):
            sel = (u >= edges[i] - 1e-12) & (u <= edges[i + 1] + 1e-12)
            sel &= (v >= edges[j] - 1e-12) & (v <= edges[j + 1] + 1e-12)
            if not sel.any():
                continue
            # The grid's lines include the cuts for g = 2, 3, 4 (step 2 / samples, samples = 24); where a
            # cut meets the circle the boundary samples stand in for the exact crossing.
            pu, pv = u[sel], v[sel]
            pts = (
                f["mu"][:, None, :]
                + pu[None, :, None] * f["a0"][:, None, :]
                + pv[None, :, None] * f["a1"][:, None, :]
            )
            lo[:, i * g + j] = pts.min(1)
            hi[:, i * g + j] = pts.max(1)
    return np.stack([lo, hi], axis=2), np.repeat(np.arange(n)[:, None], g * g, 1)


def crossed(boxes: np.ndarray, o: np.ndarray, d: np.ndarray, t_max: float) -> np.ndarray:
    """[B] bool: the ray o + t d crosses box [B, 2, 3] for some t in (0, t_max]."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t0 = (boxes[:, 0] - o) * inv
        t1 = (boxes[:, 1] - o) * inv
        tn = np.nanmax(np.minimum(t0, t1), axis=1)
        tf = np.nanmin(np.maximum(t0, t1), axis=1)
    return (np.maximum(tn, 0.0) <= np.minimum(tf, t_max)) & np.isfinite(boxes[:, 0, 0])


def hit_count(f: dict[str, np.ndarray], o: np.ndarray, d: np.ndarray, t_max: float) -> int:
    """Splats the ray crosses inside their α ≥ 1/255 ellipse at t in (0, t_max]."""
    nrm = f["r"][..., 2]
    dn = nrm @ d
    with np.errstate(divide="ignore", invalid="ignore"):
        t = ((f["mu"] - o) * nrm).sum(-1) / dn
    p = o + t[:, None] * d - f["mu"]
    uu = (p * f["r"][..., 0]).sum(-1) / f["s0"]
    vv = (p * f["r"][..., 1]).sum(-1) / f["s1"]
    alpha = np.minimum(0.99, f["op"] * np.exp(-0.5 * (uu**2 + vv**2)))
    ok = (np.abs(dn) > 1e-7) & (t > 0) & (t <= t_max) & (alpha >= SPLAT_MIN_ALPHA)
    return int(ok.sum())


def main(argv: list[str] | None = None) -> int:
    ap = parser(__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True, help="run folder (its latest stage-1 checkpoint) or a checkpoint")
    ap.add_argument("--rays", type=int, default=300, help="traced stage-2 rays analysed")
    ap.add_argument("--splits", type=int, nargs="*", default=[2, 3, 4])
    ap.add_argument("--gt-splats", action="store_true", help="also splats on the GT surface, same count")
    a = ap.parse_args(argv)
    dev = torch.device("cpu")
    ck = _checkpoint(a.run)
    cfg, data, env, models = load_models(ck, [], dev, a.gt_splats)
    rows = []
    for label, model in models:
        torch.manual_seed(0)
        trainer = Stage2Trainer(cfg.stage2, data, model, env, float(ck["extent"]), seed=cfg.seed)
        call = record_rays(trainer, 1)[0]
        m = _traced(call)
        o_all, d_all = call["o"][m].double().numpy(), call["d"][m].double().numpy()
        pick = np.random.default_rng(0).choice(
            o_all.shape[0], size=min(a.rays, o_all.shape[0]), replace=False
        )
        f = splat_frames(trainer.g)
        ext = np.sqrt(f["a0"] ** 2 + f["a1"] ** 2)  # tight ellipse box half-extents
        tight = np.stack([f["mu"] - ext, f["mu"] + ext], axis=1)
        split = {s: piece_boxes(f, s) for s in a.splits}
        counts = {"boxes": [], "hits": []}
        for s in a.splits:
            counts[f"split {s} pieces"] = []
            counts[f"split {s} splats"] = []
        for i in pick:
            o, d = o_all[i], d_all[i]
            counts["boxes"].append(int(crossed(tight, o, d, math.inf).sum()))
            counts["hits"].append(hit_count(f, o, d, math.inf))
            for s, (bx, owner) in split.items():
                c = crossed(bx.reshape(-1, 2, 3), o, d, math.inf)
                counts[f"split {s} pieces"].append(int(c.sum()))
                counts[f"split {s} splats"].append(int(np.unique(owner.reshape(-1)[c]).size))
        row = {"model": label, "splats": int(f["mu"].shape[0]), "rays": int(pick.size)}
        row.update({k: float(np.mean(v)) for k, v in counts.items()})
        rows.append(row)
        print(
            f"{label}: boxes {row['boxes']:.1f}, hits {row['hits']:.1f}, "
            + ", ".join(
                f"split {s}: {row[f'split {s} pieces']:.1f} pieces / {row[f'split {s} splats']:.1f} splats"
                for s in a.splits
            ),
            flush=True,
        )
    write_results(a.out, "gstrace_split_bounds", dev, rows, checkpoint=ck["path"], scene=cfg.data.path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
