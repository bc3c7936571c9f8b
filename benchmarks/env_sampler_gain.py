"""What the env-light sampler's density buys (issue 5, bilinear-cell EnvSampler): on the
sun-dominated "sunrise" map (128x256, 56% of its power in one texel)

1. the per-light-sample relative variance of the sun term, Var[X] / E[X]^2 for X = g / p_light,
   g = f·cos θi·L_sun (channel mean; L_sun = the bilinear lookup of the sun texel alone), with
   the light sample conditioned on the sun's footprint (the four cells around its texel centre),
   by 32x32-per-texel midpoint quadrature over that footprint, for glossy pixels whose mirror
   direction lies 0.5-5 degrees from the sun (roughness 0.05-0.2, the pixels that dominate the
   MIS error). Also for the ideal density, exactly proportional to lum(lookup(ω)):
       relvar = (∫ p)(∫ g²/p)/(∫ g)² - 1   over the footprint;
2. RMSE of MIS at Nr = 16 (2:1:1) on the glossy set of benchmarks/error_vs_time.py (same pixels,
   seeds and probe): expected RMSE from the exact per-pixel variances (tests/mis_stats.py) with a
   95% bootstrap interval, the ratio to the stratified baseline, and the empirical RMSE against
   a MIS reference; plus the wall time of one MIS pass.

Writes benchmarks/results/env_sampler_gain_<device>.json. ``--quick`` shrinks everything.
Runs with the sampler of whatever checkout is on PYTHONPATH (the before/after comparison runs it
on both).
"""

from __future__ import annotations

import math
import os
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))

from common import parser, time_fn, write_results  # noqa: E402
from error_vs_time import MATERIALS, _reference  # noqa: E402
from mis_stats import bootstrap, expected_variance, mis_counts, rmse, rmse_ratio  # noqa: E402
from shading_helpers import random_gbuffer  # noqa: E402

from irgspp.envmap import EnvMap, uv_to_dir  # noqa: E402
from irgspp.numerics import luminance  # noqa: E402
from irgspp.shading.bsdf import eval_bsdf  # noqa: E402
from irgspp.shading.native import shade_env_mis  # noqa: E402
from irgspp.shading.sampling import frame_from_normal, to_local  # noqa: E402

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
SIZES = {  # (sun pixels, P_exp, P_emp, R, ref_spp, probe)
    "full": (256, 8192, 512, 16, 65536, (256, 128, 128)),
    "quick": (32, 512, 64, 4, 2048, (32, 16, 16)),
}


def _sun_texel(env: EnvMap) -> tuple[int, int]:
    th = (torch.arange(env.H, dtype=torch.float64) + 0.5) * math.pi / env.H
    w = luminance(env.data.double()) * torch.sin(th)[:, None]
    return divmod(int(w.argmax()), env.W)


def _sun_pixels(sun: torch.Tensor, p: int, seed: int = 8) -> dict:
    """Glossy shading points whose mirror direction is the sun rotated by 0.5-5 degrees."""
    g = torch.Generator().manual_seed(seed)
    delta = torch.deg2rad(torch.linspace(0.5, 5.0, p, dtype=torch.float64))
    axis = torch.nn.functional.normalize(
        torch.linalg.cross(sun.expand(p, 3), torch.randn(p, 3, generator=g, dtype=torch.float64)), dim=-1
    )
    refl = (
        sun * torch.cos(delta)[:, None]
        + torch.linalg.cross(axis, sun.expand(p, 3)) * torch.sin(delta)[:, None]
    )
    wo = torch.nn.functional.normalize(torch.randn(p, 3, generator=g, dtype=torch.float64), dim=-1)
    wo = torch.where((wo @ sun)[:, None] < -0.3, -wo, wo)
    return {
        "normal": torch.nn.functional.normalize(refl + wo, dim=-1),
        "wo": wo,
        "albedo": torch.rand(p, 3, generator=g, dtype=torch.float64),
        "roughness": 0.05 + 0.15 * torch.rand(p, generator=g, dtype=torch.float64),
        "metallic": torch.rand(p, generator=g, dtype=torch.float64),
    }


def sun_term_relvar(env: EnvMap, sampler, p: int, sub: int = 32) -> dict:
    h, w = env.H, env.W
    i0, j0 = _sun_texel(env)
    sun = uv_to_dir(torch.tensor([(j0 + 0.5) / w, (i0 + 0.5) / h], dtype=torch.float64))
    # footprint of the sun texel's bilinear hat: texel centres i0-1 .. i0+1, j0-1 .. j0+1
    f = (torch.arange(2 * sub, dtype=torch.float64) + 0.5) / sub  # [0, 2) in texel units
    vv, uu = torch.meshgrid((i0 - 0.5 + f) / h, (j0 - 0.5 + f) / w, indexing="ij")
    d = uv_to_dir(torch.stack((uu, vv), -1)).reshape(-1, 3)
    dom = (torch.sin(math.pi * vv) * (2 * math.pi / (w * sub)) * (math.pi / (h * sub))).reshape(-1)
    only = torch.zeros_like(env.data)
    only[i0, j0] = env.data[i0, j0]
    l_sun = EnvMap(only).lookup(d.float()).double()  # [n, 3]
    p_ours = sampler.pdf(d.float()).double()
    p_ideal = luminance(env.lookup(d.float()).double())  # any scale: relvar is scale-free
    gb = _sun_pixels(sun, p)
    n = gb["normal"]
    t, b = frame_from_normal(n)
    wo_l = to_local(gb["wo"], t, b, n)[:, None]  # [p, 1, 3]
    wi_l = to_local(d[None], t[:, None], b[:, None], n[:, None])  # [p, n, 3]
    fc = eval_bsdf(wo_l, wi_l, gb["albedo"][:, None], gb["roughness"][:, None], gb["metallic"][:, None])
    g = (fc * l_sun[None]).mean(-1)  # [p, n]
    out = {}
    for name, pdf in (("sampler", p_ours), ("ideal", p_ideal)):
        ok = pdf > 0
        ip = (pdf * dom).sum()
        ig = (g * dom).sum(-1)
        ig2 = torch.where(ok, g * g / torch.where(ok, pdf, torch.ones_like(pdf)), torch.zeros_like(g))
        ig2 = (ig2 * dom).sum(-1)
        rv = ip * ig2 / ig**2 - 1
        lost = (torch.where(ok, torch.zeros_like(g), g) * dom).sum(-1) / ig  # mass with pdf 0
        out[name] = {
            "relvar_mean": float(rv.mean()),
            "relvar_median": float(rv.median()),
            "uncovered_fraction_max": float(lost.max()),
        }
    out["sun_texel"] = [i0, j0]
    out["sun_probability"] = float((p_ours * dom).sum())
    return out


def mis_rmse_nr16(env: EnvMap, sampler, dev, p_exp, p_emp, reps, ref_spp, probe) -> dict:
    gb_all = {k: v.to(dev) for k, v in random_gbuffer(p_exp, 1, **MATERIALS["glossy"]).items()}
    gb = {k: v[:p_emp].contiguous() for k, v in gb_all.items()}
    ev = expected_variance(gb_all, env, sampler, [16], probe=probe, chunk=512)
    e, elo, ehi = bootstrap(rmse, [ev["MIS"][0]])
    r, rlo, rhi = bootstrap(rmse_ratio, [ev["MIS"], ev["stratified"]])
    ref, ref_se = _reference(gb, env, sampler, ref_spp)

    def fn(seed):
        return shade_env_mis(**gb, envmap=env, counts=mis_counts(16), seed=seed, sampler=sampler)

    t = time_fn(lambda: fn(1), dev, warmup=2, repeat=5)
    sq = torch.stack([((fn(1000 + k).double() - ref) ** 2).mean(-1) for k in range(reps)])
    m, mlo, mhi = bootstrap(rmse, [sq.mean(0)])
    per_pixel = {"var_mis_expected": ev["MIS"][0].cpu(), "sq_err_empirical": sq.mean(0).cpu()}
    return per_pixel, {
        "rmse_expected": float(e),
        "rmse_expected_ci": [float(elo), float(ehi)],
        "ratio_to_stratified_expected": float(r[0]),
        "ratio_to_stratified_expected_ci": [float(rlo[0]), float(rhi[0])],
        "rmse_empirical": float(m),
        "rmse_empirical_ci": [float(mlo), float(mhi)],
        "ref_se": ref_se,
        "ms_mis_pass_min": t["min_ms"],
        "pixels_expected": p_exp,
        "pixels_empirical": p_emp,
        "reps": reps,
    }


def main() -> None:
    p = parser(__doc__.splitlines()[0])
    p.add_argument(
        "--dump", default=None, help="save the per-pixel squared errors here (.pt), for paired comparisons"
    )
    args = p.parse_args()
    dev = torch.device(args.device)
    n_sun, p_exp, p_emp, reps, ref_spp, probe = SIZES["quick" if args.quick else "full"]
    env = EnvMap.from_file(os.path.join(ROOT, "assets", "envmaps", "sunrise.exr")).resampled(128, 256)
    sampler = env.sampler()
    sun = sun_term_relvar(env, sampler, n_sun)
    print("sun term:", sun, flush=True)
    envd = env.to(dev)
    per_pixel, res = mis_rmse_nr16(envd, envd.sampler(), dev, p_exp, p_emp, reps, ref_spp, probe)
    if args.dump:
        torch.save(per_pixel, args.dump)
    print("MIS Nr=16 sunrise/glossy:", res, flush=True)
    tag = "quick" if args.quick else dev.type
    out = args.out or os.path.join(ROOT, "benchmarks", "results", f"env_sampler_gain_{tag}.json")
    rows = [{"measure": "sun_term_" + k, **v} for k, v in sun.items() if isinstance(v, dict)]
    rows.append({"measure": "mis_nr16_sunrise_glossy", **res})
    write_results(
        out, "env_sampler_gain", dev, rows, sun_texel=sun["sun_texel"], sun_probability=sun["sun_probability"]
    )


if __name__ == "__main__":
    main()
