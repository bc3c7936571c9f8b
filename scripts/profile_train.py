#!/usr/bin/env python3
"""Where a training iteration's time goes: torch.profiler over stage-1 and stage-2 iterations.

Builds the trainers from a config and scene exactly as train.py does (stage 2 starts from the
stage-1 state after the stage-1 iterations run here, so no checkpoint is needed), runs warm-up
iterations, then profiles a few and prints, per stage: wall ms per iteration, kernel launches
(CUDA) or aten ops (CPU) per iteration, the operators with the largest self time (device time on
CUDA, CPU time otherwise), and the dispatched aten ops of one iteration counted per irgspp source
line (where launch overhead comes from), and the host syncs among them (ops that make the host
wait for a GPU: .item()/float() reads, nonzero, tensors built from host data, cross-device
copies; on CUDA also the runtime's synchronise calls). Writes <out>/profile_train.json and a .md
table.

    python scripts/profile_train.py --device cuda --config configs/full_gpu.yaml
    python scripts/profile_train.py --device cpu --config configs/demo_cpu.yaml --warmup 3 --iters 2
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


def _sync(dev) -> None:
    import torch

    if dev.type == "cuda":
        torch.cuda.synchronize(dev)


# Dispatched ops that wait for the device on a GPU (counted on any device from what is dispatched):
# a tensor read on the host (.item(), float(), bool(), int(), .tolist()), nonzero and boolean-mask
# indexing (their output size), and tensors built from host data (torch.tensor(...): a blocking
# copy from pageable host memory; lift_fresh from a line that calls torch.tensor / as_tensor, not
# the scalar of an indexed assignment, which a GPU fills without a copy). Copies between devices
# are counted where source and target differ. On a CPU run, host reads of host-only tensors (a
# CPU generator's draw) count too.
# Syncs inside native ops are invisible to the dispatch-level count; the CUDA runtime count
# (cudaStreamSynchronize etc.) includes them and the profiler's own one per timed block.
_NATIVE_SYNC_NOTE = (
    "Not counted above: syncs inside native ops (the exact raster_bin reads M, the number of "
    "tile-splat pairs, to size its lists: once per render with sync_free_binning=false, once per "
    "change of the splat count otherwise; BinCapacity waits for an M only when more than "
    "max_pending renders are unread); the CUDA runtime count includes them, and one sync per timed "
    "block of iterations from the profiler itself."
)
_SYNC_OPS = ("_local_scalar_dense", "nonzero", "masked_select", "unique", "equal")


def _is_sync(func, args, kwargs, line: str = "", on_gpu: bool = False) -> bool:
    """Whether the op makes the host wait for the device. on_gpu: the run is on a GPU, so a
    value-reading op on a CPU tensor (e.g. int() of a CPU generator's draw) waits for nothing; on
    a CPU run every such op counts (it would read a GPU tensor in a GPU run, or not: the tool
    cannot tell)."""
    import torch

    name = func.overloadpacket.__name__
    if name in _SYNC_OPS or name.startswith("unique"):
        first = args[0] if args else None
        return not (on_gpu and isinstance(first, torch.Tensor) and first.device.type == "cpu")
    if name == "lift_fresh":
        return "tensor(" in line
    if name == "index" and len(args) > 1:
        return any(isinstance(i, torch.Tensor) and i.dtype == torch.bool for i in args[1] if i is not None)
    if name == "_to_copy":
        dst = (kwargs or {}).get("device")
        return dst is not None and torch.device(dst) != args[0].device
    if name == "copy_":
        return args[0].device != args[1].device
    return False


def _op_sites(step, top: int, on_gpu: bool = False) -> tuple[int, list[dict], int, list[dict]]:
    """Aten ops one call of step() dispatches (forward and autograd backward; on a GPU about one
    kernel launch each), counted per innermost irgspp source line; and the host syncs among them
    (_is_sync), per source line."""
    import collections
    import traceback

    from torch.utils._python_dispatch import TorchDispatchMode

    pkg = os.path.join(ROOT, "irgspp") + os.sep

    class _Count(TorchDispatchMode):
        def __init__(self):
            super().__init__()
            self.sites: collections.Counter = collections.Counter()
            self.syncs: collections.Counter = collections.Counter()

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            site, line = "(outside irgspp)", ""
            for fr in reversed(traceback.extract_stack(limit=48)):
                if fr.filename.startswith(pkg):
                    site, line = f"{os.path.relpath(fr.filename, ROOT)}:{fr.lineno} {fr.name}", fr.line or ""
                    break
            self.sites[site] += 1
            if _is_sync(func, args, kwargs, line, on_gpu):
                self.syncs[f"{site} ({func.overloadpacket.__name__})"] += 1
            return func(*args, **(kwargs or {}))

    mode = _Count()
    with mode:
        step()
    total = sum(mode.sites.values())
    n_sync = sum(mode.syncs.values())
    return (
        total,
        [{"site": k, "ops": v} for k, v in mode.sites.most_common(top)],
        n_sync,
        [{"site": k, "syncs": v} for k, v in mode.syncs.most_common()],
    )


def _bin_report(tr) -> dict | None:
    """The trainer's BinCapacity counters over warm-up and timed iterations (None: exact binning)."""
    if getattr(tr, "binner", None) is None:
        return None
    tr.binner.flush()
    st = tr.binner.stats()
    print(f"  tile binning: {st}")
    return st


def _profile_stage(name: str, step, dev, warmup: int, iters: int, top: int) -> dict:
    import torch
    from torch.profiler import ProfilerActivity, profile

    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats(dev)
    for _ in range(warmup):
        step()
    _sync(dev)
    t0 = time.perf_counter()
    for _ in range(iters):
        step()
    _sync(dev)
    wall_ms = (time.perf_counter() - t0) * 1e3 / iters
    acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if dev.type == "cuda" else [])
    with profile(activities=acts) as prof:
        for _ in range(iters):
            step()
        _sync(dev)
    events = prof.key_averages()
    on_gpu = dev.type == "cuda"

    def self_us(e) -> float:
        return float(e.self_device_time_total if on_gpu else e.self_cpu_time_total)

    rows = sorted((e for e in events if self_us(e) > 0), key=self_us, reverse=True)
    total_us = sum(self_us(e) for e in rows)
    runtime_syncs = None
    kernel_us = None
    if on_gpu:
        # Device-side events are the kernels and copies: count them per iteration. Their own time
        # is the device's busy time; total_us counts it twice (once in the kernel's event, once in
        # the self device time of the operator that launched it).
        dev_events = [e for e in events if e.device_type == torch.autograd.DeviceType.CUDA]
        launches = sum(e.count for e in dev_events)
        kernel_us = sum(e.self_device_time_total for e in dev_events)
        # Host waits as the CUDA runtime saw them (a blocking copy synchronises the stream too).
        runtime_syncs = sum(
            e.count
            for e in events
            if e.key in ("cudaStreamSynchronize", "cudaDeviceSynchronize", "cudaEventSynchronize")
        )
    else:
        launches = sum(e.count for e in events if e.key.startswith("aten::"))
    table = [
        {
            "op": e.key[:80],
            "calls_per_iter": e.count / iters,
            "self_ms_per_iter": self_us(e) / 1e3 / iters,
            "share": self_us(e) / total_us if total_us else 0.0,
        }
        for e in rows[:top]
    ]
    n_ops, sites, n_sync, sync_sites = _op_sites(step, top, on_gpu)
    res = {
        "stage": name,
        "dispatched_ops_per_iter": n_ops,
        "op_sites": sites,
        "host_syncs_per_iter": n_sync,
        "sync_sites": sync_sites,
        "wall_ms_per_iter": wall_ms,
        "self_ms_per_iter": total_us / 1e3 / iters,
        "launches_per_iter" if on_gpu else "aten_ops_per_iter": launches / iters,
        "top": table,
    }
    if runtime_syncs is not None:
        res["cuda_runtime_syncs_per_iter"] = runtime_syncs / iters
    if kernel_us is not None:
        res["kernel_ms_per_iter"] = kernel_us / 1e3 / iters
    if on_gpu:
        # Over this stage's warm-up and timed iterations (what training at this state needs).
        res["peak_allocated_mb"] = torch.cuda.max_memory_allocated(dev) / 2**20
        res["peak_reserved_mb"] = torch.cuda.max_memory_reserved(dev) / 2**20
    busy = (
        f"{kernel_us / 1e3 / iters:.2f} ms of kernels"
        if kernel_us is not None
        else f"{total_us / 1e3 / iters:.2f} ms self (CPU)"
    )
    print(
        f"\n== {name}: {wall_ms:.2f} ms/iteration wall, {busy}, {launches / iters:.0f} "
        f"{'kernels' if on_gpu else 'aten ops'} per iteration"
    )
    for r in table:
        ms, pct, calls = r["self_ms_per_iter"], 100 * r["share"], r["calls_per_iter"]
        print(f"  {ms:8.3f} ms {pct:5.1f}%  x{calls:7.1f}  {r['op']}")
    print(f"  {n_ops} dispatched aten ops per iteration; by source line:")
    for r in sites:
        print(f"  {r['ops']:6d}  {r['site']}")
    rt = f"; the CUDA runtime saw {runtime_syncs / iters:.1f}" if runtime_syncs is not None else ""
    print(f"  {n_sync} host syncs per iteration (ops that wait for a GPU{rt}):")
    for r in sync_sites:
        print(f"  {r['syncs']:6d}  {r['site']}")
    print(f"  {_NATIVE_SYNC_NOTE}")
    if on_gpu:
        print(
            f"  peak GPU memory: {res['peak_allocated_mb']:.0f} MB allocated, "
            f"{res['peak_reserved_mb']:.0f} MB reserved"
        )
    return res


def _gt_surface_state(tr1, cfg, n: int, at_iteration: int | None) -> None:
    """Replace the trainer's splats by n splats on the GT surface (--splats-from-gt)."""
    import torch

    from irgspp.data.gt_mesh import load_gt_mesh

    mesh = load_gt_mesh(cfg.data.path)
    met = None if cfg.stage1.use_metallic else tr1.g.metallic_logits.flatten()[0].item()
    g = mesh.surface_splats(
        n, cfg.stage1.sh_degree, generator=torch.Generator().manual_seed(cfg.seed), metallic_logit=met
    )
    dev = tr1.dev
    tr1.g = g.to(dev)
    tr1._make_optimizer()
    tr1._reset_stats()
    tr1.iteration = cfg.stage1.densify_until if at_iteration is None else at_iteration


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default=os.path.join(ROOT, "configs", "demo_cpu.yaml"))
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--scene", default=None, help="scene folder (default: the config's data.path)")
    ap.add_argument(
        "--stage1-iters",
        type=int,
        default=300,
        help="stage-1 iterations before profiling (splat count and schedule as in training)",
    )
    ap.add_argument(
        "--splats-from-gt",
        type=int,
        default=0,
        metavar="N",
        help="instead of a short stage-1 run: N splats placed on the scene's GT mesh (a make_scene.py "
        "scene: gt.json, meshes/, textures/), tangent to it with its albedo / roughness / metallic, "
        "scale sqrt(area / N) / 2, opacity 0.9, and the schedule at --at-iteration (default: "
        "stage1.densify_until: every loss term on, full SH degree, no more densification), i.e. "
        "a late-training state of a realistic size without training to it (timing only; a "
        "surface shell without the semi-transparent interior splats of a trained state, so its "
        "stage-2 tracing cost is a lower bound)",
    )
    ap.add_argument("--at-iteration", type=int, default=None, help="stage-1 iteration of --splats-from-gt")
    ap.add_argument(
        "--checkpoint",
        default=None,
        help="instead of a short stage-1 run: a trained stage-1 state (a stage1_*.pt file, or a run "
        "folder's latest one) with its splats, optimizer and schedule iteration; --config and "
        "--scene should be the run's (stage 2's tracing cost depends on the trained splats: "
        "benchmarks/stage2_trace_cost.py)",
    )
    ap.add_argument("--stages", default="12", choices=["1", "2", "12"], help="which stages to profile")
    ap.add_argument(
        "--warmup",
        type=int,
        default=None,
        help="iterations before timing (default: 3 per training view, at most 300, so that every "
        "view has been rendered once and per-camera caches are warm, as in a long run)",
    )
    ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--top", type=int, default=25)
    ap.add_argument("--out", default=os.path.join(ROOT, "out", "profile"))
    ap.add_argument("overrides", nargs="*", help="key=value config overrides")
    a = ap.parse_args(argv)
    os.makedirs(a.out, exist_ok=True)  # before the profiling, so a bad --out fails at once

    import torch

    from irgspp.config import load_config, to_dict
    from irgspp.gaussians import Gaussians2D
    from irgspp.train.common import LearnedEnv, load_train_data
    from irgspp.train.config import TrainConfig
    from irgspp.train.stage1 import Stage1Trainer
    from irgspp.train.stage2 import Stage2Trainer

    if (a.warmup is not None and a.warmup < 0) or a.iters < 1 or a.stage1_iters < 0 or a.splats_from_gt < 0:
        raise SystemExit(
            "--warmup >= 0, --iters >= 1, --stage1-iters >= 0 and --splats-from-gt >= 0 are required"
        )
    if a.checkpoint and a.splats_from_gt > 0:
        raise SystemExit("--checkpoint and --splats-from-gt are exclusive")
    dev = torch.device(a.device)
    overrides = list(a.overrides) + ([f"data.path={a.scene}"] if a.scene else [])
    cfg = load_config(TrainConfig, a.config, overrides)
    torch.manual_seed(cfg.seed)
    data = load_train_data(cfg.data, dev)
    if a.warmup is None:
        a.warmup = min(300, 3 * len(data.train_cams))
    tr1 = Stage1Trainer(cfg.stage1, data, seed=cfg.seed)
    if a.checkpoint:
        from irgspp.train.checkpoint import load_checkpoint, resolve_checkpoint

        try:
            path = resolve_checkpoint(a.checkpoint, ("stage1",))
        except FileNotFoundError as e:
            raise SystemExit(str(e)) from None
        ck = load_checkpoint(path)
        if ck.get("stage") != "stage1":
            raise SystemExit(f"{path}: a stage-1 checkpoint is needed, got {ck.get('stage')!r}")
        tr1.load_state_dict(ck)
        print(f"stage 1: {tr1.g.num} splats from {path}, schedule at iteration {tr1.iteration}")
    if a.splats_from_gt > 0:
        _gt_surface_state(tr1, cfg, a.splats_from_gt, a.at_iteration)
        print(f"stage 1: {tr1.g.num} splats on the GT surface, schedule at iteration {tr1.iteration}")
    t0 = time.perf_counter()
    for _ in range(a.stage1_iters):
        tr1.step()
    _sync(dev)
    print(f"stage 1: {a.stage1_iters} iterations in {time.perf_counter() - t0:.1f} s, {tr1.g.num} splats")
    results = {
        "config": os.path.relpath(a.config, ROOT),
        "overrides": overrides,
        "device": str(dev),
        "splats": tr1.g.num,
        "stage1_iterations_before": a.stage1_iters,
        "splats_from_gt": a.splats_from_gt,
        "checkpoint": a.checkpoint,
        "stage1_iteration_profiled": tr1.iteration,
    }
    if dev.type == "cuda":
        results["card"] = torch.cuda.get_device_name(dev)
    if "1" in a.stages:
        results["stage1"] = _profile_stage("stage 1", tr1.step, dev, a.warmup, a.iters, a.top)
        results["stage1"]["binning"] = _bin_report(tr1)
    if "2" in a.stages:
        # Stage 2 from the stage-1 state, built as train.py builds it from a checkpoint.
        st = {k: v.detach().clone() for k, v in tr1.state_dict()["state"].items() if torch.is_tensor(v)}
        g = Gaussians2D(**{k[2:]: v.to(dev) for k, v in st.items() if k.startswith("g.")})
        env1 = LearnedEnv(st["env.raw"].to(dev))
        tr2 = Stage2Trainer(cfg.stage2, data, g, env1, tr1.extent, seed=cfg.seed)
        results["stage2"] = _profile_stage("stage 2", tr2.step, dev, a.warmup, a.iters, a.top)
        results["stage2"]["binning"] = _bin_report(tr2)
    results["resolved_config"] = {"stage1": to_dict(cfg.stage1), "stage2": to_dict(cfg.stage2)}

    with open(os.path.join(a.out, "profile_train.json"), "w") as f:
        json.dump(results, f, indent=1)
    with open(os.path.join(a.out, "profile_train.md"), "w") as f:
        f.write(f"# Training iteration profile ({results.get('card', dev)})\n\n")
        f.write(f"`{' '.join(sys.argv)}`; {results['splats']} splats\n")
        for key in ("stage1", "stage2"):
            if key not in results:
                continue
            r = results[key]
            f.write(f"\n## {r['stage']}: {r['wall_ms_per_iter']:.2f} ms per iteration (wall)\n\n")
            if "peak_allocated_mb" in r:
                f.write(
                    f"Peak GPU memory: {r['peak_allocated_mb']:.0f} MB allocated, "
                    f"{r['peak_reserved_mb']:.0f} MB reserved.\n\n"
                )
            if "kernel_ms_per_iter" in r:
                f.write(
                    f"Kernels: {r['kernel_ms_per_iter']:.2f} ms of device time per iteration "
                    f"({r['launches_per_iter']:.0f} launches). In the table an operator's row repeats its "
                    "kernels' time; shares are of the rows' sum.\n\n"
                )
            f.write("| self ms / iteration | share | calls / iteration | operator |\n|---|---|---|---|\n")
            for row in r["top"]:
                f.write(
                    f"| {row['self_ms_per_iter']:.3f} | {100 * row['share']:.1f}% | "
                    f"{row['calls_per_iter']:.1f} | `{row['op']}` |\n"
                )
            f.write(
                f"\n{r['dispatched_ops_per_iter']} dispatched aten ops per iteration, by source line:\n\n"
            )
            f.write("| ops | source |\n|---|---|\n")
            for row in r["op_sites"]:
                f.write(f"| {row['ops']} | `{row['site']}` |\n")
            f.write(f"\n{r['host_syncs_per_iter']} host syncs per iteration, by source line:\n\n")
            f.write("| syncs | source (op) |\n|---|---|\n")
            for row in r["sync_sites"]:
                f.write(f"| {row['syncs']} | `{row['site']}` |\n")
            f.write(f"\n{_NATIVE_SYNC_NOTE}\n")
    print(f"\nwrote {a.out}/profile_train.{{json,md}}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
