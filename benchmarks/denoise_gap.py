"""Relighting quality gap: PSNR of 16 spp (8/4/4) + denoiser vs the raw 512-spp render, both against
the converged image, at several resolutions (issue 9's goal: within 0.3 dB at 800x800).

Scene: bench_relight's bumpy metallic/dielectric sphere over a ground quad (quick size: 20k
triangles, 20k splats; the G-buffer is rasterized from the splats), lit by bench_relight's sky +
one-texel sun at 256x512 (``--env bench``) or a map of assets/envmaps resampled to 256x512
(``--env sunrise``). Renders: the fused relight kernel (CPU), spp = n split 2/1/1 (n/2 cosine,
n/4 GGX, n/4 light), cached on disk (``--cache``) so reruns and new denoiser settings cost no
rendering.

Metric (bench_relight's): sRGB of radiance × exposure clipped to [0, 1] (exposure: the reference's
99th percentile of the max channel over the foreground is 1), squared error over foreground pixels
and channels. A finite-spp reference has its own noise, which biases every PSNR low (the 512-spp one
most), so the MSE against the *converged* image T is estimated without rendering it: with two
independent unbiased references R1, R2 (independent of X too),

    E[(X - R1)·(X - R2)] = E[(X - T)²]        (cross terms have zero mean),

per pixel and channel, in sRGB space (exact in linear space; the sRGB bias is O(σ_R⁴)). Its spread
over P pixels is ~σ_R²/√P, so large images need fewer reference samples. The raw 512-spp MSE is the
references' own variance scaled by N_ref/512 (E|R1 - R2|²/2 · N_ref/512); where a real 512-spp
render is cached (≤ 256²) its cross-estimate is reported too. The *denoised* 512-spp render is also
estimated from the references, since the filter F is linear in the radiance (fixed guides):
E|F(R1) - T|² = E|F(R1) - R2|² - E|R1 - R2|²/2, and its residual variance E|F(R1) - F(R2)|²/2
scales with N_ref/512 (checked against real 512-spp renders at 128² and 256²: within 0.3 dB).

Pipelines: "raw"; "split" (the library default, ``finish(denoise_mode="split")``: diffuse /
direct specular / indirect specular layers demodulated by (1-m)·albedo, the split-sum prediction
(F0·A+B)·Lpref and F0·A+B, one packed cascade, ``default_denoise_iterations`` passes); "previous"
(what the library did before: diffuse / albedo + specular filtered as is, passes from the previous
rule ``round(log2(0.045·min(H,W) + 1))`` clamped to [1, 5]).

    python benchmarks/denoise_gap.py --out benchmarks/results/denoise_gap_cpu.json   # CPU, ~1 h cold
    python benchmarks/denoise_gap.py --quick                                          # seconds
Writes the JSON and a PNG (PSNR vs spp per resolution) next to it.
"""

from __future__ import annotations

import math
import os
import sys
import time

import torch

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, os.path.join(ROOT, "tests"))
sys.path.insert(0, HERE)
sys.path.insert(0, ROOT)

from bench_relight import build_scene  # noqa: E402
from common import parser, write_results  # noqa: E402
from relight_helpers import look_camera, sky_sun_env  # noqa: E402

from irgspp.envmap import EnvMap  # noqa: E402
from irgspp.render.relight import (  # noqa: E402
    GBuffer,
    RelightEnv,
    _specular_factors,
    default_denoise_iterations,
    finish,
    gbuffer_from_gaussians,
    shade_gbuffer,
)

ENV_SIZE = (256, 512)
EYE, TARGET, FOV = (2.6, -2.9, 1.5), (0.0, 0.0, -0.2), 45.0
# Per resolution: reference spp (two independent renders) and the spp ladder of the plot. Fewer
# reference samples at larger sizes: the estimator's spread falls with √P (module docstring).
RES_CONFIG = {
    128: dict(ref=512, ladder=(4, 8, 16, 32, 64, 128)),
    256: dict(ref=512, ladder=(4, 8, 16, 32, 64, 128)),
    400: dict(ref=256, ladder=(4, 8, 16, 32, 64, 128)),
    800: dict(ref=128, ladder=(4, 8, 16, 32, 64)),
}
QUICK_CONFIG = {48: dict(ref=32, ladder=(4, 16))}
SEEDS_16 = (16, 17)  # 16 spp: two independent frames, MSE averaged
REF_SEEDS = (1000, 1001)
SEED_512 = 500
GOAL_DB = 0.3


def counts_for(n: int) -> tuple[int, int, int]:
    return (n - 2 * (n // 4), n // 4, n // 4)


def previous_iterations(h: int, w: int) -> int:
    """The library's à-trous depth rule before this study (footprint 9% of the shorter side)."""
    return int(min(max(round(math.log2(0.045 * min(h, w) + 1.0)), 1), 5))


class Scene:
    """One (env, resolution): G-buffer, mesh, prepared light and a disk cache of renders."""

    def __init__(self, env_name: str, res: int, cache_dir: str):
        self.res = res
        self.cache = os.path.join(cache_dir, f"{env_name}_{res}")
        os.makedirs(self.cache, exist_ok=True)
        self.mesh, gs = build_scene("cpu", 5, 20_000, 8)
        if env_name == "bench":
            self._envmap = sky_sun_env(ENV_SIZE[0], sun=1e3)
        else:
            path = os.path.join(ROOT, "assets", "envmaps", env_name + ".exr")
            self._envmap = EnvMap.from_file(path).resampled(*ENV_SIZE)
        self._env = None
        gpath = os.path.join(self.cache, "gbuffer.pt")
        if os.path.exists(gpath):
            self.gb = GBuffer(**torch.load(gpath))
        else:
            cam = look_camera(res, res, eye=EYE, target=TARGET, fov_deg=FOV)
            self.gb = gbuffer_from_gaussians(gs, cam)
            _save(dict(self.gb.__dict__), gpath)
        self.mask = self.gb.mask

    @property
    def env(self) -> RelightEnv:
        if self._env is None:
            self._env = RelightEnv(self._envmap)
        return self._env

    def has(self, n: int, seed: int) -> bool:
        return os.path.exists(self._path(n, seed))

    def _path(self, n: int, seed: int) -> str:
        return os.path.join(self.cache, f"spp{n}_seed{seed}.pt")

    def render(self, n: int, seed: int) -> dict[str, torch.Tensor]:
        path = self._path(n, seed)
        if os.path.exists(path):
            out = torch.load(path)
            if "specular_albedo" not in out:
                # A render cached before the kernel wrote the split-sum factors: they are sample-free
                # G-buffer lookups, computed here by the torch twin of the kernel's.
                out.update(_specular_factors(self.gb, self.env))
                _save(out, path)
            return out
        t0 = time.perf_counter()
        out = shade_gbuffer(self.gb, self.mesh, self.env, counts_for(n), seed=seed)
        out = {k: v.contiguous() for k, v in out.items()}
        _save(out, path)
        print(f"  rendered {self.res}² {n} spp seed {seed}: {time.perf_counter() - t0:.1f} s", flush=True)
        return out


def _save(obj, path: str) -> None:
    tmp = path + ".tmp"
    torch.save(obj, tmp)
    os.replace(tmp, path)


def total(r: dict[str, torch.Tensor]) -> torch.Tensor:
    return r["direct"] + r["indirect"]


def srgb(x: torch.Tensor) -> torch.Tensor:
    x = x.clamp(0.0, 1.0)
    return torch.where(x <= 0.0031308, 12.92 * x, 1.055 * x.clamp_min(1e-12) ** (1 / 2.4) - 0.055)


class Metric:
    """MSE against the converged image from two independent references (module docstring)."""

    def __init__(self, ref_a: torch.Tensor, ref_b: torch.Tensor, mask: torch.Tensor, n_ref: int):
        self.mask, self.n_ref = mask, n_ref
        ref = 0.5 * (ref_a + ref_b)
        self.expo = 1.0 / max(float(torch.quantile(ref[mask].amax(-1).double(), 0.99)), 1e-6)
        self.sa = self._s(ref_a)
        self.sb = self._s(ref_b)

    def _s(self, x: torch.Tensor) -> torch.Tensor:
        return srgb(x[self.mask].double() * self.expo)

    def mse(self, x: torch.Tensor) -> float:
        sx = self._s(x)
        return float(((sx - self.sa) * (sx - self.sb)).mean())

    def mse_filtered(self, fa: torch.Tensor, fb: torch.Tensor, spp: int) -> float:
        """MSE of the denoised render at ``spp`` from F(Ra), F(Rb) of the references (F linear):
        E|F(Ra) - T|² = E|F(Ra) - Rb|² - E|Ra - Rb|²/2, and F's residual variance scales 1/spp."""
        f1, f2 = self._s(fa), self._s(fb)
        mse_ref = float(((f1 - self.sb) ** 2).mean() - ((self.sa - self.sb) ** 2).mean() / 2)
        var_ref = float(((f1 - f2) ** 2).mean() / 2)
        return mse_ref - (1.0 - self.n_ref / spp) * var_ref

    def mse_raw(self, spp: int) -> float:
        """MSE of a raw render at spp from the references' spread (E|Ra - Rb|²/2 at n_ref, × n_ref/spp)."""
        return float(((self.sa - self.sb) ** 2).mean() / 2) * self.n_ref / spp


def psnr(mse: float) -> float:
    return -10.0 * math.log10(max(mse, 1e-20))


def denoised(
    scene: Scene, shaded: dict, pipeline: str, spp: int, iterations: int | None = None
) -> torch.Tensor:
    """The library's denoiser as relight() runs it for a frame of ``spp`` samples per pixel."""
    h, w = scene.gb.shape
    if pipeline == "previous":
        opts = {"iterations": previous_iterations(h, w)}
        return finish(scene.gb, shaded, True, "demodulate", denoise_options=opts).radiance
    opts = None if iterations is None else {"iterations": iterations}
    return finish(scene.gb, shaded, True, "split", denoise_options=opts, spp=spp).radiance


def study(env_name: str, res: int, cfg: dict, cache: str) -> dict:
    t0 = time.perf_counter()
    sc = Scene(env_name, res, cache)
    n_ref = cfg["ref"]
    ref_frames = [sc.render(n_ref, s) for s in REF_SEEDS]
    refs = [total(r) for r in ref_frames]
    m = Metric(refs[0], refs[1], sc.mask, n_ref)
    row = {"res": res, "env": env_name, "foreground_px": int(sc.mask.sum()), "ref": f"2 x {n_ref} spp"}
    row["psnr_512_raw"] = psnr(m.mse_raw(512))
    # The 512-spp frame's filter (its default depth) applied to the references.
    f512 = [denoised(sc, r, "split", 512) for r in ref_frames]
    row["psnr_512_split_est"] = psnr(m.mse_filtered(*f512, 512))
    if sc.has(512, SEED_512):
        r512 = sc.render(512, SEED_512)
        row["psnr_512_raw_rendered"] = psnr(m.mse(total(r512)))
        row["psnr_512_split"] = psnr(m.mse(denoised(sc, r512, "split", 512)))
    curves = {"raw": {}, "split": {}, "previous": {}}
    for n in cfg["ladder"]:
        seeds = SEEDS_16 if n == 16 else (n,)
        frames = [sc.render(n, s) for s in seeds]
        for name in curves:
            errs = [m.mse(total(f) if name == "raw" else denoised(sc, f, name, n)) for f in frames]
            curves[name][n] = psnr(sum(errs) / len(errs))
    frames16 = [sc.render(16, s) for s in SEEDS_16]
    sweep = {}
    for it in range(1, 6):
        errs = [m.mse(denoised(sc, f, "split", 16, it)) for f in frames16]
        sweep[it] = psnr(sum(errs) / len(errs))
    h, w = sc.gb.shape
    row.update(
        psnr_16_raw=curves["raw"][16],
        psnr_16_previous=curves["previous"][16],
        psnr_16_split=curves["split"][16],
        iterations_split=default_denoise_iterations(h, w, 16),
        iterations_split_512=default_denoise_iterations(h, w, 512),
        iterations_previous=previous_iterations(h, w),
        gap_db_split=row["psnr_512_raw"] - curves["split"][16],
        gap_db_previous=row["psnr_512_raw"] - curves["previous"][16],
        gap_db_split_vs_512_split=row["psnr_512_split_est"] - curves["split"][16],
        goal_met_split=row["psnr_512_raw"] - curves["split"][16] <= GOAL_DB,
        psnr_16_split_by_iterations=sweep,
        best_iterations_split=max(sweep, key=sweep.get),
        curves=curves,
        seconds=time.perf_counter() - t0,
    )
    short = {k: (round(v, 2) if isinstance(v, float) else v) for k, v in row.items() if k != "curves"}
    print(short, flush=True)
    return row


def main() -> None:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--res", type=int, nargs="*", default=None, help="resolutions (default 128 256 400 800)")
    p.add_argument("--env", default="bench", help="'bench' or a map name in assets/envmaps")
    p.add_argument("--cache", default=os.path.join("/tmp", "irgspp_denoise_gap"), help="render cache dir")
    args = p.parse_args()
    if args.device != "cpu":
        print("note: this study renders and filters on the CPU (cached renders); --device is ignored")
    table = QUICK_CONFIG if args.quick else RES_CONFIG
    sizes = args.res or list(table)
    nearest = lambda r: RES_CONFIG[min(RES_CONFIG, key=lambda k: abs(k - r))]  # noqa: E731
    rows = [study(args.env, r, table.get(r, nearest(r)), args.cache) for r in sizes]
    summary = {
        r["res"]: {
            "psnr_512_raw": round(r["psnr_512_raw"], 2),
            "psnr_16_split": round(r["psnr_16_split"], 2),
            "psnr_16_previous": round(r["psnr_16_previous"], 2),
            "gap_db_split": round(r["gap_db_split"], 2),
            "goal_met": r["goal_met_split"],
            "psnr_512_split_est": round(r["psnr_512_split_est"], 2),
            "gap_db_vs_512_split": round(r["gap_db_split_vs_512_split"], 2),
        }
        for r in rows
    }
    doc = write_results(
        args.out, "denoise_gap", "cpu", [{k: v for k, v in r.items() if k != "curves"} for r in rows],
        summary=summary, curves={r["res"]: r["curves"] for r in rows}, goal_db=GOAL_DB, env=args.env,
        metric="sRGB PSNR vs the converged image (cross-estimate from two references)",
    )  # fmt: skip
    print(summary)
    _plot(rows, args.out or os.path.join(ROOT, "benchmarks", "results", "denoise_gap.json"), doc["device"])


def _plot(rows, json_path: str, device: str) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib missing: no plot")
        return
    fig, axes = plt.subplots(1, len(rows), figsize=(4.2 * len(rows), 3.8), squeeze=False)
    styles = {
        "raw": ("o-", "raw"),
        "previous": ("s--", "previous denoiser"),
        "split": ("^-", "split denoiser"),
    }
    for ax, r in zip(axes[0], rows, strict=True):
        for name, (st, label) in styles.items():
            c = r["curves"][name]
            ax.plot(list(c), list(c.values()), st, label=label, ms=4)
        ax.axhline(r["psnr_512_raw"], color="k", lw=0.8, label="512 spp raw")
        ax.axhline(r["psnr_512_split_est"], color="k", lw=0.8, ls=":", label="512 spp + split denoiser")
        lo, hi = r["psnr_512_raw"] - GOAL_DB, r["psnr_512_raw"]
        ax.axhspan(lo, hi, color="g", alpha=0.15, label="goal (−0.3 dB)")
        ax.set_xscale("log", base=2)
        ax.set_title(f"{r['res']}² ({r['env']}): 16 spp gap {r['gap_db_split']:+.2f} dB", fontsize=8)
        ax.set_xlabel("spp (2/1/1 MIS)")
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].set_ylabel("PSNR (dB) vs converged, sRGB")
    axes[0][0].legend(fontsize=7)
    fig.suptitle(f"denoiser gap ({device})", fontsize=9)
    png = os.path.splitext(json_path)[0] + ".png"
    os.makedirs(os.path.dirname(os.path.abspath(png)), exist_ok=True)
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    print(f"plot: {png}")


if __name__ == "__main__":
    main()
