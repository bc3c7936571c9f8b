"""Relighting renderer benchmark: FPS at 800x800 (spp 16 = 8/4/4, 32 = 16/8/8, 512 = 256/128/128,
denoiser on/off) with a per-stage breakdown (raster, shade, denoise; CUDA events), and error vs
run time (PSNR against a 4096-spp render = 8 passes of 512 spp with different seeds) for MIS vs the
stratified baseline, denoiser on/off, written to JSON and plotted (PNG).

Scene: a bumpy sphere over a ground quad; ≥ 500k triangles (icosphere level 8: 1.31M) and
≥ 300k surface splats sampled on the same surface, smooth random albedo / roughness / metallic;
a sky + sun map (256x512, sun 1e3 x the sky mean).

    python benchmarks/bench_relight.py --out benchmarks/results/relight.json          # GPU, ~1 min
    python benchmarks/bench_relight.py --quick --device cpu                          # CPU smoke, 128²
    python benchmarks/bench_relight.py --quick --device cpu --res 256                # CPU figures, 256²

PSNR: sRGB of the radiance clipped to [0, 1] (exposure so the reference's 99th percentile is 1),
over foreground pixels.
"""

from __future__ import annotations

import math
import os
import sys
import time

import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from bench_raster import _kernel_profile  # noqa: E402
from common import parser, time_fn, write_results  # noqa: E402
from relight_helpers import icosphere, look_camera, sky_sun_env  # noqa: E402

from irgspp.gaussians import Gaussians2D  # noqa: E402
from irgspp.render.relight import (  # noqa: E402
    RelightEnv,
    RelightMesh,
    default_denoise_iterations,
    finish,
    gbuffer_from_gaussians,
    shade_gbuffer,
)

SPP_CONFIGS = {16: (8, 4, 4), 32: (16, 8, 8), 512: (256, 128, 128)}


def _bump(p: torch.Tensor) -> torch.Tensor:
    return 1.0 + 0.04 * torch.sin(9 * p[:, 0]) * torch.sin(8 * p[:, 1]) * torch.sin(7 * p[:, 2] + 1.0)


def _materials(p: torch.Tensor, on_sphere: torch.Tensor):
    q = p.double()
    albedo = (
        0.4 + 0.3 * torch.sin(q @ torch.tensor([[3.0, -2, 1], [1, 4, -2], [-2, 1, 5]], dtype=q.dtype))
    ).float()
    rough = torch.where(on_sphere, 0.15 + 0.6 * (0.5 + 0.5 * torch.sin(5 * q[:, 0] + 3 * q[:, 2])).float(),
                        torch.full_like(p[:, 0], 0.8))  # fmt: skip
    metal = torch.where(on_sphere, (torch.sin(4 * q[:, 1]) > 0.3).float(), torch.zeros_like(p[:, 0]))
    return albedo.clamp(0.03, 0.95), rough, metal


def build_scene(device, subdiv: int, n_splats: int, plane_cells: int):
    vs, fs = icosphere(subdiv)
    vs = (vs * _bump(vs)[:, None]).float()
    s = torch.linspace(-2.5, 2.5, plane_cells + 1)
    yy, xx = torch.meshgrid(s, s, indexing="ij")
    vp = torch.stack([xx, yy, torch.full_like(xx, -1.05)], -1).reshape(-1, 3)
    i = torch.arange(plane_cells)
    jj, ii = torch.meshgrid(i, i, indexing="ij")
    a = (jj * (plane_cells + 1) + ii).reshape(-1)
    fp = torch.cat(
        [
            torch.stack([a, a + 1, a + plane_cells + 2], 1),
            torch.stack([a, a + plane_cells + 2, a + plane_cells + 1], 1),
        ]
    )
    v = torch.cat([vs, vp])
    f = torch.cat([fs, fp + vs.shape[0]])
    on = torch.cat([torch.ones(vs.shape[0], dtype=torch.bool), torch.zeros(vp.shape[0], dtype=torch.bool)])
    alb, r, m = _materials(v, on)
    dv = [x.to(device) for x in (v, f, alb, r, m)]
    mesh = RelightMesh(*dv)  # the default tree (binned SAH, binary)
    # Splats: random points on the sphere (bumped, normals from the mesh's smooth shape) + plane.
    g = torch.Generator().manual_seed(0)
    n_sph = int(n_splats * 0.8)
    d = torch.randn(n_sph, 3, generator=g)
    d = d / d.norm(dim=-1, keepdim=True)
    eps = 1e-3
    p = d * _bump(d)[:, None]
    # Normal of the bumped sphere by finite differences on two tangents.
    helper = torch.where((d[:, :1].abs() < 0.9), torch.tensor([1.0, 0.0, 0.0]), torch.tensor([0.0, 1.0, 0.0]))
    t1 = torch.linalg.cross(d, helper)
    t1 = t1 / t1.norm(dim=-1, keepdim=True)
    t2 = torch.linalg.cross(d, t1)

    def on_bumped(dd):
        dd = dd / dd.norm(dim=-1, keepdim=True)
        return dd * _bump(dd)[:, None]

    n_sp = torch.linalg.cross(on_bumped(d + eps * t1) - p, on_bumped(d + eps * t2) - p)
    n_sp = n_sp / n_sp.norm(dim=-1, keepdim=True)
    n_sp = torch.where(((n_sp * d).sum(-1) < 0)[:, None], -n_sp, n_sp)
    n_pl = n_splats - n_sph
    pp = torch.cat([torch.rand(n_pl, 2, generator=g) * 5.0 - 2.5, torch.full((n_pl, 1), -1.05)], 1)
    pts = torch.cat([p, pp])
    nrm = torch.cat([n_sp, torch.tensor([0.0, 0.0, 1.0]).expand(n_pl, 3)])
    on_s = torch.cat([torch.ones(n_sph, dtype=torch.bool), torch.zeros(n_pl, dtype=torch.bool)])
    area_s, area_p = 4 * math.pi * 1.05, 25.0
    scale = torch.cat([torch.full((n_sph,), 1.2 * math.sqrt(area_s / n_sph)),
                       torch.full((n_pl,), 1.2 * math.sqrt(area_p / max(n_pl, 1)))])  # fmt: skip
    gs = Gaussians2D.from_points(pts, nrm, scale=scale, opacity=0.95, sh_degree=0)
    alb, r, m = _materials(pts, on_s)
    logit = lambda x: torch.logit(x.clamp(1e-4, 1 - 1e-4))  # noqa: E731
    gs.albedo_logits, gs.roughness_logits, gs.metallic_logits = logit(alb), logit(r), logit(m)
    return mesh, gs.to(device)


def srgb(x: torch.Tensor) -> torch.Tensor:
    x = x.clamp(0.0, 1.0)
    return torch.where(x <= 0.0031308, 12.92 * x, 1.055 * x.clamp_min(1e-12) ** (1 / 2.4) - 0.055)


def psnr(a: torch.Tensor, b: torch.Tensor, mask: torch.Tensor) -> float:
    mse = float(((srgb(a) - srgb(b))[mask] ** 2).mean())
    return 10 * math.log10(1.0 / max(mse, 1e-20))


def sync(device):
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize(device)


def main() -> None:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--res", type=int, default=None, help="image size (default 800; --quick: 128)")
    p.add_argument(
        "--ab",
        action="store_true",
        help="a short device step: the 16-spp frame on the default tree and the four-wide tree's "
        "shading rows; no other spp, trees or error-vs-time",
    )
    args = p.parse_args()
    device = torch.device(args.device)
    quick = args.quick
    res = args.res or (128 if quick else 800)
    subdiv, n_splats, cells = (5, 20_000, 8) if quick else (8, 350_000, 64)
    t0 = time.perf_counter()
    mesh, gs = build_scene(device, subdiv, n_splats, cells)
    sync(device)
    t_scene = time.perf_counter() - t0
    t0 = time.perf_counter()
    mesh.native_arrays()  # BVH build
    sync(device)
    t_bvh = time.perf_counter() - t0
    t0 = time.perf_counter()
    env = RelightEnv(sky_sun_env(32 if quick else 256, sun=1e3).to(device))
    sync(device)
    t_env = time.perf_counter() - t0
    cam = look_camera(res, res, eye=(2.6, -2.9, 1.5), target=(0.0, 0.0, -0.2), fov_deg=45.0).to(device)
    print(f"scene: {mesh.faces.shape[0]} triangles, {gs.num} splats, {res}x{res}; build {t_scene:.2f}s, "
          f"BVH {t_bvh * 1e3:.1f} ms, env prep {t_env * 1e3:.1f} ms", flush=True)  # fmt: skip

    rows = []
    rep = 2 if quick else 10
    gb = gbuffer_from_gaussians(gs, cam)
    fg = int(gb.mask.sum())
    configs = {16: SPP_CONFIGS[16], 32: SPP_CONFIGS[32]} if quick else SPP_CONFIGS
    if args.ab:
        configs = {16: SPP_CONFIGS[16]}
    t_raster = time_fn(lambda: gbuffer_from_gaussians(gs, cam), device, warmup=1, repeat=rep)["median_ms"]
    # Where the G-buffer's time goes (self time per operator / kernel). On an H100 at 52d4eb6:
    # 2.07 ms in all, the render kernel 1.13 ms (this scene has 1.9x the tile-splat pairs of
    # bench_raster's 300k scene, 928k vs 477k, whose forward takes 1.33 ms in all), the rest
    # binning, sort and torch glue. An older H200 run took 4.6 ms.
    raster_profile = _kernel_profile(lambda: gbuffer_from_gaussians(gs, cam), device, top=10)
    top = [(r["name"][:60], round(r["ms_per_call"], 3)) for r in raster_profile]
    print("G-buffer profile (ms per call):", top, flush=True)
    for spp, counts in configs.items():
        r = 1 if spp >= 512 else rep
        shaded = shade_gbuffer(gb, mesh, env, counts, seed=0)
        t_shade = time_fn(lambda c=counts: shade_gbuffer(gb, mesh, env, c, seed=0), device, 1, r)["median_ms"]
        t_dn = time_fn(lambda s=shaded, n=spp: finish(gb, s, denoise=True, spp=n), device, 1, rep)[
            "median_ms"
        ]
        t_nodn = time_fn(lambda s=shaded: finish(gb, s, denoise=False), device, 1, rep)["median_ms"]
        # The same denoised finish through its torch ops (backend="torch") instead of the two fused
        # glue ops (the default): same image, same filter; what the fusion saves.
        t_dn_torch = time_fn(
            lambda s=shaded, n=spp: finish(gb, s, denoise=True, spp=n, backend="torch"), device, 1, rep
        )["median_ms"]

        def full(c=counts, dn=True):
            g = gbuffer_from_gaussians(gs, cam)
            return finish(g, shade_gbuffer(g, mesh, env, c, seed=0), denoise=dn, spp=sum(c))

        for dn in (False, True):
            t_full = time_fn(lambda c=counts, d=dn: full(c, d), device, 1, r)["median_ms"]
            rows.append({
                "spp": spp, "counts": "/".join(map(str, counts)), "denoise": dn, "res": res,
                "raster_ms": t_raster, "shade_ms": t_shade, "denoise_ms": t_dn if dn else 0.0,
                "finish_ms": t_dn if dn else t_nodn, "total_ms": t_full, "fps": 1e3 / t_full,
                "Mrays_per_s": fg * spp / (t_shade * 1e3), "denoise_torch_glue_ms": t_dn_torch if dn else 0.0,
            })  # fmt: skip
            print(rows[-1], flush=True)

    def shade_row(spp: int, tag: str, t_s: float) -> dict:
        """A shading-only row (no denoiser) of spp samples taking t_s ms; tag names the variant."""
        return {"spp": spp, "counts": "/".join(map(str, SPP_CONFIGS[spp])) + tag, "denoise": False,
                "res": res, "raster_ms": t_raster, "shade_ms": t_s, "denoise_ms": 0.0, "finish_ms": 0.0,
                "total_ms": t_raster + t_s, "fps": 1e3 / (t_raster + t_s),
                "Mrays_per_s": fg * spp / (t_s * 1e3)}  # fmt: skip

    # The relighting kernel compiled for at least 8 resident blocks per SM (128 registers, 48 bytes
    # of spills) instead of the default (the binary tree's kernel is built for 16 blocks: at most
    # 64 registers; csrc/relight/relight_cuda.cu): IRGSPP_RELIGHT_MINBLOCKS=8, default tree, same
    # image. relight_breakdown.py --shade-ab times 0 (ptxas's choice) / 8 / 16.
    if device.type == "cuda" and not args.ab:
        os.environ["IRGSPP_RELIGHT_MINBLOCKS"] = "8"
        try:
            for spp in (16, 32):
                c = SPP_CONFIGS[spp]
                fn = lambda c=c: shade_gbuffer(gb, mesh, env, c, seed=0)  # noqa: E731
                rows.append(shade_row(spp, " minblocks8", time_fn(fn, device, 1, rep)["median_ms"]))
                print(rows[-1], flush=True)
        finally:
            del os.environ["IRGSPP_RELIGHT_MINBLOCKS"]

    # The same frame on the other trees: the LBVH (RelightMesh(bvh_build="lbvh")), and the SAH tree
    # traversed four-wide and as the compressed eight-wide tree: shading time at 16 and 32 spp. The
    # main rows use RelightMesh's default (binned SAH, binary), so the four compare.
    trees = (("lbvh", 2, " lbvh"), ("sah", 4, " sah-bvh4"), ("sah", 8, " sah-bvh8q"))
    for build, width, tag in trees if not args.ab else trees[1:2]:
        ms = RelightMesh(mesh.vertices, mesh.faces, mesh.attrs[:, 0:3], mesh.attrs[:, 3], mesh.attrs[:, 4],
                         mesh.attrs[:, 5:8], bvh_build=build, bvh_width=width)  # fmt: skip
        t0 = time.perf_counter()
        ms.native_arrays()
        sync(device)
        t_tree_build = (time.perf_counter() - t0) * 1e3
        for spp in (16, 32):
            c = SPP_CONFIGS[spp]
            fn = lambda c=c, ms=ms: shade_gbuffer(gb, ms, env, c, seed=0)  # noqa: E731
            rows.append(
                dict(shade_row(spp, tag, time_fn(fn, device, 1, rep)["median_ms"]), bvh_build_ms=t_tree_build)
            )
            print(rows[-1], flush=True)
        del ms

    if device.type == "cpu":
        # The torch estimator path (previews; traces with the mesh's query tracer), same G-buffer, 16 spp.
        t_torch = time_fn(
            lambda: shade_gbuffer(gb, mesh, env, (8, 4, 4), seed=0, backend="torch"), device, 1, 1
        )
        ms = t_torch["median_ms"]
        rows.append({"spp": 16, "counts": "8/4/4 torch", "denoise": False, "res": res, "raster_ms": t_raster,
                     "shade_ms": ms, "denoise_ms": 0.0, "finish_ms": 0.0, "total_ms": t_raster + ms,
                     "fps": 1e3 / (t_raster + ms), "Mrays_per_s": fg * 16 / (ms * 1e3)})  # fmt: skip
        print(rows[-1], flush=True)

    if args.ab:
        write_results(args.out, "relight", device, rows, ab_only=True)
        return

    # ---- error vs time (shading + denoise on a fixed G-buffer) ----
    eres = 64 if quick else res
    ecam = look_camera(eres, eres, eye=(2.6, -2.9, 1.5), target=(0.0, 0.0, -0.2), fov_deg=45.0).to(device)
    egb = gbuffer_from_gaussians(gs, ecam)
    ref_spp, ref_passes = (64, 2) if quick else (512, 8)
    ref = None
    for k in range(ref_passes):
        o = shade_gbuffer(egb, mesh, env, (ref_spp // 2, ref_spp // 4, ref_spp // 4), seed=1000 + k)
        tot = o["direct"] + o["indirect"]
        ref = tot if ref is None else ref + tot
    ref = ref / ref_passes
    m = egb.mask
    expo = 1.0 / max(float(torch.quantile(ref[m].amax(-1).float().cpu(), 0.99)), 1e-6)
    ref_img = ref * expo
    curves = []
    spps = (4, 16, 32) if quick else (4, 8, 16, 32, 64, 128, 256, 512)
    for method in ("mis", "stratified"):
        for n in spps:
            kw = {"stratified": n} if method == "stratified" else {"spp": (n // 2, n // 4, n // 4)}
            o = shade_gbuffer(egb, mesh, env, seed=1, **kw)
            t_sh = time_fn(
                lambda kw=kw: shade_gbuffer(egb, mesh, env, seed=1, **kw), device, 1, 1 if n >= 256 else 3
            )
            for dn in (False, True):
                # The stratified baseline has no diffuse split: denoise it as one signal.
                mode = "split" if method == "mis" else "plain"
                out = finish(egb, o, denoise=dn, denoise_mode=mode, exposure=expo, spp=n)
                t_f = time_fn(
                    lambda o=o, d=dn, md=mode, n=n: finish(egb, o, denoise=d, denoise_mode=md, spp=n),
                    device,
                    1,
                    3,
                )
                ms = t_sh["median_ms"] + t_f["median_ms"]
                curves.append({"method": method, "spp": n, "denoise": dn, "ms": ms,
                               "psnr": psnr(out.radiance, ref_img, m)})  # fmt: skip
        print([c for c in curves if c["method"] == method], flush=True)
    # Denoise modes at 16 spp (MIS): the split-sum layers (default), albedo demodulation, plain.
    o16 = shade_gbuffer(egb, mesh, env, (8, 4, 4), seed=1)
    demod = {
        mode: psnr(finish(egb, o16, True, mode, expo).radiance, ref_img, m)
        for mode in ("split", "demodulate", "plain")
    }
    # À-trous depth sweep (the default follows default_denoise_iterations(H, W)).
    sweep = {}
    for spp_s, counts_s in ((16, (8, 4, 4)), (32, (16, 8, 8))):
        o_s = shade_gbuffer(egb, mesh, env, counts_s, seed=1)
        for it in (2, 3, 4, 5, 6):
            r_s = finish(egb, o_s, True, "split", expo, denoise_options={"iterations": it})
            sweep[f"{spp_s}spp_iter{it}"] = psnr(r_s.radiance, ref_img, m)

    def get(method, spp, dn):
        return next(
            c["psnr"] for c in curves if c["method"] == method and c["spp"] == spp and c["denoise"] == dn
        )

    top = max(spps)
    goals = {
        "fps_16spp_denoised": next((r["fps"] for r in rows if r["spp"] == 16 and r["denoise"]), None),
        "fps_512spp_denoised": next((r["fps"] for r in rows if r["spp"] == 512 and r["denoise"]), None),
        "psnr_16spp_denoised": get("mis", 16, True),
        f"psnr_{top}spp": get("mis", top, False),
        f"psnr_{top}spp_denoised": get("mis", top, True),
        "psnr_16spp_denoise_modes": demod,
        "denoise_iterations_default": default_denoise_iterations(eres, eres),
        "psnr_denoise_iteration_sweep": sweep,
        "reference": f"{ref_passes} x {ref_spp} spp at {eres}x{eres}",
    }
    print(goals, flush=True)
    out_path = args.out
    doc = write_results(
        out_path, "relight", device, rows,
        scene={"triangles": int(mesh.faces.shape[0]), "splats": gs.num, "resolution": res,
               "foreground_pixels": fg, "bvh_build_ms": t_bvh * 1e3, "env_prep_ms": t_env * 1e3},
        error_vs_time=curves, goals=goals, gbuffer_profile=raster_profile,
    )  # fmt: skip
    _plot(
        curves,
        out_path or os.path.join("benchmarks", "results", "relight.json"),
        doc["device"],
        goals["reference"],
    )


def _plot(curves, json_path: str, device: str, reference: str) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib missing: no plot")
        return
    fig, ax = plt.subplots(figsize=(6, 4))
    for method in ("mis", "stratified"):
        for dn in (False, True):
            c = [x for x in curves if x["method"] == method and x["denoise"] == dn]
            ax.plot([x["ms"] for x in c], [x["psnr"] for x in c], "o-" if method == "mis" else "s--",
                    label=f"{method}{' + denoise' if dn else ''}")  # fmt: skip
            for x in c:
                ax.annotate(str(x["spp"]), (x["ms"], x["psnr"]), fontsize=6)
    ax.set_xscale("log")
    ax.set_xlabel("shade + denoise time per frame (ms)")
    ax.set_ylabel(f"PSNR (dB) vs reference ({reference})", fontsize=8)
    ax.set_title(f"relighting error vs time ({device})", fontsize=8)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    png = os.path.splitext(json_path)[0] + "_error_vs_time.png"
    os.makedirs(os.path.dirname(os.path.abspath(png)), exist_ok=True)
    fig.tight_layout()
    fig.savefig(png, dpi=120)
    print(f"plot: {png}")


if __name__ == "__main__":
    main()
