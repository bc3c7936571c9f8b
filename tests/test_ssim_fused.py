"""The fused SSIM op (irgspp::ssim_fwd / ssim_bwd) against the torch-convolution SSIM in float64."""

import pytest
import torch

import irgspp.train.losses as losses
from irgspp.train.losses import ssim


def _both(x, y, monkeypatch, per_image=True, window=11, sigma=1.5):
    """(fused float32 value, grads) and (torch float64 value, grads) of sum_b g_b SSIM_b."""
    g = torch.linspace(0.5, 1.5, x.shape[0], dtype=torch.float64)
    out = []
    for backend, dt in (("fused", torch.float32), ("torch", torch.float64)):
        monkeypatch.setattr(losses, "SSIM_BACKEND", backend)
        a = x.detach().to(dt).requires_grad_()
        b = y.detach().to(dt).requires_grad_()
        s = ssim(a, b, window=window, sigma=sigma, per_image=per_image)
        ga, gb = torch.autograd.grad((s * g.to(dt)).sum(), (a, b))
        out.append((s.detach().double(), ga.double(), gb.double()))
    return out


@pytest.mark.parametrize(
    "shape", [(1, 37, 53, 3), (2, 8, 5, 1), (1, 1, 1, 3), (3, 16, 16, 4), (1, 40, 17, 2), (2, 3, 70, 3)]
)
@pytest.mark.parametrize("window,sigma", [(11, 1.5), (7, 1.0), (15, 3.0)])
def test_fused_matches_torch_float64(shape, window, sigma, monkeypatch):
    gen = torch.Generator().manual_seed(sum(shape) + window)
    x = torch.rand(shape, generator=gen, dtype=torch.float64)
    y = (x + 0.2 * torch.randn(shape, generator=gen, dtype=torch.float64)).clamp(0, 1)
    (s1, gx1, gy1), (s0, gx0, gy0) = _both(x, y, monkeypatch, window=window, sigma=sigma)
    torch.testing.assert_close(s1, s0, rtol=0, atol=2e-6)
    for a, b in ((gx1, gx0), (gy1, gy0)):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5 * float(b.abs().max()))


@pytest.mark.parametrize(
    "case", ["constant", "zeros", "ones_vs_zeros", "identical", "hdr", "tiny_contrast", "checker"]
)
def test_fused_stiff_images(case, monkeypatch):
    """Flat images (zero variance: the denominator is C1·C2-sized), 0 against 1, x = y (S = 1),
    HDR values up to 1e3 (variances ≫ C2), near-flat images (variances ≈ rounding) and a
    one-pixel checker (the largest local variance at [0, 1])."""
    gen = torch.Generator().manual_seed(5)
    shape = (2, 24, 19, 3)
    x = torch.rand(shape, generator=gen, dtype=torch.float64)
    y = torch.rand(shape, generator=gen, dtype=torch.float64)
    if case == "constant":
        x, y = torch.full(shape, 0.3, dtype=torch.float64), torch.full(shape, 0.7, dtype=torch.float64)
    elif case == "zeros":
        x, y = torch.zeros(shape, dtype=torch.float64), torch.zeros(shape, dtype=torch.float64)
    elif case == "ones_vs_zeros":
        x, y = torch.ones(shape, dtype=torch.float64), torch.zeros(shape, dtype=torch.float64)
    elif case == "identical":
        y = x.clone()
    elif case == "hdr":
        x, y = x * 1e3, y * 1e3
    elif case == "tiny_contrast":
        x, y = 0.5 + 1e-4 * x, 0.5 + 1e-4 * y
    elif case == "checker":
        ii, jj = torch.meshgrid(torch.arange(24), torch.arange(19), indexing="ij")
        x = ((ii + jj) % 2).to(torch.float64)[None, :, :, None].expand(shape).contiguous()
        y = 1 - x
    (s1, gx1, gy1), (s0, gx0, gy0) = _both(x, y, monkeypatch)
    monkeypatch.setattr(losses, "SSIM_BACKEND", "torch")
    a, b = x.float().requires_grad_(), y.float().requires_grad_()
    s2 = ssim(a, b, per_image=True)
    gx2, gy2 = torch.autograd.grad((s2 * torch.linspace(0.5, 1.5, 2)).sum(), (a, b))
    for t in (s1, gx1, gy1):
        assert torch.isfinite(t).all()
    if case == "identical":
        torch.testing.assert_close(s1, torch.ones_like(s1), rtol=0, atol=1e-6)
    # Against float64, the fused op is as accurate as the float32 torch SSIM (the same formula in
    # the same precision: flat, HDR and near-flat images lose the variances fxx - mx² to rounding
    # in both), to within twice its error plus 1e-4: on a flat image the variance is the rounding
    # of fxx ≈ 0.09 (~1e-8), which is 1e-5 of C2 per pixel, whichever way the sums run.
    for f32, t32, f64 in ((s1, s2.detach(), s0), (gx1, gx2, gx0), (gy1, gy2, gy0)):
        scale = max(float(f64.abs().max()), 1e-30)
        err_fused = float((f32 - f64).abs().max()) / scale
        err_torch = float((t32.double() - f64).abs().max()) / scale
        assert err_fused <= 2 * err_torch + 1e-4, (case, err_fused, err_torch)


@pytest.mark.parametrize("case", ["window1", "hdr_window1"])
def test_fused_window_one(case, monkeypatch):
    """window 1: every local variance is exactly 0 and S is the per-pixel luminance term."""
    gen = torch.Generator().manual_seed(4)
    x = torch.rand(1, 9, 7, 3, generator=gen)
    y = torch.rand(1, 9, 7, 3, generator=gen)
    if case == "hdr_window1":
        x, y = 50 * x, 50 * y
    monkeypatch.setattr(losses, "SSIM_BACKEND", "fused")
    got = ssim(x, y, window=1, per_image=True).double()
    xd, yd = x.double(), y.double()
    ref = ((2 * xd * yd + losses.SSIM_C1) / (xd**2 + yd**2 + losses.SSIM_C1)).mean(dim=(1, 2, 3))
    torch.testing.assert_close(got, ref, rtol=0, atol=2e-5)


def test_fused_batch_one_photo_and_noncontiguous(monkeypatch):
    """y of batch 1 against a batch of renders (expanded), x a channel slice (non-contiguous)."""
    gen = torch.Generator().manual_seed(9)
    big = torch.rand(3, 21, 30, 4, generator=gen)
    y = torch.rand(21, 30, 3, generator=gen)
    for backend in ("fused", "torch"):
        monkeypatch.setattr(losses, "SSIM_BACKEND", backend)
        x = big.detach().clone().requires_grad_()
        yy = y.detach().clone().requires_grad_()
        s = ssim(x[..., :3], yy, per_image=True)
        s.sum().backward()
        if backend == "fused":
            ref = (s.detach(), x.grad.clone(), yy.grad.clone())
    torch.testing.assert_close(ref[0], s.detach(), rtol=0, atol=2e-6)
    torch.testing.assert_close(ref[1], x.grad, rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(ref[2], yy.grad, rtol=1e-4, atol=1e-6)
    assert torch.all(ref[1][..., 3] == 0)


def test_fused_only_x_grad_and_no_grad(monkeypatch):
    monkeypatch.setattr(losses, "SSIM_BACKEND", "fused")
    gen = torch.Generator().manual_seed(2)
    x = torch.rand(1, 13, 12, 3, generator=gen, requires_grad=True)
    y = torch.rand(1, 13, 12, 3, generator=gen)
    s = ssim(x, y)
    (gx,) = torch.autograd.grad(s, x)
    with torch.no_grad():
        assert float(ssim(x, y)) == float(s)
    monkeypatch.setattr(losses, "SSIM_BACKEND", "torch")
    x2 = x.detach().double().requires_grad_()
    (gx2,) = torch.autograd.grad(ssim(x2, y.double()), x2)
    torch.testing.assert_close(gx.double(), gx2, rtol=1e-4, atol=1e-6 * float(gx2.abs().max()))


def test_fused_bad_input(monkeypatch):
    monkeypatch.setattr(losses, "SSIM_BACKEND", "fused")
    x = torch.rand(8, 8, 3)
    with pytest.raises(ValueError, match="float32 images and odd windows"):
        ssim(x.double(), x.double())
    with pytest.raises(ValueError, match="float32 images and odd windows"):
        ssim(x, x, window=17)
    with pytest.raises(ValueError, match="same shape"):
        ssim(x, torch.rand(8, 7, 3))
    op = torch.ops.irgspp.ssim_fwd
    with pytest.raises(RuntimeError, match="window must be odd"):
        op(x[None], x[None], 4, 1.5, 3)
    with pytest.raises(RuntimeError, match="sigma must be positive"):
        op(x[None], x[None], 11, float("nan"), 3)
    with pytest.raises(RuntimeError, match="nparts"):
        op(x[None], x[None], 11, 1.5, 2)
    monkeypatch.setattr(losses, "SSIM_BACKEND", "cudnn")
    with pytest.raises(ValueError, match="SSIM backend"):
        ssim(x, x)
    # auto: float64 goes to the torch convolutions, float32 to the op
    monkeypatch.setattr(losses, "SSIM_BACKEND", "auto")
    assert ssim(x.double(), x.double()).dtype == torch.float64


@pytest.mark.cuda
@pytest.mark.parametrize("shape", [(2, 40, 33, 3), (1, 800, 800, 3), (3, 17, 250, 1)])
def test_fused_cuda_matches_cpu(shape, monkeypatch):
    if not torch.cuda.is_available():
        pytest.skip("needs a CUDA GPU")
    monkeypatch.setattr(losses, "SSIM_BACKEND", "fused")
    gen = torch.Generator().manual_seed(11)
    x = torch.rand(shape, generator=gen)
    y = (x + 0.1 * torch.randn(shape, generator=gen)).clamp(0, 1)
    res = []
    for dev in ("cpu", "cuda"):
        a = x.to(dev).requires_grad_()
        b = y.to(dev).requires_grad_()
        s = ssim(a, b, per_image=True)
        ga, gb = torch.autograd.grad(s.sum(), (a, b))
        res.append((s.cpu(), ga.cpu(), gb.cpu()))
    (s0, gx0, gy0), (s1, gx1, gy1) = res
    torch.testing.assert_close(s1, s0, rtol=0, atol=1e-6)
    for a, b in ((gx1, gx0), (gy1, gy0)):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6 * float(b.abs().max()))
