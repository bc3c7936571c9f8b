"""SSIM loss (3DGS window: 11x11 Gaussian, sigma 1.5) forward + backward: ms per call for the fused
native op (irgspp.train.losses.SSIM_BACKEND = "fused") and the torch convolutions with each way of
applying the window (one 2-D depthwise convolution or the separable pair of 1-D ones, SSIM_FILTER),
at the image sizes training uses; each value's difference from the 2-D convolution's.
  python benchmarks/bench_ssim.py --out benchmarks/results/bench_ssim.json
  python benchmarks/bench_ssim.py --quick --device cpu
"""

from __future__ import annotations

import os
import sys

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))

from common import parser, time_fn, write_results  # noqa: E402

import irgspp.train.losses as losses  # noqa: E402


def main() -> None:
    args = parser(__doc__.splitlines()[0]).parse_args()
    dev = torch.device(args.device)
    sizes = (64, 128) if args.quick else (200, 400, 800)
    rows = []
    for size in sizes:
        g = torch.Generator().manual_seed(size)
        x = torch.rand(size, size, 3, generator=g).to(dev).requires_grad_()
        y = torch.rand(size, size, 3, generator=g).to(dev)
        values = {}
        for mode in ("2d", "separable", "fused"):
            losses.SSIM_BACKEND = "fused" if mode == "fused" else "torch"
            losses.SSIM_FILTER = "2d" if mode == "fused" else mode

            def step(x=x, y=y):
                s = losses.ssim(x, y)
                s.backward()
                return s

            values[mode] = float(step().detach())
            x.grad = None
            t = time_fn(step, dev, 3, 20)
            rows.append({"size": size, "filter": mode, "fwd_bwd_ms": t["median_ms"], "ssim": values[mode]})
            print(rows[-1], flush=True)
            rows[-1]["ssim_diff"] = abs(values["2d"] - values[mode])
    losses.SSIM_FILTER = "auto"
    losses.SSIM_BACKEND = "auto"
    write_results(args.out, "bench_ssim", dev, rows, window=11, sigma=1.5, channels=3)


if __name__ == "__main__":
    main()
