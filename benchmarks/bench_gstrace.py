"""2DGRT benchmark: BVH build / refit, rays/s for primary and incoherent secondary rays, backward.

Secondary rays are also traced through the binned-SAH tree (rows ``*_sah``, build ``build_sah``);
rows ``*_kregs`` repeat a measurement with the registers k-buffer layout (``kbuffer="registers"``),
rows ``*_dedup`` with the k-buffer's repeated-key check (``dedup=True``, which "sah_split" trees use),
rows ``*_persist`` with persistent CUDA threads taking rays from a counter (``schedule="persistent"``),
rows ``*_sah_w4`` on the SAH tree collapsed to four-wide nodes (``width=4``; its build row
``build_sah_w4`` includes the host collapse),
rows ``*_popcull`` with popped BVH nodes beyond the k-buffer's bound skipped (``pop_cull=True``),
rows ``*_sorted`` with the rays traced in ``irgspp.tracing.rayorder.coherent_order`` (sort included).

Scenes: N splats tangent to a bumpy unit sphere (tests/gstrace_scenes.py), SH degree 1, features
F = 5 only in the forward+backward row. Primary rays: an 800x800 pinhole camera at distance 3.
Secondary rays: from surface points (a random point of a random splat, offset t_min = 1e-3) in
uniform directions over the normal's hemisphere, the IRGS training layout 1024 points x 256
dirs and a 1M-ray incoherent batch. k = 8/16/32.
Full CUDA run ~1 minute on an H100; ``--quick --device cpu`` runs in seconds.
"""

from __future__ import annotations

import math
import os
import sys

import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))

from common import parser, peak_memory_mb, time_fn, write_results  # noqa: E402
from gstrace_scenes import bumpy_sphere_scene  # noqa: E402

from irgspp.camera import Camera  # noqa: E402
from irgspp.splat import quat_to_rotmat  # noqa: E402
from irgspp.tracing.gaussian import GaussianTracer  # noqa: E402
from irgspp.tracing.rayorder import coherent_order  # noqa: E402


def secondary_rays(scene, points: int, dirs_per_point: int, seed: int, device):
    g = torch.Generator().manual_seed(seed)
    n = scene.means.shape[0]
    idx = torch.randint(0, n, (points,), generator=g)
    rot = quat_to_rotmat(scene.quats[idx])
    uv = torch.randn(points, 2, generator=g) * 0.5
    p = scene.means[idx] + rot[:, :, 0] * (uv[:, :1] * scene.scales[idx, :1])
    p = p + rot[:, :, 1] * (uv[:, 1:] * scene.scales[idx, 1:])
    nrm = rot[:, :, 2]
    nrm = torch.where((nrm * p).sum(-1, keepdim=True) < 0, -nrm, nrm)  # outward
    d = torch.nn.functional.normalize(torch.randn(points, dirs_per_point, 3, generator=g), dim=-1)
    d = torch.where((d * nrm[:, None]).sum(-1, keepdim=True) < 0, -d, d)
    o = p[:, None].expand_as(d)
    return o.reshape(-1, 3).contiguous().to(device), d.reshape(-1, 3).contiguous().to(device)


def main() -> None:
    args = parser(__doc__.splitlines()[0]).parse_args()
    dev = torch.device(args.device)
    quick = args.quick
    sizes = [2_000, 10_000] if quick else [100_000, 300_000, 1_000_000]
    ks = [8, 16] if quick else [8, 16, 32]
    res = 64 if quick else 800
    layout = (64, 16) if quick else (1024, 256)
    big = 8_192 if quick else 1_000_000
    rows = []
    cam = Camera.look_at((0.0, -3.0, 0.8), (0.0, 0.0, 0.0), fov_x=math.radians(45), width=res, height=res)
    po, pd = (t.reshape(-1, 3).contiguous().to(dev) for t in cam.generate_rays())
    for n in sizes:
        scene = bumpy_sphere_scene(n, seed=n)
        sc = scene.to(dev)
        tr = GaussianTracer(sc.means, sc.quats, sc.scales, sc.opacity, sc.sh)
        t_build = time_fn(tr.rebuild, dev, warmup=2, repeat=5)["median_ms"]
        t_refit = time_fn(tr.refit, dev, warmup=2, repeat=5)["median_ms"]
        rows.append(dict(n=n, rays="build", k=0, r=0, ms=t_build, mrays_s=0.0, hits=0.0))
        rows.append(dict(n=n, rays="refit", k=0, r=0, ms=t_refit, mrays_s=0.0, hits=0.0))
        batches = {
            "primary": (po, pd, 0.0),
            f"sec_{layout[0]}x{layout[1]}": (*secondary_rays(scene, *layout, seed=1, device=dev), 1e-3),
            "sec_incoherent": (*secondary_rays(scene, big, 1, seed=2, device=dev), 1e-3),
        }
        for name, (o, d, tmin) in batches.items():
            for k in ks:
                if name == "sec_incoherent" and k != 16:
                    continue

                def run(o=o, d=d, tmin=tmin, k=k, tr=tr):
                    return tr.trace(o, d, t_min=tmin, k=k)

                t = time_fn(run, dev, warmup=2, repeat=5 if not quick else 3)["median_ms"]
                hits = run()["num_hits"].float().mean().item()
                r = o.shape[0]
                rows.append(dict(n=n, rays=name, k=k, r=r, ms=t, mrays_s=r / t * 1e-3, hits=hits))
        # The binned-SAH tree (build="sah": topology on the CPU threads, boxes on the device) on
        # the same secondary rays at k = 16.
        ts = GaussianTracer(sc.means, sc.quats, sc.scales, sc.opacity, sc.sh, build="sah")
        t_sah = time_fn(ts.rebuild, dev, warmup=1, repeat=3)["median_ms"]
        rows.append(dict(n=n, rays="build_sah", k=0, r=0, ms=t_sah, mrays_s=0.0, hits=0.0))
        tw = GaussianTracer(sc.means, sc.quats, sc.scales, sc.opacity, sc.sh, build="sah", width=4)
        t_w4 = time_fn(tw.rebuild, dev, warmup=1, repeat=3)["median_ms"]
        rows.append(dict(n=n, rays="build_sah_w4", k=0, r=0, ms=t_w4, mrays_s=0.0, hits=0.0))
        for name, (o, d, tmin) in batches.items():
            if name == "primary":
                continue

            # Both k-buffer layouts (trace(kbuffer=...)): rows *_sah and *_sah_kregs; and the
            # repeated-key check the split tree needs, forced on (rows *_dedup): its cost.
            # The persistent launch (threads take rays from a counter): rows *_persist.
            # Popped nodes beyond the k-buffer's bound skipped (pop_cull=True): rows *_popcull.
            variants = (
                ("local", False, "grid", False, "_sah"),
                ("registers", False, "grid", False, "_sah_kregs"),
                ("local", True, "grid", False, "_sah_dedup"),
                ("registers", True, "grid", False, "_sah_kregs_dedup"),
                ("local", False, "persistent", False, "_sah_persist"),
                ("local", False, "grid", True, "_sah_popcull"),
                ("local", False, "persistent", True, "_sah_persist_popcull"),
            )
            for kb, dd, sched, cull, tag in variants:

                def run_sah(o=o, d=d, tmin=tmin, ts=ts, kb=kb, dd=dd, sched=sched, cull=cull):
                    return ts.trace(
                        o, d, t_min=tmin, k=16, kbuffer=kb, dedup=dd, schedule=sched, pop_cull=cull
                    )

                t = time_fn(run_sah, dev, warmup=2, repeat=5 if not quick else 3)["median_ms"]
                hits = run_sah()["num_hits"].float().mean().item()
                r = o.shape[0]
                rows.append(dict(n=n, rays=name + tag, k=16, r=r, ms=t, mrays_s=r / t * 1e-3, hits=hits))
            # The rays traced in irgspp.tracing.rayorder.coherent_order (direction octant, then the
            # origin's Morton code) and the results put back: rows *_sorted, the sort, the gathers
            # and the scatter included in the time (what stage2.trace_order=coherent costs).
            for sched, tag in (("grid", "_sah_sorted"), ("persistent", "_sah_persist_sorted")):

                def run_sorted(o=o, d=d, tmin=tmin, ts=ts, sched=sched):
                    perm = coherent_order(o, d)
                    res = ts.trace(o[perm], d[perm], t_min=tmin, k=16, schedule=sched)
                    return {key: torch.empty_like(v).index_copy_(0, perm, v) for key, v in res.items()}

                t = time_fn(run_sorted, dev, warmup=2, repeat=5 if not quick else 3)["median_ms"]
                hits = run_sorted()["num_hits"].float().mean().item()
                r = o.shape[0]
                rows.append(dict(n=n, rays=name + tag, k=16, r=r, ms=t, mrays_s=r / t * 1e-3, hits=hits))
            # The same SAH tree collapsed to four-wide nodes (GaussianTracer(width=4), same hits):
            # rows *_sah_w4, grid and persistent launches.
            for sched, tag in (("grid", "_sah_w4"), ("persistent", "_sah_w4_persist")):

                def run_w4(o=o, d=d, tmin=tmin, tw=tw, sched=sched):
                    return tw.trace(o, d, t_min=tmin, k=16, schedule=sched)

                t = time_fn(run_w4, dev, warmup=2, repeat=5 if not quick else 3)["median_ms"]
                hits = run_w4()["num_hits"].float().mean().item()
                r = o.shape[0]
                rows.append(dict(n=n, rays=name + tag, k=16, r=r, ms=t, mrays_s=r / t * 1e-3, hits=hits))
        del ts, tw
    # forward + backward (re-traversal) at the middle size, IRGS layout, SH degree 1 + 5 features
    n = sizes[1] if len(sizes) > 1 else sizes[0]
    scene = bumpy_sphere_scene(n, seed=n, nfeat=5)
    sc = scene.to(dev)
    params = [t.clone().requires_grad_(True) for t in sc.tensors()]
    tr = GaussianTracer(*params)
    o, d = secondary_rays(scene, *layout, seed=3, device=dev)

    def fwd(kb="local", sched="grid"):
        with torch.no_grad():
            return tr.trace(o, d, t_min=1e-3, k=16, kbuffer=kb, schedule=sched)

    def fwd_bwd(kb="local", sched="grid"):
        out = tr.trace(o, d, t_min=1e-3, k=16, kbuffer=kb, schedule=sched)
        loss = out["rgb"].sum() + out["features"].sum() + out["alpha"].sum() + out["depth"].sum()
        loss.backward()

    r = o.shape[0]
    for kb, sched, tag in (
        ("local", "grid", ""),
        ("registers", "grid", "_kregs"),
        ("local", "persistent", "_persist"),
    ):
        t_f = time_fn(lambda kb=kb, sched=sched: fwd(kb, sched), dev, warmup=2, repeat=5)["median_ms"]
        t_fb = time_fn(lambda kb=kb, sched=sched: fwd_bwd(kb, sched), dev, warmup=2, repeat=5)["median_ms"]
        rows.append(dict(n=n, rays="fwd_F5" + tag, k=16, r=r, ms=t_f, mrays_s=r / t_f * 1e-3, hits=0.0))
        rows.append(dict(n=n, rays="fwd+bwd_F5" + tag, k=16, r=r, ms=t_fb, mrays_s=r / t_fb * 1e-3, hits=0.0))
    mem = peak_memory_mb(fwd_bwd, dev)
    write_results(args.out, "gstrace", dev, rows, fwd_bwd_peak_mb=mem, backward="re-traversal")


if __name__ == "__main__":
    main()
