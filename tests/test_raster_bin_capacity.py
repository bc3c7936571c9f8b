"""Tile binning sized by a capacity (native op raster_bin_capacity, irgspp.raster.binning): the op
against its torch oracle integer for integer on CPU and CUDA, for capacities below, at and above M;
equality with the exact lists when M <= capacity; the BinCapacity policy (exact first render,
overflow flagged on the device and counted on the host, growth, shrink, key changes); renders and
gradients with capacity binning equal to exact binning (maps bit for bit, gradients to the
summation-order rounding of the parallel backward); a trainer's overflowed step
adds no gradient."""

from __future__ import annotations

import os

import pytest
import torch
from test_raster_bin import CASES, bin_case

from irgspp.raster import TILE_SIZE, BinCapacity, rasterize, reference
from irgspp.raster._op import bin_tiles
from irgspp.raster.binning import bin_tiles_capacity
from irgspp.raster.scenes import orbit_cameras, random_scene


def _caps(m: int) -> list[int]:
    return sorted({0, 1, max(0, m // 3), max(0, m - 1), m, m + 7})


def _same(a, b, label):
    assert len(a) == len(b) == 3, label
    for x, y, what in zip(a, b, ("tile_start", "ids", "m"), strict=True):
        assert x.dtype == y.dtype and x.shape == y.shape, (label, what, x.dtype, y.dtype, x.shape, y.shape)
        assert torch.equal(x.cpu(), y.cpu()), (label, what)


@pytest.mark.parametrize("name", sorted(CASES))
def test_cpu_matches_oracle_at_every_capacity(name):
    C, N, w, h, seed, opts = CASES[name]
    rect, depth = bin_case(C, N, w, h, seed, **opts)
    m = reference.bin_tiles(rect, depth, w, h)[1].numel()
    for cap in _caps(m):
        _same(
            bin_tiles_capacity(rect, depth, w, h, cap),
            reference.bin_tiles_capacity(rect, depth, w, h, cap),
            f"{name} cap={cap} (M={m})",
        )


@pytest.mark.parametrize("name", ["one_cam_odd_size", "three_cams_small_rects", "all_ties"])
def test_enough_capacity_gives_the_exact_lists(name):
    C, N, w, h, seed, opts = CASES[name]
    rect, depth = bin_case(C, N, w, h, seed, **opts)
    ts, ids = bin_tiles(rect, depth, w, h)
    m = ids.numel()
    for cap in (m, m + 1, 2 * m + 100):
        ts_c, ids_c, m_c = bin_tiles_capacity(rect, depth, w, h, cap)
        assert int(m_c[0]) == m
        assert torch.equal(ts_c, ts) and torch.equal(ids_c[:m], ids)
        assert (ids_c[m:] == -1).all() and ids_c.numel() == cap


def test_truncation_keeps_the_first_slots():
    # Two splats covering 2 x 2 tiles each, the second nearer: capacity 5 keeps the first splat's 4
    # tiles and the second's top-left one; sorted, that tile lists the nearer splat first.
    e = 2 * TILE_SIZE
    rect = torch.tensor([[[0, 0, e, e], [0, 0, e, e]]], dtype=torch.int32)
    depth = torch.tensor([[2.0, 1.0]])
    ts, ids, m = bin_tiles_capacity(rect, depth, e, e, 5)
    assert int(m[0]) == 8
    assert ts.tolist() == [0, 2, 3, 4, 5]
    assert ids.tolist() == [1, 0, 0, 0, 0]


def test_no_pairs_and_no_splats():
    for C, N in ((2, 0), (0, 5), (3, 7)):
        rect = torch.zeros(C, N, 4, dtype=torch.int32)
        depth = torch.rand(C, N)
        for cap in (0, 3):
            _same(
                bin_tiles_capacity(rect, depth, 40, 20, cap),
                reference.bin_tiles_capacity(rect, depth, 40, 20, cap),
                f"C={C} N={N} cap={cap}",
            )


def test_bad_capacity_raises():
    rect, depth = bin_case(1, 10, 32, 32, 0)
    for cap in (-1, 2**31, True, 3.0):
        with pytest.raises(ValueError, match="capacity"):
            bin_tiles_capacity(rect, depth, 32, 32, cap)
    with pytest.raises(RuntimeError, match="raster_bin_capacity: capacity must be"):
        torch.ops.irgspp.raster_bin_capacity(rect, depth, 32, 32, -1)
    for kw in ({"headroom": 1.0}, {"headroom": float("nan")}, {"window": 0}, {"min_capacity": -1}):
        with pytest.raises(ValueError):
            BinCapacity(**kw)


def test_policy_exact_first_then_capacity_overflow_growth_and_key_change():
    rect, depth = bin_case(2, 300, 100, 75, 0)
    exact_ts, exact_ids = bin_tiles(rect, depth, 100, 75)
    m = exact_ids.numel()
    b = BinCapacity(headroom=1.5, min_capacity=1)
    ts, ids, complete = b.bin(rect, depth, 100, 75)
    assert complete is None and b.exact == 1 and b.capacity == int(1.5 * m + 0.999)
    assert torch.equal(ts, exact_ts) and torch.equal(ids, exact_ids)
    ts, ids, complete = b.bin(rect, depth, 100, 75)
    assert complete.dim() == 0 and bool(complete) and b.capacity_renders == 1 and b.overflows == 0
    assert torch.equal(ts, exact_ts) and torch.equal(ids[:m], exact_ids)
    # A capacity too small: flagged, counted, and the capacity grows to cover that M.
    b.capacity = m // 2
    _, ids, complete = b.bin(rect, depth, 100, 75)
    assert not bool(complete) and ids.numel() == m // 2
    assert b.stats()["overflows"] == 1 and b.capacity >= 1.5 * m
    _, _, complete = b.bin(rect, depth, 100, 75)
    assert bool(complete) and b.overflows == 1
    # Another splat count: exact again (one sync), then capacity renders.
    rect2, depth2 = bin_case(2, 310, 100, 75, 1)
    assert b.bin(rect2, depth2, 100, 75)[2] is None and b.exact == 2
    assert b.bin(rect2, depth2, 100, 75)[2] is not None


def test_policy_shrinks_after_the_window_moves_on():
    big, dbig = bin_case(1, 2000, 128, 128, 0)
    small, dsmall = big.clone(), dbig.clone()
    small[0, 100:] = 0  # cull most splats: same key, far fewer pairs
    b = BinCapacity(headroom=1.25, window=4, min_capacity=1)
    b.bin(big, dbig, 128, 128)
    cap_big = b.capacity
    m_small = bin_tiles(small, dsmall, 128, 128)[1].numel()
    for _ in range(6):
        assert bool(b.bin(small, dsmall, 128, 128)[2])
    assert b.capacity < cap_big and b.capacity == int(-(-1.25 * m_small // 1))


def _render(scene, cams, binning):
    s = {k: (v.detach().clone().requires_grad_(True) if v is not None else None) for k, v in scene.items()}
    out = rasterize(**s, cameras=cams, binning=binning)
    g = torch.Generator().manual_seed(5)
    loss = sum(
        (getattr(out, k) * torch.rand(getattr(out, k).shape, generator=g).to(out.rgb.device)).sum()
        for k in ("rgb", "alpha", "depth", "normal", "features", "distortion")
    )
    loss.backward()
    return out, {k: v.grad for k, v in s.items() if v is not None}


def _check_equal_renders(device):
    scene = {k: (v.to(device) if v is not None else None) for k, v in random_scene(1500, seed=3).items()}
    cams = [c.to(device) for c in orbit_cameras(2, 70, 53, seed=1)]
    ref_out, ref_g = _render(scene, cams, None)
    b = BinCapacity()
    for k in range(3):  # exact, then two capacity renders
        out, g = _render(scene, cams, b)
        assert (out.bin_complete is None) == (k == 0)
        if out.bin_complete is not None:
            assert bool(out.bin_complete)
        for name in ("rgb", "alpha", "depth", "normal", "features", "distortion", "median_depth"):
            assert torch.equal(getattr(out, name), getattr(ref_out, name)), (k, name)
        for name, v in ref_g.items():
            # The backward accumulates splat gradients in parallel (atomics): the summation order,
            # not the lists, differs from run to run, exact binning included.
            scale = float(v.abs().max())
            torch.testing.assert_close(g[name], v, rtol=1e-5, atol=1e-5 * scale, msg=f"{k} {name}")
    b.flush()
    assert b.overflows == 0 and b.exact == 1 and b.capacity_renders == 2


def test_rasterize_with_capacity_binning_equals_exact_cpu():
    _check_equal_renders("cpu")


def test_rasterize_binning_needs_native_and_a_bincapacity():
    scene = random_scene(50, seed=0)
    cams = orbit_cameras(1, 32, 32)
    with pytest.raises(TypeError, match="BinCapacity"):
        rasterize(**scene, cameras=cams, binning=1234)
    with pytest.raises(ValueError, match="native"):
        rasterize(**scene, cameras=cams, binning=BinCapacity(), backend="reference")


def test_stage1_overflowed_step_adds_no_gradient():
    from irgspp.train.common import load_train_data
    from irgspp.train.config import DataConfig, Stage1Config
    from irgspp.train.stage1 import Stage1Trainer

    tiny = os.path.join(
        os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "assets", "scenes", "tiny"
    )
    data = load_train_data(DataConfig(path=tiny, resolution=4), torch.device("cpu"))
    cfg = Stage1Config(
        iterations=10,
        init_points=200,
        sh_degree=1,
        pbr_from=0,
        normal_from=0,
        env_height=8,
        env_width=16,
        densify_from=10**6,
        sync_free_binning=True,
    )
    tr = Stage1Trainer(cfg, data, seed=0)
    tr.step()  # exact binning; sets the capacity
    assert tr.binner.exact == 1
    tr.binner.capacity = 1  # the next render overflows
    tr.step()
    assert tr.binner.overflows == 1
    grads = [p.grad for grp in tr.opt.param_groups for p in grp["params"] if p.grad is not None]
    assert grads and all(float(g.abs().max()) == 0.0 for g in grads)
    tr.step()  # the capacity grew: a full render and a gradient again
    grads = [p.grad for grp in tr.opt.param_groups for p in grp["params"] if p.grad is not None]
    assert tr.binner.overflows == 1 and any(float(g.abs().max()) > 0.0 for g in grads)


# --- CUDA (run on the device: pytest -m cuda tests/test_raster_bin_capacity.py) ----------------


@pytest.mark.cuda
@pytest.mark.parametrize("name", sorted(CASES))
def test_cuda_matches_oracle_at_every_capacity(name):
    C, N, w, h, seed, opts = CASES[name]
    rect, depth = bin_case(C, N, w, h, seed, **opts)
    m = reference.bin_tiles(rect, depth, w, h)[1].numel()
    for cap in _caps(m):
        want = reference.bin_tiles_capacity(rect, depth, w, h, cap)
        got = bin_tiles_capacity(rect.cuda(), depth.cuda(), w, h, cap)
        assert all(t.is_cuda for t in got)
        _same(got, want, f"cuda {name} cap={cap} (M={m})")
        _same(bin_tiles_capacity(rect, depth, w, h, cap), want, f"cpu {name} cap={cap}")


@pytest.mark.cuda
def test_cuda_large_truncated_matches_cpu():
    rect, depth = bin_case(1, 200_000, 800, 800, 21, max_extent=50, tie_frac=0.2, full_frac=0.0)
    m = bin_tiles(rect, depth, 800, 800)[1].numel()
    for cap in (m // 2, m, m + 1000):
        _same(
            bin_tiles_capacity(rect.cuda(), depth.cuda(), 800, 800, cap),
            bin_tiles_capacity(rect, depth, 800, 800, cap),
            f"800x800 cap={cap} (M={m})",
        )


@pytest.mark.cuda
def test_cuda_rasterize_with_capacity_binning_equals_exact():
    _check_equal_renders("cuda")


@pytest.mark.cuda
def test_cuda_policy_reads_m_later_and_counts_overflow():
    rect, depth = bin_case(2, 3000, 200, 150, 4)
    rect, depth = rect.cuda(), depth.cuda()
    m = bin_tiles(rect, depth, 200, 150)[1].numel()
    b = BinCapacity(headroom=1.2, min_capacity=1, max_pending=3)
    b.bin(rect, depth, 200, 150)
    flags = [b.bin(rect, depth, 200, 150)[2] for _ in range(5)]
    assert len(b._pending) <= 3  # bounded: the oldest M is waited for beyond max_pending
    b.flush()
    assert all(bool(f) for f in flags) and b.overflows == 0 and b.max_m == m
    b.capacity = m - 1
    flag = b.bin(rect, depth, 200, 150)[2]
    b.flush()
    assert not bool(flag) and b.overflows == 1 and b.capacity >= 1.2 * m
