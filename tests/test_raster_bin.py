"""Tile binning of the rasterizer: the native raster_bin op (CPU here, CUDA when a GPU is visible)
against the torch reference ``reference.bin_tiles``, integer for integer; the reference against a
brute-force loop over tiles and splats; validation errors.

Every comparison is exact (torch.equal): the lists are integers, and the native op must reproduce
the reference's order including ties in depth (index order) and empty tiles."""

from __future__ import annotations

import pytest
import torch

from irgspp.raster import TILE_SIZE, reference
from irgspp.raster._op import bin_tiles


def bin_case(
    C: int,
    N: int,
    width: int,
    height: int,
    seed: int,
    *,
    max_extent: int | None = None,
    cull_frac: float = 0.25,
    full_frac: float = 0.02,
    tie_frac: float = 0.3,
    corner: bool = False,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Random rect [C,N,4] int32 inside the image and depth [C,N] float32 (> 0 where visible).

    max_extent: largest rectangle side in pixels (default: the image size). cull_frac of the splats
    are culled (zero rectangle, or an empty one with x0 == x1 or y0 == y1, with a negative depth
    that must be ignored); full_frac cover the whole image; tie_frac draw their depth from three
    values so tiles hold exact ties; corner puts every rectangle in the top-left quarter so most
    tiles stay empty."""
    g = torch.Generator().manual_seed(seed)
    ext = max_extent or max(width, height)
    wlim, hlim = (max(1, width // 4), max(1, height // 4)) if corner else (width, height)
    x0 = torch.randint(0, wlim, (C, N), generator=g)
    y0 = torch.randint(0, hlim, (C, N), generator=g)
    x1 = torch.minimum(x0 + torch.randint(1, ext + 1, (C, N), generator=g), torch.tensor(wlim))
    y1 = torch.minimum(y0 + torch.randint(1, ext + 1, (C, N), generator=g), torch.tensor(hlim))
    rect = torch.stack([x0, y0, x1, y1], dim=-1)
    u = torch.rand(C, N, generator=g)
    full = u < full_frac
    rect[full] = torch.tensor([0, 0, width, height])
    culled = u > 1.0 - cull_frac
    rect[culled] = 0
    degenerate = culled & (torch.rand(C, N, generator=g) < 0.3)  # non-zero but empty rectangles
    rect[degenerate] = torch.tensor([3, 2, 3, 9]) if width > 3 else torch.tensor([0, 0, 0, 1])
    depth = 0.2 + 10.0 * torch.rand(C, N, generator=g)
    ties = torch.rand(C, N, generator=g) < tie_frac
    levels = torch.tensor([0.7, 1.5, 2.25])
    depth[ties] = levels[torch.randint(0, 3, (int(ties.sum()),), generator=g)]
    depth[culled] = -1.0
    return rect.to(torch.int32), depth.to(torch.float32)


# (C, N, width, height, seed, options): ties, culled, whole-image splats, several cameras, empty
# tiles, sizes that are not multiples of the tile size.
CASES = {
    "one_cam_odd_size": (1, 300, 100, 75, 0, {}),
    "three_cams_small_rects": (3, 400, 129, 47, 1, {"max_extent": 20}),
    "all_ties": (2, 300, 64, 48, 2, {"tie_frac": 1.0}),
    "corner_empty_tiles": (2, 200, 200, 170, 3, {"corner": True, "max_extent": 30, "full_frac": 0.0}),
    "many_full": (2, 60, 90, 33, 4, {"full_frac": 0.5, "cull_frac": 0.1}),
    "one_pixel_image": (2, 50, 1, 1, 5, {}),
    "one_tile_image": (1, 80, 16, 16, 6, {}),
    "tile_plus_one": (3, 120, 17, 33, 7, {"max_extent": 5}),
    "wide_many_splats": (2, 5000, 801, 601, 8, {"max_extent": 120}),
}


def _check_same(a, b, label=""):
    (ts_a, ids_a), (ts_b, ids_b) = a, b
    assert ts_a.dtype == ts_b.dtype == torch.int32 and ids_a.dtype == ids_b.dtype == torch.int32, label
    assert ts_a.shape == ts_b.shape, (label, ts_a.shape, ts_b.shape)
    assert ids_a.shape == ids_b.shape, (label, ids_a.shape, ids_b.shape)
    ts_a, ts_b, ids_a, ids_b = ts_a.cpu(), ts_b.cpu(), ids_a.cpu(), ids_b.cpu()
    if not torch.equal(ts_a, ts_b):
        bad = (ts_a != ts_b).nonzero()[:5, 0].tolist()
        raise AssertionError(f"{label}: tile_start differs at tiles {bad}: {ts_a[bad]} vs {ts_b[bad]}")
    if not torch.equal(ids_a, ids_b):
        bad = (ids_a != ids_b).nonzero()[:5, 0].tolist()
        tiles = torch.searchsorted(ts_a, torch.tensor(bad, dtype=torch.int32), right=True) - 1
        raise AssertionError(
            f"{label}: ids differ at {bad} (tiles {tiles.tolist()}): {ids_a[bad]} vs {ids_b[bad]}"
        )


def _brute_force(rect, depth, width, height):
    """Loops: for each global tile, the splats whose rectangle overlaps it, sorted by (depth, index)."""
    C, N = depth.shape
    tx_n, ty_n = -(-width // TILE_SIZE), -(-height // TILE_SIZE)
    starts, ids = [0], []
    for c in range(C):
        for ty in range(ty_n):
            for tx in range(tx_n):
                x0, y0 = tx * TILE_SIZE, ty * TILE_SIZE
                x1, y1 = x0 + TILE_SIZE, y0 + TILE_SIZE
                hit = []
                for i in range(N):
                    r = rect[c, i].tolist()
                    if r[0] < r[2] and r[1] < r[3] and r[0] < x1 and r[2] > x0 and r[1] < y1 and r[3] > y0:
                        hit.append((float(depth[c, i]), c * N + i))
                ids += [k for _, k in sorted(hit)]
                starts.append(len(ids))
    return torch.tensor(starts, dtype=torch.int32), torch.tensor(ids, dtype=torch.int32)


def test_reference_matches_brute_force():
    for seed, (w, h) in enumerate([(50, 40), (16, 16), (33, 7)]):
        rect, depth = bin_case(2, 40, w, h, seed, max_extent=25)
        _check_same(reference.bin_tiles(rect, depth, w, h), _brute_force(rect, depth, w, h), f"seed {seed}")


@pytest.mark.parametrize("name", sorted(CASES))
def test_native_cpu_matches_reference(name):
    C, N, w, h, seed, opts = CASES[name]
    rect, depth = bin_case(C, N, w, h, seed, **opts)
    out = bin_tiles(rect, depth, w, h)
    _check_same(out, reference.bin_tiles(rect, depth, w, h), name)
    tile_start, ids = out
    assert ids.numel() > 0
    if opts.get("corner"):
        assert (tile_start[1:] == tile_start[:-1]).sum() > tile_start.numel() // 2  # mostly empty tiles


@pytest.mark.parametrize("C,N", [(2, 0), (0, 5), (3, 7)])
def test_native_cpu_no_pairs(C, N):
    # M = 0: no splats, no cameras, or every splat culled.
    rect = torch.zeros(C, N, 4, dtype=torch.int32)
    depth = torch.rand(C, N)
    tile_start, ids = bin_tiles(rect, depth, 40, 20)
    _check_same((tile_start, ids), reference.bin_tiles(rect, depth, 40, 20))
    n_tiles = C * -(-40 // TILE_SIZE) * -(-20 // TILE_SIZE)
    assert tile_start.shape == (n_tiles + 1,) and ids.shape == (0,) and not tile_start.any()


def test_native_cpu_one_camera_empty_between_others():
    rect, depth = bin_case(3, 200, 70, 50, 11)
    rect[1] = 0  # the middle camera sees nothing: its tiles are empty lists at the right offsets
    _check_same(bin_tiles(rect, depth, 70, 50), reference.bin_tiles(rect, depth, 70, 50))


def test_native_cpu_clips_rects_outside_the_image():
    # The preprocess never writes these; the op clips them to the image instead of addressing
    # tiles that do not exist, which the reference reproduces on the clipped rectangles.
    w, h = 100, 60
    rect, depth = bin_case(2, 300, w, h, 12)
    g = torch.Generator().manual_seed(3)
    rect = rect + torch.randint(-40, 41, rect.shape, generator=g, dtype=torch.int32)
    lim = torch.tensor([w, h, w, h], dtype=torch.int32)
    clipped = torch.minimum(rect.clamp(min=0), lim)
    depth = depth.abs() + 0.1
    _check_same(bin_tiles(rect, depth, w, h), reference.bin_tiles(clipped, depth, w, h))


def _unsigned_bits(depth):
    return depth.view(torch.int32).to(torch.int64) & 0xFFFFFFFF


def test_native_cpu_sign_bit_depths_sort_as_unsigned_bits():
    # Outside the contract (visible depths are > near > 0) the native op still returns each tile's
    # splats, ordered by the unsigned float bits (negatives after positives; the same on CUDA);
    # the reference's signed keys would corrupt the lists there, so it is not the oracle here.
    w, h = 64, 48
    rect, depth = bin_case(2, 400, w, h, 14, cull_frac=0.0)
    g = torch.Generator().manual_seed(5)
    flip = torch.rand(depth.shape, generator=g) < 0.3
    depth = torch.where(flip, -depth, depth)
    depth[0, :5] = float("nan")
    tile_start, ids = bin_tiles(rect, depth, w, h)
    positive, _ = bin_tiles(rect, depth.abs().nan_to_num(nan=1.0), w, h)
    assert torch.equal(tile_start, positive)  # same tiles, same counts
    key = _unsigned_bits(depth.reshape(-1))[ids.long()] * 2**31 + ids.long()
    for t in range(tile_start.numel() - 1):
        seg = key[tile_start[t] : tile_start[t + 1]]
        assert torch.all(seg[1:] > seg[:-1]), f"tile {t} not sorted by (unsigned bits, index)"


def test_native_cpu_non_contiguous_inputs():
    rect, depth = bin_case(2, 300, 64, 64, 13)
    rect_t = rect.transpose(0, 1).contiguous().transpose(0, 1)
    depth_t = depth.t().contiguous().t()
    assert not rect_t.is_contiguous() and not depth_t.is_contiguous()
    _check_same(bin_tiles(rect_t, depth_t, 64, 64), reference.bin_tiles(rect, depth, 64, 64))


def _overflow_case():
    # Splats covering an 8192x8192 image, enough of them for M > 2^31 - 1 at any tile edge (at 16:
    # 262144 tiles x 9000 splats = 2.36e9). Returns rect, depth, M.
    tiles = (8192 // TILE_SIZE) ** 2
    n = max(9000, 2**31 // tiles + 1000)
    rect = torch.tensor([0, 0, 8192, 8192], dtype=torch.int32).expand(1, n, 4).contiguous()
    return rect, torch.ones(1, n), tiles * n


def test_native_cpu_too_many_pairs_is_a_clear_error():
    rect, depth, m = _overflow_case()
    with pytest.raises(RuntimeError, match=rf"{m} \(tile, splat\) pairs exceed the int32"):
        bin_tiles(rect, depth, 8192, 8192)


def test_validation_errors():
    rect, depth = bin_case(2, 10, 32, 32, 0)
    with pytest.raises(TypeError, match="int32"):
        bin_tiles(rect.long(), depth, 32, 32)
    with pytest.raises(TypeError, match="float32"):
        bin_tiles(rect, depth.double(), 32, 32)
    with pytest.raises(ValueError, match=r"rect: expected shape \[C,N,4\]"):
        bin_tiles(rect[:, :5], depth, 32, 32)
    with pytest.raises(ValueError, match=r"depth: expected shape \[C,N\]"):
        bin_tiles(rect, depth[0], 32, 32)
    with pytest.raises(ValueError, match="width, height"):
        bin_tiles(rect, depth, 0, 32)
    with pytest.raises(TypeError, match="tensors"):
        bin_tiles(rect.tolist(), depth, 32, 32)
    # The op repeats the checks for direct callers.
    op = torch.ops.irgspp.raster_bin
    with pytest.raises(RuntimeError, match="raster_bin: rect must be int32"):
        op(rect.long(), depth, 32, 32)
    with pytest.raises(RuntimeError, match=r"raster_bin: rect must be \[C,N,4\]"):
        op(rect[:, :5], depth, 32, 32)
    with pytest.raises(RuntimeError, match="raster_bin: depth must be float32"):
        op(rect, depth.double(), 32, 32)
    with pytest.raises(RuntimeError, match="raster_bin: bad image size"):
        op(rect, depth, 32, -1)


# --- CUDA (run on the device: pytest -m cuda tests/test_raster_bin.py) -------------------------


def _cuda_vs_cpu_vs_reference(rect, depth, w, h, label):
    ref = reference.bin_tiles(rect, depth, w, h)  # CPU torch: the oracle
    cpu = bin_tiles(rect, depth, w, h)
    cuda = bin_tiles(rect.cuda(), depth.cuda(), w, h)
    assert cuda[0].is_cuda and cuda[1].is_cuda
    ref_cuda = reference.bin_tiles(rect.cuda(), depth.cuda(), w, h)
    print(f"[{label}] C·tiles = {ref[0].numel() - 1}, M = {ref[1].numel()}")
    _check_same(cpu, ref, f"{label} cpu vs reference")
    _check_same(cuda, ref, f"{label} cuda vs reference")
    _check_same(ref_cuda, ref, f"{label} reference on cuda vs on cpu")


@pytest.mark.cuda
@pytest.mark.parametrize("name", sorted(CASES))
def test_cuda_matches_reference(name):
    C, N, w, h, seed, opts = CASES[name]
    rect, depth = bin_case(C, N, w, h, seed, **opts)
    _cuda_vs_cpu_vs_reference(rect, depth, w, h, name)


@pytest.mark.cuda
@pytest.mark.parametrize("C,N", [(2, 0), (0, 5), (3, 7)])
def test_cuda_no_pairs(C, N):
    rect = torch.zeros(C, N, 4, dtype=torch.int32)
    depth = torch.rand(C, N)
    _cuda_vs_cpu_vs_reference(rect, depth, 40, 20, f"no pairs C={C} N={N}")


@pytest.mark.cuda
def test_cuda_clips_and_non_contiguous():
    w, h = 100, 60
    rect, depth = bin_case(2, 300, w, h, 12)
    g = torch.Generator().manual_seed(3)
    rect = rect + torch.randint(-40, 41, rect.shape, generator=g, dtype=torch.int32)
    depth = depth.abs() + 0.1
    want = bin_tiles(rect, depth, w, h)
    rect_t = rect.cuda().transpose(0, 1).contiguous().transpose(0, 1)
    got = bin_tiles(rect_t, depth.cuda().t().contiguous().t(), w, h)
    _check_same(got, want, "clipped, non-contiguous")


LARGE = [
    # ~0.9e6 pairs in one 800x800 image (2500 tiles), a fifth of the splats in exact depth ties.
    (1, 200_000, 800, 800, {"max_extent": 50, "tie_frac": 0.2, "full_frac": 0.0}),
    # Many tiles (8 cameras x 65536: 20 tile bits in the key) and small splats: most tiles empty.
    (8, 20_000, 4096, 4096, {"max_extent": 40, "full_frac": 0.0}),
    # Several cameras, each image a few tiles, every depth tied: stability across the sort passes.
    (5, 40_000, 48, 40, {"tie_frac": 1.0, "full_frac": 0.05}),
]


@pytest.mark.slow
@pytest.mark.parametrize("C,N,w,h,opts", LARGE)
def test_native_cpu_large_matches_reference(C, N, w, h, opts):
    rect, depth = bin_case(C, N, w, h, 21, **opts)
    _check_same(bin_tiles(rect, depth, w, h), reference.bin_tiles(rect, depth, w, h), f"C={C} N={N}")


@pytest.mark.cuda
@pytest.mark.parametrize("C,N,w,h,opts", LARGE)
def test_cuda_large_matches_reference(C, N, w, h, opts):
    rect, depth = bin_case(C, N, w, h, 21, **opts)
    _cuda_vs_cpu_vs_reference(rect, depth, w, h, f"large C={C} N={N} {w}x{h}")


@pytest.mark.cuda
def test_cuda_sign_bit_depths_match_cpu():
    # Outside the contract: CUDA and CPU native both order by the unsigned float bits.
    w, h = 64, 48
    rect, depth = bin_case(2, 400, w, h, 14, cull_frac=0.0)
    g = torch.Generator().manual_seed(5)
    depth = torch.where(torch.rand(depth.shape, generator=g) < 0.3, -depth, depth)
    depth[0, :5] = float("nan")
    _check_same(bin_tiles(rect.cuda(), depth.cuda(), w, h), bin_tiles(rect, depth, w, h), "sign-bit depths")


@pytest.mark.cuda
def test_cuda_too_many_pairs_is_a_clear_error():
    rect, depth, m = _overflow_case()
    with pytest.raises(RuntimeError, match=rf"{m} \(tile, splat\) pairs exceed the int32"):
        bin_tiles(rect.cuda(), depth.cuda(), 8192, 8192)


@pytest.mark.cuda
def test_cuda_follows_current_stream():
    rect, depth = bin_case(2, 3000, 300, 200, 22, max_extent=60)
    want = reference.bin_tiles(rect, depth, 300, 200)
    s = torch.cuda.Stream()
    with torch.cuda.stream(s):
        got = bin_tiles(rect.cuda(non_blocking=True), depth.cuda(non_blocking=True), 300, 200)
    s.synchronize()
    _check_same(got, want, "side stream")
