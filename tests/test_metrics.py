"""Metrics against scikit-image on random images, and closed-form cases."""

import math

import numpy as np
import pytest
import torch
from skimage.metrics import peak_signal_noise_ratio, structural_similarity

from irgspp import metrics as M
from irgspp.envmap import EnvMap


def _pair(seed, h=40, w=52, c=3, noise=0.1):
    g = torch.Generator().manual_seed(seed)
    gt = torch.rand(h, w, c, generator=g, dtype=torch.float64)
    pred = (gt + noise * torch.randn(h, w, c, generator=g, dtype=torch.float64)).clamp(0, 1)
    return pred, gt


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_psnr_matches_skimage(seed):
    pred, gt = _pair(seed)
    ref = peak_signal_noise_ratio(gt.numpy(), pred.numpy(), data_range=1.0)
    assert float(M.psnr(pred, gt)) == pytest.approx(ref, abs=1e-9)


def test_psnr_per_channel_is_irgs_definition():
    pred, gt = _pair(3)
    pred[..., 0] = (gt[..., 0] + 0.3).clamp(0, 1)  # one channel much worse
    per = [10 * math.log10(1 / float(((pred[..., k] - gt[..., k]) ** 2).mean())) for k in range(3)]
    assert float(M.psnr_per_channel(pred, gt)) == pytest.approx(np.mean(per), abs=1e-9)
    assert float(M.psnr_per_channel(pred, gt)) > float(M.psnr(pred, gt))  # Jensen
    # batch: mean of per-image values
    b = torch.stack([pred, gt])
    g = torch.stack([gt, gt])
    v = float(M.psnr_per_channel(b, g))
    assert v == pytest.approx((np.mean(per) + 10 * math.log10(1 / M.MSE_FLOOR)) / 2, rel=1e-9)


def test_psnr_mask():
    pred, gt = _pair(4)
    mask = torch.zeros(gt.shape[:2], dtype=torch.bool)
    mask[5:20, 10:30] = True
    ref = peak_signal_noise_ratio(gt[mask].numpy(), pred[mask].numpy(), data_range=1.0)
    assert float(M.psnr(pred, gt, mask)) == pytest.approx(ref, abs=1e-9)
    with pytest.raises(ValueError, match="mask selects no pixels"):
        M.psnr(pred, gt, torch.zeros_like(mask))
    with pytest.raises(ValueError, match=r"mask must have shape \[40, 52\]"):
        M.psnr(pred, gt, mask[:3])


@pytest.mark.parametrize("seed", [0, 1])
def test_ssim_matches_skimage(seed):
    pred, gt = _pair(seed, noise=0.2)
    ref = structural_similarity(
        gt.numpy(),
        pred.numpy(),
        gaussian_weights=True,
        sigma=1.5,
        use_sample_covariance=False,
        data_range=1.0,
        channel_axis=-1,
    )
    assert float(M.ssim(pred, gt)) == pytest.approx(ref, abs=1e-7)
    assert float(M.ssim(gt, gt)) == pytest.approx(1.0, abs=1e-9)
    # float32 input agrees to float32 precision
    assert float(M.ssim(pred.float(), gt.float())) == pytest.approx(ref, abs=1e-4)


def test_ssim_zero_border_is_3dgs_style():
    pred, gt = _pair(5, noise=0.2)
    z = float(M.ssim(pred, gt, border="zero"))
    v = float(M.ssim(pred, gt))
    assert z != pytest.approx(v, abs=1e-4) and 0 < z < 1
    with pytest.raises(ValueError, match="border must be"):
        M.ssim(pred, gt, border="reflect")
    with pytest.raises(ValueError, match="needs H, W >= 11"):
        M.ssim(pred[:8], gt[:8])


def test_lpips_skips_clearly():
    ok, why = M.lpips_available()
    pred, gt = _pair(0)
    if not ok:
        assert "LPIPS skipped" in why
        with pytest.raises(M.LPIPSUnavailable, match="skipped"):
            M.lpips(pred.float(), gt.float())
    else:  # pragma: no cover - only where weights are installed
        assert float(M.lpips(gt.float(), gt.float())) == pytest.approx(0.0, abs=1e-6)


def test_normal_error():
    g = torch.Generator().manual_seed(0)
    n = torch.nn.functional.normalize(torch.randn(8, 9, 3, generator=g, dtype=torch.float64), dim=-1)
    # rotate every normal by exactly 10 degrees about a perpendicular axis
    a = torch.nn.functional.normalize(
        torch.linalg.cross(n, torch.randn(8, 9, 3, generator=g, dtype=torch.float64)), dim=-1
    )
    t = math.radians(10)
    p = n * math.cos(t) + torch.linalg.cross(a, n) * math.sin(t)
    assert float(M.normal_angular_error(p * 3.0, n)) == pytest.approx(10.0, abs=1e-6)
    mask = torch.zeros(8, 9, dtype=torch.bool)
    mask[:4] = True
    p2 = p.clone()
    p2[4:] = 0  # background: no prediction
    assert float(M.normal_angular_error(p2, n, mask)) == pytest.approx(10.0, abs=1e-6)
    assert float(M.normal_angular_error(p2, n)) == pytest.approx((10 + 90) / 2, abs=1e-6)


def test_albedo_alignment():
    g = torch.Generator().manual_seed(1)
    gt = torch.rand(10, 12, 3, generator=g) * 0.8 + 0.1
    s = torch.tensor([0.5, 2.0, 1.25])
    pred = gt / s
    mask = torch.ones(10, 12, dtype=torch.bool)
    mask[0] = False
    pred[0] = 0.0  # background must not matter
    out, scale = M.align_albedo(pred, gt, mask)
    assert torch.allclose(scale, s, rtol=1e-5)
    assert torch.allclose(out[mask], gt[mask], atol=1e-5)
    single = M.albedo_scale(pred, gt, mask, per_channel=False)
    assert single.shape == (1,) and float(single) == pytest.approx(1.25, rel=1e-5)
    # median: robust to a few outliers
    pred2 = pred.clone()
    pred2[1, :3] = 1e-3
    assert torch.allclose(M.albedo_scale(pred2, gt, mask), s, rtol=1e-5)


def test_normal_sh2_explained():
    """An irradiance-like (order-2 SH) function of the normal is explained fully, noise not at all,
    a mix by its share of the variance; a view-independent axis and a mask are respected."""
    g = torch.Generator().manual_seed(3)
    n = torch.nn.functional.normalize(torch.randn(4000, 3, generator=g, dtype=torch.float64), dim=-1)
    x, y, z = n.unbind(-1)
    shading = 0.4 + 0.3 * z + 0.2 * x * y - 0.1 * (x * x - y * y)  # in the span
    noise = torch.randn(4000, generator=g, dtype=torch.float64)
    cubic = x**3 - 0.6 * x  # order 3: orthogonal to the span on the sphere (up to sampling)
    v = torch.stack([shading, noise * shading.std(), shading + noise * shading.std(), cubic], -1)
    r2 = M.normal_sh2_explained(v, n * 2.5)  # normals are normalised
    assert r2.dtype == torch.float64 and r2.shape == (4,)
    assert float(r2[0]) == pytest.approx(1.0, abs=1e-9)
    assert float(r2[1]) < 0.01
    assert float(r2[2]) == pytest.approx(0.5, abs=0.03)
    assert float(r2[3]) < 0.02
    # mask: entries outside never enter the fit (garbage there changes nothing)
    mask = torch.rand(4000, generator=g) > 0.3
    v2 = v.clone()
    v2[~mask] = 1e6
    assert torch.allclose(M.normal_sh2_explained(v2, n, mask), M.normal_sh2_explained(v[mask], n[mask]))
    # constant channel: 0, not NaN; image-shaped input and float32 out
    img = torch.ones(20, 30, 2)
    img[..., 1] = torch.rand(20, 30, generator=g)
    nimg = torch.nn.functional.normalize(torch.randn(20, 30, 3, generator=g), dim=-1)
    out = M.normal_sh2_explained(img, nimg)
    assert out.dtype == torch.float32 and float(out[0]) == 0.0 and 0.0 <= float(out[1]) < 0.2
    with pytest.raises(ValueError, match="leading dims"):
        M.normal_sh2_explained(torch.ones(5, 2), torch.ones(6, 3))
    bad = v.clone()
    bad[5, 0] = float("nan")
    with pytest.raises(ValueError, match="finite"):
        M.normal_sh2_explained(bad, n)
    with pytest.raises(ValueError, match="at least 10"):
        M.normal_sh2_explained(torch.ones(5, 1), torch.ones(5, 3))


def test_envmap_metrics():
    g = torch.Generator().manual_seed(2)
    gt = torch.rand(32, 64, 3, generator=g) * 2
    up = EnvMap(gt.repeat_interleave(2, 0).repeat_interleave(2, 1))  # same radiance at 64 x 128
    assert float(M.envmap_psnr(up, gt, tonemap="none")) > 100  # resampled back exactly
    assert float(M.envmap_ssim(up, EnvMap(gt))) == pytest.approx(1.0, abs=1e-6)
    noisy = (gt + 0.05 * torch.randn(32, 64, 3, generator=g)).clamp_min(0)
    v = float(M.envmap_psnr(noisy, gt, tonemap="none"))
    assert v == pytest.approx(float(M.psnr(noisy, gt)), abs=1e-6)
    assert 10 < float(M.envmap_psnr(noisy, gt)) < 60
    with pytest.raises(ValueError, match="tonemap must be"):
        M.envmap_psnr(noisy, gt, tonemap="aces")


def test_input_validation():
    a = torch.rand(4, 4, 3)
    with pytest.raises(ValueError, match="same shape"):
        M.psnr(a, torch.rand(4, 5, 3))
    with pytest.raises(TypeError, match="floating point"):
        M.psnr(a, (a * 255).to(torch.uint8))
    with pytest.raises(TypeError, match="torch.Tensor"):
        M.psnr(a.numpy(), a)
