"""Where stage 2's expensive rays come from: rays with more than k hits (several traversals) by
angle to the shading normal and by pixel, and how many 32-ray warps hold one in each ray order.

Replays a few stage-2 iterations of a checkpoint (as benchmarks/stage2_trace_cost.py does),
captures each light callback's points, normals and directions, and traces every call's rays
again in the pixels' layout. Prints a table and writes JSON:

    python benchmarks/stage2_heavy_rays.py --run out/demo --device cpu \
        --out benchmarks/results/stage2_heavy_rays_cpu.json
"""

from __future__ import annotations

import os
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import stage2_trace_cost as stc  # noqa: E402
from common import parser, write_results  # noqa: E402

from irgspp.tracing.rayorder import coherent_order, morton3  # noqa: E402
from irgspp.train import stage2 as s2  # noqa: E402
from irgspp.train.stage2 import HORIZON_SKIP_COS, Stage2Trainer  # noqa: E402

WARP = 32
ANGLE_EDGES = (0.0, 0.05, 0.1, 0.2, 0.3, 0.5, 0.7, 1.0001)


def capture(trainer: Stage2Trainer, iters: int) -> list[tuple]:
    """(points, normals, dirs, offset) of every light callback of ``iters`` stage-2 steps."""
    got = []
    orig = s2.gaussian_light

    def wrapped(tracer, env, points, normal, offset, *a, **kw):
        light = orig(tracer, env, points, normal, offset, *a, **kw)

        def inner(dirs):
            got.append((points.detach().clone(), normal.detach().clone(), dirs.detach().clone(), offset))
            return light(dirs)

        return inner

    s2.gaussian_light = wrapped
    try:
        for _ in range(iters):
            trainer.step()
    finally:
        s2.gaussian_light = orig
    return got


def warp_stats(heavy: torch.Tensor, rounds: torch.Tensor, active: torch.Tensor, order: torch.Tensor) -> dict:
    """Share of warps (consecutive 32 rays in ``order``) that hold a heavy ray, among the warps
    with a traced ray, and their rounds (each warp its slowest ray's) over the rays' own
    (``rounds``: stage2_trace_cost.trace_rounds', zero for untraced rays)."""
    h, r, a = heavy[order].float(), rounds[order].float(), active[order].float()
    busy = stc.warp_max(a, WARP) > 0
    ideal = float(r.sum()) / WARP
    return {
        "warps_with_work": int(busy.sum()),
        "share_warps_with_heavy_ray": float(stc.warp_max(h, WARP)[busy].mean())
        if busy.any()
        else float("nan"),
        "warp_rounds_over_ideal": float(stc.warp_max(r, WARP).sum()) / ideal if ideal > 0 else float("nan"),
    }


def main(argv: list[str] | None = None) -> int:
    ap = parser(__doc__.splitlines()[0])
    ap.add_argument("--run", required=True, help="a run folder or a stage1_*.pt / stage2_*.pt checkpoint")
    ap.add_argument("--iters", type=int, default=3, help="stage-2 iterations replayed")
    ap.add_argument("--k", type=int, default=16, help="k-buffer size: a ray with more hits is heavy")
    ap.add_argument("overrides", nargs="*", help="key=value config overrides (stage2.*)")
    a = ap.parse_args(argv)
    dev = torch.device(a.device)
    ck = stc._checkpoint(a.run)
    cfg, data, env, models = stc.load_models(ck, list(a.overrides), dev, False)
    torch.manual_seed(0)
    trainer = Stage2Trainer(cfg.stage2, data, models[0][1], env, float(ck["extent"]), seed=cfg.seed)
    calls = capture(trainer, a.iters)
    k, tt = a.k, cfg.stage2.trace_t_min
    cos_all, hits_all = [], []
    pix_heavy, pix_total = [], 0
    orders = {
        "pixels": [],
        "pixels, untraced last": [],
        "octant, then origin (coherent)": [],
        "origin only": [],
    }
    for pts, nrm, dirs, off in calls:
        p, s = dirs.shape[:2]
        o = (pts + off * nrm).unsqueeze(1).expand(p, s, 3).reshape(-1, 3).contiguous()
        d = dirs.reshape(-1, 3).contiguous()
        cos = (dirs * nrm.unsqueeze(1)).sum(-1).reshape(-1)
        active = cos >= -HORIZON_SKIP_COS
        t_max = torch.where(active, float("inf"), -1.0)
        out = trainer.tracer.trace(o, d, t_max=t_max, k=k, t_transmittance=tt)
        hits = out["num_hits"].long()
        rounds, _ = stc.trace_rounds(hits, out["alpha"] >= 1.0, active, k, WARP)
        heavy = (hits > k) & active
        cos_all.append(cos[active])
        hits_all.append(hits[active].float())
        pix_heavy.append(heavy.reshape(p, s).sum(1))
        pix_total += p
        idx = torch.arange(o.shape[0], device=o.device)
        big = torch.iinfo(torch.int64).max
        perms = {
            "pixels": idx,
            "pixels, untraced last": torch.argsort((~active).long(), stable=True),
            "octant, then origin (coherent)": coherent_order(o, d, active),
            "origin only": torch.sort(torch.where(active, morton3(o), big), stable=True).indices,
        }
        for name, perm in perms.items():
            orders[name].append(warp_stats(heavy, rounds, active, perm))
    cos, hits = torch.cat(cos_all), torch.cat(hits_all)
    ph = torch.cat(pix_heavy).float()
    n_heavy = float((hits > k).sum())
    by_angle = []
    for lo, hi in zip(ANGLE_EDGES[:-1], ANGLE_EDGES[1:], strict=True):
        m = (cos >= lo) & (cos < hi)
        if m.any():
            h = hits[m]
            by_angle.append(
                {
                    "cos_lo": lo,
                    "cos_hi": min(hi, 1.0),
                    "share_of_rays": float(m.float().mean()),
                    "hits_mean": float(h.mean()),
                    "share_heavy": float((h > k).float().mean()),
                    "share_of_all_heavy": float((h > k).sum()) / n_heavy if n_heavy else 0.0,
                }
            )
    top = ph.sort(descending=True).values
    pixels = {
        "pixels": pix_total,
        "share_pixels_with_heavy_ray": float((ph > 0).float().mean()),
        "share_heavy_in_top_10pct_pixels": float(top[: max(1, pix_total // 10)].sum()) / max(n_heavy, 1.0),
    }
    warps = {
        name: {key: sum(r[key] for r in rows) / len(rows) for key in rows[0]} for name, rows in orders.items()
    }
    print(f"{hits.numel()} traced rays, {n_heavy / max(hits.numel(), 1):.2%} with more than k = {k} hits")
    print(
        f"pixels with a heavy ray {pixels['share_pixels_with_heavy_ray']:.1%}; "
        f"heavy rays in the top 10 % of pixels {pixels['share_heavy_in_top_10pct_pixels']:.1%}"
    )
    for r in by_angle:
        print(
            f"  cos [{r['cos_lo']:.2f}, {r['cos_hi']:.2f}): {r['share_of_rays']:6.1%} of rays, hits "
            f"{r['hits_mean']:5.2f}, heavy {r['share_heavy']:6.2%} "
            f"({r['share_of_all_heavy']:5.1%} of all heavy)"
        )
    for name, w in warps.items():
        print(
            f"  {name:32s} warps with a heavy ray {w['share_warps_with_heavy_ray']:6.1%}, "
            f"warp rounds / ideal {w['warp_rounds_over_ideal']:.2f}"
        )
    write_results(
        a.out,
        "stage2_heavy_rays",
        dev,
        by_angle,
        checkpoint=ck["path"],
        k=k,
        t_transmittance=tt,
        traced_rays=hits.numel(),
        share_heavy=n_heavy / max(hits.numel(), 1),
        pixels=pixels,
        warps=warps,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
