"""2DGRT under each launch schedule and option, on the same splats and rays (an A/B in one process).

GaussianTracer.trace(schedule=...): "grid" (one thread per ray), "persistent" (resident threads
taking rays from a counter); the popped-node cull; stage 2's stopping threshold 0.01 beside the
default 1e-4 (variants()). Scenes and rays as
bench_gstrace.py (bumpy sphere, SH degree 1; 1M incoherent secondary rays, the 1024x256 training
layout, an 800² pinhole view), k = 16, local k-buffer, on the LBVH and SAH trees (binary and
four-wide), and forward + backward with 5 feature channels. Every variant's outputs are compared
with the grid launch's at the same threshold (``same``: alpha, depth and hit counts equal bit for
bit). The irgspp imported is the one first on PYTHONPATH (its path is printed and recorded), so
the same script times an older build (``--label``) in the same device call; variants that build
does not know are skipped.

  python benchmarks/gstrace_schedules.py --sizes 300000 --out results/gstrace_schedules.json
  python benchmarks/gstrace_schedules.py --device cpu --quick
"""

from __future__ import annotations

import math
import os
import sys

import torch

# irgspp from PYTHONPATH (or this checkout) before bench_gstrace puts this checkout first on sys.path.
try:
    import irgspp
except ImportError:
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
    import irgspp
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))

from bench_gstrace import secondary_rays  # noqa: E402
from common import parser, time_fn, write_results  # noqa: E402
from gstrace_scenes import bumpy_sphere_scene  # noqa: E402

from irgspp.camera import Camera  # noqa: E402
from irgspp.tracing import gaussian as gmod  # noqa: E402
from irgspp.tracing.gaussian import GaussianTracer  # noqa: E402

ALL_SCHEDULES = ("grid", "persistent")


def variants() -> list[tuple[str, dict]]:
    """(name, trace kwargs) timed per tree and ray set: the launch schedules this build knows, the
    popped-node cull and stage 2's stopping threshold (0.01)."""
    out = [(s, {"schedule": s}) for s in ALL_SCHEDULES if s in gmod.SCHEDULES]
    out.append(("grid-popcull", {"pop_cull": True}))
    out.append(("grid-T0.01", {"t_transmittance": 0.01}))
    return out


def main() -> None:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--sizes", type=int, nargs="+", default=None)
    p.add_argument("--repeat", type=int, default=7)
    p.add_argument("--label", default="", help="a name for the build being timed (e.g. its commit)")
    p.add_argument("--trees", default="lbvh-2,sah-2,sah-4", help="build-width pairs, comma-separated")
    args = p.parse_args()
    dev = torch.device(args.device)
    quick = args.quick
    sizes = args.sizes or ([3_000] if quick else [300_000])
    kinds = variants()
    print(f"irgspp from {os.path.dirname(irgspp.__file__)} ({args.label or 'no label'})", flush=True)
    res = 64 if quick else 800
    layout = (64, 16) if quick else (1024, 256)
    big = 8_192 if quick else 1_000_000
    cam = Camera.look_at((0.0, -3.0, 0.8), (0.0, 0.0, 0.0), fov_x=math.radians(45), width=res, height=res)
    po, pd = (t.reshape(-1, 3).contiguous().to(dev) for t in cam.generate_rays())
    rows = []
    for n in sizes:
        scene = bumpy_sphere_scene(n, seed=n)
        sc = scene.to(dev)
        batches = {
            "sec_incoherent": (*secondary_rays(scene, big, 1, seed=2, device=dev), 1e-3),
            f"sec_{layout[0]}x{layout[1]}": (*secondary_rays(scene, *layout, seed=1, device=dev), 1e-3),
            "primary": (po, pd, 0.0),
        }
        for tree in args.trees.split(","):
            build, width = tree.split("-")
            tr = GaussianTracer(
                sc.means, sc.quats, sc.scales, sc.opacity, sc.sh, build=build, width=int(width)
            )
            for name, (o, d, tmin) in batches.items():
                base = {}
                for sched, kw in kinds:

                    def run(o=o, d=d, tmin=tmin, kw=kw, tr=tr):
                        return tr.trace(o, d, t_min=tmin, k=16, **kw)

                    out = run()
                    tt = kw.get("t_transmittance")  # variants at one threshold are compared
                    base.setdefault(tt, out)
                    same = all(torch.equal(out[k], base[tt][k]) for k in ("alpha", "depth", "num_hits"))
                    t = time_fn(run, dev, warmup=2, repeat=args.repeat)["median_ms"]
                    r = o.shape[0]
                    rows.append(
                        dict(
                            label=args.label,
                            n=n,
                            tree=tree,
                            rays=name,
                            schedule=sched,
                            r=r,
                            ms=t,
                            mrays_s=r / t * 1e-3,
                            hits=float(out["num_hits"].float().mean()),
                            same=same,
                        )
                    )
                    print(
                        f"{tree} {name} {sched}: {t:.3f} ms, {r / t * 1e-3:.1f} M rays/s, same={same}",
                        flush=True,
                    )
            del tr
        # Forward + backward (re-traversal) as stage 2 runs them: the 1024x256 layout, SH degree 1 and
        # 5 feature channels, every gradient wanted, on the first tree.
        build, width = args.trees.split(",")[0].split("-")
        scene5 = bumpy_sphere_scene(n, seed=n, nfeat=5)
        params = [t.to(dev).clone().requires_grad_(True) for t in scene5.tensors()]
        tr = GaussianTracer(*params, build=build, width=int(width))
        o, d = secondary_rays(scene5, *layout, seed=3, device=dev)
        base = {}
        for sched, kw in kinds:
            if sched == "grid-popcull":
                continue

            def fwd_bwd(kw=kw, tr=tr, o=o, d=d, params=params):
                for q in params:
                    q.grad = None
                out = tr.trace(o, d, t_min=1e-3, k=16, **kw)
                loss = out["rgb"].sum() + out["features"].sum() + out["alpha"].sum() + out["depth"].sum()
                loss.backward()
                return [q.grad for q in params]

            g = fwd_bwd()
            tt = kw.get("t_transmittance")
            base.setdefault(tt, g)
            rel = max(
                float((x - y).abs().max()) / max(float(y.abs().max()), 1e-30)
                for x, y in zip(g, base[tt], strict=True)
            )
            t = time_fn(fwd_bwd, dev, warmup=2, repeat=args.repeat)["median_ms"]
            r = o.shape[0]
            row = dict(
                label=args.label, n=n, tree=args.trees.split(",")[0], rays="fwd+bwd_F5", schedule=sched, r=r
            )
            rows.append(dict(row, ms=t, mrays_s=r / t * 1e-3, hits=0.0, same=rel < 1e-4, grad_rel_diff=rel))
            print(
                f"fwd+bwd_F5 {sched}: {t:.3f} ms, {r / t * 1e-3:.1f} M rays/s, grad rel diff {rel:.2e}",
                flush=True,
            )
        del tr
    write_results(
        args.out, "gstrace_schedules", dev, rows, label=args.label, irgspp=os.path.dirname(irgspp.__file__)
    )


if __name__ == "__main__":
    main()
