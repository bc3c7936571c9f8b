"""The fused finish of a split-denoised relit frame (csrc/relight_finish, finish(backend="native"))
against finish's torch ops (backend="torch"): the same image, bit for bit on the CPU, to float32
rounding on a GPU; stiff inputs (zero / negative / NaN factors, a very bright pixel, metallic 1)
handled alike."""

from __future__ import annotations

import pytest
import torch

from irgspp._native import has_native
from irgspp.render.relight import GBuffer, finish

pytestmark = pytest.mark.skipif(not has_native("relight_finish_pack"), reason="extension not built")


def _frame(h=37, w=53, seed=0, device="cpu"):
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.rand(*s, generator=g)  # noqa: E731
    mask = r(h, w) > 0.3
    depth = torch.where(mask, 1.0 + r(h, w), torch.zeros(h, w))
    normal = torch.nn.functional.normalize(
        torch.randn(h, w, 3, generator=g) + torch.tensor([0, 0, 2.0]), dim=-1
    )
    alpha = torch.where(mask, 0.5 + 0.5 * r(h, w), torch.zeros(h, w))
    gb = GBuffer(
        position=r(h, w, 3), normal=normal, wo=torch.tensor([0.0, 0.0, 1.0]).expand(h, w, 3).contiguous(),
        albedo=r(h, w, 3), roughness=r(h, w), metallic=r(h, w), depth=depth, alpha=alpha, mask=mask,
    )  # fmt: skip
    direct, indirect = 3.0 * r(h, w, 3), r(h, w, 3)
    dd = direct * r(h, w, 3)
    diffuse = dd + indirect * r(h, w, 3)
    shaded = {
        "direct": direct, "indirect": indirect, "diffuse": diffuse, "direct_diffuse": dd,
        "specular_albedo": r(h, w, 3), "specular_prefiltered": 2.0 * r(h, w, 3),
    }  # fmt: skip
    # Stiff pixels: factors exactly 0, negative, NaN; a sun-bright sample; metallic 1 (no diffuse).
    gb.albedo[3, 4] = 0.0
    shaded["specular_albedo"][5, 6] = torch.tensor([-1.0, 0.0, 0.0])
    shaded["specular_prefiltered"][7, 8, 1] = float("nan")
    shaded["direct"][9, 10] = 1e6
    gb.metallic[11, 12] = 1.0
    mask[3, 4] = mask[5, 6] = mask[7, 8] = mask[9, 10] = mask[11, 12] = True
    depth[3, 4] = depth[5, 6] = depth[7, 8] = depth[9, 10] = depth[11, 12] = 1.5
    alpha[3, 4] = alpha[5, 6] = alpha[7, 8] = alpha[9, 10] = alpha[11, 12] = 1.0
    gb = GBuffer(**{k: v.to(device) for k, v in vars(gb).items()})
    return gb, {k: v.to(device) for k, v in shaded.items()}


def _same(a, b):
    """Bitwise equality with NaN == NaN."""
    return bool(((a == b) | (torch.isnan(a) & torch.isnan(b))).all())


@pytest.mark.parametrize("exposure, background", [(1.0, 0.0), (0.37, (0.2, 0.5, 0.9))])
def test_fused_finish_is_bitwise_the_torch_path_on_cpu(exposure, background):
    gb, shaded = _frame()
    for it in (1, 3):
        opts = {"iterations": it}
        ref = finish(
            gb, shaded, exposure=exposure, background=background, denoise_options=opts, backend="torch"
        )
        got = finish(
            gb, shaded, exposure=exposure, background=background, denoise_options=opts, backend="native"
        )
        for k in ("image", "radiance", "direct", "indirect"):
            assert _same(getattr(got, k), getattr(ref, k)), k
        # a NaN factor leaves its layer unfiltered there (conf is NaN, so not > 0) in both paths
        assert torch.isfinite(got.image[7, 8]).all()
        assert torch.isfinite(got.image[9, 10]).all() and got.image[9, 10].max() > 1e3


def test_fused_finish_defaults_and_background_image():
    gb, shaded = _frame(seed=1)
    bg = torch.rand(37, 53, 3, generator=torch.Generator().manual_seed(2))
    ref = finish(gb, shaded, background=bg, spp=16, backend="torch")
    got = finish(gb, shaded, background=bg, spp=16)  # auto: the native ops on this build
    assert _same(got.image, ref.image)
    assert torch.equal(got.image[~gb.mask], bg[~gb.mask])  # background untouched
    # other modes and the undenoised frame take the torch path under any backend
    for mode in ("plain", "demodulate"):
        assert torch.equal(
            finish(gb, shaded, denoise_mode=mode, backend="native").image,
            finish(gb, shaded, denoise_mode=mode, backend="torch").image,
        )


def test_fused_finish_errors():
    gb, shaded = _frame()
    with pytest.raises(ValueError, match="backend"):
        finish(gb, shaded, backend="cuda")
    bad = dict(shaded)
    del bad["direct_diffuse"]
    with pytest.raises(ValueError, match="direct_diffuse"):
        finish(gb, bad, backend="native")
    with pytest.raises(ValueError, match="background"):
        finish(gb, shaded, background=torch.zeros(2, 2, 3), backend="native")


@pytest.mark.cuda
def test_fused_finish_cuda_matches_cpu_torch_path():
    if not (torch.cuda.is_available() and has_native("relight_finish_pack", "cuda")):
        pytest.skip("needs a CUDA build and GPU")
    gb, shaded = _frame()
    ref = finish(gb, shaded, exposure=0.7, denoise_options={"iterations": 3}, backend="torch")
    gbc, shc = _frame(device="cuda")
    got = finish(gbc, shc, exposure=0.7, denoise_options={"iterations": 3}, backend="native")
    tor = finish(gbc, shc, exposure=0.7, denoise_options={"iterations": 3}, backend="torch")
    fin = torch.isfinite(ref.image)
    for other in (got, tor):
        img = other.image.cpu()
        assert torch.equal(torch.isnan(img), torch.isnan(ref.image))
        # Against the CPU: the denoiser's own CUDA-vs-CPU bound (test_denoise: denoise_layers), which
        # both GPU paths share. Measured on an H100: 19 of 5883 values beyond 1e-5 relative, at
        # most 2.1e-5, identical for both paths (the filter's float32 edge-stopping weights).
        torch.testing.assert_close(img[fin], ref.image[fin], rtol=1e-4, atol=4e-5)
    # The fused ops against the torch ops on the same GPU, after the same filter (the 12 values
    # printed on the H100 differed by at most 2e-7 relative).
    torch.testing.assert_close(got.image.cpu()[fin], tor.image.cpu()[fin], rtol=1e-5, atol=1e-6)
