"""Denoiser quality on real Monte Carlo renders: PSNR against a high-spp reference at Nr = 4, 16, 64,
with and without the filter (the issue's goal: filtered Nr=16 closer to the reference than raw Nr=64).

The scene: three diffuse spheres on a textured ground disc, lit by an HDR env map from assets/envmaps
(irgspp.envmap). The G-buffer is ray-cast analytically; shading is our own small torch estimator of
the diffuse rendering equation with env-light visibility (shadows from spheres and ground), MIS over
cosine and env-map importance samples (balance heuristic, Nr/2 of each; DESIGN.md's shading core is
not on main yet, so this stands in for it). The reference uses ``--ref-spp`` samples; its own noise is
estimated from two independent halves and reported.

PSNR: linear radiance scaled so the reference's 99th percentile over the foreground is 1, MSE over
foreground pixels (background is the env, untouched by the filter); also on clipped sRGB.
  python benchmarks/denoise_quality.py --out benchmarks/results/denoise_quality.json
Writes the JSON and a PNG (crops) next to it.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from irgspp.denoise import denoise  # noqa: E402
from irgspp.envmap import EnvMap  # noqa: E402

SPHERES = [
    ((-0.75, 0.1, 0.5), 0.5, (0.75, 0.3, 0.25)),
    ((0.55, 0.35, 0.4), 0.4, (0.3, 0.6, 0.8)),
    ((0.05, -0.7, 0.25), 0.25, (0.85, 0.85, 0.8)),
]  # centre, radius, albedo
GROUND_R = 3.0


def _normalize(v):
    return v / v.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def gbuffer(res: int):
    """Pinhole camera (50 deg FOV) looking at the spheres. Returns pos, normal, albedo [H,W,3], depth
    [H,W] (along the optical axis; 0 = background), view dirs [H,W,3]."""
    eye, target = torch.tensor([0.3, -4.0, 1.6]), torch.tensor([0.0, 0.0, 0.35])
    fwd = _normalize(target - eye)
    right = _normalize(torch.linalg.cross(fwd, torch.tensor([0.0, 0.0, 1.0]), dim=-1))
    up = torch.linalg.cross(right, fwd, dim=-1)
    t = math.tan(math.radians(25.0))
    s = (torch.arange(res, dtype=torch.float32) + 0.5) / res * 2 - 1
    yy, xx = torch.meshgrid(-s, s, indexing="ij")
    d = _normalize(fwd + t * xx[..., None] * right + t * yy[..., None] * up)
    o = eye.expand_as(d)
    tbest = torch.full(d.shape[:-1], float("inf"))
    nrm, alb = torch.zeros_like(d), torch.zeros_like(d)
    for c, r, a in SPHERES:
        tt = _ray_sphere(o, d, torch.tensor(c), r)
        hit = tt < tbest
        tbest = torch.where(hit, tt, tbest)
        p = o + tt[..., None] * d
        nrm = torch.where(hit[..., None], _normalize(p - torch.tensor(c)), nrm)
        alb = torch.where(hit[..., None], torch.tensor(a), alb)
    tg = torch.where(
        d[..., 2] < 0, -o[..., 2] / d[..., 2].clamp(max=-1e-9), torch.full_like(tbest, float("inf"))
    )
    pg = o + tg[..., None] * d
    tg = torch.where(pg[..., :2].norm(dim=-1) < GROUND_R, tg, torch.full_like(tg, float("inf")))
    hit = tg < tbest
    tbest = torch.where(hit, tg, tbest)
    checker = ((torch.floor(pg[..., 0] * 2) + torch.floor(pg[..., 1] * 2)) % 2)[..., None]
    nrm = torch.where(hit[..., None], torch.tensor([0.0, 0.0, 1.0]), nrm)
    alb = torch.where(hit[..., None], 0.15 + 0.55 * checker, alb)
    fg = torch.isfinite(tbest)
    pos = o + torch.where(fg, tbest, torch.zeros_like(tbest))[..., None] * d
    depth = torch.where(fg, tbest * (d * fwd).sum(-1), torch.zeros_like(tbest))
    return pos, nrm, alb, depth, d


def _ray_sphere(o, d, c, r):
    oc = o - c
    b = (oc * d).sum(-1)
    disc = b * b - ((oc * oc).sum(-1) - r * r)
    sq = disc.clamp_min(0).sqrt()
    t0, t1 = -b - sq, -b + sq
    t = torch.where(t0 > 1e-4, t0, t1)
    return torch.where((disc > 0) & (t > 1e-4), t, torch.full_like(t, float("inf")))


def _occluded(o, d):
    occ = torch.zeros(d.shape[:-1], dtype=torch.bool)
    for c, r, _ in SPHERES:
        occ |= torch.isfinite(_ray_sphere(o, d, torch.tensor(c), r))
    tg = -o[..., 2] / d[..., 2].clamp(max=-1e-9)
    pg = o + tg[..., None] * d
    occ |= (d[..., 2] < 0) & (tg > 1e-4) & (pg[..., :2].norm(dim=-1) < GROUND_R)
    return occ


def _frame(n):
    """Orthonormal tangent frame per normal [P,3] -> (t, b)."""
    a = torch.where(n[..., 2:3].abs() < 0.9, torch.tensor([0.0, 0.0, 1.0]), torch.tensor([1.0, 0.0, 0.0]))
    t = _normalize(torch.linalg.cross(a, n, dim=-1))
    return t, torch.linalg.cross(n, t, dim=-1)


def render_irradiance(pos, nrm, env: EnvMap, sampler, spp: int, gen: torch.Generator, chunk: int = 16):
    """MC estimate of E/pi = (1/pi) int L V cos over the hemisphere, per foreground point [P,3]; radiance
    = albedo * this. spp/2 cosine + spp/2 env samples, multi-sample balance heuristic."""
    P = pos.shape[0]
    half = max(spp // 2, 1)
    t, b = _frame(nrm)
    acc = torch.zeros(P, 3)
    origin = pos + 1e-4 * nrm
    for s0 in range(0, half, chunk):
        k = min(chunk, half - s0)
        u = torch.rand(P, k, 2, generator=gen)
        r, phi = u[..., 0].sqrt(), 2 * math.pi * u[..., 1]
        lz = (1 - u[..., 0]).clamp_min(0).sqrt()
        dc = (
            r[..., None] * (phi.cos()[..., None] * t[:, None] + phi.sin()[..., None] * b[:, None])
            + lz[..., None] * nrm[:, None]
        )
        de, pe, le = sampler.sample(torch.rand(P, k, 2, generator=gen))
        for d, lval in ((dc, None), (de, le)):
            cos = (d * nrm[:, None]).sum(-1)
            ok = cos > 0
            lv = env.lookup(d) if lval is None else lval
            pdf_c = cos.clamp_min(0) / math.pi
            pdf_e = sampler.pdf(d)
            denom = half * (pdf_c + pdf_e)
            vis = ~_occluded(origin[:, None].expand_as(d), d)
            f = (cos.clamp_min(0) / math.pi) * (ok & vis & (denom > 0))
            acc += (lv * (f / denom.clamp_min(1e-20))[..., None]).sum(1)
    return acc


def render(pos, nrm, alb, fg, env, sampler, spp, seed):
    gen = torch.Generator().manual_seed(seed)
    img = torch.zeros_like(pos)
    img[fg] = alb[fg] * render_irradiance(pos[fg], nrm[fg], env, sampler, spp, gen)
    return img


def _srgb(x):
    x = x.clamp(0, 1)
    return torch.where(x <= 0.0031308, 12.92 * x, 1.055 * x.clamp_min(1e-8) ** (1 / 2.4) - 0.055)


def psnr(img, ref, fg, scale):
    m = fg[..., None].expand_as(img)
    lin = (((img - ref) * scale)[m] ** 2).mean().item()
    srgb = ((_srgb(img * scale) - _srgb(ref * scale))[m] ** 2).mean().item()
    return -10 * math.log10(max(lin, 1e-20)), -10 * math.log10(max(srgb, 1e-20)), lin


def main() -> None:
    import argparse

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "results", "denoise_quality.json"))
    p.add_argument("--res", type=int, default=128)
    p.add_argument("--ref-spp", type=int, default=1024)
    p.add_argument("--envmap", default=os.path.join(ROOT, "assets", "envmaps", "courtyard.exr"))
    p.add_argument("--quick", action="store_true", help="64 px, 128 spp reference (smoke run)")
    args = p.parse_args()
    if args.quick:
        args.res, args.ref_spp = 64, 128
    torch.set_num_threads(max(torch.get_num_threads(), 1))
    t0 = time.time()
    env = EnvMap.from_file(args.envmap).resampled(128, 256)
    sampler = env.sampler()
    pos, nrm, alb, depth, view = gbuffer(args.res)
    fg = depth > 0
    # Background shows the env itself (as a renderer would); the filter leaves it untouched.
    bg = env.lookup(view)
    ref_a = render(pos, nrm, alb, fg, env, sampler, args.ref_spp // 2, seed=1000)
    ref_b = render(pos, nrm, alb, fg, env, sampler, args.ref_spp // 2, seed=2000)
    ref = 0.5 * (ref_a + ref_b)
    scale = 1.0 / torch.quantile(ref[fg].max(-1).values, 0.99).item()
    m = fg[..., None].expand_as(ref)
    ref_noise_mse = ((((ref_a - ref_b) * scale)[m] ** 2).mean() / 4).item()  # var of the mean of two halves
    t_ref = time.time() - t0

    variants = {
        "atrous5_demod": dict(albedo=alb, iterations=5),
        "atrous4_demod": dict(albedo=alb, iterations=4),
        "atrous3_demod": dict(albedo=alb, iterations=3),
        "atrous5_no_demod": dict(iterations=5),
        "wide_s2_demod": dict(albedo=alb, mode="wide", sigma_spatial=2.0),
        "wide_s4_demod": dict(albedo=alb, mode="wide", sigma_spatial=4.0),
    }
    rows, images = [], {}
    for nr in (4, 16, 64):
        noisy = render(pos, nrm, alb, fg, env, sampler, nr, seed=nr)
        row = {"Nr": nr}
        row["raw_psnr"], row["raw_psnr_srgb"], row["raw_mse"] = psnr(noisy, ref, fg, scale)
        images[(nr, "raw")] = noisy + bg * ~fg[..., None]
        for name, kw in variants.items():
            kw = dict(kw)
            a = kw.pop("albedo", None)
            out = denoise(noisy + bg * ~fg[..., None], depth, nrm, a, **kw)
            row[f"{name}_psnr"], row[f"{name}_psnr_srgb"], _ = psnr(out, ref, fg, scale)
            images[(nr, name)] = out
        rows.append(row)
        print({k: (round(v, 2) if isinstance(v, float) else v) for k, v in row.items()}, flush=True)
    by = {r["Nr"]: r for r in rows}
    goal = {
        "filtered_Nr16_atrous5_demod_psnr": by[16]["atrous5_demod_psnr"],
        "raw_Nr64_psnr": by[64]["raw_psnr"],
        "met": by[16]["atrous5_demod_psnr"] > by[64]["raw_psnr"],
        "best_filtered_Nr16": max(
            (v, k) for k, v in by[16].items() if k.endswith("_psnr") and k != "raw_psnr"
        ),
    }
    doc = {
        "benchmark": "denoise_quality",
        "scene": "3 diffuse spheres + checker ground disc, env "
        + os.path.basename(args.envmap)
        + " (128x256)",
        "res": args.res,
        "ref_spp": args.ref_spp,
        "ref_noise_mse_linear": ref_noise_mse,
        "ref_noise_psnr_linear": -10 * math.log10(max(ref_noise_mse, 1e-20)),
        "psnr": "linear radiance scaled so ref p99 = 1, foreground pixels; *_srgb: clipped sRGB",
        "filter_defaults": "sigma_z=1, sigma_n=128",
        "results": rows,
        "goal_Nr16_filtered_vs_Nr64_raw": goal,
        "seconds": time.time() - t0,
        "seconds_reference": t_ref,
    }
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    tmp = args.out + ".tmp"
    with open(tmp, "w") as f:
        json.dump(doc, f, indent=1)
    os.replace(tmp, args.out)
    print(json.dumps(goal))
    _figure(images, ref + bg * ~fg[..., None], scale, os.path.splitext(args.out)[0] + ".png", by)


def _figure(images, ref, scale, path, by):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    H = ref.shape[0]
    y0, y1, x0, x1 = int(0.35 * H), int(0.85 * H), int(0.1 * H), int(0.6 * H)  # sphere + shadow region
    cols = [("raw", "raw"), ("atrous5_demod", "a-trous 5, demod"), ("wide_s2_demod", "wide σ=2, demod")]
    fig, ax = plt.subplots(3, 4, figsize=(13, 10))
    for r, nr in enumerate((4, 16, 64)):
        for c, (key, label) in enumerate(cols):
            img = images[(nr, key)]
            ps = by[nr]["raw_psnr" if key == "raw" else f"{key}_psnr"]
            ax[r, c].imshow(_srgb(img[y0:y1, x0:x1] * scale).numpy())
            ax[r, c].set_title(f"Nr={nr} {label}: {ps:.1f} dB", fontsize=9)
        ax[r, 3].imshow(_srgb(ref[y0:y1, x0:x1] * scale).numpy())
        ax[r, 3].set_title("reference (crop)" if r else "reference", fontsize=9)
    ax[0, 3].imshow(_srgb(ref * scale).numpy())
    ax[0, 3].add_patch(plt.Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, color="r"))
    for a in ax.flat:
        a.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    print("figure:", path)


if __name__ == "__main__":
    main()
