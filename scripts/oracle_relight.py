#!/usr/bin/env python
"""Relighting ceiling of irgspp's renderer: GT geometry + GT materials + GT light vs the relit GT.

For a scene made by scripts/make_scene.py (TensoIR layout + gt.json, meshes/, textures/), every
test view is relit under every relit light by OUR renderer (``irgspp.render.shade_gbuffer``:
Lambert + GGX metallic BRDF, MIS, GT-mesh secondary rays shaded by split-sum) with the GT mesh,
its textures and the GT map × exposure scale, and compared with the relit GT images by the metric
code evaluate.py uses (``irgspp.metrics.psnr`` / ``ssim`` on sRGB images composited on the
background 1.0, mean over views, then over lights).

Renders (our renderer unless marked Mitsuba):

- ``oracle`` (all views): GT-mesh G-buffer at s×s sub-pixel centres (``--supersample``, default 8,
  Mitsuba's box filter), textures sampled like Mitsuba's bitmap, ``--spp`` MIS samples per
  sub-pixel (default 4: 256 per pixel), no denoising; premultiplied radiance and coverage averaged
  per pixel. Regions: pixels fully covered by one object (split by GT metallic where an object
  has both), ``edge`` (silhouettes, overlaps), background.
- detail views (``--detail-views``, the first N), for the error breakdown:
  ``centre`` (one ray per pixel centre, hard mask, ``--centre-spp``); ``oracle_gt_alpha`` (the
  oracle's straight radiance composited with the GT alpha); ``oracle_png`` (the oracle through
  make_scene's 8-bit straight-alpha PNG encoding); ``maps`` (the G-buffer of a perfect per-pixel
  reconstruction: the GT albedo / roughness / metallic / normal PNGs, the position averaged over
  the sub-pixel hits, the GT alpha; one shading point per pixel, ``--centre-spp``); ``pipeline``
  (``maps`` rendered with evaluate.py's settings: counts 16/8/8, denoised); ``direct`` (the oracle
  without its indirect term);
- Mitsuba (detail views; resolution 1): the GT's own BSDF re-rendered at the GT's spp (its noise),
  and make_scene.py's ``irgspp`` BSDF (our BRDF as a Mitsuba plugin) with path max_depth 6 (as the
  GT), 3 (direct + one bounce) and 2 (direct), ``--mitsuba-spp``, two independent seeds each; our
  oracle twice. Pairs are compared with the noise of both sides removed (bias MSE = MSE of the
  means - variances of the means), i.e. the PSNR at infinite samples.
- ``--run RUN`` (a trained run, at its data.resolution): its G-buffer swapped into the GT
  ``maps`` G-buffer one part at a time (albedo aligned as evaluate.py, then roughness, metallic,
  normal, coverage, ...) and evaluate.py's own renderer (TSDF mesh of the splats), on the detail
  views: which reconstruction error costs how much.

Usage:
  python scripts/oracle_relight.py --scene assets/scenes/demo
  python scripts/oracle_relight.py --scene assets/scenes/demo --resolution 2 --no-mitsuba --run out/demo
  python scripts/oracle_relight.py --scene assets/scenes/tiny
Writes benchmarks/results/oracle_relight_<scene>.{json,md} (``--out`` to change the stem).
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from irgspp import metrics as M  # noqa: E402
from irgspp.data import load_scene  # noqa: E402
from irgspp.data.gt_mesh import box_downsample, load_gt_mesh  # noqa: E402
from irgspp.data.gt_render import render_premultiplied, straight_alpha  # noqa: E402
from irgspp.numerics import linear_to_srgb, srgb_to_linear  # noqa: E402
from irgspp.render import GBuffer, RelightEnv, finish, shade_gbuffer  # noqa: E402
from irgspp.train.config import RelightConfig  # noqa: E402

# Evaluation background (irgspp.train.config.DataConfig.background's default).
BACKGROUND = 1.0
# A pixel whose GT metallic exceeds this counts as metal (the demo's torus is 0 or 1).
METAL_THRESHOLD = 0.5
# Floor of a noise-corrected MSE (reported PSNRs stop at 10·log10(1/floor) = 80 dB).
BIAS_FLOOR = 1e-8
# Mitsuba seeds of the breakdown renders (make_scene.py used seed·100003 + 50000 + view for tests).
MITSUBA_SEED = 7_000_000


def _make_scene_module():
    spec = importlib.util.spec_from_file_location("make_scene", ROOT / "scripts" / "make_scene.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


# ------------------------------------------------------------------------------ image conventions


def composite(prem: torch.Tensor, cov: torch.Tensor, bg: float = BACKGROUND) -> torch.Tensor:
    """Linear image on the background from premultiplied radiance [H,W,3] and coverage [H,W]."""
    return prem + (1.0 - cov[..., None]) * bg


def png_roundtrip(prem: torch.Tensor, cov: torch.Tensor, bg: float = BACKGROUND) -> torch.Tensor:
    """What make_scene.py writes and the loader reads back, composited as evaluate.py does:
    alpha quantised to 8 bit, straight colour = prem / alpha (0 below MIN_COVERAGE), sRGB 8 bit
    (clipped to [0, 1]), decoded to linear, then rgb·a + (1 - a)·bg."""
    straight, a = straight_alpha(prem, cov)
    enc = torch.round(linear_to_srgb(straight) * 255.0) / 255.0
    return srgb_to_linear(enc) * a[..., None] + (1.0 - a[..., None]) * bg


def srgb(x: torch.Tensor) -> torch.Tensor:
    return linear_to_srgb(x)


def psnr_of_mse(mse: float) -> float:
    return 10.0 * math.log10(1.0 / max(mse, BIAS_FLOOR))


# ------------------------------------------------------------------------------ our renders


def shade(gb: GBuffer, mesh, env: RelightEnv, spp, seed: int) -> dict[str, torch.Tensor]:
    return shade_gbuffer(gb, mesh, env, spp, seed=seed, backend="auto")


def maps_gbuffer(scene, i: int, gb_ss: GBuffer, ss: int, cam) -> GBuffer:
    """G-buffer from the GT maps of test view i (albedo, roughness, metallic, normal PNGs; alpha of
    rgba.png); position / depth: the mean of the sub-pixel hits of ``gb_ss`` (as the GT depth is a
    footprint average); pixels without any sub-pixel hit are not shaded."""
    cov = box_downsample(gb_ss.alpha, ss)
    w = cov.clamp_min(1e-6)[..., None]
    pos = box_downsample(gb_ss.position * gb_ss.alpha[..., None], ss) / w
    depth = box_downsample(gb_ss.depth * gb_ss.alpha, ss) / w[..., 0]
    alpha = scene.alpha("test", i).float()
    n = scene.normal("test", i).float()
    mask = (alpha > 1e-3) & (cov > 0) & (n.norm(dim=-1) > 0.5)
    _, d = cam.generate_rays()
    z3 = lambda x: torch.where(mask[..., None], x, torch.zeros_like(x)).contiguous()  # noqa: E731
    z1 = lambda x: torch.where(mask, x, torch.zeros_like(x)).contiguous()  # noqa: E731
    return GBuffer(
        position=z3(pos),
        normal=z3(n),
        wo=(-d).contiguous(),
        albedo=z3(scene.albedo("test", i).float()),
        roughness=z1(scene.roughness("test", i).float()),
        metallic=z1(scene.metallic("test", i).float()),
        depth=z1(depth),
        alpha=z1(alpha),
        mask=mask,
    )


# ------------------------------------------------------------------------------ Mitsuba renders


class MitsubaRenderer:
    """make_scene.py's own scene dict, sensor and env handling, for one scene folder."""

    def __init__(self, scene_dir: Path, gt: dict, threads: int):
        from irgspp.data import imageio as dio
        from irgspp.hdrio import read_exr

        self.ms = _make_scene_module()
        self.mi, self.variant = self.ms._set_variant("auto", threads)
        self.objects = {}
        for name, ob in gt["objects"].items():
            tex = {
                k: dio.read_png(scene_dir / ob["textures"][k]) for k in ("albedo", "roughness", "metallic")
            }
            tex["albedo"] = tex["albedo"][..., :3]
            self.objects[name] = {"ply": scene_dir / ob["mesh"], "tex": tex}
        self.envs = {
            lt: self.ms.mitsuba_envmap_rows(read_exr((scene_dir / v["file"]).resolve()))
            for lt, v in gt["lights"].items()
        }
        self._scenes: dict = {}

    def render(self, light: str, bsdf: str, depth: int, cam, spp: int, seed: int) -> np.ndarray:
        """[H,W,4] float32 RGBA (premultiplied radiance of the unscaled map, coverage)."""
        key = (light, bsdf, depth)
        if key not in self._scenes:
            self._scenes = {}  # one Mitsuba scene at a time (memory)
            integ = {"type": "path", "max_depth": depth, "hide_emitters": True}
            d = self.ms._scene_dict(self.mi, self.objects, bsdf, integ, self.envs[light])
            self._scenes[key] = self.mi.load_dict(d)
        sensor = self.ms._sensor(self.mi, cam, spp)
        return np.array(self.mi.render(self._scenes[key], sensor=sensor, seed=seed), dtype=np.float32)


# ------------------------------------------------------------------------------ statistics


def view_metrics(pred_lin: torch.Tensor, gt_lin: torch.Tensor) -> tuple[float, float]:
    """evaluate.py's per-view relighting metrics (sRGB of images on the background)."""
    a, b = srgb(pred_lin), srgb(gt_lin)
    return float(M.psnr(a, b)), float(M.ssim(a, b))


class RegionStats:
    """Pooled squared error (sRGB, composited) per region over views."""

    def __init__(self):
        self.sse: dict[str, float] = {}
        self.n: dict[str, int] = {}
        self.total_sse = 0.0
        self.total_n = 0

    def add(self, pred_lin, gt_lin, regions: dict[str, torch.Tensor]) -> None:
        e = ((srgb(pred_lin) - srgb(gt_lin)) ** 2).mean(-1)
        self.total_sse += float(e.sum())
        self.total_n += e.numel()
        for k, m in regions.items():
            self.sse[k] = self.sse.get(k, 0.0) + float(e[m].sum())
            self.n[k] = self.n.get(k, 0) + int(m.sum())

    def table(self) -> dict[str, dict]:
        out = {}
        for k in self.sse:
            n = max(self.n[k], 1)
            out[k] = {
                "psnr": psnr_of_mse(self.sse[k] / n) if self.n[k] else None,
                "pixels_fraction": self.n[k] / max(self.total_n, 1),
                "error_share": self.sse[k] / max(self.total_sse, 1e-30),
                "_sse": self.sse[k],
                "_n": self.n[k],
                "_total_sse": self.total_sse,
            }
        return out


def regions_of_view(obj_cov: torch.Tensor, names: list[str], gt_alpha, gt_metal) -> dict[str, torch.Tensor]:
    """Pixel masks [H,W]: per object (split into _metal / _dielectric where it has both) the pixels
    fully covered by that object alone (all sub-pixels) with GT alpha 1; ``edge`` = any other pixel
    with coverage or GT alpha > 0 (silhouettes, object overlaps); ``background`` = the rest."""
    full = torch.zeros_like(gt_alpha, dtype=torch.bool)
    out = {}
    for k, name in enumerate(names):
        m = (obj_cov[k] >= 1.0 - 1e-6) & (gt_alpha >= 1.0 - 1e-6)
        full |= m
        out[f"{name}_metal"] = m & (gt_metal > METAL_THRESHOLD)
        out[f"{name}_dielectric"] = m & (gt_metal <= METAL_THRESHOLD)
        out[name] = m
    anything = (obj_cov.sum(0) > 0) | (gt_alpha > 0)
    out["edge"] = anything & ~full
    out["background"] = ~anything
    return out


def prune_regions(table: dict, names: list[str]) -> dict:
    """Drop _metal / _dielectric splits of objects that are all one kind."""
    out = {}
    for k, v in table.items():
        base = next((n for n in names if k in (f"{n}_metal", f"{n}_dielectric")), None)
        if base is not None:
            other = f"{base}_dielectric" if k.endswith("_metal") else f"{base}_metal"
            if v["pixels_fraction"] == 0 or table.get(other, {}).get("pixels_fraction", 0) == 0:
                continue
        out[k] = v
    return out


def pair_stats(a: list[torch.Tensor], b: list[torch.Tensor] | torch.Tensor, masks: dict[str, torch.Tensor]):
    """Noise-corrected comparison of two renders in sRGB (on the background).

    a: two independent renders of A; b: two of B, or one tensor with known zero variance (a file).
    Returns {region: {"psnr_raw": PSNR of a[0] vs b[0], "psnr_bias": PSNR of the bias MSE (MSE of
    the means − variances of the means), "psnr_noise": PSNR of the summed variances of the means}}.
    """
    sa = [srgb(x) for x in a]
    sb = [srgb(x) for x in b] if isinstance(b, list) else [srgb(b)]
    ma = 0.5 * (sa[0] + sa[1])
    va = (sa[0] - sa[1]) ** 2 / 4.0  # variance of the 2-sample mean
    if len(sb) == 2:
        mb = 0.5 * (sb[0] + sb[1])
        vb = (sb[0] - sb[1]) ** 2 / 4.0
    else:
        mb, vb = sb[0], torch.zeros_like(sb[0])
    out = {}
    for k, m in masks.items():
        if not bool(m.any()):
            continue
        raw = float(((sa[0] - sb[0]) ** 2)[m].mean())
        mse = float(((ma - mb) ** 2)[m].mean())
        var = float((va + vb)[m].mean())
        out[k] = {
            "psnr_raw": psnr_of_mse(raw),
            "psnr_bias": psnr_of_mse(mse - var),
            "psnr_noise": psnr_of_mse(var),
        }
    return out


def mean_dicts(ds: list[dict]) -> dict:
    """Mean of PSNR-like values over views (per region, per key); regions missing in a view skip it."""
    out: dict = {}
    for d in ds:
        for k, v in d.items():
            for kk, x in v.items():
                out.setdefault(k, {}).setdefault(kk, []).append(x)
    return {k: {kk: float(np.mean(x)) for kk, x in v.items()} for k, v in out.items()}


class _Acc:
    """Per-light accumulators: per-view PSNR / SSIM lists per variant, region stats, breakdowns."""

    def __init__(self):
        self.metrics: dict[str, tuple[list, list]] = {}
        self.regions: dict[str, RegionStats] = {}
        self.breakdown: list[dict] = []
        self.conventions: list[dict] = []

    def add(self, name, pred, gt_img, regions=None) -> float:
        p, s = view_metrics(pred, gt_img)
        ps, ss = self.metrics.setdefault(name, ([], []))
        ps.append(p)
        ss.append(s)
        if regions is not None:
            self.regions.setdefault(name, RegionStats()).add(pred, gt_img, regions)
        return p

    def summary(self, name) -> dict:
        ps, ss = self.metrics[name]
        return {"psnr": float(np.mean(ps)), "ssim": float(np.mean(ss)), "views": len(ps)}


def mitsuba_breakdown(mit, light, scale, cam, i, gt, args, o, o2, img, gt_img, masks, acc: _Acc) -> None:
    """Mitsuba renders of one view + the noise-corrected comparisons (module docstring)."""
    ours = [img, composite(o2["prem"], o2["cov"])]
    ours_d = [composite(o["prem_direct"], o["cov"]), composite(o2["prem_direct"], o2["cov"])]
    depth_gt = gt["mitsuba"]["integrator"]["max_depth"]
    mr, hdr_p, clipped = {}, None, 0.0
    gtb = gt["mitsuba"].get("bsdf", "principled")  # the GT's own BSDF, re-rendered at the GT's spp
    configs = (
        ("gt_model", gtb, depth_gt, gt["mitsuba"]["spp"]),
        ("irgspp_d6", "irgspp", depth_gt, args.mitsuba_spp),
        ("irgspp_d3", "irgspp", 3, args.mitsuba_spp),
        ("irgspp_d2", "irgspp", 2, args.mitsuba_spp),
    )
    for c, (key, bsdf, depth, spp) in enumerate(configs):
        # independent seeds everywhere (the noise correction assumes independent renders)
        seeds = [MITSUBA_SEED + 1000 * c + 2 * i + s for s in range(2)]
        raw = [mit.render(light, bsdf, depth, cam, spp, seed=sd) for sd in seeds]
        prem = [torch.from_numpy(r[..., :3] * scale) for r in raw]
        cov = [torch.from_numpy(r[..., 3]) for r in raw]
        mr[key] = [png_roundtrip(p_, c_) for p_, c_ in zip(prem, cov, strict=True)]
        if key == "gt_model":
            hdr_p = composite(prem[0], cov[0])
            straight = prem[0] / cov[0].clamp_min(1e-3)[..., None]
            clipped = float((straight.amax(-1) > 1.0)[cov[0] > 0.99].float().mean())
    acc.conventions.append(
        {
            # the same render through make_scene's 8-bit PNG vs as HDR: raw PSNR (no noise in it)
            "png_vs_hdr": {
                k: {"psnr_raw": v["psnr_raw"]}
                for k, v in pair_stats([mr["gt_model"][0]] * 2, hdr_p, masks).items()
            },
            "clipped_fraction": clipped,
        }
    )
    ours_png = [png_roundtrip(o["prem"], o["cov"]), png_roundtrip(o2["prem"], o2["cov"])]
    acc.breakdown.append(
        {
            f"GT noise (GT file vs {gtb} re-render)": pair_stats(mr["gt_model"], gt_img, masks),
            "ours vs GT file": pair_stats(ours, gt_img, masks),
            f"ours vs {gtb} (both noise-free)": pair_stats(ours, mr["gt_model"], masks),
            f"BRDF model: {gtb} vs irgspp BSDF (Mitsuba, depth {depth_gt})": pair_stats(
                mr["gt_model"], mr["irgspp_d6"], masks
            ),
            f"renderer: ours vs Mitsuba, same BRDF (depth {depth_gt})": pair_stats(
                ours, mr["irgspp_d6"], masks
            ),
            f"renderer, ours via 8-bit PNG vs Mitsuba (depth {depth_gt})": pair_stats(
                ours_png, mr["irgspp_d6"], masks
            ),
            "renderer, direct: ours direct vs Mitsuba depth 2": pair_stats(ours_d, mr["irgspp_d2"], masks),
            "renderer, 1 bounce: ours vs Mitsuba depth 3": pair_stats(ours, mr["irgspp_d3"], masks),
            f"bounces > 1: Mitsuba depth 3 vs {depth_gt}": pair_stats(
                mr["irgspp_d3"], mr["irgspp_d6"], masks
            ),
            f"size of indirect: Mitsuba depth 2 vs {depth_gt}": pair_stats(
                mr["irgspp_d2"], mr["irgspp_d6"], masks
            ),
        }
    )


# ------------------------------------------------------------------------------ trained-model swaps

SWAPS = (
    "GT (maps G-buffer)",
    "pred albedo (aligned)",
    "pred roughness",
    "pred metallic",
    "pred normal",
    "pred alpha (coverage)",
    "pred materials (albedo, roughness, metallic)",
    "pred all but position (GT surface points, GT-mesh secondary rays)",
    "evaluate.py renderer (pred G-buffer + TSDF mesh)",
    "evaluate.py renderer, former ray offset (2e-3 x mesh diagonal)",
)


class TrainedSwap:
    """A trained run's G-buffers swapped into the GT one, component by component (``--run``)."""

    def __init__(self, run: str, scene, views: list[int], bg: float):
        from irgspp.train.run import load_trained

        self.model = load_trained(run, torch.device("cpu"))
        self.cfg = self.model.config
        self.scene = scene
        from irgspp.render import gbuffer_from_gaussians
        from irgspp.train.common import render_gbuffer

        self.pred = {i: gbuffer_from_gaussians(self.model.g, scene.cameras["test"][i]) for i in views}
        # evaluate.py's albedo alignment: per-channel median over the foreground of the views
        alb = torch.stack([render_gbuffer(self.model.g, scene.cameras["test"][i], bg).albedo for i in views])
        gt = torch.stack([scene.albedo("test", i) for i in views])
        mask = torch.stack([scene.mask("test", i) for i in views])
        _, self.scale = M.align_albedo(alb, gt, mask)
        self._relighter = None

    def former_offset(self) -> float:
        """The offset Relighter used before MESH_RAY_OFFSET_VOXELS (the renderer's default,
        RAY_OFFSET_REL x TSDF-mesh diagonal), in units of the extent (relight.ray_offset)."""
        from irgspp.render.relight import RAY_OFFSET_REL

        v = self.relighter().mesh.vertices
        return RAY_OFFSET_REL * float((v.max(0).values - v.min(0).values).norm()) / self.model.extent

    def relighter(self):
        if self._relighter is None:
            from irgspp.train.relighting import Relighter

            train = list(self.scene.cameras["train"])
            self._relighter = Relighter(self.model.g, self.cfg.relight, self.model.extent, mesh_cameras=train)
        return self._relighter

    def gbuffers(self, i: int, gb_gt: GBuffer) -> dict[str, GBuffer]:
        """The swapped G-buffers of test view i (names of SWAPS[:-2])."""
        p = self.pred[i]
        pa = dataclasses.replace(p, albedo=(p.albedo * self.scale).clamp(0, 1).contiguous())
        use = (pa.alpha > 0.5) & gb_gt.mask  # pred material where the prediction covers the pixel
        sel3 = lambda a, b: torch.where(use[..., None], a, b).contiguous()  # noqa: E731
        sel1 = lambda a, b: torch.where(use, a, b).contiguous()  # noqa: E731
        rep = dataclasses.replace
        out = {
            SWAPS[0]: gb_gt,
            SWAPS[1]: rep(gb_gt, albedo=sel3(pa.albedo, gb_gt.albedo)),
            SWAPS[2]: rep(gb_gt, roughness=sel1(pa.roughness, gb_gt.roughness)),
            SWAPS[3]: rep(gb_gt, metallic=sel1(pa.metallic, gb_gt.metallic)),
            SWAPS[4]: rep(gb_gt, normal=sel3(pa.normal, gb_gt.normal)),
        }
        # pred coverage: GT surface where GT has one, the prediction's G-buffer where only it covers
        # the pixel; composited with the prediction's alpha
        only = (pa.mask & ~gb_gt.mask)[..., None]

        def pick(f):
            a, b = getattr(pa, f), getattr(gb_gt, f)
            return torch.where(only if a.dim() == 3 else only[..., 0], a, b).contiguous()

        fields = ("position", "normal", "albedo", "roughness", "metallic", "depth")
        out[SWAPS[5]] = rep(gb_gt, **{f: pick(f) for f in fields}, alpha=pa.alpha, mask=pa.mask)
        out[SWAPS[6]] = rep(
            gb_gt,
            albedo=sel3(pa.albedo, gb_gt.albedo),
            roughness=sel1(pa.roughness, gb_gt.roughness),
            metallic=sel1(pa.metallic, gb_gt.metallic),
        )
        # everything predicted except the shading point, which stays on the GT surface (pred depth
        # lies ~0.05 behind it: secondary rays from there would start inside the GT mesh)
        on = (pa.mask & gb_gt.mask)[..., None]
        out[SWAPS[7]] = rep(
            pa,
            position=torch.where(on, gb_gt.position, pa.position).contiguous(),
            depth=torch.where(on[..., 0], gb_gt.depth, pa.depth).contiguous(),
        )
        return out


# ------------------------------------------------------------------------------ main


def run(args) -> dict:
    t_start = time.time()
    torch.set_num_threads(args.threads)
    scene_dir = Path(args.scene)
    gt = json.loads((scene_dir / "gt.json").read_text())
    scene = load_scene(scene_dir, resolution=args.resolution)
    gtm = load_gt_mesh(scene_dir)
    names = gtm.names
    mesh = gtm.relight_mesh()
    lights = [nm for nm in scene.relight_names if nm in scene.lights and scene.lights[nm].path is not None]
    n_test = len(scene.cameras["test"])
    views = list(range(n_test if args.views is None else min(args.views, n_test)))
    detail = views[: min(args.detail_views, len(views))]
    ss = args.supersample
    rcfg = RelightConfig()
    pipe_counts = tuple(rcfg.counts)
    res: dict = {
        "scene": str(scene_dir),
        "command": args.command,
        "settings": {
            "resolution": args.resolution,
            "image_size": [scene.cameras["test"][0].width, scene.cameras["test"][0].height],
            "views": len(views),
            "detail_views": detail,
            "supersample": ss,
            "spp_per_subpixel": args.spp,
            "centre_spp": args.centre_spp,
            "mitsuba_spp": args.mitsuba_spp,
            "gt_spp": gt["mitsuba"]["spp"],
            "gt_bsdf": gt["mitsuba"].get("bsdf", "principled"),
            "background": BACKGROUND,
            "pipeline_counts": list(pipe_counts),
            "threads": args.threads,
        },
        "lights": {},
    }
    mit = None if args.no_mitsuba else MitsubaRenderer(scene_dir, gt, args.threads)
    if mit is not None:
        res["settings"]["mitsuba_variant"] = mit.variant
        if args.resolution != 1:
            raise SystemExit("the Mitsuba breakdown needs --resolution 1 (or pass --no-mitsuba)")
    swap = None
    if args.run:
        swap = TrainedSwap(args.run, scene, views, BACKGROUND)
        if swap.cfg.data.resolution != args.resolution:
            raise SystemExit(
                f"--run was trained at data.resolution {swap.cfg.data.resolution}; pass --resolution "
                f"{swap.cfg.data.resolution}"
            )
        res["settings"]["run"] = {"path": swap.model.path, "albedo_scale": [float(v) for v in swap.scale]}
    t0 = time.time()
    envs = {lt: RelightEnv(scene.lights[lt].load("cpu")) for lt in lights}
    print(f"[{time.time() - t_start:6.1f}s] lights prepared ({time.time() - t0:.1f} s)", flush=True)
    accs = {lt: _Acc() for lt in lights}
    regions_cache: dict[int, dict] = {}
    for i in views:
        cam = scene.cameras["test"][i]
        gb_ss, obj = gtm.gbuffer(cam, supersample=ss)
        obj_cov = torch.stack([box_downsample((obj == k).float(), ss) for k in range(len(names))])
        regions = regions_of_view(obj_cov, names, scene.alpha("test", i), scene.metallic("test", i))
        masks = {
            "image": torch.ones_like(regions["background"]),
            "foreground": ~regions["background"],
            **{k: v for k, v in regions.items() if k != "background"},
        }
        in_detail = i in detail
        if in_detail:
            regions_cache[i] = regions
        if in_detail:
            gb_c, _ = gtm.gbuffer(cam, supersample=1)
            gb_m = maps_gbuffer(scene, i, gb_ss, ss, cam)
            swaps = swap.gbuffers(i, gb_m) if swap is not None else {}
        for light in lights:
            env, acc = envs[light], accs[light]
            rgb, a = scene.relit("test", i, light)
            gt_img = rgb * a[..., None] + (1 - a[..., None]) * BACKGROUND
            o = render_premultiplied(gb_ss, ss, mesh, env, args.spp, args.seed)
            img = composite(o["prem"], o["cov"])
            acc.add("oracle", img, gt_img, regions)
            if not in_detail:
                continue
            acc.add("oracle (detail views)", img, gt_img)
            acc.add("direct", composite(o["prem_direct"], o["cov"]), gt_img, regions)
            acc.add("oracle_png", png_roundtrip(o["prem"], o["cov"]), gt_img)
            acc.add("oracle_gt_alpha", _with_alpha(o["prem"], o["cov"], a), gt_img)
            oc = render_premultiplied(gb_c, 1, mesh, env, args.centre_spp, args.seed)
            acc.add("centre", composite(oc["prem"], oc["cov"]), gt_img, regions)
            sh = shade(gb_m, mesh, env, args.centre_spp, args.seed)
            rad = sh["direct"] + sh["indirect"]
            acc.add("maps", composite(rad * gb_m.alpha[..., None], gb_m.alpha), gt_img, regions)
            sh = shade(gb_m, mesh, env, pipe_counts, args.seed)
            fin = finish(gb_m, sh, denoise=rcfg.denoise, background=BACKGROUND, spp=sum(pipe_counts))
            acc.add("pipeline", fin.image, gt_img, regions)
            for name, gbx in swaps.items():
                if name == SWAPS[0]:
                    continue
                sh = shade(gbx, mesh, env, pipe_counts, args.seed)
                fin = finish(gbx, sh, denoise=rcfg.denoise, background=BACKGROUND, spp=sum(pipe_counts))
                acc.add("swap: " + name, fin.image, gt_img, regions)
            if mit is not None:
                o2 = render_premultiplied(gb_ss, ss, mesh, env, args.spp, args.seed + 1)
                mitsuba_breakdown(
                    mit, light, scene.lights[light].scale, cam, i, gt, args, o, o2, img, gt_img, masks, acc
                )
        print(f"[{time.time() - t_start:6.1f}s] view {i} done", flush=True)

    if swap is not None:  # evaluate.py's own renderer (TSDF mesh of the splats), one light at a time
        for light in lights:
            envmap = scene.lights[light].load("cpu")  # one object per light: Relighter caches its RelightEnv
            for i in detail:
                rgb, a = scene.relit("test", i, light)
                gt_img = rgb * a[..., None] + (1 - a[..., None]) * BACKGROUND
                rel = swap.relighter()
                cfg0 = rel.cfg
                for name, off in ((SWAPS[-2], cfg0.ray_offset), (SWAPS[-1], swap.former_offset())):
                    rel.cfg = dataclasses.replace(cfg0, ray_offset=off)
                    out = rel.render(
                        scene.cameras["test"][i],
                        envmap,
                        BACKGROUND,
                        albedo_scale=swap.scale,
                        seed=swap.cfg.seed,
                    )
                    accs[light].add("swap: " + name, out["rgb"], gt_img, regions_cache[i])
                rel.cfg = cfg0
        print(f"[{time.time() - t_start:6.1f}s] evaluate.py renderer done", flush=True)

    for light in lights:
        acc = accs[light]
        entry = {
            "oracle": acc.summary("oracle"),
            "oracle_psnr_per_view": acc.metrics["oracle"][0],
            "oracle_regions": prune_regions(acc.regions["oracle"].table(), names),
            "detail": {k: acc.summary(k) for k in acc.metrics if k != "oracle"},
            "detail_regions": {
                k: prune_regions(v.table(), names) for k, v in acc.regions.items() if k != "oracle"
            },
        }
        if acc.breakdown:
            entry["mitsuba_breakdown"] = {
                k: mean_dicts([b[k] for b in acc.breakdown]) for k in acc.breakdown[0]
            }
            entry["conventions"] = {
                "png_vs_hdr (GT-model re-render)": mean_dicts([c["png_vs_hdr"] for c in acc.conventions]),
                "clipped_fraction_of_object_pixels": float(
                    np.mean([c["clipped_fraction"] for c in acc.conventions])
                ),
            }
        res["lights"][light] = entry
    res["oracle_mean"] = {
        "psnr": float(np.mean([e["oracle"]["psnr"] for e in res["lights"].values()])),
        "ssim": float(np.mean([e["oracle"]["ssim"] for e in res["lights"].values()])),
    }
    allreg = RegionStats()
    for acc in accs.values():
        r = acc.regions["oracle"]
        for k in r.sse:
            allreg.sse[k] = allreg.sse.get(k, 0.0) + r.sse[k]
            allreg.n[k] = allreg.n.get(k, 0) + r.n[k]
        allreg.total_sse += r.total_sse
        allreg.total_n += r.total_n
    res["oracle_regions_all_lights"] = prune_regions(allreg.table(), names)
    res["seconds"] = round(time.time() - t_start, 1)
    return res


def _with_alpha(prem, cov, alpha):
    """The oracle's straight radiance composited with the GT alpha instead of its own coverage."""
    straight = torch.where(
        (cov > 0)[..., None], prem / cov.clamp_min(1e-6)[..., None], torch.zeros_like(prem)
    )
    a = torch.where(cov > 0, alpha, torch.zeros_like(alpha))
    return straight * a[..., None] + (1 - a[..., None]) * BACKGROUND


# ------------------------------------------------------------------------------ report


def _f(x, nd=2):
    return "–" if x is None else f"{x:.{nd}f}"


VARIANT_LABELS = {
    "oracle (detail views)": "oracle",
    "centre": "centre (1 ray/px, hard mask)",
    "oracle_gt_alpha": "oracle radiance + GT alpha",
    "oracle_png": "oracle via 8-bit PNG",
    "maps": "maps (GT PNG G-buffer, GT alpha)",
    "pipeline": "pipeline (maps, 16/8/8 + denoise)",
    "direct": "direct only",
}


def _region_cols(names_table: dict) -> list[str]:
    return [k for k in names_table if k != "background"]


def markdown(res: dict) -> str:
    s = res["settings"]
    lt0 = next(iter(res["lights"].values()))
    w, h = s["image_size"]
    lines = [
        f"# Relighting ceiling of irgspp's renderer on `{res['scene']}` ({w}×{h})",
        "",
        f"Command: `{res['command']}` ({res['seconds']} s on this machine's shared 2 CPU cores).",
        "",
        "GT geometry (meshes), GT textures, GT light × exposure (GT rendered with Mitsuba's "
        f"`{s['gt_bsdf']}`); our renderer at {s['supersample']}×{s['supersample']} sub-pixels × "
        f"{s['spp_per_subpixel']} MIS samples "
        f"({s['supersample'] ** 2 * s['spp_per_subpixel']} per pixel), no denoising; metrics as evaluate.py "
        f"(sRGB on background {s['background']}, mean over {s['views']} test views, then lights).",
        "",
        "## Ceiling (oracle)",
        "",
        "| Light | PSNR | SSIM |",
        "|---|---|---|",
    ]
    for lt, e in res["lights"].items():
        lines.append(f"| {lt} | {e['oracle']['psnr']:.2f} | {e['oracle']['ssim']:.4f} |")
    lines.append(
        f"| **mean** | **{res['oracle_mean']['psnr']:.2f}** | **{res['oracle_mean']['ssim']:.4f}** |"
    )
    regs = res["oracle_regions_all_lights"]
    lines += [
        "",
        "Per region (pooled squared error over views and lights; PSNR over the region's pixels only; "
        "share = fraction of the whole-image squared error; object regions = pixels fully covered by one "
        "object, `edge` = silhouettes and overlaps):",
        "",
        "| Region | pixels | PSNR | error share |",
        "|---|---|---|---|",
    ]
    for k, v in regs.items():
        lines.append(
            f"| {k} | {100 * v['pixels_fraction']:.1f}% | {_f(v['psnr'])} | {100 * v['error_share']:.1f}% |"
        )
    d0 = lt0["detail"]
    cols = [k for k in VARIANT_LABELS if k in d0]
    lines += [
        "",
        f"## Variants on detail views {s['detail_views']} (PSNR / SSIM)",
        "",
        "| Light | " + " | ".join(VARIANT_LABELS[k] for k in cols) + " |",
        "|---" * (len(cols) + 1) + "|",
    ]
    for lt, e in res["lights"].items():
        lines.append(
            f"| {lt} | "
            + " | ".join(f"{e['detail'][k]['psnr']:.2f} / {e['detail'][k]['ssim']:.3f}" for k in cols)
            + " |"
        )
    rcols = _region_cols(regs)
    lines += [
        "",
        "Per region, all lights (PSNR over the region's pixels / share of the image's squared error):",
        "",
        "| variant | " + " | ".join(rcols) + " |",
        "|---" * (len(rcols) + 1) + "|",
    ]
    for k in ["oracle"] + [c for c in cols if c in lt0["detail_regions"]]:
        cells = []
        for r in rcols:
            sse = n = tot = 0.0
            for e in res["lights"].values():
                t = e["oracle_regions"] if k == "oracle" else e["detail_regions"][k]
                if r in t:
                    sse += t[r]["_sse"]
                    n += t[r]["_n"]
                    tot += t[r]["_total_sse"]
            cells.append(
                f"{psnr_of_mse(sse / max(n, 1)):.2f} / {100 * sse / max(tot, 1e-30):.0f}%" if n else "–"
            )
        lines.append(f"| {VARIANT_LABELS.get(k, k)} | " + " | ".join(cells) + " |")
    swaps = [k for k in d0 if k.startswith("swap: ")]
    if swaps:
        run = s["run"]
        lines += [
            "",
            f"## Trained run swapped into the GT G-buffer (`{run['path']}`; detail views; "
            "counts 16/8/8 + denoise)",
            "",
            "Each row replaces one part of the GT `maps` G-buffer by the trained model's (albedo aligned "
            f"per channel by {', '.join(f'{v:.3f}' for v in run['albedo_scale'])}, as evaluate.py); "
            "secondary rays hit the GT mesh except in the last two rows (evaluate.py's renderer as is, "
            "with this branch's default ray offset and with the former one).",
            "",
            "| G-buffer | "
            + " | ".join(f"{lt} PSNR / SSIM" for lt in res["lights"])
            + " | mean PSNR | "
            + " | ".join(rcols)
            + " |",
            "|---" * (len(res["lights"]) + 2 + len(rcols)) + "|",
        ]
        for k in ["pipeline"] + swaps:
            vals = [res["lights"][lt]["detail"][k] for lt in res["lights"]]
            cells = []
            for r in rcols:
                sse = n = 0.0
                for e in res["lights"].values():
                    t = e["detail_regions"][k]
                    if r in t:
                        sse += t[r]["_sse"]
                        n += t[r]["_n"]
                cells.append(f"{psnr_of_mse(sse / max(n, 1)):.2f}" if n else "–")
            label = "GT (maps G-buffer)" if k == "pipeline" else k[len("swap: ") :]
            lines.append(
                f"| {label} | "
                + " | ".join(f"{v['psnr']:.2f} / {v['ssim']:.3f}" for v in vals)
                + f" | {np.mean([v['psnr'] for v in vals]):.2f} | "
                + " | ".join(cells)
                + " |"
            )
    if "mitsuba_breakdown" in lt0:
        lines += [
            "",
            "## Error breakdown against Mitsuba (noise removed)",
            "",
            f"Mitsuba {s.get('mitsuba_variant')}: the GT's `{s['gt_bsdf']}` at the GT's {s['gt_spp']} spp, "
            f"make_scene.py's `irgspp` BSDF (our BRDF as a plugin) at {s['mitsuba_spp']} spp, two "
            "independent seeds each; our "
            "oracle twice (two seeds). Cells: PSNR of the bias alone, i.e. at infinite samples (raw PSNR of "
            "one render each / PSNR of the pair's noise); sRGB on the background, detail views.",
            "",
        ]
        bregs = ["image", "foreground"] + rcols
        for lt, e in res["lights"].items():
            lines += [
                f"### {lt}",
                "",
                "| comparison | " + " | ".join(bregs) + " |",
                "|---" * (len(bregs) + 1) + "|",
            ]
            for name, d in e["mitsuba_breakdown"].items():
                cells = [
                    f"{d[r]['psnr_bias']:.1f} ({d[r]['psnr_raw']:.1f} / {d[r]['psnr_noise']:.1f})"
                    if r in d
                    else "–"
                    for r in bregs
                ]
                lines.append(f"| {name} | " + " | ".join(cells) + " |")
            c = e["conventions"]
            pv = c["png_vs_hdr (GT-model re-render)"]
            lines += [
                "",
                f"8-bit PNG vs HDR of the same GT-model render: image {pv['image']['psnr_raw']:.1f} dB, "
                f"foreground {pv['foreground']['psnr_raw']:.1f} dB, edge "
                f"{pv.get('edge', {}).get('psnr_raw', float('nan')):.1f} dB; object pixels clipping "
                f"(straight colour > 1): {100 * c['clipped_fraction_of_object_pixels']:.2f}%.",
                "",
            ]
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scene", default="assets/scenes/demo")
    ap.add_argument("--views", type=int, default=None, help="test views for the oracle (default: all)")
    ap.add_argument("--resolution", type=int, default=1, help="downscale factor, as data.resolution (1, 2)")
    ap.add_argument("--run", default=None, help="trained run folder / checkpoint: swap its G-buffer parts in")
    ap.add_argument("--detail-views", type=int, default=3, help="views for variants + Mitsuba breakdown")
    ap.add_argument("--supersample", type=int, default=8)
    ap.add_argument("--spp", type=int, default=4, help="MIS samples per sub-pixel (split 1/2, 1/4, 1/4)")
    ap.add_argument("--centre-spp", type=int, default=256)
    ap.add_argument("--mitsuba-spp", type=int, default=64)
    ap.add_argument("--no-mitsuba", action="store_true")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--out", default=None, help="output stem (default benchmarks/results/oracle_relight_<scene>)"
    )
    args = ap.parse_args(argv)
    args.command = "python scripts/oracle_relight.py " + " ".join(argv if argv is not None else sys.argv[1:])
    res = run(args)
    stem = (
        Path(args.out)
        if args.out
        else ROOT / "benchmarks" / "results" / f"oracle_relight_{Path(args.scene).name}"
    )
    stem.parent.mkdir(parents=True, exist_ok=True)
    stem.with_suffix(".json").write_text(json.dumps(res, indent=1))
    stem.with_suffix(".md").write_text(markdown(res))
    print(markdown(res))


if __name__ == "__main__":
    main()
