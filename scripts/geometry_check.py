#!/usr/bin/env python3
"""Stage-1 geometry against the scene's GT: signed depth error and normal MAE variants.

    python scripts/geometry_check.py out/demo/stage1_000500.pt     # the run's own scene and resolution
    python scripts/geometry_check.py RUN_OR_CKPT --scene assets/scenes/tiny --resolution 2
    python scripts/geometry_check.py - --mesh     # GT only (demo unless --scene) vs the GT meshes

Per test view (means over views are printed as JSON), over the GT foreground where the model has
coverage ("inner" = GT foreground minus a one-pixel band at the silhouette):

- exp_depth_err / med_depth_err: median of (ours - GT) camera z for the expected depth (Eq. 3) and
  the median depth (T crosses 0.5); positive = our surface lies behind the true one. The expected
  depth also counts whatever shows through a not-quite-opaque front (a residual transmittance of
  3% to a back side 1.5 units further adds 0.045), so compare it with the median depth;
- mae_render_n: the evaluation's normal MAE (rendered splat normal, Eq. 3); mae_depthn_exp /
  mae_depthn_med: normals from the expected / median depth (2DGS depth normal);
- gt_dn_vs_gt_n: GT normal vs the normal of the GT depth (GT self-consistency);
- with --mesh (needs trimesh + embreex and <scene>/meshes/*.ply): GT depth minus the camera z of
  the first mesh hit, and GT normal vs the hit face normal.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import sys

import numpy as np
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


def _inner(mask: torch.Tensor) -> torch.Tensor:
    bg = (~mask).float()[None, None]
    near_bg = torch.nn.functional.max_pool2d(bg, 3, 1, 1)[0, 0] > 0
    out = mask & ~near_bg
    out[0] = out[-1] = False
    out[:, 0] = out[:, -1] = False
    return out


def main(argv=None) -> int:
    from irgspp import metrics as M
    from irgspp.data import load_scene
    from irgspp.raster import depth_to_normal

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("model", help="run folder or checkpoint, or - for GT checks only")
    ap.add_argument("--scene", default=None, help="default: the run's data.path (-: demo)")
    ap.add_argument("--resolution", type=int, default=None, help="default: the run's (-: 2)")
    ap.add_argument("--views", type=int, default=12)
    ap.add_argument("--mesh", action="store_true", help="also check GT depth/normal against the GT meshes")
    a = ap.parse_args(argv)

    model = None
    if a.model != "-":
        from irgspp.train.run import load_trained

        model = load_trained(a.model, torch.device("cpu"))
    # The run's own scene and resolution unless given: another scene's cameras would silently
    # compare against the wrong views.
    if a.scene is None:
        demo = os.path.join(ROOT, "assets", "scenes", "demo")
        a.scene = model.config.data.path if model is not None else demo
    if a.resolution is None:
        a.resolution = model.config.data.resolution if model is not None else 2
    sc = load_scene(a.scene, resolution=a.resolution)
    mesh = None
    if a.mesh:
        import trimesh

        parts = [
            trimesh.load(p, process=False)
            for p in sorted(glob.glob(os.path.join(a.scene, "meshes", "*.ply")))
        ]
        if not parts:
            raise FileNotFoundError(f"--mesh: no {a.scene}/meshes/*.ply")
        mesh = trimesh.util.concatenate(parts)

    def ang(x, y, m):
        return float(M.normal_angular_error(x, y, m))

    rows = []
    for i in range(min(a.views, len(sc.cameras["test"]))):
        cam = sc.cameras["test"][i]
        gm, gz, gn = sc.mask("test", i), sc.depth("test", i), sc.normal("test", i)
        inner = _inner(gm)
        r = {"gt_dn_vs_gt_n": ang(depth_to_normal(gz[None, ..., None], cam)[0], gn, inner)}
        if mesh is not None:
            o, d = cam.generate_rays()
            o, d = o.reshape(-1, 3).double().numpy(), d.reshape(-1, 3).double().numpy()
            loc, ri, tri = mesh.ray.intersects_location(o, d, multiple_hits=False)
            z, nrm = np.zeros(o.shape[0]), np.zeros((o.shape[0], 3))
            z[ri] = (loc - o[ri]) @ cam.forward.double().numpy()
            nrm[ri] = mesh.face_normals[tri]
            z = torch.tensor(z, dtype=torch.float32).reshape(gz.shape)
            nrm = torch.tensor(nrm, dtype=torch.float32).reshape(gn.shape)
            hit = z > 0
            r["gt_depth_minus_mesh"] = float((gz - z)[inner & hit].median())
            r["gt_n_vs_mesh_face_n"] = ang(gn, nrm, inner & hit)
            r["mesh_hit_xor_gt_mask_px"] = float((hit ^ gm).sum())
        if model is not None:
            from irgspp.train.common import render_gbuffer

            with torch.no_grad():
                gb = render_gbuffer(model.g, cam, 1.0)
            fg = gm & (gb.alpha > 0)
            md = gb.out.median_depth[0, ..., 0]
            r["exp_depth_err"] = float((gb.depth - gz)[fg].median())
            r["med_depth_err"] = float((md - gz)[fg & (md > 0)].median())
            r["mae_render_n"] = ang(gb.normal, gn, fg)
            r["mae_render_n_inner"] = ang(gb.normal, gn, fg & inner)
            r["mae_depthn_exp_inner"] = ang(depth_to_normal(gb.out.depth, cam)[0], gn, fg & inner)
            r["mae_depthn_med_inner"] = ang(depth_to_normal(gb.out.median_depth, cam)[0], gn, fg & inner)
            r["alpha_mean_fg"] = float(gb.alpha[gm].mean())
            a5 = gb.alpha > 0.5
            r["mask_iou"] = float((gm & a5).sum() / (gm | a5).sum().clamp(min=1))
        rows.append(r)
    print(json.dumps({k: float(np.mean([r[k] for r in rows])) for k in rows[0]}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
