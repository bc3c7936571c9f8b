"""Where a 16-spp relighting frame's time goes, on bench_relight.py's scene (GPU).

- G-buffer: ``gbuffer_from_gaussians`` with the rasterizer's area-weighted low-pass (the default)
  and with 2DGS's ``max``, each with its kernels' self times;
- shading: the fused kernel on the scene's mesh, and with no mesh (every sample a miss: sampling,
  MIS weights and env lookups without any traversal);
- tracing alone: the fused kernel's own sample rays (the same directions, drawn by the torch MIS
  estimator with the kernel's RNG stream; samples the kernel skips get an empty t range) traced by
  the mesh tracer's closest-hit op on the kernel's tree, laid out as the kernel runs them (8x8
  pixel tiles, two warps of 8x4 pixels each, a warp's 32 pixels taking sample s together), with
  the grid and the batched-lanes schedules, and in ``coherent_order`` (direction octant, origin
  Morton code, empty rays last).

The G-buffer's profile and the traversal share say which stage to work on; every row is one
device call's numbers.

  python benchmarks/relight_breakdown.py --out benchmarks/results/relight_breakdown.json   (GPU)
  python benchmarks/relight_breakdown.py --quick --device cpu                              (CPU smoke)
"""

from __future__ import annotations

import inspect
import math
import os
import sys

import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from bench_raster import _kernel_profile  # noqa: E402
from bench_relight import SPP_CONFIGS, build_scene, sync  # noqa: E402
from common import parser, time_fn, write_results  # noqa: E402
from relight_helpers import look_camera, sky_sun_env  # noqa: E402

from irgspp import raster  # noqa: E402
from irgspp._native import native_op  # noqa: E402
from irgspp.constants import MIN_COS  # noqa: E402
from irgspp.render.relight import (  # noqa: E402
    RAY_OFFSET_REL,
    RelightEnv,
    gbuffer_from_gaussians,
    shade_gbuffer,
)
from irgspp.shading.mis import mis_samples  # noqa: E402
from irgspp.tracing.mesh import SCHEDULES  # noqa: E402
from irgspp.tracing.rayorder import coherent_order  # noqa: E402

_TILE, _WARP_ROWS = 8, 4  # csrc/relight/relight_cuda.cu: 8x8 blocks, a warp = 4 rows of 8 pixels


def kernel_rays(gb, mesh, env, counts, seed: int):
    """The fused kernel's sample rays [H*W*S] (origins, dirs, tmax) in its launch order, tmax -1
    where the kernel traces nothing (background, n.wo < MIN_COS, zero-weight samples)."""
    h, w = gb.shape
    dev = gb.device
    s_n = sum(counts)
    nrm = torch.nn.functional.normalize(gb.normal.reshape(-1, 3).float(), dim=-1)
    wo = gb.wo.reshape(-1, 3).float()

    def light(dirs):  # the directions are all that is wanted: black light, visibility 1
        return torch.zeros_like(dirs), torch.ones(dirs.shape[:-1], device=dirs.device)

    args = (gb.normal.reshape(-1, 3).float(), wo, gb.albedo.reshape(-1, 3).float(),
            gb.roughness.reshape(-1).float(), gb.metallic.reshape(-1).float())  # fmt: skip
    smp = mis_samples(*args, light, counts, seed, light_sampler=env.sampler)
    dirs = smp["dir"].float()  # [P,S,3]
    active = gb.mask.reshape(-1, 1) & ((nrm * wo).sum(-1, keepdim=True) >= MIN_COS) & (smp["weight"] > 0)
    off = RAY_OFFSET_REL * mesh.diagonal()  # shade_gbuffer's default ray offset
    origin = (gb.position.reshape(-1, 3).float() + nrm * off)[:, None, :].expand(-1, s_n, -1)
    tmax = torch.where(active, math.inf, -1.0)
    # Launch order: tile (row-major), warp within the tile, sample, lane.
    y, x = torch.meshgrid(torch.arange(h, device=dev), torch.arange(w, device=dev), indexing="ij")
    tiles_x = (w + _TILE - 1) // _TILE
    tile = (y // _TILE) * tiles_x + x // _TILE
    warp = (y % _TILE) // _WARP_ROWS
    lane = (y % _WARP_ROWS) * _TILE + x % _TILE
    pix_key = ((tile * 2 + warp) * (s_n * 32)).reshape(-1, 1) + lane.reshape(-1, 1)
    key = pix_key + torch.arange(s_n, device=dev)[None, :] * 32
    order = torch.argsort(key.reshape(-1))
    o = origin.reshape(-1, 3)[order].contiguous()
    d = dirs.reshape(-1, 3)[order].contiguous()
    return o, d, tmax.reshape(-1)[order].contiguous()


def main() -> None:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--res", type=int, default=None, help="image size (default 800; --quick: 96)")
    p.add_argument(
        "--shade-only",
        action="store_true",
        help="only two 16-spp shading calls (for a profiler: ncu -k regex:relight_kernel --launch-skip 1)",
    )
    p.add_argument(
        "--shade-ab",
        action="store_true",
        help="only the shading rows (16 / 32 spp, with and without light samples, with and without the "
        "mesh), for an A/B of two builds in one call",
    )
    p.add_argument("--label", default="", help="a tag for the rows (e.g. the build)")
    p.add_argument(
        "--no-variants",
        action="store_true",
        help="--shade-ab without the kernel-variant rows (for a reference build that lacks them)",
    )
    args = p.parse_args()
    dev = torch.device(args.device)
    quick = args.quick
    res = args.res or (96 if quick else 800)
    subdiv, n_splats, cells = (5, 20_000, 8) if quick else (8, 350_000, 64)
    rep = 2 if quick else 10
    mesh, gs = build_scene(dev, subdiv, n_splats, cells)
    mesh.native_arrays()
    env = RelightEnv(sky_sun_env(32 if quick else 256, sun=1e3).to(dev))
    cam = look_camera(res, res, eye=(2.6, -2.9, 1.5), target=(0.0, 0.0, -0.2), fov_deg=45.0).to(dev)
    sync(dev)
    if args.shade_only:
        gb = gbuffer_from_gaussians(gs, cam)
        for _ in range(2):
            shade_gbuffer(gb, mesh, env, SPP_CONFIGS[16], seed=0)
        sync(dev)
        return
    rows: list[dict] = []

    def row(stage: str, variant: str, ms: float, **kw):
        rows.append(dict(stage=stage, variant=variant, ms=ms, label=args.label, **kw))
        print(rows[-1], flush=True)

    if args.shade_ab:
        gb = gbuffer_from_gaussians(gs, cam)
        for counts in ((8, 4, 4), (12, 4, 0), (16, 8, 8)):
            for m, tag in ((mesh, "mesh"), (None, "no mesh")):
                fn = lambda c=counts, m=m: shade_gbuffer(gb, m, env, c, seed=0)  # noqa: E731
                t = time_fn(fn, dev, 2, rep)["median_ms"]
                row("shade", f"{'/'.join(map(str, counts))} {tag}", t)
        # The kernel variants, where this build has them: the two-pass schedule, and the fused
        # kernel with its registers left to ptxas (0) or compiled for at least 16 (<= 64
        # registers) or 8 resident blocks per SM.
        variants = []
        if args.no_variants:
            counts_v = ((256, 128, 128),)
        else:
            counts_v = ((8, 4, 4), (16, 8, 8), (256, 128, 128))
        if "schedule" in inspect.signature(shade_gbuffer).parameters and not args.no_variants:
            variants.append(("two-pass", {"schedule": "two-pass"}, None))
        if not args.no_variants:
            variants += [("minblocks0", {}, "0"), ("minblocks16", {}, "16"), ("minblocks8", {}, "8")]
        for counts in counts_v:
            for tag, kw, blocks in variants:
                if blocks is not None:
                    os.environ["IRGSPP_RELIGHT_MINBLOCKS"] = blocks
                try:
                    fn = lambda c=counts, kw=kw: shade_gbuffer(gb, mesh, env, c, seed=0, **kw)  # noqa: E731
                    t = time_fn(fn, dev, 1, rep if sum(counts) < 512 else 2)["median_ms"]
                finally:
                    os.environ.pop("IRGSPP_RELIGHT_MINBLOCKS", None)
                row("shade", f"{'/'.join(map(str, counts))} mesh {tag}", t)
            if sum(counts) == 512:
                fn = lambda c=counts: shade_gbuffer(gb, mesh, env, c, seed=0)  # noqa: E731
                row("shade", "256/128/128 mesh", time_fn(fn, dev, 1, 2)["median_ms"])
        write_results(args.out, "relight_breakdown", dev, rows, resolution=res, shade_ab=True)
        return

    before = raster.get_lowpass()
    try:
        for mode in ("area", "max"):
            raster.set_lowpass(mode)
            fn = lambda: gbuffer_from_gaussians(gs, cam)  # noqa: E731
            t = time_fn(fn, dev, warmup=2, repeat=rep)["median_ms"]
            prof = _kernel_profile(fn, dev, top=8)
            row("gbuffer", f"lowpass={mode}", t,
                profile=[(r["name"][:70], round(r["ms_per_call"], 4)) for r in prof])  # fmt: skip
    finally:
        raster.set_lowpass(before)
    gb = gbuffer_from_gaussians(gs, cam)
    fg = int(gb.mask.sum())
    counts = SPP_CONFIGS[16]
    t_shade = time_fn(lambda: shade_gbuffer(gb, mesh, env, counts, seed=0), dev, 1, rep)["median_ms"]
    row("shade", "mesh", t_shade, fg_pixels=fg)
    t_nomesh = time_fn(lambda: shade_gbuffer(gb, None, env, counts, seed=0), dev, 1, rep)["median_ms"]
    row("shade", "no mesh (no traversal)", t_nomesh, fg_pixels=fg)

    o, d, tmax = kernel_rays(gb, mesh, env, counts, seed=0)
    active = tmax > 0
    n_act = int(active.sum())
    tracer = mesh.tracer("native")
    nodes, tris = tracer.query_arrays()
    isect = native_op("meshbvh_intersect", dev)
    zero = torch.zeros(1, device=dev)
    hits = isect(nodes, tris, o, d, zero, tmax, 0)
    hit_frac = float((hits[1][active] >= 0).float().mean())
    perm = coherent_order(o, d, active)
    so, sd, st = o[perm].contiguous(), d[perm].contiguous(), tmax[perm].contiguous()
    scheds = ("grid", "persistent-batch") if dev.type == "cuda" else ("grid",)
    for order, (ro, rd, rt) in (("kernel", (o, d, tmax)), ("coherent_order", (so, sd, st))):
        for sched in scheds:
            c = SCHEDULES[sched]
            t = time_fn(lambda ro=ro, rd=rd, rt=rt, c=c: isect(nodes, tris, ro, rd, zero, rt, c), dev, 2, rep)
            row("trace only", f"{order}, {sched}", t["median_ms"], rays=n_act, hit_frac=hit_frac,
                Mrays_s=n_act / t["median_ms"] / 1e3)  # fmt: skip
    t_sort = time_fn(lambda: coherent_order(o, d, active), dev, 2, rep)["median_ms"]
    row("trace only", "coherent_order's sort (torch ops)", t_sort, rays=o.shape[0])
    write_results(args.out, "relight_breakdown", dev, rows, resolution=res, fg_pixels=fg, rays_traced=n_act)


if __name__ == "__main__":
    main()
