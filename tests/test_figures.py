"""Run figures: training curves from a log, the comparison grid."""

import json

import numpy as np
import pytest

from irgspp.train.figures import comparison_grid, read_log, training_curves

pytest.importorskip("matplotlib")
iio = pytest.importorskip("imageio.v3")


def _log(path, torn=False):
    recs = []
    for it in range(10, 210, 10):
        recs.append(
            {"stage": 1, "iteration": it, "loss": 1.0 / it, "rgb": 0.5 / it, "splats": 1000 + it, "time": it}
        )
        if it % 50 == 0:
            recs.append({"stage": 1, "iteration": it, "psnr_test_rgb": 20 + it / 50, "time": it})
    recs.append({"stage": 1, "done": True, "seconds": 12.5, "peak_mb": 321.0, "splats": 1200})
    for it in range(10, 60, 10):
        recs.append({"stage": 2, "iteration": it, "loss": 0.1, "pbr": 0.08, "light": 0.0, "time": 200 + it})
    text = "\n".join(json.dumps(r) for r in recs) + "\n"
    if torn:
        text += '{"stage": 2, "iter'  # an interrupted write
    path.write_text(text)
    return recs


def test_read_log_skips_a_torn_line(tmp_path):
    recs = _log(tmp_path / "log.jsonl", torn=True)
    assert read_log(str(tmp_path / "log.jsonl")) == recs


def test_training_curves_png(tmp_path):
    _log(tmp_path / "log.jsonl", torn=True)
    out = training_curves(str(tmp_path / "log.jsonl"), str(tmp_path / "fig" / "training.png"))
    img = iio.imread(out)
    assert img.ndim == 3 and img.shape[0] > 300 and img.shape[1] > 600
    assert not (tmp_path / "fig" / "training.png.tmp.png").exists()
    (tmp_path / "empty.jsonl").write_text('{"stage": 1, "done": true}\n')
    with pytest.raises(ValueError, match="no iteration records"):
        training_curves(str(tmp_path / "empty.jsonl"), str(tmp_path / "x.png"))


def test_comparison_grid_png(tmp_path):
    rng = np.random.default_rng(0)
    rows = [
        [
            {"title": "photo", "image": rng.random((20, 30, 3))},
            {"title": "err", "image": rng.random((20, 30)), "cmap": "magma", "vmax": 0.5},
        ],
        [{"title": "hdr", "image": 3 * rng.random((20, 30, 3))}],  # clipped to [0, 1], shorter row
    ]
    img = iio.imread(comparison_grid(rows, str(tmp_path / "grid.png"), title="t"))
    assert img.shape[1] > img.shape[0] * 0.8 and img[..., :3].std() > 10
    with pytest.raises(ValueError, match="no panels"):
        comparison_grid([], str(tmp_path / "none.png"))


def test_panels_are_box_downsampled():
    import torch

    from irgspp.train.evaluation import PANEL_MAX_SIDE, _panel, _shrink

    img = torch.rand(
        3 * PANEL_MAX_SIDE + 7, 2 * PANEL_MAX_SIDE, 3, generator=torch.Generator().manual_seed(0)
    )
    out = _shrink(img)
    assert out.shape == (
        (3 * PANEL_MAX_SIDE + 4) // 4,
        2 * PANEL_MAX_SIDE // 4,
        3,
    )  # factor 4, 3 rows cropped
    np.testing.assert_allclose(out[0, 0], img[:4, :4].reshape(-1, 3).mean(0).numpy(), rtol=1e-5)
    small = torch.rand(50, 30)
    np.testing.assert_array_equal(_shrink(small), small.numpy())  # no change below the limit
    assert _panel("x", 2 * img)["image"].max() <= 1.0  # clamped before averaging
