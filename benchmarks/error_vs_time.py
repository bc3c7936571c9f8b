"""Error against run time of the native env-only estimators: MIS (n_cos : n_ggx : n_light =
2 : 1 : 1, as the paper's 256/128/128), cosine-only and the IRGS-style stratified uniform
hemisphere, Nr in {4, ..., 512}, on a low-gloss (r in [0.5, 1], metallic in [0, 0.2]) and a
glossy (r in [0, 0.2], metallic in [0, 1]) material set under a sun-dominated (sunrise) and a
diffuse-sky (courtyard) map. Shading points: normals uniform on the sphere, views uniform over
the hemisphere the normal faces, albedo U(0, 1)^3 (tests/shading_helpers.random_gbuffer).

Two error measurements, because the errors are heavy-tailed (a few pixels reflect the sun in
their lobe; a stratified sample rarely hits sun ∩ lobe, but then enormously):

- expected RMSE = sqrt(mean over P_exp pixels of each pixel's exact variance), from the closed
  forms of tests/mis_stats.py (= infinitely many seeds per pixel), with a 95% bootstrap interval
  over pixels. This is the statistically sound number and the one the goal of issue 5 is
  checked on.
- empirical RMSE against a reference over P_emp pixels x R seeds, with a 95% bootstrap interval
  over pixels, and the spread of the single-seed ("one render") ratio over the R seeds. The
  reference is MIS at ref_spp samples per pixel in 32 independent parts; its own standard error
  (rms over pixels and channels) is reported next to the smallest RMSE it is compared with.

Wall time is one pass over the P_emp pixels. Writes benchmarks/results/error_vs_time_<device>
.{json,md,png}. ``--device cpu`` takes ~5-10 min on 2 cores; ``--device cuda`` uses more pixels.
"""

from __future__ import annotations

import os
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))

from common import parser, time_fn, write_results  # noqa: E402
from mis_stats import bootstrap, expected_variance, material_subsets, mis_counts, rmse, rmse_ratio  # noqa: E402
from shading_helpers import random_gbuffer  # noqa: E402

from irgspp.envmap import EnvMap, uv_to_dir  # noqa: E402
from irgspp.shading.native import shade_env_mis, shade_env_stratified  # noqa: E402

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
NR = [4, 8, 16, 32, 64, 128, 256, 512]
MATERIALS = {
    "low-gloss": dict(rough=(0.5, 1.0), metal=(0.0, 0.2)),
    "glossy": dict(rough=(0.0, 0.2), metal=(0.0, 1.0)),
}
MAPS = {"sunrise": "sun-dominated", "courtyard": "diffuse sky"}
METHODS = ("MIS", "cosine", "stratified")
GOAL = ("sunrise", "glossy")
REF_COPIES = 32
# (P_emp, R, P_exp, ref_spp, probe per pass) per device kind; --quick overrides.
SIZES = {
    "cpu": (512, 16, 8192, 65536, (256, 128, 128)),
    "cuda": (4096, 64, 131072, 1_048_576, (256, 128, 128)),
    "quick": (64, 4, 256, 2048, (32, 16, 16)),
}


def _estimator(method: str, n: int, gb: dict, env, sampler):
    if method == "MIS":
        return lambda seed: shade_env_mis(**gb, envmap=env, counts=mis_counts(n), seed=seed, sampler=sampler)
    if method == "cosine":
        return lambda seed: shade_env_mis(**gb, envmap=env, counts=(n, 0, 0), seed=seed, sampler=sampler)
    return lambda seed: shade_env_stratified(**gb, envmap=env, n_samples=n, seed=seed)


def _reference(gb: dict, env, sampler, spp: int):
    """MIS at spp samples per pixel as REF_COPIES independent copies of each pixel (distinct RNG
    pixel ids) in one launch, so a GPU runs P x REF_COPIES threads rather than P long ones.
    Returns (mean [P, 3] float64, rms standard error over pixels and channels)."""
    P = gb["normal"].shape[0]
    rep = {k: v.repeat(REF_COPIES, *([1] * (v.dim() - 1))) for k, v in gb.items()}
    per = mis_counts(max(4, spp // REF_COPIES))
    est = shade_env_mis(**rep, envmap=env, counts=per, seed=10_000, sampler=sampler).double()
    copies = est.reshape(REF_COPIES, P, 3)
    se = copies.var(0) / REF_COPIES
    return copies.mean(0), float(se.mean().sqrt())


def _sun_direction(env) -> torch.Tensor:
    i, j = divmod(int(env.sampler().texel_probabilities().argmax()), env.W)
    return uv_to_dir(torch.tensor([(j + 0.5) / env.W, (i + 0.5) / env.H], dtype=torch.float64))


def main() -> None:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--pixels", type=int, default=None, help="P_emp: pixels of the empirical measurement")
    p.add_argument("--reps", type=int, default=None, help="R: seeds per pixel of the empirical measurement")
    p.add_argument(
        "--exp-pixels", type=int, default=None, help="P_exp: pixels of the expected-RMSE measurement"
    )
    p.add_argument("--ref-spp", type=int, default=None)
    args = p.parse_args()
    dev = torch.device(args.device)
    p_emp, reps, p_exp, ref_spp, probe = SIZES[
        "quick" if args.quick else ("cuda" if dev.type == "cuda" else "cpu")
    ]
    p_emp, reps = args.pixels or p_emp, args.reps or reps
    p_exp, ref_spp = max(args.exp_pixels or p_exp, p_emp), args.ref_spp or ref_spp
    nrs = NR[:4] if args.quick else NR
    chunk = 4096 if dev.type == "cuda" else 512
    rows, goal, subsets, refs = [], [], [], {}
    for map_name, kind in MAPS.items():
        env = (
            EnvMap.from_file(os.path.join(ROOT, "assets", "envmaps", f"{map_name}.exr"))
            .resampled(128, 256)
            .to(dev)
        )
        sampler = env.sampler()
        for mi, (mat_name, rng_kw) in enumerate(MATERIALS.items()):
            print(f"{map_name} / {mat_name} ...", flush=True)
            gb_all = {k: v.to(dev) for k, v in random_gbuffer(p_exp, mi, **rng_kw).items()}
            gb = {k: v[:p_emp].contiguous() for k, v in gb_all.items()}
            ev = expected_variance(gb_all, env, sampler, nrs, probe=probe, chunk=chunk)
            ref, ref_se = _reference(gb, env, sampler, ref_spp)
            refs[f"{map_name}/{mat_name}"] = ref_se
            emp = {}  # method -> [Nr, R, P] squared error per seed and pixel (channel mean)
            for method in METHODS:
                per_nr = []
                for i, n in enumerate(nrs):
                    fn = _estimator(method, n, gb, env, sampler)
                    # The fastest of 5 passes: medians on a shared CPU measure the neighbours' load.
                    t = time_fn(lambda fn=fn: fn(1), dev, warmup=2, repeat=5)
                    sq = torch.stack([((fn(1000 + r).double() - ref) ** 2).mean(-1) for r in range(reps)])
                    per_nr.append(sq)
                    e, elo, ehi = bootstrap(rmse, [ev[method][i]])
                    # The same closed form on the empirical pixels only: must match the empirical
                    # RMSE where the errors are light-tailed (MIS), and shows what pixel sampling does.
                    e_emp = float(ev[method][i, :p_emp].mean().clamp_min(0).sqrt())
                    m, mlo, mhi = bootstrap(rmse, [sq.mean(0)])
                    rows.append(
                        {
                            "map": map_name,
                            "light": kind,
                            "materials": mat_name,
                            "method": method,
                            "Nr": n,
                            "ms": t["min_ms"],
                            "ms_median": t["median_ms"],
                            "rmse_expected": float(e),
                            "rmse_expected_ci": [float(elo), float(ehi)],
                            "rmse_expected_on_empirical_pixels": e_emp,
                            "rmse_empirical": float(m),
                            "rmse_empirical_ci": [float(mlo), float(mhi)],
                            "ref_se": ref_se,
                            "pixels_expected": p_exp,
                            "pixels_empirical": p_emp,
                            "reps": reps,
                        }
                    )
                emp[method] = torch.stack(per_nr)
            # MIS / stratified ratios for every map and material set (the goal is sunrise/glossy).
            vm, vs = ev["MIS"], ev["stratified"]
            pt, lo, hi = bootstrap(rmse_ratio, [vm, vs])
            rank = vs[nrs.index(16)]  # the 1% of pixels of largest stratified variance at Nr = 16
            keep = rank < torch.quantile(rank, 0.99)
            tp, tlo, thi = bootstrap(rmse_ratio, [vm, vs], mask=keep)
            em, es = emp["MIS"].mean(1), emp["stratified"].mean(1)  # [Nr, P]
            ep, elo, ehi = bootstrap(rmse_ratio, [em, es])
            single = (emp["MIS"].mean(-1) / emp["stratified"].mean(-1)).sqrt()  # [Nr, R]
            sq = torch.quantile(
                single, torch.tensor([0.05, 0.5, 0.95], dtype=single.dtype, device=dev), dim=-1
            )
            for i, n in enumerate(nrs):
                goal.append(
                    {
                        "map": map_name,
                        "materials": mat_name,
                        "Nr": n,
                        "ratio_expected": float(pt[i]),
                        "ratio_expected_ci": [float(lo[i]), float(hi[i])],
                        "ratio_expected_trimmed": float(tp[i]),
                        "ratio_expected_trimmed_ci": [float(tlo[i]), float(thi[i])],
                        "ratio_empirical": float(ep[i]),
                        "ratio_empirical_ci": [float(elo[i]), float(ehi[i])],
                        "ratio_single_seed_q05_q50_q95": [float(sq[0, i]), float(sq[1, i]), float(sq[2, i])],
                    }
                )
            if (map_name, mat_name) == GOAL:
                i16 = nrs.index(16)
                for name, mask in material_subsets(gb_all, _sun_direction(env)).items():
                    if int(mask.sum()) < 50:
                        continue
                    s_pt, s_lo, s_hi = bootstrap(rmse_ratio, [vm[i16], vs[i16]], mask=mask)
                    px = (vm[i16, mask].clamp_min(0) / vs[i16, mask].clamp_min(1e-30)).sqrt()
                    subsets.append(
                        {
                            "subset": name,
                            "pixels": int(mask.sum()),
                            "ratio_expected": float(s_pt),
                            "ratio_expected_ci": [float(s_lo), float(s_hi)],
                            "per_pixel_sd_ratio_median": float(px.median()),
                            "per_pixel_fraction_above_quarter": float((px > 0.25).double().mean()),
                        }
                    )
    tag = "quick" if args.quick else dev.type
    out = args.out or os.path.join(ROOT, "benchmarks", "results", f"error_vs_time_{tag}.json")
    sizes = dict(pixels_expected=p_exp, pixels_empirical=p_emp, reps=reps, ref_spp=ref_spp, probe=list(probe))
    doc = write_results(
        out, "error_vs_time", dev, rows, goal=goal, goal_subsets_nr16=subsets, ref_se=refs, **sizes
    )
    _write_md(os.path.splitext(out)[0] + ".md", doc, nrs)
    _plot(os.path.splitext(out)[0] + ".png", doc, nrs)


def _fmt_ci(v, ci) -> str:
    return f"{v:.4g} [{ci[0]:.3g}, {ci[1]:.3g}]"


def _write_md(path: str, doc: dict, nrs) -> None:
    rows, goal = doc["results"], doc["goal"]
    ref_rel = max(
        se / min(r["rmse_empirical"] for r in rows if f"{r['map']}/{r['materials']}" == key)
        for key, se in doc["ref_se"].items()
    )
    with open(path, "w") as f:
        f.write(
            f"# Shading error vs time ({doc['device']})\n\n`{doc['command']}`, {doc['date']}\n\n"
            f"- expected RMSE: exact per-pixel variance (tests/mis_stats.py) over {doc['pixels_expected']} "
            f"pixels, probe 2 x {tuple(doc['probe'])}; [95% bootstrap interval over pixels]\n"
            f"- empirical RMSE: {doc['pixels_empirical']} pixels x {doc['reps']} seeds against a reference "
            f"of {doc['ref_spp']} spp MIS ({REF_COPIES} independent parts); "
            "[95% bootstrap interval over pixels]\n"
            f"- reference standard error (rms over pixels, channels): "
            + ", ".join(f"{k} {v:.3g}" for k, v in doc["ref_se"].items())
            + f" (at most {ref_rel:.3g} of the smallest empirical RMSE it is compared with)"
            + "\n- ms: fastest of 5 passes over the empirical pixel set\n\n"
        )
        f.write(
            "## RMSE(MIS) / RMSE(stratified) at equal Nr (goal of issue 5: <= 1/4 for sunrise / glossy)\n\n"
            "Expected: exact variances, [95% bootstrap over pixels]; without top-1%: the same without the "
            "1% of pixels of largest stratified variance at Nr = 16; empirical: against the reference; "
            "one seed: the ratio of single-seed RMSEs over the empirical pixel set, quantiles over seeds.\n\n"
        )
        f.write(
            "| map | materials | Nr | expected ratio | without top-1% strat pixels | empirical ratio |"
            " one seed: 5% / 50% / 95% |\n|---|---|---|---|---|---|---|\n"
        )
        for g in goal:
            q = g["ratio_single_seed_q05_q50_q95"]
            cells = [
                g["map"],
                g["materials"],
                str(g["Nr"]),
                _fmt_ci(g["ratio_expected"], g["ratio_expected_ci"]),
                _fmt_ci(g["ratio_expected_trimmed"], g["ratio_expected_trimmed_ci"]),
                _fmt_ci(g["ratio_empirical"], g["ratio_empirical_ci"]),
                f"{q[0]:.3g} / {q[1]:.3g} / {q[2]:.3g}",
            ]
            f.write("| " + " | ".join(cells) + " |\n")
        if doc["goal_subsets_nr16"]:
            f.write(
                f"\n### Subsets of {GOAL[0]} / {GOAL[1]} at Nr = 16 (expected RMSE ratio)\n\n"
                "| subset | pixels | ratio | per-pixel sd ratio: median | per-pixel: fraction > 1/4 |\n"
                "|---|---|---|---|---|\n"
            )
            for s in doc["goal_subsets_nr16"]:
                cells = [
                    s["subset"],
                    str(s["pixels"]),
                    _fmt_ci(s["ratio_expected"], s["ratio_expected_ci"]),
                    f"{s['per_pixel_sd_ratio_median']:.3f}",
                    f"{s['per_pixel_fraction_above_quarter']:.3f}",
                ]
                f.write("| " + " | ".join(cells) + " |\n")
        f.write(
            "\n## RMSE per method\n\n"
            "| map | materials | Nr | method | ms | expected RMSE | expected, empirical pixels only |"
            " empirical RMSE |\n|---|---|---|---|---|---|---|---|\n"
        )
        for r in rows:
            f.write(
                f"| {r['map']} | {r['materials']} | {r['Nr']} | {r['method']} | {r['ms']:.1f} | "
                f"{_fmt_ci(r['rmse_expected'], r['rmse_expected_ci'])} | "
                f"{r['rmse_expected_on_empirical_pixels']:.4g} | "
                f"{_fmt_ci(r['rmse_empirical'], r['rmse_empirical_ci'])} |\n"
            )


def _plot(path: str, doc: dict, nrs) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib missing: no plot")
        return
    rows = doc["results"]
    fig, axes = plt.subplots(2, 2, figsize=(11, 8.5))
    for ax, (map_name, mat_name) in zip(axes.flat, [(m, k) for m in MAPS for k in MATERIALS], strict=True):
        for c, name in zip(("C0", "C1", "C2"), METHODS, strict=True):
            rs = [
                r for r in rows if r["map"] == map_name and r["materials"] == mat_name and r["method"] == name
            ]
            x = [r["ms"] for r in rs]
            y = [r["rmse_expected"] for r in rs]
            yerr = [[r["rmse_expected"] - r["rmse_expected_ci"][0] for r in rs]]
            yerr.append([r["rmse_expected_ci"][1] - r["rmse_expected"] for r in rs])
            ax.errorbar(x, y, yerr=yerr, fmt="o-", color=c, label=f"{name} expected", capsize=2)
            ax.loglog(
                x, [r["rmse_empirical"] for r in rs], "x--", color=c, alpha=0.6, label=f"{name} empirical"
            )
        ax.set_title(f"{map_name} ({MAPS[map_name]}), {mat_name}")
        ax.set_xlabel("wall time [ms]")
        ax.set_ylabel("RMSE")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.legend(fontsize=7)
    fig.suptitle(
        f"RMSE vs time, {doc['device']}; expected: {doc['pixels_expected']} px exact variance, "
        f"empirical: {doc['pixels_empirical']} px x {doc['reps']} seeds; Nr = {nrs[0]}..{nrs[-1]}",
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    main()
