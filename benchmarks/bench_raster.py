"""2DGS rasterizer benchmark: irgspp.rasterize vs gsplat 1.5.3 ``rasterization_2dgs`` (when importable).

Same Gaussians (surfels on a bumpy sphere, tangent to it, facing outward, SH degree 3), one
800x800 camera, N = 100k / 300k / 1M. Both render RGB, alpha, expected depth, normals, depth
distortion and median depth (gsplat render_mode="RGB+ED", distloss=True, which also computes its
normal-from-depth; we add our depth_to_normal to match). Reports forward and forward+backward
milliseconds and peak CUDA memory, and compares outputs where both define them the same way (RGB,
alpha: identical definitions; depth and normal are reported for information: gsplat's expected
depth uses each splat's centre depth, ours the per-pixel hit depth as 2DGS; normals compared as
alpha·normal against gsplat's unnormalised world normals). Differences are also reported with every
opacity clamped to 0.98, where the two alpha clamps (0.99 ours, 0.999 gsplat) never apply, and
``profiles`` lists each implementation's forward+backward time per kernel (torch.profiler).
``order_sensitivity`` finds the pixels of our own render that float32 rounding differences can move:
every pair of splats whose depth keys are within 4 ulp swapped (deterministic renders; near-tied
splats have no common order between two implementations), and every opacity moved by 1e-3
relative (splats at the 1/255 cut or blend steps at the T stop, included by one implementation
and not the other); the comparison is repeated on the pixels no such change moves. ``binning``
times the tile binning alone on each scene's preprocessed rectangles and depths: the torch
reference ``reference.bin_tiles`` (the former implementation) vs the native ``raster_bin`` op, both
on the device, with their peak memory and whether their outputs are identical.

    python benchmarks/bench_raster.py --out benchmarks/results/bench_raster.json
    python benchmarks/bench_raster.py --quick --device cpu
"""

from __future__ import annotations

import os
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from common import parser, peak_memory_mb, time_fn, write_results  # noqa: E402

from irgspp._native import native_op  # noqa: E402
from irgspp.camera import stack_cameras  # noqa: E402
from irgspp.raster import depth_to_normal, rasterize, reference  # noqa: E402
from irgspp.raster._op import bin_tiles  # noqa: E402
from irgspp.raster.scenes import orbit_cameras, sphere_scene  # noqa: E402

NEAR, FAR = 0.2, 100.0


def _loss_weights(shape_hw, device, seed=0):
    g = torch.Generator().manual_seed(seed)
    h, w = shape_hw
    return {
        k: torch.randn(1, h, w, c, generator=g).to(device)
        for k, c in (("rgb", 3), ("a", 1), ("d", 1), ("n", 3))
    }


# gsplat's rasterization_2dgs is 2DGS's max(G, G_lowpass): compare and time that definition (the
# default "area" weight only adds a 3x3 determinant where the low-pass term would win).
LOWPASS = "max"


def ours_fn(scene, cams, weights, backward: bool):
    def run():
        s = scene
        if backward:
            s = {k: v.detach().requires_grad_(True) for k, v in scene.items()}
        out = rasterize(**s, cameras=cams, near_plane=NEAR, far_plane=FAR, lowpass=LOWPASS)
        dn = depth_to_normal(out.depth, cams)
        if backward:
            loss = (
                (weights["rgb"] * out.rgb).sum()
                + (weights["a"] * out.alpha).sum()
                + (weights["d"] * out.depth).sum()
                + (weights["n"] * out.normal).sum()
                + out.distortion.sum()
                + (weights["d"] * out.median_depth).sum()
                + (weights["n"] * dn).sum()
            )
            loss.backward()
        return out

    return run


def gsplat_fn(gs_raster, scene, cams, weights, backward: bool):
    cam = stack_cameras(cams)
    viewmats, Ks = cam["world_to_cam"], cam["K"]
    w, h = cams[0].width, cams[0].height

    def run():
        s = scene
        if backward:
            s = {k: v.detach().requires_grad_(True) for k, v in scene.items()}
        scales3 = torch.cat([s["scales"], torch.ones_like(s["scales"][:, :1])], dim=-1)
        colors, alphas, normals, surf_normals, distort, median, _ = gs_raster(
            s["means"],
            s["quats"],
            scales3,
            s["opacities"],
            s["sh_coeffs"],
            viewmats,
            Ks,
            w,
            h,
            near_plane=NEAR,
            far_plane=FAR,
            sh_degree=3,
            render_mode="RGB+ED",
            distloss=True,
        )
        if backward:
            loss = (
                (weights["rgb"] * colors[..., :3]).sum()
                + (weights["a"] * alphas).sum()
                + (weights["d"] * colors[..., 3:4]).sum()
                + (weights["n"] * normals).sum()
                + distort.sum()
                + (weights["d"] * median).sum()
                + (weights["n"] * surf_normals).sum()
            )
            loss.backward()
        return colors, alphas, normals

    return run


def _preprocess(scene, opacities, cams, dev) -> tuple:
    """The native preprocess of one scene (with the given opacities): H, c2, depth, rect, rgb,
    normal."""
    cam = stack_cameras(cams)
    degree = int(round(scene["sh_coeffs"].shape[1] ** 0.5)) - 1
    with torch.no_grad():
        out = native_op("raster_preprocess", dev)(
            scene["means"],
            scene["quats"],
            scene["scales"],
            opacities,
            scene["sh_coeffs"],
            degree,
            cam["world_to_cam"].float().contiguous(),
            cam["K"].float().contiguous(),
            cam["cam_to_world"][:, :3, 3].float().contiguous(),
            cams[0].width,
            cams[0].height,
            NEAR,
            FAR,
        )
    return tuple(out[:6])


def bin_timing(scene, cams, dev, repeat: int) -> dict:
    """Tile binning of one scene (the rectangles and depths of the native preprocess): torch
    reference vs native op, ms (median) and peak MiB, and whether the lists are identical."""
    w, h = cams[0].width, cams[0].height
    _, _, depth, rect, _, _ = _preprocess(scene, scene["opacities"], cams, dev)
    ref_fn = lambda: reference.bin_tiles(rect, depth, w, h)  # noqa: E731
    nat_fn = lambda: bin_tiles(rect, depth, w, h)  # noqa: E731
    ref, nat = ref_fn(), nat_fn()
    row = {"N": scene["means"].shape[0], "pairs": int(nat[1].numel())}
    row["reference_ms"] = time_fn(ref_fn, dev, warmup=2, repeat=repeat)["median_ms"]
    row["native_ms"] = time_fn(nat_fn, dev, warmup=2, repeat=repeat)["median_ms"]
    row["speedup"] = row["reference_ms"] / row["native_ms"]
    row["reference_peak_mb"] = peak_memory_mb(ref_fn, dev)
    row["native_peak_mb"] = peak_memory_mb(nat_fn, dev)
    row["identical"] = bool(torch.equal(ref[0], nat[0]) and torch.equal(ref[1], nat[1]))
    return row


# Depth keys within this many ulp of each other count as having no common order between two
# float32 implementations (each rounds a centre's camera z within ~2 ulp of the exact value; on
# the bench scenes gsplat's keys and ours differ by <= 2 ulp, docs/raster_vs_gsplat.md).
ORDER_GAP_ULP = 4
# Relative change of every opacity in the cut / stop probe: two float32 evaluations of o·G at the
# alpha >= 1/255 cut differ by up to ~4.4e-4 relative on the bench scenes, and T·(1 - alpha) at the
# T < 1e-4 stop moves by ~alpha/(1 - alpha) times this.
THRESHOLD_REL = 1e-3
# A pixel whose second difference under that scaling exceeds this counts as a flip (a splat
# crossing the cut, or a blend step crossing the stop, on one side only).
THRESHOLD_FLIP = 5e-5
# Splats seen this close to edge-on (|cos| between the normal and the view direction to the
# centre) have ill-conditioned float32 hits (~1e-3 relative between two evaluations): the pixels
# of their rectangles are left out too.
GRAZE_COS = 0.05


def order_sensitivity(scene, cams, dev) -> tuple[dict, torch.Tensor]:
    """The pixels of our own render that float32 rounding differences between two implementations
    of the same definition can move by more than noise: the order of near-tied depth keys, and
    splats or blend steps at the alpha cut / transmittance stop.

    Ordering, deterministic: for every bit b of the splat index and s in {0, 1}, the depth keys of
    the splats whose bit b is s move back by ORDER_GAP_ULP + 1 ulp and the scene is re-binned and
    rendered. Two splats whose keys are within ORDER_GAP_ULP ulp differ in some bit b, and the
    render that moves only the front one of them swaps them, whatever their index order; no pair
    further apart is ever swapped. 2·ceil(log2 N) renders (native ops, opacity <= 0.98 as in the
    comparison).
    Cut and stop: two renders with every opacity × (1 ± THRESHOLD_REL). A smooth change is odd in
    the perturbation to first order, so the second difference r(+) + r(-) - 2·r(0) is
    O(THRESHOLD_REL²), while a splat crossing the 1/255 cut or a step crossing the T < 1e-4 stop
    on one side only jumps it by up to alpha_min·T or the skipped weight; pixels beyond
    THRESHOLD_FLIP are flips.
    Edge-on splats: no perturbation finds them; the rectangles of visible splats with
    |cos(normal, view)| < GRAZE_COS are left out (a coarse superset of the pixels they weigh on).
    Returns the stats of the largest change per pixel (ordering and threshold separately) and the
    [C,H,W] mask of pixels that any ordering render changed by more than 1e-6 (RGB or alpha), the
    threshold probe flagged, or a grazing splat's rectangle covers.
    """
    w, h = cams[0].width, cams[0].height
    op = scene["opacities"].clamp(max=0.98)
    Hm, c2, depth, rect, rgb, normal = _preprocess(scene, op, cams, dev)
    with torch.no_grad():
        ch = torch.cat([rgb, normal], -1).contiguous()

        def render(d, o=op):
            ts, ids = bin_tiles(rect, d, w, h)
            acc, aux, *_ = native_op("raster_render", dev)(ts, ids, Hm, c2, o, rect, ch, w, h, NEAR, FAR)
            return acc[..., :3], aux[..., 0]

        rgb0, a0 = render(depth)
        n = depth.shape[-1]
        idx = torch.arange(n, device=dev)
        back = torch.full_like(depth, float("inf"))
        worst_rgb = torch.zeros_like(a0)
        worst_a = torch.zeros_like(a0)
        renders = 0
        for b in range(max(1, (n - 1).bit_length())):
            for s in (0, 1):
                pick = (((idx >> b) & 1) == s)[None].expand_as(depth)
                d = depth
                for _ in range(ORDER_GAP_ULP + 1):
                    d = torch.where(pick, torch.nextafter(d, back), d)
                rgb1, a1 = render(d.contiguous())
                renders += 1
                worst_rgb = torch.maximum(worst_rgb, (rgb1 - rgb0).abs().amax(-1))
                worst_a = torch.maximum(worst_a, (a1 - a0).abs())
        rgb_p, a_p = render(depth, (op * (1.0 + THRESHOLD_REL)).contiguous())
        rgb_m, a_m = render(depth, (op * (1.0 - THRESHOLD_REL)).contiguous())
        thr_rgb = (rgb_p + rgb_m - 2 * rgb0).abs().amax(-1)
        thr_a = (a_p + a_m - 2 * a0).abs()
    inner = _tile_interior(h, w, dev)
    zeros = torch.zeros_like(worst_rgb[:, inner])
    flip = (thr_rgb > THRESHOLD_FLIP) | (thr_a > THRESHOLD_FLIP)
    stats = {
        "order_renders": renders,
        "order_gap_ulp": ORDER_GAP_ULP,
        "tile_interior_rgb_change": _diff(worst_rgb[:, inner], zeros),
        "tile_interior_alpha_change": _diff(worst_a[:, inner], zeros),
        "threshold_rel": THRESHOLD_REL,
        "threshold_tile_interior_rgb_second_difference": _diff(thr_rgb[:, inner], zeros),
        "threshold_tile_interior_alpha_second_difference": _diff(thr_a[:, inner], zeros),
        "threshold_flip_fraction": float(flip[:, inner].float().mean()),
    }
    graze = _grazing_mask(scene["means"], normal, rect, cams, h, w)
    stats["grazing_tile_interior_fraction"] = float(graze[:, inner].float().mean())
    # Ordering: 1e-6, far below the 1e-4 criterion and far above the float noise of one render vs
    # another (a re-binned render of unchanged keys is bit-identical).
    mask = (worst_rgb > 1e-6) | (worst_a > 1e-6) | flip | graze
    stats["masked_tile_interior_fraction"] = float(mask[:, inner].float().mean())
    return stats, mask


def _grazing_mask(means, normal, rect, cams, h: int, w: int) -> torch.Tensor:
    """[C,H,W] bool: pixels inside the rectangle of a visible splat seen within GRAZE_COS of
    edge-on (normal [C,N,3] and rect [C,N,4] = x0, y0, x1, y1 exclusive, of the preprocess)."""
    out = []
    for c, cam in enumerate(cams):
        view = means - cam.center.to(means)
        cos = (normal[c] * view).sum(-1).abs() / view.norm(dim=-1).clamp_min(1e-30)
        r = rect[c].long()
        sel = (cos < GRAZE_COS) & (r[:, 2] > r[:, 0]) & (r[:, 3] > r[:, 1])
        x0, y0, x1, y1 = r[sel].unbind(-1)
        # 2D difference array: +1 at (y0, x0) and (y1, x1), -1 at (y0, x1) and (y1, x0)
        d = torch.zeros((h + 1) * (w + 1), dtype=torch.int32, device=means.device)
        one = torch.ones_like(x0, dtype=torch.int32)
        for yy, xx, sgn in ((y0, x0, 1), (y1, x1, 1), (y0, x1, -1), (y1, x0, -1)):
            d.index_add_(0, yy * (w + 1) + xx, sgn * one)
        cover = d.reshape(h + 1, w + 1).cumsum(0).cumsum(1)[:h, :w]
        out.append(cover > 0)
    return torch.stack(out)


def _kernel_profile(fn, dev, iters: int = 3, top: int = 14) -> list[dict]:
    """Self time per operator / kernel of fn() (device time on CUDA), ms per call, largest first."""
    from torch.profiler import ProfilerActivity, profile

    on_gpu = dev.type == "cuda"
    fn()
    acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if on_gpu else [])
    with profile(activities=acts) as prof:
        for _ in range(iters):
            fn()
        if on_gpu:
            torch.cuda.synchronize(dev)

    def self_us(e) -> float:
        return float(e.self_device_time_total if on_gpu else e.self_cpu_time_total)

    ev = sorted((e for e in prof.key_averages() if self_us(e) > 0), key=self_us, reverse=True)
    return [
        {"name": e.key[:90], "ms_per_call": self_us(e) / 1e3 / iters, "count_per_call": e.count / iters}
        for e in ev[:top]
    ]


def _tile_interior_1d(n: int, dev=None, margin: int = 3) -> torch.Tensor:
    """[n] bool: rows (or columns) whose index within its 16-px tile is in [margin, 15 - margin]."""
    m = torch.arange(n, device=dev) % 16
    return (m >= margin) & (m <= 15 - margin)


def _tile_interior(h: int, w: int, dev=None, margin: int = 3) -> torch.Tensor:
    """[H,W] bool: pixels at least `margin` px (pixel index) from every 16-px tile border."""
    return _tile_interior_1d(h, dev, margin)[:, None] & _tile_interior_1d(w, dev, margin)[None, :]


def _diff(a, b):
    d = (a - b).abs()
    return {
        "max": float(d.max()),
        "mean": float(d.mean()),
        "p99.9": float(torch.quantile(d.flatten()[:: max(1, d.numel() // 4_000_000)].float(), 0.999)),
        "frac_gt_1e-4": float((d > 1e-4).float().mean()),
    }


def main() -> None:
    args = parser(__doc__.splitlines()[0]).parse_args()
    dev = torch.device(args.device)
    sizes = [2_000, 5_000] if args.quick else [100_000, 300_000, 1_000_000]
    res = (96, 80) if args.quick else (800, 800)
    repeat = 3 if args.quick else 10
    gs_raster, gs_note = None, "skipped: --quick or not on CUDA"
    if dev.type == "cuda" and not args.quick:
        try:
            from gsplat import rasterization_2dgs as gs_raster  # noqa: N813

            gs_note = "gsplat " + __import__("gsplat").__version__
        except Exception as e:  # pragma: no cover - depends on the device machine
            gs_raster, gs_note = None, f"gsplat not importable: {type(e).__name__}: {e}"
    print(f"[bench_raster] device {dev}, sizes {sizes}, image {res}, {gs_note}", flush=True)

    cams = orbit_cameras(1, res[0], res[1], radius=3.0, fov_x=0.8, device=dev, seed=0)
    weights = _loss_weights((res[1], res[0]), dev)
    rows, comparisons, profiles, binning, sensitivity = [], [], [], [], []
    gs_built = False
    for n in sizes:
        scene = sphere_scene(n, seed=0, device=dev)
        with torch.no_grad():
            out = ours_fn(scene, cams, weights, False)()
        row = {"impl": "irgspp", "N": n}
        row["fwd_ms"] = time_fn(ours_fn(scene, cams, weights, False), dev, warmup=2, repeat=repeat)[
            "median_ms"
        ]
        row["fwdbwd_ms"] = time_fn(ours_fn(scene, cams, weights, True), dev, warmup=2, repeat=repeat)[
            "median_ms"
        ]
        row["peak_fwd_mb"] = peak_memory_mb(ours_fn(scene, cams, weights, False), dev)
        row["peak_fwdbwd_mb"] = peak_memory_mb(ours_fn(scene, cams, weights, True), dev)
        rows.append(row)
        print(f"[bench_raster] irgspp N={n}: {row}", flush=True)
        profiles.append(
            {"impl": "irgspp", "N": n, "fwdbwd": _kernel_profile(ours_fn(scene, cams, weights, True), dev)}
        )
        binning.append(bin_timing(scene, cams, dev, repeat))
        print(f"[bench_raster] binning N={n}: {binning[-1]}", flush=True)
        sens, tied = order_sensitivity(scene, cams, dev)
        sensitivity.append({"N": n, **sens})
        print(f"[bench_raster] order sensitivity N={n}: {sens}", flush=True)
        if gs_raster is None:
            continue
        try:
            if not gs_built:
                print("[bench_raster] gsplat JIT build starts (about 70 s on an H100) ...", flush=True)
                t0 = time.time()
                with torch.no_grad():
                    gsplat_fn(gs_raster, scene, cams, weights, False)()
                torch.cuda.synchronize()
                print(f"[bench_raster] gsplat ready after {time.time() - t0:.1f} s", flush=True)
                gs_built = True
            grow = {"impl": "gsplat", "N": n}
            grow["fwd_ms"] = time_fn(gsplat_fn(gs_raster, scene, cams, weights, False), dev, 2, repeat)[
                "median_ms"
            ]
            grow["fwdbwd_ms"] = time_fn(gsplat_fn(gs_raster, scene, cams, weights, True), dev, 2, repeat)[
                "median_ms"
            ]
            grow["peak_fwd_mb"] = peak_memory_mb(gsplat_fn(gs_raster, scene, cams, weights, False), dev)
            grow["peak_fwdbwd_mb"] = peak_memory_mb(gsplat_fn(gs_raster, scene, cams, weights, True), dev)
            rows.append(grow)
            profiles.append(
                {
                    "impl": "gsplat",
                    "N": n,
                    "fwdbwd": _kernel_profile(gsplat_fn(gs_raster, scene, cams, weights, True), dev),
                }
            )
            with torch.no_grad():
                colors, alphas, normals = gsplat_fn(gs_raster, scene, cams, weights, False)()
            comparisons.append(
                {
                    "N": n,
                    "fwdbwd_ratio_ours_over_gsplat": row["fwdbwd_ms"] / grow["fwdbwd_ms"],
                    "fwd_ratio_ours_over_gsplat": row["fwd_ms"] / grow["fwd_ms"],
                    "rgb_absdiff": _diff(out.rgb, colors[..., :3]),
                    "alpha_absdiff": _diff(out.alpha, alphas),
                    "depth_absdiff_info": _diff(out.depth, colors[..., 3:4]),
                    "normal_absdiff_info": _diff(out.normal * out.alpha, normals),
                }
            )
            # The same with every opacity <= 0.98, so neither alpha clamp (0.99 here as in IRGS,
            # 0.999 in gsplat) ever applies: what remains are the other definitional differences
            # (gsplat skips a splat where the homogeneous hit has z == 0 and evaluates every splat
            # on every pixel of its tiles; we fall back to the low-pass there and cut at each
            # splat's alpha >= 1/255 rectangle).
            low = dict(scene, opacities=scene["opacities"].clamp(max=0.98))
            with torch.no_grad():
                out_l = ours_fn(low, cams, weights, False)()
                colors_l, alphas_l, _ = gsplat_fn(gs_raster, low, cams, weights, False)()
            # gsplat lists a splat only in the tiles its ceil(3.33 sigma) box touches, while the
            # low-pass footprint reaches r/sqrt(2) ~ 2.4 px (alpha >= 1/255) from the centre: next
            # to a tile border gsplat drops contributions of sub-pixel splats centred in the next
            # tile. Pixels at least 3 px from every tile border see no such truncation.
            inner = _tile_interior(out_l.rgb.shape[1], out_l.rgb.shape[2], dev)
            comparisons[-1]["opacity_le_0.98"] = {
                "rgb_absdiff": _diff(out_l.rgb, colors_l[..., :3]),
                "alpha_absdiff": _diff(out_l.alpha, alphas_l),
                "tile_interior_fraction": float(inner.float().mean()),
                "tile_interior_rgb_absdiff": _diff(out_l.rgb[:, inner], colors_l[..., :3][:, inner]),
                "tile_interior_alpha_absdiff": _diff(out_l.alpha[:, inner], alphas_l[:, inner]),
            }
            # ... and leaving out the pixels our own render changes when near-tied depth keys swap
            # or alphas move across the 1/255 cut by float-level amounts (order_sensitivity): what
            # remains has one defined blending order and one defined set of blended splats.
            untied = inner[None] & ~tied
            comparisons[-1]["opacity_le_0.98"].update(
                tile_interior_untied_fraction=float(untied.float().mean()),
                tile_interior_untied_rgb_absdiff=_diff(out_l.rgb[untied], colors_l[..., :3][untied]),
                tile_interior_untied_alpha_absdiff=_diff(out_l.alpha[untied], alphas_l[untied]),
            )
            print(f"[bench_raster] gsplat N={n}: {grow}\n  compare {comparisons[-1]}", flush=True)
        except Exception as e:  # pragma: no cover - keep our numbers if gsplat breaks
            gs_note += f"; gsplat failed at N={n}: {type(e).__name__}: {e}"
            print(f"[bench_raster] {gs_note}", flush=True)
            gs_raster = None
        del scene
        if dev.type == "cuda":
            torch.cuda.empty_cache()
    write_results(
        args.out,
        "bench_raster",
        dev,
        rows,
        image=list(res),
        gsplat=gs_note,
        comparisons=comparisons,
        profiles=profiles,
        binning=binning,
        order_sensitivity=sensitivity,
        scene="sphere_scene (bumpy sphere, surfels tangent, SH degree 3), camera at radius 3, fov_x 0.8",
    )


if __name__ == "__main__":
    main()
