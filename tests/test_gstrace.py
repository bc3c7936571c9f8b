"""2D Gaussian ray tracer: native (CPU here, CUDA on the device) vs the brute-force reference.

Tolerances: the native tracer runs in float32 and the reference in float64. Forward channels are
sums of <= a few dozen products of O(1) values, so float32 rounding gives ~1e-6 absolute;
we allow atol 2e-5. Gradients: the backward pass forms the tail sums Σ_{j>i} w_j c_j as C − C_upto
(cancellation ~1e-7·|C|) and accumulates per-splat sums over many rays; we compare each gradient
tensor with rtol 1e-4 and atol 1e-4 · max|reference| (relative to the gradient's scale).
A hit whose alpha sits within float32 rounding of 1/255 (or a ray whose T lands on T_min) could
flip between float32 and float64; the scenes are random but seeded, and the few rays where the
blended hit counts differ are reported (and excluded) rather than failing the comparison.
"""

from __future__ import annotations

import pytest
import torch
from gstrace_scenes import Scene, random_rays, random_scene, stacked_scene, surface_rays

from irgspp import has_native
from irgspp.tracing.gaussian import GaussianTracer
from irgspp.tracing.gaussian_reference import trace_gaussians_reference

pytestmark = pytest.mark.skipif(not has_native("gstrace_forward"), reason="native extension not built")

KEYS = ("rgb", "features", "normal", "depth", "alpha")


def _trace_native(scene: Scene, o, d, device, t_min=0.0, t_max=1e10, k=16, grad=False, **kw):
    sc = scene.to(device)
    params = [t if t is None else t.clone().requires_grad_(grad) for t in sc.tensors()]
    o, d = o.to(device).clone().requires_grad_(grad), d.to(device).clone().requires_grad_(grad)
    tr = GaussianTracer(*params)
    out = tr.trace(o, d, t_min=t_min, t_max=t_max, k=k, **kw)
    return out, params + [o, d]


def _trace_ref(scene: Scene, o, d, t_min=0.0, t_max=1e10, grad=False, **kw):
    sc = scene.to("cpu", torch.float64)
    params = [t if t is None else t.clone().requires_grad_(grad) for t in sc.tensors()]
    o, d = o.double().clone().requires_grad_(grad), d.double().clone().requires_grad_(grad)
    m, q, s, op, sh, f = params
    out = trace_gaussians_reference(m, q, s, op, o, d, t_min, t_max, sh=sh, features=f, **kw)
    return out, params + [o, d]


def _loss(out: dict, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    total = 0.0
    for key in KEYS:
        if key in out:
            w = torch.randn(out[key].shape, generator=g, dtype=torch.float64).to(out[key])
            total = total + (w * out[key]).sum()
    return total


def compare(scene: Scene, o, d, device="cpu", seed=0, grads=True, max_flips=0.01, atol=2e-5, **kw):
    """Forward (and backward) native vs reference; returns the native output."""
    nat, p_nat = _trace_native(scene, o, d, device, grad=grads, **kw)
    kw.pop("k", None)
    ref, p_ref = _trace_ref(scene, o, d, grad=grads, **kw)
    same = nat["num_hits"].cpu().long() == ref["num_hits"]
    flips = int((~same).sum())
    assert flips <= max_flips * max(1, o.shape[0]), (
        f"{flips} of {o.shape[0]} rays blend a different number of hits"
    )
    for key in KEYS:
        assert (key in nat) == (key in ref), key
        if key not in nat:
            continue
        a, b = nat[key].detach().cpu().double()[same], ref[key].detach()[same]
        err = (a - b).abs().max().item() if a.numel() else 0.0
        assert err <= atol + 1e-5 * b.abs().max().item() if b.numel() else True, (
            f"{key}: max abs err {err:.3g}"
        )
    if not grads or flips:
        return nat
    _loss(nat, seed).backward()
    _loss(ref, seed).backward()
    names = ["means", "quats", "scales", "opacity", "sh", "features", "origins", "dirs"]
    for name, a, b in zip(names, p_nat, p_ref, strict=True):
        if a is None:
            continue
        ga = a.grad.cpu().double() if a.grad is not None else torch.zeros_like(b)
        gb = b.grad if b.grad is not None else torch.zeros_like(b)
        scale = gb.abs().max().item()
        err = (ga - gb).abs()
        bad = err > 1e-4 * gb.abs() + 1e-4 * scale + 1e-9
        assert not bad.any(), (
            f"grad {name}: {int(bad.sum())} of {bad.numel()} entries off, max abs err {err.max().item():.3g} "
            f"(scale {scale:.3g})"
        )
    return nat


@pytest.mark.parametrize("seed", [0, 1])
def test_random_scene_cpu(seed):
    scene = random_scene(150, seed)
    o, d = random_rays(300, seed + 100)
    out = compare(scene, o, d, seed=seed)
    assert out["num_hits"].float().mean() > 2  # the scene is actually hit


def test_surface_rays_with_offset_cpu():
    scene = random_scene(150, 3)
    o, d = surface_rays(scene, 300, 4)
    compare(scene, o, d, t_min=1e-3)


def _grazing_rays(scene: Scene, r: int, seed: int, lo: float, hi: float):
    """Rays through splat centres at |cos| = |d·n| log-uniform in [10^-hi, 10^-lo]."""
    from irgspp.splat import quat_to_rotmat

    g = torch.Generator().manual_seed(seed)
    idx = torch.randint(0, scene.means.shape[0], (r,), generator=g)
    n = quat_to_rotmat(scene.quats[idx])[:, :, 2]
    tang = torch.nn.functional.normalize(torch.cross(n, torch.randn(r, 3, generator=g), dim=-1), dim=-1)
    eps = 10 ** -(lo + torch.rand(r, 1, generator=g) * (hi - lo))
    d = torch.nn.functional.normalize(tang + eps * n, dim=-1)
    return scene.means[idx] - 0.3 * d, d


def test_grazing_rays_cpu():
    # The plane hit is ill-conditioned at grazing incidence: t = ((μ−o)·n)/(d·n) has a relative
    # float32 error ~1e-7/|cos|, so at |cos| >= 1e-2 the channels agree to ~1e-4 (atol 1e-3; no
    # gradient comparison, whose conditioning is worse still) ...
    scene = random_scene(100, 5)
    o, d = _grazing_rays(scene, 300, 6, 1.0, 2.0)
    compare(scene, o, d, grads=False, max_flips=0.05, atol=1e-3)
    # ... and down to |cos| = 1e-7 (MIN_COS) everything stays finite, alpha in [0, 1].
    o, d = _grazing_rays(scene, 300, 7, 2.0, 7.0)
    out, params = _trace_native(scene, o, d, "cpu", grad=True)
    for key in KEYS:
        assert torch.isfinite(out[key]).all(), key
    assert ((out["alpha"] >= 0) & (out["alpha"] <= 1)).all()
    (out["rgb"].sum() + out["depth"].sum()).backward()
    assert all(torch.isfinite(p.grad).all() for p in params if p is not None and p.grad is not None)


@pytest.mark.parametrize("k", [1, 4, 16])
def test_more_hits_than_k_with_ties_cpu(k):
    scene = stacked_scene(64)
    g = torch.Generator().manual_seed(8)
    o = torch.cat([torch.rand(50, 2, generator=g) * 0.4 - 0.2, torch.full((50, 1), -1.0)], -1)
    d = torch.nn.functional.normalize(
        torch.cat([torch.randn(50, 2, generator=g) * 0.05, torch.ones(50, 1)], -1), dim=-1
    )
    out = compare(scene, o, d, k=k)
    assert out["num_hits"].min() >= 60  # every ray crosses (nearly) all 64 splats, 32 pairs tied


def test_opacity_near_one_terminates_cpu():
    scene = random_scene(150, 9)
    scene.opacity = torch.full_like(scene.opacity, 0.999)  # alpha clamps at 0.99
    o, d = random_rays(250, 10, spread=0.3)
    out = compare(scene, o, d)
    term = out["alpha"] == 1.0
    assert term.any()
    torch.testing.assert_close(out["transmittance"][term], torch.zeros(int(term.sum())))


def test_degenerate_scales_cpu():
    scene = random_scene(120, 11)
    scene.scales[:30, 0] = 0.0
    scene.scales[30:60, 1] = 1e-8
    scene.scales[60:70] = -0.1
    o, d = random_rays(300, 12)
    out = compare(scene, o, d)
    assert torch.isfinite(out["depth"]).all()


def test_empty_scene_cpu():
    scene = random_scene(0, 13)
    o, d = random_rays(10, 14)
    out, params = _trace_native(scene, o, d, "cpu", grad=True)
    assert (out["alpha"] == 0).all() and (out["num_hits"] == 0).all()
    (out["depth"].sum() + out["rgb"].sum()).backward()
    assert params[-1].grad is not None and (params[-1].grad == 0).all()


def test_single_splat_and_t_range_cpu():
    scene = random_scene(1, 15)
    scene.means[:] = 0.0
    scene.scales[:] = 1.0
    o, d = random_rays(50, 16, spread=0.1)
    out = compare(scene, o, d)
    assert (out["num_hits"] <= 1).all() and out["num_hits"].sum() > 20
    out2 = compare(scene, o, 2.0 * d)  # non-unit directions: t (depth) in units of |d|, same SH
    torch.testing.assert_close(out2["depth"], 0.5 * out["depth"])
    torch.testing.assert_close(out2["rgb"], out["rgb"])
    out = compare(scene, o, d, t_max=1.0)  # the splat is ~3 away: nothing in range
    assert (out["num_hits"] == 0).all()


def test_refit_matches_rebuild_and_version_guard_cpu():
    scene = random_scene(300, 17)
    o, d = random_rays(300, 18)
    tr = GaussianTracer(*scene.tensors())
    with torch.no_grad():
        scene.means.add_(0.05 * torch.randn_like(scene.means))
    with pytest.raises(RuntimeError, match="refit"):
        tr.trace(o, d)
    tr.refit()
    a = tr.trace(o, d)
    b = GaussianTracer(*scene.tensors()).trace(o, d)
    for key in KEYS:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0)
    # a different number of splats: update() rebuilds
    sub = [t[:120].clone() for t in (scene.means, scene.quats, scene.scales, scene.opacity)]
    tr.update(*sub)
    a, b = tr.trace(o, d), GaussianTracer(*sub).trace(o, d)
    torch.testing.assert_close(a["depth"], b["depth"], rtol=0, atol=0)


@pytest.mark.parametrize("n", [1, 2, 17, 3000])
def test_sah_build_traces_identically_cpu(n):
    """The SAH tree visits boxes in another order, but hits are gathered by the (t, index) key, so
    every output is bit-identical to the LBVH's, and so is each ray's gradient contribution
    (their sum over rays is atomic, in thread order: equal up to float summation order)."""
    scene = random_scene(n, 40 + n)
    o, d = surface_rays(scene, 500, 41) if n > 100 else random_rays(200, 41)
    outs = []
    for build in ("lbvh", "sah"):
        params = [t.clone().requires_grad_(True) for t in scene.tensors()]
        tr = GaussianTracer(*params, build=build)
        out = tr.trace(o, d, t_min=1e-3, k=8)
        _loss(out, 3).backward()
        outs.append((out, [p.grad for p in params]))
    (a, ga), (b, gb) = outs
    for key in (*KEYS, "num_hits"):
        if key in a:
            assert torch.equal(a[key], b[key]), key
    for x, y in zip(ga, gb, strict=True):
        assert (x is None and y is None) or torch.allclose(x, y, rtol=1e-5, atol=1e-6 * y.abs().max())
    if n > 100:
        assert a["num_hits"].float().mean() > 2
        # refit keeps the SAH topology and tracks moved splats
        tr = GaussianTracer(*scene.tensors(), build="sah")
        with torch.no_grad():
            scene.means.add_(0.03 * torch.randn_like(scene.means))
        tr.refit()
        c = GaussianTracer(*scene.tensors()).trace(o, d, t_min=1e-3)
        assert torch.equal(tr.trace(o, d, t_min=1e-3)["depth"], c["depth"])
    with pytest.raises(ValueError, match="build"):
        GaussianTracer(*scene.tensors(), build="kd")


@pytest.mark.parametrize("split", [1, 2, 3, 5])
def test_split_reference_build_traces_identically_cpu(split):
    """ "sah_split" (each ellipse cut into split x split boxed pieces): the same hits, each blended
    once though reached through several pieces, so every output is bit-identical to the SAH
    tree's and gradients agree; rays start on surfaces (through their own splat's pieces), graze,
    cross more than k splats (k = 2), and include never-hit splats (scale 0, opacity 0); refit
    rebuilds it after the splats move."""
    scene = random_scene(600, 60 + split)
    with torch.no_grad():
        scene.scales[:5] = 0.0
        scene.opacity[5:10] = 0.0
    o1, d1 = surface_rays(scene, 600, 61)
    o2, d2 = random_rays(400, 62)
    # Grazing: directions nearly in the plane of the splat each ray starts from.
    from irgspp.splat import quat_to_rotmat

    idx = torch.randint(10, 600, (300,), generator=torch.Generator().manual_seed(63))
    rot = quat_to_rotmat(torch.nn.functional.normalize(scene.quats[idx], dim=-1))
    o3 = scene.means[idx] - 0.5 * rot[..., 0] * scene.scales[idx, :1]
    d3 = torch.nn.functional.normalize(rot[..., 0] + 1e-3 * rot[..., 2], dim=-1)
    o, d = torch.cat([o1, o2, o3]), torch.cat([d1, d2, d3])
    outs = []
    for build in ("sah", "sah_split"):
        params = [t.clone().requires_grad_(True) for t in scene.tensors()]
        tr = GaussianTracer(*params, build=build, split=split)
        out = tr.trace(o, d, t_min=1e-4, k=2)
        _loss(out, 5).backward()
        outs.append((out, [p.grad for p in params], tr))
    (a, ga, _), (b, gb, trs) = outs
    assert trs.num_leaves >= 590 * (1 if split == 1 else 4) and trs.splats_in_tree == 600
    assert a["num_hits"].float().mean() > 2 and (a["num_hits"] > 2).any()
    for key in (*KEYS, "num_hits"):
        if key in a:
            assert torch.equal(a[key], b[key]), key
    for x, y in zip(ga, gb, strict=True):
        assert (x is None and y is None) or torch.allclose(x, y, rtol=1e-5, atol=1e-6 * y.abs().max())
    c = trs.trace(o, d, t_min=1e-4, k=2, kbuffer="registers")  # the other k-buffer layout's dedup
    assert torch.equal(c["alpha"], a["alpha"]) and torch.equal(c["num_hits"], a["num_hits"])
    tr = GaussianTracer(*scene.tensors(), build="sah_split", split=split)
    with torch.no_grad():
        scene.means.add_(0.03 * torch.randn_like(scene.means))
    tr.refit()
    c = GaussianTracer(*scene.tensors()).trace(o, d, t_min=1e-3)
    assert torch.equal(tr.trace(o, d, t_min=1e-3)["depth"], c["depth"])
    for bad in (0, 9, 2.0, True):
        with pytest.raises(ValueError, match="split"):
            GaussianTracer(*scene.tensors(), build="sah_split", split=bad)


def _wide_vs_binary(scene, o, d, device, build, k, t_min=1e-3, **kw):
    """Trace with width 2 and 4 on one device: every output bit for bit, gradients to summation
    order (per-splat sums over rays are atomics; the rays' own gradients are per ray)."""
    outs = []
    for width in (2, 4):
        params = [t.clone().requires_grad_(True) for t in scene.tensors()]
        tr = GaussianTracer(*params, build=build, width=width)
        out = tr.trace(o, d, t_min=t_min, k=k, **kw)
        _loss(out, 7).backward()
        outs.append((out, [p.grad for p in params], tr))
    (a, ga, _), (b, gb, tw) = outs
    for key in (*KEYS, "num_hits"):
        if key in a:
            assert torch.equal(a[key], b[key]), (build, key)
    for x, y in zip(ga, gb, strict=True):
        assert (x is None and y is None) or torch.allclose(x, y, rtol=1e-5, atol=1e-6 * y.abs().max())
    return a, tw


@pytest.mark.parametrize("build", ["lbvh", "sah", "sah_split"])
@pytest.mark.parametrize("n", [1, 2, 5, 600])
def test_four_wide_tree_traces_identically_cpu(build, n):
    """width=4 (the binary tree collapsed to four-wide nodes, csrc/include/irgspp/gsbvh4.h) offers
    the k-buffer the same primitives in another order: bit-identical outputs for every tree, with
    more hits than k (several rounds), surface and random rays, and never-hit splats; its nodes
    hold every leaf of the binary tree exactly once and about half as many nodes."""
    scene = random_scene(n, 70 + n)
    if n > 100:
        with torch.no_grad():
            scene.scales[:5] = 0.0
            scene.opacity[5:10] = 0.0
        o1, d1 = surface_rays(scene, 500, 71)
        o2, d2 = random_rays(300, 72)
        o, d = torch.cat([o1, o2]), torch.cat([d1, d2])
    else:
        o, d = random_rays(300, 72)
    for k in (2, 16):
        a, tw = _wide_vs_binary(scene, o, d, "cpu", build, k)
    if n > 100:
        assert a["num_hits"].float().mean() > 2 and (a["num_hits"] > 2).any()
    wide = tw._traced.nodes
    assert wide.shape[1] == 32 and tw._tree.nodes.shape[1] == 16
    refs = wide[:, 24:28].contiguous().view(torch.int32).flatten()
    leaves = refs[(refs < 0)]
    internal = refs[(refs >= 0) & (refs != 0x7FFFFFFF)]
    assert sorted((~leaves).tolist()) == sorted(tw._tree.leaf_prim.tolist())
    # Every wide node but the root is the child of exactly one node.
    assert sorted(internal.tolist()) == list(range(1, wide.shape[0]))
    if n > 100:
        assert wide.shape[0] <= 0.6 * tw._tree.nodes.shape[0]


def test_four_wide_tree_follows_refit_and_rebuild_cpu():
    scene = random_scene(400, 75)
    o, d = surface_rays(scene, 300, 76)
    tr = GaussianTracer(*scene.tensors(), build="sah", width=4)
    with torch.no_grad():
        scene.means.add_(0.03 * torch.randn_like(scene.means))
    tr.refit()
    ref = GaussianTracer(*scene.tensors(), build="sah").trace(o, d, t_min=1e-3)
    out = tr.trace(o, d, t_min=1e-3)
    assert torch.equal(out["depth"], ref["depth"]) and torch.equal(out["num_hits"], ref["num_hits"])
    more = random_scene(450, 77)
    tr.update(*more.tensors())
    ref = GaussianTracer(*more.tensors(), build="sah").trace(o, d, t_min=1e-3)
    assert torch.equal(tr.trace(o, d, t_min=1e-3)["alpha"], ref["alpha"])
    for bad in (3, 8, True, 2.0):
        with pytest.raises(ValueError, match="width"):
            GaussianTracer(*scene.tensors(), width=bad)


def test_dedup_changes_nothing_on_unique_key_trees_cpu():
    """The k-buffer's repeated-key check (on by default only for "sah_split") forced on for the SAH
    tree, whose leaves hold each splat once: bit-identical outputs, the same gradients, both layouts;
    the split tree refuses to trace without it (each piece would blend its splat again)."""
    scene = random_scene(500, 80)
    o, d = surface_rays(scene, 800, 81)
    for kbuf in ("local", "registers"):
        outs = []
        for dedup in (False, True):
            params = [t.clone().requires_grad_(True) for t in scene.tensors()]
            out = GaussianTracer(*params, build="sah").trace(o, d, t_min=1e-4, k=2, kbuffer=kbuf, dedup=dedup)
            _loss(out, 7).backward()
            outs.append((out, [p.grad for p in params]))
        (a, ga), (b, gb) = outs
        assert a["num_hits"].float().mean() > 1
        for key in (*KEYS, "num_hits"):
            if key in a:
                assert torch.equal(a[key], b[key]), (kbuf, key)
        for x, y in zip(ga, gb, strict=True):  # atomics: equal up to the summation order
            assert (x is None and y is None) or torch.allclose(x, y, rtol=1e-5, atol=1e-6 * y.abs().max())
    with pytest.raises(ValueError, match="dedup"):
        GaussianTracer(*scene.tensors(), build="sah_split", split=2).trace(o, d, dedup=False)
    one = GaussianTracer(*scene.tensors(), build="sah_split", split=1).trace(o, d, t_min=1e-4, dedup=False)
    assert torch.equal(one["alpha"], GaussianTracer(*scene.tensors()).trace(o, d, t_min=1e-4)["alpha"])
    with pytest.raises(TypeError, match="dedup"):
        GaussianTracer(*scene.tensors()).trace(o, d, dedup=1)
    # Culling popped nodes beyond the k-buffer's bound visits the same hits (k = 2 fills the
    # buffer often), in both layouts and on the split tree; gradients to summation order.
    for build, kbuf in (("sah", "local"), ("lbvh", "registers"), ("sah_split", "local")):
        res = []
        for cull in (False, True):
            params = [t.clone().requires_grad_(True) for t in scene.tensors()]
            out = GaussianTracer(*params, build=build).trace(
                o, d, t_min=1e-4, k=2, kbuffer=kbuf, pop_cull=cull
            )
            _loss(out, 8).backward()
            res.append((out, [p.grad for p in params]))
        (a, ga), (b, gb) = res
        for key in (*KEYS, "num_hits"):
            if key in a:
                assert torch.equal(a[key], b[key]), (build, key)
        for x, y in zip(ga, gb, strict=True):
            assert (x is None and y is None) or torch.allclose(x, y, rtol=1e-5, atol=1e-6 * y.abs().max())
    with pytest.raises(TypeError, match="pop_cull"):
        GaussianTracer(*scene.tensors()).trace(o, d, pop_cull="yes")
    # The launch schedule is a CUDA choice; the CPU gives the same result with either.
    tr = GaussianTracer(*scene.tensors())
    p = tr.trace(o, d, t_min=1e-4, schedule="persistent")
    assert torch.equal(p["alpha"], tr.trace(o, d, t_min=1e-4)["alpha"])
    with pytest.raises(ValueError, match="schedule"):
        tr.trace(o, d, schedule="warp")


def test_split_reference_build_of_tiny_scenes_cpu():
    """No splat that can be hit: an empty tree; one: a one-leaf tree; both trace like the SAH tree."""
    o, d = random_rays(50, 70)
    for n_good in (0, 1):
        scene = random_scene(3, 71)
        with torch.no_grad():
            scene.opacity[n_good:] = 0.0
        a = GaussianTracer(*scene.tensors(), build="sah").trace(o, d)
        tr = GaussianTracer(*scene.tensors(), build="sah_split", split=1)
        assert tr.num_leaves == n_good
        b = tr.trace(o, d)
        for key in (*KEYS, "num_hits"):
            if key in a:
                assert torch.equal(a[key], b[key]), key


def test_validation():
    scene = random_scene(10, 19)
    with pytest.raises(ValueError, match="quats"):
        GaussianTracer(scene.means, scene.quats[:5], scene.scales, scene.opacity)
    tr = GaussianTracer(*scene.tensors())
    o, d = random_rays(4, 20)
    with pytest.raises(ValueError, match="dirs"):
        tr.trace(o, d[:2])
    with pytest.raises(ValueError, match="k"):
        tr.trace(o, d, k=0)
    with pytest.raises(TypeError, match="origins"):
        tr.trace(o.double(), d)


def _same_for_both_kbuffers(scene, o, d, device, k, **kw):
    """The registers k-buffer layout meets the same hits in the same order as the local one: every
    output and the per-ray gradients bit for bit; per-splat gradients to float rounding (they are
    summed over rays by atomics in no fixed order, so two runs of one layout differ as much)."""
    outs, grads = [], []
    for kb in ("local", "registers"):
        out, params = _trace_native(scene, o, d, device, k=k, grad=True, kbuffer=kb, **kw)
        _loss(out, 3).backward()
        outs.append(out)
        grads.append([None if p is None or p.grad is None else p.grad for p in params])
    for key in (*KEYS, "num_hits"):
        if key in outs[0]:
            assert torch.equal(outs[0][key], outs[1][key]), key
    for j, (a, b) in enumerate(zip(*grads, strict=True)):
        assert (a is None) == (b is None)
        if a is None:
            continue
        if j >= len(grads[0]) - 2:  # origins, dirs
            assert torch.equal(a, b)
        else:
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6 * float(b.abs().max()))
    return outs[0]


@pytest.mark.parametrize("k", [1, 5, 8, 16, 32])
def test_registers_kbuffer_matches_local_cpu(k):
    # k = 32 is beyond the registers layout (GSTRACE_MAX_K_REGS = 16): it falls back to "local".
    scene = random_scene(800, 4)
    o, d = random_rays(600, 5)
    _same_for_both_kbuffers(scene, o, d, "cpu", k)
    st = stacked_scene(64)  # more hits than k, tied depths: several rounds per ray
    g = torch.Generator().manual_seed(8)
    o = torch.cat([torch.rand(60, 2, generator=g) * 0.4 - 0.2, torch.full((60, 1), -1.0)], -1)
    d = torch.nn.functional.normalize(
        torch.cat([torch.randn(60, 2, generator=g) * 0.05, torch.ones(60, 1)], -1), dim=-1
    )
    out = _same_for_both_kbuffers(st, o, d, "cpu", k)
    assert out["num_hits"].min() >= 60
    with pytest.raises(ValueError, match="kbuffer"):
        GaussianTracer(*scene.tensors()).trace(o, d, kbuffer="shared")


# ---- CUDA (run on the device) ----------------------------------------------------------------


@pytest.mark.cuda
@pytest.mark.parametrize("k", [8, 16])
def test_registers_kbuffer_matches_local_cuda(k):
    scene = random_scene(3000, 6)
    o, d = random_rays(4000, 7)
    _same_for_both_kbuffers(scene, o, d, "cuda", k)


@pytest.mark.cuda
@pytest.mark.parametrize("nrays", [37, 4000, 200_000])
def test_persistent_schedule_matches_grid_cuda(nrays):
    """schedule="persistent" (resident threads taking rays from a counter) and pop_cull (popped
    nodes beyond the k-buffer's bound skipped) give the grid launch's outputs bit for bit and its
    gradients to summation order, in both k-buffer layouts and with the split tree's
    de-duplication; fewer rays than one block, and more than the resident threads."""
    scene = random_scene(3000, 90).to("cuda")
    o, d = (t.cuda() for t in random_rays(nrays, 91))
    for kbuf, build in (("local", "sah"), ("registers", "sah"), ("local", "sah_split")):
        outs = []
        # The last, the grid launch again, shows the run-to-run spread of the gradients' atomic sums.
        for schedule, cull in (("grid", False), ("persistent", False), ("grid", True), ("grid", False)):
            params = [t.clone().requires_grad_(True) for t in scene.tensors()]
            out = GaussianTracer(*params, build=build).trace(
                o, d, t_min=1e-3, k=8, kbuffer=kbuf, schedule=schedule, pop_cull=cull
            )
            _loss(out, 11).backward()
            outs.append((f"{schedule}{'+pop_cull' if cull else ''}", out, [p.grad for p in params]))
        (_, a, ga) = outs[0]
        for label, b, gb in outs[1:]:
            for key in (*KEYS, "num_hits"):
                if key in a:
                    assert torch.equal(a[key], b[key]), (kbuf, build, key)
            # Gradients are atomic sums over every ray that hit a splat, in whatever order the threads
            # arrive: a different schedule reorders them (200k rays: a bound of 1e-6 of the largest
            # gradient failed on an H200; the printed ratios say how far they are). The outputs above
            # are equal bit for bit, so the same hits were blended; this bound allows reassociation.
            for x, y in zip(ga, gb, strict=True):
                if x is None or y is None:
                    assert x is None and y is None
                    continue
                scale = float(y.abs().max())
                ratio = float((x - y).abs().max()) / scale
                print(f"{kbuf} {build} {nrays} {label}: max |grad diff| / max |grad| = {ratio:.2e}")
                torch.testing.assert_close(x, y, rtol=1e-4, atol=5e-5 * scale)


@pytest.mark.cuda
@pytest.mark.parametrize("build", ["sah", "sah_split"])
def test_four_wide_tree_traces_identically_cuda(build):
    """width=4 on the GPU: the binary tree's outputs bit for bit (grid and persistent launches,
    pop_cull), and the CPU's four-wide outputs to the kernels' float rounding."""
    scene = random_scene(3000, 95).to("cuda")
    o, d = (t.cuda() for t in random_rays(20000, 96))
    for kw in ({}, {"schedule": "persistent"}, {"pop_cull": True}):
        a, tw = _wide_vs_binary(scene, o, d, "cuda", build, 8, **kw)
    # A CUDA build computes the splat boxes on the device (its rounding may differ from the CPU's),
    # so the collapse is checked bit for bit on this tree's own binary nodes (as int32: child slots
    # hold integer bit patterns, some of them NaN as floats), and the traced outputs against the
    # CPU's four-wide tree to the kernels' rounding.
    collapse = torch.ops.irgspp.gstrace_collapse4
    wide = tw._traced.nodes.cpu().view(torch.int32)
    assert torch.equal(wide, collapse(tw._tree.nodes.cpu()).view(torch.int32))
    cpu_tracer = GaussianTracer(*scene.to("cpu").tensors(), build=build, width=4)
    ref = cpu_tracer.trace(o.cpu(), d.cpu(), t_min=1e-3, k=8)
    # The two devices' float rounding (and the trees' own boxes, computed on each device) may put a
    # hit on the other side of the alpha or transmittance threshold, so a ray may blend one hit more or
    # less, or the same number with one swapped: an H200 (c2592b2) showed 11 of 60000 rgb values off by
    # up to 0.013; an H100 (e77df74, sah_split) 1 ray with another hit count and still 11 of the other
    # rays' 59997 values off (max 0.013). Such rays are counted (at most 0.1 %); every other ray agrees
    # to rounding. The bit-for-bit comparison with the binary tree on the same device is above.
    ok = a["num_hits"].cpu() == ref["num_hits"]
    for key in (k for k in KEYS if k in a):
        x, y = a[key].detach().cpu(), ref[key].detach()
        close = ((x - y).abs() <= 2e-5 + 1e-4 * y.abs()).reshape(x.shape[0], -1).all(-1)
        ok &= close
    off = int((~ok).sum())
    print(f"{build}: {off} of {o.shape[0]} rays differ from the CPU beyond rounding")
    assert off <= 1e-3 * o.shape[0]
    assert a["num_hits"].float().mean() > 1


@pytest.mark.cuda
@pytest.mark.parametrize("seed", [0, 1])
def test_random_scene_cuda(seed):
    scene = random_scene(2000, seed)
    o, d = random_rays(2000, seed + 100)
    nat_cuda = compare(scene, o, d, device="cuda", seed=seed)
    nat_cpu, _ = _trace_native(scene, o, d, "cpu")
    for key in KEYS:
        # Same header code on both; CUDA expf/FMA contraction vs glibc: a few ulps per hit, summed over
        # up to k·refills hits (seen on an H100: 3 of 6000 values off by up to 8e-6 abs / 3e-5 rel).
        torch.testing.assert_close(nat_cuda[key].detach().cpu(), nat_cpu[key].detach(), rtol=1e-4, atol=2e-5)
    assert torch.equal(nat_cuda["num_hits"].cpu(), nat_cpu["num_hits"])


@pytest.mark.cuda
def test_stiff_cases_cuda():
    scene = random_scene(500, 21)
    o, d = surface_rays(scene, 1000, 22)
    compare(scene, o, d, device="cuda", t_min=1e-3)
    st = stacked_scene(64)
    g = torch.Generator().manual_seed(8)
    o = torch.cat([torch.rand(200, 2, generator=g) * 0.4 - 0.2, torch.full((200, 1), -1.0)], -1)
    d = torch.nn.functional.normalize(
        torch.cat([torch.randn(200, 2, generator=g) * 0.05, torch.ones(200, 1)], -1), dim=-1
    )
    for k in (1, 8, 16, 32, 64):
        compare(st, o, d, device="cuda", k=k)
    scene.opacity = torch.full_like(scene.opacity, 0.999)
    scene.scales[:50, 0] = 0.0
    o, d = random_rays(1000, 23)
    compare(scene, o, d, device="cuda")
    out, _ = _trace_native(random_scene(0, 1), o, d, "cuda")
    assert (out["alpha"] == 0).all()


@pytest.mark.cuda
def test_refit_and_build_cuda():
    scene = random_scene(5000, 24).to("cuda")
    o, d = (t.cuda() for t in random_rays(4000, 25))
    tr = GaussianTracer(*scene.tensors())
    with torch.no_grad():
        scene.means.add_(0.03 * torch.randn_like(scene.means))
    tr.refit()
    a, b = tr.trace(o, d), GaussianTracer(*scene.tensors()).trace(o, d)
    for key in KEYS:
        torch.testing.assert_close(a[key], b[key], rtol=1e-6, atol=1e-6)
    cpu = GaussianTracer(*scene.to("cpu").tensors()).trace(o.cpu(), d.cpu())
    assert (a["num_hits"].cpu() == cpu["num_hits"]).float().mean() > 0.999
    for n in (1, 2, 3, 17):  # tiny trees: one-leaf root, two leaves, odd shapes
        sc = random_scene(n, 26 + n)
        sc.means[:] *= 0.2
        compare(sc, *random_rays(64, 27, spread=0.2), device="cuda")


@pytest.mark.cuda
def test_sah_build_cuda_matches_cpu():
    scene = random_scene(5000, 50)
    o, d = surface_rays(scene, 4000, 51)
    cpu = GaussianTracer(*scene.tensors(), build="sah")
    gpu = GaussianTracer(*scene.to("cuda").tensors(), build="sah")
    assert torch.equal(cpu._tree.parents, gpu._tree.parents.cpu())
    assert torch.equal(cpu._tree.leaf_prim, gpu._tree.leaf_prim.cpu())
    a = gpu.trace(o.cuda(), d.cuda(), t_min=1e-3)
    b = GaussianTracer(*scene.to("cuda").tensors()).trace(o.cuda(), d.cuda(), t_min=1e-3)
    for key in (*KEYS, "num_hits"):
        if key in a:
            assert torch.equal(a[key], b[key]), key


@pytest.mark.cuda
def test_split_reference_build_cuda_matches_cpu():
    """The split tree built for CUDA is the CPU's (host build), and on CUDA it traces like the SAH
    tree: outputs bit for bit in both k-buffer layouts, gradients to float summation order."""
    scene = random_scene(5000, 52)
    o, d = surface_rays(scene, 4000, 53)
    cpu = GaussianTracer(*scene.tensors(), build="sah_split")
    gpu_scene = scene.to("cuda")
    gpu = GaussianTracer(*gpu_scene.tensors(), build="sah_split")
    assert torch.equal(cpu._tree.leaf_prim, gpu._tree.leaf_prim.cpu())
    # Bit for bit: columns 12-13 hold child ids as int bits, some of which read as NaN floats.
    assert torch.equal(cpu._tree.nodes.view(torch.int32), gpu._tree.nodes.cpu().view(torch.int32))
    for kbuf, k in (("local", 4), ("registers", 8)):
        outs = []
        for build in ("sah", "sah_split"):
            params = [t.clone().requires_grad_(True) for t in gpu_scene.tensors()]
            out = GaussianTracer(*params, build=build).trace(
                o.cuda(), d.cuda(), t_min=1e-3, k=k, kbuffer=kbuf
            )
            _loss(out, 9).backward()
            outs.append((out, [p.grad for p in params]))
        (a, ga), (b, gb) = outs
        for key in (*KEYS, "num_hits"):
            if key in a:
                assert torch.equal(a[key], b[key]), (kbuf, key)
        for x, y in zip(ga, gb, strict=True):
            assert (x is None and y is None) or torch.allclose(x, y, rtol=1e-5, atol=1e-6 * y.abs().max())


def test_pinhole_camera_image_cpu():
    # A pinhole camera's rays (irgspp/camera.py) through the tracer reproduce the brute-force
    # image (forward atol 2e-5, gradients as above). Against the 2DGS rasterizer's image, with
    # its design differences (order, low-pass filter, early stop, SH direction) and tolerances:
    # tests/test_gstrace_raster.py.
    import math

    from irgspp.camera import Camera

    scene = random_scene(150, 30)
    cam = Camera.look_at((0.0, -3.0, 0.5), (0.0, 0.0, 0.0), fov_x=math.radians(50), width=24, height=20)
    o, d = (t.reshape(-1, 3).float().contiguous() for t in cam.generate_rays())
    out = compare(scene, o, d)
    assert (out["alpha"] > 0.5).float().mean() > 0.2  # the object fills part of the image


@pytest.mark.parametrize("n", [2, 3, 17])
def test_tiny_trees_cpu(n):
    sc = random_scene(n, 26 + n)
    sc.means[:] *= 0.2
    compare(sc, *random_rays(64, 27, spread=0.2))


def test_from_gaussians2d_matches_constructor():
    from irgspp.gaussians import Gaussians2D

    g = torch.Generator().manual_seed(7)
    n = 64
    gs = Gaussians2D(
        means=torch.randn(n, 3, generator=g),
        quats=torch.randn(n, 4, generator=g),
        log_scales=torch.full((n, 2), -2.0),
        opacity_logits=torch.randn(n, generator=g),
        sh=torch.randn(n, 4, 3, generator=g) * 0.1,
        albedo_logits=torch.zeros(n, 3),
        roughness_logits=torch.zeros(n),
        metallic_logits=torch.zeros(n),
    )
    o = torch.randn(32, 3, generator=g) * 3
    d = torch.nn.functional.normalize(-o + 0.3 * torch.randn(32, 3, generator=g), dim=-1)
    a = GaussianTracer.from_gaussians(gs).trace(o, d)
    b = GaussianTracer(gs.means, gs.quats, gs.scales, gs.opacities, gs.sh).trace(o, d)
    assert torch.equal(a["rgb"], b["rgb"]) and torch.equal(a["alpha"], b["alpha"])


def _deep_collapse_tree(levels: int) -> torch.Tensor:
    """A binary node array (gsbvh.h layout) whose four-wide collapse needs 3 traversal stack
    entries per spine level: each spine node's big side subtree expands into three internal
    nodes while the spine itself is not expanded (boxes chosen only for their areas)."""
    nodes, prim = [], [0]

    def new():
        nodes.append([0.0] * 16)
        return len(nodes) - 1

    def box(a):
        return [0.0, 0.0, 0.0, a, a, a]

    def leaf():
        prim[0] += 1
        return ~(prim[0] - 1)

    def put(i, left, right, al, ar):
        nodes[i][0:6], nodes[i][6:12] = box(al), box(ar)
        nodes[i][12:14] = torch.tensor([left, right], dtype=torch.int32).view(torch.float32).tolist()

    def pair():
        i = new()
        put(i, leaf(), leaf(), 0.1, 0.1)
        return i

    spine = new()
    for _ in range(levels):
        x, x1 = new(), new()
        put(x1, pair(), pair(), 1.0, 1.0)
        put(x, x1, pair(), 5.0, 2.0)
        nxt = new()
        put(spine, x, nxt, 10.0, 1.0)
        spine = nxt
    put(spine, leaf(), leaf(), 0.1, 0.1)
    return torch.tensor(nodes, dtype=torch.float32)


def test_four_wide_collapse_refuses_a_tree_too_deep_for_its_stack():
    # 31 spine levels need 93 entries (<= 96, the kernels' stack): collapsed; 33 need 99: refused.
    op = torch.ops.irgspp.gstrace_collapse4
    wide = op(_deep_collapse_tree(31))
    assert wide.shape[1] == 32 and wide.shape[0] > 31
    with pytest.raises(RuntimeError, match="stack entries"):
        op(_deep_collapse_tree(33))
