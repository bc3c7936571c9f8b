"""End-to-end pipeline on the tiny scene: train -> checkpoint -> resume -> relight -> evaluate,
plus the clear errors for bad configs, missing data and incompatible / corrupt checkpoints.

Everything runs a handful of iterations at half resolution with a few hundred splats: these tests
check wiring, shapes, files and error paths, not quality (that is scripts/demo.py's job).
"""

from __future__ import annotations

import importlib.util
import json
import os
import sys

import pytest
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import evaluate as evaluate_script  # noqa: E402
import relight as relight_script  # noqa: E402
import train as train_script  # noqa: E402
from irgspp import native_info  # noqa: E402
from irgspp.config import ConfigError, load_config  # noqa: E402
from irgspp.train.checkpoint import CheckpointError, latest_checkpoint, load_checkpoint  # noqa: E402
from irgspp.train.config import TrainConfig  # noqa: E402

TINY = os.path.join(ROOT, "assets", "scenes", "tiny")
CFG = os.path.join(ROOT, "configs", "demo_cpu.yaml")
# A few iterations of each stage, tiny images, a few hundred splats, few MIS samples.
FAST = [
    f"data.path={TINY}",
    "data.resolution=4",
    "stage1.iterations=4",
    "stage1.init_points=300",
    "stage1.pbr_from=2",
    "stage1.normal_from=2",
    "stage1.densify_from=2",
    "stage1.densify_every=2",
    "stage1.densify_until=4",
    "stage2.iterations=2",
    "stage2.num_pixels=64",
    "stage2.counts=[2,2,2]",
    "relight.counts=[2,1,1]",
    "eval_every=4",
    "eval_views=1",
    "checkpoint_every=2",
    "stage1.sync_free_binning=true",
    "stage2.sync_free_binning=true",
]

needs_native = pytest.mark.skipif(not native_info()["built"], reason="irgspp._C not built")


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("run"))
    assert train_script.main(["--config", CFG, "--out", out, "--quiet", *FAST]) == 0
    return out


@needs_native
def test_train_writes_outputs(run_dir):
    for f in ("config.yaml", "log.jsonl", "point_cloud.ply", "point_cloud_stage2.ply", "envmap_stage2.exr"):
        assert os.path.isfile(os.path.join(run_dir, f)), f
    ck = load_checkpoint(latest_checkpoint(run_dir, "stage2"), stage="stage2")
    assert ck["iteration"] == 2 and ck["config"]["stage1"]["iterations"] == 4
    recs = [json.loads(line) for line in open(os.path.join(run_dir, "log.jsonl"))]
    assert any("psnr_test_rgb" in r and r["psnr_test_rgb"] is not None for r in recs)
    assert all(torch.isfinite(torch.tensor(r["loss"])) for r in recs if "loss" in r)
    # Capacity binning (switched on in FAST): both stages report their exact binnings and overflows.
    done = {r["stage"]: r for r in recs if r.get("done")}
    assert done[1]["bin_exact"] >= 1 and done[2]["bin_exact"] == 1, done
    assert done[1]["bin_overflows"] >= 0 and done[2]["bin_overflows"] == 0, done
    # Set-up time is logged beside the stages' loops, and the whole call's time last.
    setup = {r["setup"]: r["seconds"] for r in recs if "setup" in r}
    assert set(setup) == {"data", "stage1", "stage2"} and all(v >= 0 for v in setup.values())
    # A fresh stage 1's set-up is split into its parts, which add up to no more than the whole.
    parts = next(r["parts"] for r in recs if r.get("setup") == "stage1")
    assert set(parts) == {"hull_points", "shell_points", "orient", "env_init", "rest"}, parts
    assert all(v >= 0 for v in parts.values()) and sum(parts.values()) <= setup["stage1"] + 1e-2
    total = recs[-1]["total_seconds"]
    assert total >= sum(setup.values()) + done[1]["seconds"] + done[2]["seconds"] - 1e-3
    # The resolved config round-trips through the loader.
    cfg = load_config(TrainConfig, os.path.join(run_dir, "config.yaml"))
    assert cfg.stage2.counts == (2, 2, 2)


@needs_native
def test_eval_right_after_an_opacity_reset_is_marked(tmp_path):
    # Resets at iterations 2 (< densify_until = 4) but not at 4; evals at 2 and 4.
    over = [*FAST, "stage1.opacity_reset_every=2", "eval_every=2", "stage2.iterations=0"]
    out = str(tmp_path / "r")
    assert train_script.main(["--config", CFG, "--out", out, "--quiet", "--stage", "1", *over]) == 0
    evals = [json.loads(x) for x in open(os.path.join(out, "log.jsonl")) if "psnr_test_rgb" in x]
    assert {r["iteration"]: r.get("after_opacity_reset", False) for r in evals} == {2: True, 4: False}


@needs_native
def test_resume_continues(run_dir, tmp_path):
    import shutil

    out = str(tmp_path / "r")
    shutil.copytree(run_dir, out)
    more = [*FAST, "stage1.iterations=6", "stage2.iterations=3"]
    assert train_script.main(["--config", CFG, "--out", out, "--quiet", "--resume", *more]) == 0
    assert load_checkpoint(latest_checkpoint(out, "stage1"))["iteration"] == 6
    assert load_checkpoint(latest_checkpoint(out, "stage2"))["iteration"] == 3
    # Without --resume an existing run is not overwritten.
    assert train_script.main(["--config", CFG, "--out", out, "--quiet", *more]) == 2


@needs_native
def test_model_only_checkpoint_evaluates_but_does_not_resume(run_dir, tmp_path, capsys):
    """scripts/strip_checkpoint.py drops the optimizer state: the copy is smaller, evaluates to the
    same numbers, and a resume from it is refused with a clear error instead of a KeyError."""
    import shutil

    strip = importlib.import_module("scripts.strip_checkpoint")
    out = str(tmp_path / "stripped")
    assert strip.main([run_dir, out]) == 0
    assert strip.main([str(tmp_path / "missing.pt"), str(tmp_path / "x.pt")]) == 2
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    assert strip.main([str(tmp_path / "junk.pt"), str(tmp_path / "x.pt")]) == 2
    assert strip.main([str(tmp_path), str(tmp_path / "y")]) == 2  # a folder without checkpoints
    for stage in ("stage1", "stage2"):
        src, dst = latest_checkpoint(run_dir, stage), latest_checkpoint(out, stage)
        assert os.path.basename(src) == os.path.basename(dst)
        assert os.path.getsize(dst) < 0.8 * os.path.getsize(src)
        a, b = load_checkpoint(src), load_checkpoint(dst)
        assert "optimizer" not in b and b["model_only"] and b["iteration"] == a["iteration"]
        tensors = [k for k, v in a["state"].items() if torch.is_tensor(v)]
        assert all(torch.equal(a["state"][k], b["state"][k]) for k in tensors)
    m1, m2 = str(tmp_path / "a.json"), str(tmp_path / "b.json")
    for ck, mj in ((latest_checkpoint(run_dir, "stage2"), m1), (latest_checkpoint(out, "stage2"), m2)):
        args = ["--run", ck, "--views", "1", "--out", mj, "--no-figures", "relight.denoise=false"]
        assert evaluate_script.main(args) == 0
    assert json.load(open(m1))["nvs"] == json.load(open(m2))["nvs"]
    res = str(tmp_path / "resume")
    shutil.copytree(run_dir, res)
    shutil.copy(latest_checkpoint(out, "stage2"), latest_checkpoint(res, "stage2"))
    capsys.readouterr()
    args = ["--config", CFG, "--out", res, "--quiet", "--resume", *FAST, "stage2.iterations=3"]
    assert train_script.main(args) == 2
    assert "model-only checkpoint" in capsys.readouterr().err


def test_queue_wait_packs_model_only_checkpoints_in_parts(run_dir, tmp_path):
    """scripts/gpu_pipeline.sh wait with CKPT=q1 on two finished queue entries: each entry's logs in
    a tar, the first one's newest checkpoints model-only in another, cut into parts when over the
    size a device reply returns per file (here a 64 KiB part size); the parts join back into
    loadable checkpoints, and the second entry's checkpoints stay behind."""
    import shutil
    import subprocess
    import tarfile

    rundir, out = tmp_path / "q", tmp_path / "out"
    for tag in ("q1_tiny", "q2_tiny"):
        (rundir / tag).mkdir(parents=True)
        shutil.copytree(run_dir, rundir / tag / "full")
        (rundir / f"{tag}.rc").write_text("0\n")
    (rundir / "full.rc").write_text("0\n")
    (rundir / "full.log").write_text("start assets/scenes/tiny\n")
    env = dict(os.environ, PY=sys.executable, WHL=str(tmp_path / "no_wheels"), CKPT="q1", CKPT_PART_KB="64")
    env.update(RUNDIR=str(rundir), OUT=str(out), PYTHONPATH=ROOT)
    r = subprocess.run(
        ["bash", os.path.join(ROOT, "scripts", "gpu_pipeline.sh"), "wait", "5"],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    assert "finished: exit 0" in r.stdout
    with tarfile.open(out / "q1_tiny.tar") as t:
        names = t.getnames()
    assert "q1_tiny/full/log.jsonl" in names and not any(n.endswith(".pt") for n in names)
    parts = sorted(p for p in os.listdir(out) if p.startswith("q1_tiny_ckpt.tar.part-"))
    assert len(parts) >= 2 and not (out / "q1_tiny_ckpt.tar").exists()
    # CKPT="q1": the second entry's tar of logs, but not its checkpoints.
    assert (out / "q2_tiny.tar").exists() and not any(p.startswith("q2_tiny_ckpt") for p in os.listdir(out))
    assert all(os.path.getsize(out / p) <= 64 * 1024 for p in parts)
    joined = tmp_path / "joined.tar"
    with open(joined, "wb") as f:
        for p in parts:
            f.write((out / p).read_bytes())
    with tarfile.open(joined) as t:
        t.extractall(tmp_path / "x", filter="data")
    for stage in ("stage1", "stage2"):
        ck = load_checkpoint(latest_checkpoint(str(tmp_path / "x" / "q1_tiny" / "ckpt"), stage))
        assert (
            ck["model_only"]
            and ck["iteration"] == load_checkpoint(latest_checkpoint(run_dir, stage))["iteration"]
        )


@needs_native
def test_evaluate_and_relight(run_dir, tmp_path):
    mj = str(tmp_path / "m.json")
    assert evaluate_script.main(["--run", run_dir, "--views", "1", "--out", mj, "relight.denoise=false"]) == 0
    res = json.load(open(mj))
    for k in ("nvs", "albedo", "normal", "env", "nvs_pbr", "relight"):
        assert k in res, (k, res.get("skipped"))
    assert set(res["relight"]) == {"city", "forest"}
    # IRGS-convention albedo PSNR (linear, whole image on black) alongside the foreground sRGB one.
    assert torch.isfinite(torch.tensor(res["albedo"]["psnr_linear_image"]))
    assert os.path.isfile(str(tmp_path / "m.md"))
    if importlib.util.find_spec("matplotlib") is not None:  # a [test] extra; figures are optional
        import imageio.v3 as iio

        train_png = iio.imread(tmp_path / "figures" / "training.png")
        grid = iio.imread(tmp_path / "figures" / "comparison.png")
        assert iio.imread(tmp_path / "figures" / "envmap.png").shape[1] > 300
        assert train_png.shape[0] > 300 and grid.shape[1] > 600
        assert grid[..., :3].std() > 10  # images, not a blank canvas
    env = os.path.join(ROOT, "assets", "envmaps", "city.exr")
    out = str(tmp_path / "rel")
    assert (
        relight_script.main(["--run", run_dir, "--env", env, "--views", "1", "--materials", "--out", out])
        == 0
    )
    for f in ("test_000.exr", "test_000.png", "test_000_albedo.png", "test_000_normal.png"):
        assert os.path.isfile(os.path.join(out, "city", f)), f
    assert (
        relight_script.main(
            ["--run", run_dir, "--env", env, "--orbit", "1", "--out", out, "relight.visibility=gaussians"]
        )
        == 0
    )


@needs_native
def test_relight_budget_matches_evaluate(run_dir, tmp_path):
    sys.path.insert(0, os.path.join(ROOT, "scripts"))
    import relight_budget

    mj, bj = str(tmp_path / "m.json"), str(tmp_path / "b.json")
    assert evaluate_script.main(["--run", run_dir, "--views", "1", "--out", mj, "--no-figures"]) == 0
    assert relight_budget.main([run_dir, "--views", "1", "--out", bj]) == 0
    ours = json.load(open(mj))["relight"]
    rows = {r["variant"]: r for r in json.load(open(bj))["psnr_db"]}
    assert len(rows) == len(relight_budget.VARIANTS)
    for nm in ("city", "forest"):  # the unsubstituted row is evaluate.py's relighting
        assert rows["ours"][nm] == pytest.approx(ours[nm]["psnr"], abs=1e-4)
        assert rows["GT albedo"][nm] != pytest.approx(rows["ours"][nm], abs=1e-3)  # the swap took effect
    col = json.load(open(bj))["train_light_column"]  # the tiny scene names courtyard, with its map
    assert col == "courtyard (train)" and all(col in r for r in rows.values())
    assert rows["ours"]["mean"] == pytest.approx((rows["ours"]["city"] + rows["ours"]["forest"]) / 2)
    assert relight_budget.main([str(tmp_path / "nowhere")]) == 2


@needs_native
def test_stage2_heavy_rays_on_a_trained_run(run_dir, tmp_path):
    """benchmarks/stage2_heavy_rays.py: shares by angle sum to one, each order's warps pay at
    least the rays' own rounds, and the pixel share is a share."""
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    import stage2_heavy_rays

    out = str(tmp_path / "heavy.json")
    assert (
        stage2_heavy_rays.main(
            ["--run", run_dir, "--device", "cpu", "--iters", "1", "--k", "1", "--out", out]
        )
        == 0
    )
    doc = json.load(open(out))
    assert abs(sum(r["share_of_rays"] for r in doc["results"]) - 1.0) < 1e-6
    w = doc["warps"]
    assert {"pixels", "octant, then origin (coherent)"} <= set(w)
    assert all(v["warp_rounds_over_ideal"] >= 1.0 - 1e-6 for v in w.values())
    assert 0.0 <= doc["pixels"]["share_pixels_with_heavy_ray"] <= 1.0


@needs_native
def test_stage2_trace_cost_on_a_trained_run(run_dir, tmp_path):
    """benchmarks/stage2_trace_cost.py replays stage 2's rays: k changes only the speed (same
    visibility to the bit), a stopping threshold changes a ray's visibility by less than itself,
    and the GT-surface model has as many splats as the checkpoint."""
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    import stage2_trace_cost

    out = str(tmp_path / "cost.json")
    argv = ["--run", run_dir, "--device", "cpu", "--iters", "2", "--repeat", "1", "--walk-rays", "4"]
    argv += ["--t-trans", "0.05", "--k", "1", "4", "--min-opacity", "0.5", "--gt-splats", "--out", out]
    argv += [
        "--step-iters",
        "1",
        "--step-combos",
        "16:1e-4",
        "4:0.05:sah_split:persistent:coherent",
        "4:0.05:sah_split:grid:pixels:2:4",
        "--splits",
        "2",
    ]
    assert stage2_trace_cost.main(argv) == 0
    doc = json.load(open(out))
    rows = {(r["model"], r["variant"]): r for r in doc["results"]}
    assert {m for m, _ in rows} == {"trained", "gt_surface"}
    steps = doc["step_times"]["trained"]
    assert [r["trace_k"] for r in steps] == [16, 4, 4]
    assert [r["trace_build"] for r in steps] == ["sah", "sah_split", "sah_split"]
    assert [r["trace_schedule"] for r in steps] == ["grid", "persistent", "grid"]
    assert [r["trace_order"] for r in steps] == ["pixels", "coherent", "pixels"]
    # The split grid: the config's unless the combo names one (the SAH tree has none).
    assert [r.get("trace_split") for r in steps] == [None, 3, 2]
    assert [r["trace_width"] for r in steps] == [2, 2, 4]
    assert all(r["step_ms"] > 0 for r in doc["step_times"]["gt_surface"])
    stats = doc["splat_stats"]
    assert stats["trained"]["splats"] == stats["gt_surface"]["splats"] > 0
    for model in ("trained", "gt_surface"):
        ref = rows[(model, "default")]
        assert ref["traced_rays_per_iteration"] > 0 and ref["rounds_mean"] >= 1.0
        assert ref["warp_rounds_mean"] >= 1.0 and ref["leaf_boxes_mean"] >= 0.0
        assert ref["warp_idle_factor"] >= 1.0 and ref["warp_idle_factor_coherent"] >= 1.0
        for order in ("pixels", "coherent"):
            # A warp visits at least one node, and each distinct node at least once.
            assert ref[f"warp_nodes_{order}"] >= 1.0 and ref[f"warp_node_reuse_{order}"] >= 1.0
        for k in (1, 4):
            row = rows[(model, f"k {k}")]
            assert row["vis_err_max"] == 0.0 and row["hits_mean"] == ref["hits_mean"]
        assert rows[(model, "k 1")]["rounds_mean"] >= rows[(model, "k 4")]["rounds_mean"]
        # The four-wide tree: the same hits bit for bit, fewer nodes walked than the binary one.
        w4 = rows[(model, "width 4")]
        assert w4["vis_err_max"] == 0.0 and w4["rgb_err_max"] == 0.0 and w4["hits_mean"] == ref["hits_mean"]
        assert 0 < w4["nodes4_mean"] <= w4["nodes_mean"]
        assert rows[(model, "T_min 0.05")]["vis_err_max"] < 0.05
        assert rows[(model, "opacity >= 0.5")]["splats"] <= ref["splats"]
        persistent = rows[(model, "persistent")]  # another CUDA launch (the CPU ignores it): same result
        assert persistent["vis_err_max"] == 0.0 and persistent["hits_mean"] == ref["hits_mean"]
        split = rows[(model, "split 2")]  # another tree, the same result
        assert (
            split["vis_err_max"] == 0.0
            and split["rgb_err_max"] == 0.0
            and split["hits_mean"] == ref["hits_mean"]
        )


@needs_native
def test_profile_train_from_a_trained_checkpoint(run_dir, tmp_path):
    """scripts/profile_train.py --checkpoint profiles both stages on a run's trained stage-1 state
    (its splat count and schedule iteration), and refuses a stage-2 checkpoint."""
    sys.path.insert(0, os.path.join(ROOT, "scripts"))
    import profile_train

    ck = load_checkpoint(latest_checkpoint(run_dir, "stage1"))
    out = str(tmp_path / "prof")
    argv = ["--config", CFG, "--checkpoint", run_dir, "--stage1-iters", "0", "--iters", "1", "--warmup", "0"]
    assert profile_train.main([*argv, "--out", out, *FAST]) == 0
    res = json.load(open(os.path.join(out, "profile_train.json")))
    assert res["splats"] == ck["state"]["g.means"].shape[0]
    assert res["stage1_iteration_profiled"] == ck["iteration"]
    assert res["stage1"]["wall_ms_per_iter"] > 0 and res["stage2"]["wall_ms_per_iter"] > 0
    with pytest.raises(SystemExit, match="stage-1 checkpoint is needed"):
        profile_train.main(["--checkpoint", latest_checkpoint(run_dir, "stage2"), "--out", out])


def test_bad_config_errors(tmp_path):
    with pytest.raises(ConfigError, match="unknown config key"):
        load_config(TrainConfig, CFG, ["stage1.iterationz=3"])
    with pytest.raises(ConfigError, match="expected an integer"):
        load_config(TrainConfig, CFG, ["stage2.num_pixels=lots"])
    with pytest.raises(ConfigError, match="env_width"):
        load_config(TrainConfig, CFG, ["stage2.env_width=100"])
    with pytest.raises(FileNotFoundError):
        load_config(TrainConfig, str(tmp_path / "nope.yaml"))
    assert train_script.main(["--config", CFG, "--out", str(tmp_path / "o"), "stage1.lr_sh=abc"]) == 2


def test_missing_data_errors(tmp_path, capsys):
    rc = train_script.main(
        ["--config", CFG, "--out", str(tmp_path / "o"), f"data.path={tmp_path / 'missing'}"]
    )
    assert rc == 2
    assert "data.path" in capsys.readouterr().err
    assert evaluate_script.main(["--run", str(tmp_path)]) == 2  # no checkpoint there


def test_missing_exr_writer_fails_before_training(tmp_path, capsys, monkeypatch):
    # Each stage ends by writing an EXR env map: without OpenEXR the run must stop at once (a GPU
    # run once lost its whole stage 1 to this), before any output folder is made.
    monkeypatch.setitem(sys.modules, "OpenEXR", None)
    out = tmp_path / "o"
    assert train_script.main(["--config", CFG, "--out", str(out), "--quiet", *FAST]) == 2
    assert "openexr" in capsys.readouterr().err
    assert not out.exists()


@needs_native
def test_incompatible_and_corrupt_checkpoint(run_dir, tmp_path, capsys):
    import shutil

    out = str(tmp_path / "r")
    shutil.copytree(run_dir, out)
    rc = train_script.main(
        ["--config", CFG, "--out", out, "--quiet", "--resume", *FAST, "stage1.sh_degree=0"]
    )
    assert rc == 2 and "incompatible" in capsys.readouterr().err
    p = latest_checkpoint(out, "stage2")
    with open(p, "wb") as f:
        f.write(b"garbage")
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        load_checkpoint(p)
    assert evaluate_script.main(["--run", out, "--no-relight"]) == 2


@needs_native
def test_checkpoint_of_another_scene_is_refused(run_dir, tmp_path, capsys):
    """Stage 2 (or a resumed run) on a checkpoint fitted to other views (another data.path) is
    refused with both scenes named; the same scene loaded again matches, also at another
    data.resolution (same poses)."""
    import dataclasses
    import shutil

    from irgspp.train.common import load_train_data
    from irgspp.train.run import scene_signature

    ck = load_checkpoint(latest_checkpoint(run_dir, "stage1"), stage="stage1")
    cfg = load_config(TrainConfig, os.path.join(run_dir, "config.yaml"))
    sig = scene_signature(load_train_data(cfg.data, torch.device("cpu")))
    assert ck["scene"] == sig and sig["train_views"] == 16 and sig["size"] == [32, 24], sig
    half = dataclasses.replace(cfg.data, resolution=2)
    sig2 = scene_signature(load_train_data(half, torch.device("cpu")))
    assert sig2["poses_sha1"] == sig["poses_sha1"] and sig2["size"] == [64, 48]
    demo = os.path.join(ROOT, "assets", "scenes", "demo")
    for stage, extra in (("2", []), ("all", ["stage1.iterations=6"])):
        out = str(tmp_path / f"r{stage}")
        shutil.copytree(run_dir, out)
        for f in os.listdir(out):
            if stage == "2" and f.startswith("stage2_"):
                os.remove(os.path.join(out, f))
        args = ["--config", CFG, "--out", out, "--quiet", "--resume", "--stage", stage, *FAST]
        rc = train_script.main([*args, f"data.path={demo}", "data.resolution=8", *extra])
        err = capsys.readouterr().err
        assert rc == 2 and "another scene" in err and "16 training views" in err and "48 views" in err, err
        assert not os.path.exists(os.path.join(out, "stage2_000003.pt"))


@pytest.mark.cuda
def test_end_to_end_on_gpu(tmp_path):
    """The same chain with --device cuda (tiny scene, a few iterations): checkpoints, finite metrics
    for every section, relit EXR. Wiring only: quality is the demo's and the full runs' job."""
    out = str(tmp_path / "gpu")
    assert train_script.main(["--config", CFG, "--out", out, "--quiet", "--device", "cuda", *FAST]) == 0
    ck = load_checkpoint(latest_checkpoint(out, "stage2"), stage="stage2")
    assert ck["iteration"] == 2
    mj = str(tmp_path / "m.json")
    assert evaluate_script.main(["--run", out, "--views", "2", "--out", mj, "--device", "cuda"]) == 0
    res = json.load(open(mj))
    print(json.dumps(res, indent=1))
    for k in ("nvs", "albedo", "normal", "env", "nvs_pbr", "relight"):
        assert k in res, (k, res.get("skipped"))
    assert all(torch.isfinite(torch.tensor(v["psnr"])) for v in res["relight"].values())
    env = os.path.join(ROOT, "assets", "envmaps", "city.exr")
    rel = str(tmp_path / "rel")
    assert (
        relight_script.main(["--run", out, "--env", env, "--views", "1", "--out", rel, "--device", "cuda"])
        == 0
    )
    assert os.path.isfile(os.path.join(rel, "city", "test_000.exr"))
