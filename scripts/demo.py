#!/usr/bin/env python3
"""The main job on the built-in demo data.

Currently: for each bundled HDR map, render a chrome ball and a white Lambertian ball seen by an
irgspp Camera, the diffuse one by environment importance sampling (Monte Carlo), and write them
with the lat-long map to out/demo/. The full train → relight → evaluate chain replaces this once
the pipeline lands.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import irgspp  # noqa: E402
from irgspp.camera import Camera  # noqa: E402
from irgspp.envmap import EnvMap, EnvSampler  # noqa: E402
from irgspp.numerics import linear_to_srgb  # noqa: E402


def render_balls(env: EnvMap, sampler: EnvSampler, size: int, spp: int, seed: int) -> torch.Tensor:
    """[size, 2*size, 3] linear: chrome ball | white Lambertian ball, unit sphere at the origin."""
    cam = Camera.look_at(
        eye=(3.0, 0.0, 0.0), target=(0.0, 0.0, 0.0), up=(0, 0, 1), fov_x=0.75, width=size, height=size
    )
    o, d = cam.generate_rays()
    o, d = o.reshape(-1, 3), d.reshape(-1, 3)
    b = (o * d).sum(-1)
    disc = b * b - ((o * o).sum(-1) - 1.0)
    hit = disc > 0
    t = -b - torch.sqrt(torch.clamp(disc, min=0.0))
    n = torch.nn.functional.normalize(o + t[:, None] * d, dim=-1)
    bg = env.lookup(d)
    refl = d - 2.0 * (d * n).sum(-1, keepdim=True) * n
    chrome = torch.where(hit[:, None], env.lookup(refl), bg)
    # Lambert, albedo 1: E[L cos / (pi pdf)] with env-light samples (unbiased; cos<0 -> 0).
    g = torch.Generator().manual_seed(seed)
    acc = torch.zeros_like(chrome)
    idx = hit.nonzero().squeeze(1)
    for _ in range(spp):
        dirs, pdf, rad = sampler.sample(torch.rand(idx.numel(), 2, generator=g))
        cos = torch.clamp((dirs * n[idx]).sum(-1), min=0.0)
        w = torch.where(pdf > 0, cos / (torch.pi * torch.clamp(pdf, min=1e-20)), torch.zeros_like(pdf))
        acc[idx] += rad * w[:, None]
    diffuse = torch.where(hit[:, None], acc / spp, bg)
    return torch.cat([chrome.reshape(size, size, 3), diffuse.reshape(size, size, 3)], dim=1)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default=os.path.join(ROOT, "out", "demo"))
    ap.add_argument("--size", type=int, default=160)
    ap.add_argument("--spp", type=int, default=64)
    args = ap.parse_args()
    import imageio.v3 as iio
    from tqdm import tqdm

    info = irgspp.native_info()
    print(f"irgspp {irgspp.__version__}: native built={info['built']} cuda={info['cuda']} ops={info['ops']}")
    os.makedirs(args.out, exist_ok=True)
    maps = sorted(f for f in os.listdir(os.path.join(ROOT, "assets", "envmaps")) if f.endswith(".exr"))
    t0 = time.time()
    for name in tqdm(maps, desc="env maps"):
        env = EnvMap.from_file(os.path.join(ROOT, "assets", "envmaps", name)).resampled(128, 256)
        # Exposure so the brightest few percent of the map reach white.
        exposure = 1.0 / float(torch.quantile(env.data.mean(-1).flatten(), 0.98).clamp(min=1e-6))
        img = render_balls(env, env.sampler(), args.size, args.spp, seed=0) * exposure
        png = (linear_to_srgb(img).numpy() * 255 + 0.5).astype(np.uint8)
        iio.imwrite(os.path.join(args.out, name.replace(".exr", ".png")), png)
    print(f"wrote {len(maps)} images to {args.out} in {time.time() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
