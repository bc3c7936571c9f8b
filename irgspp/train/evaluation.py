"""Evaluation of a trained model against a scene's ground truth (paper Tables 1-3 style).

``evaluate_model`` computes, on the test split (images compared in sRGB on the config's
background, TensoIR / IRGS practice):

- NVS: PSNR / SSIM of the rasterized SH radiance ("nvs") and, when relighting is on, of the PBR
  render under the learned light ("nvs_pbr", MIS + mesh, same renderer as relighting);
- albedo: PSNR / SSIM after per-channel median scale alignment over all test views jointly
  (``metrics.align_albedo``), PSNR of sRGB-encoded values over the foreground; ``psnr_linear_image``
  is IRGS's script convention (linear values, whole image with a black background, mean over
  views), which reads ~4 dB higher for the same albedo;
- normal: mean angular error in degrees over the GT foreground;
- roughness: MSE over the foreground (when GT exists);
- relighting: PSNR / SSIM per light with relit GT, with the aligned albedo (TensoIR / IRGS);
- env: PSNR / SSIM of the learned map against the training light after a per-channel scale
  alignment (ratio of means: light and albedo share a scale ambiguity), sRGB tonemapped.

Every metric a scene cannot support (no GT albedo, no relit images, unknown training light) is
left out and listed under ``skipped`` with the reason.
"""

from __future__ import annotations

import time

import torch

from .. import metrics as M
from ..numerics import linear_to_srgb
from .common import render_gbuffer
from .relighting import Relighter, renderer_name

__all__ = ["evaluate_model", "markdown_table"]


def _srgb(x):
    return linear_to_srgb(x)


@torch.no_grad()
def evaluate_model(
    model,
    data,
    relight_cfg,
    views: int | None = None,
    relight: bool = True,
    seed: int = 0,
    panels: list | None = None,
    panel_views: int = 3,
    env_panels: list | None = None,
) -> dict:
    """Metrics dict for TrainedModel ``model`` on TrainData ``data`` (see module docstring).

    panels: a list to which the images of the first ``panel_views`` test views are appended as
    rows for ``figures.comparison_grid`` (photo / render / error, albedo, normals and their
    angular error, every relit light), sRGB numpy arrays; None collects nothing. env_panels: a
    list to which one row is appended (the training light and the learned map after the scale
    alignment, sRGB-encoded at an exposure that puts the GT map's 99th percentile at 1, and the
    log2 ratio learned / GT per texel)."""
    scene = data.scene
    bg = data.background
    n = len(data.test_cams) if views is None else min(views, len(data.test_cams))
    res: dict = {"checkpoint": model.path, "stage": model.stage, "views": n, "skipped": {}, "timing_s": {}}
    if n == 0:
        res["skipped"]["all"] = "the scene has no test views"
        return res
    cams = data.test_cams[:n]
    gbs = [render_gbuffer(model.g, c, bg) for c in cams]
    gts = data.test_rgb[:n]
    k = 0 if panels is None else min(panel_views, n)
    rows_a = [
        [
            _panel("photo", _srgb(gts[i])),
            _panel("render (SH)", _srgb(gbs[i].rgb)),
            _err_panel(gbs[i].rgb, gts[i]),
        ]
        for i in range(k)
    ]
    rows_b: list[list[dict]] = [[] for _ in range(k)]
    res["nvs"] = {
        "psnr": _mean([M.psnr(_srgb(gb.rgb), _srgb(gt)) for gb, gt in zip(gbs, gts, strict=True)]),
        "ssim": _mean([M.ssim(_srgb(gb.rgb), _srgb(gt)) for gb, gt in zip(gbs, gts, strict=True)]),
    }
    scale = None
    if scene.has("albedo"):
        pred = torch.stack([gb.albedo for gb in gbs])
        gt = torch.stack([scene.albedo("test", i) for i in range(n)])
        mask = torch.stack([scene.mask("test", i) for i in range(n)])
        aligned, scale = M.align_albedo(pred, gt, mask)
        m3 = mask[..., None]
        a_img = torch.where(m3, aligned, torch.full_like(aligned, bg))
        g_img = torch.where(m3, gt, torch.full_like(gt, bg))
        blk = m3.to(aligned.dtype)
        res["albedo"] = {
            "psnr": float(M.psnr(_srgb(aligned), _srgb(gt), mask)),
            "psnr_linear_image": _mean([M.psnr(aligned[i] * blk[i], gt[i] * blk[i]) for i in range(n)]),
            "ssim": _mean([M.ssim(_srgb(a_img[i]), _srgb(g_img[i])) for i in range(n)]),
            "scale": [float(s) for s in scale],
        }
        for i in range(k):
            rows_a[i] += [_panel("albedo GT", _srgb(g_img[i])), _panel("albedo (aligned)", _srgb(a_img[i]))]
    else:
        res["skipped"]["albedo"] = "no GT albedo in the test split"
    if scene.has("normal"):
        errs = [
            M.normal_angular_error(gb.normal, scene.normal("test", i), scene.mask("test", i) & (gb.alpha > 0))
            for i, gb in enumerate(gbs)
        ]
        res["normal"] = {"mae_deg": _mean(errs)}
        for i in range(k):
            gn, pn, m = scene.normal("test", i), gbs[i].normal, scene.mask("test", i)
            rows_a[i] += [
                _panel("normal GT", (0.5 + 0.5 * gn) * m[..., None]),
                _panel("normal", (0.5 + 0.5 * pn) * m[..., None]),
                _angle_panel(pn, gn, m & (gbs[i].alpha > 0)),
            ]
    else:
        res["skipped"]["normal"] = "no GT normals"
    if scene.has("roughness"):
        res["roughness"] = {
            "mse": _mean(
                [
                    M.mse(
                        gb.roughness[..., None], scene.roughness("test", i)[..., None], scene.mask("test", i)
                    )
                    for i, gb in enumerate(gbs)
                ]
            )
        }
    # Environment map.
    tl = scene.train_light
    if tl and tl in scene.lights and scene.lights[tl].path is not None:
        gt_env = scene.lights[tl].load(model.env.device)
        pe = model.env
        ge = gt_env.resampled(pe.H, pe.W)
        s = ge.data.reshape(-1, 3).mean(0) / pe.data.reshape(-1, 3).mean(0).clamp(min=1e-8)
        from ..envmap import EnvMap

        pa = EnvMap(pe.data * s)
        if env_panels is not None:
            expo = 1.0 / float(torch.quantile(ge.data.reshape(-1), 0.99).clamp(min=1e-8))
            ratio = torch.log2(pa.data.mean(-1).clamp(min=1e-8) / ge.data.mean(-1).clamp(min=1e-8))
            env_panels.append(
                [
                    _panel(f"GT light ({tl})", _srgb(ge.data * expo)),
                    _panel("learned light (aligned)", _srgb(pa.data * expo)),
                    {
                        "title": "log2(learned / GT)",
                        "image": ratio.float().cpu().numpy(),
                        "cmap": "coolwarm",
                        "vmin": -3.0,
                        "vmax": 3.0,
                    },
                ]
            )
        res["env"] = {
            "psnr": float(M.envmap_psnr(pa, ge)),
            "ssim": float(M.envmap_ssim(pa, ge)),
            "scale": [float(v) for v in s],
        }
    else:
        res["skipped"]["env"] = "training light unknown or its map is missing"

    def emit():  # every view's rows together: its maps, then its relit lights
        if panels is not None:
            for a, b in zip(rows_a, rows_b, strict=True):
                panels.extend([a, b] if b else [a])

    if not relight:
        res["skipped"]["relight"] = "relighting switched off (--no-relight)"
        emit()
        return res
    t0 = time.time()
    rel = Relighter(model.g, relight_cfg, model.extent, mesh_cameras=data.train_cams)
    res["timing_s"]["mesh"] = time.time() - t0
    res["renderer"] = renderer_name(relight_cfg.visibility)
    t0 = time.time()
    outs = [rel.render(c, model.env, bg, seed=seed) for c in cams]
    res["nvs_pbr"] = {
        "psnr": _mean([M.psnr(_srgb(o["rgb"]), _srgb(gt)) for o, gt in zip(outs, gts, strict=True)]),
        "ssim": _mean([M.ssim(_srgb(o["rgb"]), _srgb(gt)) for o, gt in zip(outs, gts, strict=True)]),
    }
    res["timing_s"]["nvs_pbr"] = time.time() - t0
    names = [nm for nm in scene.relight_names if nm in scene.lights and scene.lights[nm].path is not None]
    if not names:
        res["skipped"]["relight"] = "no relit GT with an available env map"
        emit()
        return res
    res["relight"] = {}
    for nm in names:
        env = scene.lights[nm].load(model.env.device)
        t0 = time.time()
        ps, ss = [], []
        for i, c in enumerate(cams):
            o = rel.render(c, env, bg, albedo_scale=scale, seed=seed)
            rgb, a = scene.relit("test", i, nm)
            gt = rgb * a[..., None] + (1 - a[..., None]) * bg
            ps.append(M.psnr(_srgb(o["rgb"]), _srgb(gt)))
            ss.append(M.ssim(_srgb(o["rgb"]), _srgb(gt)))
            if i < k:
                rows_b[i] += [
                    _panel(f"{nm}: GT", _srgb(gt)),
                    _panel(f"{nm}: relit ({ps[-1]:.1f} dB)", _srgb(o["rgb"])),
                    _err_panel(o["rgb"], gt),
                ]
        res["relight"][nm] = {"psnr": _mean(ps), "ssim": _mean(ss)}
        res["timing_s"][f"relight_{nm}"] = time.time() - t0
    emit()
    vals = list(res["relight"].values())
    res["relight_mean"] = {"psnr": _mean([v["psnr"] for v in vals]), "ssim": _mean([v["ssim"] for v in vals])}
    return res


# Figure panels are box-downsampled to at most this many pixels on their longer side (a figure
# shows a few hundred per panel; full 800² float maps of 3 views x ~14 panels would hold ~300 MB).
PANEL_MAX_SIDE = 400


def _shrink(img):
    """[H,W] or [H,W,C] -> box-averaged by the integer factor that brings the longer side to at
    most PANEL_MAX_SIDE (sides cropped to a multiple of it), float32 numpy."""
    img = img.detach().float()
    f = -(-max(img.shape[0], img.shape[1]) // PANEL_MAX_SIDE)
    if f > 1:
        h, w = img.shape[0] // f * f, img.shape[1] // f * f
        t = img[:h, :w].reshape(h // f, f, w // f, f, *img.shape[2:])
        img = t.mean(dim=(1, 3))
    return img.cpu().numpy()


def _panel(title: str, img) -> dict:
    return {"title": title, "image": _shrink(img.clamp(0, 1))}


def _err_panel(pred, gt, vmax: float = 0.25) -> dict:
    """Mean absolute sRGB difference per pixel."""
    e = (_srgb(pred) - _srgb(gt)).abs().mean(-1)
    return {"title": "|error| (sRGB)", "image": _shrink(e), "cmap": "magma", "vmax": vmax}


def _angle_panel(pred, gt, mask, vmax: float = 45.0) -> dict:
    ang = M.normal_angle_map(pred, gt) * mask
    return {"title": "normal error (deg)", "image": _shrink(ang), "cmap": "magma", "vmax": vmax}


def _mean(xs) -> float:
    xs = [float(x) for x in xs]
    return sum(xs) / max(len(xs), 1)


def markdown_table(res: dict) -> str:
    """Markdown tables like the paper's Tables 1-3 (NVS / albedo / normal / relighting / env)."""
    cols, vals = [], []

    def add(name, sec, key, fmt):
        if sec in res and key in res[sec]:
            cols.append(name)
            vals.append(fmt.format(res[sec][key]))

    add("NVS PSNR", "nvs", "psnr", "{:.2f}")
    add("NVS SSIM", "nvs", "ssim", "{:.3f}")
    add("PBR NVS PSNR", "nvs_pbr", "psnr", "{:.2f}")
    add("Albedo PSNR", "albedo", "psnr", "{:.2f}")
    add("Albedo SSIM", "albedo", "ssim", "{:.3f}")
    add("Normal MAE°", "normal", "mae_deg", "{:.2f}")
    add("Relight PSNR", "relight_mean", "psnr", "{:.2f}")
    add("Relight SSIM", "relight_mean", "ssim", "{:.3f}")
    add("Env PSNR", "env", "psnr", "{:.2f}")
    add("Env SSIM", "env", "ssim", "{:.3f}")
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols), "| " + " | ".join(vals) + " |"]
    if "relight" in res:
        lines += ["", "| Light | PSNR | SSIM |", "|---|---|---|"]
        lines += [f"| {k} | {v['psnr']:.2f} | {v['ssim']:.3f} |" for k, v in res["relight"].items()]
    if res.get("skipped"):
        lines += ["", "Skipped: " + "; ".join(f"{k}: {v}" for k, v in res["skipped"].items())]
    return "\n".join(lines)
