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
