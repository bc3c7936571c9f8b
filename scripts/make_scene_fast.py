#!/usr/bin/env python
"""Scenes of any size and view count rendered by irgspp's own renderer (no Mitsuba).

Takes the GT meshes, textures and lights (map + exposure scale) of a scene made by
scripts/make_scene.py (``--like``: its gt.json, meshes/, textures/) and writes a new scene in the
same TensoIR layout (train_XXX/, test_XXX/ with metadata.json, rgba.png, albedo.png, normal.png,
roughness.png, metallic.png, depth.png, rgba_{light}.png for every relit light of the source;
gt.json; a copy of meshes/ and textures/), so that train.py, evaluate.py and
``irgspp.data.gt_mesh.load_gt_mesh`` accept it. Made for timing the pipeline at sizes Mitsuba
would take hours to render on a CPU (800×800, 100 views).

NOT Mitsuba ground truth: the images come from ``irgspp.render.shade_gbuffer`` (Lambert + GGX
metallic BRDF, MIS, one bounce: secondary rays hit the GT mesh with its textures at the vertices,
shaded by split-sum; no denoising) on the GT mesh's G-buffer at s×s sub-pixel centres
(``--supersample``), ``--spp`` MIS samples per sub-pixel, box-averaged per pixel
(``irgspp.data.gt_render``, as scripts/oracle_relight.py). Metrics on such a scene measure the
pipeline against its own model (an in-model check); gt.json says so. GT albedo / roughness /
metallic / normal / depth are footprint averages of the same G-buffer, as make_scene.py's.

Cameras (``--cameras``): ``spiral`` (default) places them as make_scene.py does
(``make_cameras``: Fibonacci spiral over elevations [-15°, 75°]) with the source's radius, fov and
seed, so the source's own view counts give exactly the source's cameras; ``source`` takes the
first views of the source (its poses and horizontal fov at the new size). Lights: the source's
train light for rgba.png, every other light of its gt.json for rgba_{light}.png of the test
views, at the source's exposure scales.

Memory: one view at a time, in one piece: its supersampled G-buffer and shading buffers
(800² at supersample 2 on the CPU: peak RSS 1.35 GB, of which ~0.7 GB is the process at small
sizes).

Usage:
  python scripts/make_scene_fast.py --like assets/scenes/demo --out /tmp/demo800 \\
      --width 800 --height 800 --n-train 100 --n-test 20 --device cuda
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import os
import shlex
import shutil
import sys
import time
import zlib
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from irgspp.camera import Camera  # noqa: E402
from irgspp.data import load_scene  # noqa: E402
from irgspp.data._common import write_json  # noqa: E402
from irgspp.data.gt_mesh import load_gt_mesh  # noqa: E402
from irgspp.data.gt_render import footprint_maps, render_premultiplied, straight_alpha  # noqa: E402
from irgspp.data.tensoir import write_tensoir_view  # noqa: E402

GENERATOR = "scripts/make_scene_fast.py"
# Sub-pixels of one view above which we refuse (the view is rendered in one piece: ~250 bytes per
# sub-pixel measured at 800² x 2², so this is ~17 GB); 4096² at supersample 2 is right at it.
MAX_SUBPIXELS = 1 << 26
# MIS samples per sub-pixel: 2x2 x 32 = 128 per pixel. Measured on tiny's train_000 (courtyard,
# whose sun makes it the noisiest light) against the Mitsuba image, foreground sRGB PSNR: 20.8 dB
# at 8, 26.6 at 32, 31.5 at 128 (noise-limited: two seeds at 32 differ by 24.2 dB); city 28.5 /
# 32.2 / 34.1. On a GPU the extra samples cost little: 800² x 2² x 32 = 82M samples, ~60 ms at the
# relighting kernel's 1.4 G samples/s on an H100 (RelightMesh docstring; an estimate, not measured
# with this script), against ~0.3-0.7 s of PNG encoding per view.
DEFAULT_SPP = 32
# make_scene.py: depth and GT maps are valid where alpha > this (its ``fg``).
DEPTH_VALID_ALPHA = 0.5
# make_scene.py's seed offsets of the train / test camera spirals (args.seed + 1 / + 2).
CAMERA_SEED_OFFSET = {"train": 1, "test": 2}


def _make_scene_module():
    """scripts/make_scene.py as a module (it imports Mitsuba only inside its render functions)."""
    spec = importlib.util.spec_from_file_location("make_scene", ROOT / "scripts" / "make_scene.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


# ------------------------------------------------------------------------------------ source scene


def source_seed(command: str | None) -> int:
    """The ``--seed`` of make_scene.py's recorded command (its default 0 when absent)."""
    toks = shlex.split(command or "")
    for k, t in enumerate(toks):
        if t == "--seed" and k + 1 < len(toks):
            return int(toks[k + 1])
        if t.startswith("--seed="):
            return int(t.split("=", 1)[1])
    return 0


def read_source(like: Path) -> tuple[dict, object]:
    """(gt.json of the source, its Scene) with clear errors for what a fast scene needs."""
    gj = like / "gt.json"
    if not gj.is_file():
        raise FileNotFoundError(
            f"{gj} not found: --like must be a scene folder made by scripts/make_scene.py (gt.json, meshes/, "
            "textures/, train_XXX/)"
        )
    gt = json.loads(gj.read_text())
    for key in ("objects", "lights", "train_light"):
        if not gt.get(key):
            raise ValueError(f"{gj} has no {key!r}: not a scripts/make_scene.py scene")
    for name, ob in gt["objects"].items():
        for f in [ob["mesh"], *ob.get("textures", {}).values()]:
            if not (like / f).is_file():
                raise FileNotFoundError(f"{like / f} (object {name!r} of {gj}) is missing")
    scene = load_scene(like, format="tensoir")
    for name in gt["lights"]:
        lt = scene.lights.get(name)
        if lt is None or lt.path is None:
            raise FileNotFoundError(
                f"env map of light {name!r} ({gt['lights'][name].get('file')!r} relative to {like}) not found"
            )
    if gt["train_light"] not in gt["lights"]:
        raise ValueError(
            f"{gj}: train_light {gt['train_light']!r} is not among its lights {list(gt['lights'])}"
        )
    return gt, scene


def place_cameras(
    mode: str, scene, gt: dict, width: int, height: int, n: dict[str, int], seed: int | None
) -> dict[str, list[Camera]]:
    """{split: cameras} at width × height: make_scene.py's spiral for these counts, or the source's
    first views (module docstring)."""
    src = scene.cameras
    if mode == "source":
        out = {}
        for split, k in n.items():
            if k > len(src[split]):
                raise ValueError(
                    f"--cameras source: the source has {len(src[split])} {split} views, asked {k}"
                )
            out[split] = [
                Camera.from_blender(c.to_blender_c2w(), width, height, fov_x=c.fov_x, name=c.name)
                for c in src[split][:k]
            ]
        return out
    ms = _make_scene_module()
    ref = src["train"]
    radius = float(np.median([float(c.center.norm()) for c in ref]))
    fov_deg = math.degrees(ref[0].fov_x)
    seed = source_seed(gt.get("command")) if seed is None else seed
    return {
        split: ms.make_cameras(k, radius, width, height, fov_deg, seed + CAMERA_SEED_OFFSET[split], split)
        for split, k in n.items()
    }


# ------------------------------------------------------------------------------------ rendering


def mis_counts(spp: int) -> tuple[int, int, int]:
    """(n_cos, n_ggx, n_light) of ``spp`` MIS samples: the paper's 8/4/4 proportions, as
    shade_gbuffer splits one integer (passed explicitly so gt.json records what was used)."""
    return spp - 2 * (spp // 4), spp // 4, spp // 4


def view_seed(base: int, split: str, index: int, light: str) -> int:
    """An independent MIS seed per (view, light), stable across runs."""
    return zlib.crc32(f"{base}/{split}/{index}/{light}".encode()) & 0xFFFFFFFF


def render_view(
    gtm, mesh, envs: dict, cam: Camera, lights: list[str], ss: int, spp: int, seeds: dict
) -> tuple[dict, dict]:
    """One view: the GT maps of make_scene.py and the (straight rgb, alpha) of each light, as numpy.

    gtm: GTMesh; mesh: its RelightMesh; envs: {light: RelightEnv}, all on one device; seeds:
    {light: int}. Returns a write_tensoir_view record without ``relit`` and {light: (rgb, alpha)}.
    """
    gb, _ = gtm.gbuffer(cam, supersample=ss)
    maps = footprint_maps(gb, ss)
    images = {}
    for lt in lights:
        o = render_premultiplied(gb, ss, mesh, envs[lt], mis_counts(spp), seed=seeds[lt])
        rgb, a = straight_alpha(o["prem"], o["cov"])
        images[lt] = (rgb.cpu().numpy(), a.cpu().numpy())
        del o
    del gb
    np_ = lambda x: x.cpu().numpy()  # noqa: E731
    rec = {k: np_(maps[k]) for k in ("albedo", "normal", "roughness", "metallic", "depth")}
    rec["camera"] = cam.to("cpu")
    return rec, images


def _check_device(name: str) -> torch.device:
    from irgspp._native import has_native

    dev = torch.device(name)
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise SystemExit("--device cuda: no CUDA GPU visible (use --device cpu)")
        missing = [op for op in ("meshbvh_build", "relight") if not has_native(op, dev)]
        if missing:
            raise SystemExit(
                f"--device cuda: the native extension has no CUDA kernels for {missing}; build it with CUDA "
                "first (bash scripts/gpu_check.sh tests, or pip install -e . on the GPU machine)"
            )
    return dev


def generate(args) -> Path:
    like, out = Path(args.like), Path(args.out)
    gt, scene = read_source(like)
    w0, h0 = scene.cameras["train"][0].width, scene.cameras["train"][0].height
    width, height = args.width or w0, args.height or h0
    n = {
        "train": args.n_train or len(scene.cameras["train"]),
        "test": len(scene.cameras.get("test", [])) if args.n_test is None else args.n_test,
    }
    if width * height * args.supersample**2 > MAX_SUBPIXELS:
        raise SystemExit(
            f"{width}x{height} at supersample {args.supersample} is {width * height * args.supersample**2} "
            f"sub-pixels per view, above MAX_SUBPIXELS = {MAX_SUBPIXELS} (lower --supersample or the size)"
        )
    dev = _check_device(args.device)
    if out.exists() and not args.force:
        raise SystemExit(f"{out} exists: pass --force to replace it")
    t0 = time.time()
    cams = place_cameras(args.cameras, scene, gt, width, height, n, args.seed)
    train_light = gt["train_light"]
    relit = [lt for lt in gt["lights"] if lt != train_light]
    gtm = load_gt_mesh(like).to(dev)
    mesh = gtm.relight_mesh()
    from irgspp.render import RelightEnv

    envs = {lt: RelightEnv(scene.lights[lt].load(dev)) for lt in [train_light, *relit]}

    tmp = out.with_name(out.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    try:
        for ob in gt["objects"].values():
            for f in [ob["mesh"], *ob["textures"].values()]:
                (tmp / f).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(like / f, tmp / f)
        gt_cams = _render_all(args, cams, gtm, mesh, envs, train_light, relit, tmp)
        write_json(tmp / "gt.json", _gt_json(args, gt, like, out, cams, gt_cams, train_light, dev, t0))
        if out.exists():
            shutil.rmtree(out)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)  # nothing half-written stays behind
        raise
    print(f"done in {time.time() - t0:.1f} s -> {out}", flush=True)
    return out


def _render_all(args, cams, gtm, mesh, envs, train_light, relit, tmp) -> dict:
    from tqdm import tqdm

    gt_cams = {}
    bar = tqdm(total=sum(len(c) for c in cams.values()), desc="views", disable=args.quiet, dynamic_ncols=True)
    for split, cs in cams.items():
        gt_cams[split] = []
        lights = [train_light, *relit] if split == "test" else [train_light]
        for i, cam in enumerate(cs):
            seeds = {lt: view_seed(args.render_seed, split, i, lt) for lt in lights}
            rec, images = render_view(gtm, mesh, envs, cam, lights, args.supersample, args.spp, seeds)
            rec["rgb"], rec["alpha"] = images[train_light]
            rec["depth_valid"] = rec["alpha"] > DEPTH_VALID_ALPHA
            rec["relit"] = {lt: images[lt] for lt in relit if lt in images}
            write_tensoir_view(tmp, split, i, rec)
            c = rec["camera"]
            gt_cams[split].append(
                {
                    "name": f"{split}_{i:03d}",
                    "width": c.width,
                    "height": c.height,
                    "fov_x": c.fov_x,
                    "c2w_blender": c.to_blender_c2w().double().numpy().tolist(),
                    "K": c.K.double().numpy().tolist(),
                }
            )
            bar.update(1)
    bar.close()
    return gt_cams


def _gt_json(args, src: dict, like: Path, out: Path, cams, gt_cams, train_light, dev, t0) -> dict:
    spp = args.spp
    lights = {}
    for lt, spec in src["lights"].items():
        path = (like / spec["file"]).resolve()
        lights[lt] = {**spec, "file": os.path.relpath(path, out.resolve())}
    return {
        "generator": GENERATOR,
        "command": args.command,
        "renderer": {
            "name": "irgspp (irgspp.render.shade_gbuffer on the GT mesh), NOT Mitsuba",
            "supersample": args.supersample,
            "spp_per_subpixel": spp,
            "mis_counts_cos_ggx_light": list(mis_counts(spp)),
            "spp_per_pixel": spp * args.supersample**2,
            "denoiser": "off",
            "bounces": "direct + one bounce (secondary hits shaded by split-sum, vertex materials)",
            "pixel_filter": "box over supersample x supersample sub-pixel centres",
            "render_seed": args.render_seed,
            "device": str(dev),
            "torch": torch.__version__,
        },
        "source": {
            "scene": str(like),
            "generator": src.get("generator"),
            "command": src.get("command"),
            "mitsuba": src.get("mitsuba"),
        },
        "notes": [
            "NOT Mitsuba ground truth: every image was rendered by irgspp's own renderer (Lambert + GGX "
            "metallic BRDF, MIS, one bounce, no denoising) from the source scene's GT meshes, textures and "
            "lights. Metrics on this scene are an in-model check of the pipeline, not a comparison with an "
            "independent ground truth.",
            "Cameras: "
            + ("the source's first views" if args.cameras == "source" else "make_scene.py's spiral")
            + f" at {cams['train'][0].width}x{cams['train'][0].height}.",
            "depth.png: camera z-depth, uint16 v/65535*15, 15 = background.",
            "albedo/roughness/metallic/normal: pixel-footprint averages over the object divided by coverage "
            "(from the same supersampled G-buffer).",
            "rgba*.png: sRGB colour with straight alpha; light = scale * env map (the source's scales).",
        ],
        "train_light": train_light,
        "lights": lights,
        "objects": src["objects"],
        "cameras": gt_cams,
        "render_seconds": round(time.time() - t0, 1),
    }


def main(argv=None) -> Path:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--like", required=True, help="scene made by scripts/make_scene.py (gt.json, meshes/, ...)"
    )
    ap.add_argument("--out", required=True)
    ap.add_argument("--width", type=int, default=None, help="default: the source's")
    ap.add_argument("--height", type=int, default=None, help="default: the source's")
    ap.add_argument("--n-train", type=int, default=None, help="default: the source's")
    ap.add_argument("--n-test", type=int, default=None, help="default: the source's")
    ap.add_argument("--cameras", choices=("spiral", "source"), default="spiral")
    ap.add_argument(
        "--seed", type=int, default=None, help="camera seed (default: the source's make_scene seed)"
    )
    ap.add_argument("--render-seed", type=int, default=0, help="seed of the MIS samples")
    ap.add_argument("--supersample", type=int, default=2, help="s: s x s sub-pixels per pixel")
    ap.add_argument(
        "--spp", type=int, default=DEFAULT_SPP, help="MIS samples per sub-pixel (split 1/2, 1/4, 1/4)"
    )
    ap.add_argument("--device", default="cpu", help="cpu or cuda (needs the CUDA build of irgspp._C)")
    ap.add_argument("--force", action="store_true", help="replace --out if it exists")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    for k in ("width", "height", "n_train"):
        v = getattr(args, k)
        if v is not None and v < 1:
            ap.error(f"--{k.replace('_', '-')} must be >= 1, got {v}")
    if args.n_test is not None and args.n_test < 0:
        ap.error(f"--n-test must be >= 0, got {args.n_test}")
    if args.supersample < 1 or args.spp < 1:
        ap.error(f"--supersample and --spp must be >= 1, got {args.supersample} and {args.spp}")
    args.command = f"python {GENERATOR} " + " ".join(argv if argv is not None else sys.argv[1:])
    return generate(args)


if __name__ == "__main__":
    main()
