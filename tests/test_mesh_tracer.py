"""Mesh ray tracing: native BVH (CPU, CUDA) vs Embree vs the brute-force fp64 reference.

The CPU BVH runs the same header code (irgspp/bvh.h, raytri.h) as the CUDA kernels, so the CPU
tests here cover the build, the traversal and the watertight test; the @cuda tests add the GPU
build (atomic bottom-up pass) and check CUDA == CPU bit for bit.
"""

from __future__ import annotations

import math

import pytest
import torch
from _mesh_factories import random_rays, random_soup, torus_grid

from irgspp import has_native
from irgspp._native import native_op
from irgspp.tracing import MeshTracer, intersect_reference, occluded_reference

trimesh = pytest.importorskip("trimesh")

needs_native = pytest.mark.skipif(not has_native("meshbvh_build"), reason="irgspp._C not built")
BACKENDS = [pytest.param("cpu", marks=needs_native), "embree", "torch"]

# Identical face ids on >= 99.99 % of rays (issue 7): float32 watertight vs fp64 Möller–Trumbore
# can only disagree on rays within ~1e-7 of an edge or at (near) equal t.
MIN_FACE_AGREEMENT = 0.9999
# t agrees to 1e-5 relative: float32 arithmetic on coordinates of size ~1 (a few ulps) in the
# watertight test, plus Embree's t_min shift.
T_RTOL = 1e-5
# Barycentrics come out of float32 edge functions divided by their sum: ~1e-4 absolute for small
# triangles (they are ratios of products of sheared coordinates).
BARY_ATOL = 5e-4


def _compare(out_t, out_f, ref_t, ref_f, label: str):
    agree = (out_f == ref_f).double().mean().item()
    both = (out_f == ref_f) & (ref_f >= 0)
    rel = ((out_t[both].double() - ref_t[both]).abs() / ref_t[both].abs().clamp_min(1e-6)).max().item()
    assert agree >= MIN_FACE_AGREEMENT, f"{label}: face ids agree on {agree:.6f} of rays"
    assert rel <= T_RTOL, f"{label}: max relative t error {rel:.3g}"
    assert bool(torch.isinf(out_t[out_f < 0]).all()), f"{label}: misses must have t = inf"


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("seed", [0, 1])
def test_random_soup_matches_reference(backend, seed):
    v, f = random_soup(2000, seed)
    o, d = random_rays(4000, seed + 10)
    ref_t, ref_f, ref_b = intersect_reference(v.double(), f, o.double(), d.double())
    tr = MeshTracer(v, f, backend=backend)
    h = tr.intersect(o, d)
    _compare(h.t, h.face, ref_t, ref_f, backend)
    same = (h.face == ref_f) & (ref_f >= 0)
    assert (h.bary[same].double() - ref_b[same]).abs().max().item() < BARY_ATOL
    occ = tr.occluded(o, d)
    assert (occ == (ref_f >= 0)).double().mean().item() >= MIN_FACE_AGREEMENT
    assert 0.2 < (ref_f >= 0).double().mean().item() < 0.99  # the test has both hits and misses


@pytest.mark.parametrize("backend", BACKENDS)
def test_t_range_and_attributes(backend):
    v, f = torus_grid(40, 24)
    o, d = random_rays(3000, 3)
    o = o * 1.2 - 0.1
    g = torch.Generator().manual_seed(5)
    t_min = torch.rand(3000, generator=g) * 1.5
    t_max = t_min + torch.rand(3000, generator=g) * 2.0
    ref_t, ref_f, _ = intersect_reference(
        v.double(), f, o.double(), d.double(), t_min.double(), t_max.double()
    )
    tr = MeshTracer(v, f, backend=backend, vertex_attrs=v)  # position as an attribute
    h = tr.intersect(o, d, t_min, t_max)
    _compare(h.t, h.face, ref_t, ref_f, backend)
    hit = h.face >= 0
    assert bool((h.t[hit] >= t_min[hit]).all() and (h.t[hit] <= t_max[hit]).all())
    # Interpolated position == the hit point.
    p = o + h.t[:, None] * d
    assert (h.attrs[hit] - p[hit]).abs().max().item() < 1e-4
    assert (h.normal[hit].norm(dim=-1) - 1).abs().max().item() < 1e-5
    assert bool((h.attrs[~hit] == 0).all() and (h.normal[~hit] == 0).all())
    occ = tr.occluded(o, d, t_min, t_max)
    ref_occ = occluded_reference(v.double(), f, o.double(), d.double(), t_min.double(), t_max.double())
    assert (occ == ref_occ).double().mean().item() >= MIN_FACE_AGREEMENT


def _icosphere(subdiv=3):
    m = trimesh.creation.icosphere(subdivisions=subdiv)
    return torch.tensor(m.vertices, dtype=torch.float32), torch.tensor(m.faces, dtype=torch.int64)


@pytest.mark.parametrize("backend", [pytest.param("cpu", marks=needs_native), "embree"])
def test_watertight_edges_and_vertices(backend):
    """Rays aimed exactly at vertices and shared edges of a closed mesh never leak."""
    v, f = _icosphere(3)
    edges = torch.cat([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    targets = torch.cat(
        [v, 0.5 * (v[edges[:, 0]] + v[edges[:, 1]]), (v[edges[:, 0]] + 2 * v[edges[:, 1]]) / 3]
    )
    tr = MeshTracer(v, f, backend=backend)
    leaks = []
    # From the centre (inside: every ray must hit) and from random outside points.
    g = torch.Generator().manual_seed(0)
    for origin in [torch.zeros(3), torch.tensor([0.1, -0.05, 0.02])]:
        o = origin.expand_as(targets).contiguous()
        d = targets - o
        hit = tr.intersect(o, d).face >= 0
        leaks.append(int((~hit).sum()))
        assert bool(tr.occluded(o, d).all())
    # From outside, within 30 degrees of the inward normal (a grazing ray at a silhouette edge may
    # truly miss: the float midpoint of an edge can lie just outside the convex mesh).
    jitter = 0.5 * torch.nn.functional.normalize(torch.randn(targets.shape, generator=g), dim=-1)
    o = targets + 2.0 * (torch.nn.functional.normalize(targets, dim=-1) + jitter)
    d = targets - o
    leaks.append(int((tr.intersect(o, d).face < 0).sum()))
    assert leaks == [0, 0, 0], f"rays through edges / vertices leaked: {leaks} of {targets.shape[0]}"


@needs_native
def test_axis_aligned_and_degenerate_rays():
    """Axis-parallel rays (zero direction components), flat boxes, NaN and zero directions."""
    box = trimesh.creation.box(extents=(1, 1, 1))
    v, f = torch.tensor(box.vertices, dtype=torch.float32), torch.tensor(box.faces)
    tr = MeshTracer(v, f, backend="cpu")
    g = torch.Generator().manual_seed(1)
    xy = torch.rand(500, 2, generator=g) - 0.5
    o = torch.cat([xy, torch.full((500, 1), 3.0)], -1)
    d = torch.tensor([[0.0, 0.0, -1.0]]).expand(500, 3).contiguous()
    h = tr.intersect(o, d)
    assert bool((h.face >= 0).all()) and torch.allclose(h.t, torch.full((500,), 2.5))
    # Grid of rays exactly through the box's edges and corners (x, y in {-0.5, 0, 0.5}).
    grid = torch.tensor([[x, y] for x in (-0.5, 0.0, 0.5) for y in (-0.5, 0.0, 0.5)])
    og = torch.cat([grid, torch.full((9, 1), 3.0)], -1)
    assert bool((tr.intersect(og, d[:9]).face >= 0).all())
    bad_o = torch.tensor([[math.nan, 0, 3.0], [0, 0, 3.0], [0, 0, 3.0]])
    bad_d = torch.tensor([[0, 0, -1.0], [0, 0, 0.0], [math.inf, 0, -1.0]])
    hb = tr.intersect(bad_o, bad_d)
    assert bool((hb.face == -1).all() and torch.isinf(hb.t).all())
    assert not bool(tr.occluded(bad_o, bad_d).any())
    # Empty t interval.
    assert int(tr.intersect(o[:5], d[:5], 3.0, 1.0).face.max()) == -1


@needs_native
@pytest.mark.parametrize("max_leaf", [1, 2, 4, 8])
def test_leaf_sizes_and_single_triangle(max_leaf):
    v, f = random_soup(777, 7)
    o, d = random_rays(2000, 8)
    ref_t, ref_f, _ = intersect_reference(v.double(), f, o.double(), d.double())
    h = MeshTracer(v, f, backend="cpu", max_leaf=max_leaf).intersect(o, d)
    _compare(h.t, h.face, ref_t, ref_f, f"cpu leaf {max_leaf}")
    # One triangle (the root's two children are the same leaf) and two triangles.
    for nf in (1, 2):
        ref1 = intersect_reference(v[: 3 * nf].double(), f[:nf], o.double(), d.double())
        h1 = MeshTracer(v[: 3 * nf], f[:nf], backend="cpu", max_leaf=max_leaf).intersect(o, d)
        assert torch.equal(h1.face, ref1[1])


@needs_native
@pytest.mark.parametrize("build", ["lbvh", "sah"])
def test_bvh_structure_invariants(build):
    """Every triangle is in exactly one leaf; each child box contains its subtree's triangles."""
    v, f = random_soup(500, 3)
    tr = MeshTracer(v, f, backend="cpu", max_leaf=3, build=build)
    nodes, tris = tr.bvh_arrays()
    fl = nodes.view(torch.float32)
    seen = torch.zeros(tris.shape[0], dtype=torch.int64)
    tv = tris.view(torch.float32).view(-1, 3, 4)[..., :3]

    def visit(i, depth):
        assert depth < 64
        n = nodes[i]
        for c, (box_lo, box_hi) in enumerate([((0, 2, 8), (1, 3, 9)), ((4, 6, 10), (5, 7, 11))]):
            lo = fl[i, list(box_lo)]
            hi = fl[i, list(box_hi)]
            ref, cnt = int(n[12 + c]), int(n[14 + c])
            if cnt > 0:
                assert cnt <= 3
                seen[ref : ref + cnt] += 1
                pts = tv[ref : ref + cnt].reshape(-1, 3)
            else:
                pts = visit(ref, depth + 1)
            assert bool((pts >= lo).all() and (pts <= hi).all())
        return tv[leaf_range(i)].reshape(-1, 3)

    def leaf_range(i):
        out = []
        for c in range(2):
            ref, cnt = int(nodes[i, 12 + c]), int(nodes[i, 14 + c])
            out += list(range(ref, ref + cnt)) if cnt > 0 else leaf_range(ref)
        return out

    visit(0, 0)
    assert bool((seen == 1).all())
    face_ids = tris[:, 3]
    assert torch.equal(face_ids.sort().values, torch.arange(500, dtype=torch.int32))


@needs_native
@pytest.mark.parametrize("seed", [0, 1])
def test_sah_build_matches_reference_and_lbvh(seed):
    v, f = random_soup(3000, seed)
    o, d = random_rays(6000, seed + 20)
    ref_t, ref_f, _ = intersect_reference(v.double(), f, o.double(), d.double())
    sah = MeshTracer(v, f, backend="cpu", build="sah")
    lb = MeshTracer(v, f, backend="cpu")
    h = sah.intersect(o, d)
    _compare(h.t, h.face, ref_t, ref_f, "sah")
    # Same watertight hit test on the same triangles: only the visiting order differs, and the
    # closest hit keeps the smaller t (ties at exactly equal t may pick either face).
    hl = lb.intersect(o, d)
    assert torch.equal(h.t, hl.t)
    assert (h.face == hl.face).double().mean().item() >= MIN_FACE_AGREEMENT
    assert torch.equal(sah.occluded(o, d), lb.occluded(o, d))
    # Deterministic: a second build (OpenMP tasks in another schedule) gives the same arrays.
    again = MeshTracer(v, f, backend="cpu", build="sah")
    assert all(torch.equal(a, b) for a, b in zip(sah.bvh_arrays(), again.bvh_arrays(), strict=True))


@needs_native
def test_sah_tree_is_cheaper_and_refits():
    v, f = torus_grid(120, 60)
    sah = MeshTracer(v, f, backend="cpu", build="sah")
    lb = MeshTracer(v, f, backend="cpu")
    # The surface-area cost the SAH build minimises is clearly below the Morton tree's.
    assert sah.sah_cost() < 0.9 * lb.sah_cost(), (sah.sah_cost(), lb.sah_cost())
    moved = v * torch.tensor([1.2, 0.9, 1.05])
    sah.refit(moved)
    o, d = random_rays(3000, 5)
    ref_t, ref_f, _ = intersect_reference(moved.double(), f, o.double(), d.double())
    h = sah.intersect(o, d)
    _compare(h.t, h.face, ref_t, ref_f, "sah refit")


@needs_native
def test_sah_depth_bound_falls_back_to_median_splits():
    """Triangles at exponentially spaced positions with sizes growing alike: the SAH peels a few
    large triangles off per level and builds a deep tree (42 levels here, LBVH 19). Every path
    must stay within the bound (62 by default, so the 64-entry traversal stack never overflows):
    with the bound lowered to 16 the median fallback must hold it and no hit may change."""
    n = 400
    x = 1.2 ** torch.arange(n, dtype=torch.float64)
    s, z = 0.05 * x, torch.zeros(n, dtype=torch.float64)  # disjoint triangles: no tied hits
    tri = [torch.stack([x, -s, z], -1), torch.stack([x + s, s, z], -1), torch.stack([x - s, s, z], -1)]
    v = torch.stack(tri, 1).reshape(-1, 3).float()
    f = torch.arange(3 * n).reshape(n, 3)
    o = torch.stack([x, z, s], -1).float()
    d = torch.tensor([[0.0, 0.0, -1.0]]).expand(n, 3).contiguous()
    deep = MeshTracer(v, f, backend="cpu", build="sah", max_leaf=1)
    order, parents, children = native_op("meshbvh_sah_topology", torch.device("cpu"))(
        v, f.int(), max_depth=16
    )
    nodes, tris = native_op("meshbvh_refit", torch.device("cpu"))(v, f.int(), order, parents, children, 1)

    def depth(nd, i):
        kids = [int(nd[i, 12 + c]) for c in range(2) if int(nd[i, 14 + c]) == 0]
        return 1 + max((depth(nd, k) for k in kids), default=0)

    assert 30 < depth(deep.bvh_arrays()[0], 0) <= 62
    assert depth(nodes, 0) <= 16
    inf, zero = torch.full((1,), math.inf), torch.zeros(1)
    t16, f16, _ = native_op("meshbvh_intersect", torch.device("cpu"))(nodes, tris, o, d, zero, inf)
    h = deep.intersect(o, d)
    assert torch.equal(h.face, f16) and torch.equal(h.t, t16)
    assert int((h.face >= 0).sum()) > n // 2
    with pytest.raises(RuntimeError, match="max_depth"):
        native_op("meshbvh_sah_topology", torch.device("cpu"))(v, f.int(), max_depth=8)


_WIDE_ROW = {4: 32, 8: 24}  # int32 words per node: bvh4.h, bvh8q.h


@needs_native
@pytest.mark.parametrize("width", [4, 8])
@pytest.mark.parametrize("build", ["lbvh", "sah"])
@pytest.mark.parametrize("max_leaf", [1, 4, 8])
def test_wide_traversal_matches_binary(width, build, max_leaf):
    """The four-wide collapse tests the binary tree's own boxes, the compressed eight-wide one
    boxes containing them; both the same triangles: identical t, and identical faces / occlusion
    here (no two triangles hit at exactly equal t); also after refit and for a one-triangle mesh."""
    v, f = random_soup(3000, 11)
    o, d = random_rays(6000, 12)
    two = MeshTracer(v, f, backend="cpu", build=build, max_leaf=max_leaf)
    wide = MeshTracer(v, f, backend="cpu", build=build, max_leaf=max_leaf, width=width)
    assert wide._query_nodes.shape[1] == _WIDE_ROW[width] and wide._query_nodes.shape[0] < two._nodes.shape[0]
    assert torch.equal(wide.bvh_arrays()[0], two.bvh_arrays()[0])  # fused kernels keep the binary tree
    a, b = two.intersect(o, d), wide.intersect(o, d)
    assert torch.equal(a.t, b.t) and torch.equal(a.face, b.face) and torch.equal(a.bary, b.bary)
    assert torch.equal(two.occluded(o, d), wide.occluded(o, d))
    ref_t, ref_f, _ = intersect_reference(v.double(), f, o.double(), d.double())
    _compare(b.t, b.face, ref_t, ref_f, f"{width}-wide")
    # t ranges cut inside the boxes: the culling by tmin / tmax is as conservative as the binary tree's
    t0 = torch.rand(o.shape[0], generator=torch.Generator().manual_seed(5)) * 2
    t1 = t0 + torch.rand(o.shape[0], generator=torch.Generator().manual_seed(6)) * 3
    a, b = two.intersect(o, d, t_min=t0, t_max=t1), wide.intersect(o, d, t_min=t0, t_max=t1)
    assert torch.equal(a.t, b.t) and torch.equal(a.face, b.face)
    assert torch.equal(two.occluded(o, d, t_min=t0, t_max=t1), wide.occluded(o, d, t_min=t0, t_max=t1))
    moved = v * 1.1 + 0.02
    two.refit(moved)
    wide.refit(moved)
    assert torch.equal(two.intersect(o, d).face, wide.intersect(o, d).face)
    one = MeshTracer(v, f[:1], backend="cpu", width=width)
    ref_t, ref_f, _ = intersect_reference(v.double(), f[:1], o.double(), d.double())
    assert torch.equal(one.intersect(o, d).face, ref_f)


def _schedule_rays(n: int, seed: int):
    """random_rays with degenerate ones mixed in (NaN origin, zero and infinite directions, an
    empty t interval): the persistent lanes' "nothing to trace" path."""
    o, d = random_rays(n, seed)
    g = torch.Generator().manual_seed(seed + 1)
    t0 = torch.rand(n, generator=g) * 0.5
    t1 = t0 + torch.rand(n, generator=g) * 3
    if n > 10:
        o[3] = math.nan
        d[5] = 0.0
        d[8, 0] = math.inf
        t1[10] = t0[10] - 1.0
    return o, d, t0, t1


def _same_for_both_schedules(v, f, device, n, seed, schedule="persistent", **kw):
    grid = MeshTracer(v, f, backend=device, schedule="grid", **kw)
    pers = MeshTracer(v, f, backend=device, schedule=schedule, **kw)
    o, d, t0, t1 = (x.to(v.device) for x in _schedule_rays(n, seed))
    for args in ((o, d), (o, d, t0, t1), (o, d, 0.3, 2.0)):
        a, b = grid.intersect(*args), pers.intersect(*args)
        assert torch.equal(a.t, b.t) and torch.equal(a.face, b.face) and torch.equal(a.bary, b.bary)
        assert torch.equal(grid.occluded(*args), pers.occluded(*args))
    return grid.intersect(o, d)


@needs_native
@pytest.mark.parametrize("width", [2, 4])
@pytest.mark.parametrize("build", ["lbvh", "sah"])
@pytest.mark.parametrize("n", [1, 37, 5000])
@pytest.mark.parametrize("schedule", ["persistent", "persistent-batch"])
def test_persistent_schedule_matches_grid(width, build, n, schedule):
    """schedule="persistent" (irgspp/bvh_lanes.h: lanes taking every lanes-th ray, one node visit
    per loop iteration) and "persistent-batch" (the same loop with batched ray starts, immediate on
    the CPU) give the grid launch's hits bit for bit, closest and any hit, with per-ray
    and scalar t ranges and degenerate rays; fewer rays than lanes (1, 37) and several per lane
    (5000 rays over the CPU's 1024 lanes)."""
    v, f = random_soup(2000, 21)
    h = _same_for_both_schedules(v, f, "cpu", n, 22, schedule, build=build, width=width, max_leaf=4)
    if n > 100:
        assert 0.05 < float((h.face >= 0).float().mean()) < 0.95


@needs_native
def test_coherent_hint_selects_the_grid(monkeypatch):
    """intersect(coherent=True) passes the coherent schedule's code to the op (grid under "auto",
    whatever the incoherent queries run), with the same hits; an explicit schedule applies to both."""
    import irgspp.tracing.mesh as mesh_mod

    v, f = random_soup(500, 5)
    o, d = random_rays(300, 6)
    tr = MeshTracer(v, f, backend="cpu")
    tr.intersect_schedule = "persistent-batch"  # as "auto" picks on CUDA
    seen = []
    real = mesh_mod.native_op

    def spy(name, device):
        op = real(name, device)
        # the queries' schedule argument (other ops, e.g. a build, record their last one)
        return lambda *a: (seen.append(a[6] if len(a) > 6 else a[-1]), op(*a))[1]

    monkeypatch.setattr(mesh_mod, "native_op", spy)
    a, b = tr.intersect(o, d), tr.intersect(o, d, coherent=True)
    assert seen == [mesh_mod.SCHEDULES["persistent-batch"], mesh_mod.SCHEDULES["grid"]]
    assert torch.equal(a.t, b.t) and torch.equal(a.face, b.face) and bool((a.face >= 0).any())
    tp = MeshTracer(v, f, backend="cpu", schedule="persistent")
    seen.clear()
    tp.intersect(o, d, coherent=True)
    assert seen == [mesh_mod.SCHEDULES["persistent"]]


@needs_native
@pytest.mark.parametrize("width", [2, 4, 8])
def test_sorted_rays_give_the_same_hits(width):
    """intersect / occluded(sort_rays=True): the kernels read the rays through ray_order's
    permutation and write each result back in place, so every result equals the given order's,
    for every schedule of the width; ray_order is a stable sort by octant, then origin cell, with
    rays that trace nothing last."""
    v, f = random_soup(800, 11)
    o, d = random_rays(2000, 12)
    tmax = torch.full((2000,), math.inf)
    tmax[::7] = -1.0  # empty t ranges: nothing to trace
    d[5] = float("nan")
    scheds = ("grid",) if width == 8 else ("grid", "persistent", "persistent-batch")
    for sched in scheds:
        tr = MeshTracer(v, f, backend="cpu", width=width, schedule=sched)
        a, b = tr.intersect(o, d, 0.0, tmax), tr.intersect(o, d, 0.0, tmax, sort_rays=True)
        assert torch.equal(a.t, b.t) and torch.equal(a.face, b.face) and torch.equal(a.bary, b.bary), sched
        assert bool((a.face >= 0).any()) and bool((a.face < 0).any())
        oa, ob = tr.occluded(o, d, 0.0, tmax), tr.occluded(o, d, 0.0, tmax, sort_rays=True)
        assert torch.equal(oa, ob) and bool(oa.any()), sched
    perm = tr.ray_order(o, d, 0.0, tmax)
    assert perm.dtype == torch.int64 and torch.equal(torch.sort(perm).values, torch.arange(2000))
    idle = (tmax < 0) | ~torch.isfinite(d).all(-1)
    n_idle = int(idle.sum())
    assert bool(idle[perm[-n_idle:]].all()) and not bool(idle[perm[:-n_idle]].any())
    # Active rays: octants non-decreasing along the order, and a stable sort within equal keys.
    dp = d[perm[:-n_idle]]
    octant = (dp[:, 0] < 0).long() * 4 + (dp[:, 1] < 0).long() * 2 + (dp[:, 2] < 0).long()
    assert bool((octant[1:] >= octant[:-1]).all())
    with pytest.raises(TypeError, match="sort_rays"):
        tr.intersect(o, d, sort_rays=1)
    with pytest.raises(ValueError, match="native"):
        MeshTracer(v, f, backend="torch").ray_order(o, d)


@needs_native
def test_persistent_schedule_errors():
    v, f = random_soup(50, 3)
    with pytest.raises(ValueError, match="schedule"):
        MeshTracer(v, f, backend="cpu", schedule="lanes")
    with pytest.raises(ValueError, match="width 2 and 4"):
        MeshTracer(v, f, backend="cpu", schedule="persistent", width=8)
    tr = MeshTracer(v, f, backend="cpu")
    assert (tr.schedule, tr.intersect_schedule, tr.occluded_schedule) == ("auto", "grid", "grid")
    assert tr.coherent_schedule == "grid"
    tp = MeshTracer(v, f, backend="cpu", schedule="persistent")
    assert (tp.intersect_schedule, tp.coherent_schedule, tp.occluded_schedule) == ("persistent",) * 3
    with pytest.raises(TypeError, match="coherent"):
        tr.intersect(*random_rays(4, 1), coherent=1)
    nodes, tris = tr.query_arrays()
    o, d = random_rays(4, 1)
    one = torch.ones(1)
    with pytest.raises(RuntimeError, match="schedule must be 0"):
        native_op("meshbvh_intersect", torch.device("cpu"))(nodes, tris, o, d, one * 0, one, 3)
    w8 = MeshTracer(v, f, backend="cpu", width=8).query_arrays()[0]
    with pytest.raises(RuntimeError, match="eight-wide"):
        native_op("meshbvh_occluded", torch.device("cpu"))(w8, tris, o, d, one * 0, one, 1)


@needs_native
@pytest.mark.parametrize("width", [4, 8])
def test_wide_watertight(width):
    v, f = _icosphere(3)
    edges = torch.cat([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    targets = torch.cat([v, 0.5 * (v[edges[:, 0]] + v[edges[:, 1]])])
    tr = MeshTracer(v, f, backend="cpu", width=width, build="sah")
    o = torch.zeros_like(targets)
    assert int((tr.intersect(o, targets).face < 0).sum()) == 0, "leak through an edge / vertex"
    assert bool(tr.occluded(o, targets).all())


@needs_native
@pytest.mark.parametrize("scale", [1e-6, 1.0, 1e5])
def test_eight_wide_quantised_boxes_contain_the_binary_boxes(scale):
    """Decoded 8-bit child boxes of every compressed node contain the boxes of the binary subtrees
    they stand for (checked through the traversal: axis-parallel rays grazing every vertex of a
    flat, thin and large-offset mesh find the same hits as on the binary tree)."""
    g = torch.Generator().manual_seed(3)
    v = (torch.rand(600, 3, generator=g) - 0.5) * scale + torch.tensor([1e3 * scale, -7.0 * scale, 0.0])
    v[:, 2] = v[:, 2] * 1e-3  # nearly flat in z: thin boxes on that axis
    f = torch.randint(0, 600, (400, 3), generator=g)
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    two = MeshTracer(v, f, backend="cpu", build="sah", max_leaf=1)
    eight = MeshTracer(v, f, backend="cpu", build="sah", max_leaf=1, width=8)
    # Rays along +z through every vertex and through triangle centroids, from below the mesh.
    targets = torch.cat([v, v[f].mean(1)])
    o = targets.clone()
    o[:, 2] = -1.0 * scale
    d = torch.zeros_like(o)
    d[:, 2] = 1.0
    a, b = two.intersect(o, d), eight.intersect(o, d)
    # Same t everywhere; a ray through a shared vertex hits its triangles at exactly equal t, so
    # face ids are compared on the centroid rays only.
    assert torch.equal(a.t, b.t) and torch.equal(a.face >= 0, b.face >= 0)
    assert torch.equal(a.face[v.shape[0] :], b.face[v.shape[0] :])
    assert int((a.face >= 0).sum()) >= f.shape[0]  # every centroid ray hits something


def test_bad_build_raises():
    v, f = random_soup(10, 0)
    with pytest.raises(ValueError, match="build"):
        MeshTracer(v, f, backend="torch", build="sbvh")
    with pytest.raises(ValueError, match="width"):
        MeshTracer(v, f, backend="torch", width=3)


@needs_native
def test_refit_after_moving_vertices():
    v, f = torus_grid(30, 20)
    o, d = random_rays(2000, 4)
    o = o * 1.2 - 0.1
    tr = MeshTracer(v, f, backend="cpu")
    moved = v * torch.tensor([1.3, 0.8, 1.1]) + torch.tensor([0.05, -0.02, 0.1])
    tr.refit(moved)
    h = tr.intersect(o, d)
    ref_t, ref_f, _ = intersect_reference(moved.double(), f, o.double(), d.double())
    _compare(h.t, h.face, ref_t, ref_f, "refit")
    fresh = MeshTracer(moved, f, backend="cpu").intersect(o, d)
    assert torch.equal(fresh.face, h.face)


def test_bad_meshes_raise():
    v, f = random_soup(10, 0)
    with pytest.raises(ValueError, match="empty mesh"):
        MeshTracer(v, f[:0], backend="torch")
    bad = v.clone()
    bad[4, 1] = math.nan
    with pytest.raises(ValueError, match="finite"):
        MeshTracer(bad, f, backend="torch")
    with pytest.raises(ValueError, match="out of range"):
        MeshTracer(v, f + 1, backend="torch")
    with pytest.raises(ValueError, match="out of range"):
        MeshTracer(v, f - 1, backend="torch")
    with pytest.raises(TypeError, match="faces"):
        MeshTracer(v, f.float(), backend="torch")
    with pytest.raises(ValueError, match=r"\[V,3\]"):
        MeshTracer(v[:, :2], f, backend="torch")
    with pytest.raises(ValueError, match="backend"):
        MeshTracer(v, f, backend="optix")
    with pytest.raises(ValueError, match="GPU"):
        MeshTracer(v, f, backend="cuda")
    tr = MeshTracer(v, f, backend="torch")
    with pytest.raises(ValueError, match=r"\[R,3\]"):
        tr.intersect(torch.zeros(4, 2), torch.zeros(4, 2))
    with pytest.raises(ValueError, match="t_min"):
        tr.intersect(torch.zeros(4, 3), torch.ones(4, 3), t_min=torch.zeros(3))
    assert tr.intersect(torch.zeros(0, 3), torch.zeros(0, 3)).face.shape == (0,)


def test_embree_uses_threads_and_matches_single_thread():
    v, f = torus_grid(60, 40)
    o, d = random_rays(70_000, 9)  # > 2 chunks of the pool
    h1 = MeshTracer(v, f, backend="embree", num_threads=1).intersect(o, d)
    h4 = MeshTracer(v, f, backend="embree", num_threads=4).intersect(o, d)
    assert torch.equal(h1.face, h4.face) and torch.equal(h1.t, h4.t)


# ----------------------------------------------------------------------------------------------
# CUDA (run on the GPU machine: pytest -m cuda tests/test_mesh_tracer.py)


@pytest.mark.cuda
@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("max_leaf", [1, 4])
def test_cuda_matches_cpu_embree_reference(seed, max_leaf):
    v, f = random_soup(20_000, seed)
    o, d = random_rays(50_000, seed + 100)
    cpu = MeshTracer(v, f, backend="cpu", max_leaf=max_leaf)
    gpu = MeshTracer(v.cuda(), f.cuda(), backend="cuda", max_leaf=max_leaf)
    # Same BVH: the GPU build (parallel radix tree, atomic bottom-up) == the sequential CPU build.
    for a, b, name in zip(cpu.bvh_arrays(), gpu.bvh_arrays(), ("nodes", "tris"), strict=True):
        assert torch.equal(a, b.cpu()), f"{name} differ between CPU and CUDA builds"
    hc = cpu.intersect(o, d)
    hg = gpu.intersect(o.cuda(), d.cuda())
    # Same code, no FMA contraction in the hit math: bit-identical results.
    mism = (hc.face != hg.face.cpu()).nonzero().flatten()[:5].tolist()
    assert torch.equal(hc.face, hg.face.cpu()), f"CUDA vs CPU face ids differ at rays {mism}"
    assert torch.equal(hc.t, hg.t.cpu()) and torch.equal(hc.bary, hg.bary.cpu())
    assert torch.equal(cpu.occluded(o, d), gpu.occluded(o.cuda(), d.cuda()).cpu())
    he = MeshTracer(v, f, backend="embree").intersect(o, d)
    _compare(hg.t.cpu(), hg.face.cpu(), he.t.double(), he.face, "cuda vs embree")
    ref_t, ref_f, _ = intersect_reference(v.cuda().double(), f.cuda(), o.cuda().double(), d.cuda().double())
    _compare(hg.t.cpu(), hg.face.cpu(), ref_t.cpu(), ref_f.cpu(), "cuda vs reference")


@pytest.mark.cuda
@pytest.mark.parametrize("width", [2, 4, 8])
def test_cuda_sah_build_matches_cpu(width):
    v, f = random_soup(20_000, 7)
    o, d = random_rays(50_000, 8)
    cpu = MeshTracer(v, f, backend="cpu", build="sah", width=width)
    gpu = MeshTracer(v.cuda(), f.cuda(), backend="cuda", build="sah", width=width)
    for a, b, name in zip(cpu.bvh_arrays(), gpu.bvh_arrays(), ("nodes", "tris"), strict=True):
        assert torch.equal(a, b.cpu()), f"SAH {name} differ between the CPU and CUDA refit"
    hc, hg = cpu.intersect(o, d), gpu.intersect(o.cuda(), d.cuda())
    assert torch.equal(hc.face, hg.face.cpu()) and torch.equal(hc.t, hg.t.cpu())
    assert torch.equal(cpu.occluded(o, d), gpu.occluded(o.cuda(), d.cuda()).cpu())


@pytest.mark.cuda
@pytest.mark.parametrize("width", [2, 4])
@pytest.mark.parametrize("schedule", ["persistent", "persistent-batch"])
def test_cuda_persistent_schedule_matches_grid(width, schedule):
    """The persistent launch on the GPU (as many lanes as stay resident, ~150k on an H100), with and
    without batched ray starts (a ballot per iteration): the grid launch's hits bit for bit and the
    CPU's, with more rays than lanes (400k: 2-3 per lane) and fewer (37)."""
    v, f = random_soup(20_000, 31)
    vc, fc = v.cuda(), f.cuda()
    for n in (37, 400_000):
        h = _same_for_both_schedules(vc, fc, "cuda", n, 32, schedule, build="sah", width=width)
        o, d, _, _ = _schedule_rays(n, 32)
        hc = MeshTracer(v, f, backend="cpu", build="sah", width=width, schedule="persistent").intersect(o, d)
        assert torch.equal(h.face.cpu(), hc.face) and torch.equal(h.t.cpu(), hc.t)
    # "auto" (the default): incoherent closest hits on the batched lanes at widths 2 and 4 (grid at 8),
    # coherent ones and any hits on the grid; the same hits as the grid launch.
    auto = MeshTracer(vc, fc, backend="cuda", build="sah", width=width)
    assert (auto.intersect_schedule, auto.coherent_schedule, auto.occluded_schedule) == (
        "persistent-batch",
        "grid",
        "grid",
    )
    assert MeshTracer(vc, fc, backend="cuda", width=8).intersect_schedule == "grid"
    grid = MeshTracer(vc, fc, backend="cuda", build="sah", width=width, schedule="grid")
    o, d, _, _ = (x.cuda() for x in _schedule_rays(5000, 33))
    a, b, c = auto.intersect(o, d), grid.intersect(o, d), auto.intersect(o, d, coherent=True)
    assert torch.equal(a.t, b.t) and torch.equal(a.face, b.face)
    assert torch.equal(c.t, b.t) and torch.equal(c.face, b.face)


@pytest.mark.cuda
def test_cuda_watertight_refit_and_ranges():
    v, f = _icosphere(4)
    edges = torch.cat([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    targets = torch.cat([v, 0.5 * (v[edges[:, 0]] + v[edges[:, 1]])]).cuda()
    tr = MeshTracer(v.cuda(), f.cuda(), backend="cuda")
    o = torch.zeros_like(targets)
    assert int((tr.intersect(o, targets).face < 0).sum()) == 0, "leak through an edge / vertex on CUDA"
    assert bool(tr.occluded(o, targets).all())
    moved = (v * 1.5).cuda()
    tr.refit(moved)
    h = tr.intersect(o, targets)
    assert torch.allclose(h.t, torch.full_like(h.t, 1.5), rtol=0.02)  # the icosphere now has radius 1.5
    cpu = MeshTracer(v * 1.5, f, backend="cpu")
    assert torch.equal(cpu.bvh_arrays()[0], tr.bvh_arrays()[0].cpu()), "CUDA refit != CPU build"
    t_min = torch.full((targets.shape[0],), 1.6, device="cuda")
    assert int(tr.intersect(o, targets, t_min=t_min).face.max()) == -1


@pytest.mark.cuda
def test_cuda_large_mesh_build_and_degenerate():
    v, f = torus_grid(700, 400)  # 560k triangles, many equal Morton codes at 10 bits per axis
    o, d = random_rays(200_000, 1)
    o = o * 1.2 - 0.1
    cpu = MeshTracer(v, f, backend="cpu")
    gpu = MeshTracer(v.cuda(), f.cuda(), backend="cuda")
    assert torch.equal(cpu.bvh_arrays()[0], gpu.bvh_arrays()[0].cpu())
    hc, hg = cpu.intersect(o, d), gpu.intersect(o.cuda(), d.cuda())
    assert torch.equal(hc.face, hg.face.cpu()) and torch.equal(hc.t, hg.t.cpu())
    # Single triangle and NaN rays on the device.
    one = MeshTracer(v[:3].cuda().contiguous(), torch.tensor([[0, 1, 2]], device="cuda"), backend="cuda")
    bad = torch.full((4, 3), math.nan, device="cuda")
    assert int(one.intersect(bad, bad).face.max()) == -1


@needs_native
def test_eight_wide_child_slots_follow_the_octants():
    """bvh8q.h's slot rule: eight small triangles at the corners of a cube, one per leaf, make the
    root's eight children; the child in slot s is the corner along u_s = (s & 4 ? +1 : -1,
    s & 2 ? +1 : -1, s & 1 ? +1 : -1), which the octant-ordered traversal relies on."""
    corners = torch.tensor(
        [[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=torch.float32
    )
    tri = torch.tensor([[0.0, 0.0, 0.0], [0.05, 0.0, 0.0], [0.0, 0.05, 0.0]])
    v = (corners[:, None, :] + tri[None]).reshape(-1, 3)
    f = torch.arange(24).reshape(8, 3)
    tr = MeshTracer(v, f, backend="cpu", build="sah", max_leaf=1, width=8)
    nodes, tris = tr.query_arrays()
    assert nodes.shape[0] == 1  # the root holds all eight leaves
    face_of_tri = tris[:, 3]  # int bits of the face id (bvh.h: p0.xyz, face id)
    for s in range(8):
        e = int(nodes[0, 16 + s])
        assert e != -1 and e & 15 == 1, (s, e)
        face = int(face_of_tri[e >> 4])
        want = torch.tensor([1 if s & 4 else -1, 1 if s & 2 else -1, 1 if s & 1 else -1], dtype=torch.float32)
        assert torch.equal(corners[face], want), (s, face)
    # and the traversal finds each corner's triangle from the centre (rays through their interiors)
    o = torch.zeros(8, 3)
    h = tr.intersect(o, corners + torch.tensor([0.01, 0.01, 0.0]))
    assert torch.equal(h.face, torch.arange(8))


@pytest.mark.cuda
@pytest.mark.parametrize("width", [2, 4, 8])
def test_cuda_sorted_rays_give_the_same_hits(width):
    """sort_rays=True on the GPU: the same hits as the given order for every schedule, and
    ray_order's permutation equals the CPU's (the same integer keys, a stable sort)."""
    v, f = torus_grid(120, 60)
    o, d = random_rays(50_000, 21)
    tmax = torch.full((50_000,), math.inf)
    tmax[::9] = -1.0
    vc, fc, oc, dc, tc = v.cuda(), f.cuda(), o.cuda(), d.cuda(), tmax.cuda()
    scheds = ("grid",) if width == 8 else ("grid", "persistent", "persistent-batch")
    for sched in scheds:
        tr = MeshTracer(vc, fc, backend="cuda", build="sah", width=width, schedule=sched)
        a, b = tr.intersect(oc, dc, 0.0, tc), tr.intersect(oc, dc, 0.0, tc, sort_rays=True)
        assert torch.equal(a.t, b.t) and torch.equal(a.face, b.face) and torch.equal(a.bary, b.bary), sched
        assert bool((a.face >= 0).any())
        assert torch.equal(tr.occluded(oc, dc, 0.0, tc), tr.occluded(oc, dc, 0.0, tc, sort_rays=True)), sched
    cpu = MeshTracer(v, f, backend="cpu", build="sah", width=width)
    assert torch.equal(tr.ray_order(oc, dc, 0.0, tc).cpu(), cpu.ray_order(o, d, 0.0, tmax))
