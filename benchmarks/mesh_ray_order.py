"""Does sorting incoherent rays before a mesh query pay on the GPU? (mesh tracer, closest hit)

bench_mesh.py's incoherent rays (cosine-distributed over the hemisphere at random primary hit
points of a 1M-triangle bumpy torus) come shuffled: a warp's 32 rays start anywhere and point
anywhere. This script traces the same rays in other orders and reports, per order and schedule,
the trace time alone (the rays already permuted) and the whole query with the reordering
(sort key, sort, gather of the rays, trace, scatter of the hits back), all timed on the device:

- ``given``: the shuffled order (bench_mesh's rows);
- ``pixel``: by the primary pixel each ray leaves from (a renderer's natural layout);
- ``octant-morton``: ``irgspp.tracing.rayorder.coherent_order`` (direction octant, then the
  origin's 30-bit Morton code);
- ``morton``: the origin's Morton code alone;
- ``origin-dir``: a 30-bit Morton code of the 6-D point (origin, direction), 5 bits per axis
  (after Meister et al. 2020, "On Ray Reordering Techniques for Faster GPU Ray Tracing");
- ``two-point``: a 6-D code of the origin and of a point a fixed distance along the ray
  (a quarter of the mesh's bounding-box diagonal), 5 bits per axis (ibid.);
- ``native``: ``MeshTracer.intersect(..., sort_rays=True)``: the op ``meshbvh_ray_order`` (octant
  and a 27-bit origin Morton code as one int32 key per ray in one kernel, then a stable radix
  sort) and the trace reading each ray through the permutation (no gather, no scatter).

Every order's hits, scattered back, must equal the given order's bit for bit (checked). The keys
and the sort here are torch ops (argsort of int64 keys), so ``query_ms`` is an upper bound on what
a fused key kernel and a 32-bit radix sort would cost.

  python benchmarks/mesh_ray_order.py --out benchmarks/results/mesh_ray_order.json   (GPU, ~1 min)
  python benchmarks/mesh_ray_order.py --quick --device cpu                            (seconds)
"""

from __future__ import annotations

import math
import os
import sys

import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from bench_mesh import secondary_rays, torus_with  # noqa: E402
from common import parser, time_fn, write_results  # noqa: E402

from irgspp._native import has_native, native_op  # noqa: E402
from irgspp.camera import Camera  # noqa: E402
from irgspp.tracing import MeshTracer  # noqa: E402
from irgspp.tracing.mesh import SCHEDULES  # noqa: E402
from irgspp.tracing.rayorder import coherent_order, morton3  # noqa: E402

_BITS6 = 5  # bits per axis of the 6-D keys (30 bits in all)


def _cells(x, lo, hi, bits: int):
    ext = (hi - lo).clamp(min=torch.finfo(torch.float32).tiny)
    return ((x - lo) / ext * (1 << bits)).clamp(0, (1 << bits) - 1).to(torch.int64)


def morton6(a, b, lo_a, hi_a, lo_b, hi_b, bits: int = _BITS6):
    """A 6-D Morton code (int64 [R]) of the point pairs a, b [R,3], each axis quantised to 2^bits
    cells of its box; bit i of axis k goes to bit 6i + k (a's axes first)."""
    cells = torch.cat([_cells(a, lo_a, hi_a, bits), _cells(b, lo_b, hi_b, bits)], 1)  # [R,6]
    key = torch.zeros(a.shape[0], dtype=torch.int64, device=a.device)
    for i in range(bits):
        for k in range(6):
            key |= ((cells[:, k] >> i) & 1) << (6 * i + k)
    return key


def order_fn(kind: str, o, d, pixel, diag: float):
    """The permutation of the rays (o, d) for order ``kind`` (a function of the rays alone, so its
    cost can be timed with the trace)."""
    if kind == "given":
        return None
    if kind == "pixel":
        return lambda: torch.sort(pixel, stable=True).indices
    if kind == "octant-morton":
        return lambda: coherent_order(o, d)
    if kind == "morton":
        return lambda: torch.sort(morton3(o), stable=True).indices
    one = torch.ones(3, device=o.device)
    if kind == "origin-dir":
        return lambda: torch.sort(morton6(o, d, o.amin(0), o.amax(0), -one, one), stable=True).indices
    if kind == "two-point":

        def two_point():
            e = o + (0.25 * diag) * d
            lo, hi = torch.minimum(o.amin(0), e.amin(0)), torch.maximum(o.amax(0), e.amax(0))
            return torch.sort(morton6(o, e, lo, hi, lo, hi), stable=True).indices

        return two_point
    raise ValueError(kind)


ORDERS = ("given", "pixel", "octant-morton", "morton", "origin-dir", "two-point", "native")


def trace_orders(tracer: MeshTracer, o, d, pixel, dev, repeat: int, schedules, label: dict) -> list[dict]:
    """Rows of trace / query times for every order x schedule on tracer's closest-hit op."""
    nodes, tris = tracer.query_arrays()
    isect = native_op("meshbvh_intersect", dev)
    inf = torch.full((1,), math.inf, device=dev)
    zero = torch.zeros(1, device=dev)
    diag = float((tracer.vertices.amax(0) - tracer.vertices.amin(0)).norm())
    ref = isect(nodes, tris, o, d, zero, inf, 0)
    rows = []
    if has_native("meshbvh_ray_order", dev):
        rows += _native_rows(tracer, o, d, dev, repeat, schedules, label, ref)
    for kind in ORDERS[:-1]:
        make = order_fn(kind, o, d, pixel, diag)
        perm = None if make is None else make()
        po, pd = (o, d) if perm is None else (o[perm].contiguous(), d[perm].contiguous())
        t_order = 0.0 if make is None else time_fn(make, dev, warmup=2, repeat=repeat)["median_ms"]
        for sched in schedules:
            code = SCHEDULES[sched]
            res = isect(nodes, tris, po, pd, zero, inf, code)
            if perm is not None:
                back = [torch.empty_like(x) for x in res]
                for b, x in zip(back, res, strict=True):
                    b[perm] = x
                res = back
            same = all(torch.equal(a, b) for a, b in zip(res, ref, strict=True))
            trace = lambda po=po, pd=pd, c=code: isect(nodes, tris, po, pd, zero, inf, c)  # noqa: E731
            t_trace = time_fn(trace, dev, 3, repeat)

            def query(make=make, c=code):
                if make is None:
                    return isect(nodes, tris, o, d, zero, inf, c)
                p = make()
                t, f, bary = isect(nodes, tris, o[p].contiguous(), d[p].contiguous(), zero, inf, c)
                out_t, out_f, out_b = torch.empty_like(t), torch.empty_like(f), torch.empty_like(bary)
                out_t[p], out_f[p], out_b[p] = t, f, bary
                return out_t, out_f, out_b

            t_query = time_fn(query, dev, 3, repeat)
            r = o.shape[0]
            rows.append(
                dict(
                    label,
                    order=kind,
                    schedule=sched,
                    rays_n=r,
                    order_ms=t_order,
                    trace_ms=t_trace["median_ms"],
                    query_ms=t_query["median_ms"],
                    trace_Mrays_s=r / t_trace["median_ms"] / 1e3,
                    query_Mrays_s=r / t_query["median_ms"] / 1e3,
                    same_hits=same,
                )
            )
            print(rows[-1], flush=True)
            if not same:
                raise SystemExit(f"order {kind}, schedule {sched}: hits differ from the given order's")
    return rows


def _native_rows(tracer: MeshTracer, o, d, dev, repeat: int, schedules, label: dict, ref) -> list[dict]:
    """Rows of the native sorted query: meshbvh_ray_order + the trace through its permutation."""
    nodes, tris = tracer.query_arrays()
    isect = native_op("meshbvh_intersect", dev)
    inf = torch.full((1,), math.inf, device=dev)
    zero = torch.zeros(1, device=dev)
    make = lambda: tracer.ray_order(o, d)  # noqa: E731
    perm = make()
    t_order = time_fn(make, dev, warmup=2, repeat=repeat)["median_ms"]
    rows = []
    for sched in schedules:
        code = SCHEDULES[sched]
        res = isect(nodes, tris, o, d, zero, inf, code, perm)
        same = all(torch.equal(a, b) for a, b in zip(res, ref, strict=True))
        trace = lambda c=code: isect(nodes, tris, o, d, zero, inf, c, perm)  # noqa: E731
        query = lambda c=code: isect(nodes, tris, o, d, zero, inf, c, make())  # noqa: E731
        t_trace = time_fn(trace, dev, 3, repeat)["median_ms"]
        t_query = time_fn(query, dev, 3, repeat)["median_ms"]
        r = o.shape[0]
        rows.append(dict(label, order="native", schedule=sched, rays_n=r, order_ms=t_order, trace_ms=t_trace,
                         query_ms=t_query, trace_Mrays_s=r / t_trace / 1e3, query_Mrays_s=r / t_query / 1e3,
                         same_hits=same))  # fmt: skip
        print(rows[-1], flush=True)
        if not same:
            raise SystemExit(f"native order, schedule {sched}: hits differ from the given order's")
    return rows


def main() -> None:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--tris", type=int, default=None, help="torus triangles (default 1M; --quick 20k)")
    p.add_argument("--rays", type=int, default=None, help="secondary rays (default 4M; --quick 50k)")
    args = p.parse_args()
    dev = torch.device(args.device)
    native = "cpu" if dev.type == "cpu" else "cuda"
    quick = args.quick
    n_tris = args.tris or (20_000 if quick else 1_000_000)
    n_rays = args.rays or (50_000 if quick else 4_000_000)
    res = 128 if quick else 1024
    repeat = 3 if quick else 10
    v, f = torus_with(n_tris)
    vd, fd = v.to(dev), f.to(dev)
    cam = Camera.look_at([0.0, -1.5, 1.1], [0.0, 0.0, 0.0], fov_x=1.0, width=res, height=res)
    tr = MeshTracer(vd, fd, backend=native, build="sah")
    o, d = (x.reshape(-1, 3).to(dev).contiguous() for x in cam.generate_rays())
    so, sd, pixel = secondary_rays(o, d, tr.intersect(o, d), n_rays, seed=f.shape[0], return_pixel=True)
    rows = []
    for width in (2, 4):
        t = tr if width == 2 else MeshTracer(vd, fd, backend=native, build="sah", width=4)
        scheds = ("grid", "persistent-batch") if native == "cuda" else ("grid",)
        rows += trace_orders(t, so, sd, pixel, dev, repeat, scheds, dict(tris=f.shape[0], width=width))
    write_results(args.out, "mesh_ray_order", dev, rows)


if __name__ == "__main__":
    main()
