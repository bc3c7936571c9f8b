"""The mesh tracer's trace kernel alone, for Nsight Compute: 1M-triangle bumpy torus, incoherent rays.

Builds the same mesh and secondary rays as bench_mesh.py (1M triangles, 4M rays), then launches
the closest-hit query once per tree / width named by --variants, so that
``ncu -k regex:trace_ python benchmarks/profile_mesh_kernel.py`` profiles exactly those
launches (one each, after one of the base tracer for the rays; the persistent schedule's kernel is
trace_lanes_kernel). Also prints each variant's median time outside the profiler.

  python benchmarks/profile_mesh_kernel.py --variants sah-2,sah-4 --repeat 10
"""

from __future__ import annotations

import argparse
import math
import os
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))

from bench_mesh import secondary_rays, torus_with  # noqa: E402
from common import time_fn  # noqa: E402

from irgspp._native import native_op  # noqa: E402
from irgspp.camera import Camera  # noqa: E402
from irgspp.tracing import MeshTracer  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tris", type=int, default=1_000_000)
    p.add_argument("--rays", type=int, default=4_000_000)
    p.add_argument(
        "--variants",
        default="sah-2,sah-4",
        help="build-width pairs, comma-separated; suffix -p: persistent schedule, -pb: with batched starts",
    )
    p.add_argument("--device", default="cuda", help="cuda, or cpu to check the script on small sizes")
    p.add_argument("--repeat", type=int, default=0, help="also time each variant (median of N) outside ncu")
    p.add_argument("--any", action="store_true", help="with --repeat: also time the any-hit query")
    p.add_argument(
        "--primary",
        action="store_true",
        help="the camera's coherent rays (1024², 1M) instead of the secondary ones",
    )
    args = p.parse_args()
    dev = torch.device(args.device)
    v, f = torus_with(args.tris)
    vd, fd = v.to(dev), f.to(dev)
    res = 1024 if dev.type == "cuda" else 128
    cam = Camera.look_at([0.0, -1.5, 1.1], [0.0, 0.0, 0.0], fov_x=1.0, width=res, height=res)
    o, d = (x.reshape(-1, 3).to(dev).contiguous() for x in cam.generate_rays())
    base = MeshTracer(vd, fd, backend=dev.type)
    so, sd = secondary_rays(o, d, base.intersect(o, d), args.rays, seed=f.shape[0])
    if args.primary:
        so, sd = o, d
    del base
    isect = native_op("meshbvh_intersect", dev)
    occl = native_op("meshbvh_occluded", dev)
    inf = torch.full((1,), math.inf, device=dev)
    zero = torch.zeros(1, device=dev)
    for var in args.variants.split(","):
        build, width, *rest = var.split("-")
        sched = {"p": 1, "pb": 2}.get(rest[0], 0) if rest else 0
        tr = MeshTracer(vd, fd, backend=dev.type, build=build, width=int(width))
        nodes, tris = tr.query_arrays()
        fn = lambda n=nodes, t=tris, s=sched: isect(n, t, so, sd, zero, inf, s)  # noqa: E731
        out = fn()
        if dev.type == "cuda":
            torch.cuda.synchronize()
        hit = float((out[1] >= 0).float().mean())
        line = f"{var}: {f.shape[0]} tris, {so.shape[0]} rays, hit fraction {hit:.3f}"
        if args.repeat:
            tm = time_fn(fn, dev, warmup=2, repeat=args.repeat)
            line += f", {tm['median_ms']:.3f} ms = {so.shape[0] / tm['median_ms'] / 1e3:.0f} M rays/s"
            if args.any:
                fa = lambda n=nodes, t=tris, s=sched: occl(n, t, so, sd, zero, inf, s)  # noqa: E731
                ta = time_fn(fa, dev, warmup=2, repeat=args.repeat)
                ms_any = ta["median_ms"]
                line += f"; any hit {ms_any:.3f} ms = {so.shape[0] / ms_any / 1e3:.0f} M rays/s"
        print(line, flush=True)
        del tr


if __name__ == "__main__":
    main()
