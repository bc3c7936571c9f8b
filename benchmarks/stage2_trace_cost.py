"""Stage 2's 2DGRT cost on a trained model: the rays a stage-2 iteration traces, how many splats
they blend before they stop, and what the stopping threshold and k change.

Stage 2 of the first full run at 800² (H200, 210k trained splats) took ~57 ms per iteration, 3.4x
the profile on 300k splats placed on the GT surface (``profile_train.py --splats-from-gt``).
This script replays stage 2 from a checkpoint for a few iterations (``Stage2Trainer.step``, its
tracer's calls recorded), then traces the recorded rays again on their own: hits per traced ray
(mean, percentiles, share above k: those rays traverse the tree again), rays that stopped on
the transmittance threshold, trace time on this device, and for other thresholds
(``t_transmittance``), k, and splat subsets (opacity floor) the change of the traced visibility
1 − α and radiance against the default. ``--gt-splats`` repeats it with as many splats on the
scene's GT surface (``GTMesh.surface_splats``: an untrained shell) for comparison.

    python benchmarks/stage2_trace_cost.py --run out/demo --gt-splats \
        --out benchmarks/results/stage2_trace_cost_cpu.json
    python benchmarks/stage2_trace_cost.py --run out/run800 --device cuda --iters 5

Time on CPU is the native CPU tracer's (the same traversal, threads over rays); what carries to
the GPU is the work per ray, not the milliseconds.
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from common import parser, time_fn, write_results  # noqa: E402
from gstrace_work import tree_arrays, walk, walk_arrays  # noqa: E402

from irgspp.config import drop_unknown, from_dict, merge, parse_overrides  # noqa: E402
from irgspp.constants import SPLAT_T_MIN  # noqa: E402
from irgspp.gaussians import Gaussians2D  # noqa: E402
from irgspp.tracing.gaussian import GaussianTracer  # noqa: E402
from irgspp.tracing.rayorder import coherent_order  # noqa: E402
from irgspp.train.checkpoint import load_checkpoint, resolve_checkpoint  # noqa: E402
from irgspp.train.common import LearnedEnv, load_train_data  # noqa: E402
from irgspp.train.config import TrainConfig  # noqa: E402
from irgspp.train.stage2 import Stage2Trainer  # noqa: E402


def _checkpoint(path: str) -> dict:
    try:
        path = resolve_checkpoint(path, ("stage1", "stage2"))
    except FileNotFoundError as e:
        raise SystemExit(str(e)) from None
    ck = load_checkpoint(path)
    ck["path"] = path
    return ck


def record_rays(trainer: Stage2Trainer, iters: int) -> list[dict]:
    """The rays of ``iters`` stage-2 iterations: one dict (o, d, t_max, k) per tracer call, in
    the pixels' layout (stage2.trace_order=pixels while recording: the warp statistics below group
    consecutive rays, and reorder them themselves for the coherent order)."""
    calls: list[dict] = []
    trace = trainer.tracer.trace
    cfg = trainer.cfg
    trainer.cfg = dataclasses.replace(cfg, trace_order="pixels")

    def recording(o, d, t_min=0.0, t_max=math.inf, k=16, **kw):
        tm = t_max.detach().clone() if isinstance(t_max, torch.Tensor) else t_max
        calls.append({"o": o.detach().clone(), "d": d.detach().clone(), "t_max": tm, "k": k})
        return trace(o, d, t_min=t_min, t_max=t_max, k=k, **kw)

    trainer.tracer.trace = recording
    try:
        for _ in range(iters):
            trainer.step()
    finally:
        trainer.tracer.trace = trace
        trainer.cfg = cfg
    return calls


def _traced(call: dict) -> torch.Tensor:
    """Mask of the rays the tree is walked for (below-horizon rays get t_max < 0)."""
    tm = call["t_max"]
    n = call["o"].shape[0]
    if isinstance(tm, torch.Tensor):
        return tm > 0
    return torch.full((n,), tm > 0, dtype=torch.bool, device=call["o"].device)


def _pct(x: torch.Tensor, q: float) -> float:
    return float(torch.quantile(x.double(), q)) if x.numel() else float("nan")


def trace_rounds(num_hits: torch.Tensor, stopped: torch.Tensor, traced: torch.Tensor, k: int, warp: int = 32):
    """Traversals per ray [R] and the largest of them per group of ``warp`` consecutive rays.

    The k-buffer is refilled from the last processed hit until a round ends with fewer than k hits
    or the ray stops (transmittance threshold, alpha reported 1): hits // k + 1 rounds, or
    ceil(hits / k) for stopped rays; untraced (below-horizon) rays none. A GPU warp runs as long as
    its slowest ray, and stage 2 lays out a pixel's samples consecutively."""
    h = num_hits.long()
    r = torch.where(stopped, (h + k - 1) // k, h // k + 1) * traced.long()
    return r, warp_max(r, warp)


def warp_max(x: torch.Tensor, warp: int = 32) -> torch.Tensor:
    """Largest value of each group of ``warp`` consecutive entries of x [R] (zero-padded)."""
    pad = (-x.numel()) % warp
    return torch.cat([x, x.new_zeros(pad)]).reshape(-1, warp).amax(1)


def walk_stats(tr: GaussianTracer, calls: list[dict], n: int) -> dict:
    """BVH nodes visited and splat boxes entered per traced ray (gstrace_work.walk: every box the
    ray crosses, no k-buffer culling), over the first n traced rays of the first call; and the
    nodes a 32-ray warp visits together (the union of its rays' nodes: the node loads it cannot
    share), in the pixels' order (consecutive traced rays) and in the coherent order, over
    ceil(n / 32) warps spread evenly over each order."""
    if n <= 0 or not calls:
        return {}
    c = calls[0]
    m = _traced(c)
    o_all, d_all = c["o"][m].double().cpu().numpy(), c["d"][m].double().cpu().numpy()
    o, d = o_all[:n], d_all[:n]
    nodes = tr._tree.nodes.cpu().numpy()
    w = np.array([walk(nodes, o[i], d[i], 0.0) for i in range(o.shape[0])], dtype=np.float64)
    if w.size == 0:
        return {}
    out = {"nodes_mean": float(w[:, 0].mean()), "leaf_boxes_mean": float(w[:, 1].mean())}
    if getattr(tr, "width", 2) == 4:  # the four-wide nodes the traversal walks instead
        wide = tree_arrays(tr._traced.nodes.cpu().numpy())
        visits = [walk_arrays(wide, o[i], d[i], 0.0)[0] for i in range(o.shape[0])]
        out["nodes4_mean"] = float(np.mean(visits))
    # The coherent order of the traced rays alone (coherent_order puts untraced ones last).
    perm = coherent_order(c["o"][m], c["d"][m]).cpu().numpy()
    n_warps = max(1, math.ceil(n / 32))
    for name, order in (("pixels", np.arange(o_all.shape[0])), ("coherent", perm)):
        starts = np.linspace(0, max(order.shape[0] - 32, 0), n_warps).astype(np.int64) // 32 * 32
        union, total = [], []
        for s0 in starts:
            seen: set = set()
            per_ray = [walk(nodes, o_all[i], d_all[i], 0.0, seen)[0] for i in order[s0 : s0 + 32]]
            union.append(len(seen))
            total.append(sum(per_ray))
        out[f"warp_nodes_{name}"] = float(np.mean(union))
        # Visits per distinct node: how often a warp's rays revisit the same nodes.
        out[f"warp_node_reuse_{name}"] = float(np.sum(total) / max(np.sum(union), 1))
    return out


def measure(
    tracer: GaussianTracer, calls: list[dict], device, variants, repeat: int, walk_rays: int
) -> list[dict]:
    """One row per variant (name, tracer, k, t_transmittance[, trace options]): time of all calls,
    hits, errors."""
    ref = None
    rows = []
    walks: dict[int, dict] = {}  # per tree: the k and T_min variants share theirs
    for name, tr, k, tt, *more in variants:
        opts = more[0] if more else {}
        outs = [tr.trace(c["o"], c["d"], t_max=c["t_max"], k=k, t_transmittance=tt, **opts) for c in calls]
        masks = [_traced(c) for c in calls]
        hits = torch.cat([o["num_hits"][m] for o, m in zip(outs, masks, strict=True)]).float()
        alpha = torch.cat([o["alpha"][m] for o, m in zip(outs, masks, strict=True)])
        rgb = torch.cat([o["rgb"][m] for o, m in zip(outs, masks, strict=True)])

        rnd, warp, warp_coh = [], [], []
        for c, o, m in zip(calls, outs, masks, strict=True):
            r, w = trace_rounds(o["num_hits"], o["alpha"] >= 1.0, m, k)
            rnd.append(r[m].float())
            warp.append(w.float())
            # The same rays in stage2.trace_order=coherent's order (rayorder.coherent_order).
            warp_coh.append(warp_max(r[coherent_order(c["o"], c["d"], m)]).float())
        rnd_all, warp_all, warp_coh_all = torch.cat(rnd), torch.cat(warp), torch.cat(warp_coh)
        # Warp-rounds paid (each warp its slowest ray's) over the rays' own rounds packed 32 to a
        # warp: what a launch that refills finished lanes (schedule="persistent") could save at most;
        # and the same in the coherent order (its warps group a region's rays, so fewer of them
        # hold one of the few many-hit rays). Rounds only: a proxy, not a GPU time.
        ideal = rnd_all.sum() / 32
        idle = float(warp_all.sum() / ideal) if rnd_all.numel() else float("nan")
        idle_coh = float(warp_coh_all.sum() / ideal) if rnd_all.numel() else float("nan")

        def run(tr=tr, k=k, tt=tt, opts=opts):
            for c in calls:
                tr.trace(c["o"], c["d"], t_max=c["t_max"], k=k, t_transmittance=tt, **opts)

        t = time_fn(run, device, warmup=1, repeat=repeat)
        if id(tr) not in walks:
            walks[id(tr)] = walk_stats(tr, calls, walk_rays)
        row = {
            "variant": name,
            "splats": tr.num_splats,
            "k": k,
            "t_transmittance": tt,
            "ms_per_iteration": t["median_ms"] / max(len(calls), 1),
            "traced_rays_per_iteration": int(sum(int(m.sum()) for m in masks)) / max(len(calls), 1),
            "hits_mean": float(hits.mean()),
            "hits_p50": _pct(hits, 0.5),
            "hits_p90": _pct(hits, 0.9),
            "hits_p99": _pct(hits, 0.99),
            "hits_max": float(hits.max()) if hits.numel() else float("nan"),
            "share_hits_above_k": float((hits > k).float().mean()),
            "share_stopped": float((alpha >= 1.0).float().mean()),
            "rounds_mean": float(rnd_all.mean()),
            "warp_rounds_mean": float(warp_all.mean()),
            "warp_idle_factor": idle,
            "warp_idle_factor_coherent": idle_coh,
            "visibility_mean": float((1 - alpha).mean()),
            **walks[id(tr)],
        }
        if ref is None:
            ref = (alpha, rgb)
        else:
            dv = (alpha - ref[0]).abs()
            dr = (rgb - ref[1]).abs()
            row.update(
                vis_err_mean=float(dv.mean()),
                vis_err_max=float(dv.max()),
                rgb_err_mean=float(dr.mean()),
                rgb_err_max=float(dr.max()),
            )
        rows.append(row)
        print(
            f"  {name:>18}: {row['ms_per_iteration']:8.1f} ms/it, hits {row['hits_mean']:.1f} "
            f"(p90 {row['hits_p90']:.0f}, > k {100 * row['share_hits_above_k']:.1f} %), "
            f"stopped {100 * row['share_stopped']:.1f} %, rounds {row['rounds_mean']:.2f} "
            f"(warp max {row['warp_rounds_mean']:.2f}, idle x{row['warp_idle_factor']:.2f}, "
            f"coherent x{row['warp_idle_factor_coherent']:.2f}), "
            f"nodes {row.get('nodes_mean', float('nan')):.0f}, "
            f"leaf boxes {row.get('leaf_boxes_mean', float('nan')):.0f}, "
            f"vis err {row.get('vis_err_mean', 0):.2e}",
            flush=True,
        )
    return rows


def _tracer(g, keep=None, **kw) -> GaussianTracer:
    """A tracer over the model's splats (those where ``keep``, if given)."""
    ts = [g.means, g.quats, g.scales, g.opacities, g.sh]
    ts = [t.detach() if keep is None else t.detach()[keep].contiguous() for t in ts]
    return GaussianTracer(*ts[:4], sh=ts[4], **kw)


def variants_for(
    trainer: Stage2Trainer, t_trans: list[float], ks: list[int], min_opacity: list[float], splits: list[int]
):
    base = trainer.tracer
    k0 = trainer.cfg.trace_k
    out = [("default", base, k0, SPLAT_T_MIN)]  # the stage-2 config's tree at the tracer's T_min
    g = trainer.g
    if base.build != "sah":  # the plain SAH tree beside it
        out.append(("sah", _tracer(g, build="sah"), k0, SPLAT_T_MIN))
    out += [(f"T_min {tt:g}", base, k0, tt) for tt in t_trans if tt != SPLAT_T_MIN]
    out += [(f"k {k}", base, k, SPLAT_T_MIN) for k in ks if k != k0]
    # The persistent CUDA launch and the popped-node cull, at both thresholds.
    launch = {
        "persistent": {"schedule": "persistent"},
        "pop_cull": {"pop_cull": True},
        "persistent pop_cull": {"schedule": "persistent", "pop_cull": True},
    }
    out += [(v, base, k0, SPLAT_T_MIN, o) for v, o in launch.items() if v != "persistent pop_cull"]
    tt = trainer.cfg.trace_t_min
    if tt != SPLAT_T_MIN:
        out += [(f"T_min {tt:g} {v}", base, k0, tt, o) for v, o in launch.items()]
    for floor in min_opacity:
        sub = _tracer(g, g.opacities.detach() >= floor, build=base.build, split=base.split)
        out.append((f"opacity >= {floor:g}", sub, k0, SPLAT_T_MIN))
    # The config's tree collapsed to four-wide nodes (same hits).
    wide = _tracer(g, build=base.build, split=base.split, width=4)
    out.append(("width 4", wide, k0, SPLAT_T_MIN))
    if trainer.cfg.trace_t_min != SPLAT_T_MIN:
        out.append((f"width 4 T_min {trainer.cfg.trace_t_min:g}", wide, k0, trainer.cfg.trace_t_min))
    for g_split in splits:
        tr = _tracer(g, build="sah_split", split=g_split)
        out.append((f"split {g_split}", tr, k0, SPLAT_T_MIN))
        tt = trainer.cfg.trace_t_min  # and with the stage-2 config's stopping threshold
        if tt != SPLAT_T_MIN:
            out.append((f"split {g_split} T_min {tt:g}", tr, k0, tt))
    return out


def step_times(trainer: Stage2Trainer, device, combos, iters: int) -> list[dict]:
    """Wall ms of whole stage-2 iterations (Stage2Trainer.step, synchronised) with the tracer's
    k, stopping transmittance, tree, launch schedule, ray order, split grid and node width set per
    combo (k, t_min, build, schedule, order, split, width; None: the config's); 3 warm-up steps each."""
    base = trainer.cfg
    rows = []
    try:
        for k, tt, build, sched, order, split, width in combos:
            split = base.trace_split if split is None else split
            width = base.trace_width if width is None else width
            trainer.cfg = dataclasses.replace(
                base,
                trace_k=k,
                trace_t_min=tt,
                trace_build=build,
                trace_schedule=sched,
                trace_order=order,
                trace_split=split,
                trace_width=width,
            )
            trainer._make_tracer()

            def run():
                for _ in range(iters):
                    trainer.step()

            for _ in range(3):
                trainer.step()
            t = time_fn(run, device, warmup=0, repeat=1)
            row = {"trace_k": k, "trace_t_min": tt, "trace_build": build, "trace_schedule": sched}
            row["trace_order"] = order
            if build == "sah_split":
                row["trace_split"] = split
            row["trace_width"] = width
            row["step_ms"] = t["median_ms"] / iters
            rows.append({**row, "iters": iters})
            print(
                f"  step, k {k}, T_min {tt:g}, {build} (split {split}, width {width}), {sched}, {order}: "
                f"{row['step_ms']:.1f} ms per it",
                flush=True,
            )
    finally:
        trainer.cfg = base
        trainer._make_tracer()
    return rows


def splat_stats(g: Gaussians2D) -> dict:
    o = g.opacities.detach().float()
    s = g.scales.detach().float()
    return {
        "splats": int(o.numel()),
        "opacity_p10": _pct(o, 0.1),
        "opacity_p50": _pct(o, 0.5),
        "share_opacity_below_0.1": float((o < 0.1).float().mean()),
        "share_opacity_below_0.5": float((o < 0.5).float().mean()),
        "scale_max_p50": _pct(s.max(-1).values, 0.5),
        "scale_max_p99": _pct(s.max(-1).values, 0.99),
        "aspect_p50": _pct(s.max(-1).values / s.min(-1).values.clamp_min(1e-12), 0.5),
    }


def load_models(ck: dict, overrides: list[str], device, gt_splats: bool):
    """(config, train data, stage-1 env, [("trained", splats)] + [("gt_surface", as many splats on
    the scene's GT surface)] if gt_splats) from a checkpoint."""
    stored, _ = drop_unknown(TrainConfig, ck["config"])
    cfg = from_dict(TrainConfig, merge(stored, parse_overrides(overrides)))
    data = load_train_data(cfg.data, device)
    st = ck["state"]
    g = Gaussians2D(**{k[2:]: v.to(device) for k, v in st.items() if k.startswith("g.")})
    env = LearnedEnv(st["env.raw"].to(device))
    models = [("trained", g)]
    if gt_splats:
        from irgspp.data.gt_mesh import load_gt_mesh

        mesh = load_gt_mesh(cfg.data.path).to(device)
        met = None if cfg.stage1.use_metallic else float(g.metallic_logits.flatten()[0])
        gg = mesh.surface_splats(
            g.means.shape[0],
            cfg.stage1.sh_degree,
            generator=torch.Generator().manual_seed(0),
            metallic_logit=met,
        )
        models.append(("gt_surface", gg.to(device)))
    return cfg, data, env, models


def main(argv: list[str] | None = None) -> int:
    ap = parser(__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True, help="run folder (its latest stage-1 checkpoint) or a checkpoint")
    ap.add_argument("--scene", default=None, help="scene folder (default: the run's data.path)")
    ap.add_argument("--iters", type=int, default=3, help="stage-2 iterations whose rays are recorded")
    ap.add_argument("--t-trans", type=float, nargs="*", default=[1e-3, 1e-2, 3e-2])
    ap.add_argument("--k", type=int, nargs="*", default=[8, 32, 64])
    ap.add_argument("--min-opacity", type=float, nargs="*", default=[0.05, 0.2])
    ap.add_argument("--gt-splats", action="store_true", help="also splats on the GT surface, same count")
    ap.add_argument(
        "--splits",
        type=int,
        nargs="*",
        default=[2, 3, 4, 5],
        help='"sah_split" trees with these grids (same results; stage 2 builds 3)',
    )
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument(
        "--walk-rays", type=int, default=300, help="rays re-walked in numpy for node counts (0: none)"
    )
    ap.add_argument(
        "--step-iters",
        type=int,
        default=0,
        help="also time N whole stage-2 iterations per (k, T_min) in --step-combos (0: not)",
    )
    ap.add_argument(
        "--step-combos",
        nargs="*",
        default=[
            "16:1e-4",
            "16:1e-2",
            "16:1e-2:sah:persistent",
            "16:1e-4:sah_split",
            "16:1e-2:sah_split",
            "16:1e-2:sah_split:persistent",
            "32:1e-2:sah_split:persistent",
            "16:1e-2:sah_split:grid:coherent",
            "16:1e-2:sah_split:persistent:coherent",
            "16:1e-2:sah_split:grid:pixels:4",
            "16:1e-2:sah_split:grid:pixels:5",
            "16:1e-2:sah_split:grid:pixels::4",
        ],
        help="k:T_min[:build[:schedule[:order[:split[:width]]]]] for --step-iters (build: the stage-2 tree, "
        "default sah; schedule: the CUDA launch, default grid; order: stage2.trace_order, default pixels; "
        "split: stage2.trace_split of a sah_split tree, width: stage2.trace_width; empty or left out: the "
        "config's)",
    )
    ap.add_argument("overrides", nargs="*", help="key=value config overrides (stage2.*)")
    a = ap.parse_args(argv)
    dev = torch.device(a.device)
    ck = _checkpoint(a.run)
    overrides = list(a.overrides) + ([f"data.path={a.scene}"] if a.scene else [])
    cfg, data, env, models = load_models(ck, overrides, dev, a.gt_splats)
    results = []
    for label, model in models:
        torch.manual_seed(0)
        trainer = Stage2Trainer(cfg.stage2, data, model, env, float(ck["extent"]), seed=cfg.seed)
        calls = record_rays(trainer, a.iters)
        stats = splat_stats(trainer.g)
        n_rays = sum(c["o"].shape[0] for c in calls) / max(len(calls), 1)
        print(f"{label}: {stats['splats']} splats, {n_rays:.0f} rays per iteration ({len(calls)} calls)")
        variants = variants_for(trainer, a.t_trans, a.k, a.min_opacity, a.splits)
        rows = measure(trainer.tracer, calls, dev, variants, a.repeat, a.walk_rays)
        for r in rows:
            r["model"] = label
            r["rays_per_iteration"] = n_rays
        steps = []
        if a.step_iters > 0:
            combos = []
            for c in a.step_combos:
                f = c.split(":") + ["sah", "grid", "pixels", "", ""][len(c.split(":")) - 2 :]
                split, width = (int(x) if x else None for x in f[5:7])
                combos.append((int(f[0]), float(f[1]), f[2], f[3], f[4], split, width))
            steps = step_times(trainer, dev, combos, a.step_iters)
        results.append({"model": label, "splat_stats": stats, "rows": rows, "steps": steps})
    rows = [
        {"model": r["model"], **{k: v for k, v in r.items() if k != "model"}}
        for x in results
        for r in x["rows"]
    ]
    write_results(
        a.out,
        "stage2_trace_cost",
        dev,
        rows,
        checkpoint=ck["path"],
        scene=cfg.data.path,
        iters=a.iters,
        splat_stats={x["model"]: x["splat_stats"] for x in results},
        step_times={x["model"]: x["steps"] for x in results},
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
