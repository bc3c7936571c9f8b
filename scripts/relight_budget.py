#!/usr/bin/env python3
"""Relighting error budget of a trained run: which estimated quantity costs how many dB.

Relights every test view under each relit GT light as evaluate.py does (the run's TSDF mesh for
secondary rays, albedo scale-aligned to GT, the relight config's spp and denoiser, the same seed),
then again with ground-truth maps substituted into the primary G-buffer over the GT mask, one
group at a time and cumulatively: roughness + metallic, albedo, albedo + roughness + metallic, and
finally the normal as well. The mesh (and so visibility and the materials seen by secondary rays)
stays the run's own in every variant, so the last row is what this run's geometry allows with
perfect primary-surface materials and normals.

Where the scene names its training light and that light's env map, the table has one more column,
``<light> (train)``: the same renders under the training light against the test photos. It is not
part of the mean (evaluate.py's relighting). Its last rows say how well this renderer, the run's
geometry and the true light reproduce the photos with GT materials: when that is below the
run's own PBR NVS PSNR (evaluate.py), stage 2 can fit the photos better with wrong materials.

    python scripts/relight_budget.py RUN_OR_CKPT [--views N] [--out budget.json]

It also prints two fractions (R², per channel; in the JSON as ``albedo_error_sh2_r2`` and
``gt_albedo_sh2_r2``): how much of log(aligned albedo / GT albedo) an order-2 spherical harmonic
of the GT normal explains (the part of the albedo error that is a wrong light's irradiance painted
into the albedo), and how much of log(GT albedo) it explains (the part of the true texture that
diffuse shading cannot tell from the light's irradiance).

Needs a scene with GT albedo / roughness / metallic / normal maps of its test views and relit GT
images (scripts/make_scene.py scenes).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

# Variants: which GT maps replace the run's (cumulative groups as named).
VARIANTS = (
    ("ours", ()),
    ("GT roughness + metallic", ("roughness", "metallic")),
    ("GT albedo", ("albedo",)),
    ("GT albedo + roughness + metallic", ("albedo", "roughness", "metallic")),
    ("GT albedo + roughness + metallic + normal", ("albedo", "roughness", "metallic", "normal")),
)


def substitute(gb, scene, i: int, which: tuple, albedo_scale):
    """The G-buffer of test view i with GT maps in `which` inside the GT mask; the run's albedo is
    scale-aligned as evaluate.py aligns it."""
    import torch

    m = scene.mask("test", i)
    rep = {"albedo": (gb.albedo * albedo_scale).clamp(0, 1)}
    if "albedo" in which:
        rep["albedo"] = torch.where(m[..., None], scene.albedo("test", i), rep["albedo"])
    if "roughness" in which:
        rep["roughness"] = torch.where(m, scene.roughness("test", i), gb.roughness)
    if "metallic" in which:
        rep["metallic"] = torch.where(m, scene.metallic("test", i), gb.metallic)
    if "normal" in which:
        rep["normal"] = torch.where(m[..., None], scene.normal("test", i), gb.normal)
    return dataclasses.replace(gb, **{k: v.contiguous() for k, v in rep.items()})


def main(argv: list[str] | None = None) -> int:
    import torch

    from irgspp import metrics as M
    from irgspp.numerics import linear_to_srgb
    from irgspp.render import gbuffer_from_gaussians
    from irgspp.train.checkpoint import CheckpointError
    from irgspp.train.common import load_train_data
    from irgspp.train.relighting import Relighter
    from irgspp.train.run import load_trained

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", help="run folder or checkpoint file")
    ap.add_argument("--views", type=int, default=None, help="first N test views only")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--out", default=None, help="write the table as JSON here")
    a = ap.parse_args(argv)
    dev = torch.device(a.device)
    try:
        model = load_trained(a.run, dev)
    except (CheckpointError, FileNotFoundError) as e:
        print(f"relight_budget.py: error: {e}", file=sys.stderr)
        return 2
    cfg = model.config
    data = load_train_data(cfg.data, dev)
    scene, bg = data.scene, data.background
    missing = [k for k in ("albedo", "roughness", "metallic", "normal") if not scene.has(k)]
    names = [nm for nm in scene.relight_names if nm in scene.lights and scene.lights[nm].path is not None]
    if missing or not names:
        why = f"no GT {', '.join(missing)} maps" if missing else "no relit GT with an env map"
        print(f"relight_budget.py: error: {cfg.data.path}: {why} in the test split", file=sys.stderr)
        return 2
    n = len(data.test_cams) if a.views is None else min(a.views, len(data.test_cams))
    cams = data.test_cams[:n]
    with torch.no_grad():
        gbs = [gbuffer_from_gaussians(model.g, c) for c in cams]
        pred = torch.stack([g.albedo for g in gbs])
        gt = torch.stack([scene.albedo("test", i) for i in range(n)])
        mask = torch.stack([scene.mask("test", i) for i in range(n)])
        aligned, scale = M.align_albedo(pred, gt, mask)
        # How much of the albedo error is a wrong irradiance (a function of the normal), and how
        # much of the true texture lies in that same span (where shading cannot separate it).
        normals = torch.stack([scene.normal("test", i) for i in range(n)])
        floor = 1e-3
        err_r2 = M.normal_sh2_explained(
            torch.log(aligned.clamp_min(floor) / gt.clamp_min(floor)), normals, mask
        )
        gt_r2 = M.normal_sh2_explained(torch.log(gt.clamp_min(floor)), normals, mask)
        rel = Relighter(model.g, cfg.relight, model.extent, mesh_cameras=data.train_cams)
        rows = [{"variant": label} for label, _ in VARIANTS]
        tl = scene.train_light
        train_col = None
        if tl is not None and tl in scene.lights and scene.lights[tl].path is not None:
            train_col = f"{tl} (train)"
        cols = [(nm, nm) for nm in names] + ([(tl, train_col)] if train_col else [])
        for nm, col in cols:  # light by light: the relighter keeps one prepared light
            env = scene.lights[nm].load(dev)
            for row, (_, which) in zip(rows, VARIANTS, strict=True):
                ps = []
                for i in range(n):
                    gb = substitute(gbs[i], scene, i, which, scale)
                    out = rel.relight_gbuffer(gb, env, bg, scale, cfg.seed)
                    if col == train_col:  # the test photos were taken under the training light
                        rgb, al = scene.rgb("test", i), scene.alpha("test", i)
                    else:
                        rgb, al = scene.relit("test", i, nm)
                    ref = rgb * al[..., None] + (1 - al[..., None]) * bg
                    ps.append(float(M.psnr(linear_to_srgb(out["rgb"]), linear_to_srgb(ref))))
                row[col] = sum(ps) / len(ps)
        for row in rows:
            row["mean"] = sum(row[nm] for nm in names) / len(names)
            print(
                f"{row['variant']:44s} "
                + "  ".join(f"{nm} {row[nm]:6.2f}" for nm in names)
                + f"  mean {row['mean']:6.2f}"
                + (f"  | {train_col} {row[train_col]:6.2f}" if train_col else "")
            )
    for label, r2 in (("albedo error log(aligned / GT)", err_r2), ("GT log albedo", gt_r2)):
        vals = " / ".join(f"{float(r):.2f}" for r in r2)
        print(f"{label} explained by an order-2 SH of the normal (R², RGB): {vals}")
    if a.out:
        doc = {
            "run": a.run,
            "views": n,
            "albedo_scale": [float(s) for s in scale],
            "psnr_db": rows,
            "albedo_error_sh2_r2": [float(r) for r in err_r2],
            "gt_albedo_sh2_r2": [float(r) for r in gt_r2],
        }
        if train_col:
            doc["train_light_column"] = train_col
        with open(a.out + ".tmp", "w") as f:
            json.dump(doc, f, indent=1)
        os.replace(a.out + ".tmp", a.out)
        print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
