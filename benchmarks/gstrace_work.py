"""2DGRT work per ray: BVH nodes visited and splat boxes entered, against the splats actually hit.

Rays/s (bench_gstrace.py) says how fast the tracer is; this says how much work a ray does, which
is what a different tree (SAH, wider nodes) or tighter splat bounds could cut. The traversal is
re-walked here in numpy over the tracer's own node array (gsbvh.h layout: two child boxes per
64-byte node) with the same slab test, every box the ray crosses within [t_min, inf) visited
(the native march also culls by a full k-buffer's k-th distance, which only matters for rays
with more than k hits), so it runs on any machine, a few hundred rays per scene. Hits per ray are
the native trace's ``num_hits`` on the same rays (k = 16).

Scenes and rays as in bench_gstrace.py: N splats tangent to a bumpy unit sphere; incoherent
secondary rays (a random point of a random splat, t_min = 1e-3, uniform over the outward
hemisphere) and primary rays of a pinhole camera at distance 3.

    python benchmarks/gstrace_work.py --out benchmarks/results/gstrace_work_cpu.json
    python benchmarks/gstrace_work.py --quick
"""

from __future__ import annotations

import math
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))

from bench_gstrace import secondary_rays  # noqa: E402
from common import parser, write_results  # noqa: E402
from gstrace_scenes import bumpy_sphere_scene  # noqa: E402

from irgspp.camera import Camera  # noqa: E402
from irgspp.tracing.gaussian import GaussianTracer  # noqa: E402

_EMPTY = 0x7FFFFFFF


def tree_arrays(nodes: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(lo [M,W,3], hi [M,W,3], refs [M,W] int32) of a gsbvh node array: binary ([M,16], W = 2,
    views) or four-wide ([M,32], GaussianTracer(width=4)._traced.nodes, W = 4, copies: build once)."""
    if nodes.shape[1] == 16:
        boxes = nodes[:, :12].reshape(-1, 2, 2, 3)  # node, child, lo/hi, xyz
        return boxes[:, :, 0], boxes[:, :, 1], nodes[:, 12:14].view(np.int32)
    lo = np.stack([nodes[:, 0:4], nodes[:, 8:12], nodes[:, 16:20]], axis=-1)  # node, slot, xyz
    hi = np.stack([nodes[:, 4:8], nodes[:, 12:16], nodes[:, 20:24]], axis=-1)
    return lo, hi, np.ascontiguousarray(nodes[:, 24:28]).view(np.int32)


def walk_arrays(
    arrays, o: np.ndarray, d: np.ndarray, t_min: float, seen: set | None = None
) -> tuple[int, int]:
    """(nodes visited, leaf boxes entered) of one ray over tree_arrays(...); ``seen`` (if given)
    collects the ids of the nodes visited."""
    lo, hi, refs = arrays
    with np.errstate(divide="ignore"):
        inv = 1.0 / d
    stack, visited, leaves = [0], 0, 0
    while stack:
        nd = stack.pop()
        visited += 1
        if seen is not None:
            seen.add(nd)
        with np.errstate(invalid="ignore"):
            t0 = (lo[nd] - o) * inv
            t1 = (hi[nd] - o) * inv
            tn = np.maximum(np.minimum(t0, t1).max(axis=1), t_min)
            tf = np.maximum(t0, t1).min(axis=1)
        for c in range(refs.shape[1]):
            cid = int(refs[nd, c])
            if cid == _EMPTY or not tn[c] <= tf[c]:
                continue
            if cid < 0:
                leaves += 1
            else:
                stack.append(cid)
    return visited, leaves


def walk(
    nodes: np.ndarray, o: np.ndarray, d: np.ndarray, t_min: float, seen: set | None = None
) -> tuple[int, int]:
    """(internal nodes visited, leaf boxes entered) of one ray over a binary gsbvh node array."""
    return walk_arrays(tree_arrays(nodes), o, d, t_min, seen)


def main() -> None:
    ap = parser(__doc__.splitlines()[0])
    ap.add_argument("--rays", type=int, default=300, help="rays re-walked per scene and batch")
    args = ap.parse_args()
    sizes = [2_000, 10_000] if args.quick else [100_000, 300_000, 1_000_000]
    n_rays = 40 if args.quick else args.rays
    cam = Camera.look_at((0.0, -3.0, 0.8), (0.0, 0.0, 0.0), fov_x=math.radians(45), width=64, height=64)
    po, pd = (t.reshape(-1, 3) for t in cam.generate_rays())
    sel = torch.randperm(po.shape[0], generator=torch.Generator().manual_seed(0))[:n_rays]
    rows = []
    for n in sizes:
        scene = bumpy_sphere_scene(n, seed=n)
        so, sd = secondary_rays(scene, n_rays, 1, seed=2, device="cpu")
        for build in ("lbvh", "sah"):
            tr = GaussianTracer(scene.means, scene.quats, scene.scales, scene.opacity, scene.sh, build=build)
            nodes = tr._tree.nodes.numpy()
            batches = {"secondary": (so, sd, 1e-3), "primary": (po[sel], pd[sel], 0.0)}
            for name, (o, d, t_min) in batches.items():
                hits = tr.trace(o, d, t_min=t_min, k=16)["num_hits"].double()
                o64, d64 = o.double().numpy(), d.double().numpy()
                work = np.array([walk(nodes, o64[i], d64[i], t_min) for i in range(o.shape[0])])
                row = dict(
                    n=n,
                    build=build,
                    rays=name,
                    rays_walked=int(o.shape[0]),
                    nodes_mean=float(work[:, 0].mean()),
                    nodes_median=float(np.median(work[:, 0])),
                    leaf_boxes_mean=float(work[:, 1].mean()),
                    leaf_boxes_median=float(np.median(work[:, 1])),
                    hits_mean=float(hits.mean()),
                )
                row["leaf_boxes_per_hit"] = row["leaf_boxes_mean"] / max(row["hits_mean"], 1e-9)
                rows.append(row)
                print(
                    f"N={n:>8} {build:4} {name:9}: nodes {row['nodes_mean']:6.1f} "
                    f"(median {row['nodes_median']:4.0f}), "
                    f"leaf boxes {row['leaf_boxes_mean']:5.1f} (median {row['leaf_boxes_median']:3.0f}), "
                    f"hits {row['hits_mean']:5.1f}, boxes per hit {row['leaf_boxes_per_hit']:.2f}",
                    flush=True,
                )
    write_results(args.out, "gstrace_work", "cpu", rows, rays_walked=n_rays)


if __name__ == "__main__":
    main()
