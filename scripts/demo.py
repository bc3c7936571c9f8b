#!/usr/bin/env python3
"""The main job: train -> relight -> evaluate on the built-in demo scene.

    python scripts/demo.py                 # CPU: short schedule, low resolution (configs/demo_cpu.yaml)
    python scripts/demo.py --device cuda   # GPU: full settings (configs/full_gpu.yaml)

Scene: assets/scenes/demo when present, else assets/scenes/tiny (the run says which). Output in
out/demo/ (or --out): checkpoints, log.jsonl, config.yaml, relit images (<out>/relight/<light>/),
metrics.json and metrics.md; the metrics table is printed at the end.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=os.path.join(ROOT, "out", "demo"))
    ap.add_argument(
        "--device", default="cpu", help="cpu (short demo schedule) or a GPU device (full settings)"
    )
    ap.add_argument("--scene", default=None, help="scene folder (default: assets/scenes/demo, else tiny)")
    ap.add_argument(
        "--config", default=None, help="config (default: demo_cpu.yaml on CPU, full_gpu.yaml on GPU)"
    )
    ap.add_argument("--keep", action="store_true", help="resume in --out instead of starting fresh")
    ap.add_argument("overrides", nargs="*", help="extra key=value config overrides")
    a = ap.parse_args()

    import evaluate as evaluate_script
    import irgspp
    import relight as relight_script
    import train as train_script

    scene = a.scene
    if scene is None:
        demo = os.path.join(ROOT, "assets", "scenes", "demo")
        scene = demo if os.path.isdir(demo) else os.path.join(ROOT, "assets", "scenes", "tiny")
    on_cpu = a.device == "cpu"
    config = a.config or os.path.join(ROOT, "configs", "demo_cpu.yaml" if on_cpu else "full_gpu.yaml")
    info = irgspp.native_info()
    print(f"irgspp {irgspp.__version__}: native built={info['built']} cuda={info['cuda']}")
    print(f"scene {scene}, config {config}, device {a.device}")
    if os.path.isdir(a.out) and not a.keep:
        shutil.rmtree(a.out)
    t0 = time.time()
    ov = [f"data.path={scene}", *a.overrides]
    rc = train_script.main(
        ["--config", config, "--out", a.out, "--device", a.device, *ov] + (["--resume"] if a.keep else [])
    )
    if rc:
        return rc
    t_train = time.time() - t0
    import json

    from irgspp.data import load_scene

    sc = load_scene(scene)
    t1 = time.time()
    lights = [sc.lights[n] for n in sc.relight_names if sc.lights.get(n) and sc.lights[n].path is not None]
    if lights:
        # Each map at the exposure scale the scene's relit GT was rendered with.
        args = ["--run", a.out, "--device", a.device, "--views", "4", "--materials"]
        for light in lights:
            args += ["--env", str(light.path), "--env-scale", str(light.scale)]
        rc = relight_script.main(args)
        if rc:
            return rc
    t_relight = time.time() - t1
    t2 = time.time()
    rc = evaluate_script.main(["--run", a.out, "--device", a.device])
    if rc:
        return rc
    t_eval = time.time() - t2
    with open(os.path.join(a.out, "metrics.json")) as f:
        res = json.load(f)
    print(
        f"\ntimes: train {t_train:.0f} s, relight {t_relight:.0f} s, evaluate {t_eval:.0f} s, "
        f"total {time.time() - t0:.0f} s"
    )
    print(f"renderer: {res.get('renderer')}")
    print(f"relit images: {os.path.join(a.out, 'relight')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
