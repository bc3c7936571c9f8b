"""RMSE against a high-sample reference vs wall time, for the native env-only estimators:
MIS (n_cos : n_ggx : n_light = 2 : 1 : 1, as the paper's 256/128/128), cosine-only and the
IRGS-style stratified uniform hemisphere, Nr in {4, ..., 512}, on a low-gloss and a glossy
material set under a sun-dominated (sunrise) and a diffuse-sky (courtyard) map.

Writes benchmarks/results/error_vs_time_<device>.{json,png,md}. CPU here (a few thousand
pixels), CUDA on the device (more pixels).
"""

from __future__ import annotations

import os
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))

from common import parser, time_fn, write_results  # noqa: E402
from shading_helpers import random_gbuffer  # noqa: E402

from irgspp.envmap import EnvMap  # noqa: E402
from irgspp.shading.native import shade_env_mis, shade_env_stratified  # noqa: E402

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
NR = [4, 8, 16, 32, 64, 128, 256, 512]
MATERIALS = {
    "low-gloss": dict(rough=(0.5, 1.0), metal=(0.0, 0.2)),
    "glossy": dict(rough=(0.05, 0.2), metal=(0.0, 1.0)),
}
MAPS = {"sunrise": "sun-dominated", "courtyard": "diffuse sky"}


def mis_counts(n: int) -> tuple[int, int, int]:
    return (n // 2, n // 4, n - n // 2 - n // 4)


def main() -> None:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--pixels", type=int, default=None)
    p.add_argument("--ref-spp", type=int, default=8192)
    args = p.parse_args()
    dev = torch.device(args.device)
    npix = args.pixels or (256 if args.quick else (1024 if dev.type == "cpu" else 65536))
    nrs = NR[:4] if args.quick else NR
    ref_spp = 1024 if args.quick else args.ref_spp
    rows = []
    for map_name, kind in MAPS.items():
        env = (
            EnvMap.from_file(os.path.join(ROOT, "assets", "envmaps", f"{map_name}.exr"))
            .resampled(128, 256)
            .to(dev)
        )
        sampler = env.sampler()
        for mat_name, rng_kw in MATERIALS.items():
            gb = {k: v.to(dev) for k, v in random_gbuffer(npix, 0, **rng_kw).items()}
            # Reference: MIS at ref_spp per pixel in two independent halves (their difference
            # bounds the reference's own error, reported as ref_rmse).
            halves = [
                shade_env_mis(
                    **gb, envmap=env, counts=mis_counts(ref_spp // 2), seed=10_000 + i, sampler=sampler
                )
                for i in range(2)
            ]
            ref = (halves[0] + halves[1]) / 2
            ref_rmse = float(((halves[0] - halves[1]) ** 2).mean().sqrt() / 2)
            for n in nrs:
                methods = {
                    "MIS": lambda n=n, gb=gb, env=env, sm=sampler: shade_env_mis(
                        **gb, envmap=env, counts=mis_counts(n), seed=1, sampler=sm
                    ),
                    "cosine": lambda n=n, gb=gb, env=env, sm=sampler: shade_env_mis(
                        **gb, envmap=env, counts=(n, 0, 0), seed=1, sampler=sm
                    ),
                    "stratified": lambda n=n, gb=gb, env=env: shade_env_stratified(
                        **gb, envmap=env, n_samples=n, seed=1
                    ),
                }
                for name, fn in methods.items():
                    t = time_fn(fn, dev, warmup=1, repeat=3)
                    est = fn()
                    rmse = float(((est - ref) ** 2).mean().sqrt())
                    rows.append(
                        {
                            "map": map_name,
                            "light": kind,
                            "materials": mat_name,
                            "method": name,
                            "Nr": n,
                            "ms": t["median_ms"],
                            "rmse": rmse,
                            "ref_rmse": ref_rmse,
                            "pixels": npix,
                        }
                    )
    tag = "quick" if args.quick else dev.type
    out = args.out or os.path.join(ROOT, "benchmarks", "results", f"error_vs_time_{tag}.json")
    doc = write_results(out, "error_vs_time", dev, rows, ref_spp=ref_spp, pixels=npix)
    goal = [r for r in rows if r["map"] == "sunrise" and r["materials"] == "glossy"]
    ratios = {}
    for n in nrs:
        m = next(r["rmse"] for r in goal if r["Nr"] == n and r["method"] == "MIS")
        s = next(r["rmse"] for r in goal if r["Nr"] == n and r["method"] == "stratified")
        ratios[n] = m / s
    print("Goal check (sunrise, glossy r<=0.2): RMSE(MIS)/RMSE(stratified) per Nr:", ratios)
    base = os.path.splitext(out)[0]
    with open(base + ".md", "w") as f:
        f.write(f"# RMSE vs time ({doc['device']}, {npix} pixels, reference {ref_spp} spp MIS)\n\n")
        f.write(
            "| map | materials | Nr | MIS ms | MIS RMSE | cosine ms | cosine RMSE | strat ms | strat RMSE |"
            " MIS/strat |\n|---|---|---|---|---|---|---|---|---|---|\n"
        )
        for map_name in MAPS:
            for mat_name in MATERIALS:
                for n in nrs:
                    g = {
                        r["method"]: r
                        for r in rows
                        if r["map"] == map_name and r["materials"] == mat_name and r["Nr"] == n
                    }
                    mi, co, st = g["MIS"], g["cosine"], g["stratified"]
                    f.write(
                        f"| {map_name} | {mat_name} | {n} | {mi['ms']:.1f} | {mi['rmse']:.4g} | "
                        f"{co['ms']:.1f} | {co['rmse']:.4g} | {st['ms']:.1f} | "
                        f"{st['rmse']:.4g} | {mi['rmse'] / st['rmse']:.3f} |\n"
                    )
        f.write(
            "\nReference self-error (half-difference RMSE): "
            + ", ".join(sorted({f"{r['map']}/{r['materials']}: {r['ref_rmse']:.3g}" for r in rows}))
            + "\n"
        )
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib missing: no plot")
        return
    fig, axes = plt.subplots(2, 2, figsize=(10, 8))
    for ax, (map_name, mat_name) in zip(axes.flat, [(m, k) for m in MAPS for k in MATERIALS], strict=True):
        for name in ("MIS", "cosine", "stratified"):
            rs = [
                r for r in rows if r["map"] == map_name and r["materials"] == mat_name and r["method"] == name
            ]
            ax.loglog([r["ms"] for r in rs], [r["rmse"] for r in rs], "o-", label=name)
        ax.set_title(f"{map_name} ({MAPS[map_name]}), {mat_name}")
        ax.set_xlabel("wall time [ms]")
        ax.set_ylabel("RMSE")
        ax.legend()
    fig.suptitle(f"RMSE vs time, {doc['device']}, {npix} px, Nr = {nrs[0]}..{nrs[-1]}")
    fig.tight_layout()
    fig.savefig(base + ".png", dpi=100)


if __name__ == "__main__":
    main()
