"""Cross-bilateral denoiser: ms per frame for each variant (default 800x800 on CUDA).

Variants: guides only; the bare a-trous op on precomputed guides; a-trous (5 iterations) incl.
guides; a-trous with demodulation and a specular input; wide window (sigma 2, 13x13 taps); a-trous
forward + backward (transposed filter); the relighting renderer's default ("split": three
demodulated layers packed into one 12-channel cascade, 3 and 4 passes — the depth
default_denoise_iterations picks at 400-800 px), as the bare op and through denoise_layers. The input
frame is the tests' G-buffer factory.
  python benchmarks/bench_denoise.py --out benchmarks/results/bench_denoise.json
  python benchmarks/bench_denoise.py --quick --device cpu
"""

from __future__ import annotations

import os
import sys

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
sys.path.insert(0, os.path.join(ROOT, "tests"))

from common import parser, peak_memory_mb, time_fn, write_results  # noqa: E402
from test_denoise import make_frame  # noqa: E402

from irgspp.denoise import denoise, denoise_guides, denoise_layers  # noqa: E402


def main() -> None:
    args = parser(__doc__.splitlines()[0]).parse_args()
    dev = torch.device(args.device)
    size = 96 if args.quick else 800
    color, depth, normal = (t[0].to(dev) for t in make_frame(1, size, size, 0))
    albedo = (0.2 + 0.6 * torch.rand(size, size, 3, generator=torch.Generator().manual_seed(1))).to(dev)
    spec = color * 0.3
    grad = torch.randn_like(color)
    c_req = color.clone().requires_grad_()

    def fwd_bwd():
        out = denoise(c_req, depth, normal, iterations=5)
        out.backward(grad)

    guide, slope = denoise_guides(depth[None], normal[None])
    op = torch.ops.irgspp.denoise_filter
    c4 = color[None].contiguous()
    c12 = torch.rand(1, size, size, 12, generator=torch.Generator().manual_seed(2)).to(dev)
    layers = [(color, albedo), (spec, albedo * 0.5), (spec * 0.5, albedo * 0.3)]
    variants = {
        "guides": lambda: denoise_guides(depth[None], normal[None]),
        # The bare op (5 kernels, guides precomputed): GPU time without Python-side overhead.
        "atrous5_op_only": lambda: op(c4, guide, slope, 0, 5, 0, 1.0, 1.0, 128.0, False),
        "atrous5": lambda: denoise(color, depth, normal, iterations=5),
        "atrous5_demod_spec": lambda: denoise(color, depth, normal, albedo, specular=spec, iterations=5),
        "wide_s2_r6": lambda: denoise(color, depth, normal, mode="wide", sigma_spatial=2.0),
        "atrous5_fwd_bwd": fwd_bwd,
        "split12ch_atrous3_op_only": lambda: op(c12, guide, slope, 0, 3, 0, 1.0, 1.0, 128.0, False),
        "split12ch_atrous4_op_only": lambda: op(c12, guide, slope, 0, 4, 0, 1.0, 1.0, 128.0, False),
        "split_layers_atrous4": lambda: denoise_layers(layers, depth, normal, iterations=4),
    }
    repeat = 3 if args.quick else 50
    rows = []
    for name, fn in variants.items():
        t = time_fn(fn, dev, warmup=2 if args.quick else 10, repeat=repeat)
        rows.append(
            {
                "variant": name,
                "H": size,
                "W": size,
                "median_ms": t["median_ms"],
                "min_ms": t["min_ms"],
                "peak_mb": peak_memory_mb(fn, dev),
            }
        )
    write_results(
        args.out,
        "bench_denoise",
        dev,
        rows,
        goal="atrous5 <= 0.5 ms per 800x800 frame on one H100",
        note="split12ch_atrous*_op_only: the relighting renderer's default denoiser (3 packed layers)",
    )


if __name__ == "__main__":
    main()
