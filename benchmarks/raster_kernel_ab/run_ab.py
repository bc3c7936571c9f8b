"""A/B timing of rasterizer kernel variants (libraries built by build.sh) on the same inputs.

Per N (100k / 300k / 1M surface splats, one 800x800 camera, bench_raster's scene) and D (6 and 16
blended channels): render forward, render backward (all gradients, and channels only), and the
preprocess backward, in ms (CUDA events, median of 30 after warm-up). Each variant runs its own
forward before its backward; ``rel_diff_vs_first`` is max|out - out_0| / max|out_0| against the
first variant named. Writes JSON to --out.

    python benchmarks/raster_kernel_ab/run_ab.py base,new --out raster_kernel_ab.json
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import sys

import torch

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))
sys.path.insert(0, ROOT)
from irgspp._native import native_op  # noqa: E402
from irgspp.camera import stack_cameras  # noqa: E402
from irgspp.raster._op import bin_tiles  # noqa: E402
from irgspp.raster.scenes import orbit_cameras, sphere_scene  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
NEAR, FAR = 0.2, 100.0
W = H = 800
NUL = ctypes.c_void_p(0)


def _p(t):
    return ctypes.c_void_p(t.data_ptr())


def _f(x):
    return ctypes.c_float(x)


def timeit(fn, pre=None, reps=30):
    """Median ms of fn() (CUDA events), pre() run before each call outside the timed region."""
    for _ in range(3):
        if pre:
            pre()
        fn()
    torch.cuda.synchronize()
    ts = []
    for _ in range(reps):
        if pre:
            pre()
        a, b = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        a.record()
        fn()
        b.record()
        b.synchronize()
        ts.append(a.elapsed_time(b))
    ts.sort()
    return ts[len(ts) // 2]


def rel(a, b):
    return float((a - b).abs().max() / b.abs().max().clamp_min(1e-20))


def run_variant(lib, s, pre, ch, g_acc, g_aux, with_pre_bwd):
    """Times one variant's kernels on one input; returns (row, outputs)."""
    n, D = s["means"].shape[0], ch.shape[-1]
    Hm, c2, rect, ts, ids = pre["H"], pre["c2"], pre["rect"], pre["tile_start"], pre["ids"]
    dev = Hm.device
    acc, aux = torch.empty(1, H, W, D, device=dev), torch.empty(1, H, W, 5, device=dev)
    tf = torch.empty(1, H, W, device=dev)
    last = torch.empty(1, H, W, device=dev, dtype=torch.int32)
    med = torch.empty_like(last)
    # C and N are long long in ab_api.cu: pass them as such (a bare int is a 32-bit C int).
    fa = (
        ctypes.c_longlong(1),
        ctypes.c_longlong(n),
        D,
        W,
        H,
        _f(NEAR),
        _f(FAR),
        _p(ts),
        _p(ids),
        _p(Hm),
        _p(c2),
        _p(s["opacities"]),
        _p(rect),
        _p(ch),
    )
    state = (_p(tf), _p(last), _p(med), _p(g_acc), _p(g_aux))
    grads = [torch.zeros_like(Hm), torch.zeros_like(c2), torch.zeros(n, device=dev), torch.zeros_like(ch)]

    def zero():
        for t in grads:
            t.zero_()

    def fwd():
        lib.ab_render_fwd(*fa, _p(acc), _p(aux), _p(tf), _p(last), _p(med))

    def bwd():
        lib.ab_render_bwd(*fa, *state, *(_p(t) for t in grads))

    def bwd_channels():
        lib.ab_render_bwd(*fa, *state, NUL, NUL, NUL, _p(grads[3]))

    row = {"fwd_ms": timeit(fwd), "bwd_ms": timeit(bwd, zero)}
    row["bwd_ch_only_ms"] = timeit(bwd_channels, grads[3].zero_)
    zero()
    bwd()
    torch.cuda.synchronize()
    outs = dict(zip(("acc", "aux", "gH", "gc2", "go", "gch"), (acc, aux, *grads), strict=True))
    outs = {k: v.clone() for k, v in outs.items()}
    if with_pre_bwd:
        g = torch.Generator(device=dev).manual_seed(5)
        up = [torch.randn(pre[k].shape, device=dev, generator=g) for k in ("H", "c2", "rgb", "normal")]
        up[0], up[1] = up[0] * 1e-3, up[1] * 1e-3
        out_g = [torch.zeros_like(s[k]) for k in ("means", "quats", "scales", "sh_coeffs")]
        K = s["sh_coeffs"].shape[1]
        inputs = [s[k] for k in ("means", "quats", "scales", "sh_coeffs")] + [
            pre[k] for k in ("vm", "Ks", "cp", "rect")
        ]
        pa = (
            ctypes.c_longlong(1),
            ctypes.c_longlong(n),
            K,
            3,
            W,
            H,
            _f(NEAR),
            _f(FAR),
            *(_p(t) for t in inputs + up + out_g),
        )

        def pre_bwd():
            lib.ab_preprocess_bwd(*pa)

        row["pre_bwd_ms"] = timeit(pre_bwd, out_g[3].zero_)
        out_g[3].zero_()
        pre_bwd()
        torch.cuda.synchronize()
        outs.update({k: t.clone() for k, t in zip(("gm", "gq", "gs", "gsh"), out_g, strict=True)})
    return row, outs


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("variants", help="comma-separated variant names (lib_NAME.so); the first is the baseline")
    ap.add_argument("--out", default="raster_kernel_ab.json")
    args = ap.parse_args()
    variants = args.variants.split(",")
    dev = torch.device("cuda")
    cams = orbit_cameras(1, W, H, radius=3.0, fov_x=0.8, device=dev, seed=0)
    cam = stack_cameras(cams)
    vm, Ks = cam["world_to_cam"].float().contiguous(), cam["K"].float().contiguous()
    cp = cam["cam_to_world"][:, :3, 3].float().contiguous()
    libs = {v: ctypes.CDLL(os.path.join(HERE, f"lib_{v}.so")) for v in variants}
    rows = []
    for n in (100_000, 300_000, 1_000_000):
        s = sphere_scene(n, seed=0, device=dev)
        out = native_op("raster_preprocess", dev)(
            s["means"],
            s["quats"],
            s["scales"],
            s["opacities"],
            s["sh_coeffs"],
            3,
            vm,
            Ks,
            cp,
            W,
            H,
            NEAR,
            FAR,
        )
        pre = dict(zip(("H", "c2", "depth", "rect", "rgb", "normal"), out[:6], strict=True))
        pre["tile_start"], pre["ids"] = bin_tiles(pre["rect"], pre["depth"], W, H)
        pre.update(vm=vm, Ks=Ks, cp=cp)
        g = torch.Generator(device=dev).manual_seed(1)
        for D in (6, 16):
            extra = [torch.rand(1, n, D - 6, device=dev, generator=g)] if D > 6 else []
            ch = torch.cat([pre["rgb"], pre["normal"], *extra], -1).contiguous()
            g_acc = torch.randn(1, H, W, D, device=dev, generator=g)
            g_aux = torch.randn(1, H, W, 5, device=dev, generator=g) * 0.1
            ref = None
            for v in variants:
                row, outs = run_variant(libs[v], s, pre, ch, g_acc, g_aux, D == 6)
                row = {"variant": v, "N": n, "D": D, **row}
                if ref is None:
                    ref = outs
                else:
                    row["rel_diff_vs_first"] = {k: rel(outs[k], ref[k]) for k in outs}
                rows.append(row)
                print(json.dumps(row), flush=True)
    with open(args.out, "w") as f:
        json.dump({"device": torch.cuda.get_device_name(), "variants": variants, "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
