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
