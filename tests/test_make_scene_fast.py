"""scripts/make_scene_fast.py: scenes rendered by irgspp's own renderer from a make_scene.py scene's
GT (tiny), loaded back by the loader train.py uses; its helpers in irgspp.data.gt_render."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest
import torch

from irgspp.data import load_scene
from irgspp.data.gt_mesh import load_gt_mesh
from irgspp.data.gt_render import footprint_maps, straight_alpha
from irgspp.numerics import linear_to_srgb
from irgspp.render import GBuffer

ROOT = Path(__file__).resolve().parent.parent
TINY = ROOT / "assets" / "scenes" / "tiny"
needs_tiny = pytest.mark.skipif(not (TINY / "gt.json").is_file(), reason="tiny scene not present")


def _script():
    spec = importlib.util.spec_from_file_location("make_scene_fast", ROOT / "scripts" / "make_scene_fast.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _fg_psnr(rgb_a, a_a, rgb_b, a_b, mask) -> float:
    """sRGB PSNR over ``mask`` of two straight-alpha images composited on white."""
    on = lambda rgb, a: linear_to_srgb(rgb * a[..., None] + (1 - a[..., None]))  # noqa: E731
    mse = ((on(rgb_a, a_a) - on(rgb_b, a_b)) ** 2)[mask].mean()
    return float(-10 * torch.log10(mse))


# ---------------------------------------------------------------------------------------- helpers


def _gbuffer(alpha: torch.Tensor, albedo: torch.Tensor, normal: torch.Tensor) -> GBuffer:
    h, w = alpha.shape
    z3, z1 = torch.zeros(h, w, 3), torch.zeros(h, w)
    return GBuffer(
        position=z3,
        normal=normal,
        wo=z3 + torch.tensor([0.0, 0, 1]),
        albedo=albedo,
        roughness=alpha * 0.5,
        metallic=z1,
        depth=alpha * 2.0,
        alpha=alpha,
        mask=alpha > 0,
    )


def test_footprint_maps_and_straight_alpha():
    # one 2x2 pixel of which two sub-pixels hit: coverage 1/2, maps = mean over the hits
    alpha = torch.tensor([[1.0, 0.0], [1.0, 0.0]])
    albedo = torch.zeros(2, 2, 3)
    albedo[0, 0] = torch.tensor([0.2, 0.4, 0.6])
    albedo[1, 0] = torch.tensor([0.4, 0.6, 0.8])
    normal = torch.zeros(2, 2, 3)
    normal[0, 0] = torch.tensor([1.0, 0, 0])
    normal[1, 0] = torch.tensor([0.0, 1, 0])
    m = footprint_maps(_gbuffer(alpha, albedo, normal), 2)
    torch.testing.assert_close(m["coverage"], torch.tensor([[0.5]]))
    torch.testing.assert_close(m["albedo"][0, 0], torch.tensor([0.3, 0.5, 0.7]))
    torch.testing.assert_close(m["roughness"], torch.tensor([[0.5]]))
    torch.testing.assert_close(m["depth"], torch.tensor([[2.0]]))
    torch.testing.assert_close(m["normal"][0, 0], torch.tensor([1.0, 1.0, 0]) / 2**0.5)
    empty = footprint_maps(_gbuffer(torch.zeros(2, 2), albedo, normal), 2)
    assert float(empty["normal"].abs().sum()) == 0 and float(empty["albedo"].abs().sum()) == 0
    # straight colour = prem / (8-bit alpha); uncovered pixels are 0
    rgb, a = straight_alpha(torch.tensor([[[0.25, 0.1, 0.0], [0.3, 0.3, 0.3]]]), torch.tensor([[0.5, 0.0]]))
    torch.testing.assert_close(a, torch.tensor([[128 / 255, 0.0]]))
    torch.testing.assert_close(rgb[0, 0], torch.tensor([0.25, 0.1, 0.0]) * 255 / 128)
    assert float(rgb[0, 1].abs().sum()) == 0
    with pytest.raises(ValueError, match="prem"):
        straight_alpha(torch.zeros(2, 3), torch.zeros(2))


@needs_tiny
def test_spiral_cameras_are_the_sources_at_its_view_counts():
    """make_scene.py's camera placement, reused: the source's own counts give its cameras."""
    ms = _script()
    gt = json.loads((TINY / "gt.json").read_text())
    scene = load_scene(TINY)
    n = {s: len(scene.cameras[s]) for s in ("train", "test")}
    w, h = scene.cameras["train"][0].width, scene.cameras["train"][0].height
    cams = ms.place_cameras("spiral", scene, gt, w, h, n, None)
    for split in n:
        for c, ref in zip(cams[split], scene.cameras[split], strict=True):
            torch.testing.assert_close(c.to_blender_c2w(), ref.to_blender_c2w(), atol=1e-5, rtol=0)
            torch.testing.assert_close(c.K, ref.K, atol=1e-4, rtol=0)
    # another size keeps the poses and the horizontal fov
    big = ms.place_cameras("source", scene, gt, 2 * w, 2 * h, {"train": 2, "test": 1}, None)
    assert (
        big["train"][1].width == 2 * w and abs(big["train"][1].fov_x - scene.cameras["train"][1].fov_x) < 1e-6
    )
    assert ms.source_seed("python scripts/make_scene.py --preset demo --seed 3") == 3
    assert ms.source_seed("python scripts/make_scene.py --seed=5") == 5 and ms.source_seed(None) == 0


@needs_tiny
def test_generates_a_scene_the_loader_accepts(tmp_path):
    """32x24, 3 train + 2 test views, 2 spp: the files train.py / evaluate.py read (about 2 s)."""
    ms = _script()
    out = tmp_path / "fast"
    args = ["--like", str(TINY), "--out", str(out), "--width", "32", "--height", "24"]
    ms.main([*args, "--n-train", "3", "--n-test", "2", "--spp", "2", "--quiet"])
    assert not (tmp_path / "fast.partial").exists()
    scene = load_scene(out)  # what train.py's load_train_data calls (format auto)
    src = load_scene(TINY)
    assert scene.format == "tensoir" and len(scene.cameras["train"]) == 3 and len(scene.cameras["test"]) == 2
    relit = set(src.relight_names)
    assert set(scene.relight_names) == relit == {"city", "forest"}
    assert scene.train_light == src.train_light and all(scene.lights[k].path is not None for k in relit)
    for split, n in (("train", 3), ("test", 2)):
        for i in range(n):
            rgb, a = scene.rgb(split, i), scene.alpha(split, i)
            assert rgb.shape == (24, 32, 3) and a.shape == (24, 32)
            assert float(a.min()) >= 0 and float(a.max()) <= 1 and bool(torch.isfinite(rgb).all())
            # the tiny blob fills ~57% of its source views; the spiral keeps radius and fov
            assert 0.3 < float(a.mean()) < 0.8, float(a.mean())
            m = scene.mask(split, i)
            assert bool(((scene.normal(split, i)[m].norm(dim=-1) - 1).abs() < 1e-2).all())
            assert (
                float(scene.albedo(split, i)[m].mean()) > 0.05 and float(scene.depth(split, i)[m].min()) > 2
            )
    for i in range(2):
        for light in relit:
            rgb, a = scene.relit("test", i, light)
            assert rgb.shape == (24, 32, 3) and torch.equal(a, scene.alpha("test", i))
    gt = json.loads((out / "gt.json").read_text())
    assert gt["generator"] == "scripts/make_scene_fast.py" and "NOT Mitsuba" in gt["notes"][0]
    assert gt["renderer"]["denoiser"] == "off" and gt["renderer"]["spp_per_pixel"] == 2 * 4
    assert "mitsuba" not in gt and gt["source"]["mitsuba"]["version"]
    assert load_gt_mesh(out).faces.shape == load_gt_mesh(TINY).faces.shape  # meshes and textures copied
    with pytest.raises(SystemExit, match="--force"):
        ms.main([*args, "--quiet"])


@needs_tiny
def test_source_cameras_resemble_the_mitsuba_images(tmp_path):
    """At the source's size and camera, our render of train_000 matches Mitsuba's (principled
    BSDF, 256 spp) up to noise and the BRDF difference (about 1 s).

    Measured foreground sRGB PSNR at 2x2 x 32 spp: 26.67 / 26.59 / 26.41 dB for render seeds 0 / 1
    / 2 (noise-limited: 31.5 dB at 128 spp); coverage vs the GT alpha 1.9e-3 mean abs."""
    ms = _script()
    out = tmp_path / "src"
    ms.main(["--like", str(TINY), "--out", str(out), "--cameras", "source"]
            + ["--n-train", "1", "--n-test", "0", "--spp", "32", "--quiet"])  # fmt: skip
    new, src = load_scene(out), load_scene(TINY)
    a_new, a_src = new.alpha("train", 0), src.alpha("train", 0)
    assert float((a_new - a_src).abs().mean()) < 4e-3
    fg = a_src > 0.5
    psnr = _fg_psnr(new.rgb("train", 0), a_new, src.rgb("train", 0), a_src, fg)
    assert psnr > 24.0, psnr
    assert float((new.albedo("train", 0) - src.albedo("train", 0))[fg].abs().mean()) < 4e-3


def test_errors(tmp_path):
    ms = _script()
    with pytest.raises(FileNotFoundError, match="gt.json"):
        ms.main(["--like", str(tmp_path), "--out", str(tmp_path / "o"), "--quiet"])
    with pytest.raises(SystemExit):
        ms.main(["--like", str(TINY), "--out", str(tmp_path / "o"), "--width", "0"])
    with pytest.raises(SystemExit):
        ms.main(["--like", str(TINY), "--out", str(tmp_path / "o"), "--spp", "0"])
    if (TINY / "gt.json").is_file():
        with pytest.raises(SystemExit, match="MAX_SUBPIXELS"):
            ms.main(
                ["--like", str(TINY), "--out", str(tmp_path / "o"), "--width", "40000", "--height", "40000"]
            )
        with pytest.raises(ValueError, match="source has 16 train views"):
            ms.main(
                ["--like", str(TINY), "--out", str(tmp_path / "o"), "--cameras", "source", "--n-train", "99"]
            )
        assert not (tmp_path / "o").exists() and not (tmp_path / "o.partial").exists()
        bare = tmp_path / "bare"  # gt.json without its meshes
        bare.mkdir()
        (bare / "gt.json").write_text((TINY / "gt.json").read_text())
        with pytest.raises(FileNotFoundError, match="blob.ply"):
            ms.main(["--like", str(bare), "--out", str(tmp_path / "o")])


@pytest.mark.cuda
@needs_tiny
def test_cuda_scene_matches_cpu(tmp_path):
    """--device cuda (GT mesh on the GPU: CUDA BVH, CUDA relighting kernel) draws the same samples
    as the CPU run: the same images up to float rounding and BVH edge decisions."""
    ms = _script()
    args = ["--like", str(TINY), "--width", "64", "--height", "48", "--n-train", "2", "--n-test", "1"]
    for dev in ("cpu", "cuda"):
        ms.main([*args, "--out", str(tmp_path / dev), "--device", dev, "--spp", "8", "--quiet"])
    a, b = load_scene(tmp_path / "cpu"), load_scene(tmp_path / "cuda")
    for split, i in (("train", 0), ("train", 1), ("test", 0)):
        assert float((a.alpha(split, i) - b.alpha(split, i)).abs().mean()) < 2e-3
        m = a.mask(split, i) & b.mask(split, i)
        assert float((a.rgb(split, i) - b.rgb(split, i))[m].abs().mean()) < 5e-3
        assert float((a.albedo(split, i) - b.albedo(split, i))[m].abs().mean()) < 2e-3
    for light in a.relight_names:
        assert float((a.relit("test", 0, light)[0] - b.relit("test", 0, light)[0]).abs().mean()) < 5e-3


@pytest.mark.slow
@needs_tiny
def test_train_and_evaluate_accept_the_scene(tmp_path):
    """train.py (a few iterations of both stages) and evaluate.py on a fast scene (~12 s)."""
    import sys

    sys.path.insert(0, str(ROOT))
    import evaluate as evaluate_script
    import train as train_script

    ms = _script()
    scene = tmp_path / "fast"
    ms.main(["--like", str(TINY), "--out", str(scene), "--width", "64", "--height", "48"]
            + ["--n-train", "6", "--n-test", "2", "--spp", "4", "--quiet"])  # fmt: skip
    run = str(tmp_path / "run")
    over = [f"data.path={scene}", "data.resolution=1", "stage1.iterations=4", "stage1.init_points=300"]
    over += ["stage1.pbr_from=2", "stage1.normal_from=2", "stage1.densify_from=2", "stage1.densify_every=2"]
    over += ["stage1.densify_until=4", "stage2.iterations=2", "stage2.num_pixels=64", "stage2.counts=[2,2,2]"]
    over += ["relight.counts=[2,1,1]", "eval_every=4", "eval_views=1", "checkpoint_every=2"]
    cfg = str(ROOT / "configs" / "demo_cpu.yaml")
    assert train_script.main(["--config", cfg, "--out", run, "--quiet", *over]) == 0
    mj = str(tmp_path / "m.json")
    assert evaluate_script.main(["--run", run, "--views", "1", "--out", mj]) == 0
    res = json.loads(Path(mj).read_text())
    assert set(res["relight"]) == {"city", "forest"} and "albedo" in res and "normal" in res
