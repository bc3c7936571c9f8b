"""HDR image I/O: EXR bit-exactness, RGBE precision, channel layouts, clear errors, atomic writes."""

import os

import numpy as np
import OpenEXR
import pytest
import torch

from irgspp.hdrio import (
    EXR_COMPRESSIONS,
    read_exr,
    read_hdr,
    read_hdr_image,
    write_exr,
    write_hdr,
    write_hdr_image,
)

ASSETS = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "assets", "envmaps")


def _random_hdr(h, w, seed):
    rng = np.random.default_rng(seed)
    # log-uniform magnitudes over 60 decades plus exact zeros, denormals and float32 extremes
    img = (10.0 ** rng.uniform(-30, 30, size=(h, w, 3))).astype(np.float32)
    img[0, 0] = [0.0, np.finfo(np.float32).max, np.finfo(np.float32).tiny]
    img[0, 1] = [np.float32(1e-45), -3.5, np.float32(1.0) + np.finfo(np.float32).eps]
    return img


def _leftovers(directory):
    return [n for n in os.listdir(directory) if n.endswith(".tmp")]


# --------------------------------------------------------------------------- EXR


@pytest.mark.parametrize("compression", EXR_COMPRESSIONS)
def test_exr_roundtrip_bit_exact(tmp_path, compression):
    img = _random_hdr(17, 23, seed=1)
    p = tmp_path / "a.exr"
    write_exr(p, img, compression=compression)
    back = read_exr(p)
    assert back.dtype == np.float32 and back.shape == img.shape and back.flags["C_CONTIGUOUS"]
    np.testing.assert_array_equal(back.view(np.uint32), img.view(np.uint32))
    assert _leftovers(tmp_path) == []


def test_exr_write_accepts_torch_and_channels_are_rgb(tmp_path):
    img = torch.rand(5, 7, 3)
    p = tmp_path / "t.exr"
    write_exr(p, img)
    chans = OpenEXR.File(str(p), separate_channels=True).parts[0].channels
    assert sorted(chans) == ["B", "G", "R"]
    np.testing.assert_array_equal(chans["G"].pixels, img[..., 1].numpy())
    assert chans["R"].pixels.dtype == np.float32


def _write_raw_exr(path, channels):
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    OpenEXR.File(header, channels).write(str(path))


def test_exr_read_half_rgba_y_and_layers(tmp_path):
    rng = np.random.default_rng(2)
    rgb = rng.uniform(0, 100, size=(6, 9, 3)).astype(np.float16)
    alpha = np.ones((6, 9), np.float16)
    _write_raw_exr(tmp_path / "half.exr", {c: rgb[..., k].copy() for k, c in enumerate("RGB")} | {"A": alpha})
    out = read_exr(tmp_path / "half.exr")
    assert out.dtype == np.float32
    np.testing.assert_array_equal(out, rgb.astype(np.float32))  # half -> float is exact

    y = rng.uniform(0, 5, size=(4, 3)).astype(np.float32)
    _write_raw_exr(tmp_path / "y.exr", {"Y": y})
    out = read_exr(tmp_path / "y.exr")
    assert out.shape == (4, 3, 3)
    for k in range(3):
        np.testing.assert_array_equal(out[..., k], y)

    lay = rng.uniform(0, 5, size=(4, 3, 3)).astype(np.float32)
    _write_raw_exr(tmp_path / "layer.exr", {f"diffuse.{c}": lay[..., k].copy() for k, c in enumerate("RGB")})
    np.testing.assert_array_equal(read_exr(tmp_path / "layer.exr"), lay)


def test_exr_unusable_channels_raise(tmp_path):
    z = np.zeros((4, 3), np.float32)
    _write_raw_exr(tmp_path / "zn.exr", {"Z": z, "N": z})
    with pytest.raises(ValueError, match="zn.exr"):
        read_exr(tmp_path / "zn.exr")


def test_exr_truncated_and_foreign_files_raise_valueerror(tmp_path):
    p = tmp_path / "ok.exr"
    write_exr(p, _random_hdr(64, 32, seed=3))
    raw = p.read_bytes()
    cut = tmp_path / "cut.exr"
    cut.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ValueError, match="cut.exr"):
        read_exr(cut)
    txt = tmp_path / "notes.exr"
    txt.write_text("this is not an image\n")
    with pytest.raises(ValueError, match=r"notes\.exr.*OpenEXR"):
        read_exr(txt)


def test_missing_file_raises_filenotfound(tmp_path):
    for fn in (read_exr, read_hdr, read_hdr_image):
        with pytest.raises(FileNotFoundError, match="nope"):
            fn(tmp_path / "nope.exr")


def test_nonfinite_read_raises_unless_allowed(tmp_path):
    img = np.ones((4, 5, 3), np.float32)
    img[1, 2, 0] = np.nan
    img[3, 4, 2] = np.inf
    p = tmp_path / "nan.exr"
    write_exr(p, img, allow_nonfinite=True)
    with pytest.raises(ValueError, match=r"nan\.exr.*2 non-finite"):
        read_exr(p)
    back = read_exr(p, allow_nonfinite=True)
    assert np.isnan(back[1, 2, 0]) and np.isinf(back[3, 4, 2])


def test_failed_write_leaves_nothing_and_keeps_old_file(tmp_path):
    p = tmp_path / "keep.exr"
    good = np.full((3, 3, 3), 2.0, np.float32)
    write_exr(p, good)
    bad = good.copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        write_exr(p, bad)
    with pytest.raises(ValueError, match="compression"):
        write_exr(p, good * 3, compression="dwaa")
    np.testing.assert_array_equal(read_exr(p), good)
    assert sorted(os.listdir(tmp_path)) == ["keep.exr"]


def test_write_validates_shape_and_dtype(tmp_path):
    with pytest.raises(ValueError, match=r"\[H, W, 3\]"):
        write_exr(tmp_path / "x.exr", np.zeros((4, 4), np.float32))
    with pytest.raises(TypeError, match="floating"):
        write_exr(tmp_path / "x.exr", np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(TypeError, match="numpy array or torch tensor"):
        write_hdr(tmp_path / "x.hdr", [[1.0, 2.0, 3.0]])


def test_read_bundled_asset():
    img = read_hdr_image(os.path.join(ASSETS, "studio.exr"))
    assert img.shape == (512, 1024, 3) and img.dtype == np.float32
    assert np.isfinite(img).all() and img.max() > 1.0


# --------------------------------------------------------------------------- Radiance .hdr


def _check_rgbe_precision(back, img):
    # 8 mantissa bits relative to each pixel's largest channel: error <= 2^-8 of it (truncating
    # encoder + centred decoder gives <= half a step, 2^-9, plus float32 rounding).
    m = img.max(axis=-1, keepdims=True)
    err = np.abs(back - img) / m
    assert err.max() <= 2.0**-8, err.max()
    rel = np.abs(back.max(axis=-1) - m[..., 0]) / m[..., 0]
    assert rel.max() < 0.01


@pytest.mark.parametrize("rle", [True, False])
@pytest.mark.parametrize("w", [5, 64, 300])
def test_hdr_roundtrip_within_rgbe_precision(tmp_path, rle, w):
    rng = np.random.default_rng(w)
    img = (10.0 ** rng.uniform(-4, 4, size=(7, w, 3))).astype(np.float32)
    img[2] = img[2, :1]  # a constant row: long runs (> 127 texels for w = 300)
    img[3, : w // 2] = [1.0, 2.0, 3.0]
    p = tmp_path / "a.hdr"
    write_hdr(p, img, rle=rle)
    back = read_hdr(p)
    assert back.shape == img.shape and back.dtype == np.float32
    _check_rgbe_precision(back, img)
    assert _leftovers(tmp_path) == []


def test_hdr_rle_and_flat_decode_identically_and_rle_is_smaller(tmp_path):
    img = np.ones((16, 256, 3), np.float32) * np.linspace(0.1, 10, 256, dtype=np.float32)[None, :, None]
    img[:, :100] = 5.0
    write_hdr(tmp_path / "r.hdr", img, rle=True)
    write_hdr(tmp_path / "f.hdr", img, rle=False)
    np.testing.assert_array_equal(read_hdr(tmp_path / "r.hdr"), read_hdr(tmp_path / "f.hdr"))
    assert os.path.getsize(tmp_path / "r.hdr") < os.path.getsize(tmp_path / "f.hdr")


def test_hdr_negative_stored_as_zero_and_black(tmp_path):
    img = np.array([[[-1.0, 2.0, 0.0], [0.0, 0.0, 0.0]]], np.float32)
    write_hdr(tmp_path / "n.hdr", img)
    back = read_hdr(tmp_path / "n.hdr")
    np.testing.assert_array_equal(back[0, 1], 0.0)
    assert back[0, 0, 0] <= 2.0 * 2.0**-8 and abs(back[0, 0, 1] - 2.0) <= 2.0 * 2.0**-8


def _raw_hdr(resolution, pixels, extra_header=b""):
    return b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n" + extra_header + b"\n" + resolution + b"\n" + bytes(pixels)


def test_hdr_handmade_flat_file_orientation_and_exposure(tmp_path):
    # Pixels written independently of write_hdr: (m + 0.5) * 2^(e - 136).
    px = [128, 64, 0, 129] + [255, 0, 0, 128] + [0, 0, 0, 0] + [200, 200, 200, 130]
    p = tmp_path / "m.hdr"
    p.write_bytes(_raw_hdr(b"-Y 2 +X 2", px, b"EXPOSURE=2.0\n"))
    img = read_hdr(p)
    expect = np.array(
        [[[128.5 / 128, 64.5 / 128, 0.5 / 128], [255.5 / 256, 0.5 / 256, 0.5 / 256]],
         [[0, 0, 0], [200.5 / 64, 200.5 / 64, 200.5 / 64]]],
        np.float32,
    )  # fmt: skip
    np.testing.assert_array_equal(img, expect)
    np.testing.assert_array_equal(read_hdr(p, apply_exposure=True), expect / 2)
    q = tmp_path / "flip.hdr"
    q.write_bytes(_raw_hdr(b"+Y 2 -X 2", px))
    np.testing.assert_array_equal(read_hdr(q), expect[::-1, ::-1])


def test_hdr_handmade_rle_scanline(tmp_path):
    w = 10
    line = [2, 2, 0, w]
    line += [128 + 10, 130]  # R: run of 10 x 130
    line += [5, 1, 2, 3, 4, 5, 128 + 5, 129]  # G: 5 literals then a run of 5
    line += [128 + 10, 0]  # B
    line += [128 + 10, 128]  # E: 2^(128-136)
    p = tmp_path / "rle.hdr"
    p.write_bytes(_raw_hdr(f"-Y 1 +X {w}".encode(), line))
    img = read_hdr(p)
    g = np.array([1, 2, 3, 4, 5, 129, 129, 129, 129, 129], np.float32)
    np.testing.assert_array_equal(img[0, :, 0], np.full(w, 130.5 / 256, np.float32))
    np.testing.assert_array_equal(img[0, :, 1], (g + 0.5) / 256)
    np.testing.assert_array_equal(img[0, :, 2], np.full(w, 0.5 / 256, np.float32))


def test_hdr_bad_files_raise_valueerror(tmp_path):
    img = np.random.default_rng(0).uniform(0, 5, size=(8, 40, 3)).astype(np.float32)
    p = tmp_path / "ok.hdr"
    write_hdr(p, img)
    raw = p.read_bytes()
    (tmp_path / "cut.hdr").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ValueError, match="cut.hdr.*truncated"):
        read_hdr(tmp_path / "cut.hdr")
    (tmp_path / "xyz.hdr").write_bytes(raw.replace(b"32-bit_rle_rgbe", b"32-bit_rle_xyze"))
    with pytest.raises(ValueError, match="xyz.hdr.*FORMAT"):
        read_hdr(tmp_path / "xyz.hdr")
    (tmp_path / "text.hdr").write_text("hello\n")
    with pytest.raises(ValueError, match="text.hdr.*Radiance"):
        read_hdr(tmp_path / "text.hdr")
    (tmp_path / "rot.hdr").write_bytes(raw.replace(b"-Y 8 +X 40", b"+X 40 -Y 8"))
    with pytest.raises(ValueError, match="resolution"):
        read_hdr(tmp_path / "rot.hdr")


def test_dispatch_by_extension(tmp_path):
    img = np.random.default_rng(5).uniform(0.1, 3, size=(4, 9, 3)).astype(np.float32)
    write_hdr_image(tmp_path / "a.exr", img)
    write_hdr_image(tmp_path / "a.HDR", img)
    np.testing.assert_array_equal(read_hdr_image(tmp_path / "a.exr"), img)
    _check_rgbe_precision(read_hdr_image(tmp_path / "a.HDR"), img)
    with pytest.raises(ValueError, match="extension"):
        read_hdr_image(tmp_path / "a.png")
    with pytest.raises(ValueError, match="extension"):
        write_hdr_image(tmp_path / "a.png", img)
