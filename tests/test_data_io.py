"""PNG / sRGB / depth / normal codecs of irgspp.data.imageio."""

import numpy as np
import pytest

from irgspp.data import imageio as dio


def test_srgb_roundtrip_and_reference_points():
    x = np.linspace(0, 1, 1001, dtype=np.float32)
    np.testing.assert_allclose(dio.srgb_to_linear(dio.linear_to_srgb(x)), x, atol=2e-6)
    assert dio.linear_to_srgb(np.float32(0.0031308)) == pytest.approx(0.04045, abs=1e-6)
    assert dio.srgb_to_linear(np.float32(0.5)) == pytest.approx(0.21404, abs=1e-5)


def test_rgba_png_roundtrip(tmp_path):
    rng = np.random.default_rng(0)
    rgb = rng.random((7, 9, 3)).astype(np.float32)
    alpha = rng.random((7, 9)).astype(np.float32)
    dio.write_rgba(tmp_path / "a.png", rgb, alpha)
    r2, a2 = dio.read_rgba(tmp_path / "a.png")
    np.testing.assert_allclose(a2, alpha, atol=0.5 / 255 + 1e-7)
    # 8-bit sRGB quantisation: error below half a step in the encoded domain
    np.testing.assert_allclose(dio.linear_to_srgb(r2), dio.linear_to_srgb(rgb), atol=0.5 / 255 + 1e-6)
    dio.write_rgba(tmp_path / "b.png", rgb)
    _, a3 = dio.read_rgba(tmp_path / "b.png")
    assert (a3 == 1).all()
    r4, _ = dio.read_rgba(tmp_path / "b.png", srgb=False)
    np.testing.assert_allclose(r4, dio.linear_to_srgb(rgb), atol=0.5 / 255 + 1e-6)
    assert not list(tmp_path.glob(".tmp_*")), "temporary files left behind"


def test_depth16_and_normals(tmp_path):
    d = np.array([[0.5, 3.25], [14.0, 0.0]])
    valid = np.array([[True, True], [True, False]])
    dio.write_png(tmp_path / "d.png", dio.encode_depth16(d, valid), bits=16)
    d2, v2 = dio.decode_depth16(dio.read_png(tmp_path / "d.png"))
    np.testing.assert_array_equal(v2, valid)
    np.testing.assert_allclose(d2[valid], d[valid], atol=0.5 * 15 / 65535 + 1e-6)
    with pytest.raises(ValueError, match="cannot be stored in NeRO's uint16"):
        dio.encode_depth16(np.array([[14.6]]), np.array([[True]]))
    n = np.array([[[0.0, 0.0, 1.0], [0.6, -0.8, 0.0]]])
    np.testing.assert_allclose(dio.decode_normal(dio.encode_normal(n)), n, atol=1e-6)
    assert (dio.decode_normal(np.full((1, 1, 3), 0.5)) == 0).all()


def test_read_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="image file not found"):
        dio.read_png(tmp_path / "none.png")
    (tmp_path / "bad.png").write_bytes(b"hello")
    with pytest.raises(ValueError, match="bad.png: could not decode image"):
        dio.read_png(tmp_path / "bad.png")
    with pytest.raises(ValueError, match="16-bit PNGs are written for grey"):
        dio.write_png(tmp_path / "x.png", np.zeros((2, 2, 3)), bits=16)
    with pytest.raises(ValueError, match="NaN or Inf"):
        dio.write_png(tmp_path / "x.png", np.full((2, 2), np.nan))


@pytest.mark.parametrize("mode", ["RGBA", "RGB", "LA", "L", "RGB16"])
def test_srgb_table_lookup_equals_decoding_every_pixel(tmp_path, mode):
    """read_rgba decodes integer codes through a table: the same floats, bit for bit, as
    srgb_to_linear over the whole image (every 8-bit code present; 16-bit grey too)."""
    import imageio.v3 as iio

    rng = np.random.default_rng(1)
    if mode == "RGB16":
        raw = rng.integers(0, 65536, (64, 40), dtype=np.uint16)
        raw.flat[: 65536 // 64] = np.arange(0, 65536, 64, dtype=np.uint16)
        chans = 1
    else:
        chans = {"RGBA": 4, "RGB": 3, "LA": 2, "L": 1}[mode]
        raw = rng.integers(0, 256, (32, 24, chans), dtype=np.uint8)
        raw.reshape(-1, chans)[:256, 0] = np.arange(256, dtype=np.uint8)
        if chans == 1:
            raw = raw[..., 0]
    iio.imwrite(tmp_path / "x.png", raw, extension=".png")
    rgb, alpha = dio.read_rgba(tmp_path / "x.png")
    f = dio.read_png(tmp_path / "x.png")
    f = f[..., None] if f.ndim == 2 else f
    colour = f[..., :1] if f.shape[2] in (1, 2) else f[..., :3]
    want = np.repeat(dio.srgb_to_linear(colour), 3 // colour.shape[2], axis=2)
    assert rgb.dtype == np.float32 and np.array_equal(rgb, want)
    want_a = f[..., -1] if f.shape[2] in (2, 4) else np.ones(f.shape[:2], np.float32)
    assert np.array_equal(alpha, want_a)
    lin, _ = dio.read_rgba(tmp_path / "x.png", srgb=False)
    assert np.array_equal(lin, np.repeat(colour, 3 // colour.shape[2], axis=2))
