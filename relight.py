#!/usr/bin/env python3
"""Relight a trained run under one or more HDR environment maps.

    python relight.py --run out/demo --env assets/envmaps/city.exr --env assets/envmaps/night.exr
    python relight.py --run out/demo --env city.exr --rotate 90 --orbit 24 --materials
    python relight.py --run out/x --env map.hdr --device cuda relight.counts=[16,8,8]

Views: the scene's test cameras (default; --views N for the first N) or an orbit of --orbit N
frames around the object. Writes <out>/<env>/<view>.exr (linear) and .png (sRGB), and with
--materials albedo / roughness / metallic / normal PNGs per view. Renderer: see
irgspp/train/relighting.py (MIS + one mesh ray query per sample + denoiser).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

ROOT = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, ROOT)


def orbit_cameras(center, radius: float, n: int, like, elevation_deg: float = 30.0):
    from irgspp.camera import Camera

    cams = []
    el = math.radians(elevation_deg)
    for k in range(n):
        az = 2 * math.pi * k / n
        eye = [
            float(center[0]) + radius * math.cos(el) * math.cos(az),
            float(center[1]) + radius * math.cos(el) * math.sin(az),
            float(center[2]) + radius * math.sin(el),
        ]
        c = Camera.look_at(
            eye, [float(x) for x in center], (0, 0, 1), fov_x=like.fov_x, width=like.width, height=like.height
        )
        cams.append(c.to(like.device))
    return cams


def main(argv: list[str] | None = None) -> int:
    import imageio.v3 as iio
    import numpy as np
    import torch
    from tqdm import tqdm

    from irgspp.config import ConfigError, from_dict, merge, parse_overrides, to_dict
    from irgspp.envmap import EnvMap
    from irgspp.hdrio import write_hdr_image
    from irgspp.numerics import linear_to_srgb
    from irgspp.train.checkpoint import CheckpointError
    from irgspp.train.common import load_train_data
    from irgspp.train.config import TrainConfig
    from irgspp.train.relighting import Relighter, renderer_name
    from irgspp.train.run import load_trained

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", required=True, help="run folder or checkpoint file")
    ap.add_argument("--env", action="append", required=True, help="HDR map (.exr/.hdr); repeatable")
    ap.add_argument(
        "--env-scale",
        type=float,
        action="append",
        help="radiance multiplier: one for all maps or one per --env",
    )
    ap.add_argument("--rotate", type=float, default=0.0, help="rotate the maps about +Z (degrees)")
    ap.add_argument("--views", type=int, default=None, help="first N test views")
    ap.add_argument("--orbit", type=int, default=0, help="render an orbit of N frames instead")
    ap.add_argument("--materials", action="store_true", help="also write material maps")
    ap.add_argument("--out", default=None, help="output folder (default <run>/relight)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument(
        "overrides", nargs="*", help="key=value overrides (relight.counts=..., relight.denoise=false)"
    )
    a = ap.parse_args(argv)
    try:
        dev = torch.device(a.device)
        model = load_trained(a.run, dev)
        cfg = model.config
        if a.overrides:
            cfg = from_dict(TrainConfig, merge(to_dict(cfg), parse_overrides(a.overrides)))
        data = load_train_data(cfg.data, dev)
        scales = a.env_scale or [1.0]
        if len(scales) not in (1, len(a.env)):
            raise ValueError(
                f"--env-scale: give one value or one per --env ({len(a.env)}), got {len(scales)}"
            )
        scales = scales * len(a.env) if len(scales) == 1 else scales
        envs = []
        for p, sc in zip(a.env, scales, strict=True):
            if not os.path.isfile(p):
                raise FileNotFoundError(f"--env: no such file {p!r}")
            e = EnvMap.from_file(p, scale=sc, device=dev)
            envs.append(
                (
                    os.path.splitext(os.path.basename(p))[0],
                    e.rotated(math.radians(a.rotate)) if a.rotate else e,
                )
            )
    except (ConfigError, CheckpointError, FileNotFoundError, ValueError) as e:
        print(f"relight.py: error: {e}", file=sys.stderr)
        return 2
    run_dir = a.run if os.path.isdir(a.run) else os.path.dirname(os.path.abspath(a.run))
    out = a.out or os.path.join(run_dir, "relight")
    if a.orbit > 0:
        like = data.train_cams[0]
        center = model.g.means.detach().mean(0).cpu()
        radius = float(
            sum(float((c.center.cpu() - center).norm()) for c in data.train_cams) / len(data.train_cams)
        )
        cams = orbit_cameras(center, radius, a.orbit, like)
        names = [f"orbit_{k:03d}" for k in range(len(cams))]
    else:
        cams = data.test_cams[: a.views] if a.views else data.test_cams
        names = [f"test_{k:03d}" for k in range(len(cams))]
        if not cams:
            print("relight.py: error: the scene has no test views; use --orbit N", file=sys.stderr)
            return 2
    print(f"renderer: {renderer_name(cfg.relight.visibility)}; counts={cfg.relight.counts}")
    t0 = time.time()
    rel = Relighter(model.g, cfg.relight, model.extent, mesh_cameras=data.train_cams)
    print(f"geometry for secondary rays ready in {time.time() - t0:.1f} s")

    def png(path, img):
        iio.imwrite(path, (linear_to_srgb(img).cpu().numpy() * 255 + 0.5).astype(np.uint8))

    t0 = time.time()
    for ename, env in envs:
        d = os.path.join(out, ename)
        os.makedirs(d, exist_ok=True)
        for cam, nm in tqdm(list(zip(cams, names, strict=True)), desc=f"relight {ename}"):
            r = rel.render(cam, env, data.background, seed=cfg.seed)
            write_hdr_image(os.path.join(d, nm + ".exr"), r["rgb"].cpu().numpy())
            png(os.path.join(d, nm + ".png"), r["rgb"])
            if a.materials:
                png(os.path.join(d, nm + "_albedo.png"), r["albedo"])
                png(os.path.join(d, nm + "_roughness.png"), r["roughness"][..., None].expand(-1, -1, 3))
                png(os.path.join(d, nm + "_metallic.png"), r["metallic"][..., None].expand(-1, -1, 3))
                iio.imwrite(
                    os.path.join(d, nm + "_normal.png"),
                    ((r["normal"] * 0.5 + 0.5).clamp(0, 1).cpu().numpy() * 255 + 0.5).astype(np.uint8),
                )
    n = len(cams) * len(envs)
    print(
        f"wrote {n} images to {out} in {time.time() - t0:.1f} s "
        f"({(time.time() - t0) / max(n, 1):.2f} s/frame)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
