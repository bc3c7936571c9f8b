"""Losses and checkpoints of the training pipeline."""

import os

import pytest
import torch

from irgspp.train.checkpoint import (
    CheckpointError,
    checkpoint_path,
    latest_checkpoint,
    load_checkpoint,
    resolve_checkpoint,
    save_checkpoint,
)
from irgspp.train.losses import (
    SSIM_C1,
    SSIM_C2,
    _ssim_window,
    edge_aware_smoothness,
    edge_aware_smoothness_terms,
    env_scale_loss,
    masked_l1,
    reconstruction_loss,
    ssim,
    white_balance_light_loss,
)


def test_ssim_identity_and_against_skimage():
    skm = pytest.importorskip("skimage.metrics")
    g = torch.Generator().manual_seed(0)
    x = torch.rand(48, 40, 3, generator=g, dtype=torch.float64)
    y = (x + 0.1 * torch.randn(48, 40, 3, generator=g, dtype=torch.float64)).clamp(0, 1)
    assert ssim(x, x).item() == pytest.approx(1.0, abs=1e-12)
    ref = skm.structural_similarity(
        x.numpy(),
        y.numpy(),
        channel_axis=2,
        data_range=1.0,
        gaussian_weights=True,
        sigma=1.5,
        use_sample_covariance=False,
    )
    # skimage crops the 5-pixel border where the window is incomplete; we zero-pad like 3DGS.
    # Interior agreement is exact; the border changes the mean by a few 1e-2 at most here.
    assert ssim(x, y).item() == pytest.approx(ref, abs=0.03)


def _ssim_formula(x, y, window=11, sigma=1.5):
    """SSIM through autograd: the formula with five depthwise convolutions (the old ssim)."""
    c = x.shape[-1]
    w = _ssim_window(window, sigma, c, x.dtype, str(x.device))
    xc, yc = x.permute(0, 3, 1, 2), y.permute(0, 3, 1, 2)

    def filt(t):
        return torch.nn.functional.conv2d(t, w, padding=window // 2, groups=c)

    mx, my = filt(xc), filt(yc)
    sxx, syy, sxy = filt(xc * xc) - mx * mx, filt(yc * yc) - my * my, filt(xc * yc) - mx * my
    num = (2 * mx * my + SSIM_C1) * (2 * sxy + SSIM_C2)
    return (num / ((mx * mx + my * my + SSIM_C1) * (sxx + syy + SSIM_C2))).mean()


def test_ssim_closed_form_backward(monkeypatch):
    import irgspp.train.losses as losses

    monkeypatch.setattr(losses, "SSIM_BACKEND", "torch")  # the fused op: tests/test_ssim_fused.py
    g = torch.Generator().manual_seed(3)
    x = torch.rand(1, 9, 8, 2, generator=g, dtype=torch.float64, requires_grad=True)
    y = torch.rand(1, 9, 8, 2, generator=g, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(ssim, (x, y))
    assert torch.autograd.gradcheck(lambda x: ssim(x, y.detach()), (x,))  # the photo needs none
    x = torch.rand(2, 33, 40, 3, generator=g, requires_grad=True)
    y = torch.rand(2, 33, 40, 3, generator=g, requires_grad=True)
    got, ref = ssim(x, y), _ssim_formula(x, y)
    torch.testing.assert_close(got, ref, rtol=1e-6, atol=0)  # one convolution of 5C channels vs five
    for a, b in zip(torch.autograd.grad(got, (x, y)), torch.autograd.grad(ref, (x, y)), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5 * float(b.abs().max()))


def test_per_image_losses_equal_separate_calls():
    g = torch.Generator().manual_seed(5)
    x = torch.rand(2, 21, 17, 3, generator=g, requires_grad=True)
    gt = torch.rand(21, 17, 3, generator=g)
    got = reconstruction_loss(x, gt, per_image=True)
    ref = torch.stack([reconstruction_loss(x[i], gt) for i in range(2)])
    torch.testing.assert_close(got, ref, rtol=1e-6, atol=0)
    w = torch.tensor([0.7, 1.3])
    ga = torch.autograd.grad((got * w).sum(), x)[0]
    gb = torch.autograd.grad((ref * w).sum(), x)[0]
    torch.testing.assert_close(ga, gb, rtol=1e-5, atol=1e-7)
    # fp64 gradcheck of the per-image SSIM with one photo broadcast against two renders
    x64 = torch.rand(2, 7, 6, 2, generator=g, dtype=torch.float64, requires_grad=True)
    y64 = torch.rand(7, 6, 2, generator=g, dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda a: ssim(a, y64, per_image=True), (x64,))


def test_smoothness_terms_equal_the_per_map_loss():
    g = torch.Generator().manual_seed(4)
    val = torch.rand(20, 24, 5, generator=g)
    img = torch.rand(20, 24, 3, generator=g)
    for mask in (torch.rand(20, 24, generator=g) > 0.3, None, torch.zeros(20, 24, dtype=torch.bool)):
        got = edge_aware_smoothness_terms(val, (3, 1, 1), img, mask, gamma=2.0)
        ref = [edge_aware_smoothness(v, img, mask, gamma=2.0) for v in val.split((3, 1, 1), dim=-1)]
        torch.testing.assert_close(got, torch.stack(ref), rtol=1e-6, atol=0)  # sums in another order
    with pytest.raises(ValueError, match="groups"):
        edge_aware_smoothness_terms(val, (3, 1), img)


def test_reconstruction_and_masked_l1():
    a, b = torch.zeros(8, 8, 3), torch.ones(8, 8, 3)
    assert reconstruction_loss(a, b, dssim_weight=0).item() == 1.0
    m = torch.zeros(8, 8, dtype=torch.bool)
    assert masked_l1(a, b, m).item() == 0.0  # empty mask -> 0, not NaN
    m[2, 3] = True
    assert masked_l1(a, b, m).item() == 1.0


def test_light_prior_zero_for_grey():
    grey = torch.rand(8, 16, 1).expand(8, 16, 3)
    assert white_balance_light_loss(grey).item() < 1e-7  # float32 rounding of the channel mean
    tinted = grey * torch.tensor([1.0, 0.5, 0.5])
    assert white_balance_light_loss(tinted).item() > 0


def test_env_scale_loss_pins_the_level_not_the_shape():
    """stage1.lambda_env_scale's term: zero for a constant map at the anchor and for any map whose
    solid-angle-weighted mean radiance is exp(anchor) (shape and directional colour free); scaling
    the light by s costs log(s)² per channel; a change of shape at fixed level has no gradient
    along it; very bright texels stay finite; bad shapes raise."""
    H, W = 16, 32
    anchor = torch.tensor([0.2, -0.1, 0.4], dtype=torch.float64)
    flat = anchor.expand(H, W, 3).clone()
    assert env_scale_loss(flat, anchor).item() == pytest.approx(0.0, abs=1e-20)
    g = torch.Generator().manual_seed(3)
    w = torch.sin((torch.arange(H, dtype=torch.float64) + 0.5) * torch.pi / H)[:, None, None]
    lin = torch.rand(H, W, 3, generator=g, dtype=torch.float64) * 5 + 0.01
    lin *= torch.exp(anchor) / ((lin * w).sum(dim=(0, 1)) / (w.sum() * W))  # mean radiance exp(anchor)
    shaped = torch.log(lin)
    assert env_scale_loss(shaped, anchor).item() == pytest.approx(0.0, abs=1e-20)
    s = torch.tensor([2.0, 0.5, 1.0], dtype=torch.float64)
    expect = float((torch.log(s) ** 2).sum())
    assert env_scale_loss(shaped + torch.log(s), anchor).item() == pytest.approx(expect, rel=1e-10)
    raw = (shaped + torch.log(s)).requires_grad_(True)
    (grad,) = torch.autograd.grad(env_scale_loss(raw, anchor), raw)
    # Moving radiance between texels at a fixed mean (d lin ⟂ w) changes nothing to first order.
    d_lin = torch.randn(H, W, 3, generator=g, dtype=torch.float64)
    d_lin -= w * (d_lin * w).sum(dim=(0, 1)) / (w**2).sum(dim=(0, 1)) / W
    d_raw = d_lin / torch.exp(raw.detach())
    assert abs(float((grad * d_raw).sum())) < 1e-10 * float(grad.abs().sum()) * float(d_raw.abs().max())
    assert torch.isfinite(env_scale_loss(flat + 200.0, anchor))
    for bad_raw, bad_anchor in ((torch.zeros(H, W), anchor), (flat, torch.zeros(2))):
        with pytest.raises(ValueError):
            env_scale_loss(bad_raw, bad_anchor)


def test_edge_aware_smoothness_weights_edges_down():
    value = torch.zeros(16, 16, 1)
    value[:, 8:] = 1.0  # a step in the material map
    flat = torch.zeros(16, 16, 3)
    edge = flat.clone()
    edge[:, 8:] = 1.0  # the photo has the same edge
    assert (
        edge_aware_smoothness(value, edge, gamma=10).item() < 1e-3 * edge_aware_smoothness(value, flat).item()
    )
    mask = torch.zeros(16, 16, dtype=torch.bool)
    assert edge_aware_smoothness(value, flat, mask).item() == 0.0


def test_checkpoint_round_trip_and_errors(tmp_path):
    p = checkpoint_path(str(tmp_path), "stage1", 500)
    save_checkpoint(p, stage="stage1", iteration=500, config={"a": 1}, state={"means": torch.randn(4, 3)})
    save_checkpoint(
        checkpoint_path(str(tmp_path), "stage1", 1500), stage="stage1", iteration=1500, config={}, state={}
    )
    assert latest_checkpoint(str(tmp_path), "stage1").endswith("stage1_001500.pt")
    # A folder resolves to the latest checkpoint of the first stage that has one; a file as given.
    assert resolve_checkpoint(str(tmp_path)).endswith("stage1_001500.pt")
    assert resolve_checkpoint(p) == p
    save_checkpoint(
        checkpoint_path(str(tmp_path), "stage2", 20), stage="stage2", iteration=20, config={}, state={}
    )
    assert resolve_checkpoint(str(tmp_path)).endswith("stage2_000020.pt")
    assert resolve_checkpoint(str(tmp_path), ("stage1", "stage2")).endswith("stage1_001500.pt")
    with pytest.raises(FileNotFoundError, match="no stage3_"):
        resolve_checkpoint(str(tmp_path), ("stage3",))
    ck = load_checkpoint(p, stage="stage1")
    assert ck["iteration"] == 500 and ck["state"]["means"].shape == (4, 3)
    assert not [f for f in os.listdir(tmp_path) if f.startswith(".ckpt-")]  # no temp files left
    with pytest.raises(CheckpointError, match="stage2"):
        load_checkpoint(p, stage="stage2")
    with pytest.raises(FileNotFoundError):
        load_checkpoint(str(tmp_path / "none.pt"))
    bad = tmp_path / "nan.pt"
    save_checkpoint(
        str(bad), stage="stage1", iteration=1, config={}, state={"x": torch.tensor([1.0, float("nan")])}
    )
    with pytest.raises(CheckpointError, match="non-finite"):
        load_checkpoint(str(bad))
    trunc = tmp_path / "trunc.pt"
    trunc.write_bytes(open(p, "rb").read()[:100])
    with pytest.raises(CheckpointError, match="not a readable"):
        load_checkpoint(str(trunc))
    foreign = tmp_path / "foreign.pt"
    torch.save({"model": 1}, foreign)
    with pytest.raises(CheckpointError, match="not an irgspp"):
        load_checkpoint(str(foreign))


def test_separable_gaussian_filter_equals_the_2d_window():
    import torch.nn.functional as F

    from irgspp.train.losses import _gauss_filter, _ssim_window

    t = torch.rand(2, 6, 23, 19, generator=torch.Generator().manual_seed(7))
    w = _ssim_window(11, 1.5, 15, torch.float32, "cpu")
    ref = F.conv2d(t, w[:6], padding=5, groups=6)  # the GPU path's single convolution
    torch.testing.assert_close(_gauss_filter(t, w, 5, 1.5), ref, rtol=1e-5, atol=1e-6)
    assert torch.equal(_gauss_filter(t, w, 5, 1.5, mode="2d"), ref)
    torch.testing.assert_close(_gauss_filter(t, w, 5, 1.5, mode="separable"), ref, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="SSIM filter mode"):
        _gauss_filter(t, w, 5, 1.5, mode="fft")


@pytest.mark.cuda
@pytest.mark.parametrize("mode", ["auto", "separable"])
def test_ssim_cuda_matches_cpu(mode, monkeypatch):
    if not torch.cuda.is_available():
        pytest.skip("needs a CUDA GPU")
    import irgspp.train.losses as losses

    monkeypatch.setattr(losses, "SSIM_FILTER", mode)
    monkeypatch.setattr(losses, "SSIM_BACKEND", "torch")  # the fused op: tests/test_ssim_fused.py
    g = torch.Generator().manual_seed(8)
    x = torch.rand(2, 40, 33, 3, generator=g, requires_grad=True)
    y = torch.rand(40, 33, 3, generator=g)
    a = ssim(x, y, per_image=True)
    (ga,) = torch.autograd.grad(a.sum(), x)
    xc = x.detach().cuda().requires_grad_()
    b = ssim(xc, y.cuda(), per_image=True)
    (gb,) = torch.autograd.grad(b.sum(), xc)
    torch.testing.assert_close(b.cpu(), a.detach(), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(gb.cpu(), ga, rtol=1e-4, atol=1e-6)


def test_mean_light_prior_leaves_directional_colour_free():
    import math

    h, w = 16, 32
    # a blue sky over a warm floor whose solid-angle-weighted mean colour is grey
    sky = torch.tensor([0.5, 0.75, 1.0])
    floor = torch.tensor([1.0, 0.75, 0.5])
    env = torch.empty(h, w, 3)
    env[: h // 2] = sky
    env[h // 2 :] = floor
    assert white_balance_light_loss(env, "texel").item() > 0.1  # the per-texel prior greys it out
    assert white_balance_light_loss(env, "mean").item() < 1e-6
    # a global cast is penalised, weighted by solid angle: the same tint on the polar rows
    # counts less than on the equator rows
    tint = torch.tensor([0.2, 0.0, -0.2])
    theta = (torch.arange(h) + 0.5) * math.pi / h
    polar, equator = env.clone(), env.clone()
    polar[0] += tint
    equator[h // 2] += tint
    lp, le = white_balance_light_loss(polar, "mean").item(), white_balance_light_loss(equator, "mean").item()
    assert 0 < lp < le
    assert lp / le == pytest.approx(math.sin(theta[0]) / math.sin(theta[h // 2]), rel=1e-4)
    env.requires_grad_(True)
    white_balance_light_loss(env + tint, "mean").backward()
    assert torch.isfinite(env.grad).all() and float(env.grad.abs().sum()) > 0
    with pytest.raises(ValueError, match="mode"):
        white_balance_light_loss(env, "median")
