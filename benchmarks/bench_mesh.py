"""Mesh path benchmark: BVH build, closest-hit / any-hit rays/s, Embree on the same rays, TSDF.

Meshes are closed bumpy tori (tests/_mesh_factories.torus_grid) of 100k, 1M and 5M triangles.
Each size also runs the binned-SAH build (``build="sah"``: topology on the CPU, boxes on the
device) on the same rays; its last row carries both trees' SAH costs. Rows ``*-w4`` trace the
four-wide collapse of either tree (``width=4``), rows ``*-w8q`` the compressed eight-wide one
(``width=8``, irgspp/bvh8q.h); rows ``*-persist`` run the SAH tree's queries with the persistent
schedule (irgspp/bvh_lanes.h) at widths 2 and 4, ``*-persist-batch`` the same with batched ray starts.
Rays: coherent primary rays of a pinhole camera (1024² on the GPU) and incoherent secondary rays
(4M, cosine-distributed over the hemisphere at primary hit points, shuffled). Embree (16 threads
or all cores) traces a subset of the same rays (512² primary, 500k secondary) in the same run.
TSDF: 100 views at 800² of an analytic sphere, torch backend on the benchmark device, 2DGS recipe.

  python benchmarks/bench_mesh.py --out benchmarks/results/bench_mesh.json          (GPU, ~1 min)
  python benchmarks/bench_mesh.py --quick --device cpu                               (seconds)
"""

from __future__ import annotations

import math
import os
import sys
import time

import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from _mesh_factories import orbit_cameras, sphere_depth, torus_grid  # noqa: E402
from common import parser, time_fn, write_results  # noqa: E402

from irgspp._native import native_op  # noqa: E402
from irgspp.camera import Camera  # noqa: E402
from irgspp.mesh import fuse_depth_maps  # noqa: E402
from irgspp.tracing import MeshTracer  # noqa: E402
from irgspp.tracing.mesh import DEFAULT_MAX_LEAF  # noqa: E402


def torus_with(n_tris: int):
    nv = max(8, int(math.sqrt(n_tris / 2 / 2.5)))
    nu = max(8, round(n_tris / 2 / nv))
    return torus_grid(nu, nv)


def secondary_rays(o, d, hits, n: int, seed: int, return_pixel: bool = False):
    """n incoherent rays leaving primary hit points over the cosine-weighted hemisphere (with
    return_pixel, also the index of each ray's primary ray)."""
    ok = hits.face >= 0
    src = ok.nonzero().squeeze(-1)
    p = (o + hits.t[:, None] * d)[ok]
    nrm = hits.normal[ok]
    nrm = torch.where(((nrm * d[ok]).sum(-1, keepdim=True) > 0), -nrm, nrm)  # face the camera
    g = torch.Generator(device=o.device).manual_seed(seed)
    idx = torch.randint(0, p.shape[0], (n,), generator=g, device=o.device)
    p, nrm = p[idx], nrm[idx]
    u1 = torch.rand(n, generator=g, device=o.device)
    u2 = torch.rand(n, generator=g, device=o.device)
    r, phi = torch.sqrt(u1), 2 * math.pi * u2
    a = torch.where(
        nrm[:, :1].abs() < 0.9,
        torch.tensor([1.0, 0, 0], device=o.device),
        torch.tensor([0, 1.0, 0], device=o.device),
    )
    t1 = torch.nn.functional.normalize(torch.linalg.cross(nrm, a), dim=-1)
    t2 = torch.linalg.cross(nrm, t1)
    dirs = (
        (r * torch.cos(phi))[:, None] * t1
        + (r * torch.sin(phi))[:, None] * t2
        + torch.sqrt(1 - u1)[:, None] * nrm
    )
    out = (p + 1e-4 * nrm).contiguous(), torch.nn.functional.normalize(dirs, dim=-1).contiguous()
    return (*out, src[idx]) if return_pixel else out


def trace_rows(label, tracer, o, d, dev, native: bool, repeat: int, schedule: int = 0):
    rows = []
    inf = torch.full((1,), math.inf, device=dev)
    zero = torch.zeros(1, device=dev)
    if native:
        nodes, tris = tracer.query_arrays()
        isect, occl = native_op("meshbvh_intersect", dev), native_op("meshbvh_occluded", dev)
        fns = {
            "closest": lambda: isect(nodes, tris, o, d, zero, inf, schedule),
            "any": lambda: occl(nodes, tris, o, d, zero, inf, schedule),
        }
    else:
        # The raw Embree queries (no MeshHits post-processing), like the raw native ops above.
        fns = {
            "closest": lambda: tracer._embree_run(o, d, zero, inf, occluded=False),
            "any": lambda: tracer._embree_run(o, d, zero, inf, occluded=True),
        }
    hit_frac = float((tracer.intersect(o, d).face >= 0).float().mean())
    for q, fn in fns.items():
        tm = time_fn(fn, dev, warmup=1 if not native else 3, repeat=repeat)
        rows.append(
            dict(
                label,
                query=q,
                rays_n=o.shape[0],
                ms=tm["median_ms"],
                Mrays_s=o.shape[0] / tm["median_ms"] / 1e3,
                hit_frac=hit_frac,
            )
        )
    return rows


def main() -> None:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--sizes", default=None, help="comma-separated triangle counts")
    args = p.parse_args()
    dev = torch.device(args.device)
    native = "cpu" if dev.type == "cpu" else "cuda"
    quick = args.quick
    sizes = (
        [int(s) for s in args.sizes.split(",")]
        if args.sizes
        else ([20_000] if quick else [100_000, 1_000_000, 5_000_000])
    )
    res = 128 if quick else 1024
    n_sec = 50_000 if quick else 4_000_000
    emb_res = 96 if quick else 512
    n_emb = 20_000 if quick else 500_000
    emb_threads = min(16, os.cpu_count() or 1)
    repeat = 3 if quick else 10
    rows: list[dict] = []
    cam = Camera.look_at([0.0, -1.5, 1.1], [0.0, 0.0, 0.0], fov_x=1.0, width=res, height=res)
    cam_e = Camera.look_at([0.0, -1.5, 1.1], [0.0, 0.0, 0.0], fov_x=1.0, width=emb_res, height=emb_res)
    sweep_size = 1_000_000 if 1_000_000 in sizes else sizes[0]
    for F in sizes:
        v, f = torus_with(F)
        F = f.shape[0]
        vd, fd = v.to(dev), f.to(dev)
        build_op = native_op("meshbvh_build", dev)
        v32, f32 = vd.float().contiguous(), fd.int().contiguous()
        bt = time_fn(lambda b=build_op, a=v32, c=f32: b(a, c, DEFAULT_MAX_LEAF), dev, warmup=2, repeat=repeat)
        rows.append(
            dict(
                tris=F,
                backend=native,
                rays="-",
                query="build",
                rays_n=0,
                ms=bt["median_ms"],
                Mrays_s=0.0,
                hit_frac=0.0,
            )
        )
        tr = MeshTracer(vd, fd, backend=native)
        o, d = (x.reshape(-1, 3).to(dev).contiguous() for x in cam.generate_rays())
        so, sd = secondary_rays(o, d, tr.intersect(o, d), n_sec, seed=F)
        base = dict(tris=F, backend=native)
        rows += trace_rows(dict(base, rays="primary"), tr, o, d, dev, True, repeat)
        rows += trace_rows(dict(base, rays="secondary"), tr, so, sd, dev, True, repeat)
        # The binned-SAH topology (CPU threads) + refit on the device, on the same rays; its build
        # time includes the host round trip.
        t0 = time.perf_counter()
        ts = MeshTracer(vd, fd, backend=native, build="sah")
        if dev.type == "cuda":
            torch.cuda.synchronize()
        sah_ms = (time.perf_counter() - t0) * 1e3
        sb = dict(tris=F, backend=f"{native}-sah")
        rows.append(dict(sb, rays="-", query="build", rays_n=0, ms=sah_ms, Mrays_s=0.0, hit_frac=0.0))
        rows += trace_rows(dict(sb, rays="primary"), ts, o, d, dev, True, repeat)
        rows += trace_rows(dict(sb, rays="secondary"), ts, so, sd, dev, True, repeat)
        rows[-1]["sah_cost"] = ts.sah_cost()
        rows[-1]["lbvh_sah_cost"] = tr.sah_cost()
        # The persistent schedule (irgspp/bvh_lanes.h) on the same tree and rays, widths 2 and 4.
        for w in (2, 4):
            tp = ts if w == 2 else MeshTracer(vd, fd, backend=native, build="sah", width=4)
            for sched, tag in ((1, "persist"), (2, "persist-batch")):
                lab = dict(tris=F, backend=f"{native}-sah-" + ("" if w == 2 else "w4-") + tag)
                rows += trace_rows(dict(lab, rays="primary"), tp, o, d, dev, True, repeat, schedule=sched)
                rows += trace_rows(dict(lab, rays="secondary"), tp, so, sd, dev, True, repeat, schedule=sched)
            del tp
        del ts
        # Four-wide (width=4, irgspp/bvh4.h) and compressed eight-wide (width=8, irgspp/bvh8q.h)
        # traversal of both trees, same rays.
        for b, w in (("lbvh", 4), ("sah", 4), ("lbvh", 8), ("sah", 8)):
            t4 = MeshTracer(vd, fd, backend=native, build=b, width=w)
            lab = dict(tris=F, backend=f"{native}-{b}-" + ("w4" if w == 4 else "w8q"))
            rows += trace_rows(dict(lab, rays="primary"), t4, o, d, dev, True, repeat)
            rows += trace_rows(dict(lab, rays="secondary"), t4, so, sd, dev, True, repeat)
            del t4
        if F == sweep_size and not quick:
            for leaf in (1, 2, 8):
                tl = MeshTracer(vd, fd, backend=native, max_leaf=leaf)
                lb = dict(tris=F, backend=f"{native}-leaf{leaf}")
                rows += [r for r in trace_rows(dict(lb, rays="secondary"), tl, so, sd, dev, True, repeat)]
        # Embree on the same machine, same mesh, a subset of the same rays.
        t0 = time.perf_counter()
        te = MeshTracer(v, f, backend="embree", num_threads=emb_threads)
        eb_ms = (time.perf_counter() - t0) * 1e3
        rows.append(
            dict(
                tris=F,
                backend=f"embree{emb_threads}",
                rays="-",
                query="build",
                rays_n=0,
                ms=eb_ms,
                Mrays_s=0.0,
                hit_frac=0.0,
            )
        )
        eo, ed = (x.reshape(-1, 3).contiguous() for x in cam_e.generate_rays())
        eb = dict(tris=F, backend=f"embree{emb_threads}")
        rows += trace_rows(dict(eb, rays="primary"), te, eo, ed, "cpu", False, 3)
        rows += trace_rows(
            dict(eb, rays="secondary"), te, so[:n_emb].cpu(), sd[:n_emb].cpu(), "cpu", False, 3
        )
        del tr, te
    # TSDF: 100 views at 800² (quick: 8 at 128²), 2DGS recipe (voxel = depth_trunc / 512).
    n_views, size = (8, 128) if quick else (100, 800)
    cams = orbit_cameras(n_views, 2.5, size, size)
    depths = [sphere_depth(c, 0.5).to(dev) for c in cams]
    mesh_holder = {}

    def fuse():
        mesh_holder["m"] = fuse_depth_maps(depths, cams, depth_trunc=3.0, voxel_size=0.02 if quick else None)

    tt = time_fn(fuse, dev, warmup=1, repeat=1 if not quick else 1)
    m = mesh_holder["m"]
    tsdf = dict(
        views=n_views,
        size=size,
        depth_trunc=3.0,
        voxel=0.02 if quick else 3.0 / 512,
        ms=tt["median_ms"],
        vertices=int(m.vertices.shape[0]),
        faces=int(m.faces.shape[0]),
    )
    print(f"TSDF {n_views} views at {size}²: {tt['median_ms'] / 1e3:.2f} s, {tsdf['faces']} faces")
    write_results(args.out, "mesh", dev, rows, tsdf=tsdf, embree_threads=emb_threads)


if __name__ == "__main__":
    main()
