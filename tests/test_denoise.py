"""Cross-bilateral denoiser (Eq. 7): native CPU/CUDA vs the pure-torch reference, forward and the
transposed backward, edge preservation (measured leaks), stiff inputs, demodulation, validation."""

from __future__ import annotations

import math

import pytest
import torch

from irgspp import denoise_reference as ref
from irgspp.denoise import MAX_CHANNELS, denoise, denoise_guides, denoise_layers, filter_radiance

# Parameter sets: (mode, kwargs); small so the reference (one set of image ops per tap) stays fast.
CONFIGS = [
    ("atrous", dict(iterations=3)),
    ("atrous", dict(iterations=5, sigma_z=2.0, sigma_n=32.0)),
    ("wide", dict(sigma_spatial=1.5, radius=3)),
    ("wide", dict(sigma_spatial=2.0, radius=4, sigma_n=0.0)),
]


def make_frame(b: int, h: int, w: int, seed: int, dtype=torch.float32):
    """A G-buffer with what the filter must handle: smooth curved depth, a depth step, a normal step,
    a background hole, a border of background, an isolated foreground pixel; noisy colour."""
    g = torch.Generator().manual_seed(seed)
    y, x = torch.meshgrid(
        torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij"
    )
    depth = 2.0 + 0.3 * torch.sin(x / 5.0) * torch.cos(y / 7.0) + 0.01 * x
    depth = depth + 0.5 * (x >= w // 2)  # depth step
    nx = 0.3 * torch.sin(y / 6.0) + 0.8 * (y >= h // 2)  # normal step (~40 degrees)
    normal = torch.stack([nx, 0.3 * torch.cos(x / 4.0), -torch.ones_like(x)], -1)
    depth = depth.expand(b, h, w).clone()
    normal = normal.expand(b, h, w, 3).clone() + 0.02 * torch.randn(
        b, h, w, 3, generator=g, dtype=torch.float64
    )
    hole = (y - h / 3) ** 2 + (x - w / 3) ** 2 < (min(h, w) / 6) ** 2
    depth[:, hole] = 0.0
    depth[:, 0, :] = 0.0
    depth[:, h - 2, 3] = 2.0  # isolated foreground pixel next to the border row below
    depth[:, h - 1, :] = 0.0
    depth[:, h - 2, 2] = 0.0
    depth[:, h - 2, 4] = 0.0
    depth[:, h - 3, 3] = 0.0
    color = torch.rand(b, h, w, 3, generator=g, dtype=torch.float64) * 2.0
    return color.to(dtype), depth.to(dtype), normal.to(dtype)


def _native_guides(depth, normal, mask=None):
    return denoise_guides(depth.float(), normal.float(), mask)


# --- guides ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1])
def test_guides_native_matches_reference(seed):
    _, depth, normal = make_frame(2, 20, 23, seed)
    mask = torch.rand(2, 20, 23, generator=torch.Generator().manual_seed(seed)) > 0.1
    depth[0, 5, 5] = float("inf")
    depth[1, 6, 6] = float("nan")
    normal[0, 7, 7] = 0.0
    normal[1, 8, 8, 1] = float("nan")
    for m in (None, mask):
        g, s = _native_guides(depth, normal, m)
        gr, sr = ref.guides_reference(depth.double(), normal.double(), m)
        # float32 normalisation and depth differences vs float64: a few ulps of values ~1-3.
        torch.testing.assert_close(g.double(), gr, rtol=1e-6, atol=1e-6)
        torch.testing.assert_close(s.double(), sr, rtol=1e-5, atol=1e-6)
    assert g[0, 5, 5].abs().sum() == 0 and g[1, 6, 6].abs().sum() == 0  # inf / NaN depth: background
    assert g[0, 7, 7].abs().sum() == 0 and g[1, 8, 8].abs().sum() == 0  # zero / NaN normal: background


def test_slope_rules():
    # Plane z = 1 + 0.1 x: slope 0.1 everywhere incl. borders; isolated pixel: 0; across a step: the
    # in-surface one-sided difference, not the jump.
    z = (1.0 + 0.1 * torch.arange(8.0)).expand(1, 3, 8).clone()
    z[:, :, 5:] += 1.0
    z[:, 1, 0] = 0.0  # makes (1, 1) one-sided in x
    n = torch.tensor([0.0, 0.0, -1.0]).expand(1, 3, 8, 3).contiguous()
    _, s = _native_guides(z, n)
    assert torch.allclose(s[0, 0, :, 0], torch.full((8,), 0.1), atol=1e-5), s[0, 0, :, 0]
    assert s[0, 1, 1, 0] == pytest.approx(0.1, abs=1e-5)
    iso = torch.zeros(1, 3, 3)
    iso[0, 1, 1] = 2.0
    _, s2 = _native_guides(iso, n[:, :3, :3].contiguous())
    assert torch.equal(s2, torch.zeros_like(s2))


# --- filter vs reference ----------------------------------------------------------------------------


@pytest.mark.parametrize("mode,kw", CONFIGS)
@pytest.mark.parametrize("seed", [0, 1])
def test_cpu_forward_backward_match_reference(mode, kw, seed):
    color, depth, normal = make_frame(2, 22, 25, seed)
    guide, slope = _native_guides(depth, normal)
    out = filter_radiance(color, guide, slope, mode=mode, **kw)
    out_ref = filter_radiance(
        color.double(), guide.double(), slope.double(), mode=mode, backend="reference", **kw
    )
    # float32 weights (one exp of a sum of logs, |log w| up to ~30 before a weight is negligible: relative
    # weight error ~3e-6) and float32 sums of <= 81 taps per pass over a few passes, values in [0, 2].
    torch.testing.assert_close(out.double(), out_ref, rtol=1e-4, atol=1e-5)

    gy = torch.randn(color.shape, generator=torch.Generator().manual_seed(seed + 7))
    c = color.clone().requires_grad_()
    filter_radiance(c, guide, slope, mode=mode, **kw).backward(gy)
    cr = color.double().requires_grad_()
    # The reference's own autograd (no transposed kernel involved) is the oracle for the gradient.
    cfg = (
        ref.MODE_ATROUS if mode == "atrous" else ref.MODE_WIDE,
        kw.get("iterations", 5),
        kw.get("radius", 3),
        kw.get("sigma_spatial", 2.0),
        kw.get("sigma_z", 1.0),
        kw.get("sigma_n", 128.0),
    )
    ref.filter_reference(cr, guide.double(), slope.double(), *cfg).backward(gy.double())
    torch.testing.assert_close(c.grad.double(), cr.grad, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize(
    "mode,kw", [("atrous", dict(iterations=2)), ("wide", dict(sigma_spatial=1.0, radius=2))]
)
def test_gradcheck_reference_fp64(mode, kw):
    color, depth, normal = make_frame(1, 7, 8, 3, dtype=torch.float64)
    albedo = torch.rand(1, 7, 8, 3, dtype=torch.float64) + 0.1
    spec = torch.rand(1, 7, 8, 3, dtype=torch.float64)
    c = color.requires_grad_()
    a = albedo.requires_grad_()
    s = spec.requires_grad_()
    f = lambda c, a, s: denoise(  # noqa: E731
        c, depth, normal, a, specular=s, mode=mode, sigma_n=16.0, backend="reference", **kw
    )
    # fast_mode: checks random projections v^T J u (a few forward evaluations instead of one per input).
    assert torch.autograd.gradcheck(f, (c, a, s), eps=1e-6, atol=1e-7, fast_mode=True)
    # Full Jacobian of the transposed filter itself on a smaller image.
    g, sl = ref.guides_reference(depth[:, :4, :5].contiguous(), normal[:, :4, :5].contiguous())
    c2 = color[:, :4, :5].detach().clone().requires_grad_()
    h = lambda c: filter_radiance(c, g, sl, mode=mode, sigma_n=16.0, backend="reference", **kw)  # noqa: E731
    assert torch.autograd.gradcheck(h, (c2,), eps=1e-6, atol=1e-7)


@pytest.mark.parametrize("mode,kw", CONFIGS[:3])
def test_native_transpose_is_adjoint(mode, kw):
    # <A x, y> == <x, A^T y> on a larger image than the reference can afford.
    color, depth, normal = make_frame(1, 64, 70, 5)
    guide, slope = _native_guides(depth, normal)
    cfg = (
        {"atrous": 0, "wide": 1}[mode],
        kw.get("iterations", 5),
        kw.get("radius", 3),
        kw.get("sigma_spatial", 2.0),
        kw.get("sigma_z", 1.0),
        kw.get("sigma_n", 128.0),
    )
    op = torch.ops.irgspp.denoise_filter
    y = torch.randn_like(color)
    ax = op(color, guide, slope, *cfg, False)
    aty = op(y, guide, slope, *cfg, True)
    lhs, rhs = (ax.double() * y.double()).sum(), (color.double() * aty.double()).sum()
    assert abs(lhs - rhs) <= 1e-5 * abs(lhs) + 1e-3, (lhs.item(), rhs.item())


@pytest.mark.parametrize("channels", [1, 4, 10, MAX_CHANNELS])
def test_multichannel_matches_reference_and_per_channel(channels):
    color, depth, normal = make_frame(2, 18, 21, channels)
    color = torch.rand(2, 18, 21, channels, generator=torch.Generator().manual_seed(channels))
    guide, slope = _native_guides(depth, normal)
    kw = dict(iterations=3, sigma_z=2.0)
    out = filter_radiance(color, guide, slope, **kw)
    ref_out = filter_radiance(color.double(), guide.double(), slope.double(), backend="reference", **kw)
    torch.testing.assert_close(out.double(), ref_out, rtol=1e-4, atol=1e-5)  # as in the 3-channel test
    # Every channel sees the same weights: equal to filtering it alone (padded to the 3-channel path).
    for c in {0, channels - 1}:
        one = filter_radiance(color[..., c : c + 1].expand(2, 18, 21, 3).contiguous(), guide, slope, **kw)
        torch.testing.assert_close(out[..., c], one[..., 0], rtol=1e-6, atol=1e-7)
    gy = torch.randn(color.shape, generator=torch.Generator().manual_seed(7))
    c_nat = color.clone().requires_grad_()
    filter_radiance(c_nat, guide, slope, **kw).backward(gy)
    c_ref = color.double().requires_grad_()
    cfg = (ref.MODE_ATROUS, 3, 3, 2.0, 2.0, 128.0)
    ref.filter_reference(c_ref, guide.double(), slope.double(), *cfg).backward(gy.double())
    torch.testing.assert_close(c_nat.grad.double(), c_ref.grad, rtol=1e-4, atol=1e-5)


def test_channel_limit_matches_kernel():
    # MAX_CHANNELS (Python) must equal DENOISE_MAX_CHANNELS (bilateral.h): the op takes 16, refuses 17.
    _, depth, normal = make_frame(1, 6, 7, 0)
    guide, slope = _native_guides(depth, normal)
    op = torch.ops.irgspp.denoise_filter
    ok = op(torch.rand(1, 6, 7, MAX_CHANNELS), guide, slope, 0, 2, 0, 1.0, 1.0, 128.0, False)
    assert ok.shape[-1] == MAX_CHANNELS
    with pytest.raises(RuntimeError, match="1 <= C <= 16"):
        op(torch.rand(1, 6, 7, MAX_CHANNELS + 1), guide, slope, 0, 2, 0, 1.0, 1.0, 128.0, False)
    with pytest.raises(ValueError, match="C <= 16"):
        filter_radiance(torch.rand(1, 6, 7, MAX_CHANNELS + 1), guide, slope)


# --- properties ----------------------------------------------------------------------------------


@pytest.mark.parametrize("mode,kw", CONFIGS)
def test_constant_image_unchanged(mode, kw):
    _, depth, normal = make_frame(2, 30, 33, 2)
    color = torch.tensor([0.3, 1.7, 5.0]).expand(2, 30, 33, 3).contiguous()
    out = denoise(color, depth, normal, mode=mode, **kw)
    torch.testing.assert_close(out, color, rtol=2e-6, atol=0)  # normalised average of equal values


def _two_halves(h, w, depth_left, depth_right, n_left, n_right):
    depth = torch.empty(1, h, w)
    depth[..., : w // 2] = depth_left
    depth[..., w // 2 :] = depth_right
    normal = torch.empty(1, h, w, 3)
    normal[..., : w // 2, :] = torch.tensor(n_left)
    normal[..., w // 2 :, :] = torch.tensor(n_right)
    color = torch.zeros(1, h, w, 3)
    color[..., w // 2 :, :] = 1.0
    return color, depth, normal


def _leak(out, w):
    """Largest share of the right half's value (1) found on the left half (0): 0 = no blur across."""
    return out[..., : w // 2, :].max().item()


@pytest.mark.parametrize("mode,kw", [("atrous", dict(iterations=5)), ("wide", dict(sigma_spatial=3.0))])
def test_depth_step_not_blurred(mode, kw):
    h, w = 16, 96
    x = torch.arange(w, dtype=torch.float32)
    # Fronto-parallel planes 1 apart: the tolerance is eps z only: exp(-1 / 1e-3) = 0, no leak at all.
    color, depth, normal = _two_halves(h, w, 1.0, 2.0, [0.0, 0.0, -1.0], [0.0, 0.0, -1.0])
    out = denoise(color, depth, normal, mode=mode, **kw)
    assert _leak(out, w) == 0.0 and torch.allclose(out[..., w // 2 :, :], torch.ones(1), rtol=0, atol=1e-6)
    # A tilted plane (slope 0.01 per px) cut by a step of 0.25 (25 px of slope): Eq. 7 tolerates
    # sigma_z |grad z . o| = 0.01 |o|, so the widest a-trous strides (|o| = 16..32 px) see the other side
    # with exp(-0.25 / 0.32) ~ 0.46 per tap: an inherent leak of the equation at large strides. Measured
    # worst leak (spread evenly over the 8 px next to the step): a-trous 0.073, wide 0.0016.
    depth = (1.0 + 0.01 * x + 0.25 * (x >= w // 2)).expand(1, h, w).contiguous()
    out = denoise(color, depth, normal, mode=mode, **kw)
    leak = _leak(out, w)
    print(f"tilted depth step leak {mode}: {leak:.3g}")
    assert leak < (0.1 if mode == "atrous" else 0.005)
    # The central difference would set the edge pixel's tolerance to half the jump: it leaks a lot
    # (measured 0.44 a-trous, 0.25 wide).
    g, s = ref.guides_reference(depth.double(), normal.double(), scheme="central")
    kws = dict(kw)
    oc = filter_radiance(color.double(), g, s, mode=mode, backend="reference", **kws)
    print(f"tilted depth step leak {mode}, central differences: {_leak(oc, w):.3g}")
    assert _leak(oc, w) > 5 * leak


@pytest.mark.parametrize("mode,kw", [("atrous", dict(iterations=5)), ("wide", dict(sigma_spatial=3.0))])
def test_normal_step_not_blurred(mode, kw):
    h, w = 16, 64
    a = math.radians(45.0)
    color, depth, normal = _two_halves(h, w, 1.0, 1.0, [0.0, 0.0, -1.0], [math.sin(a), 0.0, -math.cos(a)])
    out = denoise(color, depth, normal, mode=mode, **kw)
    # cos 45^128 = 5e-20: nothing crosses.
    assert _leak(out, w) < 1e-12
    # 15 degrees: cos^128 = 0.012 per tap; measured worst leak a-trous 0.012, wide 0.009: bound 0.02.
    a = math.radians(15.0)
    color, depth, normal = _two_halves(h, w, 1.0, 1.0, [0.0, 0.0, -1.0], [math.sin(a), 0.0, -math.cos(a)])
    leak = _leak(denoise(color, depth, normal, mode=mode, **kw), w)
    print(f"15 degree normal step leak {mode}: {leak:.3g}")
    assert 0 < leak < 0.02


@pytest.mark.parametrize("mode", ["atrous", "wide"])
def test_stiff_inputs_finite(mode):
    h, w = 12, 13
    n = torch.tensor([0.0, 0.0, -1.0]).expand(1, h, w, 3).contiguous()
    cases = {
        "flat (zero gradient)": torch.ones(1, h, w),
        "all background": torch.zeros(1, h, w),
        "huge depth jumps": torch.where(torch.rand(1, h, w) > 0.5, 1e-6, 1e30) * torch.ones(1, h, w),
        "checkerboard background": ((torch.arange(h)[:, None] + torch.arange(w)) % 2).float().expand(1, h, w)
        + 0.0,
        "inf / nan depth": torch.tensor([float("inf"), float("nan"), -1.0, 2.0])
        .repeat(h * w // 4 + 1)[: h * w]
        .reshape(1, h, w),
    }
    for name, depth in cases.items():
        color = torch.rand(1, h, w, 3).requires_grad_()
        out = denoise(color, depth.contiguous(), n, mode=mode, iterations=5)
        out.sum().backward()
        assert torch.isfinite(out).all() and torch.isfinite(color.grad).all(), name
    one = denoise(torch.ones(1, 1, 3), torch.ones(1, 1), n[0, :1, :1].contiguous(), mode=mode)
    assert torch.equal(one, torch.ones(1, 1, 3))


def test_background_untouched_and_never_a_tap():
    color, depth, normal = make_frame(1, 24, 24, 4)
    mask = torch.ones(1, 24, 24, dtype=torch.bool)
    mask[:, :, :8] = False
    out = denoise(color, depth, normal, mask=mask)
    bg = (~mask) | (depth <= 0)
    assert torch.equal(out[bg], color[bg])
    changed = color.clone()
    changed[bg] = 1e6  # any background value must not reach the foreground
    out2 = denoise(changed, depth, normal, mask=mask)
    torch.testing.assert_close(out2[~bg], out[~bg], rtol=0, atol=0)


def test_demodulation():
    color, depth, normal = make_frame(1, 24, 26, 6)
    g = torch.Generator().manual_seed(1)
    albedo = 0.05 + 0.9 * torch.rand(1, 24, 26, 3, generator=g)
    albedo[0, 3, 3] = 0.0  # a black pixel: no confidence, kept as it is
    # Round trip: with no pass the result is the input.
    out = denoise(color, depth, normal, albedo, iterations=0)
    torch.testing.assert_close(out, color, rtol=1e-6, atol=0)
    # Radiance = albedo x constant irradiance: the texture comes back exactly after filtering.
    lit = albedo * torch.tensor([0.5, 1.0, 2.0])
    lit[0, 3, 3] = torch.tensor([7.0, 8.0, 9.0])  # black albedo but light: must neither leak nor move
    dn = denoise(lit, depth, normal, albedo)
    torch.testing.assert_close(dn, lit, rtol=3e-6, atol=0)
    assert (denoise(lit, depth, normal) - lit).abs().max() > 0.05  # without demodulation it is blurred
    # diffuse/specular split: demodulated diffuse + plain specular, each filtered on its own.
    spec = torch.rand(1, 24, 26, 3)
    both = denoise(color, depth, normal, albedo, specular=spec)
    parts = denoise(color, depth, normal, albedo) + denoise(spec, depth, normal)
    torch.testing.assert_close(both, parts, rtol=1e-6, atol=1e-6)
    # A demodulated specular layer: radiance = specular albedo x constant comes back exactly too.
    sa = 0.04 + 0.5 * torch.rand(1, 24, 26, 3, generator=g)
    out = denoise(lit, depth, normal, albedo, specular=sa * 3.0, specular_albedo=sa)
    torch.testing.assert_close(out, lit + sa * 3.0, rtol=3e-6, atol=1e-6)


def test_layers_normalised_convolution():
    """Zero-factor pixels (metal in a diffuse layer) neither contribute nor dilute; per-channel
    factors below the relative floor are clamped (exactness holds above it)."""
    h, w = 16, 40
    depth = torch.ones(1, h, w)
    normal = torch.tensor([0.0, 0.0, -1.0]).expand(1, h, w, 3).contiguous()
    factor = torch.full((1, h, w, 3), 0.5)
    factor[..., w // 2 :, :] = 0.0  # right half: no diffuse lobe
    k = torch.tensor([1.0, 2.0, 3.0])
    x = factor * k
    out = denoise_layers([(x, factor)], depth, normal, iterations=5)
    torch.testing.assert_close(out, x, rtol=2e-6, atol=0)  # a plain x/max(f, eps) filter darkens the left
    # The same through the plain (factor-less) filter of the ratio: the right half's zeros leak in.
    plain = denoise_layers([(x / factor.clamp(min=0.05), None)], depth, normal, iterations=5) * factor
    assert (plain[..., : w // 2, :] - x[..., : w // 2, :]).abs().max() > 0.1
    # Negative factors count as 0; a layer's background is summed raw.
    out2 = denoise_layers([(x, -factor), (x, None)], depth, normal, iterations=2)
    assert torch.isfinite(out2).all()


def test_layers_pack_equals_separate_cascades():
    color, depth, normal = make_frame(2, 20, 22, 12)
    g = torch.Generator().manual_seed(3)
    f1 = torch.rand(color.shape, generator=g) + 0.1
    f2 = torch.rand(color.shape, generator=g) + 0.1
    x2 = torch.rand(color.shape, generator=g)
    x3 = torch.rand(color.shape, generator=g)
    layers = [(color, f1), (x2, f2), (x3, None)]
    packed = denoise_layers(layers, depth, normal, iterations=3)
    separate = sum(denoise_layers([lay], depth, normal, iterations=3) for lay in layers)
    # Same weights, same per-channel sums in a different channel order: float32 rounding only.
    torch.testing.assert_close(packed, separate, rtol=1e-5, atol=1e-6)
    ref = denoise_layers(
        [(a.double(), None if b is None else b.double()) for a, b in layers],
        depth.double(),
        normal.double(),
        iterations=3,
        backend="reference",
    )
    torch.testing.assert_close(packed.double(), ref, rtol=1e-4, atol=1e-5)
    # Differentiable in every layer's radiance and factor (fp64 reference, random projections).
    args = [t.double()[:1, :6, :7].contiguous().requires_grad_() for t in (color, f1, x2)]
    d6, n6 = depth.double()[:1, :6, :7].contiguous(), normal.double()[:1, :6, :7].contiguous()
    fn = lambda c, f, x: denoise_layers(  # noqa: E731
        [(c, f), (x, None)], d6, n6, iterations=2, sigma_n=16.0, backend="reference"
    )
    assert torch.autograd.gradcheck(fn, args, eps=1e-6, atol=1e-7, fast_mode=True)


def test_unbatched_equals_batched():
    color, depth, normal = make_frame(2, 16, 18, 8)
    out = denoise(color, depth, normal)
    torch.testing.assert_close(denoise(color[1], depth[1], normal[1]), out[1], rtol=0, atol=0)


def test_validation_errors():
    color, depth, normal = make_frame(1, 8, 8, 0)
    with pytest.raises(ValueError, match=r"color: expected shape"):
        denoise(color[..., :2], depth, normal)
    with pytest.raises(ValueError, match=r"depth: expected shape \[1, 8, 8\]"):
        denoise(color, depth[:, :4], normal)
    with pytest.raises(ValueError, match="normal"):
        denoise(color, depth, normal[..., :2])
    with pytest.raises(TypeError, match="reference"):
        denoise(color.double(), depth.double(), normal.double())
    with pytest.raises(TypeError, match="depth: expected dtype"):
        denoise(color, depth.double(), normal)
    with pytest.raises(TypeError, match="mask"):
        denoise(color, depth, normal, mask=torch.ones(1, 8, 8))
    with pytest.raises(ValueError, match="demodulate"):
        denoise(color, depth, normal, demodulate=True)
    with pytest.raises(ValueError, match="mode"):
        denoise(color, depth, normal, mode="svgf")
    with pytest.raises(ValueError, match="iterations"):
        denoise(color, depth, normal, iterations=17)
    with pytest.raises(ValueError, match="sigma_z"):
        denoise(color, depth, normal, sigma_z=-1.0)
    with pytest.raises(ValueError, match="sigma_spatial"):
        denoise(color, depth, normal, mode="wide", sigma_spatial=0.0)
    with pytest.raises(ValueError, match="radius"):
        denoise(color, depth, normal, mode="wide", radius=100)
    with pytest.raises(ValueError, match="backend"):
        denoise(color, depth, normal, backend="torch")
    with pytest.raises(ValueError, match="specular_albedo"):
        denoise(color, depth, normal, specular_albedo=color)
    with pytest.raises(ValueError, match="at least one"):
        denoise_layers([], depth, normal)
    with pytest.raises(TypeError, match=r"layers\[0\]"):
        denoise_layers([color], depth, normal)
    with pytest.raises(ValueError, match=r"layers\[1\] factor"):
        denoise_layers([(color, None), (color, color[..., :2])], depth, normal)
    with pytest.raises(ValueError, match="MAX_CHANNELS"):
        denoise_layers([(color, color)] * 5, depth, normal)


def test_reduces_noise_on_smooth_shading():
    # Fast stand-in for benchmarks/denoise_quality.py: smooth shading + MC-like noise on curved geometry.
    _, depth, normal = make_frame(1, 48, 48, 9)
    y, x = torch.meshgrid(torch.arange(48.0), torch.arange(48.0), indexing="ij")
    clean = (0.5 + 0.3 * torch.sin(x / 9.0) * torch.cos(y / 11.0))[None, ..., None].expand(1, 48, 48, 3)
    noisy = clean * (1 + 0.5 * torch.randn(1, 48, 48, 3, generator=torch.Generator().manual_seed(0)))
    fg = (depth > 0)[..., None].expand_as(clean)
    mse = lambda a: ((a - clean)[fg] ** 2).mean().item()  # noqa: E731
    for mode in ("atrous", "wide"):
        assert mse(denoise(noisy, depth, normal, mode=mode)) < 0.25 * mse(noisy), mode


# --- CUDA -----------------------------------------------------------------------------------------


@pytest.mark.cuda
@pytest.mark.parametrize(
    "mode,kw", CONFIGS + [("atrous", dict(iterations=8)), ("wide", dict(sigma_spatial=4.0))]
)
@pytest.mark.parametrize("seed", [0, 1])
def test_cuda_matches_cpu_and_reference(mode, kw, seed):
    import irgspp

    assert irgspp.native_info()["cuda"], "CUDA kernels were not built"
    color, depth, normal = make_frame(2, 40, 53, seed)
    mask = torch.rand(2, 40, 53, generator=torch.Generator().manual_seed(seed)) > 0.05
    g, s = denoise_guides(depth, normal, mask)
    gc, sc = denoise_guides(depth.cuda(), normal.cuda(), mask.cuda())
    # Same header code; only FMA contraction differs (a few ulps).
    torch.testing.assert_close(gc.cpu(), g, rtol=1e-6, atol=1e-6, msg="guides CUDA vs CPU")
    torch.testing.assert_close(sc.cpu(), s, rtol=1e-5, atol=1e-6, msg="slope CUDA vs CPU")
    gy = torch.randn(color.shape, generator=torch.Generator().manual_seed(seed + 3))
    c_cpu = color.clone().requires_grad_()
    out_cpu = filter_radiance(c_cpu, g, s, mode=mode, **kw)
    out_cpu.backward(gy)
    c_gpu = color.cuda().requires_grad_()
    out_gpu = filter_radiance(c_gpu, gc, sc, mode=mode, **kw)
    out_gpu.backward(gy.cuda())
    err_f = (out_gpu.detach().cpu() - out_cpu.detach()).abs().max().item()
    err_b = (c_gpu.grad.cpu() - c_cpu.grad).abs().max().item()
    print(f"{mode} {kw}: max |CUDA - CPU| forward {err_f:.3g}, backward {err_b:.3g}")
    # expf/logf of CUDA vs glibc differ by ~1-2 ulp; FMA contraction: float32 tolerance.
    torch.testing.assert_close(out_gpu.detach().cpu(), out_cpu.detach(), rtol=1e-5, atol=1e-5, msg="forward")
    # The transposed filter accumulates ~2x the forward's rounding (H100: max 1.5e-5 on O(1) grads).
    torch.testing.assert_close(
        c_gpu.grad.cpu(), c_cpu.grad, rtol=1e-4, atol=4e-5, msg=lambda m: "backward\n" + m
    )
    if mode == "wide" and kw.get("radius", 99) > 4:
        return  # the reference over 13x13 taps is slow; CPU == reference is covered by the CPU test
    out_ref = filter_radiance(color.double(), g.double(), s.double(), mode=mode, backend="reference", **kw)
    torch.testing.assert_close(
        out_gpu.detach().cpu().double(), out_ref, rtol=1e-4, atol=1e-5, msg="CUDA vs ref"
    )
    # Full public API with demodulation and a specular input on CUDA vs CPU.
    albedo = torch.rand(color.shape, generator=torch.Generator().manual_seed(seed))
    a = denoise(color, depth, normal, albedo, mask, specular=gy.abs(), mode=mode, **kw)
    b = denoise(
        color.cuda(),
        depth.cuda(),
        normal.cuda(),
        albedo.cuda(),
        mask.cuda(),
        specular=gy.abs().cuda(),
        mode=mode,
        **kw,
    )
    err_api = (b.cpu() - a).abs().max().item()
    amax = a.abs().max().item()
    print(f"denoise() demodulated + specular: max |CUDA - CPU| {err_api:.3g}, max |out| {amax:.3g}")
    # Demodulation divides by albedo (down to the albedo epsilon) and re-multiplies: rounding of the
    # filtered ratio scales with |radiance / albedo|, so the bound is relative.
    torch.testing.assert_close(b.cpu(), a, rtol=1e-4, atol=4e-5, msg=lambda m: "denoise() CUDA vs CPU\n" + m)
    # Packed multi-channel cascades (the 8- and 16-channel kernel instantiations) and the layer
    # demodulation (denoise_layers) on CUDA vs CPU, forward and backward.
    for channels in (1, 4, 10, 16):
        x = torch.rand(2, 40, 53, channels, generator=torch.Generator().manual_seed(channels))
        xc = x.clone().requires_grad_()
        xg = x.cuda().requires_grad_()
        yc = filter_radiance(xc, g, s, mode=mode, **kw)
        yg = filter_radiance(xg, gc, sc, mode=mode, **kw)
        gy_c = torch.randn(x.shape, generator=torch.Generator().manual_seed(channels + 1))
        yc.backward(gy_c)
        yg.backward(gy_c.cuda())
        print(f"C={channels}: max |CUDA - CPU| {(yg.detach().cpu() - yc.detach()).abs().max().item():.3g}")
        torch.testing.assert_close(
            yg.detach().cpu(), yc.detach(), rtol=1e-5, atol=1e-5, msg=f"C={channels} fwd"
        )
        # backward: the transposed filter's rounding, as above
        torch.testing.assert_close(xg.grad.cpu(), xc.grad, rtol=1e-4, atol=4e-5, msg=f"C={channels} bwd")
    spec_albedo = torch.rand(color.shape, generator=torch.Generator().manual_seed(seed + 5)) + 0.05
    layers = [(color, albedo), (gy.abs(), spec_albedo), (color * 0.5, None)]
    lc = denoise_layers(layers, depth, normal, mask, mode=mode, **kw)
    lg = denoise_layers(
        [(a.cuda(), None if f is None else f.cuda()) for a, f in layers],
        depth.cuda(),
        normal.cuda(),
        mask.cuda(),
        mode=mode,
        **kw,
    )
    # normalised-convolution demodulation: relative bound, as for denoise() above
    torch.testing.assert_close(
        lg.cpu(), lc, rtol=1e-4, atol=4e-5, msg=lambda m: "denoise_layers() CUDA vs CPU\n" + m
    )


@pytest.mark.cuda
def test_cuda_800x800_finite_and_adjoint():
    color, depth, normal = make_frame(1, 800, 800, 11)
    color, depth, normal = color.cuda(), depth.cuda(), normal.cuda()
    g, s = denoise_guides(depth, normal)
    op = torch.ops.irgspp.denoise_filter
    y = torch.randn_like(color)
    ax = op(color, g, s, 0, 5, 0, 1.0, 1.0, 128.0, False)
    aty = op(y, g, s, 0, 5, 0, 1.0, 1.0, 128.0, True)
    assert torch.isfinite(ax).all() and torch.isfinite(aty).all()
    lhs, rhs = (ax.double() * y.double()).sum(), (color.double() * aty.double()).sum()
    assert abs(lhs - rhs) <= 1e-5 * abs(lhs) + 1e-2, (lhs.item(), rhs.item())


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=pytest.mark.cuda)])
def test_guide_view_at_odd_offset(device):
    """The CUDA kernels read a guide pixel as one 16-byte vector; a guide view whose storage starts
    one float into its buffer (contiguous, but not 16-byte aligned) must give the same result."""
    color, depth, normal = (t.to(device) for t in make_frame(1, 24, 31, 4))
    g, s = denoise_guides(depth, normal)
    buf = torch.zeros(g.numel() + 1, device=device)
    buf[1:] = g.reshape(-1)
    g_odd = buf[1:].view(g.shape)
    assert g_odd.is_contiguous() and g_odd.data_ptr() % 16 != 0
    op = torch.ops.irgspp.denoise_filter
    for transpose in (False, True):
        a = op(color, g, s, 0, 3, 0, 1.0, 1.0, 128.0, transpose)
        b = op(color, g_odd, s, 0, 3, 0, 1.0, 1.0, 128.0, transpose)
        torch.testing.assert_close(b, a, rtol=0, atol=0)
