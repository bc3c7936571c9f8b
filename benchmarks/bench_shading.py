"""Native env-only MIS kernel throughput (samples/s) on an 800x800 G-buffer at spp 16/32/512
(counts 2:1:1), plus the stratified baseline; --quick uses 64x64 pixels and spp 16/32."""

from __future__ import annotations

import os
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))

from common import parser, peak_memory_mb, time_fn, write_results  # noqa: E402
from shading_helpers import random_gbuffer  # noqa: E402

from irgspp.envmap import EnvMap  # noqa: E402
from irgspp.shading.native import shade_env_mis, shade_env_stratified  # noqa: E402

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")


def main() -> None:
    args = parser(__doc__.splitlines()[0]).parse_args()
    dev = torch.device(args.device)
    side = 64 if args.quick else 800
    spps = [16, 32] if args.quick else [16, 32, 512]
    p = side * side
    gb = {k: v.to(dev) for k, v in random_gbuffer(p, 0).items()}
    env = EnvMap.from_file(os.path.join(ROOT, "assets", "envmaps", "sunrise.exr")).resampled(128, 256).to(dev)
    sampler = env.sampler()
    rows = []
    for spp in spps:
        counts = (spp // 2, spp // 4, spp - spp // 2 - spp // 4)
        for name, fn in (
            ("mis", lambda c=counts: shade_env_mis(**gb, envmap=env, counts=c, seed=0, sampler=sampler)),
            ("stratified", lambda s=spp: shade_env_stratified(**gb, envmap=env, n_samples=s, seed=0)),
        ):
            rep = 3 if spp >= 512 else 10
            t = time_fn(fn, dev, warmup=2, repeat=rep)
            rows.append(
                {
                    "op": name,
                    "pixels": p,
                    "spp": spp,
                    "median_ms": t["median_ms"],
                    "Msamples_per_s": p * spp / (t["median_ms"] * 1e3),
                    "peak_mb": peak_memory_mb(fn, dev),
                }
            )
    write_results(args.out, "shading", dev, rows)


if __name__ == "__main__":
    main()
