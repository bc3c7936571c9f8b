"""Torch emulation of gsplat 1.5.3 ``rasterization_2dgs`` forward semantics (RGB, alpha), written
from reading its sources (Projection2DGSFused.cu, IntersectTile.cu, RasterizeToPixels2DGSFwd.cu,
rendering.py); used to attribute the residual of benchmarks/bench_raster.py's irgspp-vs-gsplat
comparison to named definitional or floating-point differences (docs/raster_vs_gsplat.md).

Everything here is our own code; the per-pixel evaluation is a dense per-tile pass (every pixel of
a tile against the union of both implementations' lists for that tile), in float64 (the
definitions) or float32 (a CPU stand-in for "another float32 evaluation of the same formula").

Renders ("modes"), each a set of switches between gsplat's definition and ours:

- lists    "gs": a splat is in every tile of gsplat's box (centre ± ceil(3.33·sigma-extent), tile
           floor/ceil), evaluated at every pixel of those tiles; "ours": the tiles of our exact
           alpha >= 1/255 rectangle, evaluated only at pixels inside that rectangle.
- maxalpha 0.999 (gsplat) / 0.99 (ours).
- zcross   "skip" (gsplat: the homogeneous hit has z == 0 -> splat skipped) / "lowpass" (ours).
- stop     "le" (gsplat: done when T·(1-α) <= 1e-4) / "lt" (ours: < 1e-4); both exclusive.
- keys     which float32 centre depths order each tile list (stable, ties by splat index in both).
- geometry float64 (the exact definition) or float32 in gsplat's operation order.

    python benchmarks/gsplat_semantics.py --small            # 80x64, ~3k splats, also vs reference
    python benchmarks/gsplat_semantics.py --sizes 100000 300000 1000000 --out /tmp/gs_sem.json
    python benchmarks/gsplat_semantics.py --sizes 100000 --gskeys 1    # our render on gsplat's keys + mask
    python benchmarks/gsplat_semantics.py --sizes 100000 --border    # gsplat's boxes by border distance
    python benchmarks/gsplat_semantics.py --cuda --out gs_cuda.json    # GPU with gsplat: the real thing
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from bench_raster import _preprocess, _tile_interior, _tile_interior_1d  # noqa: E402

from irgspp._native import native_op  # noqa: E402
from irgspp.camera import stack_cameras  # noqa: E402
from irgspp.raster._op import bin_tiles  # noqa: E402
from irgspp.raster.scenes import orbit_cameras, sphere_scene  # noqa: E402
from irgspp.sh import sh_to_radiance  # noqa: E402
from irgspp.splat import quat_to_rotmat  # noqa: E402

TILE = 16  # gsplat's tile edge (its per-tile culling is emulated here), not ours (irgspp.raster.TILE_SIZE)
CUT = 1.0 / 255.0
NEAR, FAR = 0.2, 100.0
F32 = torch.float32
F64 = torch.float64


# ---------------------------------------------------------------------------------------------
# float helpers


def f32(x):
    return x.to(F32)


def fma32(a, b, c):
    """float32 fused multiply-add a·b + c with one rounding (the product of two float32 values is
    exact in float64; the float64 sum then rounded to float32 double-rounds in rare ties)."""
    return f32(a.double() * b.double() + c.double())


def expf_fast(x):
    """CUDA __expf (what -use_fast_math turns expf into): 2^(x·log2 e) with the product rounded
    to float32, then a (here exact) ex2.approx."""
    y = f32(x) * torch.tensor(math.log2(math.e), dtype=F32)
    return f32(torch.exp2(y.double()))


def ulp_key(depth32):
    """Integer order key of positive float32 values (bit pattern), adjacent floats differ by 1."""
    return f32(depth32).view(torch.int32).to(torch.int64)


# ---------------------------------------------------------------------------------------------
# projection (per splat, one camera)


def quat_rot(q, dt):
    """Rotation matrices of quaternions q [N,4] (w, x, y, z) in dtype dt (normalised first)."""
    return quat_to_rotmat(q.to(dt))


def gsplat_project(means, quats, scales2, viewmat, K, width, height, near=NEAR, far=FAR, dt=F64):
    """gsplat's fully_fused_projection_2dgs for one camera, in dtype dt, operations in its order
    (no fast-math; FMA not emulated). Returns dict: M [N,3,3] (rows u_M, v_M, w_M of K·WH),
    means2d [N,2], radii [N,2] (int64, 0 when culled), depth [N] (camera z of the centre, dt),
    valid [N], normal [N,3] (camera space, flipped to face the camera)."""
    m = means.to(dt)
    R = viewmat[:3, :3].to(dt)
    t = viewmat[:3, 3].to(dt)
    # posW2C: glm R * p = col0*x + col1*y + col2*z, then + t
    mc = ((R[:, 0][None] * m[:, 0:1] + R[:, 1][None] * m[:, 1:2]) + R[:, 2][None] * m[:, 2:3]) + t[None]
    depth = mc[:, 2]
    valid = (depth > near) & (depth < far)
    rot = quat_rot(quats, dt)
    Rr = torch.einsum("ij,njk->nik", R, rot)  # (R * rot)
    tu = Rr[:, :, 0] * scales2[:, 0:1].to(dt)
    tv = Rr[:, :, 1] * scales2[:, 1:2].to(dt)
    nc = Rr[:, :, 2]
    Kd = K.to(dt)
    a = torch.einsum("ij,nj->ni", Kd, tu)
    b = torch.einsum("ij,nj->ni", Kd, tv)
    e = torch.einsum("ij,nj->ni", Kd, mc)
    M = torch.stack([a, b, e], dim=-1)  # [N,3(row i),3(col)]: row i = (a_i, b_i, e_i)
    M0, M1, M2 = M[:, 0], M[:, 1], M[:, 2]
    tp = torch.tensor([1.0, 1.0, -1.0], dtype=dt)
    distance = (tp * M2 * M2).sum(-1)
    valid &= distance != 0
    dist_s = torch.where(distance != 0, distance, torch.ones_like(distance))
    f = tp[None] / dist_s[:, None]
    mean2d = torch.stack([(f * M0 * M2).sum(-1), (f * M1 * M2).sum(-1)], -1)
    temp = torch.stack([(f * M0 * M0).sum(-1), (f * M1 * M1).sum(-1)], -1)
    half = mean2d * mean2d - temp
    radius = torch.ceil(3.33 * torch.sqrt(torch.clamp(half.double(), min=1e-4)))
    rx, ry = radius[:, 0], radius[:, 1]
    mx, my = mean2d[:, 0].double(), mean2d[:, 1].double()
    valid &= ~((rx <= 0) & (ry <= 0))  # radius_clip = 0 (never: radius >= 1)
    valid &= ~((mx + rx <= 0) | (mx - rx >= width) | (my + ry <= 0) | (my - ry >= height))
    valid &= torch.isfinite(mean2d).all(-1)
    sgn = torch.where((-nc * mc).sum(-1) > 0, 1.0, -1.0).to(dt)
    radii = torch.where(valid[:, None], radius.to(torch.int64), torch.zeros_like(radius, dtype=torch.int64))
    return {
        "M": M,
        "means2d": mean2d,
        "radii": radii,
        "depth": depth,
        "valid": valid,
        "normal": nc * sgn[:, None],
    }


def depth_keys_gpu(means, viewmat):
    """float32 centre depths as the two CUDA builds would round them (FMA contraction modelled):
    gsplat: glm (R*p).z = fma(R22, z, fma(R21, y, R20*x)), then + t_z; ours (raster_math.h
    splat_transform, nvcc --fmad=true): fma(R22, z, fma(R21, y, fma(R20, x, t_z))).
    Our CPU build (-ffp-contract=off) rounds every step: ((t_z + R20 x) + R21 y) + R22 z."""
    m = f32(means)
    r = f32(viewmat[2, :3])
    tz = f32(viewmat[2, 3])
    x, y, z = m[:, 0], m[:, 1], m[:, 2]
    R20, R21, R22 = (r[i].expand_as(x) for i in range(3))
    g = fma32(R22, z, fma32(R21, y, R20 * x)) + tz
    o = fma32(R22, z, fma32(R21, y, fma32(R20, x, tz.expand_as(x))))
    cpu = ((tz + R20 * x) + R21 * y) + R22 * z
    return {"gsplat_cuda": g, "ours_cuda": o, "ours_cpu": cpu}


def gsplat_tile_ranges(means2d, radii, width, height):
    """IntersectTile.cu: tiles [x0,x1) x [y0,y1) of each splat (empty where radii are 0)."""
    tw, th = (width + TILE - 1) // TILE, (height + TILE - 1) // TILE
    r = radii.double() / TILE
    c = means2d.double() / TILE
    lo = torch.floor(c - r).clamp(min=0)  # float -> uint32 saturates negatives to 0
    hi = torch.ceil(c + r).clamp(min=0)
    x0 = lo[:, 0].clamp(max=tw).long()
    y0 = lo[:, 1].clamp(max=th).long()
    x1 = hi[:, 0].clamp(max=tw).long()
    y1 = hi[:, 1].clamp(max=th).long()
    ok = (radii[:, 0] > 0) & (radii[:, 1] > 0)
    z = torch.zeros_like(x0)
    return torch.stack(
        [torch.where(ok, x0, z), torch.where(ok, y0, z), torch.where(ok, x1, z), torch.where(ok, y1, z)], -1
    )


def ours_tile_ranges(rect):
    """tile_bin.h splat_tile_range of our pixel rectangles."""
    r = rect.long()
    ok = (r[:, 2] > r[:, 0]) & (r[:, 3] > r[:, 1])
    t = torch.stack(
        [r[:, 0] // TILE, r[:, 1] // TILE, (r[:, 2] - 1) // TILE + 1, (r[:, 3] - 1) // TILE + 1], -1
    )
    return torch.where(ok[:, None], t, torch.zeros_like(t))


def tile_members(trange, ntx, nty):
    """Per-tile member lists (unsorted) from tile ranges [N,4]: list of LongTensors, tile-major."""
    tw = trange[:, 2] - trange[:, 0]
    th = trange[:, 3] - trange[:, 1]
    cnt = (tw * th).clamp(min=0)
    idx = torch.repeat_interleave(torch.arange(trange.shape[0]), cnt)
    local = torch.arange(idx.numel()) - (torch.cumsum(cnt, 0) - cnt)[idx]
    w = tw[idx]
    tile = (trange[idx, 1] + local // w) * ntx + trange[idx, 0] + local % w
    order = torch.sort(tile, stable=True).indices
    tile, idx = tile[order], idx[order]
    starts = torch.searchsorted(tile, torch.arange(ntx * nty + 1))
    return [idx[starts[k] : starts[k + 1]] for k in range(ntx * nty)]


# ---------------------------------------------------------------------------------------------
# per pixel


def pixel_terms(M, c2, px, py, dt, gsplat_order=True):
    """rho3d, rho2d, zero-cross flag for pixels (px, py) [P] and splats (M [U,3,3], c2 [U,2]),
    in dt. gsplat: h_u = px·w - u, h_v = py·w - v, s = cross(h_u, h_v), (s.x/s.z, s.y/s.z)."""
    M = M.to(dt)
    c2 = c2.to(dt)
    px = px.to(dt)[:, None, None]
    py = py.to(dt)[:, None, None]
    uM, vM, wM = M[None, :, 0, :], M[None, :, 1, :], M[None, :, 2, :]
    hu = px * wM - uM
    hv = py * wM - vM
    sx = hu[..., 1] * hv[..., 2] - hv[..., 1] * hu[..., 2]
    sy = hu[..., 2] * hv[..., 0] - hv[..., 2] * hu[..., 0]
    sz = hu[..., 0] * hv[..., 1] - hv[..., 0] * hu[..., 1]
    zero = sz == 0
    szs = torch.where(zero, torch.ones_like(sz), sz)
    u = sx / szs
    v = sy / szs
    rho3 = u * u + v * v
    dx = c2[None, :, 0] - px[..., 0]
    dy = c2[None, :, 1] - py[..., 0]
    rho2 = 2.0 * (dx * dx + dy * dy)
    return rho3, rho2, zero


def blend(alpha_raw, member, keys, colors, maxalpha, stop_le, T_MIN=1e-4):
    """Front-to-back blend in the order of `keys` (stable: ties keep column order = splat index
    order, the columns being sorted by splat index). alpha_raw [P,U] = o·G before the clamp;
    member [P,U] bool. Returns rgb [P,3], alpha [P], weights [P,U] (column order)."""
    order = torch.sort(keys, stable=True).indices
    a = torch.clamp(alpha_raw[:, order], max=maxalpha)
    a = torch.where(member[:, order] & (a >= CUT), a, torch.zeros_like(a))
    t_incl = torch.cumprod(1.0 - a, dim=1)
    live = t_incl > T_MIN if stop_le else t_incl >= T_MIN
    a = torch.where(live, a, torch.zeros_like(a))
    t_incl = torch.cumprod(1.0 - a, dim=1)
    t_excl = torch.cat([torch.ones_like(t_incl[:, :1]), t_incl[:, :-1]], 1)
    w = a * t_excl
    rgb = w @ colors[order].to(w.dtype)
    alpha = 1.0 - t_incl[:, -1] if a.shape[1] else torch.zeros(a.shape[0], dtype=a.dtype)
    wc = torch.empty_like(w)
    wc[:, order] = w
    return rgb, alpha, wc


# ---------------------------------------------------------------------------------------------
# the scene, our native outputs and the emulated renders


def native_state(scene, cams, width, height):
    """Our native CPU preprocess of one camera (bench_raster._preprocess), unbatched."""
    Hm, c2, depth, rect, rgb, normal = _preprocess(scene, scene["opacities"], cams, torch.device("cpu"))
    return {
        "H": Hm[0],
        "c2": c2[0],
        "depth": depth[0],
        "rect": rect[0],
        "rgb": rgb[0],
        "normal": normal[0],
        "cam": stack_cameras(cams),
    }


def native_render(st, opac, width, height, depth=None):
    """Our native CPU render (acc rgb [H,W,3], alpha [H,W]) of the preprocessed state, binned with
    the given float32 centre depths (default: our own)."""
    d = (st["depth"] if depth is None else depth).reshape(1, -1).contiguous()
    rect = st["rect"].reshape(1, -1, 4).contiguous()
    ts, ids = bin_tiles(rect, d, width, height)
    ch = torch.cat([st["rgb"], st["normal"]], -1)[None].contiguous()
    acc, aux, *_ = native_op("raster_render", torch.device("cpu"))(
        ts,
        ids,
        st["H"][None].contiguous(),
        st["c2"][None].contiguous(),
        opac,
        rect,
        ch,
        width,
        height,
        NEAR,
        FAR,
    )
    return acc[0, ..., :3], aux[0, ..., 0]


def emulate(scene, st, width, height, modes, interior_only=True, diag=True, tiles=None):
    """Dense per-tile renders of `modes` (dict name -> switches) on tile-interior pixels (or all).
    Switches: lists ("gs"|"ours"), maxalpha, zcross ("skip"|"lowpass"), stop ("le"|"lt"), keys
    (name in the key dict), geom ("f64"|"f32gs"), exp ("exact"|"fast"). Returns per mode rgb
    [H,W,3] and alpha [H,W] (NaN outside the evaluated pixels), plus diagnostics. tiles: optional
    set of tile indices (ty·TX + tx) to evaluate (default all)."""
    cam = st["cam"]
    vm, K = cam["world_to_cam"][0], cam["K"][0]
    opac = scene["opacities"]
    g64 = gsplat_project(scene["means"], scene["quats"], scene["scales"], vm, K, width, height, dt=F64)
    g32 = gsplat_project(scene["means"], scene["quats"], scene["scales"], vm, K, width, height, dt=F32)
    keys = depth_keys_gpu(scene["means"], vm)
    keys["ours_native"] = st["depth"]
    keys["gs_f32_plain"] = f32(g32["depth"])
    ntx, nty = (width + TILE - 1) // TILE, (height + TILE - 1) // TILE
    lists = {
        "gs": tile_members(gsplat_tile_ranges(g64["means2d"], g64["radii"], width, height), ntx, nty),
        "gs32": tile_members(gsplat_tile_ranges(g32["means2d"], g32["radii"], width, height), ntx, nty),
        "ours": tile_members(ours_tile_ranges(st["rect"]), ntx, nty),
    }
    colors = st["rgb"].double()
    rect = st["rect"].long()
    out = {
        k: (
            torch.full((height, width, 3), float("nan"), dtype=F64),
            torch.full((height, width), float("nan"), dtype=F64),
        )
        for k in modes
    }
    dg = {
        "cut_rel": torch.full(
            (height, width), float("inf"), dtype=F64
        ),  # min |o·G/cut - 1| over member splats
        "cut_T": torch.zeros(height, width, dtype=F64),  # T before that splat (ours order, f64)
        "tie_ulp": torch.full(
            (height, width), 1 << 30, dtype=torch.int64
        ),  # min key gap of contributing pairs
        "tie_effect": torch.zeros(
            height, width, dtype=F64
        ),  # max T α_i α_j |c_i - c_j| over pairs within 4 ulp
        "n_contrib": torch.zeros(height, width, dtype=torch.int64),
        "gs_missing_w": torch.zeros(height, width, dtype=F64),  # weight (ours) of splats gsplat's lists lack
        "term_rel": torch.full(
            (height, width), float("inf"), dtype=F64
        ),  # min |T(1-α)/1e-4 - 1| up to the stop
        "graze_w": torch.zeros(
            height, width, dtype=F64
        ),  # max weight of a contributing splat seen at |cos| < 0.05
        "graze_cos": torch.full((height, width), float("inf"), dtype=F64),  # min |cos| of contributing splats
    }
    # |cos| between the view direction (camera centre -> splat centre) and the splat normal
    campos = torch.linalg.inv(vm.double())[:3, 3]
    view = scene["means"].double() - campos
    nrm = quat_rot(scene["quats"], F64)[..., :, 2]
    cosv = ((nrm * view).sum(-1) / view.norm(dim=-1)).abs()
    iy, ix = _tile_interior_1d(height), _tile_interior_1d(width)
    for ty in range(nty):
        for tx in range(ntx):
            t = ty * ntx + tx
            if tiles is not None and t not in tiles:
                continue
            ys = torch.arange(ty * TILE, min((ty + 1) * TILE, height))
            xs = torch.arange(tx * TILE, min((tx + 1) * TILE, width))
            if interior_only:
                ys, xs = ys[iy[ys]], xs[ix[xs]]
            if ys.numel() == 0 or xs.numel() == 0:
                continue
            U = torch.unique(
                torch.cat([lists["gs"][t], lists["gs32"][t], lists["ours"][t]])
            )  # sorted by index
            PY, PX = torch.meshgrid(ys, xs, indexing="ij")
            PY, PX = PY.reshape(-1), PX.reshape(-1)
            if U.numel() == 0:
                for k in modes:
                    out[k][0][PY, PX] = 0.0
                    out[k][1][PY, PX] = 0.0
                continue
            px, py = PX.double() + 0.5, PY.double() + 0.5
            inlist = {k: torch.isin(U, v[t]) for k, v in lists.items()}
            r = rect[U]
            inrect = (
                (PX[:, None] >= r[None, :, 0])
                & (PX[:, None] < r[None, :, 2])
                & (PY[:, None] >= r[None, :, 1])
                & (PY[:, None] < r[None, :, 3])
            )
            terms = {}
            for gname, g, dt in (("f64", g64, F64), ("f32gs", g32, F32)):
                if any(m.get("geom", "f64") == gname for m in modes.values()):
                    terms[gname] = pixel_terms(g["M"][U], g["means2d"][U], px.to(dt), py.to(dt), dt)
            o = opac[U]
            for name, m in modes.items():
                gname = m.get("geom", "f64")
                rho3, rho2, zero = terms[gname]
                dt = rho3.dtype
                if m["zcross"] == "skip":
                    rho = torch.minimum(rho3, rho2)
                    skip = zero
                else:
                    rho = torch.where(zero, rho2, torch.minimum(rho3, rho2))
                    skip = torch.zeros_like(zero)
                sig = 0.5 * rho
                G = expf_fast(-sig) if m.get("exp") == "fast" else torch.exp(-sig)
                araw = o.to(dt)[None] * G
                if m["lists"] == "ours":
                    mem = inlist["ours"][None] & inrect
                else:
                    lk = "gs32" if gname == "f32gs" else "gs"
                    mem = inlist[lk][None].expand_as(araw)
                mem = mem & ~skip & ~(sig < 0)
                rgb, alpha, w = blend(
                    araw, mem, keys[m["keys"]][U], colors[U].to(dt), m["maxalpha"], m["stop"] == "le"
                )
                out[name][0][PY, PX] = rgb.double()
                out[name][1][PY, PX] = alpha.double()
                if diag and name == "ours64":
                    # diagnostics from the float64 definition with our lists and our native keys
                    a64 = araw.double()
                    memo = inlist["ours"][None] | inlist["gs"][None]
                    rel = torch.where(memo, (a64 / CUT - 1.0).abs(), torch.full_like(a64, float("inf")))
                    j = rel.argmin(1)
                    dg["cut_rel"][PY, PX] = rel.gather(1, j[:, None])[:, 0]
                    order = torch.sort(keys["ours_native"][U], stable=True).indices
                    wo = w[:, order].double()
                    ao = torch.clamp(a64[:, order], max=0.99)
                    texcl = torch.where(ao > 0, wo / ao.clamp(min=1e-30), torch.zeros_like(wo))
                    # T before the nearest-to-cut splat: T_excl at its position (recomputed incl. skipped)
                    amem = torch.where(
                        (inlist["ours"][None] & inrect)[:, order] & (ao >= CUT), ao, torch.zeros_like(ao)
                    )
                    tex_all = torch.cat([torch.ones_like(amem[:, :1]), torch.cumprod(1 - amem, 1)[:, :-1]], 1)
                    inv = torch.empty_like(order)
                    inv[order] = torch.arange(order.numel())
                    dg["cut_T"][PY, PX] = tex_all.gather(1, inv[j][:, None])[:, 0]
                    contrib = wo > 0
                    dg["n_contrib"][PY, PX] = contrib.sum(1)
                    kk = ulp_key(keys["ours_native"][U][order])
                    cc = colors[U][order]
                    # adjacent contributing pairs (skipped splats between them do not matter)
                    for p in range(wo.shape[0]):
                        cidx = contrib[p].nonzero()[:, 0]
                        if cidx.numel() < 2:
                            continue
                        gaps = kk[cidx[1:]] - kk[cidx[:-1]]
                        dg["tie_ulp"][PY[p], PX[p]] = int(gaps.min())
                        near = (gaps <= 4).nonzero()[:, 0]
                        if near.numel():
                            i0, i1 = cidx[near], cidx[near + 1]
                            eff = texcl[p, i0] * ao[p, i0] * ao[p, i1] * (cc[i0] - cc[i1]).abs().amax(-1)
                            dg["tie_effect"][PY[p], PX[p]] = float(eff.max())
                    t_inc = torch.cumprod(1 - amem, 1)
                    open_ = tex_all >= 1e-4  # not stopped before this splat
                    trel = torch.where(
                        (amem > 0) & open_, (t_inc / 1e-4 - 1).abs(), torch.full_like(t_inc, float("inf"))
                    )
                    dg["term_rel"][PY, PX] = trel.amin(1)
                    cu = cosv[U][order]
                    gw = torch.where(contrib & (cu[None] < 0.05), wo, torch.zeros_like(wo))
                    dg["graze_w"][PY, PX] = gw.amax(1)
                    dg["graze_cos"][PY, PX] = torch.where(
                        contrib, cu[None].expand_as(wo), torch.full_like(wo, float("inf"))
                    ).amin(1)
                    miss = (inlist["ours"][None] & inrect & ~inlist["gs"][None])[:, order]
                    dg["gs_missing_w"][PY, PX] = (wo * miss).sum(1)
    return out, dg, {"g64": g64, "g32": g32, "keys": keys, "lists": lists}


# ---------------------------------------------------------------------------------------------
# analysis


MODES = {
    # gsplat's definitions, float32 geometry in its order, fast exp, its (modelled) CUDA keys
    "gs32": dict(
        lists="gs", maxalpha=0.999, zcross="skip", stop="le", keys="gsplat_cuda", geom="f32gs", exp="fast"
    ),
    # the same definitions in float64
    "gs64": dict(lists="gs", maxalpha=0.999, zcross="skip", stop="le", keys="gsplat_cuda"),
    # ... with our lists and per-pixel rectangle cut
    "gs64_ourlists": dict(lists="ours", maxalpha=0.999, zcross="skip", stop="le", keys="gsplat_cuda"),
    # ... and our clamp, zero-cross fallback and stop rule: our definitions, gsplat's keys
    "ours64_gskeys": dict(lists="ours", maxalpha=0.99, zcross="lowpass", stop="lt", keys="gsplat_cuda"),
    # our definitions with our native keys (float64 per pixel): the float64 twin of the native render
    "ours64": dict(lists="ours", maxalpha=0.99, zcross="lowpass", stop="lt", keys="ours_native"),
}


def _stats(d, mask):
    d = d[mask]
    d = d[torch.isfinite(d)]
    if d.numel() == 0:
        return {"n": 0}
    return {
        "n": int(d.numel()),
        "max": float(d.max()),
        "frac_gt_1e-4": float((d > 1e-4).double().mean()),
        "n_gt_1e-4": int((d > 1e-4).sum()),
    }


def pixdiff(a, b):
    """max over RGB and alpha of |a - b| per pixel (a, b: (rgb [H,W,3], alpha [H,W]))."""
    return torch.maximum(
        (a[0].double() - b[0].double()).abs().amax(-1), (a[1].double() - b[1].double()).abs()
    )


def analyse(n, width, height, seed=0, probe=True, small_reference=False):
    t0 = time.time()
    cams = orbit_cameras(1, width, height, radius=3.0, fov_x=0.8, device="cpu", seed=0)
    scene = sphere_scene(n, seed=seed)
    scene["opacities"] = scene["opacities"].clamp(max=0.98).contiguous()
    st = native_state(scene, cams, width, height)
    A = native_render(st, scene["opacities"], width, height)
    out, dg, aux = emulate(scene, st, width, height, MODES)
    inner = _tile_interior(height, width)
    res = {"N": n, "image": [width, height]}
    # keys: how far apart the modelled CUDA depth keys are
    k = aux["keys"]
    vis = (st["rect"][:, 2] > st["rect"][:, 0]) & aux["g64"]["valid"]
    res["key_ulp_diff"] = {}
    for a_, b_ in (
        ("gsplat_cuda", "ours_cuda"),
        ("gsplat_cuda", "ours_native"),
        ("ours_cuda", "ours_native"),
        ("gs_f32_plain", "ours_native"),
    ):
        dd = (ulp_key(k[a_]) - ulp_key(k[b_]))[vis].abs()
        res["key_ulp_diff"][f"{a_}-{b_}"] = {str(u): int((dd == u).sum()) for u in range(int(dd.max()) + 1)}
    # colours: our native SH colour vs gsplat's (float64, campos from inverse(viewmat))
    vm = st["cam"]["world_to_cam"][0].double()
    campos = torch.linalg.inv(vm)[:3, 3]
    dirs = scene["means"].double() - campos
    col_gs = sh_to_radiance(scene["sh_coeffs"].double(), dirs / dirs.norm(dim=-1, keepdim=True), 3)
    res["color_maxdiff_visible"] = float((col_gs - st["rgb"].double()).abs()[vis].max())
    # lists: splats in our lists but not in gsplat's (per tile), and the tile-list sizes
    res["pairs"] = {kk: int(sum(v.numel() for v in aux["lists"][kk])) for kk in ("gs", "ours")}
    # renders: A = native (ours, float32), emulations
    Ar = (A[0].double(), A[1].double())
    R = {k2: v for k2, v in out.items()}
    R["native"] = Ar
    pairs = [
        ("native", "gs32"),
        ("native", "gs64"),
        ("gs32", "gs64"),
        ("gs64", "gs64_ourlists"),
        ("gs64_ourlists", "ours64_gskeys"),
        ("ours64_gskeys", "ours64"),
        ("ours64", "native"),
    ]
    res["diff"] = {f"{a_}|{b_}": _stats(pixdiff(R[a_], R[b_]), inner) for a_, b_ in pairs}
    # the bench's "untied" probe (random 1-2 ulp key nudges, opacity x (1 +- 3e-5))
    tied = torch.zeros(height, width, dtype=torch.bool)
    if probe:
        import bench_raster

        _, tmask = bench_raster.order_sensitivity(scene, cams, torch.device("cpu"))
        tied = tmask[0]
        untied = inner & ~tied
        res["untied_fraction"] = float(untied.double().mean())
        res["diff_untied"] = {f"{a_}|{b_}": _stats(pixdiff(R[a_], R[b_]), untied) for a_, b_ in pairs}
    # attribution of every tile-interior pixel where native and the gsplat emulation differ > 1e-4
    main = pixdiff(R["native"], R["gs32"])
    bad = (main > 1e-4) & inner
    steps = [
        ("float32 per-pixel (gs32 vs gs64)", "gs32", "gs64"),
        ("tile lists / rect cut", "gs64", "gs64_ourlists"),
        ("clamp / zero-cross / stop", "gs64_ourlists", "ours64_gskeys"),
        ("sort keys (gsplat vs our depth rounding)", "ours64_gskeys", "ours64"),
        ("float32 per-pixel (ours64 vs native)", "ours64", "native"),
    ]
    rows = []
    for yx in bad.nonzero().tolist():
        y, x = yx
        row = {
            "y": y,
            "x": x,
            "diff": float(main[y, x]),
            "tied_by_probe": bool(tied[y, x]),
            "cut_rel": float(dg["cut_rel"][y, x]),
            "cut_T": float(dg["cut_T"][y, x]),
            "tie_ulp": int(dg["tie_ulp"][y, x]),
            "tie_effect": float(dg["tie_effect"][y, x]),
            "gs_missing_w": float(dg["gs_missing_w"][y, x]),
            "n_contrib": int(dg["n_contrib"][y, x]),
            "term_rel": float(dg["term_rel"][y, x]),
            "graze_w": float(dg["graze_w"][y, x]),
            "graze_cos": float(dg["graze_cos"][y, x]),
            "alpha_diff": float((R["native"][1][y, x] - R["gs32"][1][y, x]).abs()),
        }
        row["steps"] = {s: float(pixdiff(R[a_], R[b_])[y, x]) for s, a_, b_ in steps}
        rows.append(row)
    res["bad_pixels"] = rows
    # summary of attribution: the step with the largest change per bad pixel
    summ = {}
    for r in rows:
        s = max(r["steps"], key=r["steps"].get)
        summ[s] = summ.get(s, 0) + 1
    res["attribution_largest_step"] = summ
    # mask rules evaluated on the tile interior
    rules = {
        "cut_rel<1e-3": dg["cut_rel"] < 1e-3,
        "cut_rel<1e-2": dg["cut_rel"] < 1e-2,
        "tie_ulp<=4": (dg["tie_ulp"] <= 4) & (dg["tie_effect"] > 1e-5),
        "term_rel<1e-3": dg["term_rel"] < 1e-3,
        "graze_w>0.02": dg["graze_w"] > 0.02,
    }
    rules["cut1e-3|tie4"] = rules["cut_rel<1e-3"] | rules["tie_ulp<=4"]
    rules["cut1e-3|tie4|term1e-3"] = rules["cut1e-3|tie4"] | rules["term_rel<1e-3"]
    rules["cut1e-3|tie4|term1e-3|graze"] = rules["cut1e-3|tie4|term1e-3"] | rules["graze_w>0.02"]
    rules["cut1e-2|tie4|term1e-2|graze"] = (
        rules["cut_rel<1e-2"] | rules["tie_ulp<=4"] | (dg["term_rel"] < 1e-2) | rules["graze_w>0.02"]
    )
    rules["probe|cut1e-3|tie4|term1e-3|graze"] = rules["cut1e-3|tie4|term1e-3|graze"] | tied
    res["rules"] = {}
    for name, msk in rules.items():
        keep = inner & ~msk
        res["rules"][name] = {
            "masked_frac_of_interior": float((msk & inner).double().sum() / inner.sum()),
            "native|gs32": _stats(main, keep),
            "native|gs64": _stats(pixdiff(R["native"], R["gs64"]), keep),
        }
    if small_reference:
        from irgspp.raster import rasterize

        s64 = {k2: v.double() for k2, v in scene.items()}
        ref = rasterize(
            **s64, cameras=cams, near_plane=NEAR, far_plane=FAR, backend="reference", lowpass="max"
        )
        Rf = (ref.rgb[0].double(), ref.alpha[0, ..., 0].double())
        res["reference64"] = {
            "ref|native": _stats(pixdiff(Rf, R["native"]), inner),
            "ref|ours64": _stats(pixdiff(Rf, R["ours64"]), inner),
            "ref|gs64": _stats(pixdiff(Rf, R["gs64"]), inner),
        }
    res["seconds"] = time.time() - t0
    return res


def gskeys_check(n, width=800, height=800, margin=3):
    """The recommended comparison on the emulation: our native render binned on gsplat's (modelled)
    keys vs gs32, on the interior of the given tile margin, unmasked and with the float64
    cut / stop / grazing mask (dg["cut_rel"] < 1e-3 | dg["term_rel"] < 1e-3 | dg["graze_w"] > 0.02).
    Also the visibility sets of both. Returns a dict with the remaining bad pixels."""
    cams = orbit_cameras(1, width, height, radius=3.0, fov_x=0.8, device="cpu", seed=0)
    sc = sphere_scene(n, seed=0)
    sc["opacities"] = sc["opacities"].clamp(max=0.98).contiguous()
    st = native_state(sc, cams, width, height)
    modes = {"gs32": MODES["gs32"], "ours64": MODES["ours64"]}
    R, dg, aux = emulate(sc, st, width, height, modes, interior_only=margin >= 3)
    A = native_render(st, sc["opacities"], width, height)
    Ag = native_render(st, sc["opacities"], width, height, depth=aux["keys"]["gsplat_cuda"])
    A, Ag = (A[0].double(), A[1].double()), (Ag[0].double(), Ag[1].double())
    ovis = (st["rect"][:, 2] > st["rect"][:, 0]) & (st["rect"][:, 3] > st["rect"][:, 1])
    gvis = aux["g64"]["valid"]
    inner = _tile_interior(height, width, margin=margin)
    d0, d1 = pixdiff(A, R["gs32"]), pixdiff(Ag, R["gs32"])
    m = (dg["cut_rel"] < 1e-3) | (dg["term_rel"] < 1e-3) | (dg["graze_w"] > 0.02)
    bad = ((d1 > 1e-4) & inner & ~m).nonzero().tolist()
    return {
        "N": n,
        "margin": margin,
        "visible_ours_only": int((ovis & ~gvis).sum()),
        "visible_gs_only": int((gvis & ~ovis).sum()),
        "native|gs32": _stats(d0, inner),
        "native_gskeys|gs32": _stats(d1, inner),
        "masked_frac": float((m & inner).double().sum() / inner.sum()),
        "native_gskeys|gs32 masked": _stats(d1, inner & ~m),
        "bad_after_mask": [dict(y=y, x=x, d=float(d1[y, x])) for y, x in bad],
    }


def border_check(n, width=800, height=800):
    """Effect of gsplat's tile boxes alone (gs64 vs gs64 with our lists and rectangle cut) on
    every pixel, by the pixel centre's distance to the nearest tile border (0.5, 1.5, ... px)."""
    cams = orbit_cameras(1, width, height, radius=3.0, fov_x=0.8, device="cpu", seed=0)
    sc = sphere_scene(n, seed=0)
    sc["opacities"] = sc["opacities"].clamp(max=0.98).contiguous()
    st = native_state(sc, cams, width, height)
    modes = {k: MODES[k] for k in ("gs64", "gs64_ourlists")}
    R, _, _ = emulate(sc, st, width, height, modes, interior_only=False, diag=False)
    d = pixdiff(R["gs64"], R["gs64_ourlists"])
    my, mx = torch.arange(height) % TILE, torch.arange(width) % TILE
    dy, dx = torch.minimum(my + 0.5, TILE - 0.5 - my), torch.minimum(mx + 0.5, TILE - 0.5 - mx)
    dist = torch.minimum(dy[:, None], dx[None, :])
    return {
        "N": n,
        **{f"border_dist={k}": _stats(d, dist == k) for k in (0.5, 1.5, 2.5, 3.5)},
        "interior_3px": _stats(d, _tile_interior(height, width)),
    }


# The float-sensitivity rules of the mask (thresholds from the float32 errors seen in the emulation).
CUT_REL, TERM_REL, GRAZE_COS, GRAZE_W = 1e-3, 1e-3, 0.05, 0.02


# The fourth rule (added after the first H100 run, where one pixel of 750k met none of the three):
# both float32 renders within 1e-4 of float64 evaluations of their own definitions that agree to
# DEF64_TOL at the pixel: the two define the pixel the same way and each is accurate to 1e-4; only
# their rounding errors, of opposite signs, add up to more than 1e-4.
DEF64_TOL, F32_TOL = 1e-7, 1e-4


def explained_by(row: dict) -> str | None:
    """The first rule that explains a bad pixel from its float64 diagnostics, or None: "cut"
    (a splat within CUT_REL of the 1/255 cut), "stop" (a blend step within TERM_REL of the T stop),
    "grazing" (weight > GRAZE_W of splats with |cos| < GRAZE_COS), "rounding" (the fourth rule
    above; needs the row's "ours64_vs_gs64")."""
    if row["cut_rel"] < CUT_REL:
        return "cut"
    if row["term_rel"] < TERM_REL:
        return "stop"
    if row["graze_w"] > GRAZE_W:
        return "grazing"
    d64 = row.get("ours64_vs_gs64")
    accurate = row.get("ours_vs_ours64", math.inf) < F32_TOL and row.get("gs_vs_gs64", math.inf) < F32_TOL
    if d64 is not None and d64 < DEF64_TOL and accurate:
        return "rounding"
    return None


def explained(row: dict) -> bool:
    """True where explained_by() names a rule."""
    return explained_by(row) is not None


def _tally(res: dict) -> None:
    """The keys control's bad pixels (diff_gskeys > 1e-4) against the rules, into res."""
    gk = [r for r in res["bad_pixels"] if r["diff_gskeys"] > 1e-4]
    by = [explained_by(r) for r in gk]
    unexplained = [r for r, b in zip(gk, by, strict=True) if b is None]
    res["gskeys_bad_explained"] = len(gk) - len(unexplained)
    res["gskeys_bad_unexplained"] = len(unexplained)
    res["gskeys_unexplained_max"] = max((r["diff_gskeys"] for r in unexplained), default=0.0)
    res["gskeys_bad_by_rule"] = {k: by.count(k) for k in ("cut", "stop", "grazing", "rounding")}


def _pix64(outm: dict, y: int, x: int) -> float:
    """float64 gap at one pixel between our definitions on gsplat's keys and gsplat's own."""
    a, b = outm["ours64_gskeys"], outm["gs64"]
    pa = (a[0][y, x][None, None], a[1][y, x][None, None])
    pb = (b[0][y, x][None, None], b[1][y, x][None, None])
    return float(pixdiff(pa, pb)[0, 0])


def reexplain(in_path: str, out_path: str, width: int = 800, height: int = 800) -> list:
    """A cuda_check() JSON measured before the "rounding" rule existed: adds each bad pixel's
    "ours64_vs_gs64" (float64, recomputed here on the CPU for the same scenes: sphere_scene(N,
    seed=0), opacity <= 0.98, the bench camera) and "rule", and redoes the tally. The measured
    fields (diffs, ours_vs_ours64, gs_vs_gs64) are kept as they are."""
    with open(in_path) as f:
        results = json.load(f)
    cams = orbit_cameras(1, width, height, radius=3.0, fov_x=0.8, device="cpu", seed=0)
    ntx = (width + TILE - 1) // TILE
    for res in results:
        rows = res["bad_pixels"]
        if rows:
            scene = sphere_scene(res["N"], seed=0, device="cpu")
            sc = dict(scene, opacities=scene["opacities"].clamp(max=0.98).contiguous())
            st = native_state(sc, cams, width, height)
            tiles = {(r["y"] // TILE) * ntx + r["x"] // TILE for r in rows}
            modes = {k: MODES[k] for k in ("gs64", "ours64_gskeys")}
            outm, _, _ = emulate(sc, st, width, height, modes, tiles=tiles)
            for r in rows:
                r["ours64_vs_gs64"] = _pix64(outm, r["y"], r["x"])
                r["rule"] = explained_by(r)
        _tally(res)
        res["reexplained_on"] = "cpu (float64 fields only)"
        brief = {k: v for k, v in res.items() if k not in ("bad_pixels", "ours", "ours_gskeys")}
        print(json.dumps(brief), flush=True)
    with open(out_path, "w") as f:
        json.dump(results, f, indent=1)
    return results


def cuda_check(sizes, out_path, width=800, height=800, dev="cuda", gs_fn=None):
    """On a CUDA machine with gsplat importable: the bench's comparison (opacity <= 0.98, tile
    interior, untied) plus two controls, written to out_path (JSON) after every size.

    - keys control: our native CUDA render binned with gsplat's own float32 depths (meta["depths"]
      where gsplat keeps the splat): the same blending order as gsplat by construction (both sort
      (tile, depth bits) stably in splat-index order), so what is left is per-pixel arithmetic.
    - per bad pixel (RGB or alpha > 1e-4 apart, tile interior, untied): the float64 diagnostics of
      emulate() (nearest-to-cut splat, contributing-pair key gaps) on its tile, on the CPU.
    Also: ulp histogram of gsplat's depths vs ours, |means2d_gsplat - c2_ours|, and visibility
    disagreements."""
    import bench_raster as br

    if gs_fn is None:
        from gsplat import rasterization_2dgs as gs_fn
    dev = torch.device(dev)
    cams = orbit_cameras(1, width, height, radius=3.0, fov_x=0.8, device=dev, seed=0)
    cams_cpu = orbit_cameras(1, width, height, radius=3.0, fov_x=0.8, device="cpu", seed=0)
    cam = stack_cameras(cams)
    inner = _tile_interior(height, width, dev)
    results = []
    for n in sizes:
        t0 = time.time()
        scene = sphere_scene(n, seed=0, device=dev)
        low = dict(scene, opacities=scene["opacities"].clamp(max=0.98).contiguous())
        with torch.no_grad():
            ours = br.ours_fn(low, cams, None, False)()
            scales3 = torch.cat([low["scales"], torch.ones_like(low["scales"][:, :1])], dim=-1)
            gcol, galpha, _, _, _, _, meta = gs_fn(
                low["means"],
                low["quats"],
                scales3,
                low["opacities"],
                low["sh_coeffs"],
                cam["world_to_cam"],
                cam["K"],
                width,
                height,
                near_plane=NEAR,
                far_plane=FAR,
                sh_degree=3,
                render_mode="RGB+ED",
                distloss=True,
            )
        G = (gcol[0, ..., :3].double(), galpha[0, ..., 0].double())
        O = (ours.rgb[0].double(), ours.alpha[0, ..., 0].double())
        Hm, c2, depth, rect, rgb, normal = br._preprocess(low, low["opacities"], cams, dev)
        with torch.no_grad():
            ch = torch.cat([rgb, normal], -1).contiguous()

            def render(d, Hm=Hm, c2=c2, op=low["opacities"], rect=rect, ch=ch):
                ts, ids = bin_tiles(rect, d.contiguous(), width, height)
                acc, aux, *_ = native_op("raster_render", dev)(
                    ts, ids, Hm, c2, op, rect, ch, width, height, NEAR, FAR
                )
                return acc[0, ..., :3].double(), aux[0, ..., 0].double()

            O0 = render(depth)
            gvis = (meta["radii"][0] > 0).all(-1)
            ovis = (rect[0, :, 2] > rect[0, :, 0]) & (rect[0, :, 3] > rect[0, :, 1])
            gd = torch.where(gvis, meta["depths"][0].float(), depth[0])
            O1 = render(gd[None])
        _, tied = br.order_sensitivity(scene, cams, dev)
        untied = inner & ~tied[0]
        both = gvis & ovis
        du = (
            depth[0][both].view(torch.int32).long() - meta["depths"][0][both].float().view(torch.int32).long()
        ).abs()
        res = {
            "N": n,
            "device": torch.cuda.get_device_name() if dev.type == "cuda" else "cpu",
            "visible": {
                "both": int(both.sum()),
                "ours_only": int((ovis & ~gvis).sum()),
                "gsplat_only": int((gvis & ~ovis).sum()),
            },
            "depth_ulp_hist": {str(u): int((du == u).sum()) for u in range(min(int(du.max()) + 1, 16))},
            "depth_ulp_max": int(du.max()),
            "means2d_vs_c2_max_px": float((meta["means2d"][0][both] - c2[0][both]).abs().max()),
            "ours_fn_vs_render0_max": float(pixdiff(O, O0).max()),
            "untied_fraction": float(untied.double().mean()),
        }
        for tag, A_ in (("ours", O0), ("ours_gskeys", O1)):
            dd = pixdiff(A_, G)
            res[tag] = {
                "interior": _stats(dd, inner),
                "untied": _stats(dd, untied),
                "rgb_untied": _stats((A_[0] - G[0]).abs().amax(-1), untied),
                "alpha_untied": _stats((A_[1] - G[1]).abs(), untied),
            }
        d0, d1 = pixdiff(O0, G), pixdiff(O1, G)
        bad = (((d0 > 1e-4) | (d1 > 1e-4)) & inner).nonzero().tolist()
        res["n_bad_interior"] = int(((d0 > 1e-4) & inner).sum())
        res["n_bad_interior_gskeys"] = int(((d1 > 1e-4) & inner).sum())
        # float64 diagnostics on the CPU for the tiles holding bad pixels
        ntx = (width + TILE - 1) // TILE
        tiles = sorted({(y // TILE) * ntx + x // TILE for y, x in bad})
        rows = []
        if tiles:
            sc = {k: v.cpu() for k, v in low.items()}
            st = native_state(sc, cams_cpu, width, height)
            modes = {k: MODES[k] for k in ("ours64", "gs64", "ours64_gskeys")}
            outm, dg, _ = emulate(sc, st, width, height, modes, tiles=set(tiles))
            for y, x in bad:
                rows.append(
                    {
                        "y": y,
                        "x": x,
                        "diff": float(d0[y, x]),
                        "diff_gskeys": float(d1[y, x]),
                        "alpha_diff": float((O0[1][y, x] - G[1][y, x]).abs()),
                        "rgb_diff": float((O0[0][y, x] - G[0][y, x]).abs().max()),
                        "tied_by_probe": bool(tied[0, y, x]),
                        "cut_rel": float(dg["cut_rel"][y, x]),
                        "cut_T": float(dg["cut_T"][y, x]),
                        "tie_ulp": int(dg["tie_ulp"][y, x]),
                        "tie_effect": float(dg["tie_effect"][y, x]),
                        "n_contrib": int(dg["n_contrib"][y, x]),
                        "term_rel": float(dg["term_rel"][y, x]),
                        "graze_w": float(dg["graze_w"][y, x]),
                        "graze_cos": float(dg["graze_cos"][y, x]),
                        "ours_vs_ours64": float(
                            pixdiff(
                                (O0[0][y, x].cpu()[None, None], O0[1][y, x].cpu()[None, None]),
                                (outm["ours64"][0][y, x][None, None], outm["ours64"][1][y, x][None, None]),
                            )[0, 0]
                        ),
                        "gs_vs_gs64": float(
                            pixdiff(
                                (G[0][y, x].cpu()[None, None], G[1][y, x].cpu()[None, None]),
                                (outm["gs64"][0][y, x][None, None], outm["gs64"][1][y, x][None, None]),
                            )[0, 0]
                        ),
                        "ours64_vs_gs64": _pix64(outm, y, x),
                    }
                )
        res["bad_pixels"] = rows
        # The keys control's bad pixels against the float64 rules (explained_by). A pixel none of
        # them names is unexplained.
        _tally(res)
        res["seconds"] = time.time() - t0
        results.append(res)
        print(json.dumps({k: v for k, v in res.items() if k != "bad_pixels"}), flush=True)
        with open(out_path, "w") as f:
            json.dump(results, f, indent=1)
        del scene, low, ours, gcol, galpha, meta
        if dev.type == "cuda":
            torch.cuda.empty_cache()
    return results


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="*", default=[100_000, 300_000, 1_000_000])
    ap.add_argument("--image", type=int, nargs=2, default=[800, 800], metavar=("W", "H"))
    ap.add_argument("--small", action="store_true", help="80x64, 3000 splats, also vs the float64 reference")
    ap.add_argument("--no-probe", action="store_true")
    ap.add_argument("--out", default=None)
    ap.add_argument("--cuda", action="store_true", help="real gsplat on CUDA: cuda_check()")
    ap.add_argument(
        "--gskeys",
        type=int,
        default=None,
        metavar="MARGIN",
        help="gskeys_check() per size with this tile margin (3: the bench's interior, 1: wider)",
    )
    ap.add_argument("--border", action="store_true", help="border_check() per size")
    ap.add_argument(
        "--reexplain", metavar="JSON", default=None, help="redo the rules of a --cuda JSON on the CPU"
    )
    a = ap.parse_args()
    if a.reexplain:
        reexplain(a.reexplain, a.out or a.reexplain)
        return
    if a.cuda:
        cuda_check(a.sizes, a.out or "gsplat_cuda_check.json")
        return
    if a.gskeys is not None or a.border:
        res = []
        for n in a.sizes:
            r = (
                gskeys_check(n, *a.image, margin=a.gskeys)
                if a.gskeys is not None
                else border_check(n, *a.image)
            )
            res.append(r)
            print(json.dumps(r), flush=True)
        if a.out:
            with open(a.out, "w") as f:
                json.dump(res, f, indent=1)
        return
    torch.set_num_threads(max(1, os.cpu_count() or 1))
    if a.small:
        cfg = [(3000, 80, 64, True)]
    else:
        cfg = [(n, a.image[0], a.image[1], False) for n in a.sizes]
    results = []
    for n, w, h, ref in cfg:
        r = analyse(n, w, h, probe=not a.no_probe, small_reference=ref)
        results.append(r)
        brief = {k: v for k, v in r.items() if k != "bad_pixels"}
        print(json.dumps(brief, indent=1), flush=True)
        print(f"[gsplat_semantics] N={n}: {len(r['bad_pixels'])} bad pixels, first 30:", flush=True)
        for row in r["bad_pixels"][:30]:
            print(json.dumps(row), flush=True)
    if a.out:
        with open(a.out, "w") as f:
            json.dump(results, f, indent=1)


if __name__ == "__main__":
    main()
