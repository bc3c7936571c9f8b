"""Loaders on the committed tiny scene (TensoIR layout) and on its exports to NeRO, Blender and
COLMAP (text and binary); cameras must match the generator's gt.json to 1e-5. Broken inputs
must raise errors that name the file and what was expected."""

import json
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from irgspp.data import detect_format, load_scene
from irgspp.data.colmap import read_model
from irgspp.data.export import export_scene

ROOT = Path(__file__).resolve().parent.parent
TINY = ROOT / "assets" / "scenes" / "tiny"


@pytest.fixture(scope="module")
def gt():
    with open(TINY / "gt.json") as f:
        return json.load(f)


@pytest.fixture(scope="module")
def tiny():
    return load_scene(TINY)


@pytest.fixture(scope="module")
def exported(tmp_path_factory, tiny):
    base = tmp_path_factory.mktemp("exports")
    return {fmt: export_scene(tiny, base / fmt, fmt) for fmt in ("nero", "blender", "colmap", "colmap_bin")}


def _gt_cams(gt):
    return {c["name"]: c for split in ("train", "test") for c in gt["cameras"][split]}


def _check_camera(cam, ref, scale=1.0):
    c2w = cam.to_blender_c2w().double().numpy()
    np.testing.assert_allclose(c2w, np.array(ref["c2w_blender"]), atol=1e-5, rtol=0)
    K = np.array(ref["K"]) * np.array([[scale], [scale], [1.0]])
    np.testing.assert_allclose(cam.K.double().numpy(), K, rtol=1e-5, atol=1e-5)
    assert (cam.width, cam.height) == (round(ref["width"] * scale), round(ref["height"] * scale))


def test_tensoir_tiny_matches_gt(tiny, gt):
    assert detect_format(TINY) == "tensoir"
    assert tiny.format == "tensoir"
    cams = _gt_cams(gt)
    for split in ("train", "test"):
        assert len(tiny.cameras[split]) == len(gt["cameras"][split])
        for cam in tiny.cameras[split]:
            _check_camera(cam, cams[cam.name])
    assert set(tiny.relight_names) == set(gt["lights"]) - {gt["train_light"]}
    assert tiny.train_light == gt["train_light"]
    for name, lt in tiny.lights.items():
        assert lt.path is not None and lt.path.is_file(), name
        assert lt.scale == pytest.approx(gt["lights"][name]["scale"])
    for key in ("albedo", "normal", "roughness", "metallic", "depth"):
        assert tiny.has(key, "test") and tiny.has(key, "train"), key


def test_tensoir_channels_consistent(tiny):
    cam = tiny.cameras["test"][0]
    rgb, alpha, m = tiny.rgb("test", 0), tiny.alpha("test", 0), tiny.mask("test", 0)
    assert rgb.shape == (cam.height, cam.width, 3) and rgb.dtype == torch.float32
    assert alpha.shape == (cam.height, cam.width) and m.dtype == torch.bool
    assert 0.05 < float(m.float().mean()) < 0.95, "object should cover part of the frame"
    n = tiny.normal("test", 0)
    assert torch.allclose(n[m].norm(dim=-1), torch.ones(int(m.sum())), atol=2e-2)
    d = tiny.depth("test", 0)
    assert bool((d[m] > 0).all()) and bool((d[~m] == 0).all())
    # depth is z along the optical axis: lifted points must lie near the mesh bounding sphere
    pix = cam.pixel_centers()[m]
    pts = cam.unproject(pix, d[m])
    r = pts.norm(dim=-1)
    assert float(r.max()) < 1.5 and float(r.min()) > 0.6
    # the GT normal faces the camera on foreground pixels
    _, dirs = cam.generate_rays(pix)
    assert float(((n[m] * dirs).sum(-1) < 0).float().mean()) > 0.97
    relit, ra = tiny.relit("test", 0, tiny.relight_names[0])
    assert relit.shape == rgb.shape and torch.allclose(ra, alpha, atol=0.02)
    with pytest.raises(KeyError, match="no relit image for light 'nowhere'"):
        tiny.relit("test", 0, "nowhere")
    from irgspp.hdrio import read_exr

    lt = tiny.lights[tiny.train_light]
    env = lt.load()
    raw = torch.from_numpy(read_exr(lt.path))
    assert lt.path.parent.name == "envmaps" and 0 < lt.scale < 10
    assert torch.allclose(env.data, raw.clamp_min(0) * lt.scale)


@pytest.mark.parametrize("r", [2, 4])
def test_downscale(tiny, r):
    s = load_scene(TINY, resolution=r)
    cam, full = s.cameras["test"][1], tiny.cameras["test"][1]
    assert (cam.width, cam.height) == (full.width // r, full.height // r)
    assert torch.allclose(cam.K[:2], full.K[:2] / r)
    a = s.alpha("test", 1)
    assert a.shape == (full.height // r, full.width // r)
    ref = torch.nn.functional.avg_pool2d(tiny.alpha("test", 1)[None, None], r)[0, 0]
    assert torch.allclose(a, ref, atol=1e-6)
    # premultiplied colour is preserved by the area average
    pm = (tiny.rgb("test", 1) * tiny.alpha("test", 1)[..., None]).permute(2, 0, 1)[None]
    ref_pm = torch.nn.functional.avg_pool2d(pm, r)[0].permute(1, 2, 0)
    assert torch.allclose(s.rgb("test", 1) * a[..., None], ref_pm, atol=1e-5)
    n = s.normal("test", 1)[s.mask("test", 1)]
    assert torch.allclose(n.norm(dim=-1), torch.ones(len(n)), atol=1e-4)
    for key in ("albedo", "roughness", "metallic", "depth"):
        assert getattr(s, key)("test", 1).shape[:2] == a.shape


def test_nero_export(exported, gt, tiny):
    root = exported["nero"]
    assert detect_format(root) == "nero"
    s = load_scene(root)
    cams = _gt_cams(gt)
    with open(root / "gt.json") as f:
        names = json.load(f)["nero_views"]
    n = len(names)
    assert [f.name for f in s.frames["test"]] == [str(k) for k in range(0, n, 8)]
    assert len(s.frames["train"]) + len(s.frames["test"]) == n
    for split in s.splits:
        for cam in s.cameras[split]:
            _check_camera(cam, cams[names[int(cam.name)]])
    assert s.has("depth", "train") and s.has("relit:city", "test") or not s.relight_names
    # masks round-trip (8-bit alpha)
    k = int(s.frames["test"][1].name)
    split, i = ("test", names[k]) if names[k].startswith("test") else ("train", names[k])
    j = [f.name for f in tiny.frames[split]].index(names[k])
    assert torch.equal(s.mask("test", 1), tiny.mask(split, j))
    # depth (uint16, 15 m range) agrees with the TensoIR depth to the quantisation step
    assert torch.allclose(s.depth("test", 1), tiny.depth(split, j), atol=15 / 65535 + 1e-6)


def test_nero_mask_from_depth_when_no_alpha(exported, tmp_path):
    root = tmp_path / "nero"
    shutil.copytree(exported["nero"], root)
    from irgspp.data import imageio as dio

    rgb, alpha = dio.read_rgba(root / "0.png")
    dio.write_rgba(root / "0.png", rgb)  # drop alpha
    s = load_scene(root, format="nero")
    d = s.depth("test", 0)
    assert torch.equal(s.mask("test", 0), d > 0)


def test_blender_export(exported, gt):
    s = load_scene(exported["blender"])
    assert s.format == "blender"
    cams = _gt_cams(gt)
    ordered = {split: [c["name"] for c in gt["cameras"][split]] for split in ("train", "test")}
    for split in ("train", "test"):
        for i, cam in enumerate(s.cameras[split]):
            _check_camera(cam, cams[ordered[split][i]])
        assert s.rgb(split, 0).shape[-1] == 3


@pytest.mark.parametrize("fmt", ["colmap", "colmap_bin"])
def test_colmap_export(exported, gt, fmt):
    root = exported[fmt]
    assert detect_format(root) == "colmap"
    s = load_scene(root, test_every=0)
    cams = _gt_cams(gt)
    allc = [c for split in s.splits for c in s.cameras[split]]
    assert len(allc) == len(cams)
    for cam in allc:
        _check_camera(cam, cams[cam.name.split("_", 1)[1]])
    s8 = load_scene(root, resolution=2)
    assert len(s8.frames["test"]) == (len(cams) + 7) // 8


def test_colmap_text_binary_agree(exported):
    ct, it, _, _ = read_model(exported["colmap"] / "sparse" / "0")
    cb, ib, _, _ = read_model(exported["colmap_bin"] / "sparse" / "0")
    assert ct.keys() == cb.keys() and it.keys() == ib.keys()
    for k in ct:
        np.testing.assert_allclose(ct[k].params, cb[k].params)
        np.testing.assert_allclose(it[k].qvec, ib[k].qvec)
        assert it[k].name == ib[k].name


def test_colmap_points_and_models(tmp_path):
    from irgspp.data.colmap import ColmapCamera, ColmapImage, rotmat_to_qvec, write_model

    rng = np.random.default_rng(0)
    xyz = rng.normal(size=(20, 3))
    rgb = rng.integers(0, 255, (20, 3))
    from irgspp.camera import Camera

    cam = Camera.look_at([3, 0, 1], [0, 0, 0], fov_x=0.8, width=32, height=24)
    w2c = cam.world_to_cam.double().numpy()
    for binary in (False, True):
        d = tmp_path / ("bin" if binary else "txt")
        cams = {1: ColmapCamera(1, "SIMPLE_PINHOLE", 32, 24, np.array([30.0, 16.0, 12.0]))}
        imgs = {5: ColmapImage(5, rotmat_to_qvec(w2c[:3, :3]), w2c[:3, 3], 1, "a.png")}
        write_model(d / "sparse" / "0", cams, imgs, xyz, rgb, binary=binary)
        from irgspp.data import imageio as dio

        dio.write_rgba(d / "images" / "a.png", np.zeros((24, 32, 3)))
        s = load_scene(d, test_every=0)
        np.testing.assert_allclose(s.points.numpy(), xyz, atol=1e-6)
        np.testing.assert_allclose(s.colors.numpy() * 255, rgb, atol=1e-3)
        c = s.cameras["train"][0]
        assert c.fx == c.fy == 30.0 and (c.cx, c.cy) == (16.0, 12.0)
        np.testing.assert_allclose(c.world_to_cam.numpy(), w2c, atol=1e-6)
        # an undistorted model is required
        cams = {1: ColmapCamera(1, "OPENCV", 32, 24, np.zeros(8))}
        write_model(d / "sparse" / "0", cams, imgs, binary=binary)
        with pytest.raises(ValueError, match="image_undistorter"):
            load_scene(d)


# ------------------------------------------------------------------------------- broken inputs


@pytest.fixture
def tiny_copy(tmp_path):
    dst = tmp_path / "tiny"
    shutil.copytree(TINY, dst, ignore=shutil.ignore_patterns("meshes", "textures"))
    return dst


def test_tensoir_missing_view(tiny_copy):
    shutil.rmtree(tiny_copy / "train_003")
    with pytest.raises(FileNotFoundError, match=r"train_003.*numbered without gaps"):
        load_scene(tiny_copy)


def test_tensoir_missing_image(tiny_copy):
    (tiny_copy / "test_002" / "rgba.png").unlink()
    with pytest.raises(FileNotFoundError, match=r"test_002/rgba.png"):
        load_scene(tiny_copy)


def test_tensoir_bad_json(tiny_copy):
    (tiny_copy / "train_001" / "metadata.json").write_text("{ not json")
    with pytest.raises(
        ValueError, match=r"train_001/metadata.json: malformed JSON \(expected TensoIR view metadata"
    ):
        load_scene(tiny_copy)


def test_tensoir_missing_key(tiny_copy):
    p = tiny_copy / "train_001" / "metadata.json"
    meta = json.loads(p.read_text())
    del meta["cam_transform_mat"]
    p.write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"metadata.json: missing key 'cam_transform_mat'"):
        load_scene(tiny_copy)
    meta["cam_transform_mat"] = "1,2,3"
    p.write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"'cam_transform_mat' must hold 16 numbers"):
        load_scene(tiny_copy)


def test_tensoir_wrong_image_size(tiny_copy):
    from irgspp.data import imageio as dio

    dio.write_rgba(tiny_copy / "train_000" / "rgba.png", np.zeros((10, 12, 3)), np.ones((10, 12)))
    s = load_scene(tiny_copy)
    with pytest.raises(ValueError, match=r"train_000/rgba.png: image is 12x10 \(WxH\), expected 128x96"):
        s.rgb("train", 0)


def test_corrupt_png(tiny_copy):
    (tiny_copy / "test_000" / "albedo.png").write_bytes(b"\x89PNG garbage")
    s = load_scene(tiny_copy)
    with pytest.raises(ValueError, match=r"test_000/albedo.png: could not decode image"):
        s.albedo("test", 0)


def test_nero_bad_pickle(exported, tmp_path):
    root = tmp_path / "nero"
    shutil.copytree(exported["nero"], root)
    (root / "3-camera.pkl").write_bytes(b"not a pickle")
    with pytest.raises(ValueError, match=r"3-camera.pkl: could not unpickle \(expected a pickled \(pose"):
        load_scene(root)
    with open(root / "3-camera.pkl", "wb") as f:
        pickle.dump((np.eye(3), np.eye(3)), f)
    with pytest.raises(ValueError, match=r"3-camera.pkl: expected pose \[3,4\] and K \[3,3\]"):
        load_scene(root)


def test_nero_missing_view(exported, tmp_path):
    root = tmp_path / "nero"
    shutil.copytree(exported["nero"], root)
    (root / "5-camera.pkl").unlink()
    with pytest.raises(FileNotFoundError, match=r"5-camera.pkl"):
        load_scene(root)
    shutil.copy(exported["nero"] / "5-camera.pkl", root / "5-camera.pkl")
    (root / "6.png").unlink()
    with pytest.raises(FileNotFoundError, match=r"missing image .*6.png"):
        load_scene(root)


def test_blender_broken(exported, tmp_path):
    root = tmp_path / "bl"
    shutil.copytree(exported["blender"], root)
    (root / "test" / "r_2.png").unlink()
    with pytest.raises(FileNotFoundError, match=r"r_2.png \(listed as file_path './test/r_2'"):
        load_scene(root)
    (root / "transforms_test.json").write_text("[1, 2]")
    with pytest.raises(ValueError, match=r"transforms_test.json: expected a JSON object"):
        load_scene(root)


def test_colmap_truncated(exported, tmp_path):
    root = tmp_path / "cb"
    shutil.copytree(exported["colmap_bin"], root)
    p = root / "sparse" / "0" / "images.bin"
    p.write_bytes(p.read_bytes()[:50])
    with pytest.raises(ValueError, match=r"images.bin: truncated COLMAP binary file"):
        load_scene(root)


def test_bad_arguments(tmp_path):
    with pytest.raises(FileNotFoundError, match="scene folder not found"):
        load_scene(tmp_path / "nope")
    with pytest.raises(ValueError, match="cannot tell the dataset format"):
        load_scene(tmp_path)
    with pytest.raises(ValueError, match="format must be 'auto' or one of"):
        load_scene(TINY, format="llff")
    with pytest.raises(ValueError, match="resolution must be >= 1"):
        load_scene(TINY, resolution=0)
    with pytest.raises(TypeError, match="resolution must be an integer"):
        load_scene(TINY, resolution=1.5)


@pytest.mark.cuda
def test_scene_and_metrics_on_gpu():
    """Images, cameras and metrics follow the requested device (run with -m cuda on a GPU)."""
    from irgspp import metrics as M

    s = load_scene(TINY, resolution=2, device="cuda")
    rgb, m = s.rgb("test", 0), s.mask("test", 0)
    assert rgb.is_cuda and m.is_cuda and s.cameras["test"][0].K.is_cuda
    gt = s.relit("test", 0, s.relight_names[0])[0]
    cpu = load_scene(TINY, resolution=2)
    ref = M.psnr(cpu.rgb("test", 0), cpu.relit("test", 0, s.relight_names[0])[0], cpu.mask("test", 0))
    v = M.psnr(rgb, gt, m)
    assert v.is_cuda and abs(float(v) - float(ref)) < 1e-4
    assert (
        abs(
            float(M.ssim(rgb, gt))
            - float(M.ssim(cpu.rgb("test", 0), cpu.relit("test", 0, s.relight_names[0])[0]))
        )
        < 1e-4
    )


def test_demo_scene_loads():
    demo = ROOT / "assets" / "scenes" / "demo"
    s = load_scene(demo, resolution=4)
    assert len(s.frames["train"]) >= 40 and len(s.frames["test"]) >= 10
    assert set(s.relight_names) >= {"city", "night"} and s.train_light == "courtyard"
    assert all(lt.path is not None for lt in s.lights.values())
    m = s.metallic("test", 0)[s.mask("test", 0)]
    assert float(m.max()) > 0.9 and float(m.min()) < 0.1, "demo has a metallic and a dielectric object"


@pytest.mark.parametrize("workers", [1, 3])
def test_preload_decodes_the_same_tensors_in_threads(workers):
    """Scene.preload fills the cache from a thread pool, a chunk of 2 x workers views at a time,
    with exactly what the accessors load one by one; a missing channel raises the accessors'
    KeyError; without the cache it does nothing."""
    one = load_scene(TINY)
    many = load_scene(TINY)
    many.preload("train", ("image",), workers=workers)
    n = len(one.frames["train"])
    assert n > 2 * workers  # several chunks
    assert len(many._cache) == n
    for i in range(n):
        assert torch.equal(one.rgb("train", i), many.rgb("train", i))
        assert torch.equal(one.alpha("train", i), many.alpha("train", i))
    assert len(many._cache) == n  # served from the preloaded cache
    with pytest.raises(KeyError, match="no 'nothing'"):
        many.preload("test", ("image", "nothing"))
    off = load_scene(TINY, cache=False)
    off.preload("train")
    assert not off._cache
