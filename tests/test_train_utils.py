"""Losses and checkpoints of the training pipeline."""

import os

import pytest
import torch

from irgspp.train.checkpoint import (
    CheckpointError,
    checkpoint_path,
    latest_checkpoint,
    load_checkpoint,
    save_checkpoint,
)
from irgspp.train.losses import (
    edge_aware_smoothness,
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
