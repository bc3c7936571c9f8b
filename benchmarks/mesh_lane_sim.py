"""How busy a warp's lanes are in the mesh tracer's two schedules, from each ray's node visits (CPU).

Re-walks the native binary tree's closest-hit traversal (csrc/include/irgspp/bvh.h: both child
boxes per visit, leaf children tested at once, nearer internal child first) in numpy, vectorised
over rays, and counts each ray's node visits (walk steps). From those counts it models the two
GPU schedules' warp cost in node-visit iterations:

- grid (one thread per ray, 32 consecutive rays a warp): a warp iterates as long as its slowest ray;
- persistent (irgspp/bvh_lanes.h): lane l takes rays l, l + L, l + 2L, ...; a warp of 32 lanes
  iterates as long as its busiest lane's total (a lane starts its next ray in the iteration after
  one ends; a ray that hits nothing at once costs one iteration).

Lane efficiency = node visits / (32 x warp iterations). Divergence inside a visit (leaf tests some
lanes have and others not) and the cost of starting rays are not modelled: this is the part of the
idle lanes that the schedule can remove. Rays: bench_mesh.py's incoherent secondary rays on its
bumpy torus (a random subset), in the benchmark's shuffled order.

  python benchmarks/mesh_lane_sim.py --tris 1000000 --rays 200000 --rays-per-lane 30 --out FILE.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))

from bench_mesh import secondary_rays, torus_with  # noqa: E402

from irgspp.camera import Camera  # noqa: E402
from irgspp.tracing import MeshTracer  # noqa: E402


def _tri_hits(tris: np.ndarray, idx: np.ndarray, o: np.ndarray, d: np.ndarray, tmin, tmax) -> np.ndarray:
    """Möller–Trumbore in float64 of rays o, d [n,3] against triangles tris[idx] -> t (inf: miss)."""
    p0, p1, p2 = tris[idx, 0:3], tris[idx, 4:7], tris[idx, 8:11]
    e1, e2 = p1 - p0, p2 - p0
    pv = np.cross(d, e2)
    det = (e1 * pv).sum(-1)
    ok = np.abs(det) > 1e-20
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    tv = o - p0
    u = (tv * pv).sum(-1) * inv
    qv = np.cross(tv, e1)
    v = (d * qv).sum(-1) * inv
    t = (e2 * qv).sum(-1) * inv
    hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t >= tmin) & (t <= tmax)
    return np.where(hit, t, np.inf)


def node_visits(nodes_i32: np.ndarray, tris_i32: np.ndarray, o: np.ndarray, d: np.ndarray):
    """Node visits of each ray's closest-hit walk of the binary tree (t in [0, inf)), and the
    walk's closest t (inf: miss; float64 Möller–Trumbore, so it checks the walk against the tracer)."""
    nf = nodes_i32.view(np.float32).astype(np.float64).reshape(-1, 16)
    ni = nodes_i32.reshape(-1, 16)
    tris = tris_i32.view(np.float32).astype(np.float64).reshape(-1, 12)
    r = o.shape[0]
    inv = 1.0 / np.where(np.abs(d) < 1e-30, np.copysign(1e-30, d), d)
    node = np.zeros(r, np.int64)
    stack = np.zeros((r, 64), np.int64)
    sp = np.zeros(r, np.int64)
    tbest = np.full(r, np.inf)
    visits = np.zeros(r, np.int64)
    active = np.arange(r)
    while active.size:
        a = active
        visits[a] += 1
        n = nf[node[a]]
        near = np.empty((a.size, 2))
        go = np.zeros((a.size, 2), bool)
        for c, (bx, bz) in enumerate(((0, 8), (4, 10))):
            lo = np.stack([n[:, bx], n[:, bx + 2], n[:, bz]], -1)
            hi = np.stack([n[:, bx + 1], n[:, bx + 3], n[:, bz + 1]], -1)
            t0, t1 = (lo - o[a]) * inv[a], (hi - o[a]) * inv[a]
            tn = np.maximum(np.minimum(t0, t1).max(-1), 0.0)
            tf = np.minimum(np.maximum(t0, t1).min(-1), tbest[a])
            near[:, c] = tn
            go[:, c] = tn <= tf
        refs, counts = ni[node[a], 12:14].astype(np.int64), ni[node[a], 14:16].astype(np.int64)
        for c in range(2):
            leaf = go[:, c] & (counts[:, c] > 0)
            for k in range(int(counts[leaf, c].max()) if leaf.any() else 0):
                sel = leaf & (counts[:, c] > k)
                ia = a[sel]
                th = _tri_hits(tris, refs[sel, c] + k, o[ia], d[ia], 0.0, tbest[ia])
                tbest[ia] = np.minimum(tbest[ia], th)
        goi = go & (counts == 0) & (near <= tbest[a][:, None])
        both = goi[:, 0] & goi[:, 1]
        first_left = near[:, 0] <= near[:, 1]
        nxt = np.where(goi[:, 0] & (~goi[:, 1] | first_left), refs[:, 0], refs[:, 1])
        push = np.where(first_left, refs[:, 1], refs[:, 0])
        ib = a[both]
        stack[ib, sp[ib]] = push[both]
        sp[ib] += 1
        anygo = goi.any(-1)
        node[a[anygo]] = nxt[anygo]
        pop = ~anygo & (sp[a] > 0)
        ip = a[pop]
        sp[ip] -= 1
        node[ip] = stack[ip, sp[ip]]
        done = ~anygo & ~pop
        active = a[~done]
    return visits, tbest


def warp_costs(visits: np.ndarray, lanes: int) -> dict:
    r = visits.size
    w = visits[: r - r % 32].reshape(-1, 32)
    grid_iters = int(w.max(1).sum())
    per_lane = np.bincount(np.arange(r) % lanes, weights=visits, minlength=lanes)
    lw = per_lane[: lanes - lanes % 32].reshape(-1, 32)
    pers_iters = float(lw.max(1).sum())
    total = float(visits.sum())
    return {
        "rays": int(r),
        "lanes": int(lanes),
        "visits_mean": float(visits.mean()),
        "visits_p50": float(np.percentile(visits, 50)),
        "visits_p99": float(np.percentile(visits, 99)),
        "visits_max": int(visits.max()),
        "grid_lane_efficiency": float(w.sum() / (32 * grid_iters)),
        "grid_active_lanes": float(w.sum() / grid_iters),
        "persistent_lane_efficiency": total / (32 * pers_iters),
        "persistent_active_lanes": total / pers_iters,
        "modelled_speedup": (grid_iters * r / w.size) / pers_iters,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tris", type=int, default=1_000_000)
    p.add_argument("--rays", type=int, default=200_000, help="secondary rays walked (a subset of 4M)")
    p.add_argument("--rays-per-lane", type=float, nargs="+", default=[1, 4, 30], help="R / lanes")
    p.add_argument("--out", default=None)
    args = p.parse_args()
    t_start = time.time()
    v, f = torus_with(args.tris)
    cam = Camera.look_at([0.0, -1.5, 1.1], [0.0, 0.0, 0.0], fov_x=1.0, width=512, height=512)
    o, d = (x.reshape(-1, 3).contiguous() for x in cam.generate_rays())
    tr = MeshTracer(v, f, backend="cpu", build="sah")
    so, sd = secondary_rays(o, d, tr.intersect(o, d), args.rays, seed=f.shape[0])
    nodes, tris = tr.bvh_arrays()
    visits, t_walk = node_visits(nodes.numpy(), tris.numpy(), so.double().numpy(), sd.double().numpy())
    ref = tr.intersect(so, sd)
    same_hit = np.isfinite(t_walk) == (ref.face >= 0).numpy()
    both = np.isfinite(t_walk) & (ref.face >= 0).numpy()
    t_rel = np.abs(t_walk[both] - ref.t.double().numpy()[both]) / np.maximum(t_walk[both], 1e-9)
    rows = [
        dict(warp_costs(visits, max(32, int(round(args.rays / k / 32)) * 32)), rays_per_lane=k)
        for k in args.rays_per_lane
    ]
    out = {
        "tris": int(f.shape[0]),
        "build": "sah",
        "width": 2,
        "rows": rows,
        "hit_fraction": float((ref.face >= 0).float().mean()),
        "walk_vs_tracer_same_hit_fraction": float(same_hit.mean()),
        "walk_vs_tracer_max_t_rel": float(t_rel.max()) if t_rel.size else 0.0,
        "seconds": time.time() - t_start,
    }
    print(json.dumps(out, indent=1))
    if args.out:
        with open(args.out, "w") as fh:
            json.dump(out, fh, indent=1)


if __name__ == "__main__":
    torch.set_num_threads(1)
    main()
