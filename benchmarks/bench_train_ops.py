"""Training-side fused ops vs their torch references, forward + backward, with the dispatched aten
ops of one call: stage 1's PBR term (learned env -> PrefilteredEnv -> split-sum shading of a
G-buffer, sum, backward) at 200² and 800² pixels, and stage 2's MIS estimate (16384 pixels, counts
16/8/8, env light; materials and env get gradients). --quick: 48² pixels and 1024 MIS pixels."""

from __future__ import annotations

import os
import sys

import torch
from torch.utils._python_dispatch import TorchDispatchMode

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))

from common import parser, time_fn, write_results  # noqa: E402
from shading_helpers import random_gbuffer  # noqa: E402

from irgspp.envmap import EnvMap  # noqa: E402
from irgspp.shading.mis import env_light, mis_estimate  # noqa: E402
from irgspp.shading.splitsum import PrefilteredEnv, shade_splitsum  # noqa: E402

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")


class _CountOps(TorchDispatchMode):
    def __init__(self):
        super().__init__()
        self.n = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.n += 1
        return func(*args, **(kwargs or {}))


def _ops(fn) -> int:
    mode = _CountOps()
    with mode:
        fn()
    return mode.n


def pbr_term(p: int, backend: str, dev) -> callable:
    gb = {k: v.to(dev) for k, v in random_gbuffer(p, 0).items()}
    mats = {k: gb[k].clone().requires_grad_() for k in ("albedo", "roughness", "metallic")}
    normal = gb["normal"].clone().requires_grad_()
    g = torch.Generator().manual_seed(1)
    raw = torch.randn(32, 64, 3, generator=g).to(dev).requires_grad_()

    def fn():
        pre = PrefilteredEnv(EnvMap(torch.exp(raw)), levels=6)
        out = shade_splitsum(normal, gb["wo"], **mats, pre=pre, backend=backend)
        out.sum().backward()

    return fn


def mis_term(p: int, backend: str, dev) -> callable:
    gb = {k: v.to(dev) for k, v in random_gbuffer(p, 2).items()}
    mats = {k: gb[k].clone().requires_grad_() for k in ("albedo", "roughness", "metallic")}
    base = EnvMap.from_file(os.path.join(ROOT, "assets", "envmaps", "sunrise.exr")).resampled(64, 128)
    raw = torch.log(base.data.clamp_min(1e-6)).to(dev).requires_grad_()
    pix = torch.randperm(4 * p, generator=torch.Generator().manual_seed(3))[:p].to(dev)

    def fn():
        env = EnvMap(torch.exp(raw))
        sampler = EnvMap(env.data.detach()).sampler(check_finite=False)
        est = mis_estimate(
            gb["normal"], gb["wo"], **mats, light=env_light(env), counts=(16, 8, 8), seed=7,
            light_sampler=sampler, pixel=pix, backend=backend,
        )  # fmt: skip
        est.sum().backward()

    return fn


def main() -> None:
    args = parser(__doc__.splitlines()[0]).parse_args()
    dev = torch.device(args.device)
    sides = [48] if args.quick else [200, 800]
    mis_p = 1024 if args.quick else 16384
    repeat = 3 if args.quick else 20
    rows = []
    for side in sides:
        for backend in ("reference", "native"):
            fn = pbr_term(side * side, backend, dev)
            t = time_fn(fn, dev, warmup=2, repeat=repeat)
            rows.append(
                {"op": "stage-1 PBR term", "pixels": side * side, "backend": backend,
                 "fwdbwd_ms": t["median_ms"], "aten_ops": _ops(fn)}
            )  # fmt: skip
            print(rows[-1], flush=True)
    for backend in ("reference", "native"):
        fn = mis_term(mis_p, backend, dev)
        t = time_fn(fn, dev, warmup=2, repeat=repeat)
        rows.append(
            {"op": "stage-2 MIS estimate 16/8/8", "pixels": mis_p, "backend": backend,
             "fwdbwd_ms": t["median_ms"], "aten_ops": _ops(fn)}
        )  # fmt: skip
        print(rows[-1], flush=True)
    write_results(args.out, "bench_train_ops", dev, rows)


if __name__ == "__main__":
    main()
