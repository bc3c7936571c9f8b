"""The gsplat-semantics emulation of benchmarks/gsplat_semantics.py (used to attribute the
rasterizer's residual against gsplat to named causes) must itself be right: in float64, its
"ours" and "gsplat" modes reproduce the float64 torch reference rasterizer on a small scene where
no definitional difference applies, and our native float32 render is within float32 noise of both.
"""

from __future__ import annotations

import os
import sys

import pytest

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks"))

gs = pytest.importorskip("gsplat_semantics")


def test_emulation_matches_reference_fp64():
    r = gs.analyse(3000, 80, 64, probe=False, small_reference=True)
    ref = r["reference64"]
    # float64 emulations vs the float64 reference: the same definition, summation order only
    assert ref["ref|ours64"]["max"] < 1e-6
    assert ref["ref|gs64"]["max"] < 1e-6
    # our float32 native render vs the float64 reference: float32 noise, far below 1e-4 here
    assert ref["ref|native"]["max"] < 3e-5
    # the tile-list switch (gsplat's 3.33-sigma boxes vs our rectangles) changes no interior pixel
    assert r["diff"]["gs64|gs64_ourlists"]["max"] == 0.0
    # every pixel compared (the tile interior of 80 x 64: 5 x 4 tiles x 10 x 10)
    assert ref["ref|native"]["n"] == 2000


def test_explained_rules():
    base = {"cut_rel": 1.0, "term_rel": 1.0, "graze_w": 0.0}
    assert not gs.explained(base)
    assert gs.explained(dict(base, cut_rel=5e-4))
    assert gs.explained(dict(base, term_rel=5e-4))
    assert gs.explained(dict(base, graze_w=0.05))
    assert not gs.explained(dict(base, cut_rel=2e-3, term_rel=2e-3, graze_w=0.01))


def test_rounding_rule_needs_agreeing_float64_and_accurate_float32():
    base = {"cut_rel": 1.0, "term_rel": 1.0, "graze_w": 0.0, "ours_vs_ours64": 5.3e-5, "gs_vs_gs64": 5.7e-5}
    assert gs.explained_by(base) is None  # no float64 gap measured: the rule cannot apply
    assert gs.explained_by(dict(base, ours64_vs_gs64=0.0)) == "rounding"
    assert gs.explained_by(dict(base, ours64_vs_gs64=1e-5)) is None  # the definitions differ there
    assert gs.explained_by(dict(base, ours64_vs_gs64=0.0, gs_vs_gs64=2e-4)) is None  # gsplat off by > 1e-4
    assert gs.explained_by(dict(base, ours64_vs_gs64=0.0, cut_rel=1e-4)) == "cut"  # earlier rules first


def test_reexplain_adds_the_float64_gap_and_redoes_the_tally(tmp_path):
    import json

    # A cuda_check-shaped record for a small scene: two fake bad pixels in the tile interior.
    rows = [
        {"y": 20, "x": 21, "diff": 2e-4, "diff_gskeys": 2e-4, "cut_rel": 1.0, "term_rel": 1.0, "graze_w": 0.0,
         "ours_vs_ours64": 9e-5, "gs_vs_gs64": 9e-5},
        {"y": 40, "x": 52, "diff": 2e-4, "diff_gskeys": 2e-4, "cut_rel": 1.0, "term_rel": 1.0, "graze_w": 0.0,
         "ours_vs_ours64": 3e-4, "gs_vs_gs64": 1e-5},
    ]  # fmt: skip
    src = tmp_path / "check.json"
    src.write_text(json.dumps([{"N": 3000, "bad_pixels": rows}]))
    out = gs.reexplain(str(src), str(tmp_path / "out.json"), width=80, height=64)
    r = out[0]
    for row in r["bad_pixels"]:
        assert row["ours64_vs_gs64"] == 0.0  # no definitional difference applies on this scene
    assert [row["rule"] for row in r["bad_pixels"]] == ["rounding", None]
    assert r["gskeys_bad_explained"] == 1 and r["gskeys_bad_unexplained"] == 1
    assert r["gskeys_unexplained_max"] == 2e-4
    assert json.loads((tmp_path / "out.json").read_text())[0]["gskeys_bad_by_rule"]["rounding"] == 1
