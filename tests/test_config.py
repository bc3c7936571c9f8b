"""Config loading: YAML + base chains + typed overrides; errors for typos and wrong types."""

from dataclasses import dataclass, field
from typing import Literal

import pytest

from irgspp.config import ConfigError, load_config, parse_overrides, save_config


@dataclass(frozen=True)
class Inner:
    lr: float = 0.01
    spp: tuple[int, int, int] = (16, 8, 8)
    mode: Literal["mis", "stratified"] = "mis"


@dataclass(frozen=True)
class Outer:
    name: str = "x"
    iters: int = 100
    flag: bool = False
    inner: Inner = field(default_factory=Inner)
    path: str | None = None


def test_defaults_file_and_overrides(tmp_path):
    base = tmp_path / "base.yaml"
    base.write_text("iters: 200\ninner:\n  lr: 0.5\n")
    child = tmp_path / "child.yaml"
    child.write_text("base: base.yaml\nname: glossy\ninner:\n  spp: [8, 4, 4]\n")
    cfg = load_config(Outer, str(child), ["inner.mode=stratified", "flag=true", "path=/a/b"])
    assert cfg == Outer(
        name="glossy", iters=200, flag=True, inner=Inner(0.5, (8, 4, 4), "stratified"), path="/a/b"
    )


def test_int_accepted_for_float_and_roundtrip(tmp_path):
    cfg = load_config(Outer, None, ["inner.lr=1"])
    assert cfg.inner.lr == 1.0 and isinstance(cfg.inner.lr, float)
    save_config(cfg, str(tmp_path / "resolved.yaml"))
    assert load_config(Outer, str(tmp_path / "resolved.yaml")) == cfg


@pytest.mark.parametrize(
    "override, msg",
    [
        (["iter=3"], "unknown config key"),
        (["inner.lrr=3"], "inner.lrr"),
        (["iters=3.5"], "integer"),
        (["flag=1"], "true/false"),
        (["inner.mode=foo"], "one of"),
        (["inner.spp=[1,2]"], "3 values"),
        (["noequals"], "key=value"),
    ],
)
def test_bad_overrides(override, msg):
    with pytest.raises(ConfigError, match=msg):
        load_config(Outer, None, override)


def test_missing_and_bad_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.yaml"):
        load_config(Outer, str(tmp_path / "nope.yaml"))
    bad = tmp_path / "bad.yaml"
    bad.write_text("iters: [1,\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(Outer, str(bad))
    loop = tmp_path / "loop.yaml"
    loop.write_text("base: loop.yaml\n")
    with pytest.raises(ConfigError, match="circular"):
        load_config(Outer, str(loop))


def test_parse_overrides_nesting():
    assert parse_overrides(["a.b.c=1", "a.d=x"]) == {"a": {"b": {"c": 1}, "d": "x"}}


def test_drop_unknown_keeps_known_keys_and_names_the_rest():
    from irgspp.config import drop_unknown, from_dict

    data = {"name": "x", "gone": 1, "inner": {"lr": 0.5, "removed_opt": True}}
    kept, dropped = drop_unknown(Outer, data)
    assert dropped == ["gone", "inner.removed_opt"]
    assert kept == {"name": "x", "inner": {"lr": 0.5}}
    assert from_dict(Outer, kept).inner.lr == 0.5
    with pytest.raises(ConfigError, match="gone"):  # files and overrides stay strict
        from_dict(Outer, data)


def test_load_trained_ignores_removed_config_keys_with_a_warning(tmp_path):
    import torch

    from irgspp.config import to_dict
    from irgspp.train.checkpoint import save_checkpoint
    from irgspp.train.config import TrainConfig
    from irgspp.train.run import load_trained

    n = 4
    state = {
        "g.means": torch.zeros(n, 3),
        "g.quats": torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1),
        "g.log_scales": torch.zeros(n, 2),
        "g.opacity_logits": torch.zeros(n),
        "g.sh": torch.zeros(n, 1, 3),
        "g.albedo_logits": torch.zeros(n, 3),
        "g.roughness_logits": torch.zeros(n),
        "g.metallic_logits": torch.zeros(n),
        "env.raw": torch.zeros(4, 8, 3),
    }
    cfg = to_dict(TrainConfig())
    cfg["stage1"]["an_option_removed_since"] = 0.5
    p = save_checkpoint(
        str(tmp_path / "stage1_000010.pt"), stage="stage1", iteration=10, config=cfg, state=state, extent=1.0
    )
    with pytest.warns(UserWarning, match="stage1.an_option_removed_since"):
        m = load_trained(p, torch.device("cpu"))
    assert m.g.means.shape == (n, 3) and m.stage == "stage1"
    assert m.config.lowpass == "area"


def test_resume_keeps_the_light_prior_a_checkpoint_trained_with():
    from irgspp.config import load_config, to_dict
    from irgspp.train.checkpoint import CheckpointError
    from irgspp.train.config import TrainConfig
    from irgspp.train.run import _check_compat

    new = load_config(TrainConfig, None, [])
    assert new.stage2.light_prior == "mean"
    legacy = to_dict(new)
    del legacy["stage2"]["light_prior"]  # written before the option existed: IRGS's texel prior
    with pytest.raises(CheckpointError, match="light_prior"):
        _check_compat({"config": legacy}, new, "stage2", "stage2_000100.pt")
    texel = load_config(TrainConfig, None, ["stage2.light_prior=texel"])
    _check_compat({"config": legacy}, texel, "stage2", "x")
    _check_compat({"config": to_dict(new)}, new, "stage2", "x")
    _check_compat({"config": legacy}, new, "stage1", "x")  # stage 1 has no such key


def test_every_shipped_config_loads():
    """configs/*.yaml resolve through their base chains into valid TrainConfigs; the GPU configs
    keep the paper's schedule and their scene type's MIS counts and env sizes."""
    import glob
    import os

    from irgspp.train.config import TrainConfig

    root = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "configs")
    paths = sorted(glob.glob(os.path.join(root, "*.yaml")))
    assert len(paths) >= 6
    cfgs = {os.path.basename(p)[:-5]: load_config(TrainConfig, p) for p in paths}
    for name in ("full_gpu", "full_gpu_glossy", "full_gpu_lowgloss"):
        c = cfgs[name]
        assert (c.stage1.iterations, c.stage2.iterations) == (30000, 10000)
        # IRGS's stage-2 budget: 2^18 traced rays per iteration (pixels x MIS rays per pixel).
        assert c.stage2.num_pixels * sum(c.stage2.counts) == 2**18, name
    assert tuple(cfgs["full_gpu"].stage2.counts) == (16, 8, 8) and cfgs["full_gpu"].stage2.env_width == 128
    low = cfgs["full_gpu_lowgloss"]
    assert not low.stage1.use_metallic and not low.stage2.use_metallic
    assert low.stage1.lambda_smooth_albedo == 0.25 and low.stage1.lambda_env_scale == 1.0
    assert low.stage1.lambda_normal == 0.2
    assert tuple(low.stage2.counts) == (16, 8, 8)
    glossy = cfgs["full_gpu_glossy"]
    assert tuple(glossy.stage2.counts) == (8, 4, 4) and tuple(glossy.relight.counts) == (8, 4, 4)
    assert (glossy.stage2.env_height, glossy.stage2.env_width) == (128, 256)
    assert glossy.stage1.prune_opacity == 0.02 and glossy.stage1.max_splats == 150000
